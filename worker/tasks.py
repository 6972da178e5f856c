"""Celery app and task. Start a worker with ``fibredem worker`` (or ``celery -A worker.tasks worker``).

Settings for long CPU jobs: late acknowledgement and requeue when a worker is lost (the job resumes
from its last checkpoint, at most ``checkpoint_every_s`` old), prefetch of one, a visibility timeout
above the longest allowed job, one task per child process at a time, and a capped number of attempts
(counted in the catalog, so it holds across redeliveries) after which the job fails with its reason.

A worker that shuts down (SIGTERM: ``docker compose stop``, a rolling deploy) does not wait for a job of
hours: its job stops at the next checkpoint it can take (``engine.protocol.SUSPEND``; after
``suspend_grace_s`` at once, from the last checkpoint), goes back to ``accepted`` and is queued again
for the next worker. A worker killed outright (SIGKILL, or a container stopped past its grace period)
leaves its message unacknowledged, and Redis gives it back only after the visibility timeout, a day or
more. So every worker sweeps the catalog, when it starts and every ``stale_after_s / 4`` after, for
running jobs whose progress has not been written for ``stale_after_s`` (``take_lost_jobs``), and
queues them again: they resume within minutes.

Each job's numba threads are ``FIBREDEM_NUMBA_THREADS``, or where that is 0 the host's CPUs shared out
among the worker's concurrency (``worker.execute.job_threads``); a worker whose settings put more busy
threads than CPUs on its host says so in its log when it starts.
"""
import logging
import multiprocessing
import threading
import time

from celery import Celery
from celery.signals import worker_init, worker_process_init, worker_ready, worker_shutting_down

from service.settings import Settings

settings = Settings()
app = Celery("fibredem", broker=settings.broker_url or "redis://127.0.0.1:6379/0")
app.conf.update(
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    worker_prefetch_multiplier=1,
    broker_transport_options={"visibility_timeout": int(settings.max_wall_clock_s * 1.5) + 3600,
                              **({"global_keyprefix": settings.broker_key_prefix}
                                 if settings.broker_key_prefix else {})},
    task_default_queue="fibredem",
    worker_hijack_root_logger=False,
    task_ignore_result=True,
    broker_connection_retry_on_startup=True,
)

_catalog = None
#: Set to 1 in the main process when the worker shuts down. Shared memory made before the pool forks,
#: so its children (the prefork pool's task processes) see it too; lock-free, because the signal
#: handler that sets it may interrupt the solo pool's task while it reads it.
_shutting_down = multiprocessing.RawValue("b", 0)
#: The worker's concurrency (jobs at once), set in the main process; shared with the pool's children
#: in the same way. 0 until known (then one job is assumed).
_concurrency = multiprocessing.RawValue("i", 0)


def shutting_down():
    return bool(_shutting_down.value)
log = logging.getLogger("fibredem.worker")


def catalog():
    global _catalog
    if _catalog is None:
        from service.catalog import Catalog
        _catalog = Catalog(settings.database_url)
    return _catalog


@app.task(name="fibredem.run_job", bind=True)
def run_job(self, job_id):
    from worker.execute import execute_job, mark_lost
    status = execute_job(job_id, settings, catalog(), suspend=shutting_down,
                         concurrent_jobs=max(_concurrency.value, 1))
    if status == "suspended":
        try:
            run_job.delay(job_id)
            log.warning("job %s suspended at its checkpoint and queued again", job_id)
        except Exception:           # the broker is gone too: a live worker's sweep requeues it
            log.exception("job %s suspended but could not be queued again", job_id)
            mark_lost(catalog(), job_id)
    return status


def _note_concurrency(controller):
    concurrency = getattr(controller, "concurrency", None)
    if isinstance(concurrency, int) and concurrency > 0:
        _concurrency.value = concurrency


@worker_init.connect
def _concurrency_before_the_pool_starts(sender=None, **_):
    _note_concurrency(sender)          # an integer here unless "auto", which Celery resolves later


@worker_shutting_down.connect
def _suspend_running_jobs(**_):
    _shutting_down.value = 1


@worker_process_init.connect
def _fresh_catalog_in_child(**_):
    global _catalog
    _catalog = None          # a forked child must not share the parent's database connections


def sweep_lost_jobs():
    """Queue again every running job whose worker went quiet (see the module docstring)."""
    from worker.execute import take_lost_jobs
    for job_id in take_lost_jobs(catalog(), settings.stale_after_s):
        log.warning("requeueing job %s: its worker was lost", job_id)
        run_job.delay(job_id)


@worker_ready.connect
def _warn_of_too_many_threads(sender=None, **_):
    import numba

    from worker.execute import available_cpus, thread_budget_warning
    _note_concurrency(getattr(sender, "controller", None))      # resolved by now, before any task
    warning = thread_budget_warning(settings.numba_threads, max(_concurrency.value, 1), available_cpus(),
                                    numba.config.NUMBA_NUM_THREADS)
    if warning:
        log.warning("%s", warning)


@worker_ready.connect
def _start_sweeping(**_):
    from worker.execute import sweep_period_s
    period = sweep_period_s(settings.stale_after_s)

    def loop():
        while not shutting_down():
            try:
                sweep_lost_jobs()
            except Exception:        # the catalog or the broker is down for a while: try again later
                log.exception("sweep for lost jobs failed")
            time.sleep(period)
    threading.Thread(target=loop, name="fibredem-lost-job-sweep", daemon=True).start()
