"""The quasi-static check as a series: halve the wall speed until the loading curve stops moving.

    python benchmarks/wall_speed.py                        # thesis-like mat, 0.5 m/s halved down to 1/32 m/s
    python benchmarks/wall_speed.py --json benchmarks/results/wall_speed.json

Issue 3 asks that halving the wall speed change the pressure at a given SVF by less than 5 %. This
deposits ``examples/thesis_like_mat.json``'s network once (real density, default numerics), then runs
the first loading to ``TARGET_PA`` in 2 % wall steps from that same deposited state at each speed of
``SPEEDS`` (``max_overlap_ratio`` 0.3, as in docs/validation.md), and compares each speed with the
next slower one: the pressure on rows at the same wall gap (so the same SVF: both runs step the wall
by the same increments from the same state) where both are above ``P_FLOOR``, max and RMS of
|P_slow / P_fast - 1|, and the SVF read at 0.1, 0.3, 1 and 3 kPa on each curve.

Runs are cached in ``benchmarks/.cache/wall_speed/`` (the result files); ``--fresh`` reruns them. Each
run takes 3-10 minutes on one core (the deposit about 8); run two at once with ``--jobs 2``.
"""
import argparse
import concurrent.futures
import json
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

CACHE = os.path.join(HERE, ".cache", "wall_speed")
SPEEDS = (0.5, 0.25, 0.125, 0.0625, 0.03125)      # m/s
TARGET_PA = 5e3
P_FLOOR = 100.0        # Pa: below it the pressure is the mat's own weight and contact noise
READ_AT = (100.0, 300.0, 1000.0, 3000.0)
MATCH = 1e-6           # rows at the same wall gap within this relative difference


def _run(spec_doc, path):
    """Run a spec document to ``path`` in a child process (so two runs use two cores)."""
    from engine.runner import run_spec
    from engine.spec import Spec
    outcome = run_spec(Spec.model_validate(spec_doc), output=path, plots=False)
    return outcome.summary["status"]


def deposit_spec():
    with open(os.path.join(ROOT, "examples", "thesis_like_mat.json")) as f:
        spec = json.load(f)
    spec["protocol"] = [{"kind": "deposit"}]
    spec["outputs"] = {"snapshot_every": 0, "plots": False}
    return spec


def loading_spec(speed, deposit_path):
    spec = deposit_spec()
    spec["network"] = {"kind": "result", "path": deposit_path}
    spec["numerics"] = {"max_overlap_ratio": 0.3}
    spec["protocol"] = [{"kind": "compress", "target_pressure": TARGET_PA, "strain_increment": 0.02,
                         "wall_speed": speed}]
    return spec


def curve(path):
    from engine.results import read_summary
    summary, _, curves = read_summary(path)
    return summary, curves


def svf_at(curves, pressure):
    from engine.analysis import svf_at_pressure
    return svf_at_pressure(curves["svf"], curves["pressure_pa"], pressure)


def compare(fast, slow):
    """Errors of the slower run's curve against the faster one's (see the module docstring)."""
    rel = []
    for k, gap in enumerate(fast["wall_gap_m"]):
        same = np.nonzero(np.abs(slow["wall_gap_m"] / gap - 1.0) < MATCH)[0]
        if same.size and fast["pressure_pa"][k] > P_FLOOR and slow["pressure_pa"][same[0]] > P_FLOOR:
            rel.append(slow["pressure_pa"][same[0]] / fast["pressure_pa"][k] - 1.0)
    rel = np.asarray(rel)
    out = {"matched_rows": int(rel.size),
           "pressure_max_rel_change": float(np.abs(rel).max()) if rel.size else math.nan,
           "pressure_rms_rel_change": float(np.sqrt(np.mean(rel**2))) if rel.size else math.nan}
    for p in READ_AT:
        out[f"svf_at_{p:g}_pa_rel_change"] = svf_at(slow, p) / svf_at(fast, p) - 1.0
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fresh", action="store_true", help="rerun even if cached")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once (one core each)")
    parser.add_argument("--json", help="write the table as JSON here")
    args = parser.parse_args()
    os.makedirs(CACHE, exist_ok=True)
    deposit = os.path.join(CACHE, "deposit.h5")
    if args.fresh or not os.path.exists(deposit):
        _run(deposit_spec(), deposit)
    paths = {v: os.path.join(CACHE, f"speed-{v:g}.h5") for v in SPEEDS}
    todo = [v for v in SPEEDS if args.fresh or not os.path.exists(paths[v])]
    with concurrent.futures.ProcessPoolExecutor(max_workers=max(args.jobs, 1)) as pool:
        for v, status in zip(todo, pool.map(_run, [loading_spec(v, deposit) for v in todo],
                                             [paths[v] for v in todo])):
            print(f"{v:g} m/s: {status}", file=sys.stderr)
    runs = {v: curve(paths[v]) for v in SPEEDS}
    deposit_steps = curve(deposit)[0]["steps"]
    rows = []
    for fast, slow in zip(SPEEDS[:-1], SPEEDS[1:]):
        row = {"wall_speed_m_s": fast, "halved_m_s": slow,
               "steps": runs[fast][0]["steps"] - deposit_steps, "steps_halved": runs[slow][0]["steps"] - deposit_steps}
        row.update(compare(runs[fast][1], runs[slow][1]))
        rows.append(row)
    header = (f"{'speed -> half, m/s':<22}{'Msteps':>16}{'rows':>6}{'P max':>9}{'P rms':>9}"
              + "".join(f"{'SVF@' + format(p, 'g'):>10}" for p in READ_AT))
    print(header)
    print("-" * len(header))
    for r in rows:
        steps = f"{r['steps'] / 1e6:.2f} -> {r['steps_halved'] / 1e6:.2f}"
        print(f"{format(r['wall_speed_m_s'], 'g') + ' -> ' + format(r['halved_m_s'], 'g'):<22}{steps:>16}"
              f"{r['matched_rows']:>6}{100 * r['pressure_max_rel_change']:>8.1f}%{100 * r['pressure_rms_rel_change']:>8.1f}%"
              + "".join(f"{100 * r[f'svf_at_{p:g}_pa_rel_change']:>9.2f}%" for p in READ_AT))
    print(f"(pressure at matched SVF above {P_FLOOR:g} Pa; target of issue 3: < 5 %)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"target_pa": TARGET_PA, "p_floor_pa": P_FLOOR, "deposit_steps": deposit_steps,
                       "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
