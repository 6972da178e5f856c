"""The README's first command: deposit a small network, compress it, unload it; print what it measured.

The spec is ``DEMO_SPEC`` (also ``examples/demo.json``, kept equal by a test): 60 fibres of 12 spheres in
a 0.3 mm periodic box, sized to finish in about half a minute on 2 cores (33 s measured).
"""
import os

DEMO_SPEC = {
    "box": {"length": [0.3e-3, 0.3e-3, 1e-3], "periodic": [True, True, False]},
    "material": {"restitution": 0.5},
    # Gravity x20 (weight 5 Pa per unit area, far below the 0.1 kPa where the unloaded SVF is read) so
    # the deposited mat settles in a few 1e5 steps instead of 1e6.
    "body": {"gravity": [0.0, 0.0, -200.0]},
    "network": {"kind": "generated", "spawn_svf": 0.05,
                "fibres": {"count": 60, "length": {"kind": "fixed", "value": 0.216e-3},
                           "orientation": {"kind": "planar", "tilt": 0.3}, "shape": {"curl": 0.15}}},
    "protocol": [
        {"kind": "deposit"},
        {"kind": "compress", "target_pressure": 5000.0, "strain_increment": 0.03},
        {"kind": "unload", "strain_increment": 0.03},
    ],
    # A demo's rest: every sphere below 5 mm/s rather than the default 1 mm/s. The deposit settles in
    # 2.4x fewer steps (555,000 in all against 1.35 M) at an SVF 0.3 % from the strict one's
    # (0.2654 vs 0.2661); real runs keep the default (docs/validation.md, "Deposits, settled to rest").
    "numerics": {"quasi_static": {"rest_speed": 5e-3}},
    "seed": 1,
}


def run_demo(directory="fibredem-demo"):
    from .cli import _print_summary
    from .runner import run_spec
    from .spec import Spec

    os.makedirs(directory, exist_ok=True)
    output = os.path.join(directory, "demo.h5")
    spec = Spec.model_validate(DEMO_SPEC)
    print(f"fibredem demo: {spec.network.fibres.count} fibres deposited, compressed to "
          f"{spec.protocol[1].target_pressure:g} Pa and unloaded; results in {directory}/")
    from .cli import _ProgressBar
    bar = _ProgressBar(spec)
    try:
        outcome = run_spec(spec, output=output, progress=bar)
    finally:
        bar.close()
    _print_summary(outcome.summary, outcome.paths)
    return 0 if outcome.summary["completed"] else 3
