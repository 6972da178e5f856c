"""Is the load cycle reversible? Issue 3's case-i checks on the thesis-like mat, with one thing changed at a time.

    python benchmarks/reversibility.py --jobs 2
    python benchmarks/reversibility.py --json benchmarks/results/reversibility.json

Issue 3 (thesis Paper III, case i: elastic contacts, no adhesion, no plasticity) asks that the second
loading start at the SVF of the first (unloaded SVF at 0.1 kPa changing by < 3 %) and that contacts per
fibre on unloading retrace loading within 10 %. On the thesis-like mat neither holds (docs/validation.md).
This asks which part of the scene the irreversibility comes from: from the deposit of
``benchmarks/wall_speed.py`` (shared with it and with ``benchmarks/accuracy.py --study thesis-like``),
each variant of ``VARIANTS`` compresses to 5 kPa in 2 % wall steps, unloads in 1 % steps until the
wall loses contact and compresses to 5 kPa again, under the ``balanced`` preset and
``max_overlap_ratio`` 0.3, changing one thing against ``balanced``: the amplified deposit gravity
(x20) replaced by real gravity for the cycle, or the fibre-fibre friction switched off. The numerics'
share is read off the accuracy study instead (its reference's own loading and unloading, at dt 0.1 x
critical, 1/32 m/s and strict relaxation).

Per variant: the unloaded SVF per loading (read at 0.1 kPa, ``engine.analysis.summarize``), its change,
and the contacts retrace (RMS and largest relative difference on the unloading rows above 10 Pa).
Runs are cached in ``benchmarks/.cache/reversibility/``; ``--fresh`` reruns. About 5 minutes per
variant on one core; the frictionless one about 20 (its mat sinks further and relaxes longer).
"""
import argparse
import concurrent.futures
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from wall_speed import _run  # noqa: E402  (runs a spec document in a child process, for --jobs)

CACHE = os.path.join(HERE, ".cache", "reversibility")
TARGET_PA = 5e3
#: name -> overrides of spec blocks (merged into the block), on top of the balanced cycle
VARIANTS = {
    "balanced": {},
    "real-gravity": {"body": {"gravity": [0.0, 0.0, -9.81]}},
    "frictionless": {"material": {"friction": 0.0}},
}


def cycle_spec(overrides, deposit):
    import wall_speed

    spec = wall_speed.deposit_spec()
    spec["network"] = {"kind": "result", "path": deposit}
    spec["numerics"] = {"max_overlap_ratio": 0.3, "preset": "balanced"}
    spec["protocol"] = [
        {"kind": "compress", "target_pressure": TARGET_PA, "strain_increment": 0.02},
        {"kind": "unload", "strain_increment": 0.01},
        {"kind": "compress", "target_pressure": TARGET_PA, "strain_increment": 0.02}]
    for block, fields in overrides.items():
        spec[block] = {**spec.get(block, {}), **fields}
    return spec


def row_of(name, path, deposit_steps):
    from engine.results import read_summary

    summary, _, _ = read_summary(path)
    unload = next(s for s in summary["stages"] if s["kind"] == "unload")
    return {"name": name, "overrides": VARIANTS[name], "status": summary["status"],
            "steps": summary["steps"] - deposit_steps,
            "unloaded_svf_per_loading": summary["unloaded_svf_per_loading"],
            "unloaded_svf_change": summary["unloaded_svf_change"][0] if summary["unloaded_svf_change"] else None,
            "contacts_retrace_rows": unload.get("contacts_retrace_rows"),
            "contacts_retrace_rms": unload.get("contacts_retrace_rms"),
            "contacts_retrace_max_abs": unload.get("contacts_retrace_max_abs")}


def main():
    import wall_speed

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", help="comma-separated variants (default: all)")
    parser.add_argument("--fresh", action="store_true", help="rerun even if cached")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once (one core each)")
    parser.add_argument("--json", help="write the table as JSON here")
    args = parser.parse_args()
    names = args.only.split(",") if args.only else list(VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    deposit = os.path.join(wall_speed.CACHE, "deposit.h5")
    if not os.path.exists(deposit):
        os.makedirs(wall_speed.CACHE, exist_ok=True)
        _run(wall_speed.deposit_spec(), deposit)
    os.makedirs(CACHE, exist_ok=True)
    paths = {n: os.path.join(CACHE, f"{n}.h5") for n in names}
    todo = [n for n in names if args.fresh or not os.path.exists(paths[n])]
    with concurrent.futures.ProcessPoolExecutor(max_workers=max(args.jobs, 1)) as pool:
        for n, status in zip(todo, pool.map(_run, [cycle_spec(VARIANTS[n], deposit) for n in todo],
                                             [paths[n] for n in todo])):
            print(f"{n}: {status}", file=sys.stderr)
    deposit_steps = wall_speed.curve(deposit)[0]["steps"]
    rows = [row_of(n, paths[n], deposit_steps) for n in names]
    header = f"{'variant':<16}{'Msteps':>8}{'unloaded SVF 1 -> 2':>22}{'change':>9}{'retrace rms':>13}{'max':>8}"
    print(header)
    print("-" * len(header))
    for r in rows:
        phi = r["unloaded_svf_per_loading"]
        print(f"{r['name']:<16}{r['steps'] / 1e6:>8.3f}{f'{phi[0]:.5f} -> {phi[1]:.5f}':>22}"
              f"{100 * r['unloaded_svf_change']:>8.2f}%{100 * r['contacts_retrace_rms']:>12.1f}%"
              f"{100 * r['contacts_retrace_max_abs']:>7.1f}%")
    print("(issue 3: unloaded SVF change < 3 %; contacts on unloading within 10 % of loading at the same SVF)")
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"target_pa": TARGET_PA, "deposit_steps": deposit_steps, "rows": rows}, f, indent=1)
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
