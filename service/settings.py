"""Service settings, from environment variables (``FIBREDEM_*``) with defaults for a laptop."""
import os
from dataclasses import dataclass, field


def _env(name, default, cast=str):
    value = os.environ.get(f"FIBREDEM_{name}")
    return default if value in (None, "") else cast(value)


@dataclass
class Settings:
    data_dir: str = field(default_factory=lambda: _env("DATA_DIR", os.path.abspath("fibredem-data")))
    database_url: str = field(default_factory=lambda: _env("DATABASE_URL", ""))
    broker_url: str = field(default_factory=lambda: _env("BROKER_URL", ""))
    #: Per-job limits.
    max_spheres: int = field(default_factory=lambda: _env("MAX_SPHERES", 400_000, int))
    max_wall_clock_s: float = field(default_factory=lambda: _env("MAX_WALL_CLOCK_S", 24 * 3600.0, float))
    max_simulated_time_s: float = field(default_factory=lambda: _env("MAX_SIMULATED_TIME_S", 10.0, float))
    #: Per-user quota of jobs that are accepted or running.
    max_queued_per_user: int = field(default_factory=lambda: _env("MAX_QUEUED_PER_USER", 20, int))
    max_body_bytes: int = field(default_factory=lambda: _env("MAX_BODY_BYTES", 8 * 1024 * 1024, int))
    max_sweep_jobs: int = field(default_factory=lambda: _env("MAX_SWEEP_JOBS", 100, int))
    #: Authentication: required unless explicitly disabled, and never disabled off loopback.
    auth: bool = field(default_factory=lambda: _env("AUTH", "1") not in ("0", "false", "no"))
    #: Worker: attempts before a job fails, checkpoint period, numba threads.
    max_attempts: int = field(default_factory=lambda: _env("MAX_ATTEMPTS", 3, int))
    #: A running job saves a checkpoint at least this often (s): what a lost worker can lose.
    checkpoint_every_s: float = field(default_factory=lambda: _env("CHECKPOINT_EVERY_S", 300.0, float))
    #: A running job whose progress has not been written for this long (s) lost its worker: a worker
    #: that starts requeues it (it resumes from its checkpoint). Well above the longest chunk of a
    #: thesis-size run (~30 s) and a numba compile (~1 min).
    stale_after_s: float = field(default_factory=lambda: _env("STALE_AFTER_S", 600.0, float))
    #: A worker that shuts down stops its job at the next checkpoint, or after this long (s) at once
    #: (the job then resumes from its last checkpoint). Keep it below the container's stop grace period.
    suspend_grace_s: float = field(default_factory=lambda: _env("SUSPEND_GRACE_S", 30.0, float))
    numba_threads: int = field(default_factory=lambda: _env("NUMBA_THREADS", 0, int))
    progress_every_s: float = field(default_factory=lambda: _env("PROGRESS_EVERY_S", 1.0, float))
    embedded_workers: int = field(default_factory=lambda: _env("EMBEDDED_WORKERS", 1, int))

    def __post_init__(self):
        os.makedirs(self.jobs_dir, exist_ok=True)
        if not self.database_url:
            self.database_url = "sqlite:///" + os.path.join(self.data_dir, "catalog.db")

    @property
    def jobs_dir(self):
        return os.path.join(self.data_dir, "jobs")

    def job_dir(self, job_id):
        return os.path.join(self.jobs_dir, job_id)
