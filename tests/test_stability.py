"""Numerical stability under random and extreme inputs (issue 5).

The automatic step is ``safety_factor`` (0.5) x the critical step of ``engine.timestep``. Properties
checked here over random small scenes (hypothesis, derandomised so CI is reproducible):

* at the automatic dt a run never blows up: it ends with a finite state whose total energy has not
  grown (beyond the bounded Verlet fluctuation), or the guard stops it for a *physical* reason (an
  overlap beyond the guard's limit: contacts too soft for the impact), never for a numerical one
  (non-finite values, a sphere crossing a tenth of its radius per step, a bond stretched by half);
* no NaN or infinity ever reaches a results file, whatever stopped the run.

The dt sweep from 0.1x to 1.5x the critical step is ``benchmarks/stability.py`` (docs/performance.md).
"""
import json
import math

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

import engine
from engine.protocol import MAY_BE_UNDEFINED
from engine.runner import run_spec
from engine.spec import Spec

D = 18e-6
PROPERTY = settings(max_examples=30, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def _total_energy(sim):
    return sum(sim.energies().values())


@st.composite
def small_scenes(draw):
    """1-3 fibres of 1-8 spheres crossing one another 1.02 D apart, the upper one moving down at
    0.05-20 m/s and spinning; random stiffness ratio, restitution, friction; a wall below."""
    n_fibres = draw(st.integers(1, 3))
    lengths = [draw(st.integers(1, 8)) for _ in range(n_fibres)]
    fibres = []
    for k, n in enumerate(lengths):
        direction = np.array([1.0, 0.0, 0.0]) if k % 2 == 0 else np.array([0.0, 1.0, 0.0])
        start = np.array([1e-4, 1e-4, 1e-4 + k * 1.02 * D]) - 0.5 * (n - 1) * D * direction
        start += 0.5 * (n - 1) * D * np.array([1.0, 1.0, 0.0]) * (1 - direction)  # crossing near the middle
        fibres.append(start + np.arange(n)[:, None] * D * direction)
    material = engine.FibreMaterial(
        bond_modulus=draw(st.floats(1e8, 1e11)),
        contact_modulus=draw(st.floats(1e7, 1e10)),
        restitution=draw(st.sampled_from([0.1, 0.3, 0.5, 0.8, 1.0])),   # each new value calibrates ~1 s
        friction=draw(st.sampled_from([0.0, 0.3, 1.0])),
    )
    scene = engine.Scene.from_fibres(fibres, material=material, gravity=(0.0, 0.0, 0.0),
                                     box=engine.Box(length=(2e-4 + 8 * D, 2e-4 + 8 * D, 1e-3)),
                                     walls=[engine.Wall(origin=(0.0, 0.0, 1e-4 - 1.05 * D / 2))])
    n = scene.n_spheres
    speed = draw(st.floats(0.05, 20.0))
    velocity = np.zeros((n, 3))
    top = scene.fibre_id == n_fibres - 1
    velocity[top, 2] = -speed
    scene.velocity = velocity
    scene.angular_velocity = np.tile([0.0, 0.0, draw(st.floats(0.0, 1e4))], (n, 1))
    return scene


@PROPERTY
@given(small_scenes())
def test_the_automatic_time_step_never_blows_up(scene):
    sim = engine.Simulation(scene)
    e0 = _total_energy(sim)
    try:
        sim.run(4000, chunk=1000)
    except engine.StabilityError as err:
        # The one guard a stable integration may trip: an impact too hard for the contact's stiffness.
        assert "overlap" in err.cause, str(err)
        return
    for array in (sim.particles.position, sim.particles.velocity, sim.particles.angular_velocity):
        assert np.isfinite(array).all()
    # Dissipation only removes energy; Verlet's energy error is a bounded fluctuation of order
    # (omega dt)^2 / 8 of the vibrational energy (<= 1/8 at dt = 0.5 critical), not a growth.
    assert _total_energy(sim) <= 1.15 * e0 + 1e-18


def _column_of(name):
    parts = name.split("/")
    if parts[0] == "curves" and len(parts) == 2:
        return parts[1]
    if parts[0] == "observables" and len(parts) == 3 and parts[2] == "value":
        return parts[1]
    return None


def _finite_everywhere(path):
    """Names of float datasets or attributes of the file holding NaN or infinity; the columns that are
    documented as NaN where not defined (``MAY_BE_UNDEFINED``) may hold NaN, never infinity."""
    bad = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and obj.dtype.kind == "f":
            data = obj[()]
            allowed_nan = _column_of(name) in MAY_BE_UNDEFINED
            if np.isinf(data).any() or (not allowed_nan and np.isnan(data).any()):
                bad.append(name)
        for key, value in obj.attrs.items():
            if isinstance(value, (float, np.floating)) and not math.isfinite(value):
                bad.append(f"{name}@{key}")
            if isinstance(value, (str, bytes)) and key in ("json", "spec"):
                try:          # strict JSON: NaN and Infinity are not JSON
                    json.loads(value, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
                except ValueError:
                    bad.append(f"{name}@{key}")
    with h5py.File(path, "r") as f:
        f.visititems(visit)
        visit("/", f)
    return bad


def _explicit_spec(n_spheres, speed, contact_modulus=1e9, force=None, steps=3000):
    fibre = {"centres": [[1e-4 + k * D, 1e-4, 0.505 * D] for k in range(n_spheres)],   # just above the wall
             "velocity": [0.0, 0.0, -speed]}
    if force is not None:
        fibre["constraints"] = [{"spheres": [0], "force": force}]
    return Spec.model_validate({
        "box": {"length": [4e-4, 4e-4, 4e-4]},
        "material": {"contact_modulus": contact_modulus},
        "body": {"gravity": [0.0, 0.0, 0.0]},
        "walls": [{}],
        "network": {"kind": "explicit", "fibres": [fibre]},
        "protocol": [{"kind": "run", "steps": steps}],
        "outputs": {"plots": False},
    })


@settings(max_examples=12, deadline=None, derandomize=True)
@given(n_spheres=st.integers(1, 6), speed=st.floats(0.0, 50.0), soft=st.booleans(),
       force=st.sampled_from([None, [0.0, 0.0, 1e-6], [0.0, 0.0, 1e300]]))
def test_no_nan_ever_reaches_a_results_file(tmp_path_factory, n_spheres, speed, soft, force):
    """Random single-fibre runs into the bottom wall, some far too hard for the contacts or pushed by
    an absurd force: whatever the outcome, the file is complete and holds only finite numbers."""
    spec = _explicit_spec(n_spheres, speed, contact_modulus=1e5 if soft else 1e9, force=force)
    out = tmp_path_factory.mktemp("nan") / "run.h5"
    outcome = run_spec(spec, output=str(out))
    assert outcome.summary["status"] in ("completed", "failed")
    assert _finite_everywhere(out) == []
    with h5py.File(out) as f:
        summary = json.loads(f["summary"].attrs["json"])
    assert summary["status"] == outcome.summary["status"]
    if summary["status"] == "failed":
        assert "stability guard" in summary["reason"]


def test_a_non_finite_state_is_not_written(tmp_path):
    """A force of 1e300 N overflows the velocity within a few steps: the guard stops the run, the
    summary says why, and the file leaves the state out instead of writing NaN."""
    out = tmp_path / "blown.h5"
    outcome = run_spec(_explicit_spec(3, 0.0, force=[0.0, 0.0, 1e300]), output=str(out))
    assert outcome.summary["status"] == "failed"
    assert _finite_everywhere(out) == []
    with h5py.File(out) as f:
        assert "not finite" in f["state"].attrs["omitted"]


# -- extreme but valid inputs ------------------------------------------------------------------------

@pytest.mark.parametrize("case, material, n_spheres, speed", [
    ("very stiff bonds", {"bond_modulus": 1e12}, 10, 0.1),
    ("very soft contacts", {"contact_modulus": 1e5}, 10, 0.1),
    ("high impact speed", {}, 10, 20.0),
    ("a fibre of 2 spheres", {}, 2, 1.0),
    ("a single sphere", {}, 1, 1.0),
])
def test_extreme_inputs_run_or_stop_with_a_clear_error(tmp_path, case, material, n_spheres, speed):
    doc = _explicit_spec(n_spheres, speed).model_dump()
    doc["material"].update(material)
    spec = Spec.model_validate(doc)
    out = run_spec(spec, output=str(tmp_path / "x.h5"))
    if out.summary["status"] == "failed":
        # Only the physical guard: an impact beyond what the contact stiffness allows.
        assert "overlap" in out.summary["reason"], (case, out.summary["reason"])
    else:
        assert out.summary["status"] == "completed", case
        assert np.isfinite(out.sim.particles.position).all()
    assert _finite_everywhere(tmp_path / "x.h5") == []


def test_very_soft_contacts_at_high_speed_stop_with_the_overlap_guard(tmp_path):
    out = run_spec(_explicit_spec(4, 20.0, contact_modulus=1e5), output=str(tmp_path / "soft.h5"))
    assert out.summary["status"] == "failed"
    assert "overlap" in out.summary["reason"] and "step" in out.summary["reason"]


def test_an_empty_box_is_refused_with_the_field_named():
    doc = _explicit_spec(1, 0.0).model_dump()
    doc["network"]["fibres"] = []
    with pytest.raises(ValidationError) as err:
        Spec.model_validate(doc)
    assert "network.explicit.fibres" in str(err.value) and "at least 1" in str(err.value)
    doc = _explicit_spec(1, 0.0).model_dump()
    doc["network"] = {"kind": "generated", "fibres": {"count": 0}}
    with pytest.raises(ValidationError) as err:
        Spec.model_validate(doc)
    assert "network.generated.fibres.count" in str(err.value)


def test_an_engine_scene_without_spheres_runs():
    """The engine itself accepts an empty scene (nothing to integrate): time advances, nothing else."""
    scene = engine.Scene.from_fibres([], walls=[engine.Wall()])
    sim = engine.Simulation(scene)
    assert sim.run(10) == 10
    assert sim.energies()["kinetic_translational"] == 0.0
