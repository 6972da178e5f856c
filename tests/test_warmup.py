"""``fibredem compile``: after it, a fresh process on the same numba cache compiles nothing.

The probe's specs are not the warm-up's: the README demo and the cantilever example cut short, a
frictionless isotropic mat of lognormal lengths with bond dashpots, smooth walls and the fast preset,
and the demo's result read back with its rest shape kept. Each run_chunk signature a spec can make
(``engine.warmup.FEATURES``) that the warm-up missed would show up here as a kernel compiled in the
probe (numba's own cache-miss counters). The warm-up runs in a cache of its own, empty at the start,
so the test also measures what the Docker image's build step does.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import copy, json, os, sys
from engine.demo import DEMO_SPEC
from engine.runner import run_spec
from engine.spec import Spec
from engine.warmup import compiled_in_this_process

folder = sys.argv[1]
demo = copy.deepcopy(DEMO_SPEC)
demo["protocol"] = [{"kind": "deposit", "max_steps": 2000},
                    {"kind": "compress", "target_pressure": 5000.0, "strain_increment": 0.01,
                     "target_pressure_tolerance": 0.1, "max_increments": 2},
                    {"kind": "unload", "strain_increment": 0.03, "max_increments": 1}]
demo["numerics"]["quasi_static"] = {"max_relax_steps": 2000}
with open("examples/cantilever.json") as f:
    cantilever = json.load(f)
cantilever["protocol"][0]["steps"] = 2000
soft = {
    "material": {"friction": 0.0, "bond_damping_ratio": 0.1, "restitution": 0.7},
    "box": {"length": [0.2e-3, 0.2e-3, 0.5e-3], "periodic": [True, True, False]},
    "walls": [{"friction": 0.0}, {"origin": [0.0, 0.0, 0.5e-3], "normal": [0.0, 0.0, -1.0], "friction": 0.0}],
    "body": {"gravity": [0.0, 0.0, -100.0]},
    "network": {"kind": "generated", "fibres": {"count": 10, "orientation": {"kind": "isotropic"},
                "length": {"kind": "lognormal", "mean": 90e-6, "std": 20e-6, "max": 150e-6}}},
    "protocol": [{"kind": "deposit", "max_steps": 1000}, {"kind": "hold", "steps": 500},
                 {"kind": "relax", "max_steps": 500}],
    "numerics": {"preset": "fast", "chunk_steps": 500},
}
again = {"network": {"kind": "result", "path": os.path.join(folder, "demo.h5")},
         "protocol": [{"kind": "relax", "max_steps": 1000}]}
for name, spec in (("demo", demo), ("cantilever", cantilever), ("soft", soft), ("again", again)):
    outcome = run_spec(Spec.model_validate(spec), output=os.path.join(folder, name + ".h5"))
    assert outcome.summary["completed"], (name, outcome.summary["reason"])
print(json.dumps(compiled_in_this_process()))
"""


def test_after_fibredem_compile_a_fresh_process_compiles_no_kernel(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    warm = subprocess.run([sys.executable, "-m", "engine.cli", "compile"], cwd=ROOT, env=env,
                          capture_output=True, text=True)
    assert warm.returncode == 0, warm.stderr
    assert "kernels compiled and cached" in warm.stdout
    assert any((tmp_path / "numba-cache").rglob("*.nbc"))
    probe = subprocess.run([sys.executable, "-c", PROBE, str(tmp_path)], cwd=ROOT, env=env,
                           capture_output=True, text=True)
    assert probe.returncode == 0, probe.stderr
    compiled = json.loads(probe.stdout.strip().splitlines()[-1])
    assert compiled == {}, f"compiled after the warm-up: {sorted(compiled)}"


STEP_COMPILED = r"""
from engine.spec import Spec, build_scene
from engine.simulation import Simulation
from engine.warmup import feature_spec
sim = Simulation(build_scene(Spec.model_validate(feature_spec("plain", True, "rough", False))))
print(sim.step_compiled())
"""
#: Run in a fresh process: whether the cache holds any step kernel for this machine (no compiling).
BEFORE_HERE = "from engine.simulation import step_compiled_before_here; print(step_compiled_before_here())"


def test_step_compiled_tells_a_cached_step_from_one_that_must_compile(tmp_path):
    """``Simulation.step_compiled`` reads numba's cache: true in a fresh process once this one has
    compiled the step (same cache), false on an empty cache."""
    from engine.simulation import Simulation
    from engine.spec import Spec, build_scene
    from engine.warmup import feature_spec

    sim = Simulation(build_scene(Spec.model_validate(feature_spec("plain", True, "rough", False))))
    sim.compile_step()
    assert sim.step_compiled()
    cached = subprocess.run([sys.executable, "-c", STEP_COMPILED], cwd=ROOT, capture_output=True, text=True)
    assert cached.returncode == 0, cached.stderr
    assert cached.stdout.split() == ["True"]
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "empty-cache"))
    cold = subprocess.run([sys.executable, "-c", STEP_COMPILED], cwd=ROOT, env=env, capture_output=True,
                          text=True)
    assert cold.returncode == 0, cold.stderr
    assert cold.stdout.split() == ["False"]
    # The machine-wide look a run takes before it builds anything: any step kernel cached here.
    for environment, answer in ((None, "True"), (env, "False")):
        looked = subprocess.run([sys.executable, "-c", BEFORE_HERE], cwd=ROOT, env=environment,
                                capture_output=True, text=True)
        assert looked.returncode == 0 and looked.stdout.split() == [answer], looked.stderr


def test_set_up_says_it_compiles_only_where_the_step_is_not_compiled(monkeypatch):
    """The message that explains minutes of set-up on a machine's first run comes right after
    'setting up', and only where ``step_compiled`` says the step must compile."""
    from engine.runner import COMPILING, make_simulation
    from engine.simulation import Simulation
    from engine.spec import Spec
    from engine.warmup import feature_spec

    spec = Spec.model_validate(feature_spec("plain", True, "rough", False))
    warm = []
    make_simulation(spec, warm.append)
    assert COMPILING not in warm and warm[-1].startswith("setting up")
    monkeypatch.setattr(Simulation, "step_compiled", lambda self, constraints=None: False)
    cold = []
    make_simulation(spec, cold.append)
    assert cold[-2].startswith("setting up") and cold[-1] == COMPILING


def test_a_first_run_on_a_machine_says_so_before_it_builds_anything(monkeypatch):
    """On an empty cache the demo spent 45 s placing its fibres and setting up (compiling those
    kernels) before set-up's COMPILING: a run whose machine has no step kernel cached at all says so
    first, and repeats it in brackets after each set-up message; one whose machine has says nothing
    of it."""
    import engine.runner as runner
    from engine.spec import Spec
    from engine.warmup import feature_spec

    spec = Spec.model_validate(feature_spec("plain", True, "rough", False))
    monkeypatch.setattr(runner, "step_compiled_before_here", lambda: True)
    warm = []
    runner.make_simulation(spec, warm.append)
    assert runner.FIRST_RUN not in warm and warm[0] == "building the network: 2 fibres given"
    monkeypatch.setattr(runner, "step_compiled_before_here", lambda: False)
    cold = []
    runner.make_simulation(spec, cold.append)
    assert cold[:2] == [runner.FIRST_RUN, f"building the network: 2 fibres given ({runner.FIRST_RUN_BRIEF})"]
    # A service job shows only its latest message: set-up's steps each still say why they are slow.
    assert cold[2] == f"setting up 8 spheres and 6 bonds ({runner.FIRST_RUN_BRIEF})", cold
