"""The service end to end: real HTTP server processes, a real Redis broker and Celery worker process, a
real catalog on SQLite and on PostgreSQL. Nothing is mocked."""
import base64
import datetime as dt
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import h5py
import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from conftest import TINY_MAT
from service.app import create_app
from service.catalog import Catalog
from service.client import Client, FibredemError
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
#: A database on the PostgreSQL server the tests use: they connect to it only to create (and drop) a
#: database of their own per test, so its role needs CREATEDB.
POSTGRES = os.environ.get("FIBREDEM_TEST_POSTGRES", "postgresql+psycopg2://postgres@127.0.0.1:5432/test")
REDIS = os.environ.get("FIBREDEM_TEST_REDIS", "redis://127.0.0.1:6379/9")

#: A job of a few seconds: 24 fibres of 6 spheres deposited.
FAST = {**TINY_MAT, "protocol": [{"kind": "deposit"}], "outputs": {"plots": True}}
#: A job that runs until cancelled: a 20-sphere fibre under gravity for 1 s of simulated time.
LONG = {
    "box": {"length": [1e-3, 1e-3, 1e-3], "periodic": [False, False, False]},
    "network": {"kind": "explicit", "fibres": [{"centres": [[k * 18e-6, 0.0, 5e-4] for k in range(20)],
                                                "constraints": [{"spheres": [0], "clamp": True}]}]},
    "body": {"gravity": [0.0, 0.0, -9.81], "damping": 1e-7},
    "protocol": [{"kind": "run", "time": 1.0}],
    "numerics": {"chunk_steps": 5000},
}
#: LONG's fibre for 1,000 steps (well under a second): a job that ends, with a checkpoint at its end.
SHORT = {**LONG, "protocol": [{"kind": "run", "steps": 1000}]}


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _postgres_available():
    try:
        import sqlalchemy as sa
        with sa.create_engine(POSTGRES).connect():
            return True
    except Exception:
        return False


#: Databases this process made (dropped at the end of the session, ``_drop_test_databases``).
_TEST_DATABASE_PREFIX = "fibredem_test_"
_made_databases = []


def _admin_statement(sql):
    """Run one statement outside a transaction (CREATE/DROP DATABASE) on the server of POSTGRES."""
    import sqlalchemy as sa
    engine = sa.create_engine(POSTGRES, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as conn:
            result = conn.execute(sa.text(sql))
            return result.fetchall() if result.returns_rows else None
    finally:
        engine.dispose()


def _fresh_postgres():
    """URL of a new, empty database of its own on the PostgreSQL server of POSTGRES.

    One per test, named after this process: two suites on one machine (or one server) never see each
    other's catalog, as they did when every test dropped and reused the one database "test"."""
    from sqlalchemy.engine import make_url
    name = f"{_TEST_DATABASE_PREFIX}{os.getpid()}_{uuid.uuid4().hex[:12]}"
    _admin_statement(f'CREATE DATABASE "{name}"')
    _made_databases.append(name)
    return make_url(POSTGRES).set(database=name).render_as_string(hide_password=False)


def _pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@pytest.fixture(scope="session", autouse=True)
def _drop_test_databases():
    """Drop this session's test databases at its end, and at its start those left by a suite on this
    machine whose process is gone (killed midway). A database of a suite still running is left alone."""
    if _postgres_available():
        rows = _admin_statement(f"SELECT datname FROM pg_database WHERE datname LIKE '{_TEST_DATABASE_PREFIX}%'")
        for (name,) in rows:
            pid = name[len(_TEST_DATABASE_PREFIX):].split("_")[0]
            if pid.isdigit() and not _pid_alive(int(pid)):
                _admin_statement(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    yield
    while _made_databases:
        _admin_statement(f'DROP DATABASE IF EXISTS "{_made_databases.pop()}" WITH (FORCE)')


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path):
    if request.param == "sqlite":
        return "sqlite:///" + str(tmp_path / "catalog.db")
    if not _postgres_available():
        pytest.fail(f"PostgreSQL is not reachable at {POSTGRES} (.ci/run starts it)")
    return _fresh_postgres()


def _env(tmp_path, database_url, **extra):
    env = dict(os.environ, FIBREDEM_DATA_DIR=str(tmp_path / "data"), FIBREDEM_DATABASE_URL=database_url,
               FIBREDEM_PROGRESS_EVERY_S="0.2", NUMBA_NUM_THREADS="1")
    env.update(extra)
    return env


class Server:
    """``fibredem serve`` in a subprocess (and optionally ``fibredem worker``)."""

    def __init__(self, tmp_path, database_url, broker=None, auth=True, worker=True, port=None, **env):
        self.port = port or _free_port()
        extra = {"FIBREDEM_BROKER_URL": broker or "", **env}
        if not auth:
            extra["FIBREDEM_AUTH"] = "0"
        self.env = _env(tmp_path, database_url, **extra)
        self.url = f"http://127.0.0.1:{self.port}"
        self.token = None
        if auth:
            self.token = subprocess.run([sys.executable, "-m", "service.cli", "user", "add", "alice"], env=self.env,
                                        cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
            self.other = subprocess.run([sys.executable, "-m", "service.cli", "user", "add", "bob"], env=self.env,
                                        cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
        self.procs = [subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(self.port)],
                                       env=self.env, cwd=ROOT)]
        if broker and worker:
            self.procs.append(subprocess.Popen([sys.executable, "-m", "service.cli", "worker"], env=self.env,
                                               cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(self.url + "/docs", timeout=1.0)
                break
            except httpx.HTTPError:
                if time.monotonic() > deadline:
                    raise RuntimeError("server did not start")
                time.sleep(0.2)

    def client(self, token=None):
        return Client(self.url, token=token or self.token)

    def stop(self):
        for p in self.procs:
            p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        prefix = self.env.get("FIBREDEM_BROKER_KEY_PREFIX")
        if prefix and self.env.get("FIBREDEM_BROKER_URL"):          # leave no keys of ours in Redis
            import redis
            r = redis.Redis.from_url(self.env["FIBREDEM_BROKER_URL"])
            for key in r.scan_iter(prefix + "*"):
                r.delete(key)


def _celery_server(tmp_path, worker=False, **env):
    """A server with a broker key prefix of its own on the test Redis database (so that no other test,
    and no worker left over from a suite killed midway, shares its queue) and a fresh catalog
    (PostgreSQL where it runs)."""
    url = _fresh_postgres() if _postgres_available() else "sqlite:///" + str(tmp_path / "catalog.db")
    env.setdefault("FIBREDEM_BROKER_KEY_PREFIX", f"fibredem-test-{uuid.uuid4().hex}:")
    return Server(tmp_path, url, broker=REDIS, worker=worker, **env)


@pytest.fixture
def celery_server(tmp_path):
    server = _celery_server(tmp_path, worker=True)
    yield server
    server.stop()


def test_celery_end_to_end_submit_progress_results_query_cancel_sweep(celery_server, tmp_path):
    alice = celery_server.client()
    first = alice.submit(FAST, tags=["e2e"])
    assert first["status"] == "accepted"
    seen = []
    done = alice.wait(first["jobID"], progress=lambda d: seen.append(d["progress"]), poll_s=0.2, timeout_s=300)
    assert done["status"] == "successful", done["message"]
    assert seen == sorted(seen) and seen[-1] == 100.0
    results = alice.results(first["jobID"])
    assert results["summary"]["settled_svf"] > 0 and len(results["links"]["plots"]) == 3
    path = alice.download(first["jobID"], str(tmp_path / "r.h5"))
    with h5py.File(path) as f:
        assert json.loads(f["summary"].attrs["json"])["settled_svf"] == results["summary"]["settled_svf"]

    # A sweep over friction makes two jobs; its table holds their metrics.
    sweep = alice.sweep(FAST, {"material.friction": [0.1, 0.5]}, idempotency_key="friction")
    assert alice.sweep(FAST, {"material.friction": [0.1, 0.5]}, idempotency_key="friction")["sweepID"] == \
        sweep["sweepID"]                                            # sent again: the same sweep
    for job_id in sweep["jobs"]:
        assert alice.wait(job_id, poll_s=0.3, timeout_s=300)["status"] == "successful"
    table = alice.sweep_table(sweep["sweepID"])
    assert [r["material.friction"] for r in table["rows"]] == [0.1, 0.5]
    assert all(r["settled_svf"] > 0 for r in table["rows"])

    # Query across jobs by metric range and tag.
    all_svf = sorted(r["settled_svf"] for r in table["rows"]) + [results["summary"]["settled_svf"]]
    lo = min(all_svf)
    found = alice.query(metric=f"settled_svf:{lo}:", status="successful")
    assert found["total"] == 3
    assert alice.query(tag="e2e")["total"] == 1
    assert alice.query(metric=f"settled_svf:{max(all_svf) * 2}:")["total"] == 0
    # Both contact counts are indexed: the deposit's sphere pairs per fibre filter to the first job.
    pairs = results["summary"]["deposited_sphere_contacts_per_fibre"]
    assert pairs >= results["summary"]["deposited_contacts_per_fibre"] > 0
    found = alice.query(metric=f"deposited_sphere_contacts_per_fibre:{pairs}:{pairs}", tag="e2e")
    assert found["total"] == 1 and found["jobs"][0]["metrics"]["deposited_sphere_contacts_per_fibre"] == pairs

    # Cancel a running job: it stops within 5 s and keeps what it computed.
    long = alice.submit(LONG)
    deadline = time.monotonic() + 120
    while alice.status(long["jobID"])["progress"] <= 0.0:
        assert time.monotonic() < deadline
        time.sleep(0.2)
    asked = time.monotonic()
    alice.cancel(long["jobID"])
    final = alice.wait(long["jobID"], poll_s=0.1, timeout_s=30)
    assert final["status"] == "dismissed"
    assert time.monotonic() - asked < 5.0
    kept = alice.results(long["jobID"])
    assert kept["summary"]["status"] == "cancelled" and kept["summary"]["steps"] > 0

    # Another user sees none of it.
    bob = celery_server.client(celery_server.other)
    assert bob.query()["total"] == 0
    assert bob.http.get(f"/jobs/{first['jobID']}").status_code == 404
    assert bob.http.get(f"/jobs/{first['jobID']}/results/result.h5").status_code == 404
    assert bob.http.delete(f"/jobs/{first['jobID']}").status_code == 404


#: A job of ~20 s in three stages: deposit, compress, unload (the tiny run of tests/test_protocol.py,
#: with its fast wall).
STAGED = {**TINY_MAT, "protocol": [{"kind": "deposit"},
                                   {"kind": "compress", "target_pressure": 3e4, "strain_increment": 0.02,
                                    "wall_speed": 0.5},
                                   {"kind": "unload", "strain_increment": 0.02, "wall_speed": 0.5}],
          "numerics": {"quasi_static": {"max_relax_steps": 20000}}, "outputs": {"plots": False}}


def _start_worker(server, log=None, concurrency=1, **env):
    err = open(log, "w") if log else subprocess.DEVNULL
    return subprocess.Popen([sys.executable, "-m", "service.cli", "worker", "--concurrency", str(concurrency)],
                            env={**server.env, **env}, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err,
                            start_new_session=True)


def _wait_until_ready(log, timeout_s=120):
    deadline = time.monotonic() + timeout_s
    while " ready." not in Path(log).read_text():
        assert time.monotonic() < deadline, Path(log).read_text()[-2000:]
        time.sleep(0.1)


def _stop_all(workers, server):
    for w in workers:
        if w.poll() is None:
            os.killpg(w.pid, signal.SIGTERM)
            try:
                w.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(w.pid, signal.SIGKILL)
    if server is not None:
        server.stop()


def _wait_for_stage(client, job, prefix, timeout_s=240):
    deadline = time.monotonic() + timeout_s
    while not (client.status(job)["stage"] or "").startswith(prefix):
        assert time.monotonic() < deadline, client.status(job)
        time.sleep(0.2)


def _assert_same_as_uninterrupted(client, job, tmp_path, spec=STAGED):
    from engine.results import read_state
    from engine.runner import run_spec
    from engine.spec import Spec

    path = client.download(job, str(tmp_path / f"{job}.h5"))
    whole = run_spec(Spec.model_validate(spec))
    with h5py.File(path) as f:
        state = read_state(f["state"])
    assert np.array_equal(state["particles/position"], whole.sim.particles.position)


def test_the_broker_keeps_its_queue_under_the_key_prefix(tmp_path):
    """FIBREDEM_BROKER_KEY_PREFIX (kombu's global_keyprefix): a job submitted through a server with a
    prefix waits in Redis under the prefixed queue key, where only workers with the same prefix look;
    the plain queue key stays empty. Each test's server has its own prefix (_celery_server)."""
    import redis

    prefix = f"fibredem-test-{uuid.uuid4().hex}:"
    r = redis.Redis.from_url(REDIS)
    server = _celery_server(tmp_path, FIBREDEM_BROKER_KEY_PREFIX=prefix)
    try:
        before = r.llen("fibredem")
        job = server.client().submit(FAST)["jobID"]
        deadline = time.monotonic() + 30
        while r.llen(prefix + "fibredem") == 0:
            assert time.monotonic() < deadline, r.keys(prefix + "*")
            time.sleep(0.1)
        (message,) = r.lrange(prefix + "fibredem", 0, -1)
        envelope = json.loads(message)
        body = envelope["body"]
        if envelope["properties"].get("body_encoding") == "base64":
            body = base64.b64decode(body).decode()
        assert json.loads(body)[0] == [job]                         # the task's arguments: the job id
        assert r.llen("fibredem") == before
    finally:
        server.stop()                                               # deletes the keys of its prefix


def test_a_job_whose_worker_was_killed_resumes_on_a_worker_already_running(tmp_path):
    """A worker killed outright in the middle of a job (SIGKILL: what a container stop past its grace
    period does) leaves the job running in the catalog and its message unacknowledged until Redis'
    visibility timeout, a day. A worker that was already running when that happened (so its start-up
    sweep saw nothing stale) requeues the job on its periodic sweep; it resumes from its checkpoint
    (saved every second here) and ends bitwise where an uninterrupted run ends. The killed attempt's
    result folder, which stayed as long as the job (2026-12-25), is removed when the job ends."""
    server = _celery_server(tmp_path, FIBREDEM_CHECKPOINT_EVERY_S="1", FIBREDEM_STALE_AFTER_S="3")
    spec = json.loads(json.dumps(STAGED))
    spec["protocol"][1]["strain_increment"] = 0.005                  # a longer job: ~20 s
    workers = []
    try:
        alice = server.client()
        job = alice.submit(spec)["jobID"]
        workers.append(_start_worker(server))
        deadline = time.monotonic() + 120
        while alice.status(job)["status"] != "running":
            assert time.monotonic() < deadline
            time.sleep(0.1)
        workers.append(_start_worker(server, log=tmp_path / "second.log"))
        _wait_until_ready(tmp_path / "second.log")                  # its start-up sweep found nothing
        running = alice.status(job)
        assert running["status"] == "running" and running["progress"] < 100.0, running
        os.killpg(workers[0].pid, signal.SIGKILL)
        workers[0].wait(timeout=20)
        killed = alice.status(job)
        assert killed["status"] == "running" and killed["attempts"] == 1
        done = alice.wait(job, poll_s=0.3, timeout_s=240)
        assert done["status"] == "successful", done["message"]
        assert done["attempts"] == 2
        _assert_same_as_uninterrupted(alice, job, tmp_path, spec)
        # What the killed attempt left (its result folder, a half-saved checkpoint) is gone with it.
        assert os.listdir(server.env["FIBREDEM_DATA_DIR"] + f"/jobs/{job}") == ["attempt-2"]
    finally:
        _stop_all(workers, server)


@pytest.mark.parametrize("concurrency", [1, 2], ids=["solo-pool", "prefork-pool"])
def test_a_worker_that_shuts_down_hands_its_job_on_at_a_checkpoint(tmp_path, concurrency):
    """SIGTERM (docker compose stop, a deploy: to the worker's main process only) in the middle of a
    job: the worker does not wait for the job to end; the job stops at its next increment,
    checkpoints there (no periodic checkpoint is due: the period is an hour), goes back to accepted
    without counting an attempt, and is queued again; the next worker ends it bitwise where an
    uninterrupted run ends. With the prefork pool the job runs in a child process, which learns of
    the shutdown through memory shared with the main process."""
    server = _celery_server(tmp_path, FIBREDEM_CHECKPOINT_EVERY_S="3600", FIBREDEM_SUSPEND_GRACE_S="120")
    workers = []
    try:
        alice = server.client()
        job = alice.submit(STAGED)["jobID"]
        workers.append(_start_worker(server, concurrency=concurrency))
        _wait_for_stage(alice, job, "2/3")
        asked = time.monotonic()
        workers[0].send_signal(signal.SIGTERM)
        workers[0].wait(timeout=100)
        assert time.monotonic() - asked < 60.0
        handed_on = alice.status(job)
        assert handed_on["status"] == "accepted" and handed_on["attempts"] == 0, handed_on
        assert "shut down" in handed_on["message"]
        with h5py.File(server.env["FIBREDEM_DATA_DIR"] + f"/jobs/{job}/checkpoint.h5") as f:
            assert f.attrs["stage_index"] == 1 and json.loads(f.attrs["stage_state"])["increment"] >= 1
        workers.append(_start_worker(server))
        done = alice.wait(job, poll_s=0.3, timeout_s=240)
        assert done["status"] == "successful", done["message"]
        assert done["attempts"] == 1
        _assert_same_as_uninterrupted(alice, job, tmp_path)
    finally:
        _stop_all(workers, server)


def _wait_for_log(log, text, timeout_s=120):
    deadline = time.monotonic() + timeout_s
    while text not in Path(log).read_text():
        assert time.monotonic() < deadline, Path(log).read_text()[-2000:]
        time.sleep(0.1)


def test_a_celery_worker_shares_the_cpus_out_among_its_pool_and_warns_of_too_many_threads(tmp_path):
    """A prefork worker of concurrency 2 with FIBREDEM_NUMBA_THREADS unset runs each job on half the
    host's CPUs (the result file's machine record); one set to put more busy threads on the host than
    it has CPUs says so in its log when it starts, with the value to set."""
    from worker.execute import available_cpus
    cpus = available_cpus()
    if cpus < 2:
        pytest.skip("one CPU: every job runs on one thread either way")
    server = _celery_server(tmp_path)
    workers = []
    try:
        over = tmp_path / "over.log"
        workers.append(_start_worker(server, log=over, concurrency=2, FIBREDEM_NUMBA_THREADS=str(cpus),
                                     NUMBA_NUM_THREADS=str(cpus)))
        _wait_for_log(over, f"2 jobs at once x {cpus} numba threads each (FIBREDEM_NUMBA_THREADS={cpus}) = "
                            f"{2 * cpus} busy threads on {cpus} CPUs")
        assert f"set FIBREDEM_NUMBA_THREADS to {cpus // 2} (or 0)" in over.read_text()
        _stop_all(workers[:1], server=None)
        shared = tmp_path / "shared.log"
        workers.append(_start_worker(server, log=shared, concurrency=2, NUMBA_NUM_THREADS=str(cpus)))
        _wait_until_ready(shared)
        alice = server.client()
        job = alice.submit(FAST)["jobID"]
        done = alice.wait(job, poll_s=0.3, timeout_s=240)
        assert done["status"] == "successful", done["message"]
        with h5py.File(alice.download(job, str(tmp_path / f"{job}.h5"))) as f:
            assert json.loads(f["parameters"].attrs["machine"])["numba_threads"] == cpus // 2
        assert "busy threads" not in shared.read_text()
    finally:
        _stop_all(workers, server)


def test_the_embedded_worker_suspends_its_job_on_shutdown_and_resumes_it_on_start(tmp_path):
    """A server stopped mid-job suspends it, and one started on the catalog resumes it to the result an
    uninterrupted run makes. A client that was waiting on the job rides out the restart: it polls the
    server again until it answers (Client.wait ended at the first restart with a transport error
    until 2026-12-25)."""
    import threading

    url = "sqlite:///" + str(tmp_path / "catalog.db")
    env = {"FIBREDEM_CHECKPOINT_EVERY_S": "3600"}
    server = Server(tmp_path, url, broker=None, auth=False, **env)
    waited = {}
    try:
        client = server.client()
        job = client.submit(STAGED)["jobID"]
        _wait_for_stage(client, job, "2/3")
        waiting = threading.Thread(target=lambda: waited.update(doc=server.client().wait(job, poll_s=0.3,
                                                                                         timeout_s=300)))
        waiting.start()
    finally:
        server.stop()
    assert [p.returncode for p in server.procs] in ([0], [-signal.SIGTERM])   # uvicorn re-raises it
    catalog = Catalog(url)
    with catalog.session() as s:
        from service.catalog import Job
        stopped = s.get(Job, job)
        assert stopped.status == "accepted" and stopped.attempts == 0, stopped.message
    server = Server(tmp_path, url, broker=None, auth=False, port=server.port, **env)
    try:
        client = server.client()
        waiting.join(timeout=300)
        done = waited["doc"]
        assert done["status"] == "successful" and done["attempts"] == 1, done["message"]
        _assert_same_as_uninterrupted(client, job, tmp_path)
    finally:
        server.stop()


def test_a_run_whose_job_was_claimed_again_stops_and_leaves_the_job_alone(tmp_path):
    """A worker that was only slow, not lost, finds its job requeued and claimed by another: it stops
    at its next progress report and writes nothing to the job (one job, one writer)."""
    import threading

    from worker.execute import claim, execute_job, take_lost_jobs

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False, progress_every_s=0.05)
    app = create_app(settings)
    catalog = app.state.catalog
    job = TestClient(app).post("/jobs", json={"spec": LONG}).json()["jobID"]
    outcome = {}
    runner = threading.Thread(target=lambda: outcome.update(status=execute_job(job, settings, catalog)))
    runner.start()
    deadline = time.monotonic() + 120
    while True:
        with catalog.session() as s:
            from service.catalog import Job
            row = s.get(Job, job)
            if row.status == "running" and row.progress > 0:
                break
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert take_lost_jobs(catalog, stale_after_s=-1.0) == [job]       # taken as lost while it runs
    assert claim(catalog, job, max_attempts=3)[1] == 2                   # and claimed by another worker
    runner.join(timeout=30)
    assert outcome["status"] == "superseded"
    with catalog.session() as s:
        row = s.get(Job, job)
        assert row.status == "running" and row.attempts == 2 and row.finished is None


def test_a_run_that_loses_its_claim_after_its_last_report_cannot_overwrite_the_result(tmp_path, monkeypatch):
    """The other order of the race above: the slow run is past its last progress report when its job is
    taken as lost, claimed and run to the end by another worker; the slow run then writes its own
    complete result. It must not land over the result the catalog points at (whose sha256 is the
    download's ETag), and it leaves no file behind."""
    import hashlib

    import engine.runner
    from service.catalog import Job
    from worker.execute import attempt_dir, execute_job, take_lost_jobs

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False)
    app = create_app(settings)
    catalog = app.state.catalog
    job = TestClient(app).post("/jobs", json={"spec": FAST}).json()["jobID"]
    real_run_spec = engine.runner.run_spec
    second = {}

    def slow_run(spec, output=None, progress=None, **kw):
        if not second:          # the slow run (attempt 1): its job is lost and done by another meanwhile
            second["status"] = "started"
            assert take_lost_jobs(catalog, stale_after_s=-1.0) == [job]
            second["status"] = execute_job(job, settings, catalog)
            return real_run_spec(spec, output=output, progress=None, **kw)    # past its last report
        return real_run_spec(spec, output=output, progress=progress, **kw)

    monkeypatch.setattr(engine.runner, "run_spec", slow_run)
    assert execute_job(job, settings, catalog) == "superseded"
    assert second["status"] == "successful"
    with catalog.session() as s:
        row = s.get(Job, job)
        assert row.status == "successful" and row.attempts == 2
        assert row.result_path == os.path.join(attempt_dir(settings, job, 2), "result.h5")
        with open(row.result_path, "rb") as f:
            assert hashlib.sha256(f.read()).hexdigest() == row.result_sha256
    assert not os.path.exists(attempt_dir(settings, job, 1))
    assert not os.path.exists(os.path.join(settings.job_dir(job), "checkpoint.h5"))   # its late checkpoint too


def _execute_in_a_thread_to_stage(job, settings, catalog, prefix, timeout_s=240):
    """worker.execute.execute_job(job) in a thread, returned once the job's stage starts with ``prefix``:
    (the thread, a dict that gets the run's "status" when it ends)."""
    import threading

    from service.catalog import Job
    from worker.execute import execute_job

    ended = {}
    run = threading.Thread(target=lambda: ended.update(status=execute_job(job, settings, catalog)))
    run.start()
    deadline = time.monotonic() + timeout_s
    while True:
        with catalog.session() as s:
            stage = s.get(Job, job).stage or ""
        if stage.startswith(prefix):
            return run, ended
        assert time.monotonic() < deadline and run.is_alive(), stage
        time.sleep(0.05)


def test_a_run_goes_on_through_a_catalog_outage_and_reports_once_it_is_back(tmp_path, caplog):
    """The catalog (PostgreSQL) refuses every connection (ALLOW_CONNECTIONS false, its sessions
    terminated) from the second of a job's three stages until after its run has ended: a progress
    report that could not reach it raised out of the run, which stopped as an internal error
    (2026-12-25). The reports are skipped, the run goes on to its end, and its outcome is recorded
    once the catalog is back: successful, with its result. The loss and the return are said once."""
    from service.catalog import Job

    if not _postgres_available():
        pytest.fail(f"PostgreSQL is not reachable at {POSTGRES} (.ci/run starts it)")
    url = _fresh_postgres()
    name = url.rsplit("/", 1)[1]
    settings = Settings(data_dir=str(tmp_path / "data"), database_url=url, auth=False, progress_every_s=0.05)
    app = create_app(settings)
    catalog = app.state.catalog
    job = TestClient(app).post("/jobs", json={"spec": STAGED}).json()["jobID"]
    run, ended = _execute_in_a_thread_to_stage(job, settings, catalog, "2/3")
    deadline = time.monotonic() + 240
    # Away from the second stage's start until the run has written its result file and is recording
    # its outcome, and a second more.
    result_file = tmp_path / "data" / "jobs" / job / "attempt-1" / "result.h5"
    try:
        _admin_statement(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false')
        _admin_statement(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'")
        while not result_file.exists():
            assert time.monotonic() < deadline and run.is_alive(), "the run ended during the outage"
            time.sleep(0.05)
        time.sleep(1.0)
        assert run.is_alive()                       # waiting for the catalog to record its outcome
    finally:
        _admin_statement(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
    run.join(timeout=300)
    assert ended.get("status") == "successful", ended
    said = [r.getMessage() for r in caplog.records if r.name == "worker.execute"]
    assert len(said) == 3, said                               # once each, not once a report
    assert "the catalog cannot be reached" in said[0] and "the run goes on" in said[0]
    assert "cannot be reached to record the run's outcome" in said[1] and "outcome recorded after" in said[2]
    with catalog.session() as s:
        row = s.get(Job, job)
        assert row.status == "successful" and row.attempts == 1 and row.progress == 100.0
        assert row.result_path and os.path.exists(row.result_path) and row.result_sha256
    catalog.engine.dispose()


def test_a_run_whose_job_was_removed_stops_and_leaves_nothing(tmp_path):
    """A job is removed from the catalog while it runs (the API takes back the jobs a queue refused,
    and one handed on before the refusal may have started: service.app's queue). Its run read the
    missing row as a job and raised AttributeError at its next report (2026-12-25); it stops at that
    report as superseded and removes its attempt's folder and checkpoint."""
    from service.catalog import Job
    from worker.execute import attempt_dir

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False, progress_every_s=0.05)
    app = create_app(settings)
    catalog = app.state.catalog
    job = TestClient(app).post("/jobs", json={"spec": STAGED}).json()["jobID"]
    run, ended = _execute_in_a_thread_to_stage(job, settings, catalog, "2/3")
    with catalog.session() as s, s.begin():
        s.delete(s.get(Job, job))
    run.join(timeout=240)
    assert ended.get("status") == "superseded", ended
    assert not os.path.exists(attempt_dir(settings, job, 1))
    assert not os.path.exists(os.path.join(settings.job_dir(job), "checkpoint.h5"))


def test_a_job_whose_result_the_disk_refuses_fails_saying_why_and_leaves_no_part_file(tmp_path, monkeypatch):
    """The server's disk fills as a job writes its result file (ENOSPC half way through the write; the
    checkpoint saves before it go through). The job failed as "internal error: OSError(28, ...)" with
    HDF5's message and a traceback, and the worker re-raised it as a bug (2026-12-25). It fails
    saying which file and why, with no traceback; nothing is left under result.h5 and no temporary
    beside it."""
    import errno

    import engine.results
    from service.catalog import Job
    from worker.execute import attempt_dir, execute_job

    real = engine.results._write_hdf5

    def disk_full_at_the_result(tmp, fill):
        real(tmp, fill)
        if os.path.basename(os.path.dirname(tmp)) == "attempt-1":      # the result, not the checkpoint
            with open(tmp, "r+b") as half:
                half.truncate(os.path.getsize(tmp) // 2)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(engine.results, "_write_hdf5", disk_full_at_the_result)
    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False)
    app = create_app(settings)
    job = TestClient(app).post("/jobs", json={"spec": FAST}).json()["jobID"]
    assert execute_job(job, settings, app.state.catalog) == "failed"
    with app.state.catalog.session() as s:
        row = s.get(Job, job)
        assert row.status == "failed" and row.result_path is None
        assert row.message.startswith("the server could not write the run's result.h5: No space left on "
                                      "device; the job's checkpoint on the server holds the run"), row.message
    assert os.listdir(attempt_dir(settings, job, 1)) == []
    assert os.path.exists(os.path.join(settings.job_dir(job), "checkpoint.h5"))


def test_a_job_whose_result_the_disk_refused_resumes_from_its_checkpoint_once_there_is_space(tmp_path,
                                                                                            monkeypatch):
    """A job whose result file the disk refused (ENOSPC) kept its checkpoint, and its message said so,
    but nothing could use it: the owner could only submit the spec again and compute it all again
    (2026-12-25). POST /jobs/{id}/resume queues it again; a worker resumes it from the checkpoint,
    which holds the run's end, computes no step again, and writes that state as its result (that a
    resumed run ends bitwise as an uninterrupted one: test_determinism). The endpoint refuses
    (409, saying why) a job that has not failed and a failed job with no checkpoint, and a job of
    another user does not exist for it (404)."""
    import errno

    import engine.results
    from engine.results import read_state
    from service.catalog import Job
    from worker.execute import attempt_dir, execute_job

    real = engine.results._write_hdf5

    def disk_full_at_the_result(tmp, fill):
        if os.path.basename(os.path.dirname(tmp)) == "attempt-1":      # the result, not the checkpoint
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(tmp, fill)
    monkeypatch.setattr(engine.results, "_write_hdf5", disk_full_at_the_result)
    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False)
    app = create_app(settings)
    client = TestClient(app)
    job = client.post("/jobs", json={"spec": FAST}).json()["jobID"]
    answer = client.post(f"/jobs/{job}/resume")
    assert answer.status_code == 409 and answer.json()["detail"] == (
        f"job {job} is accepted: only a failed job can be resumed")
    assert execute_job(job, settings, app.state.catalog) == "failed"
    message = client.get(f"/jobs/{job}").json()["message"]
    assert message == ("the server could not write the run's result.h5: No space left on device; the job's "
                       "checkpoint on the server holds the run up to its last save: once there is space, "
                       f"POST /jobs/{job}/resume resumes it from there and writes the result"), message

    monkeypatch.undo()                                              # space again
    loaded_at = []
    load_checkpoint = engine.results.load_checkpoint

    def load_and_note_the_step(path, spec, runner):
        load_checkpoint(path, spec, runner)
        loaded_at.append(runner.sim.step)
    monkeypatch.setattr(engine.results, "load_checkpoint", load_and_note_the_step)
    with h5py.File(os.path.join(settings.job_dir(job), "checkpoint.h5")) as f:
        kept = read_state(f["state"])["particles/position"]
    assert client.post("/jobs/nosuchjob/resume").status_code == 404
    resumed = client.post(f"/jobs/{job}/resume")
    assert resumed.status_code == 200, resumed.text
    assert resumed.json()["status"] == "accepted"
    assert resumed.json()["message"] == "resumed by its owner: a worker resumes it from its checkpoint"
    again = client.post(f"/jobs/{job}/resume")
    assert again.status_code == 409 and "is accepted" in again.json()["detail"]
    assert execute_job(job, settings, app.state.catalog) == "successful"
    with app.state.catalog.session() as s:
        row = s.get(Job, job)
        assert row.status == "successful" and row.attempts == 1 and row.finished is not None
        assert row.result_path == os.path.join(attempt_dir(settings, job, 1), "result.h5")
    assert loaded_at == [row.summary["steps"]]                      # resumed at the end: no step again
    assert os.listdir(settings.job_dir(job)) == ["attempt-1"]        # the checkpoint went with the end
    with h5py.File(row.result_path) as f:
        assert np.array_equal(read_state(f["state"])["particles/position"], kept)

    # A failed job with no checkpoint (every save refused too) has nothing to resume from.
    job = client.post("/jobs", json={"spec": SHORT}).json()["jobID"]
    monkeypatch.setattr(engine.results, "_write_hdf5",
                        lambda tmp, fill: (_ for _ in ()).throw(OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))))
    assert execute_job(job, settings, app.state.catalog) == "failed"
    message = client.get(f"/jobs/{job}").json()["message"]
    assert message.endswith("no checkpoint of the run could be saved either: the job can be submitted again "
                            "once there is space"), message
    answer = client.post(f"/jobs/{job}/resume")
    assert answer.status_code == 409 and answer.json()["detail"] == (
        f"job {job} failed with no checkpoint kept on the server, so there is nothing to resume from: "
        "submit its spec again")


def test_resuming_a_failed_job_counts_against_the_quota_and_a_refusing_queue_leaves_it_failed(tmp_path,
                                                                                             monkeypatch):
    """POST /jobs/{id}/resume puts a job back in the queue, so it counts against the owner's quota as
    a submission does (429 at the quota); a queue that cannot take it (503) leaves it failed as it
    was, with its checkpoint, to resume later; a cancel asked before it failed does not stop the run
    resumed after; and DELETE of such a job removes its checkpoint, which nothing would use after
    (it stayed as long as the job, 2026-12-25)."""
    import errno

    import engine.results
    from service.catalog import Job
    from worker.execute import execute_job

    real = engine.results._write_hdf5

    def disk_full_at_the_result(tmp, fill):
        if os.path.basename(os.path.dirname(tmp)) == "attempt-1":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(tmp, fill)
    monkeypatch.setattr(engine.results, "_write_hdf5", disk_full_at_the_result)
    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False, max_queued_per_user=1)
    app = create_app(settings)
    client = TestClient(app)
    job = client.post("/jobs", json={"spec": SHORT}).json()["jobID"]
    assert execute_job(job, settings, app.state.catalog) == "failed"
    checkpoint = os.path.join(settings.job_dir(job), "checkpoint.h5")
    failed = client.get(f"/jobs/{job}").json()
    assert os.path.exists(checkpoint)

    other = client.post("/jobs", json={"spec": SHORT}).json()["jobID"]     # the quota's one job
    api = Client("http://testserver")
    api.http = client                                                   # service.client over this app
    with pytest.raises(FibredemError) as refused:
        api.resume(job)
    assert refused.value.status == 429 and refused.value.detail == "1 jobs queued or running; the quota is 1"
    assert str(refused.value) == f"POST /jobs/{job}/resume: 429 1 jobs queued or running; the quota is 1"
    assert client.delete(f"/jobs/{other}").json()["status"] == "dismissed"

    def broker_down(job_id):
        raise ConnectionError("Error 111 connecting to 127.0.0.1:6379. Connection refused.")
    app.state.dispatch = broker_down
    answer = client.post(f"/jobs/{job}/resume")
    assert answer.status_code == 503 and answer.headers["Retry-After"] == "30"
    assert answer.json()["detail"] == ("the job queue cannot be reached (ConnectionError: Error 111 connecting "
                                       "to 127.0.0.1:6379. Connection refused.); the job stays failed with its "
                                       "checkpoint: resume it later")
    after = client.get(f"/jobs/{job}").json()
    assert {k: after[k] for k in ("status", "message", "finished")} == \
        {k: failed[k] for k in ("status", "message", "finished")}
    with app.state.catalog.session() as s:
        assert s.get(Job, job).attempts == 1
    assert execute_job(job, settings, app.state.catalog) == "failed"     # its task delivered again
    assert os.path.exists(checkpoint)

    # A cancel asked while it ran, before it failed, does not stop the run its owner resumes later
    # (a worker stops a run at its first report where the job has a cancel asked).
    with app.state.catalog.session() as s, s.begin():
        s.get(Job, job).cancel_requested = True
    app.state.dispatch = lambda job_id: None
    monkeypatch.undo()
    assert client.post(f"/jobs/{job}/resume").status_code == 200
    with app.state.catalog.session() as s:
        assert s.get(Job, job).cancel_requested is False
    assert execute_job(job, settings, app.state.catalog) == "successful"

    monkeypatch.setattr(engine.results, "_write_hdf5", disk_full_at_the_result)
    job = client.post("/jobs", json={"spec": SHORT}).json()["jobID"]
    assert execute_job(job, settings, app.state.catalog) == "failed"
    checkpoint = os.path.join(settings.job_dir(job), "checkpoint.h5")
    assert os.path.exists(checkpoint)
    assert client.delete(f"/jobs/{job}").json()["status"] == "dismissed"
    assert not os.path.exists(checkpoint)
    answer = client.post(f"/jobs/{job}/resume")
    assert answer.status_code == 409 and answer.json()["detail"] == (
        f"job {job} is dismissed: only a failed job can be resumed")


def test_a_job_that_fails_keeps_its_result_and_not_its_checkpoint(tmp_path):
    """A job stopped by the stability guard in its compression (numerics.max_overlap_ratio 0.02: a
    contact overlap of 0.0219 x radius at step 708,365), after its deposit's checkpoint: it fails with
    what it computed in its result file, and no job runs again once ended. It kept its checkpoint
    too, the size of its whole state, for as long as the job was kept (2026-12-25); it is removed."""
    from service.catalog import Job
    from worker.execute import execute_job

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False)
    app = create_app(settings)
    spec = json.loads(json.dumps(STAGED))
    spec.setdefault("numerics", {})["max_overlap_ratio"] = 0.02
    job = TestClient(app).post("/jobs", json={"spec": spec}).json()["jobID"]
    assert execute_job(job, settings, app.state.catalog) == "failed"
    with app.state.catalog.session() as s:
        row = s.get(Job, job)
        assert row.message.startswith("stability guard tripped at step"), row.message
    with h5py.File(row.result_path) as f:
        summary = json.loads(f["summary"].attrs["json"])
    assert summary["status"] == "failed" and [st["kind"] for st in summary["stages"]] == ["deposit", "compress"]
    assert os.listdir(settings.job_dir(job)) == ["attempt-1"]


def test_a_job_stopped_by_a_bug_tells_its_owner_what_and_keeps_the_traceback_in_the_log(tmp_path, monkeypatch):
    """A bug in the engine (here: the run's summary raising KeyError) fails the job, and the worker
    raises it on for its log. The job's message, which its owner reads over the API, held five frames
    of traceback naming the server's files and code (2026-12-25); it says the error in one line and
    that the worker's log has the traceback."""
    import engine.runner
    from service.catalog import Job
    from worker.execute import execute_job

    def broken_summary(*args, **kwargs):
        raise KeyError("stage_results")
    monkeypatch.setattr(engine.runner, "summary_of", broken_summary)
    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False)
    app = create_app(settings)
    client = TestClient(app)
    job = client.post("/jobs", json={"spec": FAST}).json()["jobID"]
    with pytest.raises(KeyError, match="stage_results"):
        execute_job(job, settings, app.state.catalog)
    document = client.get(f"/jobs/{job}").json()
    assert document["status"] == "failed"
    assert document["message"] == ("internal error: KeyError: 'stage_results' (the worker's log has its traceback); "
                                   f"its checkpoint is kept, and POST /jobs/{job}/resume tries again from it")
    with app.state.catalog.session() as s:
        assert "Traceback" not in s.get(Job, job).message and ".py" not in s.get(Job, job).message


def test_a_job_given_up_after_its_attempts_keeps_nothing_and_is_not_resumed(tmp_path):
    """A job whose worker was lost at each of FIBREDEM_MAX_ATTEMPTS attempts is failed as given up; it
    kept its checkpoint, the folders of its attempts and a half-saved checkpoint's temporary for as
    long as the job (2026-12-25), though nothing could run it again. They are removed, and POST
    /jobs/{id}/resume refuses it (409): an attempt number of a worker that was only slow is never
    handed out again."""
    from engine.runner import run_spec
    from engine.spec import Spec
    from service.catalog import Job
    from worker.execute import claim, execute_job, take_lost_jobs

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False, max_attempts=2)
    app = create_app(settings)
    client = TestClient(app)
    job = client.post("/jobs", json={"spec": SHORT}).json()["jobID"]
    job_dir = settings.job_dir(job)
    for attempt in (1, 2):                       # each attempt's worker killed after a checkpoint save
        assert claim(app.state.catalog, job, settings.max_attempts, resumable=attempt > 1)[1] == attempt
        os.makedirs(os.path.join(job_dir, f"attempt-{attempt}"))
        run_spec(Spec.model_validate(SHORT), checkpoint=os.path.join(job_dir, "checkpoint.h5"))
        assert take_lost_jobs(app.state.catalog, stale_after_s=-1.0) == [job]
    Path(job_dir, ".tmp-checkpoint.h5.1a2b").write_bytes(b"half")
    assert execute_job(job, settings, app.state.catalog) == "failed"
    with app.state.catalog.session() as s:
        assert s.get(Job, job).message == "gave up after 2 attempts (the worker was lost each time)"
    assert os.listdir(job_dir) == []
    answer = client.post(f"/jobs/{job}/resume")
    assert answer.status_code == 409 and answer.json()["detail"] == (
        f"job {job} gave up after 2 attempts, its worker lost each time: submit its spec again")


def test_a_job_refused_by_the_engine_keeps_no_checkpoint_to_resume(tmp_path, monkeypatch):
    """A ValueError out of the run (the engine refusing what the spec asks, after its first stage saved
    a checkpoint: here raised where the run is summed up) fails the job, and the same run would fail
    the same way: its checkpoint is removed, as any ended job's, where it stayed (2026-12-25), and
    POST /jobs/{id}/resume says there is nothing to resume from."""
    import engine.runner
    from worker.execute import execute_job

    def refusing_summary(*args, **kwargs):
        raise ValueError("fibres.length: 0.2 m is longer than the box allows")
    monkeypatch.setattr(engine.runner, "summary_of", refusing_summary)
    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False)
    app = create_app(settings)
    client = TestClient(app)
    job = client.post("/jobs", json={"spec": SHORT}).json()["jobID"]
    assert execute_job(job, settings, app.state.catalog) == "failed"
    assert client.get(f"/jobs/{job}").json()["message"] == (
        "ValueError: fibres.length: 0.2 m is longer than the box allows")
    assert not os.path.exists(os.path.join(settings.job_dir(job), "checkpoint.h5"))
    assert client.post(f"/jobs/{job}/resume").status_code == 409


def test_a_job_that_sets_up_or_writes_says_so_in_its_message_without_moving_its_progress(tmp_path,
                                                                                          monkeypatch):
    """Building a thesis-size network and setting it up takes seconds, and minutes where the worker
    compiles its kernels first; the job's message says what it is doing meanwhile, and its progress
    and ETA stay as they were. Seen from the catalog while the real run builds its scene and writes its
    result file."""
    import engine.results
    import engine.runner
    from service.catalog import Job
    from worker.execute import execute_job

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False)
    app = create_app(settings)
    catalog = app.state.catalog
    job = TestClient(app).post("/jobs", json={"spec": FAST}).json()["jobID"]
    seen = {}

    def row_while(name, real):
        def wrapped(*args, **kwargs):
            with catalog.session() as s:
                row = s.get(Job, job)
                seen[name] = (row.status, row.message, row.progress, row.eta_s)
            return real(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(engine.runner, "build_scene", row_while("building", engine.runner.build_scene))
    monkeypatch.setattr(engine.results, "write_result", row_while("writing", engine.results.write_result))
    assert execute_job(job, settings, catalog) == "successful"
    assert seen["building"][0] == "running"
    assert seen["building"][1].removesuffix(f" ({engine.runner.FIRST_RUN_BRIEF})") == \
        "building the network: placing 24 fibres"
    assert seen["building"][2] in (None, 0.0) and seen["building"][3] is None
    assert seen["writing"][:3] == ("running", "writing the result file result.h5", 100.0)


def test_a_suspended_job_that_is_cancelled_keeps_what_its_checkpoint_holds(tmp_path):
    """Cancelling a job while it waits, suspended, for a worker: the worker that takes it writes the
    rows its checkpoint holds as the job's result (status dismissed), rather than dropping them."""
    from worker.execute import execute_job

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False, checkpoint_every_s=3600.0)
    app = create_app(settings)
    client = TestClient(app)
    job = client.post("/jobs", json={"spec": STAGED}).json()["jobID"]
    at_compression = {"seen": False}

    def suspend():
        with app.state.catalog.session() as s:
            from service.catalog import Job
            at_compression["seen"] = (s.get(Job, job).stage or "").startswith("2/3")
        return at_compression["seen"]

    assert execute_job(job, settings, app.state.catalog, suspend=suspend) == "suspended"
    waiting = client.get(f"/jobs/{job}").json()
    assert waiting["status"] == "accepted"
    assert client.delete(f"/jobs/{job}").json()["status"] == "accepted"
    assert execute_job(job, settings, app.state.catalog) == "dismissed"
    results = client.get(f"/jobs/{job}/results").json()
    assert results["summary"]["status"] == "cancelled"
    assert results["summary"]["stages"][0]["kind"] == "deposit" and results["summary"]["settled_svf"] > 0


def test_embedded_end_to_end_with_range_download(tmp_path):
    server = Server(tmp_path, "sqlite:///" + str(tmp_path / "catalog.db"), broker=None, auth=False)
    try:
        client = server.client()
        job = client.submit(FAST)
        with pytest.raises(FibredemError, match=r"result.h5: 409 job \w+ has no result file yet") as refused:
            client.download(job["jobID"], str(tmp_path / "early.h5"))       # (httpx's ResponseNotRead before)
        assert refused.value.status == 409 and not list(tmp_path.glob("early.h5*"))
        with pytest.raises(FibredemError, match=r"404 no job nope"):
            client.download("nope", str(tmp_path / "early.h5"))
        again = client.submit(FAST, idempotency_key="k1")
        assert client.submit(FAST, idempotency_key="k1")["jobID"] == again["jobID"]
        assert client.wait(job["jobID"], poll_s=0.2, timeout_s=300)["status"] == "successful"
        r = client.http.get(f"/jobs/{job['jobID']}/results/result.h5")
        whole = r.content
        assert r.headers["content-length"] == str(len(whole))
        etag = r.headers["etag"]
        part = client.http.get(f"/jobs/{job['jobID']}/results/result.h5", headers={"Range": "bytes=100-199"})
        assert part.status_code == 206 and part.content == whole[100:200]
        assert part.headers["content-range"] == f"bytes 100-199/{len(whole)}"
        assert client.http.get(f"/jobs/{job['jobID']}/results/result.h5",
                               headers={"If-None-Match": etag}).status_code == 304
        csv_text = client.http.get(f"/jobs/{job['jobID']}/results/curves", params={"format": "csv"}).text
        assert csv_text.splitlines()[0].startswith("stage,increment,step")
    finally:
        server.stop()


def test_jobs_run_at_once_share_the_host_s_cpus_out_among_them(tmp_path):
    """FIBREDEM_NUMBA_THREADS unset (0): each of two embedded job threads runs its job on half the
    host's CPUs, as the result file's machine record shows, where each took all of them before (twice
    as many busy threads as CPUs: every job several times slower, worker.execute)."""
    from worker.execute import available_cpus
    cpus = available_cpus()
    if cpus < 2:
        pytest.skip("one CPU: every job runs on one thread either way")
    env = {"FIBREDEM_EMBEDDED_WORKERS": "2", "NUMBA_NUM_THREADS": str(cpus), "FIBREDEM_NUMBA_THREADS": "0"}
    server = Server(tmp_path, "sqlite:///" + str(tmp_path / "catalog.db"), broker=None, auth=False, **env)
    try:
        client = server.client()
        jobs = [client.submit({**FAST, "seed": seed})["jobID"] for seed in (1, 2)]
        for job in jobs:
            done = client.wait(job, poll_s=0.2, timeout_s=300)
            assert done["status"] == "successful", done["message"]
            with h5py.File(client.download(job, str(tmp_path / f"{job}.h5"))) as f:
                machine = json.loads(f["parameters"].attrs["machine"])
            assert machine["numba_threads"] == cpus // 2
    finally:
        server.stop()


@pytest.fixture
def api(database_url, tmp_path):
    settings = Settings(data_dir=str(tmp_path / "data"), database_url=database_url, broker_url="",
                        max_queued_per_user=2, max_body_bytes=200_000, max_spheres=5000)
    app = create_app(settings)      # no dispatcher: jobs stay accepted, which is what these tests need
    catalog = app.state.catalog
    tokens = {"alice": catalog.add_user("alice"), "bob": catalog.add_user("bob")}
    client = TestClient(app)
    return client, tokens


def _auth(token):
    return {"Authorization": f"Bearer {token}"}


def test_errors_name_the_field_and_the_limit(api):
    client, tokens = api
    h = _auth(tokens["alice"])
    bad = json.loads(json.dumps(FAST))
    bad["material"]["diameter"] = -1.0
    r = client.post("/jobs", json={"spec": bad}, headers=h)
    assert r.status_code == 422
    detail = r.json()["detail"][0]
    assert detail["loc"][-2:] == ["material", "diameter"] and "greater than 0" in detail["msg"]
    assert detail["input"] == -1.0
    big = json.loads(json.dumps(FAST))
    big["network"]["fibres"]["count"] = 10_000
    r = client.post("/jobs", json={"spec": big}, headers=h)
    assert r.status_code == 422 and "limit of 5000" in r.json()["detail"][0]["msg"]
    assert client.post("/jobs", content=b"{not json", headers={**h, "content-type": "application/json"}
                       ).status_code == 422
    huge = {"spec": FAST, "tags": ["x" * 300_000]}
    assert client.post("/jobs", json=huge, headers=h).status_code == 413
    assert client.post("/jobs", json={"spec": FAST}).status_code == 401
    assert client.post("/jobs", json={"spec": FAST}, headers=_auth("nope")).status_code == 401
    assert client.get("/jobs", params={"metric": "bogus:1:2"}, headers=h).status_code == 422
    assert client.get("/jobs", params={"sort": "password"}, headers=h).status_code == 422
    # Non-finite bounds: NaN orders above every number in PostgreSQL and as NULL in SQLite.
    for params in ({"metric": "unloaded_svf:nan:"}, {"metric": "unloaded_svf::inf"}, {"fibre_length_min": "nan"},
                   {"fibre_length_max": "-inf"}):
        r = client.get("/jobs", params=params, headers=h)
        assert r.status_code == 422 and "finite" in r.json()["detail"][0]["msg"], (params, r.text)
    assert client.get("/jobs", params={"metric": "unloaded_svf:0.1:"}, headers=h).status_code == 200
    # Numbers the database cannot hold, and times UTC cannot: each answered 500 until 2026-12-25.
    for params, words in (({"offset": 2**63}, "less than or equal to 9223372036854775807"),
                          ({"fibre_count": 10**20}, "less than or equal to 9223372036854775807"),
                          ({"spheres_min": 10**20}, "less than or equal to 9223372036854775807"),
                          ({"spheres_max": -10**20}, "greater than or equal to 0"),
                          ({"created_after": "0001-01-01T00:00:00+14:00"}, "0001-01-01 to 9999-12-31"),
                          ({"created_before": "9999-12-31T23:59:59-01:00"}, "0001-01-01 to 9999-12-31")):
        r = client.get("/jobs", params=params, headers=h)
        assert r.status_code == 422, (params, r.text)
        (detail,) = r.json()["detail"]
        assert detail["loc"] == ["query", *params] and words in detail["msg"], detail
    assert client.get("/jobs", params={"offset": 2**63 - 1, "spheres_min": 0}, headers=h).json()["jobs"] == []


def test_the_server_s_simulated_time_limit_holds_for_a_stage_in_steps_as_for_one_in_time(tmp_path):
    """FIBREDEM_MAX_SIMULATED_TIME_S bounds a run or hold stage's simulated time whether it is given as
    ``time`` or as ``steps``: until 2026-12-22 only ``time`` was checked, and 1e10 steps of 2e-9 s (20 s)
    passed a 10 s limit. With a fixed dt POST /jobs refuses it at the field; with an automatic dt the
    worker refuses it once dt is known, before compiling or running, and the job fails saying so."""
    from worker.execute import execute_job

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False, max_simulated_time_s=1e-4)
    app = create_app(settings)
    client = TestClient(app)
    in_time = {**LONG, "protocol": [{"kind": "run", "time": 2e-4}]}
    r = client.post("/jobs", json={"spec": in_time})
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == [{"loc": ["body", "spec", "protocol", 0, "time"], "input": 2e-4,
                                   "msg": "0.0002 s of simulated time is above this server's limit of 0.0001 s"}]
    fixed = {**LONG, "numerics": {**LONG["numerics"], "dt": 1e-9},
             "protocol": [{"kind": "hold", "time": 1e-5}, {"kind": "run", "steps": 100_001}]}
    r = client.post("/jobs", json={"spec": fixed})
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == [{"loc": ["body", "spec", "protocol", 1, "steps"], "input": 100_001,
                                   "msg": "100001 steps of dt = 1e-09 s are 0.000100001 s of simulated time, above "
                                          "this server's limit of 0.0001 s; at most 100000 steps"}]
    fixed["protocol"][1]["steps"] = 100_000
    assert client.post("/jobs", json={"spec": fixed}).status_code == 201
    r = client.post("/sweeps", json={"base": fixed, "parameters": {"protocol.1.steps": [1_000, 200_000]}})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "parameters", "protocol.1.steps", 1]
    assert r.json()["detail"][0]["msg"].endswith("at most 100000 steps (with {'protocol.1.steps': 200000})")
    automatic = {**LONG, "protocol": [{"kind": "run", "steps": 10**10}]}
    r = client.post("/jobs", json={"spec": automatic})
    assert r.status_code == 201, r.text
    job = r.json()["jobID"]
    assert execute_job(job, settings, app.state.catalog) == "failed"
    done = client.get(f"/jobs/{job}").json()
    assert done["status"] == "failed"
    assert done["message"].startswith("ValueError: protocol.0.steps: 10000000000 steps of dt = "), done["message"]
    assert "above this server's limit of 0.0001 s" in done["message"]


def test_a_worker_with_adaptive_threads_runs_its_job_so_and_computes_the_same_numbers(tmp_path):
    """FIBREDEM_ADAPTIVE_THREADS (Settings.adaptive_threads) reaches the job's run: its summary says the
    count was chosen as it went (engine.thread_count), and the job computes what the same job on a
    worker without it computes, bitwise (the count never changes a step's numbers)."""
    from worker.execute import execute_job

    summaries = {}
    for adaptive in (False, True):
        folder = tmp_path / str(adaptive)
        settings = Settings(data_dir=str(folder / "data"), database_url="sqlite:///" + str(folder / "c.db"),
                            auth=False, adaptive_threads=adaptive)
        app = create_app(settings)
        client = TestClient(app)
        job = client.post("/jobs", json={"spec": FAST}).json()["jobID"]
        assert execute_job(job, settings, app.state.catalog) == "successful"
        summaries[adaptive] = client.get(f"/jobs/{job}/results").json()["summary"]
    fixed, chosen = summaries[False], summaries[True]
    assert fixed["adaptive_threads"] is False and fixed["thread_switches"] == []
    assert chosen["adaptive_threads"] is True
    assert all(len(pair) == 2 for pair in chosen["thread_switches"])
    assert chosen["numba_threads"] == fixed["numba_threads"]          # the count it may use at most
    for key in ("steps", "settled_svf", "deposited_contacts_per_fibre"):
        assert chosen[key] == fixed[key], key


def test_a_job_reads_its_progress_by_its_owner_s_latest_job_of_the_same_spec(tmp_path, monkeypatch):
    """worker.execute.latest_same_run: of the owner's successful jobs, the latest that ran the same
    spec apart from its outputs (engine.progress.run_key, the catalog's column) on this engine version;
    never another user's, a failed one's, or one of another seed, network or protocol. And execute_job reads the
    job's progress by it (engine.progress.RunProgress, watched here as it is made); every later
    attempt of a job reads by what its first chose (worker.execute.earlier_progress), though a newer
    job of its spec finished since, until that job is gone."""
    import engine.progress
    from service.catalog import Job, now
    from worker.execute import earlier_progress, execute_job, latest_same_run

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False)
    app = create_app(settings)
    client = TestClient(app)
    catalog = app.state.catalog
    first = client.post("/jobs", json={"spec": FAST}).json()["jobID"]
    assert execute_job(first, settings, catalog) == "successful"
    second = client.post("/jobs", json={"spec": FAST}).json()["jobID"]
    with catalog.session() as s:
        spec_json, owner = s.get(Job, second).spec, s.get(Job, second).owner_id
        ran = s.get(Job, first).summary["stages"]
    expected = engine.progress.earlier_progress(spec_json, spec_json, ran, engine.__version__)
    assert expected is not None and earlier_progress(catalog, second, spec_json) == expected
    made = []

    class Watched(engine.progress.RunProgress):
        def __init__(self, n_stages, earlier=None):
            made.append(earlier)
            super().__init__(n_stages, earlier)

    monkeypatch.setattr(engine.progress, "RunProgress", Watched)
    assert execute_job(second, settings, catalog) == "successful"
    assert made == [expected]
    monkeypatch.undo()
    assert client.get(f"/jobs/{second}").json()["progress_read_by"] == first
    assert client.get(f"/jobs/{first}").json()["progress_read_by"] is None       # equal shares

    # Jobs recorded later, each in turn the latest: which of them a job of FAST is read by.
    def changed(block, key, value):
        spec = json.loads(json.dumps(spec_json))
        (spec[block] if block else spec)[key] = value
        return spec

    other_network = changed("network", "spawn_svf", spec_json["network"]["spawn_svf"] / 2)
    other_material = changed("material", "friction", 0.2)
    other_protocol = json.loads(json.dumps(spec_json))
    other_protocol["protocol"][0]["max_steps"] += 1
    other_seed = changed(None, "seed", spec_json["seed"] + 1)
    other_outputs = changed("outputs", "snapshot_every", 0)
    stranger = catalog.user_for_token(catalog.add_user("stranger")).id

    def recorded(steps, spec=spec_json, owner_id=owner, status="successful", version=engine.__version__):
        stages = [dict(ran[0], steps=steps, progress_steps=[steps] * engine.progress.PROFILE_LEVELS)]
        summary = {"stages": stages, "engine_version": version}
        with catalog.session() as s, s.begin():
            job = Job(owner_id=owner_id, spec=spec, status=status, summary=summary, finished=now())
            s.add(job)
            s.flush()
            return job.id

    def steps_read(job_spec=spec_json):
        earlier = latest_same_run(catalog, owner, job_spec, exclude_id=second)[1]
        return None if earlier is None else earlier[0]["steps"]

    for spec in (other_network, other_material, other_protocol, other_seed):
        recorded(10, spec=spec)
    recorded(13, status="failed")
    recorded(14, owner_id=stranger)
    assert steps_read() == ran[0]["steps"]           # still the first job's, older but the same spec
    assert steps_read(other_seed) == 10
    recorded(11, spec=other_outputs)                 # the same run, with fewer snapshots
    assert steps_read() == 11
    twelve = recorded(12)
    assert steps_read() == 12
    recorded(17, version="0.0.9")        # the same spec on another engine version, whose steps may differ
    assert steps_read() == 12
    assert steps_read(changed(None, "seed", spec_json["seed"] + 2)) is None     # a spec no job ran

    # A job's attempts: the first chooses (its choice is kept in the job), the later ones read by it.
    def attempt(job_id, job_spec=spec_json):
        earlier = earlier_progress(catalog, job_id, job_spec)
        return None if earlier is None else earlier[0]["steps"]

    def new_job(job_spec):
        with catalog.session() as s, s.begin():
            job = Job(owner_id=owner, spec=job_spec, status="running")
            s.add(job)
            s.flush()
            return job.id

    third, lone = new_job(spec_json), new_job(changed(None, "seed", spec_json["seed"] + 2))
    assert attempt(third) == 12 and attempt(lone, changed(None, "seed", spec_json["seed"] + 2)) is None
    recorded(15)
    recorded(16, spec=changed(None, "seed", spec_json["seed"] + 2))
    assert steps_read() == 15
    assert attempt(third) == 12                                  # as the first attempt read it
    assert attempt(lone, changed(None, "seed", spec_json["seed"] + 2)) is None     # equal shares, as before
    with catalog.session() as s, s.begin():
        assert s.get(Job, third).progress_read_by == twelve and s.get(Job, lone).progress_read_by == ""
        s.get(Job, twelve).status = "dismissed"                  # DELETE on a finished job: still read by
    assert attempt(third) == 12
    with catalog.session() as s, s.begin():
        s.delete(s.get(Job, twelve))
    assert attempt(third) == 15                                  # gone: chosen again, and kept
    with catalog.session() as s:
        assert s.get(Job, third).progress_read_by != twelve

    # Two attempts of one job choosing at once: the one whose choice lands second reads by the first's.
    import worker.execute
    fourth, lookup = new_job(spec_json), worker.execute.latest_same_run

    def raced(*args, **kwargs):
        found = lookup(*args, **kwargs)
        with catalog.session() as s, s.begin():
            s.get(Job, fourth).progress_read_by = ""      # the other attempt chose first: equal shares
        return found

    monkeypatch.setattr(worker.execute, "latest_same_run", raced)
    assert attempt(fourth) is None
    monkeypatch.undo()
    assert attempt(fourth) is None


def test_a_drawn_network_above_the_server_s_sphere_limit_fails_before_it_runs(tmp_path):
    """POST /jobs checks FIBREDEM_MAX_SPHERES against Spec.sphere_count, the expected count of a length
    distribution's draws (103 spheres here); the fibres drawn at seed 1 hold 109, which the worker
    refuses once it has built them, before compiling or running. GET /jobs shows, filters and sorts
    by a job's spheres: expected while it waits, as built once it has run; GET /jobs/{id} shows the
    same document as the listing, spheres and metrics included."""
    from worker.execute import execute_job

    settings = Settings(data_dir=str(tmp_path / "data"), database_url="sqlite:///" + str(tmp_path / "c.db"),
                        auth=False, max_spheres=105)
    app = create_app(settings)
    client = TestClient(app)
    spec = json.loads(json.dumps(FAST))
    spec["network"]["fibres"]["length"] = {"kind": "lognormal", "mean": 0.08e-3, "std": 0.02e-3, "max": 0.115e-3}
    spec["seed"] = 1
    r = client.post("/jobs", json={"spec": spec})
    assert r.status_code == 201, r.text
    assert execute_job(r.json()["jobID"], settings, app.state.catalog) == "failed"
    done = client.get(f"/jobs/{r.json()['jobID']}").json()
    assert done["message"] == ("ValueError: network: the network as built has 109 spheres, above this server's "
                               "limit of 105"), done["message"]
    spec["seed"] = 3                     # 99 spheres
    job = client.post("/jobs", json={"spec": spec}).json()["jobID"]

    def listed(**params):
        return {j["jobID"]: j for j in client.get("/jobs", params=params).json()["jobs"]}

    assert listed()[job]["spheres"] == 103 and listed()[job]["fibre_count"] == 24      # expected at submission
    assert client.get(f"/jobs/{job}").json()["spheres"] == 103
    assert execute_job(job, settings, app.state.catalog) == "successful"
    assert listed()[job]["spheres"] == 99                                               # as built
    alone = client.get(f"/jobs/{job}").json()        # a job reads the same alone as in the listing
    assert alone == listed()[job] and alone["spheres"] == 99 and alone["fibre_count"] == 24
    assert alone["metrics"]["settled_svf"] is not None and alone["fibre_length_m"] > 0
    assert list(listed(spheres_max=100)) == [job] and job not in listed(spheres_min=100)
    assert list(listed(sort="-spheres"))[-1] == job


def test_a_nan_and_a_check_across_fields_are_422s_at_their_field(api):
    """A NaN in a spec (Python's JSON reader takes it) is a 422 at its path with the input as the string
    'nan'; FastAPI's own handler answered 500, since the response's JSON writer refuses NaN. A check
    across fields (a model validator) is placed at the field it names, with that field's value only,
    on POST /jobs and on POST /sweeps; and replaying the key of a job whose stored spec a check added
    since refuses says so rather than failing."""
    from service.catalog import Job

    client, tokens = api
    h = {**_auth(tokens["alice"]), "content-type": "application/json"}
    nan = json.loads(json.dumps(FAST))
    nan["body"] = {"gravity": [0.0, 0.0, float("nan")]}
    r = client.post("/jobs", content=json.dumps({"spec": nan}).encode(), headers=h)
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == [{"loc": ["body", "spec", "body", "gravity", 2], "type": "finite_number",
                                   "msg": "Input should be a finite number", "input": "nan"}]
    inf = json.loads(json.dumps(FAST))
    inf["material"] = {"diameter": float("inf")}
    r = client.post("/jobs", content=json.dumps({"spec": inf}).encode(), headers=h)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-2:] == ["material", "diameter"]
    assert r.json()["detail"][0]["input"] == "inf"
    too_short = json.loads(json.dumps(FAST))
    too_short["network"]["fibres"]["length"]["value"] = 1e-6
    r = client.post("/jobs", json={"spec": too_short}, headers=h)
    assert r.status_code == 422
    assert r.json()["detail"] == [{"loc": ["body", "spec", "network", "fibres", "length", "value"], "type": "value_error",
                                   "msg": "1e-06 m is shorter than 2 spheres of D = 1.8e-05 m", "input": 1e-06}]
    r = client.post("/sweeps", json={"base": FAST, "parameters": {"body.gravity": [[0.0, 0.0, 200.0]]}}, headers=h)
    assert r.status_code == 422
    (detail,) = r.json()["detail"]
    assert detail["loc"] == ["body", "parameters", "body.gravity", 0] and detail["input"] == [0.0, 0.0, 200.0]
    assert "z component must be negative" in detail["msg"] and "(with {'body.gravity'" in detail["msg"]
    first = client.post("/jobs", json={"spec": FAST}, headers={**h, "Idempotency-Key": "before"})
    assert first.status_code == 201
    with client.app.state.catalog.session() as s, s.begin():
        job = s.get(Job, first.json()["jobID"])
        job.spec = {**job.spec, "box": {**job.spec["box"], "periodic": [True, True, True]}}
    replay = client.post("/jobs", json={"spec": FAST}, headers={**h, "Idempotency-Key": "before"})
    assert replay.status_code == 200 and replay.json()["jobID"] == first.json()["jobID"]
    (advice,) = replay.json()["advisories"]
    assert advice.startswith("this server's engine now refuses the job's spec: box.periodic: ")


def test_a_string_with_no_utf8_form_is_a_422_at_its_place_not_a_500(api):
    """JSON's "\\ud800" reads as a lone surrogate, which has no UTF-8 form. pydantic refuses it, but
    the answer that echoed it failed to encode and was a 500: in a tag, a spec's key, a union's kind,
    a sweep's parameter name (2026-12-25). Each is a 422 at its place, valid UTF-8, echoing the
    input as the escape that was sent; the server stores nothing and goes on serving."""
    client, tokens = api
    h = {**_auth(tokens["alice"]), "content-type": "application/json"}
    spec = json.dumps(FAST)
    kind = spec.replace('"kind": "generated"', '"kind": "\\ud800"')
    assert kind != spec
    for path, body, loc in (
            ("/jobs", '{"spec": %s, "tags": ["\\ud800"]}' % spec, ["body", "tags", 0]),
            ("/jobs", '{"spec": {"\\ud800": 1}}', ["body", "spec"]),
            ("/jobs", '{"spec": %s, "\\udfff": 1}' % spec, ["body"]),
            ("/jobs", '{"spec": %s}' % kind, ["body", "spec", "network", "kind"]),
            ("/sweeps", '{"base": %s, "parameters": {"material.\\ud800": [1, 2]}}' % spec, ["body", "base", "material"]),
            ("/sweeps", '{"base": %s, "parameters": {"network.kind": ["\\udbff"]}}' % spec,
             ["body", "parameters", "network.kind", 0])):
        r = client.post(path, content=body.encode(), headers=h)
        assert r.status_code == 422, (body[:80], r.status_code, r.text)
        r.content.decode("utf-8")                                   # valid UTF-8 throughout
        (detail,) = r.json()["detail"]
        assert detail["loc"] == loc, detail
    r = client.post("/jobs", content=b'{"spec": %s, "tags": ["\\ud800"]}' % spec.encode(), headers=h)
    assert b'"input":"\\ud800"' in r.content                      # the escape it was sent
    assert client.get("/jobs", headers=h).json()["total"] == 0
    assert client.post("/jobs", json={"spec": FAST, "tags": ["\U0001f600"]}, headers=h).status_code == 201
    assert client.get("/jobs", headers=h).json()["jobs"][0]["tags"] == ["\U0001f600"]   # a surrogate pair is a character


def test_a_job_s_times_are_utc_with_their_offset_and_filter_by_any_offset(api):
    """SQLite keeps no time zone: on it (the embedded default) GET /jobs/{id} wrote times without an
    offset where POST /jobs wrote "+00:00", and created_after=...+01:00 was compared as UTC, an hour
    late (2026-12-25). On either catalog a job reads the same times, in UTC with their offset, from
    POST, GET and the listing, and a bound in any offset (or none, taken as UTC) means that moment."""
    client, tokens = api
    h = _auth(tokens["alice"])
    posted = client.post("/jobs", json={"spec": FAST}, headers=h).json()
    got = client.get(f"/jobs/{posted['jobID']}", headers=h).json()
    (listed,) = client.get("/jobs", headers=h).json()["jobs"]
    for name in ("created", "updated"):
        assert posted[name] == got[name] == listed[name] and posted[name].endswith("+00:00"), name
    assert got["started"] is None and got["finished"] is None
    created = dt.datetime.fromisoformat(posted["created"])
    plus_one = dt.timezone(dt.timedelta(hours=1))
    minus_five = dt.timezone(dt.timedelta(hours=-5))

    def found(**bound):
        return client.get("/jobs", headers=h, params=bound).json()["total"] == 1

    for zone in (dt.timezone.utc, plus_one, minus_five):
        early, late = ((created + dt.timedelta(minutes=m)).astimezone(zone).isoformat() for m in (-30, 30))
        assert found(created_after=early) and not found(created_after=late), zone
        assert found(created_before=late) and not found(created_before=early), zone
    naive = (created - dt.timedelta(minutes=30)).replace(tzinfo=None).isoformat()
    assert found(created_after=naive) and not found(created_before=naive)


def test_fibredem_job_shows_cancels_and_resumes_a_job_saying_what_the_server_refused(tmp_path):
    """``fibredem job status|cancel|resume ID``: a job's status document, as GET /jobs/{id}, DELETE
    and POST /jobs/{id}/resume answer it, for a user at a shell, where the API alone could resume a
    failed job (2026-12-25). A refusal is one line with exit status 2: a job that has not failed
    cannot be resumed (409), another user's job does not exist (404)."""
    def job(*args, token):
        return subprocess.run([sys.executable, "-m", "service.cli", "job", *args, "--server", server.url,
                               "--token", token], env=server.env, cwd=ROOT, capture_output=True, text=True)

    server = Server(tmp_path, "sqlite:///" + str(tmp_path / "catalog.db"))
    try:
        job_id = server.client().submit(SHORT)["jobID"]
        assert server.client().wait(job_id, timeout_s=120)["status"] == "successful"
        status = job("status", job_id, token=server.token)
        resume = job("resume", job_id, token=server.token)
        not_bobs = job("cancel", job_id, token=server.other)
        cancel = job("cancel", job_id, token=server.token)
    finally:
        server.stop()
    assert status.returncode == 0, status.stderr
    assert json.loads(status.stdout)["status"] == "successful"
    assert status.stderr == f"job {job_id}: successful (completed)\n"
    assert resume.returncode == 2 and resume.stdout == ""
    assert resume.stderr == (f"fibredem: POST /jobs/{job_id}/resume: 409 job {job_id} is successful: only a "
                             "failed job can be resumed\n")
    assert not_bobs.returncode == 2 and not_bobs.stderr == f"fibredem: DELETE /jobs/{job_id}: 404 no job {job_id}\n"
    assert cancel.returncode == 0 and json.loads(cancel.stdout)["status"] == "dismissed", cancel.stderr


def test_fibredem_submit_says_what_the_server_refused_and_that_it_is_not_there(tmp_path):
    """``fibredem submit`` printed a traceback for a 422 (with the raw JSON body), for a server that is
    not running and for a missing spec file. Now: one line per refused field, placed as the API places
    it; one line naming the server it could not reach; exit status 2 each time. An -o whose folder
    cannot be made is refused the same way before anything is submitted."""
    def submit(*args, env=None):
        return subprocess.run([sys.executable, "-m", "service.cli", "submit", *args], env=env, cwd=ROOT,
                              capture_output=True, text=True)

    bad = json.loads(json.dumps(FAST))
    bad["network"]["fibres"]["length"]["value"] = 1e-6
    bad["protocol"] = [{"kind": "deposit", "max_steps": 0}]
    bad["network"]["fibres"]["count"] = 0
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    nan = {**FAST, "body": {"gravity": [0.0, 0.0, float("nan")]}}
    (tmp_path / "nan.json").write_text(json.dumps(nan))          # Python writes the token NaN
    (tmp_path / "good.json").write_text(json.dumps(FAST))
    server = Server(tmp_path, "sqlite:///" + str(tmp_path / "catalog.db"))
    try:
        r = submit(str(tmp_path / "bad.json"), "--server", server.url, "--token", server.token, env=server.env)
        not_json = submit(str(tmp_path / "nan.json"), "--server", server.url, "--token", server.token, env=server.env)
        # An -o that cannot be written is refused before the job is submitted, not after its wait.
        unwritable = tmp_path / "good.json" / "out.h5"
        no_folder = submit(str(tmp_path / "good.json"), "--wait", "-o", str(unwritable), "--server", server.url,
                           "--token", server.token, env=server.env)
        submitted = server.client().query()["total"]
    finally:
        server.stop()
    assert no_folder.returncode == 2 and submitted == 0, no_folder.stderr
    assert no_folder.stderr.strip() == f"-o: cannot make the folder {unwritable.parent}: File exists"
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.splitlines() == ["fibredem: POST /jobs: 422",
                                     "body.spec.network.fibres.count: Input should be greater than or equal to 1 (got 0)",
                                     "body.spec.protocol.0.max_steps: Input should be greater than or equal to 1 (got 0)"]
    # (The fibre length's check runs across fields, after the fields' own checks pass.)
    assert not_json.returncode == 2
    assert not_json.stderr.strip() == ("fibredem: spec.body.gravity.2: nan is not a number JSON can carry (a "
                                       "spec's numbers must be finite)")
    closed = f"http://127.0.0.1:{_free_port()}"
    r = submit(str(tmp_path / "good.json"), "--server", closed)
    assert r.returncode == 2 and r.stderr.startswith(f"fibredem: cannot reach the server at {closed}: "), r.stderr
    r = submit(str(tmp_path / "missing.json"))
    assert r.returncode == 2 and r.stderr.strip() == f"{tmp_path / 'missing.json'}: no such file"


def test_fibredem_submit_wait_on_a_job_cancelled_before_it_started_says_it_has_no_result(tmp_path):
    """``fibredem submit --wait -o`` on a job cancelled before any worker took it: it has no result
    file, and the download answered httpx's ResponseNotRead, a traceback (2026-12-25). Now one line
    says so, the job's document is printed, and the exit status is 3 as for a job that did not
    succeed. (No worker here: the job stays queued until cancelled.)"""
    server = _celery_server(tmp_path, worker=False)
    (tmp_path / "good.json").write_text(json.dumps(FAST))
    out = tmp_path / "out.h5"
    try:
        waiting = subprocess.Popen([sys.executable, "-m", "service.cli", "submit", str(tmp_path / "good.json"),
                                    "--wait", "-o", str(out), "--server", server.url, "--token", server.token],
                                   env=server.env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True)
        client = server.client()
        deadline = time.monotonic() + 60
        while not client.query()["jobs"]:
            assert time.monotonic() < deadline, "the job was not submitted"
            time.sleep(0.2)
        (job,) = client.query()["jobs"]
        assert client.cancel(job["jobID"])["status"] == "dismissed"
        stdout, stderr = waiting.communicate(timeout=60)
    finally:
        server.stop()
    assert waiting.returncode == 3 and "Traceback" not in stderr, stderr
    assert "no result file: the job is dismissed (cancelled before it started)" in stderr
    assert json.loads(stdout)["status"] == "dismissed" and not list(tmp_path.glob("out.h5*"))


def test_fibredem_submit_wait_whose_download_the_disk_refuses_says_where_the_result_still_is(tmp_path):
    """``fibredem submit --wait -o`` under a file-size limit (RLIMIT_FSIZE, which fails a write as a
    full disk does) smaller than the result: the download raised OSError, a traceback, and left
    ``out.h5.part`` behind (2026-12-25). Now one line names the file, the reason and the result's URL
    on the server, the exit status is 4, nothing is left beside ``out.h5``, and that URL serves the
    result."""
    import resource

    import httpx

    (tmp_path / "good.json").write_text(json.dumps(FAST))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    server = Server(tmp_path, "sqlite:///" + str(tmp_path / "catalog.db"))
    try:
        refused = subprocess.run(
            [sys.executable, "-m", "service.cli", "submit", str(tmp_path / "good.json"), "--wait",
             "-o", str(out_dir / "out.h5"), "--server", server.url, "--token", server.token],
            env=server.env, cwd=ROOT, capture_output=True, text=True, timeout=300,
            preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (10_000, 10_000)))
        assert refused.returncode == 4 and "Traceback" not in refused.stderr, refused.stderr
        (job,) = server.client().query()["jobs"]
        url = f"{server.url}/jobs/{job['jobID']}/results/result.h5"
        assert (f"-o: cannot write {out_dir / 'out.h5'}: File too large; the result stays on the server: "
                f"{url}") in refused.stderr, refused.stderr
        assert list(out_dir.iterdir()) == []
        fetched = httpx.get(url, headers=_auth(server.token))
        assert fetched.status_code == 200 and len(fetched.content) > 10_000
    finally:
        server.stop()


def test_a_sweep_is_counted_before_its_combinations_are_made(api):
    """20 parameters of 50 values each fit in a request's few kB and make 50^20 combinations, which the
    sweep made as a list before counting them (2026-12-25: a request that held a worker thread and its
    memory until it died). They are counted first and refused by the count; a parameter with no value
    makes no combination and is refused by name, where it made a sweep of no jobs."""
    client, tokens = api
    h = _auth(tokens["alice"])
    many = {f"p{k}": list(range(50)) for k in range(20)}
    r = client.post("/sweeps", json={"base": FAST, "parameters": many}, headers=h)
    assert r.status_code == 422, r.text
    (detail,) = r.json()["detail"]
    assert detail["loc"] == ["body", "parameters"] and detail["input"] == 50**20
    assert detail["msg"] == f"{50**20} combinations; at most 100"
    r = client.post("/sweeps", json={"base": FAST, "parameters": {"seed": [1, 2], "material.friction": []}},
                    headers=h)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "parameters", "material.friction"]
    assert "at least one value" in r.json()["detail"][0]["msg"]
    assert client.get("/jobs", headers=h).json()["total"] == 0
    r = client.post("/sweeps", json={"base": FAST, "parameters": {"seed": [1, 2]}}, headers=h)
    assert r.status_code == 201 and len(r.json()["jobs"]) == 2


def test_a_sweep_error_points_at_the_parameter_value_that_made_it(api):
    """A sweep's bad combination was reported at ["body", "base", ...], the base's field, where the
    user wrote the value in a parameter's list (2026-12-25: seed ["1", 2] was refused at body.base.seed,
    and a form marks a field the user never typed in). Now a value a parameter sets is refused at
    ["body", "parameters", name, index, ...]; a field of the base that no parameter sets stays at the
    base, and nothing is stored."""
    client, tokens = api
    h = _auth(tokens["alice"])

    def refused(base, parameters):
        r = client.post("/sweeps", json={"base": base, "parameters": parameters}, headers=h)
        assert r.status_code == 422, r.text
        return r.json()["detail"]

    (detail,) = refused(FAST, {"seed": ["1", 2]})
    assert detail["loc"] == ["body", "parameters", "seed", 0] and detail["input"] == "1"
    assert detail["msg"] == "Input should be a valid integer: write 1, not \"1\" (with {'seed': '1'})"
    (detail,) = refused(FAST, {"seed": [1, 2], "material.friction": [0.3, -1.0]})
    assert detail["loc"] == ["body", "parameters", "material.friction", 1] and detail["input"] == -1.0
    assert detail["msg"].endswith("(with {'seed': 1, 'material.friction': -1.0})")
    (detail,) = refused(FAST, {"material": [{"friction": 0.3}, {"friction": 11.0}]})
    assert detail["loc"] == ["body", "parameters", "material", 1, "friction"] and detail["input"] == 11.0
    bad_base = {**FAST, "material": {**FAST.get("material", {}), "friction": -1.0}}
    (detail,) = refused(bad_base, {"seed": [1, 2]})
    assert detail["loc"] == ["body", "base", "material", "friction"] and detail["input"] == -1.0
    (detail,) = refused(FAST, {"protocol.3.kind": ["relax"]})
    assert detail["loc"] == ["body", "parameters", "protocol.3.kind", 0] and "cannot set" in detail["msg"]
    assert client.get("/jobs", headers=h).json()["total"] == 0


def test_a_request_s_misspelt_key_names_the_closest_and_a_missing_one_echoes_nothing(api):
    """{"spce": ...} said only "Extra inputs are not permitted" at body.spce, and the "Field required"
    of the sweep's parameters echoed the whole body as its input (2026-12-25). An unknown key of a
    job's or a sweep's body names the closest key the request has; a missing key echoes nothing."""
    client, tokens = api
    h = _auth(tokens["alice"])
    cases = (("/jobs", {"spce": FAST}, ["body", "spce"], "'spec'"),
             ("/jobs", {"spec": FAST, "tag": ["x"]}, ["body", "tag"], "'tags'"),
             ("/sweeps", {"base": FAST, "parameter": {"seed": [1]}}, ["body", "parameter"], "'parameters'"),
             ("/sweeps", {"base": FAST, "parameters": {"seed": [1]}, "colour": 1}, ["body", "colour"], None))
    for path, body, loc, meant in cases:
        r = client.post(path, json=body, headers=h)
        assert r.status_code == 422, r.text
        errors = {tuple(e["loc"]): e for e in r.json()["detail"]}
        words = "Extra inputs are not permitted" + (f"; did you mean {meant}?" if meant else "")
        assert errors[tuple(loc)]["msg"] == words, errors
        for e in errors.values():
            if e["type"] == "missing":
                assert e["msg"] == "Field required" and e["input"] is None, e
    assert {tuple(e["loc"]) for e in client.post("/jobs", json={"spce": FAST}, headers=h).json()["detail"]} == \
        {("body", "spec"), ("body", "spce")}
    outer = FastAPI()                                   # the app mounted under a prefix says the same
    outer.mount("/api", client.app)
    r = TestClient(outer).post("/api/jobs", json={"spec": FAST, "tag": ["x"]}, headers=h)
    assert r.status_code == 422 and r.json()["detail"][0]["msg"].endswith("did you mean 'tags'?"), r.text
    assert client.get("/jobs", headers=h).json()["total"] == 0


def test_a_query_parameter_a_route_does_not_take_is_a_422_not_ignored(api):
    """FastAPI ignores a query parameter a route does not declare: GET /jobs?stauts=running answered
    alice's every job, the running one and the others, as if filtered (2026-12-25). Each unknown name
    is a 422 at ["query", name] naming the closest parameter, or those the route takes; the names the
    route takes still filter."""
    client, tokens = api
    h = _auth(tokens["alice"])
    assert client.post("/jobs", json={"spec": FAST, "tags": ["x"]}, headers=h).status_code == 201
    assert client.get("/jobs?status=running", headers=h).json()["total"] == 0
    r = client.get("/jobs?stauts=running", headers=h)
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == [{"loc": ["query", "stauts"], "input": "running",
                                   "msg": "not a query parameter of this route; did you mean 'status'?"}]
    r = client.get("/jobs?tag=x&zz=1&zz=2", headers=h)
    assert r.status_code == 422, r.text
    ((detail,),) = [r.json()["detail"]]
    assert detail["loc"] == ["query", "zz"] and detail["msg"].startswith(
        "not a query parameter of this route; it takes adhesion, created_after,")
    assert client.get("/jobs?tag=x&limit=5", headers=h).json()["total"] == 1
    job_id = client.get("/jobs", headers=h).json()["jobs"][0]["jobID"]
    r = client.get(f"/jobs/{job_id}?verbose=1", headers=h)
    assert r.status_code == 422 and r.json()["detail"][0]["msg"] == "not a query parameter of this route; it takes none"
    r = client.get(f"/jobs/{job_id}/results/curves?formt=csv", headers=h)
    assert r.status_code == 422 and r.json()["detail"][0]["msg"].endswith("did you mean 'format'?")


def test_a_job_the_queue_cannot_take_is_a_503_and_nothing_is_stored(tmp_path):
    """The broker is down (nothing listens at its port): POST /jobs answered 500 and left the job
    stored as accepted, which no worker would ever hear of, and the same Idempotency-Key sent again
    was answered with that stranded job (2026-12-25). Now a 503 with Retry-After, for a job and for
    a sweep, and the catalog holds none of them: the key is free for the retry."""
    closed = f"redis://127.0.0.1:{_free_port()}/0"
    server = Server(tmp_path, "sqlite:///" + str(tmp_path / "catalog.db"), broker=closed, worker=False)
    try:
        h = {"Authorization": f"Bearer {server.token}"}
        for _ in range(2):
            r = httpx.post(server.url + "/jobs", json={"spec": FAST, "tags": ["t"]},
                           headers={**h, "Idempotency-Key": "k"}, timeout=60)
            assert r.status_code == 503 and r.headers["retry-after"] == "30", r.text
            assert r.json()["detail"].startswith("the job queue cannot be reached (")
            assert "nothing was stored: submit again later" in r.json()["detail"]
        r = httpx.post(server.url + "/sweeps", json={"base": FAST, "parameters": {"seed": [1, 2]}}, headers=h,
                       timeout=60)
        assert r.status_code == 503, r.text
        assert server.client().query()["total"] == 0
    finally:
        server.stop()
    catalog = Catalog("sqlite:///" + str(tmp_path / "catalog.db"))
    import sqlalchemy as sa

    from service.catalog import Job, JobTag, Sweep
    with catalog.session() as s:
        assert [s.scalar(sa.select(sa.func.count()).select_from(t)) for t in (Job, JobTag, Sweep)] == [0, 0, 0]


def test_a_catalog_that_cannot_be_reached_is_a_503_and_the_api_answers_once_it_is_back(tmp_path):
    """The catalog's PostgreSQL refuses connections (ALLOW_CONNECTIONS false, sessions terminated):
    every request answered 500 with nothing said (2026-12-25). Now a 503 with Retry-After naming the
    catalog, for a read and for a submission (which stores nothing), and the API answers as before
    once the database takes connections again."""
    if not _postgres_available():
        pytest.fail(f"PostgreSQL is not reachable at {POSTGRES} (.ci/run starts it)")
    url = _fresh_postgres()
    name = url.rsplit("/", 1)[1]
    app = create_app(Settings(data_dir=str(tmp_path / "data"), database_url=url, broker_url=""))
    h = _auth(app.state.catalog.add_user("alice"))
    client = TestClient(app)
    assert client.post("/jobs", json={"spec": FAST}, headers=h).status_code == 201
    try:
        _admin_statement(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false')
        _admin_statement(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'")
        for r in (client.get("/jobs", headers=h), client.post("/jobs", json={"spec": FAST}, headers=h)):
            assert r.status_code == 503 and r.headers["retry-after"] == "10", r.text
            assert r.json()["detail"].startswith("the catalog cannot be reached (")
            assert r.json()["detail"].endswith("); try again later")
    finally:
        _admin_statement(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
    assert client.get("/jobs", headers=h).json()["total"] == 1
    app.state.catalog.engine.dispose()


def test_a_doubtful_spec_is_accepted_with_its_advice(api):
    """POST /jobs accepts a valid spec whose rest test cannot tell a falling mat from a resting one
    (engine.spec.Spec.advisories) and says so in the 201 document; a sound spec gets an empty list."""
    client, tokens = api
    h = _auth(tokens["alice"])
    real_gravity = {**FAST, "body": {"gravity": [0.0, 0.0, -9.81]},
                    "protocol": [{"kind": "deposit"}, {"kind": "compress", "target_strain": 0.1}]}
    doubtful = client.post("/jobs", json={"spec": real_gravity}, headers=h)
    assert doubtful.status_code == 201
    (advice,) = doubtful.json()["advisories"]
    assert advice.startswith("numerics.quasi_static.rest_speed = 0.001 m/s is above 4.91e-05 m/s")
    sound = client.post("/jobs", json={"spec": FAST}, headers=h)
    assert sound.status_code == 201 and sound.json()["advisories"] == []


def test_quota_idempotency_and_ownership(api):
    client, tokens = api
    a, b = _auth(tokens["alice"]), _auth(tokens["bob"])
    first = client.post("/jobs", json={"spec": FAST}, headers={**a, "Idempotency-Key": "same"})
    assert first.status_code == 201 and first.headers["location"] == f"/jobs/{first.json()['jobID']}"
    retry = client.post("/jobs", json={"spec": FAST}, headers={**a, "Idempotency-Key": "same"})
    assert retry.status_code == 200 and retry.json()["jobID"] == first.json()["jobID"]
    assert retry.json()["advisories"] == first.json()["advisories"] == []
    assert client.post("/jobs", json={"spec": FAST}, headers=a).status_code == 201
    assert client.post("/jobs", json={"spec": FAST}, headers=a).status_code == 429
    job_id = first.json()["jobID"]
    assert client.get(f"/jobs/{job_id}", headers=b).status_code == 404
    assert client.get("/jobs", headers=b).json()["total"] == 0
    listed = client.get("/jobs", headers=a, params={"status": "accepted", "fibre_length_min": 1e-4}).json()
    assert listed["total"] == 2
    cancelled = client.delete(f"/jobs/{job_id}", headers=a).json()
    assert cancelled["status"] == "dismissed"
    assert client.post("/jobs", json={"spec": FAST}, headers=a).status_code == 201   # quota freed
    assert client.get(f"/jobs/{job_id}/results", headers=a).status_code == 409
    # A result file written and then removed from the data directory is gone (410), not "not yet" (409).
    from service.catalog import Job
    removed = client.app.state.settings.job_dir(job_id) + "/result.h5"
    os.makedirs(os.path.dirname(removed), exist_ok=True)
    with open(removed, "wb") as f:
        f.write(b"\x89HDF\r\n\x1a\n")
    with client.app.state.catalog.session() as s, s.begin():
        s.get(Job, job_id).result_path = removed
    os.unlink(removed)
    for path in ("results", "results/result.h5", "results/curves", "results/plots/pressure.png"):
        r = client.get(f"/jobs/{job_id}/{path}", headers=a)
        assert r.status_code == 410 and "result file is gone from the server" in r.json()["detail"], (path, r.text)


def _at_once(*calls):
    """Each call in a thread of its own, all let go together (a barrier): their answers, in the order
    they came back."""
    import threading

    answers, start = [], threading.Barrier(len(calls))

    def run(call):
        start.wait()
        answers.append(call())
    threads = [threading.Thread(target=run, args=(call,)) for call in calls]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return answers


def test_a_key_sent_again_with_another_request_is_a_422_and_sent_at_once_makes_one_job(database_url, tmp_path):
    """An Idempotency-Key sent again with another spec or other tags answered with the first job as if
    it were that request (2026-12-25); it is a 422 at the header naming that job
    (draft-ietf-httpapi-idempotency-key-header-06, "Error Scenarios"). The same spec spelled with
    its defaults written out is the same request. A job submitted before requests were kept (no
    request_sha256) is answered as before. The same key sent by eight clients at once makes one job,
    and each gets it: the unique owner and key refused the later inserts, which answered 500."""
    from service.catalog import Job
    from engine.spec import Spec

    settings = Settings(data_dir=str(tmp_path / "data"), database_url=database_url, broker_url="",
                        max_queued_per_user=50)
    app = create_app(settings)
    h = _auth(app.state.catalog.add_user("alice"))
    client = TestClient(app)
    first = client.post("/jobs", json={"spec": FAST, "tags": ["a"]}, headers={**h, "Idempotency-Key": "k"})
    assert first.status_code == 201
    job_id = first.json()["jobID"]
    spelled_out = json.loads(Spec.model_validate(FAST).model_dump_json())
    assert spelled_out != FAST
    again = client.post("/jobs", json={"spec": spelled_out, "tags": ["a"]}, headers={**h, "Idempotency-Key": "k"})
    assert again.status_code == 200 and again.json()["jobID"] == job_id
    other_seed = {**FAST, "seed": FAST.get("seed", 0) + 1}
    for body in ({"spec": other_seed, "tags": ["a"]}, {"spec": FAST, "tags": ["b"]}, {"spec": FAST}):
        r = client.post("/jobs", json=body, headers={**h, "Idempotency-Key": "k"})
        assert r.status_code == 422, r.text
        (detail,) = r.json()["detail"]
        assert detail["loc"] == ["header", "idempotency-key"] and detail["input"] == "k"
        assert f"already used for job {job_id}" in detail["msg"]
    with app.state.catalog.session() as s, s.begin():
        s.get(Job, job_id).request_sha256 = None             # as a job submitted before 2026-12-25
    old = client.post("/jobs", json={"spec": other_seed}, headers={**h, "Idempotency-Key": "k"})
    assert old.status_code == 200 and old.json()["jobID"] == job_id
    assert client.get("/jobs", headers=h).json()["total"] == 1

    for round_ in range(3):
        def send(key=f"at-once-{round_}"):
            r = client.post("/jobs", json={"spec": FAST}, headers={**h, "Idempotency-Key": key})
            return r.status_code, r.json().get("jobID")
        answers = _at_once(*[send] * 8)
        assert sorted(code for code, _ in answers) == [200] * 7 + [201], answers
        assert len({j for _, j in answers}) == 1
    assert client.get("/jobs", headers=h).json()["total"] == 4
    app.state.catalog.engine.dispose()


def test_submissions_arriving_together_never_take_a_user_above_the_quota(database_url, tmp_path):
    """Each submission counted the user's active jobs and then inserted its own, in separate
    statements: eight at once under a quota of 3 were all counted before any inserted, and 5 of 8
    (PostgreSQL) or 8 of 8 (SQLite) were taken (2026-12-25). The count and the insert now hold the
    user's row (service.catalog.lock_user). Six jobs and two sweeps of two, at once, under a quota
    of 4: exactly 4 jobs are taken (the singles fill what the sweeps leave), and every other
    request is a 429."""
    app = create_app(Settings(data_dir=str(tmp_path / "data"), database_url=database_url, broker_url="",
                              max_queued_per_user=4))
    h = _auth(app.state.catalog.add_user("alice"))
    client = TestClient(app)
    def send(path, body, size):
        return lambda: (client.post(path, json=body, headers=h).status_code, size)
    for round_ in range(2):
        answers = _at_once(*[send("/jobs", {"spec": FAST}, 1)] * 6,
                           *[send("/sweeps", {"base": FAST, "parameters": {"seed": [1, 2]}}, 2)] * 2)
        assert sorted({code for code, _ in answers}) == [201, 429], answers
        assert sum(size for code, size in answers if code == 201) == 4, answers
        listed = client.get("/jobs", headers=h, params={"status": "accepted"}).json()
        assert listed["total"] == 4, answers
        for job in listed["jobs"]:
            assert client.delete(f"/jobs/{job['jobID']}", headers=h).status_code == 200
    app.state.catalog.engine.dispose()


def test_a_sweep_sent_again_with_its_idempotency_key_is_answered_with_the_first_one(database_url, tmp_path):
    """POST /sweeps took no Idempotency-Key: a client that lost the answer and sent it again made the
    whole sweep twice (2026-12-25). With a key, the same request again answers the first sweep and
    its jobs (200), another request with that key is a 422 at the header, and four sent at once make
    one sweep. A catalog made before the key gets its columns and unique index when it is opened."""
    import sqlalchemy as sa

    from service.catalog import Base

    old = sa.create_engine(database_url)
    Base.metadata.create_all(old)
    with old.begin() as conn:
        conn.execute(sa.text("DROP INDEX ix_sweeps_owner_idempotency_key"))
        for name in ("idempotency_key", "request_sha256"):
            conn.execute(sa.text(f"ALTER TABLE sweeps DROP COLUMN {name}"))
    old.dispose()
    app = create_app(Settings(data_dir=str(tmp_path / "data"), database_url=database_url, broker_url="",
                              max_queued_per_user=50))
    upgraded = sa.inspect(app.state.catalog.engine)
    assert {"idempotency_key", "request_sha256"} <= {c["name"] for c in upgraded.get_columns("sweeps")}
    assert any(i["unique"] and i["column_names"] == ["owner_id", "idempotency_key"]
               for i in upgraded.get_indexes("sweeps"))
    h = _auth(app.state.catalog.add_user("alice"))
    client = TestClient(app)
    body = {"base": FAST, "parameters": {"seed": [1, 2]}, "tags": ["s"]}
    first = client.post("/sweeps", json=body, headers={**h, "Idempotency-Key": "k"})
    assert first.status_code == 201, first.text
    again = client.post("/sweeps", json=body, headers={**h, "Idempotency-Key": "k"})
    assert again.status_code == 200 and again.headers["location"] == f"/sweeps/{first.json()['sweepID']}"
    assert again.json()["sweepID"] == first.json()["sweepID"]
    assert sorted(again.json()["jobs"]) == sorted(first.json()["jobs"])
    for other in ({**body, "parameters": {"seed": [1, 3]}}, {**body, "tags": []}, {**body, "base": {**FAST, "seed": 9}}):
        r = client.post("/sweeps", json=other, headers={**h, "Idempotency-Key": "k"})
        assert r.status_code == 422, r.text
        (detail,) = r.json()["detail"]
        assert detail["loc"] == ["header", "idempotency-key"]
        assert f"already used for sweep {first.json()['sweepID']}" in detail["msg"]
    assert client.post("/sweeps", json=body, headers=h).status_code == 201       # no key: a new sweep
    def send():
        r = client.post("/sweeps", json=body, headers={**h, "Idempotency-Key": "at-once"})
        return r.status_code, r.json().get("sweepID")
    answers = _at_once(*[send] * 4)
    assert sorted(code for code, _ in answers) == [200, 200, 200, 201], answers
    assert len({sweep for _, sweep in answers}) == 1
    assert client.get("/jobs", headers=h).json()["total"] == 6
    app.state.catalog.engine.dispose()


def test_requests_arriving_together_at_a_new_unauthenticated_server_all_act_as_its_one_user(database_url,
                                                                                              tmp_path):
    """An unauthenticated loopback server (``fibredem demo``'s) makes its user at its first request;
    eight arriving together all made it, and all but one answered 500 (2026-12-25)."""
    import sqlalchemy as sa

    from service.catalog import User

    app = create_app(Settings(data_dir=str(tmp_path / "data"), database_url=database_url, broker_url="", auth=False))
    client = TestClient(app)
    assert _at_once(*[lambda: client.get("/jobs").status_code] * 8) == [200] * 8
    with app.state.catalog.session() as s:
        assert len(s.scalars(sa.select(User)).all()) == 1
    app.state.catalog.engine.dispose()


def test_catalog_tokens_are_stored_hashed(database_url):
    catalog = Catalog(database_url)
    token = catalog.add_user(f"carol-{uuid.uuid4().hex[:6]}")
    user = catalog.user_for_token(token)
    assert user is not None and token not in user.token_hash and len(user.token_hash) == 64
    assert catalog.user_for_token(token + "x") is None


def test_serve_refuses_an_open_port_without_authentication(tmp_path):
    env = _env(tmp_path, "sqlite:///" + str(tmp_path / "c.db"), FIBREDEM_AUTH="0")
    r = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--host", "0.0.0.0", "--port", "1"],
                       env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "without authentication" in r.stderr


def test_service_commands_refuse_a_bad_argument_in_one_line(tmp_path):
    """A user name taken or empty, a port outside 1-65535 (uvicorn's OverflowError traceback before) and
    a worker concurrency below 1 are each refused with one line and exit status 2; the first alice stays."""
    env = _env(tmp_path, "sqlite:///" + str(tmp_path / "c.db"))

    def fibredem(*args):
        return subprocess.run([sys.executable, "-m", "service.cli", *args], env=env, cwd=ROOT,
                              capture_output=True, text=True, timeout=60)

    first = fibredem("user", "add", "alice")
    assert first.returncode == 0 and first.stdout.startswith("fd_")
    for args, words in ((("user", "add", "alice"), "fibredem user add: user 'alice' exists"),
                        (("user", "add", " "), "a user name is 1-200 printable characters"),
                        (("serve", "--port", "99999"), "a TCP port is a whole number from 1 to 65535 (got '99999')"),
                        (("worker", "--concurrency", "0"), "a whole number of at least 1 (got '0')")):
        r = fibredem(*args)
        assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert Catalog(env["FIBREDEM_DATABASE_URL"]).user_for_token(first.stdout.strip()).name == "alice"


def _catalog_of_jobs(database_url, jobs):
    """An engine on a catalog of today's schema holding the given jobs (Job keyword arguments) of one
    user, "old", for a test to take parts of the schema away from."""
    import sqlalchemy as sa
    from sqlalchemy.orm import Session

    from service.catalog import Base, Job, User

    engine = sa.create_engine(database_url)
    Base.metadata.create_all(engine)
    with Session(engine) as s, s.begin():
        user = User(name="old", token_hash="0" * 64)
        s.add(user)
        s.flush()
        for job in jobs:
            s.add(Job(owner_id=user.id, **{"spec": {}, **job}))
    return engine


def test_a_catalog_made_before_a_metric_column_gains_it_with_the_values_its_summaries_hold(database_url):
    """A database made by an earlier version (here: today's schema with the two sphere-contact metric
    columns dropped again) opens: the columns are added, filled from each finished job's stored
    summary, and can be filtered on; a job without a summary keeps NULL."""
    import sqlalchemy as sa

    from service.catalog import Job, upgrade_schema

    new = ("final_sphere_contacts_per_fibre", "deposited_sphere_contacts_per_fibre")
    engine = _catalog_of_jobs(database_url, [
        {"id": "done", "status": "successful", "summary": {"settled_svf": 0.04, "deposited_sphere_contacts_per_fibre": 7.25,
                                                           "final_sphere_contacts_per_fibre": 31.5}},
        {"id": "queued"}] + [
        # More finished jobs than one backfill batch reads (500), each with its own value.
        {"id": f"old-{k:04d}", "status": "successful", "summary": {"deposited_sphere_contacts_per_fibre": 1.0 + k / 1000}}
        for k in range(520)])
    with engine.begin() as conn:
        for name in new:
            conn.execute(sa.text(f"ALTER TABLE jobs DROP COLUMN {name}"))
    assert not set(new) & {c["name"] for c in sa.inspect(engine).get_columns("jobs")}
    engine.dispose()

    catalog = Catalog(database_url)           # upgrades on open
    assert set(new) <= {c["name"] for c in sa.inspect(catalog.engine).get_columns("jobs")}
    with catalog.session() as s:
        done, queued = s.get(Job, "done"), s.get(Job, "queued")
        assert (done.deposited_sphere_contacts_per_fibre, done.final_sphere_contacts_per_fibre) == (7.25, 31.5)
        assert queued.deposited_sphere_contacts_per_fibre is None
        hits = s.scalars(sa.select(Job.id).where(Job.deposited_sphere_contacts_per_fibre >= 7.0)).all()
        assert hits == ["done"]
        old = dict(s.execute(sa.select(Job.id, Job.deposited_sphere_contacts_per_fibre)
                             .where(Job.id.like("old-%"))).all())
        assert old == {f"old-{k:04d}": 1.0 + k / 1000 for k in range(520)}
        assert s.scalar(sa.select(sa.func.count()).where(Job.final_sphere_contacts_per_fibre.is_not(None))) == 1
    assert upgrade_schema(catalog.engine) == []      # nothing left to add: opening again is a no-op

    # A new column the rows cannot be given a value for is refused by name, not guessed.
    strict = sa.MetaData()
    sa.Table("jobs", strict, sa.Column("id", sa.String(32), primary_key=True),
             sa.Column("needs_value", sa.Integer, nullable=False))
    with pytest.raises(RuntimeError, match="needs_value"):
        upgrade_schema(catalog.engine, strict)
    # An indexed new column gets its index too.
    later = sa.MetaData()
    sa.Table("jobs", later, sa.Column("id", sa.String(32), primary_key=True),
             sa.Column("later_metric", sa.Float, nullable=True, index=True))
    assert upgrade_schema(catalog.engine, later) == ["jobs.later_metric"]
    indexes = sa.inspect(catalog.engine).get_indexes("jobs")
    assert any(ix["column_names"] == ["later_metric"] for ix in indexes)
    catalog.engine.dispose()


def test_a_catalog_made_before_the_run_key_column_gains_it_from_its_jobs_specs(database_url):
    """A database made before jobs.run_key (here: today's schema with it dropped again) opens with the
    column added and each job's key computed from its stored spec (engine.progress.run_key), in more
    than one batch; a row an older process inserts without one gets it at the next open; and the
    worker's lookup (worker.execute.latest_same_run) finds the old jobs by it."""

    import sqlalchemy as sa

    from engine import __version__
    from engine.progress import PROFILE_LEVELS, run_key
    from engine.spec import Spec
    from service.catalog import Job
    from worker.execute import latest_same_run

    spec = json.loads(Spec.model_validate(FAST).model_dump_json())
    other = dict(spec, seed=spec["seed"] + 1)
    stages = [{"index": 0, "kind": "deposit", "steps": 7, "progress_steps": [7] * PROFILE_LEVELS}]
    engine = _catalog_of_jobs(database_url, [
        {"id": f"old-{k:03d}", "spec": other if k % 2 else spec, "status": "successful",
         "summary": {"stages": [dict(stages[0], steps=k)], "engine_version": __version__},
         "finished": dt.datetime(2026, 12, 1, tzinfo=dt.timezone.utc) + dt.timedelta(minutes=k)}
        for k in range(1, 231)])
    with engine.begin() as conn:
        conn.execute(sa.text("DROP INDEX ix_jobs_run_key"))
        conn.execute(sa.text("ALTER TABLE jobs DROP COLUMN run_key"))
    engine.dispose()

    catalog = Catalog(database_url)           # upgrades on open
    with catalog.session() as s:
        keys = dict(s.execute(sa.select(Job.id, Job.run_key)).all())
        owner = s.scalar(sa.select(Job.owner_id).where(Job.id == "old-001"))
    assert keys == {f"old-{k:03d}": run_key(other if k % 2 else spec) for k in range(1, 231)}
    assert latest_same_run(catalog, owner, spec)[0] == "old-230"
    assert latest_same_run(catalog, owner, other)[0] == "old-229"
    assert latest_same_run(catalog, owner, dict(spec, outputs={"snapshot_every": 0}))[0] == "old-230"
    with catalog.engine.begin() as conn:       # as a process of the earlier version inserts it
        conn.execute(sa.text("UPDATE jobs SET run_key = NULL WHERE id = 'old-230'"))
    assert latest_same_run(catalog, owner, spec)[0] == "old-228"
    catalog.engine.dispose()
    catalog = Catalog(database_url)
    assert latest_same_run(catalog, owner, spec)[0] == "old-230"
    catalog.engine.dispose()


def _open_catalog(url, barrier, results):
    barrier.wait()
    try:
        Catalog(url).engine.dispose()
        results.put("ok")
    except Exception as e:          # reported to the test, which names it
        results.put(repr(e))


def _open_catalog_at_once(url, processes):
    """What each of ``processes`` forked processes that open the catalog at ``url`` at the same moment
    (an API and workers starting together) got: "ok", or the exception it raised."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    barrier, results = ctx.Barrier(processes), ctx.Queue()
    started = [ctx.Process(target=_open_catalog, args=(url, barrier, results)) for _ in range(processes)]
    for p in started:
        p.start()
    outcomes = [results.get(timeout=120) for _ in started]
    for p in started:
        p.join(timeout=60)
    return outcomes


def test_processes_that_open_an_old_catalog_at_once_all_upgrade_it(database_url):
    """Six processes (an API and workers starting together) open a catalog that lacks the new
    columns at the same moment: the ALTERs race, every process opens it, and the columns are there."""
    import sqlalchemy as sa

    from service.catalog import Base

    engine = sa.create_engine(database_url)
    Base.metadata.create_all(engine)
    new = ("final_sphere_contacts_per_fibre", "deposited_sphere_contacts_per_fibre")
    with engine.begin() as conn:
        for name in new:
            conn.execute(sa.text(f"ALTER TABLE jobs DROP COLUMN {name}"))
    engine.dispose()
    assert _open_catalog_at_once(database_url, 6) == ["ok"] * 6
    engine = sa.create_engine(database_url)
    assert set(new) <= {c["name"] for c in sa.inspect(engine).get_columns("jobs")}
    engine.dispose()


def test_listing_filters_by_tag_counts_and_pages_in_the_database(database_url, tmp_path):
    """GET /jobs filters, counts and pages in SQL, tags through the job_tags table: it read every job of
    the user to serve one page (1.8-2.0 s a page at 5,000 jobs on SQLite, 51-77 ms since;
    benchmarks/catalog_list.py). The pages of a sort cover every job once; a job's tags read as given
    (a repeated tag too) and it is found once by each; a repeated tag= asks for jobs carrying every one;
    a tag must be 1-200 characters."""
    settings = Settings(data_dir=str(tmp_path / "data"), database_url=database_url, broker_url="",
                        max_queued_per_user=20)
    client = TestClient(create_app(settings))
    h = _auth(client.app.state.catalog.add_user("alice"))
    tags = [["even", "all"] if k % 2 == 0 else ["odd", "all", "odd"] for k in range(7)]
    ids = [client.post("/jobs", json={"spec": FAST, "tags": t}, headers=h).json()["jobID"] for t in tags]

    def listed(**params):
        return client.get("/jobs", headers=h, params=params).json()

    assert [listed(tag=t)["total"] for t in ("even", "odd", "all", "none")] == [4, 3, 7, 0]
    assert [listed(tag=t)["total"] for t in (["even", "all"], ["odd", "all", "odd"], ["even", "odd"])] == [4, 3, 0]
    odd = listed(tag="odd")["jobs"]
    assert sorted(j["jobID"] for j in odd) == sorted(ids[1::2]) and odd[0]["tags"] == ["odd", "all", "odd"]
    pages = [listed(sort="created", limit=2, offset=k) for k in range(0, 8, 2)]
    assert [p["total"] for p in pages] == [7] * 4 and [len(p["jobs"]) for p in pages] == [2, 2, 2, 1]
    assert [j["jobID"] for p in pages for j in p["jobs"]] == ids
    newest_even = listed(tag="even", status="accepted", sort="-created", limit=1)
    assert newest_even["total"] == 4 and [j["jobID"] for j in newest_even["jobs"]] == [ids[6]]
    for bad, words in (([""], "at least 1 character"), (["x" * 201], "at most 200 characters")):
        r = client.post("/jobs", json={"spec": FAST, "tags": bad}, headers=h)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "tags", 0], r.json()
        assert words in r.json()["detail"][0]["msg"]
    client.app.state.catalog.engine.dispose()


def test_a_catalog_made_before_the_tag_table_gets_it_filled_from_its_jobs_tags(database_url, tmp_path):
    """A catalog made before job_tags (here: today's schema with that table dropped) opened by six
    processes at once: every one opens it, and the table holds each job's tags once (the backfills
    race; the one that commits first fills it), so GET /jobs?tag= finds the old jobs."""
    import sqlalchemy as sa

    from service.catalog import Job, JobTag

    engine = _catalog_of_jobs(database_url, [       # more jobs than one backfill batch (500)
        {"id": f"old-{k:04d}", "tags": ["a", "a"] if k % 2 else []} for k in range(520)] + [
        {"id": "b", "tags": ["b", "a"]}])
    JobTag.__table__.drop(engine)
    engine.dispose()
    assert _open_catalog_at_once(database_url, 6) == ["ok"] * 6
    catalog = Catalog(database_url)
    with catalog.session() as s:
        rows = s.execute(sa.select(JobTag.job_id, JobTag.tag)).all()
        token = catalog.add_user("reader")
        s.execute(sa.update(Job).values(owner_id=catalog.user_for_token(token).id))
        s.commit()
    assert sorted(rows) == sorted([(f"old-{k:04d}", "a") for k in range(1, 520, 2)] + [("b", "a"), ("b", "b")])
    catalog.engine.dispose()
    client = TestClient(create_app(Settings(data_dir=str(tmp_path / "data"), database_url=database_url,
                                            broker_url="")))
    assert client.get("/jobs", headers=_auth(token), params={"tag": "a"}).json()["total"] == 261
    assert [j["jobID"] for j in client.get("/jobs", headers=_auth(token), params={"tag": "b"}).json()["jobs"]] == ["b"]
    client.app.state.catalog.engine.dispose()


def test_the_submit_and_demo_bar_shows_the_job_s_own_eta(capsys):
    """`fibredem submit --wait` and `fibredem demo` follow a job by polling it: the time left they show
    is the job's ``eta_s`` (the worker's pace of this attempt), "?" while it has none, not tqdm's
    progress over the time since submitting, which counts the queue, the set-up and compiling."""
    from service.cli import _progress_printer
    bar, show = _progress_printer()
    show({"status": "running", "stage": "1/3 deposit", "message": "falling", "progress": 12.5, "eta_s": 83.2})
    line = capsys.readouterr().err.split("\r")[-1]
    assert line.startswith("running 1/3 deposit falling:  12%|") and line.endswith("| 00:00<01:23")
    show({"status": "running", "stage": "1/3 deposit", "message": "falling", "progress": 13.0, "eta_s": None})
    assert capsys.readouterr().err.rstrip().endswith("| 00:00<?")
    # To the nearest second, as `fibredem run`'s bar (engine.cli.bar_format): this one cut 59.6 s to 00:59.
    show({"status": "running", "stage": "1/3 deposit", "message": "falling", "progress": 13.5, "eta_s": 59.6})
    assert capsys.readouterr().err.split("\r")[-1].endswith("| 00:00<01:00")
    # A job read by an earlier one of its spec says so once, on a line of its own above the bar.
    for progress in (14.0, 15.0):
        show({"status": "running", "stage": "1/3 deposit", "message": "falling", "progress": progress,
              "eta_s": 80.0, "progress_read_by": "0123abcd"})
    err = capsys.readouterr().err
    assert err.count("progress: read by the steps each stage took in job 0123abcd, which ran the same spec\n") == 1
    bar.close()
