"""Compile every kernel a run can use into numba's on-disk cache, before the first job needs it.

A fresh machine or container compiles the kernels on its first run: on 2 cores the demo took 175-257
s from an empty cache against 94 s warm (2026-12-21), and its later stages' compiling, as they
start, reads as pace to the ETA. ``fibredem compile`` does that work once ahead of time, e.g. while
a Docker image is built (``Dockerfile``), by running tiny specs that go through every path a spec
can take: each network source (generated, explicit, an earlier result), each stage kind, the fall's
carrier forces, checkpoints, the analysis, the summary, the HDF5 writer and the plots, and every
combination of the optional features that change the kernels' compiled signatures (``feature_spec``,
36 of them). They run a few thousand steps each and their files go to a temporary folder that is
removed. From an empty cache on this project's 2-core machine it took 467 s (2026-12-21; the mat 192
s, each combination 0.1-52 s: those that open a new path compile most). ``tests/test_warmup.py``
checks that a fresh process running other specs then compiles nothing.

numba keys its cache on the kernel's signature, its source file and the machine (CPU name and
features): a cache built on one CPU model is not used on another, where the kernels compile again on
the first run, as without it. ``NUMBA_CACHE_DIR`` chooses where the cache lives (beside the sources
by default).
"""
import itertools
import os
import sys
import tempfile
import time

#: A mat of 8 short curled and kinked fibres in a periodic box: every stage kind, a few steps each.
#: Caps (``max_steps``, ``max_increments``, ``max_relax_steps``) end each stage early; none of it
#: needs to converge, only to run.
MAT_SPEC = {
    "box": {"length": [0.15e-3, 0.15e-3, 0.4e-3], "periodic": [True, True, False]},
    "material": {"restitution": 0.5},       # below 1: the damping's calibration (a kernel of its own)
    "body": {"gravity": [0.0, 0.0, -200.0]},
    "network": {"kind": "generated", "spawn_svf": 0.05,
                "fibres": {"count": 8, "length": {"kind": "fixed", "value": 0.072e-3},
                           "orientation": {"kind": "planar", "tilt": 0.3},
                           "shape": {"curl": 0.15, "kink_probability": 0.2, "kink_angle": 0.3}}},
    "protocol": [
        {"kind": "deposit", "max_steps": 1500},
        {"kind": "relax", "max_steps": 1000},
        {"kind": "compress", "target_strain": 0.5, "strain_increment": 0.05, "max_increments": 2,
         "speed_up_to_inertial_number": 0.01, "target_pressure_tolerance": None},
        {"kind": "hold", "steps": 500},
        {"kind": "unload", "strain_increment": 0.05, "max_increments": 1},
        {"kind": "run", "steps": 500},
    ],
    "numerics": {"chunk_steps": 500, "quasi_static": {"check_every": 250, "max_relax_steps": 1000}},
    "seed": 1,
}


def feature_spec(bonds, friction, walls, constraints):
    """Two explicit fibres, near enough to be contact candidates, with one combination of the
    features that each pass an array, or None where the scene does without, to the step's kernels
    (``engine.simulation``): every combination is its own compiled signature.

    ``bonds``: "none" (single spheres), "plain" or "damped" (bond dashpots); ``friction``: fibre-fibre
    friction on or off (the contacts' tangential history); ``walls``: "none", "smooth" or "rough"
    (wall friction, the walls' history); ``constraints``: a clamp and a load, or none."""
    spheres = 1 if bonds == "none" else 4
    upper = {"centres": [[18e-6 * k, 0.0, 30e-6] for k in range(spheres)]}
    lower = {"centres": [[9e-6 + 18e-6 * k, 0.0, 13e-6] for k in range(spheres)]}
    if constraints:
        lower["constraints"] = [{"spheres": [0], "clamp": True},
                                {"spheres": [spheres - 1], "force": [0.0, 0.0, -1e-9]}]
    spec = {
        "material": {"friction": 0.3 if friction else 0.0,
                     "bond_damping_ratio": 0.3 if bonds == "damped" else 0.0},
        "box": {"length": [0.2e-3, 0.2e-3, 0.2e-3], "periodic": [True, True, False]},
        "body": {"gravity": [0.0, 0.0, -9.81], "damping": 2.5e-6},
        "network": {"kind": "explicit", "fibres": [lower, upper]},
        "protocol": [{"kind": "run", "steps": 250}, {"kind": "relax", "max_steps": 250}],
        "numerics": {"chunk_steps": 250, "quasi_static": {"check_every": 125}},
        "outputs": {"plots": False},
    }
    if walls != "none":
        wall_friction = 0.3 if walls == "rough" else 0.0
        spec["walls"] = [{"friction": wall_friction},
                         {"origin": [0.0, 0.0, 0.2e-3], "normal": [0.0, 0.0, -1.0], "friction": wall_friction}]
    return spec


#: Every combination of ``feature_spec``'s arguments.
FEATURES = list(itertools.product(("none", "plain", "damped"), (False, True), ("none", "smooth", "rough"),
                                  (False, True)))


def result_spec(path):
    """The mat's final state read back, its fibres set as they lie."""
    return {
        "box": MAT_SPEC["box"],
        "body": MAT_SPEC["body"],
        "network": {"kind": "result", "path": path, "rest_shape": "current"},
        "protocol": [{"kind": "run", "steps": 500}],
        "numerics": {"chunk_steps": 250},
    }


def warm_up(say=print):
    """Run the warm-up specs (see the module docstring); returns the seconds it took."""
    from .runner import run_spec
    from .spec import Spec

    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fibredem-compile-") as folder:
        mat = os.path.join(folder, "mat.h5")
        runs = [("a deposited mat, every stage, checkpointed", MAT_SPEC, mat, True),
                ("the mat read back from its result file", None, os.path.join(folder, "again.h5"), False)]
        runs += [(f"explicit fibres: bonds {b}, friction {'on' if f else 'off'}, walls {w}, "
                  f"{'constraints' if c else 'no constraints'}", feature_spec(b, f, w, c),
                  os.path.join(folder, "features.h5"), False) for b, f, w, c in FEATURES]
        for k, (name, spec, output, checkpointed) in enumerate(runs):
            began = time.perf_counter()
            checked = Spec.model_validate(spec if spec is not None else result_spec(mat))
            checkpoint = os.path.join(folder, "checkpoint.h5") if checkpointed else None
            outcome = run_spec(checked, output=output, checkpoint=checkpoint, checkpoint_every_s=0.0)
            if outcome.summary["status"] != "completed":
                raise RuntimeError(f"warm-up run '{name}' ended {outcome.summary['status']}: "
                                   f"{outcome.summary['reason']}")
            say(f"[{k + 1}/{len(runs)}] {name} ({time.perf_counter() - began:.1f} s)")
    return time.perf_counter() - start


def main():
    seconds = warm_up(lambda line: print(line, file=sys.stderr, flush=True))
    location = os.environ.get("NUMBA_CACHE_DIR") or "beside the engine's sources (__pycache__)"
    print(f"kernels compiled and cached in {seconds:.0f} s; cache: {location}")
    return 0


def engine_kernels():
    """Every numba dispatcher of the engine's loaded modules: {module.name: dispatcher}."""
    from numba.core.dispatcher import Dispatcher

    kernels = {}
    for module_name, module in list(sys.modules.items()):
        if module is None or not (module_name == "engine" or module_name.startswith("engine.")):
            continue
        for name, value in vars(module).items():
            if isinstance(value, Dispatcher) and value.__module__ == module_name:
                kernels[f"{module_name}.{name}"] = value
    return kernels


def compiled_in_this_process():
    """{kernel: [signature, ...]} of the engine's kernels this process compiled rather than loaded
    from the cache (numba's own counters): empty after a warm-up on this machine."""
    return {name: [str(sig) for sig in kernel.stats.cache_misses]
            for name, kernel in engine_kernels().items() if kernel.stats.cache_misses}
