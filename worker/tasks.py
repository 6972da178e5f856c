"""Celery app and task. Start a worker with ``fibredem worker`` (or ``celery -A worker.tasks worker``).

Settings for long CPU jobs: late acknowledgement and requeue when a worker is lost (the job resumes
from its last checkpoint, at most ``checkpoint_every_s`` old), prefetch of one, a visibility timeout
above the longest allowed job, one task per child process at a time, and a capped number of attempts
(counted in the catalog, so it holds across redeliveries) after which the job fails with its reason.

A worker killed outright (SIGKILL, or a container stopped past its grace period while Celery's warm
shutdown waits for the job) leaves its message unacknowledged, and Redis gives it back only after the
visibility timeout, a day or more. So a worker that starts requeues every running job whose progress
has not been written for ``stale_after_s`` (``take_lost_jobs``): it resumes within minutes.
"""
import logging

from celery import Celery
from celery.signals import worker_ready

from service.settings import Settings

settings = Settings()
app = Celery("fibredem", broker=settings.broker_url or "redis://127.0.0.1:6379/0")
app.conf.update(
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    worker_prefetch_multiplier=1,
    broker_transport_options={"visibility_timeout": int(settings.max_wall_clock_s * 1.5) + 3600},
    task_default_queue="fibredem",
    worker_hijack_root_logger=False,
    task_ignore_result=True,
    broker_connection_retry_on_startup=True,
)

_catalog = None


def catalog():
    global _catalog
    if _catalog is None:
        from service.catalog import Catalog
        _catalog = Catalog(settings.database_url)
    return _catalog


@app.task(name="fibredem.run_job", bind=True)
def run_job(self, job_id):
    from worker.execute import execute_job
    return execute_job(job_id, settings, catalog())


@worker_ready.connect
def requeue_lost_jobs(**_):
    from worker.execute import take_lost_jobs
    for job_id in take_lost_jobs(catalog(), settings.stale_after_s):
        logging.getLogger("fibredem.worker").warning("requeueing job %s: its worker was lost", job_id)
        run_job.delay(job_id)
