"""Service settings, from environment variables (``FIBREDEM_*``) with defaults for a laptop.

Every value is checked when the settings are made (``Settings()`` in the API, the worker and the
CLI): one that does not parse, or lies outside its range, raises ``SettingsError`` naming the variable,
the value and the limit, so a typo in a deployment stops the process at start instead of running with
a default or a silently clamped value. A misspelt variable's name is such a typo too: a ``FIBREDEM_*``
variable that nothing reads is refused, naming the closest setting.
"""
import math
import os
from dataclasses import dataclass, field, fields

from engine.spec import closest_name


class SettingsError(ValueError):
    """A ``FIBREDEM_*`` setting that does not parse or is out of range (the message names it)."""


_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


def _boolean(text):
    word = text.strip().lower()
    if word in _TRUE:
        return True
    if word in _FALSE:
        return False
    raise ValueError(f"not one of {', '.join(_TRUE + _FALSE)}")


def _env(name, default, cast=str):
    value = os.environ.get(f"FIBREDEM_{name}")
    if value in (None, ""):
        return default
    try:
        return cast(value)
    except ValueError as err:
        kind = {int: "an integer", float: "a number"}.get(cast)
        reason = f"not {kind}" if kind else str(err)
        raise SettingsError(f"FIBREDEM_{name}={value!r}: {reason}") from None


#: The range of each numeric setting: (lowest value, whether the lowest itself is allowed).
_LOWER_BOUNDS = {
    "max_spheres": (1, True),
    "max_wall_clock_s": (0.0, False),
    "max_simulated_time_s": (0.0, False),
    "max_queued_per_user": (1, True),
    "max_body_bytes": (1, True),
    "max_sweep_jobs": (1, True),
    "max_attempts": (1, True),
    "checkpoint_every_s": (0.0, False),
    "stale_after_s": (0.0, False),
    "suspend_grace_s": (0.0, True),
    "numba_threads": (0, True),
    "progress_every_s": (0.0, False),
    "embedded_workers": (1, True),
}


#: FIBREDEM_* variables read elsewhere: the client's (service.client, service.cli).
CLIENT_VARIABLES = ("FIBREDEM_TOKEN", "FIBREDEM_SERVER")
#: A prefix of FIBREDEM_* variables left to the test suite (tests/test_service.py).
TEST_PREFIX = "FIBREDEM_TEST_"


def _unknown_variables(environ, setting_names):
    """A line for each ``FIBREDEM_*`` variable of ``environ`` that no setting, the client nor the tests
    read, naming the closest one: a misspelt FIBREDEM_DATADIR ran the service on the default data
    directory, as if it were unset (2026-12-25)."""
    known = [name.upper() for name in setting_names] + [v[len("FIBREDEM_"):] for v in CLIENT_VARIABLES]
    lines = []
    for variable in sorted(environ):
        if variable.startswith("FIBREDEM_") and variable[len("FIBREDEM_"):] not in known \
                and not variable.startswith(TEST_PREFIX):
            close = closest_name(variable[len("FIBREDEM_"):], known)
            lines.append(f"{variable} is not a setting" + (f" (did you mean FIBREDEM_{close}?)" if close else
                                                           " (the settings: README.md, service/settings.py)"))
    return lines


@dataclass
class Settings:
    data_dir: str = field(default_factory=lambda: _env("DATA_DIR", os.path.abspath("fibredem-data")))
    database_url: str = field(default_factory=lambda: _env("DATABASE_URL", ""))
    broker_url: str = field(default_factory=lambda: _env("BROKER_URL", ""))
    #: Prepended to every Redis key of the broker (kombu's global_keyprefix): deployments, or test
    #: runs, that share one Redis database stay apart; a worker sees only its own prefix's queue.
    broker_key_prefix: str = field(default_factory=lambda: _env("BROKER_KEY_PREFIX", ""))
    #: Per-job limits.
    max_spheres: int = field(default_factory=lambda: _env("MAX_SPHERES", 400_000, int))
    max_wall_clock_s: float = field(default_factory=lambda: _env("MAX_WALL_CLOCK_S", 24 * 3600.0, float))
    #: A run or hold stage's simulated time, s, given as time or as steps x dt (engine.spec.check_stage_times).
    max_simulated_time_s: float = field(default_factory=lambda: _env("MAX_SIMULATED_TIME_S", 10.0, float))
    #: Per-user quota of jobs that are accepted or running.
    max_queued_per_user: int = field(default_factory=lambda: _env("MAX_QUEUED_PER_USER", 20, int))
    max_body_bytes: int = field(default_factory=lambda: _env("MAX_BODY_BYTES", 8 * 1024 * 1024, int))
    max_sweep_jobs: int = field(default_factory=lambda: _env("MAX_SWEEP_JOBS", 100, int))
    #: Authentication: required unless explicitly disabled, and never disabled off loopback.
    auth: bool = field(default_factory=lambda: _env("AUTH", True, _boolean))
    #: Worker: attempts before a job fails, checkpoint period, numba threads.
    max_attempts: int = field(default_factory=lambda: _env("MAX_ATTEMPTS", 3, int))
    #: A running job saves a checkpoint at least this often (s): what a lost worker can lose.
    checkpoint_every_s: float = field(default_factory=lambda: _env("CHECKPOINT_EVERY_S", 300.0, float))
    #: A running job whose progress has not been written for this long (s) lost its worker: a worker
    #: that starts requeues it (it resumes from its checkpoint). Well above the longest a run goes
    #: between reports (engine.protocol.REPORT_EVERY_S, 5 s, whatever numerics.chunk_steps), a
    #: checkpoint's writing and a numba compile (~1 min).
    stale_after_s: float = field(default_factory=lambda: _env("STALE_AFTER_S", 600.0, float))
    #: A worker that shuts down stops its job at the next checkpoint, or after this long (s) at once
    #: (the job then resumes from its last checkpoint). Keep it below the container's stop grace period.
    suspend_grace_s: float = field(default_factory=lambda: _env("SUSPEND_GRACE_S", 30.0, float))
    #: numba threads per job; 0: the host's CPUs shared out among the jobs a worker runs at once
    #: (worker.execute.job_threads).
    numba_threads: int = field(default_factory=lambda: _env("NUMBA_THREADS", 0, int))
    #: A job chooses its thread count as it runs, up to the above (engine.thread_count; opt-in).
    adaptive_threads: bool = field(default_factory=lambda: _env("ADAPTIVE_THREADS", False, _boolean))
    progress_every_s: float = field(default_factory=lambda: _env("PROGRESS_EVERY_S", 1.0, float))
    #: Jobs the embedded worker (no broker) runs at once.
    embedded_workers: int = field(default_factory=lambda: _env("EMBEDDED_WORKERS", 1, int))

    def __post_init__(self):
        self._check()
        os.makedirs(self.jobs_dir, exist_ok=True)
        if not self.database_url:
            self.database_url = "sqlite:///" + os.path.join(self.data_dir, "catalog.db")

    @property
    def jobs_dir(self):
        return os.path.join(self.data_dir, "jobs")

    def job_dir(self, job_id):
        return os.path.join(self.jobs_dir, job_id)

    def checkpoint_path(self, job_id):
        """Where a job's checkpoint is: written by its worker, read by the API (cancel, resume)."""
        return os.path.join(self.job_dir(job_id), "checkpoint.h5")

    def _check(self):
        """Raise ``SettingsError`` for a ``FIBREDEM_*`` variable that is no setting (``_unknown_variables``)
        or for the first value outside its range (see ``_LOWER_BOUNDS``)."""
        types = {f.name: f.type for f in fields(self)}
        unknown = _unknown_variables(os.environ, types)
        if unknown:
            raise SettingsError("; ".join(unknown))
        for name, (lowest, inclusive) in _LOWER_BOUNDS.items():
            value = getattr(self, name)
            where = f"FIBREDEM_{name.upper()} ({name}) = {value!r}"
            if types[name] in (int, "int") and (isinstance(value, bool) or not isinstance(value, int)):
                raise SettingsError(f"{where}: must be an integer")
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise SettingsError(f"{where}: must be a finite number")
            if value < lowest or (value == lowest and not inclusive):
                raise SettingsError(f"{where}: must be {'at least' if inclusive else 'above'} {lowest:g}")
        if self.stale_after_s <= self.progress_every_s:
            raise SettingsError(
                f"FIBREDEM_STALE_AFTER_S (stale_after_s) = {self.stale_after_s!r}: must be above "
                f"FIBREDEM_PROGRESS_EVERY_S = {self.progress_every_s!r}, or every running job would look "
                f"lost between two progress writes and be taken from its worker")
        prefix = self.broker_key_prefix
        if not isinstance(prefix, str) or len(prefix) > 100 or any(c.isspace() for c in prefix):
            raise SettingsError(f"FIBREDEM_BROKER_KEY_PREFIX (broker_key_prefix) = {prefix!r}: must be at most "
                                f"100 characters without spaces")
        if not isinstance(self.auth, bool):
            raise SettingsError(f"FIBREDEM_AUTH (auth) = {self.auth!r}: must be true or false")
