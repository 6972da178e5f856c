"""fibredem workers: run catalog jobs with the engine (Celery tasks, or the embedded in-process worker)."""
