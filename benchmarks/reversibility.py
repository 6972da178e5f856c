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
(x20) replaced by real gravity for the cycle, the fibre-fibre friction switched off for the cycle, or
the deposit itself (``MATS``): the same fibres at the same areal density in a box 1.41x or 2x as wide
(the thesis-like box is 1.25 fibre lengths wide, the thesis' 5), twice as thick, deposited without
friction, spawned in 3D random orientations instead of in plane, or of fibres 1e3 to 1e6 times as
flexible (deposits only: ``--deposits flexible-1e5x --deposits-only``; ``--set-stiff flexible-1e5x``
gives such a deposit the thesis' bond modulus, its fibres set in their shape or springing back, and
the variant ``set-flexible-1e5x`` takes the set mat through the cycle); or a third loading
(``three-loadings``: does a mat one cycle has pressed retrace?). The numerics' share is read off the
accuracy study instead (its reference's own loading and unloading, at dt 0.1 x critical, 1/32 m/s and
strict relaxation).

Per variant and cycle: the unloaded SVF per loading (read at 0.1 kPa, ``engine.analysis.summarize``),
its change, the same change on the bulk SVF (``outputs.bulk_margin``, 2 D, left out at each wall: a
flattening of the faces does not move it), and the contacts retrace (RMS and largest relative difference
on the unloading rows above 10 Pa); per deposit, its settled SVF, bulk SVF and SVF around the fibres
(``engine.analysis.svf_around_fibres``, which fibres standing above a 3D-spawned mat do not dilute), its
contacts per fibre counted three ways (``contact_counts``) and as the same fibres placed at random at
the SVF around them would have them (``random_placement_contacts``), against Toll's equation at the
bulk SVF and at the SVF around the fibres (issue 3: within 15 %), and its bonds' largest and median
stretch (``bond_stretch``: how far soft fibres are from inextensible). (``balanced`` changed
in the sixth session of 2026-12-13, engine.presets: results files written before it,
``reversibility.*``, ``reversibility_width.*``, are of the earlier preset;
``reversibility_balanced_ke.*`` is its ``balanced`` cycle rerun with the new.) Runs are cached in
``benchmarks/.cache/reversibility/``; ``--fresh`` reruns the cycles. About 5 minutes per variant on one
core; the frictionless ones about 20 (the mat sinks further and relaxes longer); the 2x box 4x as long,
deposit included; the 3D-spawned mat about 25 minutes for its cycle (it compresses from SVF 0.07).
"""
import argparse
import concurrent.futures
import json
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from wall_speed import _run  # noqa: E402  (runs a spec document in a child process, for --jobs)

CACHE = os.path.join(HERE, ".cache", "reversibility")
TARGET_PA = 5e3
#: mat name -> its deposit: ``scale`` (box side / the thesis-like mat's 0.9 mm) and ``count`` (fibres) put
#: the same fibres at the same areal density (so the same mat thickness) in a wider periodic box: the
#: thesis' mats are 5 fibre lengths wide (2 mm fibres in 1 cm), the thesis-like one 1.25; ``material``
#: overrides the deposit's material block.
MATS = {
    "thesis-like": {"scale": 1.0, "count": 150},
    "box-1.41x": {"scale": 2.0**0.5, "count": 300},
    "box-2x": {"scale": 2.0, "count": 600},
    "frictionless-deposit": {"scale": 1.0, "count": 150, "material": {"friction": 0.0}},
    # twice the fibres in the same box: a mat twice as thick, so its faces are half the share of it
    # (the thesis measured thick samples for that reason, its section 4.1); the box made taller to spawn them
    "thick-2x": {"scale": 1.0, "count": 300, "height": 4.5e-3},
    # spawned in 3D random orientations instead of in plane (tilt spread 0.2 rad)
    "isotropic-spawn": {"scale": 1.0, "count": 150, "orientation": {"kind": "isotropic"}},
    # ... and its twin from another seed (other fibre shapes and spawn positions)
    "isotropic-spawn-seed-22": {"scale": 1.0, "count": 150, "orientation": {"kind": "isotropic"}, "seed": 22},
    # fibres 1e3x to 1e6x as flexible in bending (the bond modulus 4 GPa -> 4 MPa ... 4 kPa; the contacts
    # unchanged): does a mat of fibres that drape over the ones they land on (a half fibre overhanging a
    # crossing sags q l^4 / 8 EI = 3.5 nm at 4 GPa under gravity x20; 3.5 um, 35 um = 2 D, 350 um and
    # 3.5 mm, more than the fibre's length, softened) make the crossings Toll counts?
    "flexible-1e3x": {"scale": 1.0, "count": 150, "material": {"bond_modulus": 4.0e6}},
    "flexible-1e4x": {"scale": 1.0, "count": 150, "material": {"bond_modulus": 4.0e5}},
    "flexible-1e5x": {"scale": 1.0, "count": 150, "material": {"bond_modulus": 4.0e4}},
    "flexible-1e6x": {"scale": 1.0, "count": 150, "material": {"bond_modulus": 4.0e3}},
    # the 40 kPa deposit set in its shape at the thesis' 4 GPa and relaxed (``set_spec``, rest shape
    # 'current'): does a mat formed flexible compress and retrace as the sedimented one does?
    "set-flexible-1e5x": {"scale": 1.0, "count": 150, "set_from": "flexible-1e5x"},
}
#: name -> overrides of spec blocks (merged into the block), on top of the balanced cycle; the key "mat"
#: names the deposit (default thesis-like)
VARIANTS = {
    "balanced": {},
    "real-gravity": {"body": {"gravity": [0.0, 0.0, -9.81]}},
    "frictionless": {"material": {"friction": 0.0}},
    "box-1.41x": {"mat": "box-1.41x"},
    "box-2x": {"mat": "box-2x"},
    "frictionless-deposit": {"mat": "frictionless-deposit", "material": {"friction": 0.0}},
    # A third loading: does the second cycle, of a mat the first one has already pressed, retrace?
    "three-loadings": {"loadings": 3},
    # the same cycle as balanced (the bulk SVF is an observable, not dynamics), read with 4 D left out
    # at each wall instead of 2: does the bulk's unloaded SVF depend on where the faces are cut off?
    "bulk-margin-4": {"outputs": {"bulk_margin": 4.0}},
    "isotropic-spawn": {"mat": "isotropic-spawn"},
    "isotropic-spawn-seed-22": {"mat": "isotropic-spawn-seed-22"},
    "thick-2x": {"mat": "thick-2x"},
    "set-flexible-1e5x": {"mat": "set-flexible-1e5x"},
}
#: variant keys that are not spec blocks
NOT_BLOCKS = ("mat", "loadings")


def mat_of(name):
    """The mat (``MATS`` key) a variant's cycle starts from."""
    return VARIANTS[name].get("mat", "thesis-like")


def mat_deposit_spec(mat):
    """The thesis-like deposit spec with the box side scaled and the fibre count set (``MATS``); for a set
    mat (``set_from``), the ``set_spec`` of its flexible deposit, which must have been made first."""
    import wall_speed

    if "set_from" in MATS[mat]:
        return set_spec(MATS[mat]["set_from"], "current")
    mat = MATS[mat]
    spec = wall_speed.deposit_spec()
    lx, ly, lz = spec["box"]["length"]
    spec["box"] = {**spec["box"], "length": [lx * mat["scale"], ly * mat["scale"], mat.get("height", lz)]}
    spec["network"]["fibres"]["count"] = mat["count"]
    if "orientation" in mat:
        spec["network"]["fibres"]["orientation"] = mat["orientation"]
    spec["seed"] = mat.get("seed", spec["seed"])
    spec["material"] = {**spec.get("material", {}), **mat.get("material", {})}
    return spec


def mat_deposit_path(mat):
    import wall_speed

    if mat == "thesis-like":
        return os.path.join(wall_speed.CACHE, "deposit.h5")
    if "set_from" in MATS[mat]:
        return set_path(MATS[mat]["set_from"], "current")
    return os.path.join(CACHE, f"deposit-{mat}.h5")


def cycle_spec(overrides, deposit):
    spec = mat_deposit_spec(overrides.get("mat", "thesis-like"))
    spec["network"] = {"kind": "result", "path": deposit}
    spec["numerics"] = {"max_overlap_ratio": 0.3, "preset": "balanced"}
    compress = {"kind": "compress", "target_pressure": TARGET_PA, "strain_increment": 0.02}
    unload = {"kind": "unload", "strain_increment": 0.01}
    spec["protocol"] = [compress]
    for _ in range(overrides.get("loadings", 2) - 1):
        spec["protocol"] += [dict(unload), dict(compress)]
    for block, fields in overrides.items():
        if block in NOT_BLOCKS:
            continue
        spec[block] = {**spec.get(block, {}), **fields}
    return spec


def _deposit_and_cycle(name, path):
    """Make the variant's deposit if it is not there yet, then run its cycle (in a child process)."""
    mat = mat_of(name)
    deposit = mat_deposit_path(mat)
    if not os.path.exists(deposit):
        _run(mat_deposit_spec(mat), deposit)
    return _run(cycle_spec(VARIANTS[name], deposit), path)


def row_of(name, path):
    import wall_speed
    from engine.analysis import summarize
    from engine.results import read_stages, read_summary

    stored, _, columns = read_summary(path)
    # Summarized again from the stored rows with the current engine.analysis, so that runs cached before
    # the summary read the bulk SVF (seventh session) have the same readings as new ones.
    summary = {**stored, **summarize(columns, read_stages(path), stored["aspect_ratio"],
                                     stored["read_pressure_pa"])}
    deposit_steps = wall_speed.curve(mat_deposit_path(mat_of(name)))[0]["steps"]
    unloads = [s for s in summary["stages"] if s["kind"] == "unload"]
    return {"name": name, "overrides": VARIANTS[name], "status": summary["status"],
            "steps": summary["steps"] - deposit_steps,
            "unloaded_svf_per_loading": summary["unloaded_svf_per_loading"],
            "unloaded_svf_change": summary["unloaded_svf_change"][0] if summary["unloaded_svf_change"] else None,
            "unloaded_svf_changes": summary["unloaded_svf_change"],
            "unloaded_svf_sustained_per_loading": summary["unloaded_svf_sustained_per_loading"],
            "unloaded_svf_sustained_changes": summary["unloaded_svf_sustained_change"],
            "unloaded_bulk_svf_per_loading": summary["unloaded_bulk_svf_per_loading"],
            "unloaded_bulk_svf_changes": summary["unloaded_bulk_svf_change"],
            "contacts_retrace_rows": unloads[0].get("contacts_retrace_rows"),
            "contacts_retrace_rms": unloads[0].get("contacts_retrace_rms"),
            "contacts_retrace_max_abs": unloads[0].get("contacts_retrace_max_abs"),
            "contacts_retrace_per_unloading": [{k: u.get(k) for k in (
                "contacts_retrace_rows", "contacts_retrace_rms", "contacts_retrace_max_abs")} for u in unloads]}


#: Two touching sphere pairs of the same two fibres belong to one contact point when their indices
#: along both fibres are within this many spheres of each other.
POINT_GAP_SPHERES = 3


def _pairs_of_fibres_within(path, reach):
    """(pairs [m, 2] of spheres of different fibres whose surfaces are less than ``reach`` x D apart,
    their surface gaps in D (negative: overlap), scene arrays) of a result's final state."""
    import numpy as np
    from scipy.spatial import cKDTree

    from engine.results import read_final_state

    state, scene = read_final_state(path)
    box = np.asarray(scene["box_length"], dtype=float)
    periodic = np.asarray(scene["periodic"], dtype=bool)
    pos = state["particles/position"].copy()
    pos[:, periodic] %= box[periodic]
    # cKDTree is periodic in every axis or none: the open axis gets a period far beyond the mat.
    pos[:, ~periodic] -= pos[:, ~periodic].min(axis=0)
    period = np.where(periodic, box, 10.0 * (pos.max(axis=0) + 1e-3))
    radius, fibre = scene["radius"], scene["fibre_id"]
    diameter = 2.0 * float(radius.max())
    pairs = cKDTree(pos, boxsize=period).query_pairs(diameter * (1.0 + reach), output_type="ndarray")
    d = pos[pairs[:, 0]] - pos[pairs[:, 1]]
    d -= period * np.round(d / period)
    gap = (np.sqrt((d**2).sum(axis=1)) - (radius[pairs[:, 0]] + radius[pairs[:, 1]])) / diameter
    keep = (gap < reach) & (fibre[pairs[:, 0]] != fibre[pairs[:, 1]])
    return pairs[keep], gap[keep], scene


def contact_counts(path):
    """Contacts per fibre of a result's final state, counted three ways: the fibres each touches (the
    engine's, the thesis' definition), contact points (runs of touching sphere pairs between one pair of
    fibres, split where the index along either fibre jumps by more than POINT_GAP_SPHERES: what Toll's
    equation counts for fibres that may cross twice), and touching sphere pairs."""
    pairs, _, scene = _pairs_of_fibres_within(path, 0.0)
    fibre, index = scene["fibre_id"], scene["index_in_fibre"]
    n_fibres = int(fibre.max()) + 1
    by_fibre_pair = {}
    for a, b in pairs:
        if fibre[a] > fibre[b]:
            a, b = b, a
        by_fibre_pair.setdefault((fibre[a], fibre[b]), []).append((index[a], index[b]))
    points = 0
    for members in by_fibre_pair.values():
        runs = []
        for ia, ib in sorted(members):
            run = next((r for r in runs if any(abs(ia - xa) <= POINT_GAP_SPHERES and abs(ib - xb) <= POINT_GAP_SPHERES
                                               for xa, xb in r)), None)
            if run is None:
                runs.append([(ia, ib)])
            else:
                run.append((ia, ib))
        points += len(runs)
    return {"fibres_touched": 2.0 * len(by_fibre_pair) / n_fibres, "contact_points": 2.0 * points / n_fibres,
            "sphere_pairs": 2.0 * len(pairs) / n_fibres}


#: surface gaps (in D) at which ``fibres_within`` counts two fibres' spheres as touching
NEAR_GAPS = (0.0, 0.001, 0.01, 0.05, 0.1)


def fibres_within(path, gaps=NEAR_GAPS):
    """Fibres touched per fibre of a result's final state if spheres of two fibres whose surfaces are
    less than ``gap`` x D apart counted as touching, for each gap: 0 is the contact count (as
    ``contact_counts``' fibres touched), larger gaps add the near misses. Does a mat miss Toll's
    crossings by nanometres (fibres lifted off the ones they rest on) or by more?"""
    pairs, gap, scene = _pairs_of_fibres_within(path, max(gaps))
    fibre = scene["fibre_id"]
    n_fibres = int(fibre.max()) + 1
    out = {}
    for g in gaps:
        fibre_pairs = {(min(fibre[a], fibre[b]), max(fibre[a], fibre[b])) for a, b in pairs[gap < g]}
        out[str(g)] = 2.0 * len(fibre_pairs) / n_fibres
    return out


def random_placement_contacts(path, bulk_svf, copies=8, seed=0):
    """Contacts per fibre (fibres touched) of the deposit's own fibres, shapes and orientations kept,
    moved to random positions in a cube periodic in all three axes at the deposit's bulk SVF: the
    ensemble of Toll's equation, with the deposit's fibres. ``copies`` of each fibre, each placed
    independently, so that the cube is wider than a fibre is long."""
    import numpy as np

    from engine.analysis import fibre_contacts
    from engine.neighbors import build_pairs
    from engine.results import read_final_state

    state, scene = read_final_state(path)
    box = np.asarray(scene["box_length"], dtype=float)
    periodic = np.asarray(scene["periodic"], dtype=bool)
    pos = state["particles/position"]
    radius, fibre, index = scene["radius"], scene["fibre_id"], scene["index_in_fibre"]
    n_fibres = int(fibre.max()) + 1
    shapes = []
    for k in range(n_fibres):
        members = np.nonzero(fibre == k)[0]
        chain = pos[members[np.argsort(index[members])]].copy()
        step = np.diff(chain, axis=0)          # unwrap the chain across the periodic faces
        step[:, periodic] -= box[periodic] * np.round(step[:, periodic] / box[periodic])
        chain = np.concatenate([chain[:1], chain[0] + np.cumsum(step, axis=0)])
        shapes.append(chain - chain.mean(axis=0))
    d = 2.0 * radius.max()
    fibre_volume = sum(np.pi / 4 * d**2 * len(c) * d for c in shapes)     # cross-section x length
    side = (copies * fibre_volume / bulk_svf) ** (1.0 / 3.0)
    rng = np.random.default_rng(seed)
    placed = [c + rng.uniform(0.0, side, 3) for _ in range(copies) for c in shapes]
    ids = np.concatenate([np.full(len(c), k) for k, c in enumerate(placed)])
    cube = np.full(3, side)
    position = np.ascontiguousarray(np.concatenate(placed) % side)
    radii = np.full(position.shape[0], 0.5 * d)
    pairs = build_pairs(position, radii, 0.05 * d, None, cube, np.ones(3, dtype=np.uint8))
    per_fibre, _ = fibre_contacts(position, radii, pairs, cube, ids)
    return float(per_fibre.mean())


def svf_around(path):
    """``engine.analysis.svf_around_fibres`` of a result's final state (computed here, not read from its
    rows, so that deposits written before the column existed are read alike)."""
    import numpy as np

    from engine.analysis import svf_around_fibres
    from engine.results import read_final_state

    state, scene = read_final_state(path)
    radius, box = scene["radius"], scene["box_length"]
    return svf_around_fibres(state["particles/position"][:, 2], np.pi * radius**2 * 2.0 * radius,
                             scene["fibre_id"], float(box[0] * box[1]), 2.0 * float(radius.max()))


def bond_stretch(path):
    """(largest, median) relative stretch |d| / l_0 - 1 of a result's bonds in its final state, d the
    bond vector by the bond's own periodic image: how far a soft fibre's bonds are from the
    inextensible chain of the thesis."""
    import numpy as np

    from engine.results import read_final_state

    state, scene = read_final_state(path)
    i, j = state["bonds/i"], state["bonds/j"]
    position = state["particles/position"]
    d = position[j] - position[i] + state["bonds/image"] * np.asarray(scene["box_length"], dtype=float)
    stretch = np.abs(np.sqrt((d**2).sum(axis=1)) / state["bonds/length0"] - 1.0)
    return float(stretch.max()), float(np.median(stretch))


def deposit_row(mat):
    """The mat's settled deposit: fibres, steps, SVF (and bulk SVF, and the SVF around the fibres),
    contacts per fibre (``contact_counts``) against Toll's count at the bulk SVF and at the SVF around
    the fibres, and as the same fibres placed at random at the latter would have them."""
    import wall_speed
    from engine.analysis import toll_contacts

    path = mat_deposit_path(mat)
    summary, _ = wall_speed.curve(path)
    final = next(s for s in summary["stages"] if s["kind"] == "deposit")["final"]
    around = svf_around(path)
    stretch = bond_stretch(path)
    return {"fibres": MATS[mat]["count"], **contact_counts(path), "steps": summary["steps"],
            "random_placement": random_placement_contacts(path, around),
            "settled_svf": summary["settled_svf"], "settled_bulk_svf": final["bulk_svf"],
            "svf_around_fibres": around,
            "contacts_per_fibre": summary["deposited_contacts_per_fibre"],
            "toll_contacts_per_fibre": summary["deposited_toll_contacts_per_fibre"],
            "toll_contacts_per_fibre_around": toll_contacts(around, summary["aspect_ratio"], final["toll_f"],
                                                            final["toll_g"]),
            "toll_f": final["toll_f"], "toll_g": final["toll_g"], "fibres_within_gap": fibres_within(path),
            "bond_stretch_max": stretch[0], "bond_stretch_median": stretch[1]}


def set_spec(mat, rest_shape):
    """The mat's deposit given the thesis-like material (so the thesis' bond modulus) with its fibres'
    rest shape ``rest_shape`` (``network.rest_shape``: 'current', set as they lie; 'kept', springing
    back to their spawned shape), relaxed under the same gravity until quasi-static."""
    spec = mat_deposit_spec("thesis-like")
    spec["network"] = {"kind": "result", "path": mat_deposit_path(mat), "rest_shape": rest_shape}
    spec["protocol"] = [{"kind": "relax", "max_steps": 2_000_000}]
    return spec


def set_path(mat, rest_shape):
    return os.path.join(CACHE, f"set-{mat}-{rest_shape}.h5")


def set_row(mat, rest_shape):
    """A set mat after its relaxation: steps, SVF, bulk SVF, SVF around the fibres, contacts per fibre
    counted three ways and within near-miss gaps, Toll there, and the elastic energy its bonds and its
    contacts hold (how much of the load the set fibres' bending takes up once stiff)."""
    import wall_speed
    from engine.analysis import toll_contacts
    from engine.bonds import MODES

    path = set_path(mat, rest_shape)
    summary, curves = wall_speed.curve(path)
    if summary["status"] != "completed":      # e.g. fibres springing back through their neighbours
        return {"mat": mat, "rest_shape": rest_shape, "status": summary["status"], "reason": summary["reason"],
                "steps_computed": summary["steps_computed"]}
    last = {k: float(v[-1]) for k, v in curves.items()}
    around = svf_around(path)
    bond = sum(last[f"energy_bond_{m}_j"] for m in MODES)
    return {"mat": mat, "rest_shape": rest_shape, "status": summary["status"], "converged": bool(last["converged"]),
            "relax_steps": int(last["relax_steps"]), **contact_counts(path), "svf": last["svf"],
            "bulk_svf": last["bulk_svf"], "svf_around_fibres": around,
            "bond_energy_j": bond, "contact_energy_j": last["energy_contact_j"] + last["energy_wall_contact_j"],
            "toll_contacts_per_fibre": last["toll_contacts_per_fibre"],
            "toll_contacts_per_fibre_around": toll_contacts(around, summary["aspect_ratio"], last["toll_f"],
                                                            last["toll_g"]),
            "fibres_within_gap": fibres_within(path)}


def print_near(named_rows):
    """Fibres touched per fibre if near misses counted (``fibres_within``), one line per (name, row)."""
    print(f"{'fibres within a gap of (D)':<28}" + "".join(f"{g:>8}" for g in NEAR_GAPS))
    for name, r in named_rows:
        if "fibres_within_gap" in r:
            print(f"{name:<28}" + "".join(f"{r['fibres_within_gap'][str(g)]:>8.2f}" for g in NEAR_GAPS))


def print_sets(rows):
    header = (f"{'set mat':<16}{'rest shape':>11}{'steps':>9}{'SVF':>8}{'bulk':>8}{'around':>8}{'fibres':>8}"
              f"{'sph.pairs':>10}{'Toll':>7}{'vs':>8}{'Toll':>7}{'vs':>8}{'bond E/contact E':>18}")
    print(header)
    print("-" * len(header))
    for r in rows:
        if r["status"] != "completed":
            print(f"{r['mat']:<16}{r['rest_shape']:>11}{r['steps_computed']:>9}  {r['status']}: {r['reason']}")
            continue
        print(f"{r['mat']:<16}{r['rest_shape']:>11}{r['relax_steps']:>9}{r['svf']:>8.4f}{r['bulk_svf']:>8.4f}"
              f"{r['svf_around_fibres']:>8.4f}{r['fibres_touched']:>8.2f}{r['sphere_pairs']:>10.2f}"
              f"{r['toll_contacts_per_fibre']:>7.2f}{100 * (r['fibres_touched'] / r['toll_contacts_per_fibre'] - 1):>7.1f}%"
              f"{r['toll_contacts_per_fibre_around']:>7.2f}"
              f"{100 * (r['fibres_touched'] / r['toll_contacts_per_fibre_around'] - 1):>7.1f}%"
              f"{r['bond_energy_j'] / max(r['contact_energy_j'], 1e-300):>18.3g}")
    print("(set mat: a flexible deposit given the thesis' bond modulus, 4 GPa, and relaxed under the same\n"
          "gravity; rest shape 'current': the fibres set as they lie; 'kept': their spawned shape; Toll at the\n"
          "bulk SVF, then around the fibres; vs: fibres touched against it; issue 3: within 15 %)")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", help="comma-separated variants (default: all)")
    parser.add_argument("--fresh", action="store_true", help="rerun even if cached")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once (one core each)")
    parser.add_argument("--deposits", help="comma-separated mats (MATS) whose deposits the table shows too")
    parser.add_argument("--deposits-only", action="store_true",
                        help="make and report the named variants' deposits, no cycles")
    parser.add_argument("--set-stiff", metavar="MATS",
                        help="comma-separated (flexible) mats to give the thesis' bond modulus, set as they lie "
                             "and springing back (network.rest_shape 'current' and 'kept'), and relax; "
                             "prints their table (set_row) too")
    parser.add_argument("--json", help="write the table as JSON here")
    args = parser.parse_args()
    names = args.only.split(",") if args.only else list(VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    os.makedirs(CACHE, exist_ok=True)
    os.makedirs(os.path.dirname(mat_deposit_path("thesis-like")), exist_ok=True)
    paths = {n: os.path.join(CACHE, f"{n}.h5") for n in names}
    todo = [] if args.deposits_only else [n for n in names if args.fresh or not os.path.exists(paths[n])]
    extra = args.deposits.split(",") if args.deposits else []
    to_set = args.set_stiff.split(",") if args.set_stiff else []
    extra += [m for m in to_set if m not in extra]      # a mat to set needs its deposit: made with the others
    unknown = [m for m in extra if m not in MATS]
    if unknown:
        raise SystemExit(f"unknown mat(s) {', '.join(unknown)}; known: {', '.join(MATS)}")
    mats = sorted({mat_of(n) for n in names} | set(extra))
    # Deposits made first: every missing one with --deposits-only, else those that several variants to
    # run start from; any other is made in its variant's own task.
    mats_of_todo = [mat_of(n) for n in todo]
    first = mats if args.deposits_only else [m for m in set(mats_of_todo) if mats_of_todo.count(m) > 1] + extra
    shared = sorted({m for m in first if not os.path.exists(mat_deposit_path(m))})
    with concurrent.futures.ProcessPoolExecutor(max_workers=max(args.jobs, 1)) as pool:
        for m, status in zip(shared, pool.map(_run, [mat_deposit_spec(m) for m in shared],
                                               [mat_deposit_path(m) for m in shared])):
            print(f"deposit {m}: {status}", file=sys.stderr)
        # widest mats first, so that the longest task does not start last
        todo.sort(key=lambda n: -MATS[mat_of(n)]["count"])
        for n, status in zip(todo, pool.map(_deposit_and_cycle, todo, [paths[n] for n in todo])):
            print(f"{n}: {status}", file=sys.stderr)
        sets = [(m, shape) for m in to_set for shape in ("current", "kept")]
        todo_sets = [ms for ms in sets if args.fresh or not os.path.exists(set_path(*ms))]
        for (m, shape), status in zip(todo_sets, pool.map(_run, [set_spec(*ms) for ms in todo_sets],
                                                         [set_path(*ms) for ms in todo_sets])):
            print(f"set {m} ({shape}): {status}", file=sys.stderr)
    rows = [] if args.deposits_only else [row_of(n, paths[n]) for n in names]
    deposits = {m: deposit_row(m) for m in mats if "set_from" not in MATS[m]}   # set mats: set_row
    set_rows = [set_row(*ms) for ms in sets]
    if rows:
        print_cycles(rows)
    print_deposits(deposits)
    if set_rows:
        print()
        print_sets(set_rows)
        print()
        print_near(list(deposits.items()) + [(f"{r['mat']} set ({r['rest_shape']})", r) for r in set_rows])
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"target_pa": TARGET_PA, "rows": rows, "deposits": deposits, "sets": set_rows}, f, indent=1)
        os.replace(tmp, args.json)


def print_cycles(rows):
    """One line per cycle of each variant: loading k -> k + 1 and the unloading between them."""
    header = (f"{'variant':<16}{'Msteps':>8}{'loadings':>9}{'unloaded SVF':>20}{'change':>9}{'bulk':>8}"
              f"{'for good':>10}{'retrace rms':>13}{'max':>8}")
    print(header)
    print("-" * len(header))
    pct = lambda x: f"{100 * x:.2f}%" if x is not None and math.isfinite(x) else "-"  # noqa: E731
    for r in rows:
        phi = r["unloaded_svf_per_loading"]
        changes = r.get("unloaded_svf_changes", [r["unloaded_svf_change"]])
        bulk = r.get("unloaded_bulk_svf_changes", [None] * len(changes))
        held = r.get("unloaded_svf_sustained_changes", [None] * len(changes))
        retrace = r.get("contacts_retrace_per_unloading", [r])
        for k, change in enumerate(changes):
            name, steps = (r["name"], f"{r['steps'] / 1e6:.3f}") if k == 0 else ("", "")
            back = retrace[k] if k < len(retrace) else {}
            rms, worst = back.get("contacts_retrace_rms"), back.get("contacts_retrace_max_abs")
            print(f"{name:<16}{steps:>8}{f'{k + 1} -> {k + 2}':>9}{f'{phi[k]:.5f} -> {phi[k + 1]:.5f}':>20}"
                  f"{pct(change):>9}{pct(bulk[k]):>8}{pct(held[k]):>10}"
                  f"{(f'{100 * rms:.1f}%' if rms is not None else '-'):>13}"
                  f"{(f'{100 * worst:.1f}%' if worst is not None else '-'):>8}")
    print("(issue 3: unloaded SVF change < 3 %; contacts on unloading within 10 % of loading at the same SVF;"
          " bulk: the change of the bulk SVF, outputs.bulk_margin (2 D unless the variant sets it) left out"
          " at each wall, at the same 0.1 kPa; for good: the change of the SVF from which each loading stays at"
          " or above 0.1 kPa, svf_at_pressure(sustained=True))\n")


def print_deposits(deposits):
    header = (f"{'deposit of':<25}{'fibres':>7}{'Msteps':>8}{'SVF':>8}{'bulk':>8}{'around':>8}{'fibres':>8}"
              f"{'points':>8}{'sph.pairs':>10}{'Toll':>7}{'vs':>8}{'random':>8}{'Toll':>7}{'vs':>8}")
    print(header)
    print(f"{'':<90}{'(bulk SVF)':>15}{'(around the fibres)':>23}")
    print("-" * len(header))
    pct = lambda a, b: f"{100 * (a / b - 1):>7.1f}%"  # noqa: E731
    for name, d in deposits.items():
        print(f"{name:<25}{d['fibres']:>7}{d['steps'] / 1e6:>8.3f}{d['settled_svf']:>8.4f}"
              f"{d['settled_bulk_svf']:>8.4f}{d['svf_around_fibres']:>8.4f}"
              f"{d['fibres_touched']:>8.2f}{d['contact_points']:>8.2f}{d['sphere_pairs']:>10.2f}"
              f"{d['toll_contacts_per_fibre']:>7.2f}{pct(d['fibres_touched'], d['toll_contacts_per_fibre'])}"
              f"{d['random_placement']:>8.2f}{d['toll_contacts_per_fibre_around']:>7.2f}"
              f"{pct(d['fibres_touched'], d['toll_contacts_per_fibre_around'])}")
    print("\n".join(["(contacts per fibre: fibres touched (the thesis' definition), contact points, touching sphere",
                     "pairs; around: engine.analysis.svf_around_fibres, the SVF of the other fibres within one D",
                     "in height of each sphere, which a sparse halo of standing fibres does not dilute as it",
                     "dilutes the SVF and bulk SVF over the mat's 99th-percentile height; random: fibres touched",
                     "by the same fibres placed at random at that SVF (random_placement_contacts); Toll with the",
                     "measured f, g; vs: fibres touched against it; issue 3: within 15 %)"]))
    print(f"\n{'deposit of':<25}{'bond stretch: largest':>22}{'median':>10}")
    for name, d in deposits.items():
        print(f"{name:<25}{100 * d['bond_stretch_max']:>21.3g}%{100 * d['bond_stretch_median']:>9.3g}%")
    print("(|d| / l_0 - 1 over the bonds of the settled deposit: bond_stretch)")


if __name__ == "__main__":
    main()
