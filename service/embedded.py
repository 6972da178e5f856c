"""The embedded default: an in-process worker on the API's own catalog, so a newcomer needs nothing but
Python. Worker threads take job ids from a queue (filled by the API and, at start, by jobs the catalog
still holds as accepted or abandoned) and run them with the same ``worker.execute.execute_job`` as
Celery workers do. numba kernels hold the GIL, so API requests wait at most one engine chunk.

On shutdown (``stop``) a running job is suspended at its next checkpoint (within ``suspend_grace_s``)
and left accepted: the next start resumes it. A sweep, as in the Celery worker, takes back jobs whose
worker went quiet (another API process on the same catalog that died)."""
import logging
import queue
import threading

from worker.execute import (available_cpus, execute_job, pending_jobs, sweep_period_s, take_lost_jobs,
                            thread_budget_warning)

log = logging.getLogger("fibredem.embedded")


class EmbeddedWorker:
    def __init__(self, settings, catalog, threads=1):
        if threads < 1:
            raise ValueError(f"threads = {threads}: an embedded worker needs at least one")
        self.settings = settings
        self.catalog = catalog
        self.queue = queue.Queue()
        self.threads = [threading.Thread(target=self._loop, name=f"fibredem-worker-{k}", daemon=True)
                        for k in range(threads)]
        self.stopping = threading.Event()

    def start(self):
        import numba
        warning = thread_budget_warning(self.settings.numba_threads, len(self.threads), available_cpus(),
                                        numba.config.NUMBA_NUM_THREADS)
        if warning:
            log.warning("embedded worker: %s", warning)
        for job_id in pending_jobs(self.catalog, self.settings.stale_after_s):
            self.queue.put(job_id)
        for t in self.threads:
            t.start()
        threading.Thread(target=self._sweep, name="fibredem-lost-job-sweep", daemon=True).start()

    def submit(self, job_id):
        self.queue.put(job_id)

    def stop(self):
        """Suspend the running jobs at their next checkpoint and wait for that (``suspend_grace_s``)."""
        self.stopping.set()
        for _ in self.threads:
            self.queue.put(None)
        for t in self.threads:
            if t.is_alive():
                t.join(timeout=self.settings.suspend_grace_s + 10.0)

    def _loop(self):
        while not self.stopping.is_set():
            job_id = self.queue.get()
            if job_id is None:
                return
            try:
                execute_job(job_id, self.settings, self.catalog, suspend=self.stopping.is_set,
                            concurrent_jobs=len(self.threads))
            except Exception:       # recorded on the job by execute_job; keep serving the others
                log.exception("job %s failed", job_id)

    def _sweep(self):
        while not self.stopping.wait(sweep_period_s(self.settings.stale_after_s)):
            try:
                for job_id in take_lost_jobs(self.catalog, self.settings.stale_after_s):
                    log.warning("requeueing job %s: its worker was lost", job_id)
                    self.queue.put(job_id)
            except Exception:
                log.exception("sweep for lost jobs failed")
