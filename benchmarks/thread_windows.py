"""One process, one state: windows of steps at 1 and N numba threads in turn. Does the second thread pay
at this moment on this machine?

    python benchmarks/thread_windows.py                          # the demo on 2 x 2 its area, 150,000 steps in
    python benchmarks/thread_windows.py --tile 1 --at 300000 --rounds 10

``threads.py`` times whole runs, each in a process of its own, and on this project's 2-core machine
has had 2 threads from 0.64x to 1.37x the time of one on the same spec. This script takes the thread
count out of everything else: it runs the spec's protocol at N threads up to step ``--at`` (a deposit
in progress by default), stops there, and then times windows of ``--steps`` steps on that state,
switching the count with ``numba.set_num_threads`` between windows (1, N, then N, 1, ...). The state
moves on from window to window, the same for both counts: a window's result does not depend on the
thread count (tests/test_determinism.py), so the pairs compare the same work. Repeated over minutes it
shows whether the machine's second core is there.

Prints a table (microseconds per step and the ratio in each pair) and one JSON line.
"""
import argparse
import json
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spec", help="run spec (JSON); default the demo's (engine.demo.DEMO_SPEC)")
    parser.add_argument("--tile", type=int, default=2, metavar="K", help="K x K the spec's area (threads.spec_of)")
    parser.add_argument("--at", type=int, default=150_000, help="the step at which the windows start")
    parser.add_argument("--steps", type=int, default=2000, help="steps per window")
    parser.add_argument("--rounds", type=int, default=6, help="pairs of windows")
    parser.add_argument("--threads", type=int, default=2, help="the count compared with one thread")
    args = parser.parse_args()
    for name in ("tile", "at", "steps", "rounds"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name}: at least 1")
    if args.threads < 2:
        raise SystemExit("--threads: at least 2")
    os.environ.setdefault("NUMBA_NUM_THREADS", str(args.threads))
    import numba

    from engine.protocol import Cancelled, ProtocolRunner
    from engine.runner import make_simulation
    from threads import spec_of

    if numba.config.NUMBA_NUM_THREADS < args.threads:
        raise SystemExit(f"--threads {args.threads}: numba's pool has {numba.config.NUMBA_NUM_THREADS} "
                         f"(NUMBA_NUM_THREADS)")
    spec = spec_of(args.spec, args.tile)
    numba.set_num_threads(args.threads)
    scene, sim = make_simulation(spec)
    runner = ProtocolRunner(spec, scene, sim, progress=lambda stage, fraction, message: sim.step >= args.at)
    try:
        runner.run()
    except Cancelled:
        pass
    pairs = 0 if sim.pairs is None else sim.pairs.i.shape[0]
    print(f"# {args.spec or 'the demo'}{f' on {args.tile} x {args.tile} its area' if args.tile != 1 else ''}: "
          f"{scene.n_spheres} spheres, windows from step {sim.step} ({pairs} listed pairs), {args.steps} steps "
          f"each, 1 and {args.threads} threads in turn, {os.cpu_count()} CPUs")
    print(f"{'pair':>4} {'clock':>8} {'1 thread us/step':>16} {f'{args.threads} threads us/step':>17} {'ratio':>6}")
    per_step = {1: [], args.threads: []}
    for r in range(args.rounds):
        order = (1, args.threads) if r % 2 == 0 else (args.threads, 1)
        for t in order:
            numba.set_num_threads(t)
            started = time.perf_counter()
            sim.run(args.steps, chunk=args.steps)
            per_step[t].append(1e6 * (time.perf_counter() - started) / args.steps)
        one, many = per_step[1][-1], per_step[args.threads][-1]
        print(f"{r:>4} {time.strftime('%H:%M:%S')} {one:>16.1f} {many:>17.1f} {many / one:>6.2f}", flush=True)
    ratios = [b / a for a, b in zip(per_step[1], per_step[args.threads])]
    print(f"# {args.threads} threads / 1 thread, time per step: median {statistics.median(ratios):.2f} "
          f"(range {min(ratios):.2f}-{max(ratios):.2f}); under 1: {args.threads} threads faster")
    print(json.dumps({"spec": args.spec or "demo", "tile": args.tile, "spheres": scene.n_spheres,
                      "from_step": args.at, "steps_per_window": args.steps, "threads": args.threads,
                      "us_per_step_1": per_step[1], f"us_per_step_{args.threads}": per_step[args.threads],
                      "ratios": ratios, "median_ratio": statistics.median(ratios)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
