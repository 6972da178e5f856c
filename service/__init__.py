"""fibredem service: a thin FastAPI app over the engine's spec and runner, a SQL catalog of jobs, and
either Celery workers (``FIBREDEM_BROKER_URL``) or an in-process worker (the embedded default)."""
