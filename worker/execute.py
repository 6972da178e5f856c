"""Run one catalog job with the engine: the body of both the Celery task and the embedded worker.

A job receives only its id. Between chunks the engine calls ``progress``: it writes progress, stage,
message and ETA to the catalog (at most every ``progress_every_s``), and stops the run when the job's
cancel flag is set or its wall-clock limit is passed. The progress is read by what the owner's latest
successful job of the same spec recorded of its stages (``earlier_progress``,
engine.progress.RunProgress), where there is one. After every stage the full state is checkpointed
(``engine.runner.run_spec(checkpoint=...)``), so a redelivered job resumes after its last completed
stage and ends with the same result as an uninterrupted run. The result file is written to a temporary
name and renamed; its sha256 and summary metrics go to the catalog.

A worker that shuts down (``suspend()`` turns true) asks the run to stop at its next checkpoint
(``engine.protocol.SUSPEND``; after ``suspend_grace_s`` at once, from the last checkpoint): the job goes
back to ``accepted`` for the next worker, without counting as a failed attempt. Each claim is an
attempt number; a run whose job was claimed again since (requeued as lost while it was only slow)
stops and writes nothing to the job, so one job never has two writers; each attempt writes its result
files into its own folder (``attempt_dir``), so neither does the result file.

A job's numba threads (``job_threads``): ``FIBREDEM_NUMBA_THREADS``, or where that is 0 the host's
CPUs shared out among the jobs the worker runs at once. numba's threads meet twice a step, so a host
running more busy threads than it has CPUs runs every job several times slower (the thesis patch on
this project's 2-core machine: about 12 M sphere-steps/s on 2 threads alone, 1-2 M with a test suite
beside it, 2026-12-14); ``thread_budget_warning`` says so when a worker starts with such settings.
"""
import datetime as dt
import hashlib
import json
import logging
import os
import shutil
import time

from sqlalchemy import select, update

from service.catalog import METRICS, UNREACHABLE, Job, first_line, metric_value, now

log = logging.getLogger(__name__)


def available_cpus():
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def job_threads(numba_threads, concurrent_jobs, cpus, max_threads=None):
    """numba threads for one job: ``numba_threads`` where set, else (0) ``cpus`` shared out among
    ``concurrent_jobs`` jobs run at once, at least one each; at most ``max_threads`` (numba's
    NUMBA_NUM_THREADS, its pool's size) where given."""
    threads = numba_threads or max(1, cpus // max(concurrent_jobs, 1))
    return threads if max_threads is None else min(threads, max_threads)


def earlier_progress(catalog, job_id, spec_json, _raced=False):
    """What job ``job_id``'s progress and ETA are read by (engine.progress.RunProgress): what the
    owner's latest successful job of the same spec recorded of its stages (``latest_same_run``;
    ``spec_json``: the job's spec with defaults filled in), or None, and then equal shares.

    The first attempt keeps its choice in the job's ``progress_read_by`` and every later attempt reads
    by the same job (or by none, as the first did), so a job resumed from its checkpoint shows the
    progress it showed, not one read by a job of its spec that finished in between. Where that job is
    gone from the catalog, the choice is made again."""
    with catalog.session() as s:
        job = s.get(Job, job_id)
        owner_id, pinned = job.owner_id, job.progress_read_by
    if pinned == "":
        return None
    if pinned is not None:
        # (Its status is not asked again: it was successful when chosen, and a dismissal since,
        # DELETE on a finished job, leaves its records as they were.)
        earlier = _records_of(catalog, pinned, spec_json)
        if earlier is not None:
            return earlier
    chosen, earlier = latest_same_run(catalog, owner_id, spec_json, exclude_id=job_id)
    as_read = Job.progress_read_by.is_(None) if pinned is None else Job.progress_read_by == pinned
    with catalog.session() as s, s.begin():
        won = s.execute(update(Job).where(Job.id == job_id, as_read).values(progress_read_by=chosen or "")).rowcount
    if not won and not _raced:   # another attempt of the job chose at the same time: read by its choice
        return earlier_progress(catalog, job_id, spec_json, _raced=True)
    return earlier


def latest_same_run(catalog, owner_id, spec_json, exclude_id=None, candidates=5):
    """(id, records) of the latest of user ``owner_id``'s successful jobs that ran the same spec as
    ``spec_json`` (engine.progress.run_key: apart from its outputs), but job ``exclude_id``; records
    as engine.progress.earlier_progress gives them. (None, None) where there is none. Only the owner's
    jobs: another user's would tell, through the ETA, how that user's runs went; and only the same
    spec: a job of the same recipe at another seed or friction made the ETA no closer
    (engine.progress).

    The jobs are found by the catalog's ``run_key`` column, newest first; of those, at most
    ``candidates`` are read, one at a time (an explicit network's spec holds every sphere, megabytes
    at 100,000), until one's records fit."""
    from engine.progress import run_key

    with catalog.session() as s:
        ids = s.scalars(select(Job.id).where(Job.owner_id == owner_id, Job.status == "successful",
                                             Job.run_key == run_key(spec_json), Job.id != exclude_id)
                        .order_by(Job.finished.desc()).limit(candidates)).all()
    for earlier_id in ids:
        earlier = _records_of(catalog, earlier_id, spec_json)
        if earlier is not None:
            return earlier_id, earlier
    return None, None


def _records_of(catalog, earlier_id, spec_json):
    """engine.progress.earlier_progress of job ``earlier_id``'s spec and stages, or None (also where
    that job is not in the catalog)."""
    from engine.progress import earlier_progress as progress_of

    with catalog.session() as s:
        row = s.execute(select(Job.spec, Job.summary).where(Job.id == earlier_id)).one_or_none()
    if row is None:
        return None
    spec, summary = row
    if not isinstance(summary, dict):
        return None
    return progress_of(spec_json, spec, summary.get("stages"), summary.get("engine_version"))


def thread_budget_warning(numba_threads, concurrent_jobs, cpus, max_threads=None):
    """None, or what is wrong with running ``concurrent_jobs`` jobs on ``job_threads`` threads each on
    ``cpus`` CPUs (more busy threads than CPUs) and what to set instead."""
    threads = job_threads(numba_threads, concurrent_jobs, cpus, max_threads)
    busy = threads * concurrent_jobs
    if busy <= cpus:
        return None
    if concurrent_jobs > cpus:
        advice = f"run at most {cpus} jobs at once on this host"
    else:
        advice = f"set FIBREDEM_NUMBA_THREADS to {cpus // concurrent_jobs} (or 0) or run fewer jobs at once"
    return (f"{concurrent_jobs} jobs at once x {threads} numba threads each (FIBREDEM_NUMBA_THREADS="
            f"{numba_threads}) = {busy} busy threads on {cpus} CPUs: numba's threads meet twice a step, so "
            f"every job will run several times slower (measured: 12 M -> 1-2 M sphere-steps/s); {advice}")


def _sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def claim(catalog, job_id, max_attempts, resumable=False):
    """Mark the job running (one more attempt): (spec, attempt number), or None if it is not runnable
    (finished, cancelled before it started, or running under a live worker). A cancelled job with a
    checkpoint (``resumable``) still runs: its first progress call stops it, and what the checkpoint
    holds is written as its result."""
    with catalog.session() as s, s.begin():
        job = s.get(Job, job_id, with_for_update=True)
        if job is None or job.status != "accepted":
            return None
        if job.cancel_requested and not resumable:
            job.status = "dismissed"
            job.message = "cancelled before it started"
            job.finished = job.updated = now()
            return None
        job.attempts += 1
        if job.attempts > max_attempts:
            job.status = "failed"
            job.message = f"gave up after {max_attempts} attempts (the worker was lost each time)"
            job.finished = job.updated = now()
            return None
        job.status = "running"
        job.started = job.started or now()
        job.updated = now()
        return job.spec, job.attempts


def execute_job(job_id, settings, catalog, suspend=None, concurrent_jobs=1):
    """Run the job to its end (successful, failed or dismissed) or until ``suspend()`` turns true
    (``suspended``: the job is accepted again). Returns that status; ``superseded`` when another
    worker claimed the job meanwhile, and the job's status when it was not runnable.
    ``concurrent_jobs``: how many jobs this worker runs at once (they share its host's CPUs)."""
    from engine.errors import OutputWriteError, TimeStepError
    from engine.progress import RemainingTime, RunProgress
    from engine.protocol import SUSPEND, SUSPEND_NOW
    from engine.runner import run_spec
    from engine.spec import Spec

    import numba
    # Per calling thread in numba: each of an embedded worker's job threads sets its own.
    numba.set_num_threads(job_threads(settings.numba_threads, concurrent_jobs, available_cpus(),
                                      numba.config.NUMBA_NUM_THREADS))
    checkpoint = settings.checkpoint_path(job_id)
    claimed = claim(catalog, job_id, settings.max_attempts, resumable=os.path.exists(checkpoint))
    if claimed is None:
        with catalog.session() as s:
            job = s.get(Job, job_id)
            if job is not None and job.status == "failed" and job.attempts > settings.max_attempts:
                # Given up: no attempt may run it again (POST /jobs/{id}/resume refuses it), so
                # its checkpoint went unused for as long as the job was kept (2026-12-25).
                if os.path.exists(checkpoint):
                    os.unlink(checkpoint)
                if os.path.isdir(settings.job_dir(job_id)):
                    _remove_what_lost_attempts_left(settings.job_dir(job_id), None)
            return job.status if job else "missing"
    spec_json, attempt = claimed
    try:
        spec = Spec.model_validate(spec_json)
    except Exception as err:     # a spec the API accepted but this engine version refuses
        _finish(catalog, job_id, attempt, "failed", f"spec refused by the worker: {err}")
        return "failed"
    # Each attempt writes its result files into a folder of its own and the catalog points at the one
    # whose claim holds: a run that lost its claim while it was writing cannot rename its file over
    # the result of the run that holds it (it deletes its folder instead).
    output_dir = attempt_dir(settings, job_id, attempt)
    os.makedirs(output_dir, exist_ok=True)
    output = os.path.join(output_dir, "result.h5")
    started = time.monotonic()
    state = {"last": 0.0, "cancel": False, "limit": False, "superseded": False, "suspend_asked": None,
             "unreachable_since": None}

    def unreachable(err):
        """A report that could not reach the catalog: said once, when the catalog is first lost."""
        if state["unreachable_since"] is None:
            state["unreachable_since"] = time.monotonic()
            log.warning("job %s: the catalog cannot be reached (%s); the run goes on and reports again "
                        "once it can", job_id, first_line(err))

    def reached():
        if state["unreachable_since"] is not None:
            log.warning("job %s: the catalog is reached again, after %.1f s", job_id,
                        time.monotonic() - state["unreachable_since"])
            state["unreachable_since"] = None

    def reach(step):
        """``step()`` (an outcome to record), tried again while the catalog cannot be reached."""
        return _until_reached(step, job_id, settings.stale_after_s)

    def answer():
        if state["superseded"]:
            return SUSPEND_NOW
        if state["cancel"] or state["limit"]:
            return True
        if suspend is not None and suspend():
            asked = state["suspend_asked"] = state["suspend_asked"] or time.monotonic()
            return SUSPEND_NOW if time.monotonic() - asked > settings.suspend_grace_s else SUSPEND
        return False

    n_stages = len(spec.protocol)
    run_progress = RunProgress(n_stages, earlier_progress(catalog, job_id, json.loads(spec.model_dump_json())))
    remaining_time = RemainingTime()

    def progress(stage, fraction, message):
        t = time.monotonic()
        overall = run_progress(stage, fraction)
        eta_s = remaining_time(overall, t)
        if t - state["last"] < settings.progress_every_s and fraction < 1.0:
            return answer()
        state["last"] = t
        elapsed = t - started
        try:
            with catalog.session() as s, s.begin():
                job = s.get(Job, job_id, with_for_update=True)
                if job is None or job.attempts != attempt or job.status != "running":
                    state["superseded"] = True
                    return answer()
                job.progress = round(100.0 * overall, 2)
                job.stage = f"{stage + 1}/{n_stages} {spec.protocol[stage].kind}"
                job.message = message
                job.eta_s = eta_s
                job.updated = now()
                state["cancel"] = bool(job.cancel_requested)
        except UNREACHABLE as err:
            unreachable(err)
        else:
            reached()
        if elapsed > settings.max_wall_clock_s:
            state["limit"] = True
        return answer()

    def activity(message):
        """What the run does outside its stages (building, setting up, resuming, writing) as the job's
        message, so a job that sets up for a minute does not read as stuck; its progress and ETA stay."""
        try:
            with catalog.session() as s, s.begin():
                job = s.get(Job, job_id, with_for_update=True)
                if job is None or job.attempts != attempt or job.status != "running":
                    state["superseded"] = True
                    return
                job.message = message
                job.updated = now()
        except UNREACHABLE as err:
            unreachable(err)
        else:
            reached()

    try:
        outcome = run_spec(spec, output=output, progress=progress, checkpoint=checkpoint,
                           checkpoint_every_s=settings.checkpoint_every_s, activity=activity,
                           max_simulated_time_s=settings.max_simulated_time_s, max_spheres=settings.max_spheres,
                           adaptive_threads=settings.adaptive_threads)
    except (TimeStepError, ValueError) as err:
        # The spec's own doing: the same run fails the same way, so nothing is kept to resume from.
        message = f"{type(err).__name__}: {err}"
        if not reach(lambda: _finish(catalog, job_id, attempt, "failed", message)):
            reach(lambda: _leave_to_the_holder(catalog, job_id, output_dir, checkpoint))
            return "superseded"
        if os.path.exists(checkpoint):
            os.unlink(checkpoint)
        return "failed"
    except OutputWriteError as err:
        # The server's disk, not the spec and not a bug: said as such, without a traceback (it was
        # "internal error: OSError(28, ...)" and the HDF5 library's message, 2026-12-25). The
        # checkpoint is kept for POST /jobs/{id}/resume; the message said it was there even where
        # every save had been refused too.
        if os.path.exists(checkpoint):
            keeps = ("the job's checkpoint on the server holds the run up to its last save: once there is "
                     f"space, POST /jobs/{job_id}/resume resumes it from there and writes the result")
        else:
            keeps = ("no checkpoint of the run could be saved either: the job can be submitted again once "
                     "there is space")
        message = f"the server could not write the run's {os.path.basename(err.path)}: {err.reason}; {keeps}"
        if not reach(lambda: _finish(catalog, job_id, attempt, "failed", message)):
            # Claimed again meanwhile, and the holder may have ended the job and removed this
            # attempt's folder (_remove_what_lost_attempts_left), which is why the write failed.
            reach(lambda: _leave_to_the_holder(catalog, job_id, output_dir, checkpoint))
            return "superseded"
        log.error("job %s: %s", job_id, err)
        return "failed"
    except Exception as err:    # a bug must not leave the job 'running' forever
        # The job's owner reads its message over the API: the traceback, which named the server's
        # files and code (2026-12-25), goes to the worker's log (raised on to Celery or the embedded
        # worker, which log it) and the message says where it is.
        message = f"internal error: {type(err).__name__}: {first_line(err)} (the worker's log has its traceback)"
        if os.path.exists(checkpoint):      # kept: an error of the server's (memory, say) may not recur
            message += f"; its checkpoint is kept, and POST /jobs/{job_id}/resume tries again from it"
        if not reach(lambda: _finish(catalog, job_id, attempt, "failed", message)):
            reach(lambda: _leave_to_the_holder(catalog, job_id, output_dir, checkpoint))
        raise
    summary = outcome.summary
    if state["superseded"]:
        reach(lambda: _leave_to_the_holder(catalog, job_id, output_dir, checkpoint))
        return "superseded"
    if summary["status"] == "suspended":
        reach(lambda: _suspended(catalog, job_id, attempt, summary["reason"]))
        return "suspended"
    if summary["status"] == "completed":
        status, message = "successful", "completed"
    elif state["limit"]:
        status, message = "failed", f"wall-clock limit of {settings.max_wall_clock_s:g} s reached"
    elif summary["status"] == "cancelled":
        status, message = "dismissed", "cancelled: the results computed so far are kept"
    else:
        status, message = "failed", summary["reason"]
    if not reach(lambda: _finish(catalog, job_id, attempt, status, message, output, summary)):
        reach(lambda: _leave_to_the_holder(catalog, job_id, output_dir, checkpoint))
        return "superseded"
    # Every ended job's result file holds what its run computed, a failed one's too, and no job runs
    # again once ended: a failed job kept its checkpoint, the size of its whole state, as long as it
    # was kept (2026-12-25). (A result file the disk refused keeps it: OutputWriteError above.)
    if os.path.exists(checkpoint):
        os.unlink(checkpoint)
    _remove_what_lost_attempts_left(settings.job_dir(job_id), output_dir)
    return status


def _remove_what_lost_attempts_left(job_dir, own_output_dir):
    """Once an attempt's outcome is the job's: the result folders of the job's other attempts and the
    temporaries (``.tmp-*``) of checkpoint saves that a worker was killed in. A job whose first
    worker was killed (SIGKILL, an out-of-memory kill) kept that attempt's folder, and any
    half-saved checkpoint, as long as the job (2026-12-25). A run still alive on a claim it lost
    removes its own folder (``_leave_to_the_holder``), and a checkpoint save whose temporary goes
    does not stop it (engine.runner's checkpoint saver)."""
    for name in os.listdir(job_dir):
        path = os.path.join(job_dir, name)
        if name.startswith("attempt-") and path != own_output_dir:
            shutil.rmtree(path, ignore_errors=True)
        elif name.startswith(".tmp-"):
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass


# Where the catalog cannot be reached (service.catalog.UNREACHABLE: a database restarting, a
# network that drops), a run's progress report skips it and the run goes on, reporting again at its
# next report: a report carries no result, and a run whose job was taken from it meanwhile (lost for
# longer than stale_after_s) learns so at its first report that lands. Its outcome (finished,
# suspended, superseded) is tried again until the catalog answers, for up to stale_after_s, after
# which the job is taken as lost anyway and resumed from its checkpoint. Until 2026-12-25 the run
# stopped at the first report as an internal error, its work since the last checkpoint gone.
def _until_reached(step, job_id, give_up_s):
    """``step()``'s answer, tried again while it raises UNREACHABLE, every 0.5 s doubling to
    5 s, until ``give_up_s`` have passed (then the last error is raised)."""
    deadline = time.monotonic() + give_up_s
    pause, since = 0.5, None
    while True:
        try:
            answer = step()
        except UNREACHABLE as err:
            if since is None:
                since = time.monotonic()
                log.warning("job %s: the catalog cannot be reached to record the run's outcome (%s); "
                            "trying again for up to %g s", job_id, first_line(err), give_up_s)
            if time.monotonic() + pause > deadline:
                raise
            time.sleep(pause)
            pause = min(2.0 * pause, 5.0)
            continue
        if since is not None:
            log.warning("job %s: the run's outcome recorded after %.1f s", job_id, time.monotonic() - since)
        return answer


def _leave_to_the_holder(catalog, job_id, output_dir, checkpoint):
    """A run that lost its claim removes what it wrote: its result folder, and the checkpoint if the
    job has ended meanwhile (a checkpoint it wrote after the holder finished and removed its own would
    otherwise stay; while the holder runs, the checkpoint is the holder's to resume from)."""
    shutil.rmtree(output_dir, ignore_errors=True)
    with catalog.session() as s:
        job = s.get(Job, job_id)
        ended = job is None or job.status in ("successful", "dismissed")
    if ended:
        try:
            os.unlink(checkpoint)
        except FileNotFoundError:
            pass


def attempt_dir(settings, job_id, attempt):
    """The folder attempt number ``attempt`` of a job writes its result files (HDF5, XDMF, plots) to."""
    return os.path.join(settings.job_dir(job_id), f"attempt-{attempt}")


def _suspended(catalog, job_id, attempt, reason):
    with catalog.session() as s, s.begin():
        job = s.get(Job, job_id, with_for_update=True)
        if job is None or job.attempts != attempt:
            return
        job.status = "accepted"
        job.attempts -= 1            # a clean hand-over is not a lost attempt
        job.message = f"{reason}: its worker shut down; the next worker resumes it"
        job.updated = now()


def mark_lost(catalog, job_id):
    """A suspended job that could not be queued again: mark it running and long quiet, so that the
    next sweep of lost jobs (``take_lost_jobs``, in every worker) requeues it."""
    with catalog.session() as s, s.begin():
        job = s.get(Job, job_id, with_for_update=True)
        if job is not None and job.status == "accepted":
            job.status = "running"
            job.updated = dt.datetime(2000, 1, 1, tzinfo=dt.timezone.utc)


def _finish(catalog, job_id, attempt, status, message, output=None, summary=None):
    with catalog.session() as s, s.begin():
        job = s.get(Job, job_id, with_for_update=True)
        if job is None or job.attempts != attempt or job.status != "running":
            return False        # claimed again meanwhile: the other run writes the outcome
        job.status = status
        job.message = message
        job.finished = job.updated = now()
        if status == "successful":
            job.progress = 100.0
            job.eta_s = 0.0
        if output is not None and os.path.exists(output):
            job.result_path = output
            job.result_sha256 = _sha256(output)
            job.result_bytes = os.path.getsize(output)
        if summary is not None:
            job.summary = _jsonable(summary)
            if summary.get("spheres") is not None:
                job.spheres = int(summary["spheres"])    # as built: the spec's count is an expectation
            for name in METRICS:
                setattr(job, name, metric_value(summary, name))
    return True


def _jsonable(value):
    import json
    import math

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x
    return clean(json.loads(json.dumps(value, default=lambda x: x.item() if hasattr(x, "item") else str(x))))


def pending_jobs(catalog, stale_after_s=600.0):
    """Ids of accepted jobs, oldest first, after taking back running jobs whose worker went quiet."""
    take_lost_jobs(catalog, stale_after_s)
    with catalog.session() as s:
        return list(s.scalars(select(Job.id).where(Job.status == "accepted").order_by(Job.created)).all())


def _lost(query, stale_after_s):
    """``query`` restricted to running jobs whose progress has not been written for ``stale_after_s``."""
    return query.where(Job.status == "running", Job.updated < now() - dt.timedelta(seconds=stale_after_s))


def sweep_period_s(stale_after_s):
    """How often a worker sweeps for lost jobs: a quarter of the staleness, within 0.5-300 s."""
    return min(max(stale_after_s / 4.0, 0.5), 300.0)


def take_lost_jobs(catalog, stale_after_s):
    """Ids of running jobs whose worker went quiet for ``stale_after_s``, each set back to accepted
    under a row lock, so that two workers sweeping together requeue it once; the caller queues them."""
    taken = []
    with catalog.session() as s, s.begin():
        for job in s.scalars(_lost(select(Job), stale_after_s).order_by(Job.created).with_for_update()).all():
            updated = job.updated if job.updated.tzinfo else job.updated.replace(tzinfo=dt.timezone.utc)  # SQLite
            quiet = (now() - updated).total_seconds()
            job.message = f"requeued: its worker stopped reporting {quiet:.0f} s ago; resumes from its checkpoint"
            job.status = "accepted"
            job.updated = now()
            taken.append(job.id)
    return taken
