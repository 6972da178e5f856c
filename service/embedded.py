"""The embedded default: an in-process worker on the API's own catalog, so a newcomer needs nothing but
Python. Worker threads take job ids from a queue (filled by the API and, at start, by jobs the catalog
still holds as accepted or abandoned) and run them with the same ``worker.execute.execute_job`` as
Celery workers do. numba kernels hold the GIL, so API requests wait at most one engine chunk."""
import logging
import queue
import threading

from worker.execute import execute_job, pending_jobs

log = logging.getLogger("fibredem.embedded")


class EmbeddedWorker:
    def __init__(self, settings, catalog, threads=1):
        self.settings = settings
        self.catalog = catalog
        self.queue = queue.Queue()
        self.threads = [threading.Thread(target=self._loop, name=f"fibredem-worker-{k}", daemon=True)
                        for k in range(max(threads, 1))]
        self.stopping = False

    def start(self):
        for job_id in pending_jobs(self.catalog, self.settings.stale_after_s):
            self.queue.put(job_id)
        for t in self.threads:
            t.start()

    def submit(self, job_id):
        self.queue.put(job_id)

    def stop(self):
        self.stopping = True
        for _ in self.threads:
            self.queue.put(None)

    def _loop(self):
        while not self.stopping:
            job_id = self.queue.get()
            if job_id is None:
                return
            try:
                execute_job(job_id, self.settings, self.catalog)
            except Exception:       # recorded on the job by execute_job; keep serving the others
                log.exception("job %s failed", job_id)
