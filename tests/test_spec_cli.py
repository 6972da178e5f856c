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
