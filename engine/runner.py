"""Run a Spec: build the scene, run its stages in order, and report the final state.

One entry point for every door (CLI now; the service's workers later). ``progress(stage, fraction)``
is called between chunks and may return True to stop; what was computed is kept and reported.
"""
import json
import os
import tempfile
import time

import numpy as np

from . import __version__
from .simulation import Simulation
from .spec import Spec, build_scene


def run_spec(spec: Spec, progress=None, chunk=2000):
    scene = build_scene(spec)
    n = spec.numerics
    sim = Simulation(scene, dt=None if n.dt == "auto" else n.dt, safety_factor=n.safety_factor, skin=n.skin)
    started = time.perf_counter()
    stopped = False
    stages = []
    for index, stage in enumerate(spec.protocol):
        steps = stage.steps if stage.steps is not None else max(int(round(stage.time / sim.dt)), 1)
        first = sim.step

        def callback(s, index=index, steps=steps, first=first):
            if progress is None:
                return False
            return bool(progress(index, (s.step - first) / steps))

        done = sim.run(steps, chunk=chunk, callback=callback)
        stages.append({"kind": stage.kind, "steps_requested": steps, "steps_done": done})
        if done < steps:
            stopped = True
            break
    return sim, {
        "engine_version": __version__,
        "completed": not stopped,
        "stages": stages,
        "spheres": scene.n_spheres,
        "steps": sim.step,
        "time_s": sim.time,
        "dt_s": sim.dt,
        "critical_dt_s": sim.critical_dt,
        "critical_dt_limited_by": sim.critical_dt_limit,
        "wall_clock_s": time.perf_counter() - started,
        "energies_j": sim.energies(),
        "contacts": sim.contacts(),
        "wall_forces_n": sim.wall_forces().tolist(),
        "positions_m": sim.particles.position.tolist(),
    }


def write_json_atomically(path, payload):
    """Write to a temporary file beside ``path`` and rename: no half-written file under the final name."""
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=directory)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=1)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
