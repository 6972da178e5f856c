"""A patch of the thesis' network: what a deposit and load cycle on the thesis' own fibres costs and gives.

    python benchmarks/thesis_patch.py                       # runs the example (48 min to 1 h 50 min on 2 threads), reports
    python benchmarks/thesis_patch.py --result OUT.h5       # reports on a result file already written
    python benchmarks/thesis_patch.py --json benchmarks/results/thesis_patch_breakdown.json

``examples/thesis_patch_mat.json`` is the thesis' network (3,000 fibres of 110 spheres on 1 cm^2, its
Fig 3) cut to a 2.5 mm periodic patch at the same 30 fibres per mm^2, under the ``balanced`` preset:
deposit, compress to 10 kPa, unload, compress to 10 kPa again. The thesis-size projection of
docs/performance.md ("Scale") and the patch's section of docs/validation.md are read off this report:
the steps of each stage split by the top wall's pressure (where the wall's travel goes), the deposit's
SVF profile in slabs 2 D thick (the sparse top the first compression crosses), and the summary's
issue-3 metrics. The run is cached in ``benchmarks/.cache/thesis_patch.h5``; ``--fresh`` reruns it.
"""
import argparse
import json
import os
import subprocess
import sys

import h5py
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SPEC = os.path.join(ROOT, "examples", "thesis_patch_mat.json")
CACHE = os.path.join(HERE, ".cache", "thesis_patch.h5")
PRESSURE_BANDS_PA = ((0.0, 1.0), (1.0, 10.0), (10.0, 100.0), (100.0, 1e3), (1e3, np.inf))
SUMMARY_KEYS = ("settled_svf", "deposited_contacts_per_fibre", "deposited_toll_contacts_per_fibre",
                "deposited_svf_around_fibres", "deposited_toll_contacts_per_fibre_around",
                "unloaded_svf_per_loading", "unloaded_svf_change", "unloaded_svf_sustained_change",
                "unloaded_bulk_svf_change", "van_wyk_n", "van_wyk_r2", "threshold_svf", "max_pressure_pa",
                "steps", "wall_clock_s", "sphere_steps_per_s")


def stage_breakdown(columns):
    """Per stage: rows, gap at its first and last row, steps, relaxation steps, and the steps of the
    rows whose top-wall pressure lies in each of PRESSURE_BANDS_PA (a row's steps are those since the
    row before it: the wall's move into the row and the relaxation after it)."""
    stage, step = columns["stage"].astype(int), columns["step"]
    pressure, gap, relax = columns["pressure_pa"], columns["wall_gap_m"], columns["relax_steps"]
    out = []
    for k in np.unique(stage):
        idx = np.flatnonzero(stage == k)
        before = step[idx[0] - 1] if idx[0] > 0 else 0
        steps = np.diff(np.concatenate([[before], step[idx]]))
        bands = []
        for lo, hi in PRESSURE_BANDS_PA:
            sel = (pressure[idx] >= lo) & (pressure[idx] < hi)
            bands.append({"from_pa": lo, "to_pa": None if np.isinf(hi) else hi, "rows": int(sel.sum()),
                          "steps": int(steps[sel].sum()),
                          "gap_max_m": float(gap[idx][sel].max()) if sel.any() else None,
                          "gap_min_m": float(gap[idx][sel].min()) if sel.any() else None})
        out.append({"stage": int(k), "rows": int(idx.size), "gap_first_m": float(gap[idx[0]]),
                    "gap_last_m": float(gap[idx[-1]]), "steps": int(steps.sum()),
                    "relax_steps": int(relax[idx].sum()), "by_pressure": bands})
    return out


def svf_profile(z, diameter, area, slab_diameters=2.0):
    """SVF in horizontal slabs ``slab_diameters`` D thick: each sphere stands for one segment of volume
    (pi D^2 / 4) x D, the thesis' fibre volume per sphere (engine.analysis)."""
    width = slab_diameters * diameter
    edges = np.arange(0.0, z.max() + width, width)
    counts, _ = np.histogram(z, edges)
    segment = np.pi * diameter ** 2 / 4.0 * diameter
    return [{"from_d": float(e / diameter), "svf": float(c * segment / (area * width))}
            for e, c in zip(edges[:-1], counts)]


def report(path):
    with h5py.File(path, "r") as f:
        columns = {k: f["curves"][k][()] for k in f["curves"].keys()}
        summary = json.loads(f["summary"].attrs["json"])
        spec = json.loads(f["parameters"].attrs["spec"])
        deposited = f["particles/fibres/position/value"][0][()]
        radius = f["state/particles/radius"][()]
    diameter = 2.0 * float(radius.max())
    lx, ly = spec["box"]["length"][:2]
    tops = deposited[:, 2] + 0.5 * diameter
    return {"result": os.path.abspath(path), "stages": stage_breakdown(columns),
            "deposit_top_d": {"highest": float(tops.max() / diameter),
                              "p99": float(np.percentile(tops, 99) / diameter),
                              "p90": float(np.percentile(tops, 90) / diameter)},
            "deposit_svf_profile": svf_profile(deposited[:, 2], diameter, lx * ly),
            "summary": {k: summary.get(k) for k in SUMMARY_KEYS}}


def print_table(rep):
    print(f"{'stage':>5} {'rows':>5} {'gap um':>13} {'steps':>9}  " +
          "  ".join(f"P {lo:g}-{'' if hi is None else f'{hi:g}'} Pa" for lo, hi in
                    ((b['from_pa'], b['to_pa']) for b in rep["stages"][0]["by_pressure"])))
    for s in rep["stages"]:
        gaps = f"{s['gap_first_m'] * 1e6:.0f}->{s['gap_last_m'] * 1e6:.0f}"
        print(f"{s['stage']:>5} {s['rows']:>5} {gaps:>13} {s['steps']:>9}  " +
              "  ".join(f"{b['steps']:>9} ({b['rows']})" for b in s["by_pressure"]))
    top = rep["deposit_top_d"]
    print(f"deposit: highest sphere top {top['highest']:.1f} D, 99th percentile {top['p99']:.1f} D, "
          f"90th {top['p90']:.1f} D")
    print("SVF by slab: " + ", ".join(f"{p['from_d']:.0f} D {p['svf']:.4f}" for p in rep["deposit_svf_profile"]))
    for k, v in rep["summary"].items():
        print(f"{k}: {v}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--result", help="report on this result file instead of running the example")
    parser.add_argument("--fresh", action="store_true", help="rerun the example even if cached")
    parser.add_argument("--json", help="also write the report as JSON here")
    args = parser.parse_args(argv)
    path = args.result
    if path is None:
        path = CACHE
        if args.fresh or not os.path.exists(path):
            os.makedirs(os.path.dirname(path), exist_ok=True)
            subprocess.run([sys.executable, "-m", "service.cli", "run", SPEC, "-o", path], check=True, cwd=ROOT)
    rep = report(path)
    print_table(rep)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rep, f, indent=1)
    return rep


if __name__ == "__main__":
    main()
