"""A whole run at several numba thread counts, in paired rounds: does another thread pay on this spec?

    python benchmarks/threads.py                                  # the demo, 1 and 2 threads, 3 rounds
    python benchmarks/threads.py --spec examples/thesis_like_mat.json --threads 1,2 --rounds 5
    python benchmarks/threads.py --tile 2 --rounds 2             # the demo on 4x its area: 2,880 spheres
    python benchmarks/threads.py --threads 1,2,2a                 # 2a: up to 2, run_spec(adaptive_threads=True)

``throughput.py`` times the step on a fixed state in windows of thousands of steps. A run is more
than that: short chunks between quasi-static checks (``quasi_static.check_every``, 500 steps), the
checks themselves, a pair list rebuilt as the mat moves. On the demo's 720 spheres the two disagree:
``throughput.py`` on the demo's final state has 2 threads 1.34x faster than 1, while whole demo runs
in turn have read either way (2026-12-21: ``benchmarks/results/threads_demo.txt``).

Each run is a process of its own (numba's thread pool is sized once per process), runs the spec's
protocol through ``engine.runner.run_spec`` without writing files, and reports its wall clock, the
time inside ``Simulation.run`` (the kernels, with the pair-list rebuilds) and the steps. Within a
round every thread count runs once, in an order that alternates from round to round, never two at
once. The ratio of each count's time to the first count's in the same round is the measurement: on a
shared machine the pace drifts by up to 2x within minutes, so only ratios from one round compare.
The runs must agree on the steps and the peak pressure (a thread count changes no number:
``tests/test_determinism.py``); the script stops if they do not.

Prints a table, then one JSON line per thread count.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def tiled(document, tile):
    """The spec ``document`` (a generated network) on ``tile`` x ``tile`` its area: the box's x and y
    and the fibre count scaled so that the mat has the same grammage, and so about ``tile**2`` times
    the spheres of the same kind of network (other draws: it is not the original mat repeated)."""
    document = json.loads(json.dumps(document))
    if document.get("network", {}).get("kind") != "generated":
        raise SystemExit("--tile: the spec's network must be generated (network.kind: generated)")
    document["box"]["length"][0] *= tile
    document["box"]["length"][1] *= tile
    document["network"]["fibres"]["count"] *= tile * tile
    return document


def spec_of(spec_path, tile=1):
    """The Spec of ``spec_path`` (JSON; None: the demo's, engine.demo.DEMO_SPEC) on ``tile`` x ``tile``
    its area (``tiled``)."""
    from engine.demo import DEMO_SPEC
    from engine.spec import Spec

    if spec_path is None:
        document = DEMO_SPEC
    else:
        with open(spec_path) as f:
            document = json.load(f)
    return Spec.model_validate(tiled(document, tile) if tile != 1 else document)


def one_run(spec_path, count, tile=1):
    """Run the spec at ``count`` numba threads in this process ("2", or "2a": up to 2, the run choosing
    as it goes, engine.thread_count): its timings and what it computed."""
    import numba
    threads, adaptive = int(count.rstrip("a")), count.endswith("a")
    numba.set_num_threads(threads)
    from engine.runner import run_spec
    from engine.simulation import Simulation

    spec = spec_of(spec_path, tile)
    stepping = {"s": 0.0}
    run = Simulation.run

    def timed_run(self, *args, **kwargs):
        started = time.perf_counter()
        try:
            return run(self, *args, **kwargs)
        finally:
            stepping["s"] += time.perf_counter() - started

    Simulation.run = timed_run
    started = time.perf_counter()
    outcome = run_spec(spec, plots=False, adaptive_threads=adaptive)
    wall = time.perf_counter() - started
    summary = outcome.summary
    return {"threads": count, "wall_s": wall, "stepping_s": stepping["s"], "steps": summary["steps"],
            "spheres": summary["spheres"], "rebuilds": outcome.sim.rebuilds,
            "max_pressure_pa": summary.get("max_pressure_pa"), "status": summary["status"],
            "thread_switches": summary.get("thread_switches", [])}


def _switches(run):
    """An adaptive run's switches as 2>1>2 (the count it started at, then each it switched to)."""
    if not run["threads"].endswith("a"):
        return ""
    switches = run["thread_switches"]
    return ">".join([run["threads"].rstrip("a")] + [str(to) for _, to in switches]) if switches else "none"


def child(spec_path, count, tile):
    env = dict(os.environ, NUMBA_NUM_THREADS=count.rstrip("a"))
    command = [sys.executable, os.path.abspath(__file__), "--child", count, "--tile", str(tile)]
    if spec_path is not None:
        command += ["--spec", spec_path]
    done = subprocess.run(command, env=env, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"the {count}-thread run failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spec", help="run spec (JSON); default the demo's (engine.demo.DEMO_SPEC)")
    parser.add_argument("--threads", default="1,2", help="comma-separated thread counts, N or Na (adaptive, up to N); the first is the base")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--tile", type=int, default=1, metavar="K",
                        help="run the spec on K x K its area, K^2 times its fibres (a generated network)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(one_run(args.spec, args.child, args.tile)))
        return 0
    if args.tile < 1:
        raise SystemExit(f"--tile {args.tile}: at least 1")
    counts = args.threads.split(",")
    if len(counts) < 2 or len(set(counts)) != len(counts) or \
            not all(c.rstrip("a").isdigit() and int(c.rstrip("a")) >= 1 and c.count("a") <= 1 for c in counts):
        raise SystemExit(f"--threads {args.threads}: give two or more distinct counts >= 1")
    if args.rounds < 1:
        raise SystemExit(f"--rounds {args.rounds}: at least one")
    runs = {t: [] for t in counts}
    name = (args.spec or "demo") + (f" tiled {args.tile}x{args.tile}" if args.tile != 1 else "")
    print(f"# {args.spec or 'the demo (engine.demo.DEMO_SPEC)'}"
          f"{f' on {args.tile} x {args.tile} its area' if args.tile != 1 else ''}, threads {counts}, "
          f"{args.rounds} rounds, {os.cpu_count()} CPUs")
    print(f"{'round':>5} {'threads':>7} {'wall s':>8} {'stepping s':>10} {'steps':>9} {'rebuilds':>8} "
          f"{'x base':>7}  switches (adaptive)")
    for r in range(args.rounds):
        order = counts if r % 2 == 0 else counts[::-1]
        this_round = {t: child(args.spec, t, args.tile) for t in order}
        base = this_round[counts[0]]
        for t in counts:
            run = this_round[t]
            if (run["steps"], run["max_pressure_pa"], run["status"]) != \
                    (base["steps"], base["max_pressure_pa"], base["status"]):
                raise SystemExit(f"round {r}: the {t}-thread run computed something else than the "
                                 f"{counts[0]}-thread run: {run} against {base}")
            run["ratio_to_base"] = run["wall_s"] / base["wall_s"]
            runs[t].append(run)
            print(f"{r:>5} {t:>7} {run['wall_s']:>8.1f} {run['stepping_s']:>10.1f} {run['steps']:>9} "
                  f"{run['rebuilds']:>8} {run['ratio_to_base']:>7.2f}  {_switches(run)}", flush=True)
    for t in counts[1:]:
        ratios = [run["ratio_to_base"] for run in runs[t]]
        print(f"# {t} threads / {counts[0]} thread(s), time per round: median {statistics.median(ratios):.2f} "
              f"(range {min(ratios):.2f}-{max(ratios):.2f}); under 1: {t} threads faster")
    for t in counts:
        walls = [run["wall_s"] for run in runs[t]]
        print(json.dumps({"spec": name, "threads": t, "rounds": args.rounds,
                          "median_wall_s": statistics.median(walls), "wall_s": walls,
                          "ratio_to_base": [run["ratio_to_base"] for run in runs[t]],
                          "steps": runs[t][0]["steps"], "spheres": runs[t][0]["spheres"],
                          "max_pressure_pa": runs[t][0]["max_pressure_pa"],
                          "thread_switches": [run["thread_switches"] for run in runs[t]]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
