"""Two builds of the engine timed on one state in alternating windows.

On a shared machine the speed drifts by tens of percent within minutes (2026-12-15: the three windows
of one invocation of ``throughput.py`` up to 20 % apart), so two builds timed in separate invocations
differ by the machine as much as by the code. Here the base build (a git revision, ``--base``) and
the working tree's build each hold the same state in a process of its own, built by its own
``benchmarks/throughput.py``, and take turns: each round times one window of each, in alternating
order, never both at once. The ratio of the two windows of a round is the measurement; the median of
those ratios is what to quote, and their spread says how far to trust it.

    python benchmarks/ab.py --base HEAD --cases result-4x4-shuffled:OUT.h5 --threads 2 --steps 300 --rounds 9

With ``--base-cases`` the base side runs other cases than ``--cases`` (one for one), and ``--base
worktree`` makes it the working tree's build too: that times two states of one build against each other
the same way, e.g. the fibres in random order against the Z-order of ``network.numbering: spatial``:

    python benchmarks/ab.py --base worktree --base-cases result-4x4-shuffled:OUT.h5 \
        --cases result-4x4-spatial:OUT.h5

The base revision's tree is unpacked once into ``~/.cache/fibredem/ab/<commit>`` (numba caches its
kernels there). After the rounds the two states are compared: "bitwise" says whether the builds still
agree to the last bit (positions, velocities, orientations, angular velocities, loads); where the two
sides ran different cases it is not asked (null).

Prints a table, then one JSON line per case.
"""
import argparse
import hashlib
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def base_tree(revision):
    """(directory holding the revision's tree, commit)."""
    commit = subprocess.run(["git", "-C", ROOT, "rev-parse", revision], check=True, capture_output=True,
                            text=True).stdout.strip()
    target = os.path.join(os.path.expanduser("~"), ".cache", "fibredem", "ab", commit)
    if not os.path.isdir(target):
        unpack = target + ".unpacking"
        os.makedirs(unpack, exist_ok=True)
        archive = subprocess.run(["git", "-C", ROOT, "archive", commit, "engine", "benchmarks"], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", unpack], input=archive, check=True)
        os.rename(unpack, target)   # whole or not at all
    return target, commit


def worker(root, case, warmup_steps):
    """One build's side: build the case, warm up, then on each stdin line ``run N`` advance N steps
    and print the seconds; ``digest`` prints a hash of the state."""
    sys.path[:0] = [root, os.path.join(root, "benchmarks")]
    import numpy as np

    import engine
    import throughput

    assert os.path.dirname(os.path.abspath(engine.__file__)) == os.path.join(root, "engine"), engine.__file__
    sim = throughput.build(case)
    sim.run(warmup_steps)
    print(f"ready {sim.particles.position.shape[0]}", flush=True)
    for line in sys.stdin:
        word, *rest = line.split()
        if word == "run":
            t0 = time.perf_counter()
            sim.run(int(rest[0]), chunk=int(rest[0]))
            print(time.perf_counter() - t0, flush=True)
        elif word == "digest":
            h = hashlib.sha256()
            ps = sim.particles
            for a in (ps.position, ps.velocity, ps.orientation, ps.angular_velocity, ps.force, ps.torque):
                h.update(np.ascontiguousarray(a).tobytes())
            print(h.hexdigest(), flush=True)


def measure(cases, roots, threads, steps, rounds, warmup_steps):
    """Time ``cases[name]`` on the build in ``roots[name]`` for name in base, new (see the module
    docstring); one row."""
    import numpy as np

    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
    procs = {}
    sizes = {}
    for name, root in roots.items():
        case = cases[name]
        procs[name] = subprocess.Popen(
            [sys.executable, os.path.abspath(__file__), "--worker", root, "--cases", case,
             "--warmup-steps", str(warmup_steps)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=root)
        # One at a time: builds and warm-ups must not overlap the other's either.
        reply = procs[name].stdout.readline().split()
        if not reply or reply[0] != "ready":
            raise SystemExit(f"{name} build did not start on {case}")
        sizes[name] = int(reply[1])
    if sizes["base"] != sizes["new"]:
        raise SystemExit(f"the two cases hold {sizes['base']} and {sizes['new']} spheres: not one scene")
    n = sizes["new"]
    case = cases["new"] if cases["new"] == cases["base"] else f"{cases['base']} -> {cases['new']}"

    def ask(name, line):
        procs[name].stdin.write(line + "\n")
        procs[name].stdin.flush()
        return procs[name].stdout.readline().strip()

    seconds = {"base": [], "new": []}
    ratios = []
    for r in range(rounds):
        this = {}
        for name in (("base", "new") if r % 2 == 0 else ("new", "base")):
            this[name] = float(ask(name, f"run {steps}"))
            seconds[name].append(this[name])
        ratios.append(this["base"] / this["new"])
        print(f"{case}: round {r + 1}/{rounds}: base {this['base']:.3f} s, new {this['new']:.3f} s, "
              f"new/base {ratios[-1]:.3f}", file=sys.stderr, flush=True)
    # Two different cases (another numbering: the same spheres in another order) cannot agree bitwise.
    bitwise = ask("base", "digest") == ask("new", "digest") if cases["new"] == cases["base"] else None
    for p in procs.values():
        p.stdin.close()
        p.wait()
    return {
        "scene": case, "spheres": n, "threads": threads, "steps": steps, "rounds": rounds,
        "base_sphere_steps_per_s": n * steps / float(np.median(seconds["base"])),
        "new_sphere_steps_per_s": n * steps / float(np.median(seconds["new"])),
        "speedup_median": float(np.median(ratios)), "speedup_min": float(np.min(ratios)),
        "speedup_max": float(np.max(ratios)), "ratios": ratios,
        "windows_s": seconds, "bitwise": bitwise,
        "base_case": cases["base"], "new_case": cases["new"],
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", default="HEAD",
                        help="git revision of the base build (default HEAD), or 'worktree' for the working tree's")
    parser.add_argument("--cases", required=True, help="comma-separated cases of throughput.py")
    parser.add_argument("--base-cases", help="comma-separated cases for the base side, one per --cases entry "
                                             "(default: the same cases)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=300, help="steps per window")
    parser.add_argument("--rounds", type=int, default=9, help="rounds of one window per build")
    parser.add_argument("--warmup-steps", type=int, default=2000)
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args.worker, args.cases, args.warmup_steps)
    if args.rounds < 1 or args.steps < 1:
        raise SystemExit("--rounds and --steps must be at least 1")
    cases = args.cases.split(",")
    base_cases = cases if args.base_cases is None else args.base_cases.split(",")
    if len(base_cases) != len(cases):
        raise SystemExit(f"--base-cases names {len(base_cases)} cases, --cases {len(cases)}: give one for each")
    if args.base == "worktree":
        base_root, commit = ROOT, "worktree"
    else:
        base_root, commit = base_tree(args.base)
    roots = {"base": base_root, "new": ROOT}
    rows = [measure({"base": b, "new": c}, roots, args.threads, args.steps, args.rounds, args.warmup_steps)
            for b, c in zip(base_cases, cases)]
    print(f"base {args.base} = {commit[:10]}, new = the working tree; {args.threads} threads")
    print(f"{'scene':60s} {'spheres':>8s} {'steps':>6s} {'rounds':>6s} {'base M/s':>9s} {'new M/s':>8s} "
          f"{'new/base':>9s} {'min':>6s} {'max':>6s} bitwise")
    for r in rows:
        print(f"{r['scene'][:60]:60s} {r['spheres']:8d} {r['steps']:6d} {r['rounds']:6d} "
              f"{r['base_sphere_steps_per_s'] / 1e6:9.2f} {r['new_sphere_steps_per_s'] / 1e6:8.2f} "
              f"{r['speedup_median']:9.3f} {r['speedup_min']:6.3f} {r['speedup_max']:6.3f} "
              f"{'-' if r['bitwise'] is None else r['bitwise']}")
    for r in rows:
        print(json.dumps({**r, "base": args.base, "base_commit": commit}))


if __name__ == "__main__":
    main()
