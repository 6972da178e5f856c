"""The README's first command: deposit a small network, compress it, unload it; print what it measured.

The spec is ``DEMO_SPEC`` (also ``examples/demo.json``, kept equal by a test): 60 fibres of 12 spheres in
a 0.3 mm periodic box, sized to finish in about a minute on 2 cores.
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
        # Steps of 1 %, shortened near the target: these stubby fibres jam near SVF 0.28, where a 3 %
        # step went from 350 Pa to 22 kPa in one row and a 1 % step from 4.98 to 11.7 kPa; landing
        # within 10 % it ends at 5.05 kPa.
        {"kind": "compress", "target_pressure": 5000.0, "strain_increment": 0.01,
         "target_pressure_tolerance": 0.1},
        {"kind": "unload", "strain_increment": 0.03},
    ],
    # The balanced preset (engine.presets: dt 0.9 x critical, the wall sped up where the pressure
    # allows) with the default rest test, every sphere below 1 mm/s. The demo used 5 mm/s to settle in
    # 2.4x fewer steps, but under the quasi-static drag (tau = 2e-5 s) a fibre falls at g tau = 4 mm/s
    # at this gravity, so a mat bouncing off the bottom wall passed for one at rest: its unloaded row
    # held 0.17 fibre contacts per fibre (3.6 deposited) with a fifth of its weight on the wall
    # (measured 2026-12-14; tests/test_protocol.py, the falling pair).
    "numerics": {"preset": "balanced"},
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
        outcome = run_spec(spec, output=output, progress=bar, activity=bar.activity)
    finally:
        bar.close()
    _print_summary(outcome.summary, outcome.paths)
    return 0 if outcome.summary["completed"] else 3
