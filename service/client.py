"""A small Python client for the fibredem API (httpx)."""
import hashlib
import math
import os
import secrets
import time

import httpx


class FibredemError(RuntimeError):
    """The server refused a request: ``status`` (HTTP) and ``detail`` (the body's, for a 422 a list of
    {"loc", "msg", "input"} placed in the request) as it answered; the message has one line per error."""

    def __init__(self, message, status=None, detail=None):
        super().__init__(message)
        self.status = status
        self.detail = detail


def _non_finite(node, path=()):
    """(path, value) of the first NaN or infinite number in a JSON-like document, or None."""
    if isinstance(node, float) and not math.isfinite(node):
        return path, node
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, value in items:
        found = _non_finite(value, path + (key,))
        if found is not None:
            return found
    return None


class Client:
    def __init__(self, server, token=None, timeout=30.0):
        token = token or os.environ.get("FIBREDEM_TOKEN")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=server.rstrip("/"), headers=headers, timeout=timeout)

    def _check(self, response):
        if response.status_code >= 400:
            try:
                body = response.json()
            except ValueError:          # not JSON: a proxy's error page, say
                body = None
            detail = body.get("detail") if isinstance(body, dict) else None
            where = f"{response.request.method} {response.request.url.path}: {response.status_code}"
            if isinstance(detail, list):
                lines = [f"{'.'.join(str(p) for p in e.get('loc', []))}: {e.get('msg')}"
                         + ("" if e.get("input") is None else f" (got {e['input']!r})") for e in detail]
                message = "\n".join([where, *lines])
            else:
                message = f"{where} {detail if detail is not None else response.text}"
            raise FibredemError(message, status=response.status_code, detail=detail)
        return response

    def submit(self, spec, tags=(), idempotency_key=None):
        where = _non_finite(spec)
        if where is not None:           # httpx's JSON writer refuses these (as does the standard)
            path, value = where
            raise FibredemError(f"spec.{'.'.join(map(str, path))}: {value} is not a number JSON can carry "
                                f"(a spec's numbers must be finite)")
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        return self._check(self.http.post("/jobs", json={"spec": spec, "tags": list(tags)}, headers=headers)).json()

    def status(self, job_id):
        return self._check(self.http.get(f"/jobs/{job_id}")).json()

    def wait(self, job_id, progress=None, poll_s=0.5, timeout_s=None, reconnect_s=120.0):
        """Poll until the job ends; ``progress(status_document)`` after every poll.

        A server that cannot be reached (restarted, or a network that drops) is polled again, every
        ``poll_s`` up to 5 s apart, until it answers: the job goes on without the API, and a `submit
        --wait` of an hours-long job ended at the first restart. After ``reconnect_s`` without an
        answer the last error is raised."""
        started = time.monotonic()
        unreachable_since, pause = None, poll_s
        while True:
            try:
                doc = self.status(job_id)
            except httpx.TransportError:
                now = time.monotonic()
                unreachable_since = unreachable_since or now
                if now - unreachable_since > reconnect_s:
                    raise
                time.sleep(pause)
                pause = min(2.0 * pause, 5.0)
                continue
            unreachable_since, pause = None, poll_s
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
        """Stream the HDF5 result to ``path`` (atomically) and check it against the sha256 ETag.

        The bytes go to a temporary file of its own beside ``path``, removed if the download fails
        for any reason (a full disk raises OSError, a dropped connection httpx's error): a fixed
        ``path + ".part"`` was left behind by a failed one and shared by two at once (2026-12-25)."""
        h = hashlib.sha256()
        with self.http.stream("GET", f"/jobs/{job_id}/results/result.h5") as r:
            if r.status_code >= 400:
                r.read()                # (a streamed answer's body is read before _check reads it)
                self._check(r)
            etag = r.headers.get("ETag", "").strip('"')
            # (Made by open, not mkstemp, so that the file gets the mode the user's umask gives.)
            folder, name = os.path.split(os.path.abspath(path))
            tmp = os.path.join(folder, f".{name}.{secrets.token_hex(6)}.part")
            try:
                with open(tmp, "xb") as f:
                    for block in r.iter_bytes():
                        f.write(block)
                        h.update(block)
                if etag and h.hexdigest() != etag:
                    raise FibredemError(f"download of {job_id} does not match its sha256 ETag")
                os.replace(tmp, path)
            except BaseException:
                if os.path.exists(tmp):
                    os.unlink(tmp)
                raise
        return path

    def query(self, **params):
        return self._check(self.http.get("/jobs", params=params)).json()

    def cancel(self, job_id):
        return self._check(self.http.delete(f"/jobs/{job_id}")).json()

    def resume(self, job_id):
        """Queue a failed job again from the checkpoint the server kept (POST /jobs/{id}/resume)."""
        return self._check(self.http.post(f"/jobs/{job_id}/resume")).json()

    def sweep(self, base, parameters, tags=(), idempotency_key=None):
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        return self._check(self.http.post("/sweeps", json={"base": base, "parameters": parameters,
                                                            "tags": list(tags)}, headers=headers)).json()

    def sweep_table(self, sweep_id):
        return self._check(self.http.get(f"/sweeps/{sweep_id}")).json()
