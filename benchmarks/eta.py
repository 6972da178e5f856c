"""How far off is a run's ETA, read from its progress with nothing known before it, and read with what
an earlier run of the same spec recorded (engine.progress.RunProgress)?

    python benchmarks/eta.py                                      # the demo
    python benchmarks/eta.py --spec examples/thesis_like_mat.json
    python benchmarks/eta.py --tile 2 --earlier-seed 2            # the demo on 4x its area, read by seed 2

One run of the spec, in this process, without writing files. Every progress report is kept with its
time. Then, for each report, the ETA a job's worker and `fibredem run`'s bar would have given
(engine.progress.RemainingTime: this run's pace since its first report over what is left) is
computed three ways, from the run's progress with
- ``equal``: every stage the same share, its fraction as reported (nothing known before the run);
- ``shares``: each stage's share its steps in the earlier run, its fraction as reported;
- ``learned``: as ``shares``, and the stage's fraction mapped onto its steps through the earlier
  run's ``progress_steps`` (what a job or ``fibredem run`` does after an earlier run of its spec);
and ``tqdm, equal`` and ``tqdm, learned``: the time left a tqdm bar gives over the ``equal`` and
``learned`` progress (its rate a moving average of its last updates), which `fibredem run`'s bar
showed until 2026-12-22.
The run's own records stand in for the earlier run's: the same spec and seed give the same steps
(tests/test_determinism.py), so an earlier run of it would have recorded these. With
``--earlier-seed S`` the spec is also run at seed S (after it), and that run's records are read
instead: a sweep over seeds, whose earlier job built another network from the same recipe;
``--earlier-set material.friction=0.2`` the same with a field changed, a sweep over that field. (A job
or ``fibredem run`` reads no such run, engine.progress.same_run: this measures why.) The ETA is
compared with the time the run then still took (to its last report).

The span measured runs from the first report to the last: before the first, the network is built
and, on a machine's first run, the kernels compile, and no ETA is shown. Prints a table of
ETA / time left at points through that span, then the median of |log(ETA / time
left)| over every report after the first 5 % of the run, and one JSON line.
"""
import argparse
import json
import math
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

POINTS = (0.1, 0.25, 0.4, 0.5, 0.6, 0.75, 0.9)


def trace_of(spec):
    """Run ``spec``: its progress reports as (seconds since the run began, stage, fraction), the
    summary, and the seconds to its last report."""
    from engine.runner import run_spec

    reports = []
    started = time.perf_counter()

    def progress(stage, fraction, message):
        reports.append((time.perf_counter() - started, stage, fraction))
        return False

    outcome = run_spec(spec, plots=False, progress=progress)
    return reports, outcome.summary


def etas(reports, run_progress):
    """(time, ETA) of each report, ETA by engine.progress.RemainingTime over ``run_progress``."""
    from engine.progress import RemainingTime

    remaining = RemainingTime()
    return [(t, remaining(run_progress(stage, fraction), t)) for t, stage, fraction in reports]


def tqdm_etas(reports, run_progress):
    """(time, ETA) of each report as a tqdm bar (its defaults: the rate an exponential moving average
    of the last updates, smoothing 0.3, at most 10 a second) over ``run_progress`` showed it: what
    `fibredem run`'s bar showed until 2026-12-22. The bar is fed the reports on their own clock,
    begun at the first, as the CLI's was."""
    import io

    from tqdm import tqdm

    clock = [reports[0][0]]
    bar, out = None, []
    for t, stage, fraction in reports:
        clock[0] = t
        target = int(1000 * run_progress(stage, fraction))
        if bar is None:
            bar = tqdm(total=1000, initial=target, file=io.StringIO())
            bar._time = lambda: clock[0]
            bar.start_t = bar.last_print_t = t
        if target > bar.n:
            bar.update(target - bar.n)
        d = bar.format_dict
        rate = d["rate"] or ((bar.n - d["initial"]) / d["elapsed"] if d["elapsed"] > 0 else None)
        out.append((t, (1000 - bar.n) / rate if rate else None))
    bar.close()
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spec", help="run spec (JSON); default the demo's (engine.demo.DEMO_SPEC)")
    parser.add_argument("--tile", type=int, default=1, metavar="K",
                        help="run the spec on K x K its area, K^2 times its fibres (threads.py's tiled)")
    parser.add_argument("--earlier-seed", type=int,
                        help="read the run by the records of a run of the spec at this seed (run after it)")
    parser.add_argument("--earlier-set", action="append", default=[], metavar="FIELD=JSON",
                        help="read the run by the records of a run of the spec with this field changed, "
                             "e.g. material.friction=0.2 (run after it; may be repeated)")
    parser.add_argument("--trace", help="write the progress reports (seconds, stage, fraction) to this JSON file")
    args = parser.parse_args()

    from engine.progress import RunProgress, earlier_progress
    from engine.spec import Spec
    from threads import spec_of

    spec = spec_of(args.spec, args.tile)
    reports, summary = trace_of(spec)
    if summary["status"] != "completed":
        raise SystemExit(f"the run ended {summary['status']}: {summary.get('reason')}")
    steps = [s["steps"] for s in summary["stages"]]
    seconds = [s["wall_clock_s"] for s in summary["stages"]]
    n = len(spec.protocol)
    spec_json = json.loads(spec.model_dump_json())
    read_by = summary
    changes = ([f"seed={args.earlier_seed}"] if args.earlier_seed is not None else []) + args.earlier_set
    if changes:
        document = json.loads(spec.model_dump_json())
        for change in changes:
            field, _, value = change.partition("=")
            *path, last = field.split(".")
            target = document
            for key in path:
                target = target[key]
            if last not in target:
                raise SystemExit(f"--earlier-set {change}: the spec has no field {field}")
            target[last] = json.loads(value)
        _, read_by = trace_of(Spec.model_validate(document))
        if read_by["status"] != "completed":
            raise SystemExit(f"the run with {', '.join(changes)} ended {read_by['status']}")
        print(f"read by a run with {', '.join(changes)}: stage steps "
              + ", ".join(str(s["steps"]) for s in read_by["stages"]))
    # (As if the changed run had run this spec: a job or fibredem run reads only a run of the same
    # spec, engine.progress.same_run; this measures what reading another would do.)
    earlier = earlier_progress(spec_json, spec_json, read_by["stages"], read_by["engine_version"])
    ways = {"equal": RunProgress(n),
            "shares": RunProgress(n, [dict(s, progress_steps=None) for s in earlier]),
            "learned": RunProgress(n, earlier)}
    if args.trace:
        with open(args.trace, "w") as f:
            json.dump({"reports": reports, "stage_steps": steps}, f)
    # The span measured: from the first report to the last. Before the first come building the
    # network and, on a machine's first run, compiling the kernels: no ETA is shown then.
    begin, end = reports[0][0], reports[-1][0]
    curves = {name: etas(reports, run_progress) for name, run_progress in ways.items()}
    curves["tqdm, equal"] = tqdm_etas(reports, ways["equal"])
    curves["tqdm, learned"] = tqdm_etas(reports, ways["learned"])

    def ratio_at(curve, share_of_run):
        for t, eta in curve:
            if t >= begin + share_of_run * (end - begin) and eta is not None and end - t > 0:
                return eta / (end - t)
        return None

    print(f"{len(reports)} progress reports over {end - begin:.1f} s (the first {begin:.1f} s after the start); stages "
          + ", ".join(f"{s.kind} {k} steps ({100 * k / sum(steps):.0f} %) in {w:.1f} s"
                      for s, k, w in zip(spec.protocol, steps, seconds)))
    print(f"{'through the run':>16} | " + " | ".join(f"{'ETA/left, ' + name:>22}" for name in curves))
    table = {name: {} for name in curves}
    for p in POINTS:
        row = []
        for name, curve in curves.items():
            r = ratio_at(curve, p)
            table[name][str(p)] = r
            row.append(f"{'-' if r is None else f'{r:.2f}':>22}")
        print(f"{100 * p:>15.0f}% | " + " | ".join(row))
    medians = {}
    for name, curve in curves.items():
        errors = [abs(math.log(eta / (end - t))) for t, eta in curve
                  if eta is not None and eta > 0 and begin + 0.05 * (end - begin) <= t < end]
        medians[name] = statistics.median(errors) if errors else None
    print("median |log(ETA/left)| after 5 %: "
          + ", ".join(f"{name} {m:.3f} (a factor {math.exp(m):.2f})" for name, m in medians.items()))
    print(json.dumps({"spec": args.spec or "demo", "tile": args.tile, "seed": spec.seed,
                      "earlier_changes": changes, "seconds": end - begin, "first_report_s": begin,
                      "stage_steps": steps,
                      "stage_wall_clock_s": seconds, "eta_over_left": table,
                      "median_abs_log_error": medians}))


if __name__ == "__main__":
    main()
