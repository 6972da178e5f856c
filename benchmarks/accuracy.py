"""Run time against error: one deposited network compressed and unloaded under many numerics.

    python benchmarks/accuracy.py                  # every grid point (cached runs are reused)
    python benchmarks/accuracy.py --only default,mass-100   # run these; the table shows every cached one
    python benchmarks/accuracy.py --plot docs/img/accuracy.png --json benchmarks/accuracy.json
    python benchmarks/accuracy.py --study thesis-like --only reference     # the aspect-ratio-40 mat

The network (``NETWORK``: 60 fibres of 20 spheres, aspect ratio 20, 1,200 spheres, thesis materials,
gravity x20) is deposited once with the default numerics; every grid point starts from that same
deposited state (a ``result`` network) and runs the same protocol: compress to 10 kPa in 2 % wall steps,
unload in 1 % steps until the wall loses contact.

The **reference** is the conservative end of every knob: real density, dt = 0.1 x critical, wall at
0.1 m/s, KE/elastic < 0.01 with top/bottom pressures within 2 % on three checks in a row. Every other
point changes one or more knobs (``GRID``). For each: wall-clock, sphere-steps, and its error against
the reference:

* pressure at matched SVF on the loading curve: rows at the same wall gap (so the same SVF: every run
  steps the wall by the same increments from the same state, unless a brake shortened a step), both
  above ``P_FLOOR`` (below it the pressure is the mat's own weight and contact noise), max and RMS of
  |P / P_ref - 1|; no interpolation, which on a steep curve sampled 2 % of strain apart is worth more
  than the error it would measure;
* unloaded SVF: SVF at 0.1 kPa on the unloading curve (thesis, Paper III), relative error;
* contacts per fibre at the same matched rows, RMS relative error;
* the unloading curve at the same wall gaps above ``P_FLOOR``: RMS relative error of the top pressure
  (``unl P``) and of the contacts per fibre (``unl Nc``), the hysteresis a user reads off.

**Noise floor**: a name with a ``~K`` suffix (``mass-100~1``) runs that point's numerics from the deposit
with every sphere moved by a random 1e-12 m (seed K), far below anything a numerical setting changes.
Its errors against the unperturbed twin are the chaotic spread of the observable itself: how far two
runs of the *same* numerics drift apart once contacts open and close in a different order. An error
against the reference below that floor cannot be told from chance on this network.

**Two studies** (``--study``). ``short-fibre`` (the default, above) is cheap but barely poses the
pressure comparison: its loading curve is so steep (d ln P / d ln SVF ~ 70) that the reference has three
rows above 100 Pa. ``thesis-like`` (``THESIS_LIKE_GRID``) is the 150-fibre, aspect-ratio-40 mat of
``examples/thesis_like_mat.json`` (6,000 spheres; the deposit of ``benchmarks/wall_speed.py``, shared with
it), compressed to 5 kPa in 2 % wall steps and unloaded in 1 % steps, with ``max_overlap_ratio`` 0.3 on
every point (as in docs/validation.md): d ln P / d ln SVF ~ 27, nine rows above 100 Pa. Its reference
moves the wall at 1/32 m/s, where ``benchmarks/wall_speed.py`` found the loading curve converged
(halving 1/16 -> 1/32 m/s moved it by 3.0 % max, 1.7 % RMS); it took 8.92 M steps, 78 min on one
core (2026-12-13). Points with a dict instead of a wall speed set the stages' move fields, such as
``speed_up_to_inertial_number`` (the wall sped up where the pressure allows). The ``balanced-*`` points
are ``balanced`` with one relaxation criterion tightened or its dt halved, and ``balanced-check-*`` its
twins whose relaxation checks fall every 400-600 steps instead of 500: the spread over those twins
(``path_noise``, per group of ``PATH_TWINS``, printed before the table and kept in the JSON) is the path noise of the mat, which
the 1e-12 m twins of the noise floor, staying on one path, do not show. ``balanced-floor*`` and
``balanced-low-*`` (2026-12-14) are ``balanced`` with a faster floor, or a faster wall only on moves
that start below 10 Pa (``low_pressure_wall_speed``): what crossing a deep mat's sparse top faster costs.

Runs are cached as their result files, ``benchmarks/.cache/accuracy/NAME.h5`` (``accuracy_thesis_like/``
for the second study), so the grid can be run in parts; ``--fresh`` reruns. Wall-clock comes from each file's summary: compare only runs made on
the same machine under the same load.
"""
import argparse
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

P_FLOOR = 100.0      # Pa: matched-SVF comparison only where both curves are above this
READ_AT = 100.0      # Pa: unloaded SVF read here (thesis)
PRESSURES_READ = (300.0, 1000.0, 3000.0)   # Pa: SVF at these pressures on loading, compared too
#: Rows count as the same wall gap within this relative difference: far below the smallest wall step
#: (a braked increment, 2 % / 256 = 8e-5), above what a 1e-12 m move of the start does to the gap.
MATCH_SVF = 1e-6

NETWORK = {
    "box": {"length": [0.45e-3, 0.45e-3, 3e-3]},
    "material": {"restitution": 0.5},
    "body": {"gravity": [0.0, 0.0, -200.0]},
    "network": {"kind": "generated", "spawn_svf": 0.08, "fibres": {
        "count": 60, "length": {"kind": "fixed", "value": 0.36e-3},
        "orientation": {"kind": "planar", "tilt": 0.2}, "shape": {"curl": 0.1}}},
    "protocol": [{"kind": "deposit"}],
    "outputs": {"snapshot_every": 0, "plots": False},
    "seed": 5,
}

#: name -> (numerics overrides, quasi-static overrides, wall speed m/s)
REFERENCE = ({"safety_factor": 0.1}, {"ke_ratio": 0.01, "pressure_tolerance": 0.02, "checks_in_a_row": 3,
                                      "rest_speed": 1e-4, "max_relax_steps": 2_000_000}, 0.1)
STRICT = REFERENCE[1]      # the reference's relaxation criteria, alone
GRID = {
    "reference": REFERENCE,
    "default": ({}, {}, 0.5),             # the defaults of 2026-12-12 (the wall is 0.0625 m/s since)
    "safety-0.25": ({"safety_factor": 0.25}, {}, 0.5),
    "safety-0.9": ({"safety_factor": 0.9}, {}, 0.5),
    "mass-10": ({"mass_scaling": 10.0}, {}, 0.5),
    "mass-100": ({"mass_scaling": 100.0}, {}, 0.5),
    "mass-1000": ({"mass_scaling": 1000.0}, {}, 0.5),
    "speed-0.25": ({}, {}, 0.25),
    "speed-0.1": ({}, {}, 0.1),
    "speed-2": ({}, {}, 2.0),
    "speed-5": ({}, {}, 5.0),
    "ke-0.01": ({}, {"ke_ratio": 0.01}, 0.5),
    "ke-0.3": ({}, {"ke_ratio": 0.3}, 0.5),
    "fixed-relax-20k": ({}, {"ke_ratio": 1e-9, "rest_speed": 0.0, "max_relax_steps": 20_000}, 0.5),
    "mass-100-speed-2": ({"mass_scaling": 100.0}, {}, 2.0),
    "mass-100-speed-0.25": ({"mass_scaling": 100.0}, {}, 0.25),
    "mass-100-speed-0.1": ({"mass_scaling": 100.0}, {}, 0.1),
    "mass-100-speed-0.05": ({"mass_scaling": 100.0}, {}, 0.05),
    "mass-100-speed-0.025": ({"mass_scaling": 100.0}, {}, 0.025),
    "mass-100-speed-0.01": ({"mass_scaling": 100.0}, {}, 0.01),
    # Every time scale of the protocol stretched by sqrt(100) with the masses (wall speed, background
    # damping time; the rest test is in real-density terms already): `default`'s dynamics in stretched
    # time (the relaxation checks, every 500 steps, are 500 steps of the stretched dynamics too), so
    # close in states and steps.
    "mass-100-self-similar": ({"mass_scaling": 100.0}, {"damping_time": 2e-4}, 0.05),
    "mass-100-tau-2e-4": ({"mass_scaling": 100.0}, {"damping_time": 2e-4}, 0.5),
    "mass-100-strict": ({"mass_scaling": 100.0}, STRICT, 0.5),
    "mass-100-strict-speed-0.05": ({"mass_scaling": 100.0}, STRICT, 0.05),
    "mass-100-strict-speed-0.01": ({"mass_scaling": 100.0}, STRICT, 0.01),
    "mass-10-speed-0.03": ({"mass_scaling": 10.0}, {}, 0.03),
    "mass-1000-speed-0.1": ({"mass_scaling": 1000.0}, {}, 0.1),
    "mass-1000-speed-0.025": ({"mass_scaling": 1000.0}, {}, 0.025),
    "mass-100-ke-0.3": ({"mass_scaling": 100.0}, {"ke_ratio": 0.3}, 0.5),
    "mass-1000-speed-2": ({"mass_scaling": 1000.0}, {}, 2.0),
    "mass-1000-speed-5-safety-0.9": ({"mass_scaling": 1000.0, "safety_factor": 0.9}, {}, 5.0),
}
#: Perturbed twins run by default (see "Noise floor" above); any GRID name takes a "~K" suffix.
PERTURBED = ("mass-100~1", "mass-100~2", "mass-100~3", "mass-100-speed-0.25~1", "mass-100-speed-0.25~2",
             "mass-100-speed-0.025~1", "mass-100-speed-0.01~1", "safety-0.25~1")
PERTURBATION_M = 1e-12

#: The thesis-like study: (numerics overrides, quasi-static overrides, wall speed m/s or a dict of the
#: compress and unload stages' move fields), every point with
#: THESIS_LIKE_NUMERICS under its own overrides. Names follow GRID's; the reference is slower.
THESIS_LIKE_NUMERICS = {"max_overlap_ratio": 0.3}
BALANCED_MOVES = {"wall_speed": 0.03125, "speed_up_to_inertial_number": 0.008}  # `balanced` until 2026-12-13 (6th session)
THESIS_LIKE_GRID = {
    "reference": ({"safety_factor": 0.1}, STRICT, 0.03125),
    "speed-0.5": ({}, {}, 0.5),           # the default until 2026-12-13; "speed-0.0625" is the default now
    "speed-0.25": ({}, {}, 0.25),
    "speed-0.0625": ({}, {}, 0.0625),
    "speed-0.03125": ({}, {}, 0.03125),
    "safety-0.9-speed-0.0625": ({"safety_factor": 0.9}, {}, 0.0625),
    "safety-0.9-speed-0.03125": ({"safety_factor": 0.9}, {}, 0.03125),
    "safety-0.9-speed-0.125": ({"safety_factor": 0.9}, {}, 0.125),
    "safety-0.9-speed-0.125-strict": ({"safety_factor": 0.9}, STRICT, 0.125),
    "mass-100": ({"mass_scaling": 100.0}, {}, 0.5),
    "mass-10-speed-0.02": ({"mass_scaling": 10.0}, {}, 0.02),
    # The wall sped up where the pressure allows, to a constant inertial number (engine.protocol,
    # move_speed): the stage fields instead of a single speed.
    "safety-0.9-speed-0.03125-inertial-0.005": ({"safety_factor": 0.9}, {},
                                                {"wall_speed": 0.03125, "speed_up_to_inertial_number": 0.005}),
    "safety-0.9-speed-0.0625-inertial-0.01": ({"safety_factor": 0.9}, {},
                                              {"wall_speed": 0.0625, "speed_up_to_inertial_number": 0.01}),
    "safety-0.9-speed-0.03125-inertial-0.006": ({"safety_factor": 0.9}, {},
                                                {"wall_speed": 0.03125, "speed_up_to_inertial_number": 0.006}),
    "safety-0.9-speed-0.03125-inertial-0.008": ({"safety_factor": 0.9}, {},
                                                {"wall_speed": 0.03125, "speed_up_to_inertial_number": 0.008}),
    # `balanced` with one relaxation criterion tightened at a time, and at the default dt: which of the
    # reference's differences leaves the rows at 0.2-0.35 kPa 2-2.7 % off.
    "balanced-ptol-0.03": ({"safety_factor": 0.9}, {"pressure_tolerance": 0.03}, BALANCED_MOVES),
    "balanced-ptol-0.02": ({"safety_factor": 0.9}, {"pressure_tolerance": 0.02}, BALANCED_MOVES),
    "balanced-ke-0.03": ({"safety_factor": 0.9}, {"ke_ratio": 0.03}, BALANCED_MOVES),
    "balanced-strict": ({"safety_factor": 0.9}, STRICT, BALANCED_MOVES),
    "balanced-safety-0.5": ({}, {}, BALANCED_MOVES),
    "accurate-ptol-0.03": ({}, {"pressure_tolerance": 0.03}, 0.03125),
    # `balanced` with its relaxation checks 100 steps more or less often: a change with no quasi-static
    # meaning that ends each relaxation at a slightly different step, so the spread of the curve over
    # such twins is the path noise of one 150-fibre mat (the 1e-12 m twin stays on the same path).
    "balanced-check-400": ({"safety_factor": 0.9}, {"check_every": 400}, BALANCED_MOVES),
    "balanced-check-600": ({"safety_factor": 0.9}, {"check_every": 600}, BALANCED_MOVES),
    "balanced-check-450": ({"safety_factor": 0.9}, {"check_every": 450}, BALANCED_MOVES),
    "balanced-check-550": ({"safety_factor": 0.9}, {"check_every": 550}, BALANCED_MOVES),
    # The reference's own path twin (checks every 550 steps, so its three checks in a row span 1,650
    # steps instead of 1,500: if anything stricter): how far the reference itself is reproducible on
    # this mat, which bounds the row error any setting can be shown to have against it.
    "reference-check-550": ({"safety_factor": 0.1}, {**STRICT, "check_every": 550}, 0.03125),
    # The floor's relaxation and the speed-up changed together (2026-12-13, sixth session): the stricter
    # KE test that brought the low rows closer with the slower speed-up for the high rows, and the
    # same with the unloading (which only the unloaded SVF reads, 0.04 % off in `balanced`) moved
    # faster to win back the steps.
    "ke-0.03-inertial-0.005": ({"safety_factor": 0.9}, {"ke_ratio": 0.03},
                               {"wall_speed": 0.03125, "speed_up_to_inertial_number": 0.005}),
    "ke-0.03-inertial-0.005-unload-fast": ({"safety_factor": 0.9}, {"ke_ratio": 0.03},
                                           {"wall_speed": 0.03125, "speed_up_to_inertial_number": 0.005,
                                            "unload": {"wall_speed": 0.0625, "speed_up_to_inertial_number": 0.02}}),
}
#: The loading of "ke-0.03-inertial-0.005" (the compress stage's own ke_ratio) with the fast unloading
#: at the default KE / elastic < 0.1: the unloaded mat creeps under its weight at a KE ratio near
#: 0.05 for 10^5 steps, which a 0.03 test waits out on the last increment.
LOAD_STRICT_UNLOAD_FAST = {"wall_speed": 0.03125, "speed_up_to_inertial_number": 0.005, "ke_ratio": 0.03,
                           "unload": {"wall_speed": 0.0625, "speed_up_to_inertial_number": 0.02, "ke_ratio": None}}
THESIS_LIKE_GRID["load-ke-0.03-inertial-0.005-unload-fast"] = ({"safety_factor": 0.9}, {}, LOAD_STRICT_UNLOAD_FAST)
#: The same loading with the unloading of `balanced` until the sixth session (1/32 m/s to I = 0.008,
#: KE < 0.1), `balanced` since: the fast unloading above is 4.8-7.6 % RMS off the reference's unloading
#: pressure and 8.9-9.5 % in its contacts over three twins, this one 1.9-3.3 % and 5.0-5.5 %, for
#: 52,000 steps more.
LOAD_STRICT = {**LOAD_STRICT_UNLOAD_FAST, "unload": {"speed_up_to_inertial_number": 0.008, "ke_ratio": None}}
THESIS_LIKE_GRID["load-ke-0.03-inertial-0.005"] = ({"safety_factor": 0.9}, {}, LOAD_STRICT)
#: ... and path twins (checks every 450 and 550 steps), as for `balanced`.
for _every in (450, 550):
    THESIS_LIKE_GRID[f"ke-0.03-inertial-0.005-unload-fast-check-{_every}"] = (
        {"safety_factor": 0.9}, {"ke_ratio": 0.03, "check_every": _every},
        THESIS_LIKE_GRID["ke-0.03-inertial-0.005-unload-fast"][2])
    THESIS_LIKE_GRID[f"load-ke-0.03-inertial-0.005-unload-fast-check-{_every}"] = (
        {"safety_factor": 0.9}, {"check_every": _every}, LOAD_STRICT_UNLOAD_FAST)
TWIN_CHECKS = (400, 450, 550, 600)      # check_every of path twins (the default is 500)
for _every in TWIN_CHECKS:               # `balanced` now: five twins, as for `balanced` before (PATH_TWINS)
    THESIS_LIKE_GRID[f"load-ke-0.03-inertial-0.005-check-{_every}"] = (
        {"safety_factor": 0.9}, {"check_every": _every}, LOAD_STRICT)
#: `balanced` with a faster floor (2026-12-14, eleventh session): the wall's floor speed, where the
#: pressure is too low for the speed-up, sets most steps of a deep mat's first increments (993,000 of
#: the thesis patch's 1.73 M first-compression steps are 19 wall steps at 1/32 m/s below 10 Pa).
FLOOR_GRID = {
    "balanced-floor-0.0625": {**LOAD_STRICT, "wall_speed": 0.0625, "unload": {**LOAD_STRICT["unload"], "wall_speed": 0.03125}},
    "balanced-floors-0.0625": {**LOAD_STRICT, "wall_speed": 0.0625},
}
#: ... and `balanced` with the floor kept but a faster wall only where a move starts below 10 Pa
#: (``low_pressure_wall_speed``, both stages): on this mat the first two moves of the loading and the
#: last of the unloading, on the thesis patch the 19 rows.
for _speed in (0.0625, 0.125):
    FLOOR_GRID[f"balanced-low-{_speed}"] = {**LOAD_STRICT, "low_pressure_wall_speed": _speed}
for _name, _moves in FLOOR_GRID.items():
    THESIS_LIKE_GRID[_name] = ({"safety_factor": 0.9}, {}, _moves)
for _every in (450, 550):
    THESIS_LIKE_GRID[f"balanced-floor-0.0625-check-{_every}"] = (
        {"safety_factor": 0.9}, {"check_every": _every}, FLOOR_GRID["balanced-floor-0.0625"])


class Study:
    """One network, its protocol and its grid of numerics; runs cached under ``cache``."""

    def __init__(self, name, network, protocol, grid, perturbed=(), base_numerics=None, deposit=None,
                 rank_key="worst_error"):
        self.name, self.network, self.protocol, self.grid = name, network, protocol, grid
        self.rank_key = rank_key      # the error the front and the plot rank by (see main)
        self.perturbed, self.base_numerics = tuple(perturbed), dict(base_numerics or {})
        self.cache = os.path.join(HERE, ".cache", "accuracy" if name == "short-fibre" else f"accuracy_{name.replace('-', '_')}")
        self.deposit = deposit or os.path.join(self.cache, "deposit.h5")

    def path(self, name):
        return os.path.join(self.cache, f"{name}.h5")


def study_named(name):
    if name == "short-fibre":
        return Study(name, NETWORK, [
            {"kind": "compress", "target_pressure": 10_000.0, "strain_increment": 0.02},
            {"kind": "unload", "strain_increment": 0.01}], GRID, PERTURBED)
    if name == "thesis-like":
        sys.path.insert(0, HERE)
        import wall_speed
        return Study(name, wall_speed.deposit_spec(), [
            {"kind": "compress", "target_pressure": 5_000.0, "strain_increment": 0.02},
            {"kind": "unload", "strain_increment": 0.01}], THESIS_LIKE_GRID, ("speed-0.0625~1",),
            THESIS_LIKE_NUMERICS, deposit=os.path.join(wall_speed.CACHE, "deposit.h5"),
            rank_key="worst_error_with_pressure")
    raise SystemExit(f"unknown study {name!r}; known: short-fibre, thesis-like")


def split_name(study, name):
    """(grid point, perturbation seed or None) of a run name such as ``mass-100~2``."""
    base, _, seed = name.partition("~")
    if base not in study.grid or (seed and not seed.isdigit()):
        raise SystemExit(f"unknown run {name!r}; known: {', '.join(study.grid)}, each optionally with ~K")
    return base, (int(seed) if seed else None)


def deposit_path(study, perturbation=None):
    return study.deposit if perturbation is None else os.path.join(study.cache, f"deposit~{perturbation}.h5")


def ensure_perturbed_deposit(study, seed):
    """A copy of the deposit with every sphere centre moved by a random PERTURBATION_M (seed ``seed``),
    written under a temporary name and renamed."""
    import shutil

    import h5py

    path = deposit_path(study, seed)
    if not os.path.exists(path):
        tmp = path + ".tmp"
        shutil.copyfile(deposit_path(study), tmp)
        with h5py.File(tmp, "r+") as f:
            position = f["state/particles/position"]
            rng = np.random.default_rng(seed)
            position[...] = position[...] + PERTURBATION_M * rng.uniform(-1.0, 1.0, position.shape)
        os.replace(tmp, path)
    return path


def ensure_deposit(study, fresh=False):
    from engine.runner import run_spec
    from engine.spec import Spec

    path = deposit_path(study)
    if fresh or not os.path.exists(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        started = time.perf_counter()
        out = run_spec(Spec.model_validate(study.network), output=path, plots=False)
        print(f"deposited: SVF {out.summary.get('settled_svf'):.4f}, {out.sim.step} steps, "
              f"{time.perf_counter() - started:.0f} s", file=sys.stderr)
    return path


def moves_of(entry, kind="compress"):
    """The move fields of a grid entry's ``kind`` stage (compress or unload): its third item, a wall
    speed in m/s or a dict of move fields such as ``speed_up_to_inertial_number``, whose ``unload``
    key, if any, holds the unload stage's own fields over the rest."""
    speed = entry[2]
    if not isinstance(speed, dict):
        return {"wall_speed": speed}
    moves = {k: v for k, v in speed.items() if k != "unload"}
    return {**moves, **speed.get("unload", {})} if kind == "unload" else moves


def spec_of(study, name):
    from engine.spec import Spec

    base, perturbation = split_name(study, name)
    numerics, quasi_static, _ = study.grid[base]
    doc = {k: study.network[k] for k in ("box", "material", "body", "outputs", "seed") if k in study.network}
    doc["network"] = {"kind": "result", "path": deposit_path(study) if perturbation is None
                      else ensure_perturbed_deposit(study, perturbation)}
    doc["protocol"] = [dict(stage, **moves_of(study.grid[base], stage["kind"])) for stage in study.protocol]
    doc["numerics"] = dict(study.base_numerics, **numerics, quasi_static=quasi_static)
    return Spec.model_validate(doc)


def run_point(study, name, fresh=False):
    from engine.runner import run_spec

    path = study.path(name)
    if fresh or not os.path.exists(path):
        os.makedirs(study.cache, exist_ok=True)
        started = time.perf_counter()
        out = run_spec(spec_of(study, name), output=path, plots=False)
        print(f"{name}: {out.summary['status']}, {out.sim.step} steps, {time.perf_counter() - started:.0f} s",
              file=sys.stderr, flush=True)
    return path


def curves(path):
    """Loading and unloading rows (svf, pressure, contacts per fibre) and the run's summary."""
    from engine.results import read_summary

    summary, _, cols = read_summary(path)
    load = cols["stage"] == 0
    unload = cols["stage"] == 1
    return {
        "load": (cols["svf"][load], cols["pressure_pa"][load], cols["contacts_per_fibre"][load]),
        "unload": (cols["svf"][unload], cols["pressure_top_pa"][unload], cols["contacts_per_fibre"][unload]),
    }, summary


def matched_curve_errors(curve, reference_curve):
    """Rows of two curves (svf, pressure, contacts) at the same wall gap, both above ``P_FLOOR``: the
    matched (candidate, reference) row indices and the relative pressure errors; empty where none.

    Every run steps the wall by the same increments from the same deposited state, so their rows
    share SVF exactly (to rounding) unless a brake shortened a step. No interpolation: between two
    rows a steep loading curve changes pressure many-fold."""
    (phi, p, _), (phi_r, p_r, _) = curve, reference_curve
    pairs = [(k, m) for k in range(phi.shape[0]) for m in range(phi_r.shape[0])
             if abs(phi[k] / phi_r[m] - 1.0) < MATCH_SVF and p[k] > P_FLOOR and p_r[m] > P_FLOOR]
    k, m = (np.array(x, dtype=int) for x in zip(*pairs)) if pairs else (np.zeros(0, int), np.zeros(0, int))
    return k, m, p[k] / p_r[m] - 1.0


def errors(candidate, reference):
    """Error measures of one run's curves against the reference's (see the module docstring)."""
    from engine.analysis import svf_at_pressure

    phi, p, c = candidate["load"]
    phi_r, p_r, c_r = reference["load"]
    k, m, rel = matched_curve_errors(candidate["load"], reference["load"])
    out = {"matched_rows": len(k)}
    if len(k):
        out["pressure_max_rel_error"] = float(np.max(np.abs(rel)))
        out["pressure_rms_rel_error"] = float(np.sqrt(np.mean(rel**2)))
        out["contacts_rms_rel_error"] = float(np.sqrt(np.mean((c[k] / c_r[m] - 1.0) ** 2)))
        # Row by row too: where on the curve the error sits says which knob it belongs to.
        out["row_errors"] = [{"svf": float(phi_r[j]), "pressure_reference_pa": float(p_r[j]),
                              "pressure_rel_error": float(e)} for j, e in zip(m, rel)]
    # The same curves read the other way: SVF at given pressures (what a designer reads off), which
    # stays meaningful where the loading curve is so steep that a tiny SVF shift is a large P error.
    svf_errors = []
    for target in PRESSURES_READ:
        a, b = svf_at_pressure(phi, p, target), svf_at_pressure(phi_r, p_r, target)
        if math.isfinite(a) and math.isfinite(b):
            svf_errors.append(abs(a / b - 1.0))
    out["svf_at_pressure_max_rel_error"] = max(svf_errors) if svf_errors else float("nan")
    # The unloading curve too (every run unloads by the same increments from the same end of loading
    # unless a brake shortened a loading step): the hysteresis a user reads.
    k, m, rel = matched_curve_errors(candidate["unload"], reference["unload"])
    out["unload_matched_rows"] = len(k)
    if len(k):
        c_u, c_ru = candidate["unload"][2], reference["unload"][2]
        out["unload_pressure_max_rel_error"] = float(np.max(np.abs(rel)))
        out["unload_pressure_rms_rel_error"] = float(np.sqrt(np.mean(rel**2)))
        out["unload_contacts_rms_rel_error"] = float(np.sqrt(np.mean((c_u[k] / c_ru[m] - 1.0) ** 2)))
    unloaded = [svf_at_pressure(u[0][::-1], u[1][::-1], READ_AT) for u in (candidate["unload"], reference["unload"])]
    out["unloaded_svf"] = unloaded[0]
    out["unloaded_svf_rel_error"] = abs(unloaded[0] / unloaded[1] - 1.0) if all(map(math.isfinite, unloaded)) \
        else float("nan")
    return out


def _pct(x):
    return f"{100 * x:8.2f}%" if x is not None and math.isfinite(x) else "      n/a"


#: The error columns both tables print, and their cells for one row of ``errors``.
ERROR_HEADER = f"{'P max':>9}{'P rms':>9}{'SVF@P':>9}{'unl SVF':>9}{'Nc rms':>9}{'unl P':>9}{'unl Nc':>9}"


def _error_cells(r):
    return (f"{_pct(r.get('pressure_max_rel_error'))}{_pct(r.get('pressure_rms_rel_error'))}"
            f"{_pct(r.get('svf_at_pressure_max_rel_error'))}{_pct(r['unloaded_svf_rel_error'])}"
            f"{_pct(r.get('contacts_rms_rel_error'))}{_pct(r.get('unload_pressure_rms_rel_error'))}"
            f"{_pct(r.get('unload_contacts_rms_rel_error'))}")


def _print_pairs(title, width, rows, label):
    """A table of run-against-twin error rows, each labelled ``label(row)``."""
    header = f"{title:<{width}}{'rows':>6}{ERROR_HEADER}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{label(r):<{width}}{r['matched_rows']:>6}{_error_cells(r)}")


def cached_perturbed(study):
    if not os.path.isdir(study.cache):
        return []
    return sorted(n[:-3] for n in os.listdir(study.cache) if "~" in n and n.endswith(".h5") and not n.startswith("deposit"))


def noise_floor(study):
    """Each cached perturbed run against its unperturbed twin (same numerics): printed as a table,
    returned as JSON rows."""
    rows = []
    for name in cached_perturbed(study):
        base, _ = split_name(study, name)
        twin = study.path(base)
        if not os.path.exists(twin):
            continue
        (cur, summary), (ref, _) = curves(study.path(name)), curves(twin)
        if summary["status"] != "completed":
            continue
        rows.append(dict(name=name, twin=base, perturbation_m=PERTURBATION_M, **errors(cur, ref)))
    if rows:
        _print_pairs("noise floor: run vs twin", 44, rows, lambda r: f"{r['name']} vs {r['twin']}")
        print(f"(each twin pair differs only by a random {PERTURBATION_M:g} m move of every sphere before loading)\n")
    return rows


#: Twins that differ only in ``check_every`` (THESIS_LIKE_GRID), by group: the first of each is the
#: twin the others are compared with. `balanced` until the sixth session of 2026-12-13, and since.
PATH_TWINS = {
    "balanced-until-2026-12-13": ("safety-0.9-speed-0.03125-inertial-0.008",
                                  *(f"balanced-check-{e}" for e in TWIN_CHECKS)),
    "balanced": ("load-ke-0.03-inertial-0.005", *(f"load-ke-0.03-inertial-0.005-check-{e}" for e in TWIN_CHECKS)),
    "balanced-floor-0.0625": ("balanced-floor-0.0625", *(f"balanced-floor-0.0625-check-{e}" for e in (450, 550))),
}


def path_noise(study, reference_name, twins):
    """The spread of the loading curve over ``twins`` (the cached ones, at least two): each twin
    against the first, and per matched row the standard deviation of the pressure over the twins
    (relative to their mean) and the twins' mean against ``reference_name``'s. Printed as a table;
    returned as JSON (None with fewer than two twins cached)."""
    names = [n for n in twins if n in study.grid and os.path.exists(study.path(n))]
    if len(names) < 2 or not os.path.exists(study.path(reference_name)):
        return None
    loads = {n: curves(study.path(n))[0] for n in names}
    first = loads[names[0]]
    pairs = [dict(name=n, twin=names[0], **errors(loads[n], first)) for n in names[1:]]
    phi_r, p_r, _ = curves(study.path(reference_name))[0]["load"]
    rows = []
    for m in range(phi_r.shape[0]):
        p = []
        for n in names:
            phi, pn, _ = loads[n]["load"]
            k = np.nonzero(np.abs(phi / phi_r[m] - 1.0) < MATCH_SVF)[0]
            if k.size:
                p.append(pn[k[0]])
        if len(p) == len(names) and p_r[m] > P_FLOOR and min(p) > P_FLOOR:
            p = np.array(p)
            rows.append({"svf": float(phi_r[m]), "pressure_reference_pa": float(p_r[m]),
                         "twins_rel_std": float(np.std(p, ddof=1) / np.mean(p)),
                         "twins_mean_rel_error": float(np.mean(p) / p_r[m] - 1.0)})
    _print_pairs(f"path noise: twin vs {names[0]}", 60, pairs, lambda r: r["name"])
    print(f"per row over the {len(names)} twins: SVF, {reference_name}'s P, twins' std / mean, twins' mean vs {reference_name}")
    for r in rows:
        print(f"  {r['svf']:.5f} {r['pressure_reference_pa']:9.1f} Pa {100 * r['twins_rel_std']:7.2f}%"
              f" {100 * r['twins_mean_rel_error']:+8.2f}%")
    print("(twins differ only in check_every, the steps between relaxation checks: no quasi-static meaning)\n")
    return {"twins": names, "pairs": pairs, "rows": rows}


def print_row_errors(rows, against):
    """Each run's pressure error on every matched row, a column per row of ``against``'s loading."""
    ref_rows = next((r["row_errors"] for r in rows if r["name"] == against and "row_errors" in r), None)
    if not ref_rows:
        return
    svfs = [e["svf"] for e in ref_rows]
    print(f"\nP / P_{against} - 1 on the matched rows ({against}'s pressure in kPa over its SVF):")
    print(f"{'run':<42}" + "".join(f"{e['pressure_reference_pa'] / 1e3:>7.2f}" for e in ref_rows))
    print(f"{'':<42}" + "".join(f"{s:>7.4f}" for s in svfs))
    for r in rows:
        if r["name"] == against or "row_errors" not in r:
            continue
        by_svf = {round(e["svf"], 9): e["pressure_rel_error"] for e in r["row_errors"]}
        cells = (by_svf.get(round(s, 9)) for s in svfs)
        print(f"{r['name']:<42}" + "".join(f"{100 * c:>+6.1f}%" if c is not None else f"{'':>7}" for c in cells))


def pareto(rows, key="worst_error"):
    """Names on the front: completed runs that no other completed run beats on both cost (sphere-steps)
    and worst error (``key``: of the SVF readings, or with pressure at matched SVF)."""
    done = [r for r in rows if r["status"] == "completed" and "~" not in r["name"]]
    front = []
    for r in done:
        e = r[key]
        if not any(o["sphere_steps"] < r["sphere_steps"] and o[key] <= e for o in done if o is not r):
            front.append(r["name"])
    return front


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--study", default="short-fibre", help="short-fibre (default) or thesis-like")
    parser.add_argument("--only", help="comma-separated grid points (default: all)")
    parser.add_argument("--fresh", action="store_true", help="rerun the named points even if cached")
    parser.add_argument("--against", default="reference",
                        help="the run the errors are measured against (default: the reference)")
    parser.add_argument("--json", help="write the table as JSON here")
    parser.add_argument("--plot", help="write the run-time-vs-error plot here")
    parser.add_argument("--rows", action="store_true",
                        help="also print each run's pressure error row by row (matched SVF)")
    args = parser.parse_args()
    study = study_named(args.study)
    names = args.only.split(",") if args.only else list(study.grid) + list(study.perturbed)
    for name in names:
        split_name(study, name)
    ensure_deposit(study)
    for name in names:
        run_point(study, name, args.fresh)
    noise = noise_floor(study)
    if not os.path.exists(study.path(args.against)):
        raise SystemExit(f"no {args.against} run yet: run --only {args.against} to get the errors against it")
    paths_noise = {group: path_noise(study, args.against, twins) for group, twins in PATH_TWINS.items()}
    ref_curves, ref_summary = curves(study.path(args.against))
    deposit_steps = curves(deposit_path(study))[1]["steps"]      # step counts go on from the deposit's
    ref_steps = ref_summary["steps"] - deposit_steps
    rows = []
    # The table covers every cached point, also those run in earlier parts.
    for name in (n for n in list(study.grid) + cached_perturbed(study) if os.path.exists(study.path(n))):
        cur, summary = curves(study.path(name))
        entry = study.grid[split_name(study, name)[0]]
        numerics, quasi_static, moves = entry[0], entry[1], moves_of(entry)
        row = {"name": name, "numerics": numerics, "quasi_static": quasi_static,
               "wall_speed_m_s": moves["wall_speed"], "moves": moves,
               "unload_moves": moves_of(entry, "unload"),
               "status": summary["status"], "reason": summary["reason"], "wall_clock_s": summary["wall_clock_s"],
               "steps": summary["steps"] - deposit_steps,
               "sphere_steps": (summary["steps"] - deposit_steps) * summary["spheres"], "dt_s": summary["dt_s"],
               "speedup_steps": ref_steps / max(summary["steps"] - deposit_steps, 1),
               "speedup_wall_clock": ref_summary["wall_clock_s"] / summary["wall_clock_s"]}
        row.update(errors(cur, ref_curves))
        # The front and the plot rank by the SVF readings: pressure at matched SVF is not comparable
        # for many settings on this network and at its noise floor for the rest (module docstring).
        finite = lambda e: e if e is not None and math.isfinite(e) else math.inf  # noqa: E731
        row["worst_error"] = max(finite(row["svf_at_pressure_max_rel_error"]), finite(row["unloaded_svf_rel_error"]))
        row["worst_error_with_pressure"] = max(finite(row.get("pressure_max_rel_error")),
                                               finite(row["unloaded_svf_rel_error"]))
        rows.append(row)
    front = pareto(rows, study.rank_key)
    header = f"{'run':<42}{'status':>10}{'wall s':>8}{'Msteps':>8}{'speedup':>9}{ERROR_HEADER}  front"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['name']:<42}{r['status']:>10}{r['wall_clock_s']:>8.1f}{r['steps'] / 1e6:>8.3f}"
              f"{r['speedup_steps']:>8.1f}x{_error_cells(r)}  {'*' if r['name'] in front else ''}")
    print(f"speedup: {args.against}'s steps over the run's (same network, so the same cost per step within "
          "the contact count's effect); wall-clock depends on the machine's load when each ran")
    if args.rows:
        print_row_errors(rows, args.against)
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6.5, 4.5))
        for r in rows:
            if r["name"] == args.against or r["status"] != "completed" or "~" in r["name"]:
                continue
            e = max(r[study.rank_key], 1e-4)
            ax.scatter(r["sphere_steps"], 100 * e, color="C1" if r["name"] in front else "C0")
            label = r["name"].replace("safety-", "dt ").replace("speed-", "v ").replace("-inertial-", " I ")
            ax.annotate(label.replace("-", " "), (r["sphere_steps"], 100 * e), fontsize=6.5, xytext=(3, 3),
                        textcoords="offset points", rotation=20)
        on_front = sorted((r for r in rows if r["name"] in front and r["name"] != args.against),
                          key=lambda r: r["sphere_steps"])
        ax.plot([r["sphere_steps"] for r in on_front], [100 * max(r[study.rank_key], 1e-4) for r in on_front],
                color="C1", lw=1, label="Pareto front")
        ax.axvline(ref_steps * ref_summary['spheres'] / 20, color="grey", ls=":",
                   label=f"20x cheaper than {args.against}")
        ax.axhline(2.0, color="grey", ls="--", label="2 % error")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("sphere-steps (cost)")
        ax.set_ylabel("worst error (SVF at 0.3-3 kPa, unloaded SVF), %" if study.rank_key == "worst_error"
                      else "worst error (P at matched SVF max, unloaded SVF), %")
        ax.set_title(f"{args.against}: {ref_steps * ref_summary['spheres']:.3g} sphere-steps; failed runs left out",
                     fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
    if args.json:
        with open(args.json + ".tmp", "w") as fh:
            json.dump({"study": study.name, "against": args.against, "rows": rows, "pareto_front": front,
                       "noise_floor": noise, "path_noise": paths_noise}, fh, indent=1)
        os.replace(args.json + ".tmp", args.json)
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
