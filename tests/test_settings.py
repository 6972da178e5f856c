"""Service settings: every FIBREDEM_* value is checked when the settings are made, and a bad one stops
the process at start with a message naming the variable, the value and the limit."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from service.settings import Settings, SettingsError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def env(tmp_path, monkeypatch):
    for name in list(os.environ):
        if name.startswith("FIBREDEM_"):
            monkeypatch.delenv(name)
    monkeypatch.setenv("FIBREDEM_DATA_DIR", str(tmp_path / "data"))
    return monkeypatch


def test_defaults_and_values_from_the_environment(env):
    s = Settings()
    assert (s.max_attempts, s.checkpoint_every_s, s.auth, s.embedded_workers) == (3, 300.0, True, 1)
    env.setenv("FIBREDEM_MAX_ATTEMPTS", "5")
    env.setenv("FIBREDEM_CHECKPOINT_EVERY_S", "12.5")
    env.setenv("FIBREDEM_AUTH", "Off")
    env.setenv("FIBREDEM_SUSPEND_GRACE_S", "0")
    s = Settings()
    assert (s.max_attempts, s.checkpoint_every_s, s.auth, s.suspend_grace_s) == (5, 12.5, False, 0.0)
    assert s.adaptive_threads is False                  # opt-in (engine.thread_count)
    env.setenv("FIBREDEM_ADAPTIVE_THREADS", "yes")
    assert Settings().adaptive_threads is True


@pytest.mark.parametrize("name, value, message", [
    ("MAX_SPHERES", "abc", "FIBREDEM_MAX_SPHERES='abc': not an integer"),
    ("NUMBA_THREADS", "1.5", "FIBREDEM_NUMBA_THREADS='1.5': not an integer"),
    ("CHECKPOINT_EVERY_S", "soon", "FIBREDEM_CHECKPOINT_EVERY_S='soon': not a number"),
    ("AUTH", "maybe", "FIBREDEM_AUTH='maybe': not one of 1, true, yes, on, 0, false, no, off"),
    ("ADAPTIVE_THREADS", "2", "FIBREDEM_ADAPTIVE_THREADS='2': not one of 1, true, yes, on, 0, false, no, off"),
    ("MAX_ATTEMPTS", "0", "FIBREDEM_MAX_ATTEMPTS (max_attempts) = 0: must be at least 1"),
    ("EMBEDDED_WORKERS", "0", "FIBREDEM_EMBEDDED_WORKERS (embedded_workers) = 0: must be at least 1"),
    ("NUMBA_THREADS", "-1", "FIBREDEM_NUMBA_THREADS (numba_threads) = -1: must be at least 0"),
    ("CHECKPOINT_EVERY_S", "-5", "FIBREDEM_CHECKPOINT_EVERY_S (checkpoint_every_s) = -5.0: must be above 0"),
    ("MAX_WALL_CLOCK_S", "0", "FIBREDEM_MAX_WALL_CLOCK_S (max_wall_clock_s) = 0.0: must be above 0"),
    ("PROGRESS_EVERY_S", "nan", "FIBREDEM_PROGRESS_EVERY_S (progress_every_s) = nan: must be a finite number"),
    ("SUSPEND_GRACE_S", "-1", "FIBREDEM_SUSPEND_GRACE_S (suspend_grace_s) = -1.0: must be at least 0"),
    ("BROKER_KEY_PREFIX", "my jobs:", "FIBREDEM_BROKER_KEY_PREFIX (broker_key_prefix) = 'my jobs:': must be "
                                      "at most 100 characters without spaces"),
    ("STALE_AFTER_S", "0.5", "FIBREDEM_STALE_AFTER_S (stale_after_s) = 0.5: must be above "
                             "FIBREDEM_PROGRESS_EVERY_S = 1.0"),
])
def test_a_bad_value_is_refused_naming_the_variable_and_the_limit(env, name, value, message):
    env.setenv(f"FIBREDEM_{name}", value)
    with pytest.raises(SettingsError) as err:
        Settings()
    assert str(err.value).startswith(message)


def test_a_fibredem_variable_that_is_no_setting_is_refused_naming_the_closest(env):
    """FIBREDEM_DATADIR (for FIBREDEM_DATA_DIR) was read by nothing, and the service ran on the default
    data directory as if it were unset (2026-12-25). A FIBREDEM_* variable that no setting, the client
    (TOKEN, SERVER) nor the tests (TEST_*) read is refused, naming the closest setting if one is close."""
    env.setenv("FIBREDEM_TOKEN", "abc")
    env.setenv("FIBREDEM_SERVER", "http://127.0.0.1:1")
    env.setenv("FIBREDEM_TEST_POSTGRES", "postgresql://nowhere")
    Settings()
    env.setenv("FIBREDEM_DATADIR", "/elsewhere")
    env.setenv("FIBREDEM_MAX_SPHERE", "10")
    env.setenv("FIBREDEM_COLOUR", "blue")
    with pytest.raises(SettingsError) as err:
        Settings()
    assert str(err.value) == ("FIBREDEM_COLOUR is not a setting (the settings: README.md, service/settings.py); "
                              "FIBREDEM_DATADIR is not a setting (did you mean FIBREDEM_DATA_DIR?); "
                              "FIBREDEM_MAX_SPHERE is not a setting (did you mean FIBREDEM_MAX_SPHERES?)")


def test_values_given_in_code_are_checked_alike(tmp_path):
    with pytest.raises(SettingsError, match=r"FIBREDEM_MAX_QUEUED_PER_USER \(max_queued_per_user\) = 0"):
        Settings(data_dir=str(tmp_path), max_queued_per_user=0)
    with pytest.raises(SettingsError, match=r"max_attempts\) = 2.5: must be an integer"):
        Settings(data_dir=str(tmp_path), max_attempts=2.5)
    with pytest.raises(SettingsError, match=r"auth\) = 'no': must be true or false"):
        Settings(data_dir=str(tmp_path), auth="no")


@pytest.mark.parametrize("command", [["serve", "--port", "1"], ["worker"], ["user", "add", "nobody"]])
def test_a_command_with_a_bad_setting_stops_at_start_with_the_message(tmp_path, command):
    env = {k: v for k, v in os.environ.items() if not k.startswith("FIBREDEM_")}
    env.update(FIBREDEM_DATA_DIR=str(tmp_path / "data"), FIBREDEM_MAX_ATTEMPTS="zero",
               FIBREDEM_BROKER_URL="redis://127.0.0.1:1/0")
    done = subprocess.run([sys.executable, "-m", "service.cli", *command], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == "fibredem: bad setting: FIBREDEM_MAX_ATTEMPTS='zero': not an integer"
    assert not (tmp_path / "data").exists()       # refused before anything was made


def test_a_job_s_threads_are_the_host_s_cpus_shared_out_among_the_jobs_run_at_once():
    from worker.execute import job_threads
    # FIBREDEM_NUMBA_THREADS=0: the CPUs divided by the jobs at once, at least one each.
    assert [job_threads(0, jobs, 8) for jobs in (1, 2, 3, 8, 9)] == [8, 4, 2, 1, 1]
    assert job_threads(0, 1, 2) == 2 and job_threads(0, 2, 2) == 1
    # A number set is kept, but numba's pool (NUMBA_NUM_THREADS) caps it.
    assert job_threads(3, 2, 8) == 3 and job_threads(3, 2, 8, max_threads=2) == 2
    assert job_threads(0, 1, 8, max_threads=4) == 4


def test_more_busy_threads_than_cpus_is_reported_with_what_to_set():
    from worker.execute import thread_budget_warning
    assert thread_budget_warning(0, 1, 2) is None
    assert thread_budget_warning(0, 2, 2) is None            # one thread each
    assert thread_budget_warning(1, 2, 2) is None
    assert thread_budget_warning(2, 2, 2, max_threads=1) is None   # numba's pool holds it to one
    message = thread_budget_warning(2, 2, 2)
    assert message.startswith("2 jobs at once x 2 numba threads each (FIBREDEM_NUMBA_THREADS=2) = 4 busy "
                              "threads on 2 CPUs")
    assert message.endswith("set FIBREDEM_NUMBA_THREADS to 1 (or 0) or run fewer jobs at once")
    assert thread_budget_warning(0, 3, 2).endswith("run at most 2 jobs at once on this host")


def test_a_job_s_eta_is_this_attempt_s_pace_over_what_is_left():
    """The ETA of a job resumed from a checkpoint counts only what this attempt did: resumed at half
    way (the checkpoint's stages done), 60 % after 100 s leaves 40 % at 10 % per 100 s, 400 s. (Its
    elapsed time over the run's progress, as until 2026-12-14, read 100 x 0.4 / 0.6 = 67 s.)"""
    from engine.progress import RemainingTime
    resumed = RemainingTime()
    assert resumed(0.5, 1000.0) is None              # the first report: no pace yet
    assert resumed(0.502, 1002.0) is None            # under 1 % made
    assert resumed(0.6, 1100.0) == pytest.approx(400.0)
    assert resumed(1.0, 1500.0) == 0.0
    fresh = RemainingTime()
    fresh(0.0, 0.0)
    assert fresh(0.25, 30.0) == pytest.approx(90.0)
