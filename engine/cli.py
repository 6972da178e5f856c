"""``fibredem`` command line: run, validate, show, plot, schema, demo, compile (service commands join in service/)."""
import argparse
import json
import math
import os
import select
import signal
import sys
import time


def _load_spec(path):
    """The validated spec, or None after printing every bad field to stderr."""
    from pydantic import ValidationError

    from .spec import Spec, field_errors

    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        print(f"{path}: no such file", file=sys.stderr)
        return None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as err:
        print(f"{path}: cannot read it as a JSON spec ({err})", file=sys.stderr)
        return None
    try:
        return Spec.model_validate_json(text)
    except ValidationError as err:
        try:
            document = json.loads(text)
        except ValueError:
            document = None
        lines = [f"{path}: invalid"]
        for e in field_errors(err.errors(include_url=False), document):
            where = ".".join(str(p) for p in e["loc"]) or "(the document)"
            got = "" if e["input"] is None else f" (got {e['input']!r})"
            lines.append(f"{where}: {e['msg']}{got}")
        print("\n".join(lines), file=sys.stderr)
        return None


def _schema(args):
    from .spec import Spec

    print(json.dumps(Spec.model_json_schema(), indent=2))
    return 0


def _validate(args):
    spec = _load_spec(args.spec)
    if spec is None:
        return 2
    n = spec.sphere_count()
    drawn = spec.network.kind == "generated" and spec.network.fibres.length.kind != "fixed"
    count = "?" if n is None else f"about {n}" if drawn else n
    print(f"{args.spec}: valid ({count} spheres{', the expected count of the drawn lengths;' if drawn else ','} "
          f"{len(spec.protocol)} stages)")
    for advice in spec.advisories():
        print(f"advice: {advice}")
    return 0


#: The run bar's layout before its time left (``bar_format``), the same on `fibredem run` and on
#: `fibredem submit --wait` and `demo` (service.cli), whose bar shows a job's ETA.
BAR_LAYOUT = "{l_bar}{bar}| {elapsed}<"


def bar_format(eta_s):
    """The bar's ``bar_format`` with ``eta_s`` (s, or None: "?") as its time left, to the nearest second.
    (The two bars wrote it each its own way, one rounded and one cut to the second below.)"""
    from tqdm import tqdm

    return BAR_LAYOUT + ("?" if eta_s is None else tqdm.format_interval(round(eta_s)))


class _ProgressBar:
    """tqdm bar over the whole protocol (engine.progress.RunProgress): each stage an equal share, or
    with ``earlier`` what an earlier run of the same spec recorded of its stages, their steps.

    The bar starts at the run's first report, where a run resumed from a checkpoint already stands
    part-way (tqdm's ``initial``). Its time left is engine.progress.RemainingTime, as a service job's
    ETA is: this run's pace since its first report (not the earlier run's work over this run's
    minutes), "?" until 1 % is made. tqdm's own, shown until 2026-12-22, is a moving average of the
    rate of its last updates, which swings wherever a stage's fraction runs ahead of its time or
    lags it: on the demo it read 0.11-10.8x the time left and was off by a median factor of
    2.31-2.88 on a first run and 1.26-1.30 on a rerun, against 1.99-2.36 and 1.04-1.10 for this one
    (three runs, ``benchmarks/eta.py``, ``benchmarks/results/eta_demo.txt``). ``clock``: the seconds
    it reads (time.monotonic)."""

    def __init__(self, spec, enabled=True, earlier=None, clock=None):
        from .progress import RemainingTime, RunProgress

        self.kinds = [s.kind for s in spec.protocol]
        self.run_progress = RunProgress(len(self.kinds), earlier)
        self.remaining_time = RemainingTime()
        self.clock = clock or time.monotonic
        self.enabled = enabled
        self.bar = None
        self.stop = False

    def __call__(self, stage, fraction, message):
        n = len(self.kinds)
        overall = self.run_progress(stage, fraction)
        eta_s = self.remaining_time(overall, self.clock())
        target = int(1000 * overall)
        description = f"stage {stage + 1}/{n} {self.kinds[stage]}: {message}"[:60]
        if self.bar is None:
            from tqdm import tqdm
            self.bar = tqdm(total=1000, initial=target, desc=description, disable=not self.enabled, unit="‰",
                            file=sys.stderr, bar_format=bar_format(None))
        self.bar.bar_format = bar_format(eta_s)
        if target > self.bar.n:
            self.bar.update(target - self.bar.n)
        self.bar.set_description_str(description)
        return self.stop

    def activity(self, message):
        """What the run does outside its stages: a line of its own before the bar starts (setting up),
        the bar's description once it has (writing the result). A message too long for the
        description (a checkpoint the disk refused) gets a line of its own above the bar: cut to
        the description's 60 characters, it lost its reason."""
        if not self.enabled:
            return
        if self.bar is None:
            print(f"  {message}", file=sys.stderr, flush=True)
        elif len(message) > 60:
            self.bar.write(f"  {message}", file=sys.stderr)
        else:
            self.bar.set_description_str(message)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _earlier_progress(path, spec):
    """What the result file at ``path`` (the one this run is to replace) recorded of its stages
    (engine.progress.earlier_progress), where that run ran the same spec (apart from its outputs)
    to its end on this engine version; else None."""
    from .errors import ResultFileError
    from .progress import earlier_progress
    from .results import read_summary

    if not path or not os.path.isfile(path):
        return None
    try:
        summary, parameters, _ = read_summary(path)
        earlier_spec = json.loads(parameters["spec"])
    except (ResultFileError, OSError, KeyError, TypeError, ValueError):
        return None         # not a result file this version reads: the bar has equal shares
    if summary.get("status") != "completed":
        return None
    return earlier_progress(json.loads(spec.model_dump_json()), earlier_spec, summary.get("stages"),
                            summary.get("engine_version"))


def make_folder_of(path):
    """None once the folder of ``path`` exists and this user can write to it, else what is wrong."""
    folder = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as err:
        return f"cannot make the folder {folder}: {err.strerror}"
    if not os.access(folder, os.W_OK):
        return f"{folder} is not a folder this user can write to"
    return None


#: ``fibredem run``'s exit status where the run went to its end and its result file could not be
#: written (the others: 0 completed, 2 refused before running, 3 failed, 130 stopped on request), and
#: ``fibredem plot``'s where a plot could not be.
EXIT_NOT_SAVED = 4


def _not_saved(err, checkpoint):
    """What to tell a user whose run ended and whose result file the file system refused: which file,
    why, and where the run's state still is."""
    lines = [f"\n-o: {err}"]
    if checkpoint is not None and os.path.exists(checkpoint):
        lines.append(f"the checkpoint {checkpoint} holds the run up to its last save: once there is space, "
                     "the same command resumes from it and writes the result")
    elif checkpoint is not None:
        lines.append(f"the checkpoint {checkpoint} could not be saved either: nothing of the run was saved")
    else:
        lines.append("nothing of the run was saved; with --checkpoint a run keeps its state on the way "
                     "and a rerun after a failed write resumes from it")
    return "\n".join(lines)


def _run(args):
    from .errors import OutputWriteError, TimeStepError
    from .runner import run_spec

    spec = _load_spec(args.spec)
    if spec is None:
        return 2
    if args.output and not args.output.endswith((".h5", ".hdf5")):
        print("-o: the result file must end in .h5 or .hdf5", file=sys.stderr)
        return 2
    checkpoint = args.checkpoint
    if checkpoint is not None:
        if args.output and os.path.abspath(checkpoint) == os.path.abspath(args.output):
            print("--checkpoint: must not be the result file (-o)", file=sys.stderr)
            return 2
        if not math.isfinite(args.checkpoint_every_s) or args.checkpoint_every_s < 0:
            print(f"--checkpoint-every-s: must be a number of seconds >= 0 (got {args.checkpoint_every_s})",
                  file=sys.stderr)
            return 2
        if os.path.exists(checkpoint):
            from .errors import CheckpointError
            from .results import check_checkpoint
            try:
                check_checkpoint(checkpoint, spec)
            except CheckpointError as err:
                print(f"--checkpoint: {err}", file=sys.stderr)
                return 2
            print(f"resuming from the checkpoint {checkpoint}", file=sys.stderr)
    # The folders are made now: a run must not find out at its end, hours on, that it cannot write.
    for option, path in (("-o", args.output), ("--checkpoint", checkpoint)):
        problem = path and make_folder_of(path)
        if problem:
            print(f"{option}: {problem}", file=sys.stderr)
            return 2
    for advice in spec.advisories():
        print(f"advice: {advice}", file=sys.stderr)
    if not args.output:
        print("advice: no -o: the summary is printed at the end and nothing is saved", file=sys.stderr)
    earlier = _earlier_progress(args.output, spec)
    if earlier is not None and not args.quiet:
        print(f"  progress: read by the steps each stage took in {args.output}, which ran the same spec",
              file=sys.stderr)
    bar = _ProgressBar(spec, enabled=not args.quiet, earlier=earlier)

    def on_stop_signal(signum, frame):
        bar.stop = True    # the run stops after the current chunk and writes what it has

    # Ctrl-C, and SIGTERM (kill, docker stop, a batch scheduler's time limit): both keep what was computed.
    previous = {sig: signal.signal(sig, on_stop_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        outcome = run_spec(spec, output=args.output, progress=bar, checkpoint=checkpoint,
                           checkpoint_every_s=args.checkpoint_every_s, activity=bar.activity,
                           adaptive_threads=args.adaptive_threads)
    except TimeStepError as err:
        print(f"\nnumerics.dt: {err}", file=sys.stderr)
        return 2
    except ValueError as err:
        print(f"\n{args.spec}: {err}", file=sys.stderr)
        return 2
    except OutputWriteError as err:
        print(_not_saved(err, checkpoint), file=sys.stderr)
        return EXIT_NOT_SAVED
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        bar.close()
    if checkpoint is not None and os.path.exists(checkpoint):
        if outcome.summary["status"] == "completed" and args.output:
            os.unlink(checkpoint)      # done and saved: a rerun of the command starts afresh
        elif outcome.summary["status"] == "completed":
            print(f"the checkpoint {checkpoint} holds the completed run's final state, the only copy "
                  "without -o", file=sys.stderr)
        else:
            print(f"the checkpoint {checkpoint} holds the run up to its last save: the same command "
                  "resumes from it", file=sys.stderr)
    _print_summary(outcome.summary, outcome.paths, as_json=args.json)
    return {"completed": 0, "cancelled": 130, "failed": 3}[outcome.summary["status"]]


def _threads_of(summary):
    """The numba threads a run stepped on, as one line: "2", or with adaptive_threads "up to 2, chosen
    as it went: 2 > 1" (each switch in order; engine.thread_count). None for a result file written
    before the summary recorded them (2026-12-22)."""
    most = summary.get("numba_threads")
    if most is None or not summary.get("adaptive_threads"):
        return most
    switches = summary.get("thread_switches") or []
    path = " > ".join(str(count) for count in [most] + [to for _, to in switches])
    return f"up to {most}, chosen as it went: {path if switches else f'{most} throughout'}"


def _print_summary(summary, paths=None, as_json=False):
    if as_json:
        print(json.dumps({"summary": summary, "files": paths or {}}, indent=2))
        return
    keys = ("status", "reason", "spheres", "fibres", "steps", "steps_computed", "simulated_time_s", "dt_s", "wall_clock_s",
            "sphere_steps_per_s", "threads", "settled_svf", "deposited_contacts_per_fibre",
            "deposited_sphere_contacts_per_fibre", "deposited_toll_contacts_per_fibre",
            "deposited_svf_around_fibres", "deposited_toll_contacts_per_fibre_around", "unloaded_svf",
            "unloaded_svf_per_loading",
            "unloaded_svf_change", "unloaded_svf_sustained_per_loading", "unloaded_svf_sustained_change",
            "unloaded_bulk_svf_per_loading", "unloaded_bulk_svf_change",
            "threshold_svf", "van_wyk_n", "van_wyk_k_pa", "van_wyk_r2", "max_pressure_pa", "final_svf",
            "final_contacts_per_fibre", "final_sphere_contacts_per_fibre", "checkpoint_saves_refused",
            "checkpoint_refused_because")
    summary = {**summary, "threads": _threads_of(summary)}
    for k in keys:
        v = summary.get(k)
        if v is None or (isinstance(v, list) and not v):    # not measured, or no cycle to measure it on
            continue
        if isinstance(v, float):
            v = f"{v:.6g}" if math.isfinite(v) else str(v)
        print(f"{k:>40}: {v}")
    for stage in summary.get("stages", []):
        final = stage.get("final") or {}
        svf = final.get("svf")
        p = final.get("pressure_pa")
        seconds = stage.get("wall_clock_s")
        print(f"{'stage ' + str(stage['index']):>40}: {stage['kind']}, {stage['rows']} rows, {stage['steps']} "
              f"steps" + (f" in {seconds:.3g} s" if seconds is not None else "")
              + (f", final SVF {svf:.4g}" if svf else "") + (f", P {p:.4g} Pa" if p else "")
              + (f", contacts retrace loading within {100 * stage['contacts_retrace_max_abs']:.3g} % "
                 f"(RMS {100 * stage['contacts_retrace_rms']:.3g} %, {stage['contacts_retrace_rows']} rows)"
                 if stage.get("contacts_retrace_rms") is not None else "")
              + (f"; sphere pairs within {100 * stage['sphere_contacts_retrace_max_abs']:.3g} %"
                 if stage.get("sphere_contacts_retrace_max_abs") is not None else ""))
    for advice in summary.get("advisories") or []:
        print(f"{'advice':>40}: {advice}")
    for k, v in (paths or {}).items():
        print(f"{k:>40}: {', '.join(v) if isinstance(v, list) else v}")


def _show(args):
    from .errors import ResultFileError
    from .results import read_summary

    try:
        summary, parameters, _ = read_summary(args.result)
    except ResultFileError as err:
        print(err, file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"summary": summary, "parameters": parameters}, indent=2))
    else:
        print(f"{args.result}: engine {parameters.get('engine_version')}, commit {parameters.get('git_commit')}")
        _print_summary(summary)
    return 0


def _plot(args):
    from .plots import write_plots
    from .results import read_stages, read_summary

    from .errors import OutputWriteError, ResultFileError

    try:
        summary, _, curves = read_summary(args.result)
    except ResultFileError as err:
        print(err, file=sys.stderr)
        return 2
    try:
        paths = write_plots(args.result, curves, summary, read_stages(args.result))
    except OutputWriteError as err:
        print(err, file=sys.stderr)
        return EXIT_NOT_SAVED
    for p in paths:
        print(p)
    return 0


def _demo(args):
    from .demo import run_demo

    return run_demo(args.directory)


def _compile(args):
    from .warmup import main as warm_up

    return warm_up()


def build_parser():
    """The engine's commands; ``service.cli`` adds the service's to the same parser."""
    parser = argparse.ArgumentParser(prog="fibredem", description="DEM of fibre networks")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="deposit, compress and unload a small network; print its metrics")
    demo.add_argument("directory", nargs="?", default="fibredem-demo", help="where results go")
    demo.set_defaults(func=_demo)
    schema = sub.add_parser("schema", help="print the JSON Schema of a run spec")
    schema.set_defaults(func=_schema)
    validate = sub.add_parser("validate", help="check a spec and name every bad field")
    validate.add_argument("spec")
    validate.set_defaults(func=_validate)
    run = sub.add_parser("run", help="run a spec; -o writes the HDF5 result (+ .xdmf, plots) atomically")
    run.add_argument("spec")
    run.add_argument("-o", "--output", help="result file, .h5")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    run.add_argument("--checkpoint", metavar="PATH", help="save the run's whole state here (atomically) "
                     "after every stage, and inside deposit, compress and unload stages after the first "
                     "increment every --checkpoint-every-s; a run that finds the file resumes from it and "
                     "ends bitwise where an uninterrupted run would (the file must come from the same "
                     "spec); removed once the run completes and its -o file is written, kept otherwise")
    run.add_argument("--adaptive-threads", action="store_true",
                     help="choose numba's thread count as the run goes, up to NUMBA_NUM_THREADS, by timing the "
                          "step at two counts every minute (the results do not change; see engine/thread_count.py)")
    run.add_argument("--checkpoint-every-s", type=float, default=300.0, metavar="SECONDS",
                     help="seconds between checkpoints inside a stage (default 300; 0: every increment)")
    run.set_defaults(func=_run)
    show = sub.add_parser("show", help="summary of a result file")
    show.add_argument("result")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=_show)
    plot = sub.add_parser("plot", help="(re)write the PNG plots of a result file")
    plot.add_argument("result")
    plot.set_defaults(func=_plot)
    compile_ = sub.add_parser("compile", help="compile every kernel into numba's on-disk cache (NUMBA_CACHE_DIR), "
                              "so that a fresh machine's or image's first run starts at once")
    compile_.set_defaults(func=_compile)
    return parser, sub


def _stdout_reader_gone():
    """Whether standard output is a pipe whose reading end was closed: poll reports POLLERR on its
    writing end on Linux (POLLHUP taken too, for systems that report that instead)."""
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & (select.POLLERR | select.POLLHUP) for _, events in poll.poll(0))
    except (AttributeError, OSError, ValueError):        # no poll here, or stdout is no file
        return False


def stdout_gone(err):
    """The exit status of a command whose reader went away (``fibredem show OUT.h5 | head``): one line
    of the reader's choosing is not an error worth a traceback. Standard output is pointed at the null
    device so that the interpreter's last flush at exit does not raise again (Python's signal module
    documentation, "Note on SIGPIPE"). A broken pipe that is not standard output's (a socket's) is
    raised again: that one is an error."""
    if not _stdout_reader_gone():
        raise err
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 1


def main(argv=None):
    parser, _ = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError as err:
        return stdout_gone(err)


if __name__ == "__main__":
    sys.exit(main())
