"""The API wired to a dispatcher: Celery when ``FIBREDEM_BROKER_URL`` is set, else the embedded worker."""
import contextlib

from .app import create_app
from .settings import Settings


def build_app(settings=None):
    settings = settings or Settings()
    if settings.broker_url:
        from worker.tasks import app as celery_app

        def dispatch(job_id):
            celery_app.send_task("fibredem.run_job", args=[job_id], queue="fibredem")
        app = create_app(settings, dispatch)
        return app

    holder = {}
    app = create_app(settings, lambda job_id: holder["worker"].submit(job_id))
    from .embedded import EmbeddedWorker
    worker = EmbeddedWorker(settings, app.state.catalog, threads=settings.embedded_workers)
    holder["worker"] = worker

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        worker.start()
        yield
        worker.stop()
    app.router.lifespan_context = lifespan
    app.state.worker = worker
    return app
