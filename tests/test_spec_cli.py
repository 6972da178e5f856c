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
    # --adaptive-threads (engine.thread_count) changes the time, never the numbers.
    adaptive = tmp_path / "adaptive.h5"
    again = _cli("run", "examples/cantilever.json", "-o", str(adaptive), "-q", "--adaptive-threads")
    assert again.returncode == 0, again.stderr
    with h5py.File(adaptive) as f:
        assert f["state/particles/position"][-1, 2] == tip
        summary = json.loads(f["summary"].attrs["json"])
    # fibredem show says which thread count each run stepped on.
    threads = _threads_line(_cli("show", str(out)).stdout)
    assert threads == str(json.loads(_cli("show", "--json", str(out)).stdout)["summary"]["numba_threads"])
    path = " > ".join(str(n) for n in [summary["numba_threads"]] + [to for _, to in summary["thread_switches"]])
    expected = path if summary["thread_switches"] else f"{summary['numba_threads']} throughout"
    assert _threads_line(_cli("show", str(adaptive)).stdout) == \
        f"up to {summary['numba_threads']}, chosen as it went: {expected}"


def _threads_line(shown):
    [line] = [line for line in shown.splitlines() if line.strip().startswith("threads:")]
    return line.split(":", 1)[1].strip()


def test_schema_and_validate():
    schema = json.loads(_cli("schema").stdout)
    assert "network" in schema["properties"]
    for example in sorted((ROOT / "examples").glob("*.json")):
        ok = _cli("validate", str(example))
        assert ok.returncode == 0 and "valid" in ok.stdout, ok.stderr
        if example.name == "demo.json":
            assert "valid (720 spheres, 3 stages)" in ok.stdout
        if example.name == "thesis_compression.json":      # a lognormal's draws (mean of 100 seeds: 25,027)
            assert "valid (about 24978 spheres, the expected count of the drawn lengths; 5 stages)" in ok.stdout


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


def test_explicit_spheres_that_start_overlapping_are_advised_not_refused(tmp_path):
    """An explicit sphere that starts overlapping another it is not bonded to (across a periodic side
    too), or a wall, by more than numerics.max_overlap_ratio x radius is named in an advice, with the
    overlap: a run may survive it (a fibre crossing the cantilever's at 0.5 x radius ran on) or stop on
    the guard at once (at 1 x radius, at step 13). Bonded neighbours, closer than 2 radii along a fibre
    of spacing 0.9 D, are not overlaps."""
    D = 18e-6
    base = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    base["network"]["fibres"][0]["constraints"] = []
    assert Spec.model_validate(base).advisories() == []

    def crossing(ratio):       # a fibre along y over sphere 5 of the cantilever, overlapping by ratio x R
        doc = json.loads(json.dumps(base))
        z = D * (1 - ratio / 2)
        doc["network"]["fibres"].append({"centres": [[5 * D, (k - 2) * D, z] for k in range(5)]})
        return Spec.model_validate(doc)

    (advice,) = crossing(0.5).advisories()
    assert advice.startswith("network.fibres.0.centres.5 and network.fibres.1.centres.2 start overlapping by "
                             "0.5 x radius, above numerics.max_overlap_ratio = 0.1:"), advice
    assert crossing(0.05).advisories() == []
    close = json.loads(json.dumps(base))
    close["network"]["fibres"][0]["centres"] = [[0.9 * D * k, 0.0, 0.0] for k in range(11)]
    assert Spec.model_validate(close).advisories() == []

    wrapped = {"box": {"length": [1e-3, 1e-3, 1e-3], "periodic": [True, True, False]}, "body": {"gravity": [0, 0, 0]},
               "network": {"kind": "explicit", "fibres": [
                   {"centres": [[0.2 * D, 5e-4, 5e-4], [0.2 * D, 5e-4 + D, 5e-4]]},
                   {"centres": [[1e-3 - 0.6 * D, 5e-4, 5e-4], [1e-3 - 0.6 * D, 5e-4 + D, 5e-4]]}]},
               "protocol": [{"kind": "run", "steps": 1}]}
    (advice,) = Spec.model_validate(wrapped).advisories()
    assert advice.startswith("network.fibres.0.centres.0 and network.fibres.1.centres.0 start overlapping by "
                             "0.4 x radius") and ", and 1 more pair:" in advice, advice

    on_wall = json.loads(json.dumps(base))
    on_wall["walls"] = [{"origin": [0.0, 0.0, -0.5 * 9e-6], "normal": [0.0, 0.0, 1.0]}]
    (advice,) = Spec.model_validate(on_wall).advisories()
    assert advice.startswith("network.fibres.0.centres.") and "starts overlapping walls.0 by 0.5 x radius" in advice
    assert "and 10 more spheres" in advice
    path = tmp_path / "on_wall.json"
    path.write_text(json.dumps(on_wall))
    shown = _cli("validate", str(path))
    assert shown.returncode == 0 and f"advice: {advice}" in shown.stdout


def test_a_dt_above_the_stable_limit_is_refused_by_the_cli(tmp_path):
    spec = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    spec["numerics"] = {"dt": 1e-7}
    path = tmp_path / "fast.json"
    path.write_text(json.dumps(spec))
    result = _cli("run", str(path))
    assert result.returncode == 2
    assert "numerics.dt" in result.stderr and "stable limit" in result.stderr


def test_a_stage_time_longer_than_a_stage_may_step_is_refused(tmp_path):
    """A run or hold stage given as steps may take MAX_STAGE_STEPS (1e10); given as a time it had no
    cap, so a slip of units (1e6 s for 1e-6 s) ran ~1e14 steps. Now it is refused at its field: by
    the spec where dt is given, by the run before it compiles anything where dt is automatic."""
    from engine.spec import MAX_STAGE_STEPS, field_errors

    document = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    document["protocol"] = [{"kind": "run", "steps": 10}, {"kind": "run", "time": 1e6}]
    document["numerics"] = {"dt": 1e-9}
    with pytest.raises(ValidationError) as err:
        Spec.model_validate(document)
    (placed,) = field_errors(err.value.errors(include_url=False), document)
    assert placed["loc"] == ["protocol", 1, "time"] and placed["input"] == 1e6
    assert "1e+15 steps of dt = 1e-09 s" in placed["msg"] and "at most 10 s" in placed["msg"]
    document["protocol"][1]["time"] = MAX_STAGE_STEPS * 1e-9       # at the cap exactly: taken
    Spec.model_validate(document)

    document["numerics"] = {"dt": "auto"}
    document["protocol"][1]["time"] = 1e6
    path = tmp_path / "long.json"
    path.write_text(json.dumps(document))
    result = _cli("run", str(path), "-o", str(tmp_path / "long.h5"))
    assert result.returncode == 2, result.stderr
    assert "protocol.1.time: 1e+06 s is" in result.stderr and "above the 1e+10 steps" in result.stderr
    assert not (tmp_path / "long.h5").exists()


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
    assert "protocol.1.compress" in text and "max_wall_speed: 0.1 m/s is below wall_speed = 0.25 m/s" in text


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


def test_the_run_bar_s_time_left_is_this_run_s_pace_over_what_is_left(capsys):
    """`fibredem run`'s bar shows engine.progress.RemainingTime, the estimator a service job's ETA is
    (and benchmarks/eta.py measures): "?" before 1 % is made since the first report, then the time
    since that report over the progress made, times what is left. Here the demo's three stages in
    equal shares: the first report at a third (stage 2 begun, as a resumed run's), then half way 60 s
    later: 1/6 made in 60 s, 1/2 left, 180 s (03:00); at the end 00:00. Not tqdm's smoothed rate."""
    from engine.cli import _ProgressBar
    spec = Spec.model_validate_json((ROOT / "examples" / "demo.json").read_text())
    now = [1000.0]
    bar = _ProgressBar(spec, clock=lambda: now[0])

    def line():
        return capsys.readouterr().err.split("\r")[-1].rstrip()

    bar(1, 0.0, "compressing")
    assert bar.bar.n == 333 and line().endswith("<?")
    now[0] += 60.0
    bar(1, 0.5, "compressing")
    assert bar.bar.n == 500 and line().endswith("<03:00")
    now[0] += 60.0
    bar(2, 1.0, "unloading")
    assert bar.bar.n == 1000 and line().endswith("<00:00")
    bar.close()


def _is_number(value):
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _leaves(node, path=(), kept=_is_number):
    """(path, value) of every number (or other value ``kept`` keeps) in a JSON document."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, path + (k,), kept)
    elif isinstance(node, list):
        for k, v in enumerate(node):
            yield from _leaves(v, path + (k,), kept)
    elif kept(node):
        yield path, node


def _with(document, path, value):
    changed = json.loads(json.dumps(document))
    node = changed
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return changed


def test_no_number_of_a_spec_may_be_nan_or_infinite():
    """Every number of every example, of the warm-up's specs (every stage kind, walls, constraints) and of
    the three length distributions, set in turn to NaN, +inf and -inf, is refused at its own path. JSON
    as Python and pydantic read it takes NaN and Infinity; before this check a NaN gravity was accepted
    (a run that blows up later) and an infinite target pressure ran its compression to the increment cap."""
    from engine.spec import field_errors
    from engine.warmup import MAT_SPEC, feature_spec

    documents = [json.loads(p.read_text()) for p in sorted((ROOT / "examples").glob("*.json"))]
    documents += [MAT_SPEC, feature_spec("damped", True, "rough", True)]
    for length in ({"kind": "normal", "mean": 60e-6, "std": 10e-6, "max": 0.12e-3},
                   {"kind": "lognormal", "mean": 60e-6, "std": 10e-6, "max": 0.12e-3},
                   {"kind": "table", "lengths": [54e-6, 72e-6], "weights": [1.0, 2.0], "max": 0.12e-3}):
        documents.append(_with(MAT_SPEC, ("network", "fibres", "length"), length))
    tried = 0
    for document in documents:
        full = Spec.model_validate(document).model_dump(mode="json")     # every field, defaults included
        for path, value in _leaves(full):
            # an integer field (strict: a float is no integer) refuses it as no integer
            refusal = "int_type" if type(value) is int else "finite_number"
            for bad in (math.nan, math.inf, -math.inf):
                changed = _with(full, path, bad)
                with pytest.raises(ValidationError) as err:
                    Spec.model_validate_json(json.dumps(changed))   # NaN / Infinity tokens in the text
                placed = field_errors(err.value.errors(include_url=False), changed)
                assert [(e["loc"], e["type"], e["input"]) for e in placed] == [(list(path), refusal,
                                                                                str(bad))], (path, bad, placed)
                tried += 1
    assert tried > 2000



def test_a_number_is_a_json_number_and_a_switch_true_or_false():
    """Each number of each example, written as text, and each integer written as true, is refused at its
    own path, saying what to write; each switch written as 1 or "true" is refused too. Before, pydantic's
    lax mode read "60" as 60, true as a count of 1 fibre and "no" as false, none of which the schema
    allows. A whole number written with a point (Python's json writes 1e6 so) or a numpy integer is
    still an integer, and gives the same spec."""
    import numpy as np

    from engine.spec import field_errors

    documents = [json.loads(p.read_text()) for p in sorted((ROOT / "examples").glob("*.json"))]
    tried = 0
    for document in documents:
        full = Spec.model_validate(document).model_dump(mode="json")
        numbers, switches = list(_leaves(full)), list(_leaves(full, kept=lambda v: isinstance(v, bool)))
        assert switches, "each spec has switches (box.periodic)"
        bad = [(path, json.dumps(value), f'write {json.dumps(value)}, not "{json.dumps(value)}"')
               for path, value in numbers]
        bad += [(path, True, ", not true") for path, value in numbers if type(value) is int]
        bad += [(path, wrong, "true or false" if wrong == 1 else f'write {json.dumps(value)}, not "{value}"')
                for path, value in switches for wrong in (1, str(value))]
        for path, wrong, says in bad:
            changed = _with(full, path, wrong)
            with pytest.raises(ValidationError) as err:
                Spec.model_validate_json(json.dumps(changed))
            placed = field_errors(err.value.errors(include_url=False), changed)
            assert [e["loc"] for e in placed] == [list(path)] and says in placed[0]["msg"], (path, wrong, placed)
            tried += 1
        for path, value in numbers:
            if type(value) is int:
                for whole in (float(value), np.int64(value)):
                    same = Spec.model_validate(_with(full, path, whole)).model_dump(mode="json")
                    assert same == full and type(_at(same, path)) is int, (path, whole)
                    tried += 1
    assert tried > 900, tried


def _at(document, path):
    for key in path:
        document = document[key]
    return document

#: (change to the demo spec, where the error is placed, what its message says)
_CROSS_FIELD = [
    ({"network.fibres.length.value": 5e-6}, "network.fibres.length.value", "shorter than 2 spheres"),
    ({"box.length": [1e-4, 1e-4, 1e-3]}, "network.fibres.length.value", "0.9 x the box's smaller side"),
    ({"network.fibres.length": {"kind": "normal", "mean": 2e-4, "std": 2e-5}}, "network.fibres.length.max",
     "the longest a draw can give"),
    ({"network.fibres.length": {"kind": "lognormal", "mean": 2e-4, "std": 2e-5, "min": 1e-4, "max": 5e-5}},
     "network.fibres.length.min", "above max = 5e-05 m"),
    ({"box.periodic": [True, True, True]}, "box.periodic", "z must not be periodic"),
    ({"box.periodic": [True, False, False]}, "box.periodic", "periodic in x and y"),
    ({"walls": [{}]}, "walls", "the walls given have a bottom and no top wall"),
    ({"walls": [{}, {"origin": [0.0, 0.0, 1e-3], "normal": [0.1, 0.0, -1.0]}]}, "walls.1.normal",
     "a component along x"),
    ({"walls": [{"normal": [0.0, 0.0, 0.0]}]}, "walls.0.normal", "must not be the zero vector"),
    ({"body.gravity": [0.0, 0.0, 200.0]}, "body.gravity", "protocol.0 (deposit)"),
    ({"body.gravity": [0.0, 0.0, 0.0]}, "body.gravity", "z component must be negative"),
    ({"box.length": [3e-4, 3e-4, -1e-3]}, "box.length.2", "must be > 0 m"),
    # 1e7 diameters (engine.spec.MAX_BOX_DIAMETERS): a 1e300 m box was taken and its fibres "could not
    # be placed", their spheres rounded onto one point.
    ({"box.length": [1e300, 3e-4, 1e-3]}, "box.length.0", "above 1e+07 sphere diameters (180 m at "
                                                          "material.diameter = 1.8e-05 m)"),
    ({"box.length": [3e-4, 181.0, 1e-3]}, "box.length.1", "above 1e+07 sphere diameters"),
    ({"numerics": {"max_spheres": 100}}, "network", "720 spheres, above numerics.max_spheres = 100"),
    ({"numerics": {"skin": 1.0}}, "numerics.skin", "above 2 x material.diameter = 3.6e-05 m"),
    ({"protocol": [{"kind": "deposit"}, {"kind": "compress", "target_svf": 0.7}]}, "protocol.1.target_svf",
     "above max_svf = 0.6"),
    ({"protocol": [{"kind": "deposit"}, {"kind": "compress", "target_pressure": 5e3,
                                         "wall_speed": 0.05, "speed_up_to_inertial_number": 1e-3,
                                         "max_wall_speed": 0.01}]},
     "protocol.1.max_wall_speed", "below wall_speed = 0.05 m/s"),
    ({"network.fibres.length": {"kind": "table", "lengths": [54e-6, 72e-6], "weights": [1.0]}},
     "network.fibres.length.weights", "1 entries for the 2 lengths"),
    ({"network.fibres.length": {"kind": "table", "lengths": [54e-6, 72e-6], "weights": [0.0, 0.0]}},
     "network.fibres.length.weights", "must not all be zero"),
]


@pytest.mark.parametrize("dt", [0.0, -1e-9])
def test_a_time_step_must_be_positive(dt):
    """dt = 0 and a negative dt were taken (neither is above the stable limit, the one check a given dt
    had): a run that never advances, or runs backwards. Either member of the field's union refuses it."""
    from engine.spec import field_errors

    document = {**json.loads((ROOT / "examples" / "demo.json").read_text()), "numerics": {"dt": dt}}
    with pytest.raises(ValidationError) as err:
        Spec.model_validate(document)
    (placed,) = field_errors(err.value.errors(include_url=False), document)
    assert placed["loc"] == ["numerics", "dt"] and placed["input"] == dt
    assert placed["msg"] == "Input should be greater than 0; or input should be 'auto'"


@pytest.mark.parametrize("change, where, words", _CROSS_FIELD)
def test_a_check_across_fields_is_placed_at_the_field_to_change(change, where, words):
    """A check that reads several fields (a model validator, whose error pydantic places at the model)
    names the field to change, is placed there, and echoes that field's value, not the whole spec."""
    from engine.spec import field_errors

    document = json.loads((ROOT / "examples" / "demo.json").read_text())
    for path, value in change.items():
        document = _with(document, tuple(path.split(".")), value)
    with pytest.raises(ValidationError) as err:
        Spec.model_validate(document)
    (placed,) = field_errors(err.value.errors(include_url=False), document)
    assert ".".join(map(str, placed["loc"])) == where and words in placed["msg"], placed
    assert not placed["msg"].startswith(("Value error", where))
    node = document
    for key in placed["loc"]:
        node = node[key] if isinstance(node, list) or key in node else None
        if node is None:
            break
    assert placed["input"] == node


def test_the_walls_and_gravity_checks_leave_sound_scenes_alone():
    """What the checks above refuse, and no more: a table of lengths below the box (a table used to be
    checked against max, 10 mm by default, and refused in any box under 11 mm), an explicit fibre with
    no walls and no stage that needs them, walls across the one axis that is not periodic, a horizontal
    gravity component beside the downward one, a deposit under gravity alone."""
    document = json.loads((ROOT / "examples" / "demo.json").read_text())
    Spec.model_validate(_with(document, ("network", "fibres", "length"),
                              {"kind": "table", "lengths": [1e-4, 2e-4], "weights": [1.0, 1.0]}))
    Spec.model_validate(_with(document, ("body", "gravity"), [5.0, 0.0, -200.0]))
    Spec.model_validate(_with(document, ("box", "length"), [180.0, 180.0, 1e-3]))      # at the limit
    cantilever = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    assert cantilever.get("walls") in (None, []) and {s["kind"] for s in cantilever["protocol"]} <= {"run", "relax"}
    Spec.model_validate(cantilever)
    Spec.model_validate(_with(cantilever, ("walls",), [{"origin": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0]}]))


def test_the_cli_names_the_field_of_a_check_across_fields_and_echoes_only_it(tmp_path):
    spec = json.loads((ROOT / "examples" / "demo.json").read_text())
    spec["network"]["fibres"]["length"]["value"] = 5e-6
    spec["body"]["gravity"] = [0.0, 0.0, float("nan")]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(spec))          # NaN as the token Python writes
    result = _cli("validate", str(bad))
    assert result.returncode == 2
    lines = result.stderr.splitlines()
    assert "body.gravity.2: Input should be a finite number (got 'nan')" in lines, lines
    assert "'box'" not in result.stderr and "Value error" not in result.stderr


def test_an_unknown_or_missing_kind_is_refused_at_the_kind_naming_the_kinds(tmp_path):
    """pydantic places a discriminated union's unknown or missing kind at the union ("network",
    "protocol.0"), saying "Unable to extract tag using discriminator 'kind'" for a missing one
    (2026-12-25). The user wrote, or left out, the kind: the error is at it and names the kinds."""
    from engine.spec import field_errors
    demo = json.loads((ROOT / "examples" / "demo.json").read_text())
    cases = (
        (["network", "kind"], "weave", "Input should be one of 'explicit', 'generated', 'result'"),
        (["network", "kind"], None, "Field required: one of 'explicit', 'generated', 'result'"),
        (["protocol", 1, "kind"], "squash",
         "Input should be one of 'deposit', 'relax', 'compress', 'unload', 'hold', 'run'"),
        (["protocol", 1, "kind"], None,
         "Field required: one of 'deposit', 'relax', 'compress', 'unload', 'hold', 'run'"),
        (["network", "fibres", "length", "kind"], "weibull",
         "Input should be one of 'fixed', 'normal', 'lognormal', 'table'"),
        (["network", "fibres", "orientation", "kind"], None, "Field required: one of 'planar', 'isotropic'"),
    )
    for path, kind, words in cases:
        spec = json.loads(json.dumps(demo))
        node = spec
        for key in path[:-1]:
            node = node[key]
        if kind is None:
            node.pop("kind")
        else:
            node["kind"] = kind
        with pytest.raises(ValidationError) as raised:
            Spec.model_validate(spec)
        (error,) = field_errors(raised.value.errors(include_url=False), spec)
        assert (error["loc"], error["msg"], error["input"]) == (path, words, kind), error
    bad = tmp_path / "bad.json"
    demo["protocol"][1]["kind"] = "squash"
    bad.write_text(json.dumps(demo))
    result = _cli("validate", str(bad))
    assert result.returncode == 2
    assert ("protocol.1.kind: Input should be one of 'deposit', 'relax', 'compress', 'unload', 'hold', "
            "'run' (got 'squash')") in result.stderr.splitlines(), result.stderr


def test_a_misspelt_field_is_refused_naming_the_field_it_is_closest_to(tmp_path):
    """An unknown field said only "Extra inputs are not permitted" (2026-12-25), and a user who typed
    target_presure had to read the schema to find the spelling. The field of that model with the
    closest name is named (difflib ratio >= 0.6); a name like none of them gets no guess."""
    from engine.spec import field_errors
    demo = json.loads((ROOT / "examples" / "demo.json").read_text())
    cases = (
        (["protocol", 1, "target_presure"], "target_pressure"),
        (["network", "fibres", "lenght"], "length"),
        (["network", "fibres", "length", "valu"], "value"),
        (["numerix"], "numerics"),
        (["zzz"], None),
    )
    for path, meant in cases:
        spec = json.loads(json.dumps(demo))
        node = spec
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = 1.0
        with pytest.raises(ValidationError) as raised:
            Spec.model_validate(spec)
        (error,) = field_errors(raised.value.errors(include_url=False), spec)
        words = "Extra inputs are not permitted" + (f"; did you mean {meant!r}?" if meant else "")
        assert (error["loc"], error["msg"]) == (path, words), error
    bad = tmp_path / "bad.json"
    demo["material"] = {"fricton": 0.5}
    bad.write_text(json.dumps(demo))
    result = _cli("validate", str(bad))
    assert result.returncode == 2
    assert "material.fricton: Extra inputs are not permitted; did you mean 'friction'? (got 0.5)" in \
        result.stderr.splitlines(), result.stderr


def test_an_explicit_sphere_behind_a_wall_is_refused_at_its_centre():
    """A sphere that starts on the far side of a wall's plane met the wall's whole modulus at once: the
    run stopped at step 0 on the stability guard, whose words blame the time step. It is refused at the
    sphere's own centre now, the first one found; a sphere touching the wall from its side is not."""
    from engine.spec import field_errors

    document = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    document["walls"] = [{"origin": [0.0, 0.0, -9e-6], "normal": [0.0, 0.0, 1.0]},       # touches every sphere
                         {"origin": [0.0, 0.0, 9e-4], "normal": [0.0, 0.0, -2.0]}]       # a normal of any length
    Spec.model_validate(document)
    document["network"]["fibres"].append({"centres": [[0.0, 1e-4, 0.0], [18e-6, 1e-4, -3e-5], [36e-6, 1e-4, -4e-5]]})
    with pytest.raises(ValidationError) as err:
        Spec.model_validate(document)
    (placed,) = field_errors(err.value.errors(include_url=False), document)
    assert placed["loc"] == ["network", "fibres", 1, "centres", 1] and placed["input"] == [18e-6, 1e-4, -3e-5]
    assert placed["msg"].startswith("the centre is behind walls.0, 2.1e-05 m on the far side of its plane")
    document["network"]["fibres"][1]["centres"] = [[0.0, 1e-4, 9.1e-4], [18e-6, 1e-4, 9.1e-4]]
    with pytest.raises(ValidationError) as err:
        Spec.model_validate(document)
    (placed,) = field_errors(err.value.errors(include_url=False), document)
    assert placed["loc"] == ["network", "fibres", 1, "centres", 0] and "behind walls.1, 1e-05 m" in placed["msg"]


def test_a_path_that_is_not_a_result_or_a_spec_is_named_not_a_traceback(tmp_path, capsys):
    """show, plot, validate and run given a missing file, a folder, a file that is not HDF5, another
    program's HDF5, or a checkpoint answer in one line what the path is instead (h5py's own errors
    name its library call), with exit status 2; a result network whose file is missing too."""
    from engine.cli import main

    (tmp_path / "notes.h5").write_text("not HDF5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["data"] = [1.0, 2.0]
    with h5py.File(tmp_path / "run.ckpt.h5", "w") as f:
        f.attrs["spec"] = "{}"
        f.attrs["stage_index"] = 1
    cases = [(["show", str(tmp_path / "missing.h5")], "missing.h5: no such file"),
             (["plot", str(tmp_path)], "a folder, not a result file"),
             (["show", str(tmp_path / "notes.h5")], "notes.h5: not an HDF5 file"),
             (["show", "--json", str(tmp_path / "other.h5")], "an HDF5 file but not a fibredem result"),
             (["plot", str(tmp_path / "run.ckpt.h5")], "a checkpoint, not a result file (run its spec again "
                                                       f"with --checkpoint {tmp_path / 'run.ckpt.h5'} to resume it)"),
             (["validate", str(tmp_path / "missing.json")], "missing.json: no such file"),
             (["run", str(tmp_path / "missing.json")], "missing.json: no such file")]
    spec = {"network": {"kind": "result", "path": str(tmp_path / "gone.h5")}, "protocol": [{"kind": "relax"}]}
    (tmp_path / "from_gone.json").write_text(json.dumps(spec))
    cases.append((["run", "-q", str(tmp_path / "from_gone.json")], f"{tmp_path / 'gone.h5'}: no such file"))
    for argv, words in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err, (argv, err)


def test_a_reader_that_goes_away_ends_the_command_without_a_traceback():
    """``fibredem schema | head``: the reader closes the pipe before the command writes, so every write
    meets a broken pipe. Both doors (``fibredem``, service.cli; ``python -m engine.cli``) stop with
    status 1 and nothing on standard error, as a shell tool does, instead of two tracebacks."""
    for module in ("engine.cli", "service.cli"):
        child = subprocess.Popen([sys.executable, "-m", module, "schema"], cwd=ROOT, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE)
        child.stdout.close()                     # before the interpreter has even imported the engine
        err = child.stderr.read().decode()
        assert child.wait(timeout=120) == 1, (module, err)
        assert err == "", (module, err)


def test_a_broken_pipe_that_is_not_standard_output_s_is_still_an_error(monkeypatch):
    """The quiet exit above is for standard output's reader only: a socket's broken pipe (a server
    gone mid-request) inside a command still raises, so it is not read as a reader closing ``head``."""
    import engine.cli

    def lost_socket(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(engine.cli, "_show", lost_socket)
    with pytest.raises(BrokenPipeError):
        engine.cli.main(["show", "any.h5"])


def test_a_run_whose_files_the_disk_refuses_says_so_keeps_its_checkpoint_and_resumes_to_write_them(tmp_path):
    """A file-size limit (RLIMIT_FSIZE, which fails a write as a full disk does, EFBIG for ENOSPC)
    between the cantilever's checkpoint (about 42 kB) and its result file (about 120 kB). HDF5 that
    failed to write as it closed the result file crashed the process (a segfault, exit -11, with its
    temporary left beside the result; h5py issues 914 and 2160), where a full disk after a 4-minute
    run did the same (2026-12-25). Now: exit 4 and one line naming the file and the reason, nothing
    under the result's name and no temporary, and the checkpoint that holds the completed run; the
    same command without the limit resumes from it and writes the result with the steps of a run
    that never stopped. Under a limit below the checkpoint too, the refused save is said as the run
    goes on, and the end says that nothing was saved."""
    import resource

    def limited_to(size_bytes):
        return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (size_bytes, size_bytes))

    out, checkpoint = tmp_path / "cantilever.h5", tmp_path / "cantilever.ckpt.h5"
    command = [sys.executable, "-m", "engine.cli", "run", "examples/cantilever.json", "-o", str(out),
               "--checkpoint", str(checkpoint)]
    refused = subprocess.run(command + ["-q"], cwd=ROOT, capture_output=True, text=True,
                             preexec_fn=limited_to(100_000))
    assert refused.returncode == 4, refused.stderr
    assert f"-o: cannot write {out}: File too large" in refused.stderr
    assert "holds the run up to its last save" in refused.stderr and "Traceback" not in refused.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == [checkpoint.name]
    resumed = subprocess.run(command + ["-q", "--json"], cwd=ROOT, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from the checkpoint" in resumed.stderr
    assert json.loads(resumed.stdout)["summary"]["steps"] == 60_000     # its one stage: run, 60,000 steps
    with h5py.File(out) as f:
        assert json.loads(f["summary"].attrs["json"])["completed"]
    assert not checkpoint.exists()
    plots = sorted(tmp_path.glob("*.png"))
    for plot in plots:
        plot.unlink()
    redrawn = subprocess.run([sys.executable, "-m", "engine.cli", "plot", str(out)], cwd=ROOT, capture_output=True,
                             text=True, preexec_fn=limited_to(10_000))
    assert redrawn.returncode == 4 and redrawn.stderr.startswith(f"cannot write {plots[0].parent}"), redrawn.stderr
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob(".tmp-*"))

    for written in tmp_path.iterdir():
        written.unlink()
    nothing = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, preexec_fn=limited_to(20_000))
    assert nothing.returncode == 4, nothing.stderr
    assert f"cannot write {checkpoint}: File too large: the run goes on; the next save tries again" in nothing.stderr
    assert f"the checkpoint {checkpoint} could not be saved either: nothing of the run was saved" in nothing.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_plot_the_disk_refuses_leaves_the_run_and_its_result_file_as_they_are(tmp_path, monkeypatch):
    """The disk fills after the result file is written, as the plots are drawn (matplotlib's savefig
    raises ENOSPC). The refusal raised out of the run, which a worker then marked failed although its
    result file was whole (2026-12-25). Now the run is completed with its result file, the refusal is
    said, no plot or temporary is left, and every figure is closed."""
    import errno

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.figure
    import matplotlib.pyplot as plt

    from engine.runner import run_spec

    def full_disk(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", full_disk)
    said = []
    out = tmp_path / "cantilever.h5"
    spec = Spec.model_validate(json.loads((ROOT / "examples" / "cantilever.json").read_text()))
    outcome = run_spec(spec, output=str(out), plots=True, activity=said.append)
    assert outcome.summary["status"] == "completed" and "plots" not in outcome.paths
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cantilever.h5", "cantilever.xdmf"]
    with h5py.File(out) as f:
        assert json.loads(f["summary"].attrs["json"])["completed"]
    assert (f"cannot write {tmp_path}/cantilever_pressure.png: No space left on device: the result file is "
            "written; `fibredem plot cantilever.h5` draws the plots from it") in said, said
    assert plt.get_fignums() == []


def test_a_given_dt_far_below_the_stable_step_is_said_before_the_run_and_kept_in_its_summary(tmp_path):
    """The cantilever's stable step is 4.0e-9 s (its bonds' chain modes). A given dt of 1e-12 s is
    0.00025 of it: accepted as before, and now said as the run starts and kept in the summary's
    advisories (engine.runner.time_step_advice), with the factor of steps against dt = auto (0.5 x
    stable: 2.0e-9 / 1e-12 = 2,000). The same example's dt = auto and a given dt of 0.3 x stable
    have no such advice."""
    from engine.runner import SMALL_DT_FRACTION, run_spec

    document = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    document["protocol"][0]["steps"] = 2_000
    said = {}
    for name, dt in (("auto", "auto"), ("0.3 x stable", 0.3 * 3.9968e-9), ("1e-12", 1e-12)):
        spec = Spec.model_validate({**document, "numerics": {"dt": dt}})
        messages = []
        summary = run_spec(spec, activity=messages.append).summary
        said[name] = ([m for m in messages if m.startswith("advice: numerics.dt")], summary["advisories"])
    assert said["auto"] == said["0.3 x stable"] == ([], [])
    (line,), (advice,) = said["1e-12"]
    assert line == "advice: " + advice
    assert advice.startswith("numerics.dt = 1e-12 s is 0.00025 of the stable step 4e-09 s (set by bonds "
                             "(chain modes)): the run takes 2e+03 times the steps of dt = auto (2e-09 s)"), advice
    assert 1e-12 / 3.9968e-9 < SMALL_DT_FRACTION < 0.3
