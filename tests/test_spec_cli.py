"""The spec and the CLI: explicit scenes with constraints are reachable from a JSON document."""
import json
import math
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
from pydantic import ValidationError

from engine.spec import Spec

ROOT = Path(__file__).resolve().parents[1]
D = 18e-6


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "engine.cli", *args], cwd=ROOT, capture_output=True, text=True)


def test_cantilever_example_runs_from_the_cli_and_matches_timoshenko(tmp_path):
    """examples/cantilever.json: 10 bonds, clamped root, 1 nN tip load. Tip deflection within 1 % of
    F L^3/(3EI) + F L/(GA) (the chain's own error at N = 10 is -0.25 %)."""
    out = tmp_path / "cantilever.h5"
    result = _cli("run", "examples/cantilever.json", "-o", str(out), "-q")
    assert result.returncode == 0, result.stderr
    with h5py.File(out) as f:
        assert json.loads(f["summary"].attrs["json"])["completed"]
        tip = f["state/particles/position"][-1, 2]
    e = 4e9
    g = e / 2.6
    r = D / 2
    length = 10 * D
    expected = 1e-9 * length**3 / (3 * e * math.pi * r**4 / 4) + 1e-9 * length / (g * math.pi * r**2)
    assert tip == pytest.approx(expected, rel=0.01)
    assert not list(tmp_path.glob(".tmp-*"))


def test_schema_and_validate():
    schema = json.loads(_cli("schema").stdout)
    assert "network" in schema["properties"]
    for example in sorted((ROOT / "examples").glob("*.json")):
        ok = _cli("validate", str(example))
        assert ok.returncode == 0 and "valid" in ok.stdout, ok.stderr


def test_a_rest_speed_the_quasi_static_drag_outruns_is_advised_not_refused(tmp_path):
    """Under the drag F = -(m / tau) v a fibre falls at g tau (linear drag; tau = damping_time 2e-5 s):
    0.196 mm/s at real gravity, where the default rest speed of 1 mm/s would call a falling mat at rest
    (tests/test_protocol.py, the falling pair). The spec stays valid; validate prints the advice with
    the numbers and the fix. Above a quarter of g tau it is given: the demo mat (g tau = 4 mm/s) read
    as at rest at 2 mm/s while bouncing (2.8 fibre contacts per fibre after unloading against 3.8 at
    1 mm/s)."""
    from conftest import TINY_MAT

    base = {**TINY_MAT, "protocol": [{"kind": "deposit"}, {"kind": "compress", "target_strain": 0.1},
                                     {"kind": "unload"}]}
    assert Spec.model_validate(base).advisories() == []                 # g tau = 4 mm/s, rest a quarter
    real = dict(base, body={"gravity": [0.0, 0.0, -9.81]})
    (advice,) = Spec.model_validate(real).advisories()
    assert "rest_speed = 0.001 m/s is above 4.91e-05 m/s" in advice and "= 0.000196 m/s" in advice
    assert "weight_tolerance" in advice
    for fix in ({"quasi_static": {"rest_speed": 4.9e-5}}, {"quasi_static": {"weight_tolerance": 0.05}}):
        assert Spec.model_validate(dict(real, numerics=fix)).advisories() == [], fix
    assert Spec.model_validate(dict(real, protocol=[{"kind": "deposit"}])).advisories() == []
    # Mass scaling x100: the rest test reads the sim's fall at g tau / sqrt(100) in real terms.
    (scaled,) = Spec.model_validate(dict(base, numerics={"mass_scaling": 100.0})).advisories()
    assert "above 0.0001 m/s" in scaled
    path = tmp_path / "real.json"
    path.write_text(json.dumps(real))
    shown = _cli("validate", str(path))
    assert shown.returncode == 0 and "valid" in shown.stdout
    assert f"advice: {advice}" in shown.stdout


def test_the_demo_example_is_the_demo_spec():
    from engine.demo import DEMO_SPEC
    assert Spec.model_validate_json((ROOT / "examples" / "demo.json").read_text()) == Spec.model_validate(DEMO_SPEC)


def test_bad_specs_name_the_field_and_the_limit(tmp_path):
    spec = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    spec["material"]["diameter"] = -1e-6
    spec["network"]["fibres"][0]["constraints"][0]["spheres"] = [99]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(spec))
    result = _cli("validate", str(bad))
    assert result.returncode == 2
    assert "material.diameter" in result.stderr and "greater than 0" in result.stderr
    assert "out of range" in result.stderr and "11 spheres" in result.stderr


def test_a_dt_above_the_stable_limit_is_refused_by_the_cli(tmp_path):
    spec = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    spec["numerics"] = {"dt": 1e-7}
    path = tmp_path / "fast.json"
    path.write_text(json.dumps(spec))
    result = _cli("run", str(path))
    assert result.returncode == 2
    assert "numerics.dt" in result.stderr and "stable limit" in result.stderr


def test_too_many_spheres_is_refused():
    spec = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    spec["numerics"] = {"max_spheres": 5}
    with pytest.raises(ValidationError, match="max_spheres = 5"):
        Spec.model_validate(spec)


def test_a_preset_fills_what_the_spec_leaves_unset_and_is_recorded(tmp_path):
    from engine.presets import PRESETS
    from engine.runner import run_spec

    doc = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    doc["protocol"] = [{"kind": "run", "steps": 50}]
    fast = PRESETS["fast"]["numerics"]
    doc["numerics"] = {"preset": "fast"}
    assert Spec.model_validate(doc).numerics.safety_factor == fast["safety_factor"] != 0.5   # filled in
    doc["numerics"] = {"preset": "fast", "safety_factor": 0.3}
    spec = Spec.model_validate(doc)
    assert spec.numerics.mass_scaling == fast["mass_scaling"]
    assert spec.numerics.safety_factor == 0.3            # what the spec sets wins
    # Idempotent: the spec after defaults validates to itself.
    assert Spec.model_validate_json(spec.model_dump_json()) == spec
    out = tmp_path / "preset.h5"
    run_spec(spec, output=str(out))
    with h5py.File(out) as f:
        recorded = json.loads(f["parameters"].attrs["spec"])
        summary = json.loads(f["summary"].attrs["json"])
    assert recorded["numerics"]["preset"] == "fast"
    assert recorded["numerics"]["mass_scaling"] == fast["mass_scaling"]
    assert summary["numerics_preset"] == "fast" and summary["numerics_preset_measured"]


def test_a_preset_sets_the_move_fields_of_stages_that_do_not_give_them():
    from engine.presets import PRESETS, stage_fields

    doc = json.loads((ROOT / "examples" / "thesis_compression.json").read_text())
    doc["numerics"] = {"preset": "balanced"}
    doc["protocol"] = [{"kind": "deposit"}, {"kind": "compress", "target_svf": 0.2},
                       {"kind": "unload", "wall_speed": 0.1, "speed_up_to_inertial_number": None}]
    spec = Spec.model_validate(doc)
    moves = stage_fields(PRESETS["balanced"], "compress")
    assert spec.protocol[1].wall_speed == moves["wall_speed"]
    assert spec.protocol[1].speed_up_to_inertial_number == moves["speed_up_to_inertial_number"] > 0
    assert spec.protocol[2].wall_speed == 0.1 and spec.protocol[2].speed_up_to_inertial_number is None
    # A stage-only entry reaches that stage only: balanced relaxes the compression more strictly.
    assert spec.protocol[1].ke_ratio == PRESETS["balanced"]["compress"]["ke_ratio"] < spec.numerics.quasi_static.ke_ratio
    assert spec.protocol[2].ke_ratio is None
    # A global ke_ratio the spec gives itself wins over the preset's stage one.
    strict = dict(doc, numerics={"preset": "balanced", "quasi_static": {"ke_ratio": 0.01}})
    assert Spec.model_validate(strict).protocol[1].ke_ratio is None
    doc["protocol"][2] = {"kind": "unload"}
    unload = Spec.model_validate(doc).protocol[2]
    assert unload.wall_speed == moves["wall_speed"]          # from the preset's moves, both stages
    assert unload.speed_up_to_inertial_number == PRESETS["balanced"]["unload"]["speed_up_to_inertial_number"] \
        != moves["speed_up_to_inertial_number"]


def test_a_speed_cap_below_the_wall_speed_is_refused_naming_both_fields():
    doc = json.loads((ROOT / "examples" / "thesis_compression.json").read_text())
    doc["protocol"] = [{"kind": "deposit"},
                       {"kind": "compress", "target_svf": 0.2, "wall_speed": 0.25,
                        "speed_up_to_inertial_number": 0.01, "max_wall_speed": 0.1}]
    with pytest.raises(ValidationError) as err:
        Spec.model_validate(doc)
    text = str(err.value)
    assert "protocol.1.compress" in text and "max_wall_speed (0.1 m/s)" in text and "wall_speed (0.25" in text


def test_an_unknown_preset_is_refused_with_the_names_allowed():
    doc = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    doc["numerics"] = {"preset": "quick"}
    with pytest.raises(ValidationError) as err:
        Spec.model_validate(doc)
    text = str(err.value)
    assert "numerics.preset" in text and "'accurate', 'balanced' or 'fast'" in text


def test_the_cli_prints_what_a_run_does_before_its_bar_and_shows_it_on_the_bar_after(capsys):
    """`fibredem run` and `fibredem demo`: the set-up messages come on lines of their own before the
    progress bar starts (a first run compiles its kernels for a minute there), a later one (writing the
    result) on the bar itself; with -q nothing."""
    from engine.cli import _ProgressBar
    spec = Spec.model_validate_json((ROOT / "examples" / "demo.json").read_text())
    bar = _ProgressBar(spec)
    bar.activity("building the network: placing 60 fibres")
    assert capsys.readouterr().err == "  building the network: placing 60 fibres\n"
    bar(2, 1.0, "unloading")
    bar.activity("writing the result file demo.h5")
    assert bar.bar.n == 1000 and bar.bar.desc == "writing the result file demo.h5"
    bar.close()
    quiet = _ProgressBar(spec, enabled=False)
    quiet.activity("building the network: placing 60 fibres")
    assert "building" not in capsys.readouterr().err
