"""A small Python client for the fibredem API (httpx)."""
import hashlib
import os
import time

import httpx


class FibredemError(RuntimeError):
    pass


class Client:
    def __init__(self, server, token=None, timeout=30.0):
        token = token or os.environ.get("FIBREDEM_TOKEN")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=server.rstrip("/"), headers=headers, timeout=timeout)

    def _check(self, response):
        if response.status_code >= 400:
            raise FibredemError(f"{response.request.method} {response.request.url.path}: "
                                f"{response.status_code} {response.text}")
        return response

    def submit(self, spec, tags=(), idempotency_key=None):
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        return self._check(self.http.post("/jobs", json={"spec": spec, "tags": list(tags)}, headers=headers)).json()

    def status(self, job_id):
        return self._check(self.http.get(f"/jobs/{job_id}")).json()

    def wait(self, job_id, progress=None, poll_s=0.5, timeout_s=None):
        """Poll until the job ends; ``progress(status_document)`` after every poll."""
        started = time.monotonic()
        while True:
            doc = self.status(job_id)
            if progress is not None:
                progress(doc)
            if doc["status"] in ("successful", "failed", "dismissed"):
                return doc
            if timeout_s is not None and time.monotonic() - started > timeout_s:
                raise TimeoutError(f"job {job_id} still {doc['status']} after {timeout_s} s")
            time.sleep(poll_s)

    def results(self, job_id):
        return self._check(self.http.get(f"/jobs/{job_id}/results")).json()

    def download(self, job_id, path):
        """Stream the HDF5 result to ``path`` (atomically) and check it against the sha256 ETag."""
        tmp = path + ".part"
        h = hashlib.sha256()
        with self.http.stream("GET", f"/jobs/{job_id}/results/result.h5") as r:
            self._check(r) if r.status_code >= 400 else None
            if r.status_code >= 400:
                r.read()
                self._check(r)
            etag = r.headers.get("ETag", "").strip('"')
            with open(tmp, "wb") as f:
                for block in r.iter_bytes():
                    f.write(block)
                    h.update(block)
        if etag and h.hexdigest() != etag:
            os.unlink(tmp)
            raise FibredemError(f"download of {job_id} does not match its sha256 ETag")
        os.replace(tmp, path)
        return path

    def query(self, **params):
        return self._check(self.http.get("/jobs", params=params)).json()

    def cancel(self, job_id):
        return self._check(self.http.delete(f"/jobs/{job_id}")).json()

    def sweep(self, base, parameters, tags=()):
        return self._check(self.http.post("/sweeps", json={"base": base, "parameters": parameters,
                                                            "tags": list(tags)})).json()

    def sweep_table(self, sweep_id):
        return self._check(self.http.get(f"/sweeps/{sweep_id}")).json()
