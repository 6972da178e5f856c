"""Protocols, result files and restarts on a tiny generated network (144 spheres)."""
import json
import math
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from pydantic import ValidationError

from engine.bonds import MODES
from engine.progress import PROFILE_LEVELS, RunProgress, earlier_progress
from engine.protocol import ProtocolRunner
from engine.results import read_state, read_summary, write_state
from engine.runner import COMPILING, FIRST_RUN, FIRST_RUN_BRIEF, make_simulation, run_spec
from conftest import TINY_MAT
from engine.spec import Spec

ROOT = Path(__file__).resolve().parents[1]

#: The protocol's mechanics on a tiny mat; a 0.5 m/s wall (8x the quasi-static default) keeps it short,
#: which these tests can afford because none of them reads the pressure curve as physics.
TINY = {
    **TINY_MAT,
    "protocol": [{"kind": "deposit"},
                 {"kind": "compress", "target_pressure": 3e4, "strain_increment": 0.02, "wall_speed": 0.5},
                 {"kind": "unload", "strain_increment": 0.02, "wall_speed": 0.5}],
    "numerics": {"quasi_static": {"max_relax_steps": 20000}},
    "outputs": {"snapshot_every": 2},
}


@pytest.fixture(scope="module")
def tiny_run_and_progress(tmp_path_factory):
    """The tiny run, its progress reports as (stage, fraction, message), and what it said it was doing
    outside its stages as (progress reports before, message)."""
    out = tmp_path_factory.mktemp("run") / "tiny.h5"
    spec = Spec.model_validate(TINY)
    reports, activities = [], []
    outcome = run_spec(spec, output=str(out),
                       progress=lambda stage, fraction, message: reports.append((stage, fraction, message)),
                       activity=lambda message: activities.append((len(reports), message)))
    return (spec, outcome, out), reports, activities


@pytest.fixture(scope="module")
def tiny_run(tiny_run_and_progress):
    return tiny_run_and_progress[0]


def test_tiny_run_completes_and_writes_an_h5md_file(tiny_run):
    spec, outcome, out = tiny_run
    assert outcome.summary["status"] == "completed", outcome.summary["reason"]
    assert outcome.summary["advisories"] == []
    # Each stage's seconds: the stages are the run's time, less only what passes between them.
    clocks = [stage["wall_clock_s"] for stage in outcome.summary["stages"]]
    assert all(seconds > 0.0 for seconds in clocks)
    assert 0.9 * outcome.summary["wall_clock_s"] < sum(clocks) <= outcome.summary["wall_clock_s"], clocks
    assert not list(out.parent.glob(".tmp-*"))
    with h5py.File(out) as f:
        assert list(f["h5md"].attrs["version"]) == [1, 1]
        n = outcome.scene.n_spheres
        pos = f["particles/fibres/position/value"]
        assert pos.shape[1:] == (n, 3) and pos.shape[0] == f["particles/fibres/position/step"].shape[0] >= 3
        assert f["connectivity/fibres_bonds"].shape == (n - 24, 2)
        assert json.loads(f["parameters"].attrs["spec"]) == json.loads(spec.model_dump_json())
        assert f["parameters"].attrs["git_commit"]
        assert "particles/position" in f["state"] and "pairs/i" in f["state"]
    assert Path(outcome.paths["xdmf"]).read_text().count("<Grid Name=\"step") == pos.shape[0]
    for png in outcome.paths["plots"]:
        assert Path(png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def recompressed(tiny_run, tmp_path_factory):
    """The tiny run's unloaded mat compressed again and unloaded in finer steps, with every progress
    report kept: (reports as (stage, fraction, message), result file)."""
    _, _, deposited = tiny_run
    doc = {k: v for k, v in TINY.items() if k not in ("network", "protocol")}
    doc["network"] = {"kind": "result", "path": str(deposited)}
    doc["protocol"] = [{"kind": "compress", "target_pressure": 3e4, "strain_increment": 0.02, "wall_speed": 0.5},
                       {"kind": "unload", "strain_increment": 0.005, "wall_speed": 0.5}]
    doc["outputs"] = {"snapshot_every": 0, "plots": False}
    reports = []
    out = tmp_path_factory.mktemp("recompressed") / "unload.h5"
    run_spec(Spec.model_validate(doc), output=str(out), plots=False,
             progress=lambda stage, fraction, message: reports.append((stage, fraction, message)))
    return reports, out


def _runs(values):
    """A move reports its fraction once per chunk: one value per run of equals."""
    return [v for k, v in enumerate(values) if k == 0 or v != values[k - 1]]


def test_an_unloading_reports_the_fall_of_its_pressure_as_its_progress(recompressed):
    """An unload stage's progress before each move is how far the top pressure has fallen from the one
    the stage started at towards 1 Pa, on a log scale (the pressure falls by decades while the wall
    moves in equal steps): 0 at the first move, rising with each (the stage reports 1 at its end).
    Until 2026-12-14 it was measured from the previous row's pressure, so it stayed near 0 for most of
    the stage."""
    from engine.protocol import _log_fraction
    reports, out = recompressed
    _, _, c = read_summary(out)
    unload = int(np.flatnonzero(c["stage"] == 1)[0])
    before = c["pressure_top_pa"][unload - 1:-1]       # the top pressure at the start of each move
    expected = [_log_fraction(before[0], p, 1.0) for p in before]
    reported = [f for stage, f, message in reports if stage == 1 and message == "unloading"]
    assert before[0] > 1e4 and len(before) >= 4, before
    assert _runs(reported) == pytest.approx(_runs(expected), abs=1e-12)
    # Rising from 0 (the old measure, from the previous row, gave 0.047 and then 0.07 and 0.13 here,
    # where this gives 0.047, 0.11, 0.22; the last move loses the mat and the stage reports 1 at its end).
    assert expected[0] == 0.0 and expected == sorted(expected) and expected[-1] > 0.15, expected


def test_an_unloading_s_relaxations_move_its_progress_towards_what_the_row_reads(recompressed):
    """While an unload row relaxes, its progress moves from where the move left it towards what the
    relaxed pressure reads, as the kinetic energy falls (engine.protocol.settle_fraction), never
    backwards, and reaches 1 when the mat lets go of the wall. Until 2026-12-14 it stood still while
    the mat relaxed: the demo's unloading, one row whose mat lets go of the wall as it relaxes (36 % of
    the demo's steps), read 0 until the stage ended."""
    reports, _ = recompressed
    unload = [(f, message) for stage, f, message in reports if stage == 1]
    fractions = [f for f, _ in unload]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    # Some relaxations moved it: a relaxing report above the move before it.
    moved = [k for k in range(1, len(unload))
             if unload[k][1] == "relaxing" and unload[k][0] > unload[k - 1][0] and unload[k - 1][1] == "relaxing"]
    assert len(moved) >= 3, unload
    last_move = max(k for k, (f, message) in enumerate(unload) if message == "unloading")
    assert max(f for f, message in unload[last_move:] if message == "relaxing") > unload[last_move][0] + 0.1


def test_each_stage_records_the_steps_at_which_its_fraction_reached_each_twentieth(tiny_run):
    """``progress_steps`` (engine.progress): 20 step counts into the stage, never falling, the last
    the stage's steps; in the summary's stages and in the result file's /stages."""
    from engine.results import read_stages

    _, outcome, out = tiny_run
    for stage in outcome.runner.stage_results:
        levels = stage["progress_steps"]
        assert len(levels) == PROFILE_LEVELS and all(type(n) is int for n in levels)
        assert 0 <= levels[0] and levels == sorted(levels) and levels[-1] == stage["steps"] > 0
    assert [s["progress_steps"] for s in outcome.summary["stages"]] == \
        [s["progress_steps"] for s in outcome.runner.stage_results] == [s["progress_steps"] for s in read_stages(out)]


def test_a_rerun_s_progress_read_by_the_earlier_run_follows_its_steps(tiny_run):
    """The same spec run again, its progress read by the first run's records (RunProgress): at each
    report the run's progress is the share of its steps done, within the steps between two levels of
    the stage (linear between them); with equal shares and the fractions as reported it was not.
    Measured 2026-12-22: largest difference 0.095 (against 0.52 with equal shares), median 0.0024
    (against 0.19). The records of the second run are those of the first: they follow the steps, not
    the machine's pace."""
    spec, whole, _ = tiny_run
    spec_json = json.loads(spec.model_dump_json())
    earlier = earlier_progress(spec_json, spec_json, whole.summary["stages"], whole.summary["engine_version"])
    learned, equal = RunProgress(len(spec.protocol), earlier), RunProgress(len(spec.protocol))
    total = sum(stage["steps"] for stage in earlier)
    scene, sim = make_simulation(spec)
    start = sim.step
    off = {"learned": [], "equal": []}

    def progress(stage, fraction, message):
        done = (sim.step - start) / total
        off["learned"].append(abs(learned(stage, fraction) - done))
        off["equal"].append(abs(equal(stage, fraction) - done))
        return False

    runner = ProtocolRunner(spec, scene, sim, progress=progress)
    runner.run()
    widest = max(stage["steps"] / total * max(np.diff([0] + stage["progress_steps"])) / stage["steps"]
                 for stage in earlier)
    assert max(off["learned"]) <= widest + 1e-12, (max(off["learned"]), widest)
    assert np.median(off["learned"]) < 0.1 * np.median(off["equal"]), (np.median(off["learned"]),
                                                                       np.median(off["equal"]))
    assert [s["progress_steps"] for s in runner.stage_results] == [s["progress_steps"] for s in earlier]


def test_a_cli_run_reads_its_progress_by_the_result_file_it_replaces_where_that_ran_the_same_spec(
        tiny_run, tmp_path):
    from engine.cli import _earlier_progress

    spec, whole, out = tiny_run
    spec_json = json.loads(spec.model_dump_json())
    assert _earlier_progress(str(out), spec) == earlier_progress(spec_json, spec_json, whole.summary["stages"],
                                                                whole.summary["engine_version"])
    assert _earlier_progress(str(out), spec) is not None
    fewer_snapshots = Spec.model_validate({**TINY, "outputs": {"snapshot_every": 0, "plots": False}})
    assert _earlier_progress(str(out), fewer_snapshots) == _earlier_progress(str(out), spec)
    for other in ({**TINY, "protocol": [*TINY["protocol"][:2], {"kind": "unload", "wall_speed": 0.4}]},
                  {**TINY, "seed": TINY.get("seed", 0) + 1}):
        assert _earlier_progress(str(out), Spec.model_validate(other)) is None
    assert _earlier_progress(str(tmp_path / "none.h5"), spec) is None
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    assert _earlier_progress(str(tmp_path / "junk.h5"), spec) is None
    assert _earlier_progress(None, spec) is None


def test_every_progress_report_says_what_the_stage_is_doing(tiny_run_and_progress):
    """Between a move's (or a deposit check's) chunks the runner reports with the last message, not an
    empty one: until 2026-12-14 the bar of `fibredem demo` read "compress :" between "compressing"s."""
    _, reports, _ = tiny_run_and_progress
    assert reports and all(message for _, _, message in reports), \
        sorted({(stage, message) for stage, _, message in reports})[:5]


def test_a_run_says_what_it_does_before_its_first_report_and_after_its_last(tiny_run_and_progress):
    """Building the network, setting up and writing the result are outside every stage: the run says
    so through ``activity`` (the CLI prints it, a worker writes it as the job's message), before the
    first progress report and after the last, so that neither moves the percent or the ETA."""
    (_, outcome, out), reports, activities = tiny_run_and_progress
    scene = outcome.scene
    # (where this is the process' first run of these kernels and the cache lacks them, set-up also
    # says it compiles, and on a machine's first run its messages say why in brackets: tested in
    # tests/test_warmup.py)
    activities = [(k, a.removesuffix(f" ({FIRST_RUN_BRIEF})")) for k, a in activities
                  if a not in (COMPILING, FIRST_RUN)]
    assert activities == [
        (0, "building the network: placing 24 fibres"),
        (0, f"setting up {scene.n_spheres} spheres and {scene.n_spheres - 24} bonds"),
        (len(reports), f"writing the result file {out.name}"),
        (len(reports), "drawing the plots"),
    ]


def test_setting_up_names_the_network_it_builds(tiny_run):
    """A result network is read from its file, an explicit one is given: the first message says which."""
    _, _, out = tiny_run
    said = []
    doc = {k: v for k, v in TINY.items() if k != "network"}
    make_simulation(Spec.model_validate({**doc, "network": {"kind": "result", "path": str(out)}}), said.append)
    fibre = {"centres": [[k * 18e-6, 0.0, 5e-4] for k in range(5)]}
    other = {"centres": [[k * 18e-6, 0.0, 3e-4] for k in range(5)]}
    # (Given without walls: a protocol of TINY's deposit and compress would be refused, which needs them.)
    explicit = {**doc, "network": {"kind": "explicit", "fibres": [fibre, other]}, "protocol": [{"kind": "run", "steps": 10}]}
    make_simulation(Spec.model_validate(explicit), said.append)
    assert said[0].removesuffix(f" ({FIRST_RUN_BRIEF})") == f"reading the network: the final state of {out}"
    assert said[2].removesuffix(f" ({FIRST_RUN_BRIEF})") == "building the network: 2 fibres given"


def test_a_compression_to_a_pressure_reports_the_wall_s_approach_as_progress(tiny_run_and_progress):
    """A compress stage aimed at a target pressure reports the wall's approach from where it starts
    (on the highest sphere) down to the mat's height, then the rise of the top pressure on a log scale
    (engine.protocol.compress_fraction). Until 2026-12-14 it reported the pressure alone, so it read 0
    while the wall crossed the sparse top: here for 8 of the 9 moves, 94 % of the stage's steps."""
    (_, _, out), reports, _ = tiny_run_and_progress
    _, _, c = read_summary(out)
    rows = np.flatnonzero(c["stage"] == 1)
    first_load = int(rows[np.argmax(c["pressure_top_pa"][rows] >= 1.0)])
    approach_rows = first_load - int(rows[0])        # moves that started with the top below 1 Pa
    reported = [f for stage, f, message in reports if stage == 1]
    moving = _runs([f for stage, f, message in reports if stage == 1 and message == "compressing"])
    assert approach_rows >= 3, c["pressure_top_pa"][rows]
    assert reported == sorted(reported) and reported[-1] == 1.0
    # What the old measure showed as 0, the moves before the first row that carries 1 Pa, rise to the
    # approach's share, min(0.5, 4 (gap0 - h) / gap0) (about 0.32 here), in steps as the wall moves.
    approach = [f for f in moving if f <= 0.5]
    assert len(approach) >= approach_rows and 0.2 < max(approach), moving


def test_compress_fraction_is_the_approach_then_the_rise_of_the_pressure():
    from engine.protocol import compress_fraction
    gap0, mat = 100e-6, 80e-6                    # an approach of a fifth of the gap: half the stage
    assert compress_fraction(gap0, mat, gap0, 0.0, 1e4) == 0.0
    assert compress_fraction(gap0, mat, 90e-6, 0.0, 1e4) == pytest.approx(0.25, abs=1e-12)
    assert compress_fraction(gap0, mat, mat, 0.0, 1e4) == pytest.approx(0.5, abs=1e-12)
    assert compress_fraction(gap0, mat, 70e-6, 100.0, 1e4) == pytest.approx(0.75, abs=1e-12)
    assert compress_fraction(gap0, mat, 60e-6, 2e4, 1e4) == 1.0
    # A short approach (1/40 of the gap) gets 4 x 1/40 = a tenth of the stage.
    assert compress_fraction(100e-6, 97.5e-6, 97.5e-6, 0.0, 1e4) == pytest.approx(0.1, abs=1e-12)
    # A wall that starts in the mat: the pressure alone, from 1 Pa, as before 2026-12-14.
    assert compress_fraction(50e-6, 80e-6, 50e-6, 100.0, 1e4) == pytest.approx(0.5, abs=1e-12)
    # A target below 10 Pa rises from a tenth of it.
    assert compress_fraction(50e-6, 80e-6, 50e-6, 0.5, 5.0) == pytest.approx(0.0, abs=1e-12)
    assert compress_fraction(50e-6, 80e-6, 50e-6, 5.0 / math.sqrt(10.0), 5.0) == pytest.approx(0.5, abs=1e-12)


def test_a_deposit_s_settle_reports_the_fall_of_its_kinetic_energy_as_its_progress(tmp_path):
    """While a deposit settles, its progress (the stage's second half) is the fall of the kinetic
    energy from the settle's first check towards the calm limit on a log scale, then the checks in a
    row (engine.protocol.settle_fraction): it rises to 1 at the settle's last check and never goes
    back. Until 2026-12-14 it was the settle's steps over max_steps (5 M, a cap), so the settle stood
    near 0.5 throughout (here it would have read at most 0.5 + 0.5 x steps / 5 M)."""
    doc = {**TINY, "protocol": [{"kind": "deposit"}], "outputs": {"snapshot_every": 0, "plots": False}}
    reports = []
    out = tmp_path / "settle.h5"
    run_spec(Spec.model_validate(doc), output=str(out), plots=False,
             progress=lambda stage, fraction, message: reports.append((fraction, message)))
    summary, _, _ = read_summary(out)
    settle = [f for f, message in reports if message.startswith("settling")]
    old_measure = 0.5 + 0.5 * summary["stages"][0]["settle_steps"] / 5_000_000
    assert len(settle) >= 10 and settle == sorted(settle), settle
    assert settle[0] >= 0.5 and settle[-1] == 1.0
    # Most of the settle's checks read above the old measure's highest value.
    assert np.median(settle) > old_measure + 0.1, (np.median(settle), old_measure)


def test_settle_fraction_is_the_fall_of_the_kinetic_energy_then_the_checks_in_a_row():
    from engine.protocol import settle_fraction
    assert settle_fraction(1e-6, 1e-6, 1e-10, 0, 3) == 0.0
    assert settle_fraction(1e-6, 1e-8, 1e-10, 0, 3) == pytest.approx(0.45, abs=1e-15)
    assert settle_fraction(1e-6, 1e-11, 1e-10, 2, 3) == pytest.approx(0.9 + 0.2 / 3, abs=1e-15)
    assert settle_fraction(1e-6, 1e-11, 1e-10, 3, 3) == 1.0
    assert settle_fraction(1e-11, 1e-11, 1e-10, 1, 1) == 1.0        # calm from its first check


def test_log_fraction_is_the_fall_of_a_pressure_on_a_log_scale():
    from engine.protocol import _log_fraction
    assert _log_fraction(1e4, 1e4, 1.0) == 0.0
    assert _log_fraction(1e4, 100.0, 1.0) == pytest.approx(0.5, abs=1e-15)
    assert _log_fraction(1e4, 0.0, 1.0) == 1.0 and _log_fraction(1e4, 0.2, 1.0) == 1.0   # at or past the end
    assert _log_fraction(1e4, 2e4, 1.0) == 0.0                                           # risen: not below 0
    assert _log_fraction(1e3, 1e2, 10.0) == pytest.approx(0.5, abs=1e-15)               # to a target
    assert _log_fraction(0.5, 0.2, 1.0) == 1.0 and _log_fraction(0.5, 2.0, 1.0) == 0.0   # started at the end


def test_recorded_svf_is_fibre_volume_over_box_volume(tiny_run):
    """SVF = (sum over spheres of pi R^2 x D) / (area x gap), the thesis' fibre volume."""
    spec, outcome, out = tiny_run
    summary, parameters, curves = read_summary(out)
    d = spec.material.diameter
    volume = outcome.scene.n_spheres * math.pi * (d / 2) ** 2 * d
    area = spec.box.length[0] * spec.box.length[1]
    confined = curves["stage"] > 0
    assert np.allclose(curves["svf"][confined], volume / (area * curves["wall_gap_m"][confined]), rtol=1e-12)
    stages = summary["stages"]
    assert stages[1]["reached"] and stages[2]["reached"]
    assert summary["settled_svf"] > 0
    # Quasi-static rows: top and bottom pressure agree within the tolerance where converged.
    ok = (curves["converged"] == 1) & (curves["pressure_top_pa"] > 50)
    top, bottom = curves["pressure_top_pa"][ok], curves["pressure_bottom_pa"][ok]
    assert np.all(np.abs(top - bottom) <= 0.1 * np.maximum(top, bottom) + 5.0 + 1.0)


def test_svf_around_fibres_and_its_toll_count_are_recorded(tiny_run):
    """The last row's SVF around the fibres is ``engine.analysis.svf_around_fibres`` of the final state
    (the window one D high on each side), Toll's count at it uses the row's own f and g, and the
    summary's deposited values are the deposit row's."""
    from engine.analysis import svf_around_fibres, toll_contacts
    from engine.results import read_final_state

    spec, outcome, out = tiny_run
    summary, _, curves = read_summary(out)
    state, scene = read_final_state(out)
    r = scene["radius"]
    area = spec.box.length[0] * spec.box.length[1]
    expected = svf_around_fibres(state["particles/position"][:, 2], math.pi * r**2 * 2 * r, scene["fibre_id"],
                                 area, spec.material.diameter)
    assert curves["svf_around_fibres"][-1] == pytest.approx(expected, rel=1e-12)
    assert 0.0 < expected < 1.0
    toll = toll_contacts(curves["svf_around_fibres"], summary["aspect_ratio"], curves["toll_f"], curves["toll_g"])
    assert np.allclose(curves["toll_contacts_per_fibre_around"], toll, rtol=1e-12)
    deposit = curves["stage"] == 0
    assert summary["deposited_svf_around_fibres"] == pytest.approx(curves["svf_around_fibres"][deposit][-1])
    assert summary["deposited_toll_contacts_per_fibre_around"] == pytest.approx(
        curves["toll_contacts_per_fibre_around"][deposit][-1])


def test_particle_contacts_per_fibre_are_recorded_beside_fibres_touched(tiny_run):
    """Each row's touching sphere pairs per fibre count every pair for both its fibres (2 pairs /
    fibres, as a DEM code counts particle contacts); a fibre touches no more other fibres than it has
    touching pairs with them; the summary's deposited value is the deposit's last row."""
    from engine.analysis import fibre_contacts
    from engine.neighbors import build_pairs
    from engine.results import read_final_state

    spec, outcome, out = tiny_run
    summary, _, curves = read_summary(out)
    fibres = summary["fibres"]
    assert np.allclose(curves["sphere_contacts_per_fibre"], 2.0 * curves["sphere_contacts"] / fibres, rtol=1e-15)
    assert np.all(curves["sphere_contacts_per_fibre"] >= curves["contacts_per_fibre"])
    deposit = curves["stage"] == 0
    assert curves["sphere_contacts"][deposit][-1] > 0
    assert summary["deposited_sphere_contacts_per_fibre"] == curves["sphere_contacts_per_fibre"][deposit][-1]
    assert summary["final_sphere_contacts_per_fibre"] == curves["sphere_contacts_per_fibre"][-1]
    # The last row against the final state counted afresh.
    state, scene = read_final_state(out)
    box = np.array(spec.box.length)
    pairs = build_pairs(state["particles/position"], scene["radius"], 0.0, None, box,
                        np.array(spec.box.periodic, dtype=np.uint8))
    _, touching_pairs = fibre_contacts(state["particles/position"], scene["radius"], pairs, box, scene["fibre_id"])
    assert curves["sphere_contacts_per_fibre"][-1] == 2.0 * touching_pairs / fibres


def test_inertial_number_of_each_wall_move(tiny_run):
    """I = (v / gap) D sqrt(rho / P_top) on compression and unloading rows (GDR MiDi 2004, Eur. Phys. J.
    E 14:341), rho with mass scaling; NaN (not applicable) on the deposit row and where the top wall
    carries nothing; the summary's largest value on the loading curve at or above 0.1 kPa."""
    spec, outcome, out = tiny_run
    summary, _, curves = read_summary(out)
    loaded = (curves["stage"] > 0) & (curves["pressure_top_pa"] > 0)
    speed = np.where(curves["stage"] == 1, spec.protocol[1].wall_speed, spec.protocol[2].wall_speed)
    moves = curves["stage"] > 0
    assert np.array_equal(curves["wall_speed_m_s"][moves], speed[moves])    # no speed-up asked for
    assert np.isnan(curves["wall_speed_m_s"][~moves]).all()
    rho = spec.material.density * spec.numerics.mass_scaling
    expected = (speed / curves["wall_gap_m"] * spec.material.diameter
                * np.sqrt(rho / np.where(loaded, curves["pressure_top_pa"], 1.0)))
    assert loaded.any()       # this jammed little mat carries the top wall on few rows
    assert np.allclose(curves["inertial_number"][loaded], expected[loaded], rtol=1e-9)
    assert np.isnan(curves["inertial_number"][~loaded]).all()
    on_curve = (curves["stage"] == 1) & (curves["pressure_pa"] >= 100.0) & loaded
    assert summary["stages"][1]["max_inertial_number"] == pytest.approx(
        curves["inertial_number"][on_curve].max(), rel=1e-12)


def test_the_wall_speed_at_an_inertial_number_inverts_it():
    """v = I gap sqrt(P / rho) / D is the speed whose move has inertial number I = (v / gap) D
    sqrt(rho / P) (GDR MiDi 2004, Eur. Phys. J. E 14:341): the round trip holds to rounding; the
    sped-up wall never goes below wall_speed (low pressure, no pressure) nor above max_wall_speed."""
    from engine.protocol import wall_move_speed, wall_speed_at_inertial_number

    gap, d, rho = 3e-4, 18e-6, 1000.0
    v = wall_speed_at_inertial_number(0.005, gap, d, rho, 4000.0)
    assert v == pytest.approx(0.005 * 3e-4 * 2.0 / 18e-6, rel=1e-12)          # sqrt(4000 / 1000) = 2
    assert (v / gap) * d * math.sqrt(rho / 4000.0) == pytest.approx(0.005, rel=1e-12)
    assert wall_move_speed(0.03125, 0.5, 0.005, gap, d, rho, 4000.0) == pytest.approx(v, rel=1e-12)
    assert wall_move_speed(0.03125, 0.5, 0.005, gap, d, rho, 10.0) == 0.03125     # I there is lower
    assert wall_move_speed(0.03125, 0.5, 0.005, gap, d, rho, 0.0) == 0.03125      # nothing to scale by
    assert wall_move_speed(0.03125, 0.5, None, gap, d, rho, 4000.0) == 0.03125    # no speed-up asked
    assert wall_move_speed(0.03125, 0.1, 0.005, gap, d, rho, 4000.0) == 0.1       # capped


def test_a_light_load_wall_speed_holds_only_below_its_pressure():
    """low_pressure_wall_speed replaces the floor and the speed-up for moves that start below
    low_pressure (a pressure of 0, the wall placed on the mat, included), and nowhere else."""
    from engine.protocol import wall_move_speed

    gap, d, rho = 3e-4, 18e-6, 1000.0
    sped = wall_move_speed(0.03125, 0.5, 0.005, gap, d, rho, 4000.0)
    for p in (0.0, 3.0, 9.999):
        assert wall_move_speed(0.03125, 0.5, 0.005, gap, d, rho, p, 0.125, 10.0) == 0.125
    assert wall_move_speed(0.03125, 0.5, 0.005, gap, d, rho, 10.0, 0.125, 10.0) == 0.03125
    assert wall_move_speed(0.03125, 0.5, 0.005, gap, d, rho, 4000.0, 0.125, 10.0) == sped
    assert wall_move_speed(0.03125, 0.5, 0.005, gap, d, rho, 3.0, None, 10.0) == 0.03125   # not asked
    with pytest.raises(ValidationError, match="low_pressure_wall_speed"):
        Spec.model_validate({**TINY, "protocol": [{"kind": "compress", "target_pressure": 1e3,
                                                   "low_pressure_wall_speed": -1.0}]})


def test_a_sped_up_wall_moves_at_the_inertial_number_of_the_pressure_it_starts_from(tiny_run, tmp_path):
    """With speed_up_to_inertial_number each move's recorded speed is wall_move_speed of the gap and
    top pressure the move starts from (the previous row's), and where the mat carries the wall the
    move goes faster than the floor: the row's recorded inertial number then follows from it."""
    from engine.protocol import wall_move_speed

    spec, _, deposited = tiny_run
    doc = {k: v for k, v in TINY.items() if k not in ("network", "protocol")}
    doc["network"] = {"kind": "result", "path": str(deposited)}
    doc["protocol"] = [{"kind": "compress", "target_pressure": 3e4, "strain_increment": 0.02,
                        "wall_speed": 0.1, "speed_up_to_inertial_number": 0.01, "max_wall_speed": 5.0,
                        "low_pressure_wall_speed": 0.2, "low_pressure": 1.0},
                       {"kind": "unload", "strain_increment": 0.02, "wall_speed": 0.1,
                        "speed_up_to_inertial_number": 0.01, "max_wall_speed": 5.0}]
    doc["outputs"] = {"snapshot_every": 0, "plots": False}
    sped = Spec.model_validate(doc)
    out = tmp_path / "sped.h5"
    run_spec(sped, output=str(out), plots=False)
    _, _, c = read_summary(out)
    rho, d = sped.material.density * sped.numerics.mass_scaling, sped.material.diameter
    compressing = c["stage"][1:] == 0
    expected = [wall_move_speed(0.1, 5.0, 0.01, c["wall_gap_m"][k - 1], d, rho, c["pressure_top_pa"][k - 1],
                                0.2 if compressing[k - 1] else None, 1.0)
                for k in range(1, len(c["step"]))]
    assert np.allclose(c["wall_speed_m_s"][1:], expected, rtol=1e-12)
    # Some move started under load and sped up (1.47x the floor at most since compress rows whose move
    # disturbed the mat are relaxed, 3e86356; 1.5x and more before).
    assert c["wall_speed_m_s"].max() > 0.2 * 1.25
    assert c["wall_speed_m_s"][0] == 0.2               # the first starts from the wall placed on the mat


def test_a_deposited_mat_is_at_rest(tmp_path):
    """The deposit ends only when the mat is at rest: holding it under gravity for another 2e-4 s of
    quasi-static damping (4 holds, ~8 x the settling drag time) moves its SVF by < 0.1 % and its
    contacts per fibre by < 0.3 (one contact of 24 fibres is 0.08). A settle that stopped on a loose
    kinetic-energy test (KE < 0.1 x the work of lowering the mat by one D) left this mat at SVF 0.373
    with 0.75 contacts per fibre, which the holds then raised to 0.375 and 3.0."""
    spec = {**TINY_MAT, "protocol": [{"kind": "deposit"}] + [{"kind": "hold", "time": 5e-5}] * 4,
            "outputs": {"plots": False}}
    out = tmp_path / "settle.h5"
    assert run_spec(Spec.model_validate(spec), output=str(out)).summary["status"] == "completed"
    _, _, curves = read_summary(out)
    svf, contacts = curves["svf"], curves["contacts_per_fibre"]
    assert svf.size == 5 and curves["converged"][0] == 1.0
    assert np.max(np.abs(svf / svf[0] - 1.0)) < 1e-3, svf
    assert np.max(np.abs(contacts - contacts[0])) < 0.3, contacts


def test_a_compression_lands_on_its_target_pressure_within_the_tolerance(tiny_run):
    """target_pressure_tolerance f: a step the power law of the last two rows predicts to overshoot the
    target by more than f is shortened to land on it. tiny_run's compression jumps by 10-1000x in a 2 %
    step (1.5 to 2,400 to 52,000 Pa, past its 30 kPa target); the same run with f = 0.1 ends within
    10 % of the target, its rows up to the first shortened step bit for bit the plain run's."""
    _, plain_run, _ = tiny_run
    doc = json.loads(json.dumps(TINY))
    doc["protocol"] = doc["protocol"][:2]
    doc["protocol"][1]["target_pressure_tolerance"] = 0.1
    doc["outputs"] = {"snapshot_every": 0, "plots": False}
    landed = run_spec(Spec.model_validate(doc)).runner.recorder.columns()
    plain = plain_run.runner.recorder.columns()
    plain = {k: v[plain["stage"] <= 1] for k, v in plain.items()}
    assert plain["pressure_pa"][-1] > 1.5 * 3e4, plain["pressure_pa"]          # the plain stage overshoots
    assert 3e4 <= landed["pressure_pa"][-1] <= 1.1 * 3e4, landed["pressure_pa"]
    n = min(len(plain["step"]), len(landed["step"]))
    shortened = int(np.argmax(plain["wall_gap_m"][:n] != landed["wall_gap_m"][:n]))
    assert shortened >= 3                                          # after two loaded rows to fit
    for key in ("step", "wall_gap_m", "pressure_pa", "contacts_per_fibre"):
        assert np.array_equal(landed[key][:shortened], plain[key][:shortened]), key
    assert len(landed["step"]) <= len(plain["step"]) + 5


@pytest.mark.parametrize("mass_scaling", [1.0, 100.0])
def test_the_rest_test_does_not_change_with_mass_scaling(mass_scaling):
    """A motion's kinetic energy is the same at every mass scaling s (masses x s, speeds / sqrt(s) in
    the slowed dynamics), so the rest test must be too: spheres whose real-density speed is 1.5 x
    rest_speed are not at rest, 0.5 x rest_speed are. With the scaled mass in the threshold, the x100
    run called spheres up to 10 x rest_speed (real-density terms) at rest."""
    from engine.protocol import ProtocolRunner

    spec = Spec.model_validate({**TINY_MAT, "protocol": [{"kind": "deposit"}],
                                "numerics": {"mass_scaling": mass_scaling}})
    scene, sim = make_simulation(spec)
    runner = ProtocolRunner(spec, scene, sim)
    rest_speed = spec.numerics.quasi_static.rest_speed
    assert runner.elastic_energy(sim.energies()) < 1e-30     # spawned unstrained: only the rest test can pass
    for factor, at_rest in ((1.5, False), (0.5, True)):
        sim.particles.velocity[:] = 0.0
        sim.particles.velocity[:, 0] = factor * rest_speed / math.sqrt(mass_scaling)
        assert runner.is_quasi_static(check_pressure=False) is at_rest, factor


def _falling_pair(tmp_path, weight_tolerance, stage=None, rest_speed=0.05):
    """Two crossed 5-sphere fibres released 1 um above the bottom wall under g = 2000 m/s^2, relaxed.
    Under the quasi-static drag F = -(m / tau) v a body falls at the terminal speed g tau (Stokes-like
    linear drag; e.g. Landau & Lifshitz, Mechanics, sec. 25): 2000 x 2e-5 = 0.04 m/s, below this spec's
    rest speed of 0.05 m/s, so the kinetic test alone calls the falling pair at rest."""
    d, r = 18e-6, 9e-6
    lower = [[20e-6 + k * d, 50e-6, r + 1e-6] for k in range(5)]
    upper = [[60e-6, 20e-6 + k * d, r + d + 2e-6] for k in range(5)]
    walls = [{"origin": [0, 0, 0], "normal": [0, 0, 1], "restitution": 0.5},
             {"origin": [0, 0, 0.2e-3], "normal": [0, 0, -1], "restitution": 0.5}]
    spec = Spec.model_validate({
        "box": {"length": [0.15e-3, 0.15e-3, 0.2e-3], "periodic": [True, True, False]}, "walls": walls,
        "material": {"restitution": 0.5}, "body": {"gravity": [0.0, 0.0, -2000.0]},
        "network": {"kind": "explicit", "fibres": [{"centres": lower}, {"centres": upper}]},
        "protocol": [stage or {"kind": "relax", "max_steps": 400_000}], "outputs": {"plots": False},
        "numerics": {"quasi_static": {"rest_speed": rest_speed, "weight_tolerance": weight_tolerance}}})
    outcome = run_spec(spec, output=str(tmp_path / f"fall-{weight_tolerance}-{stage is None}.h5"))
    mass = 10 * 1000.0 * math.pi / 6.0 * d**3
    return outcome.runner.recorder.columns(), mass * 2000.0 / (0.15e-3) ** 2, outcome.summary["advisories"]


def test_a_falling_mat_is_not_at_rest_once_the_bottom_wall_must_carry_its_weight(tmp_path):
    """``weight_tolerance``: where the walls do not confine the mat, the relaxation also needs the
    bottom wall to carry the weight M g / A within that fraction (the deposit's own test). Without it
    the pair, still in the air, is called quasi-static after the first two checks (1,000 steps) with
    the bottom wall carrying nothing: what made the demo's unloaded rows (rest speed 5 mm/s above its
    terminal speed 4 mm/s) record a mat bouncing off the wall, with 0.17 fibre contacts per fibre
    against 3.6 deposited (measured 2026-12-14)."""
    assert Spec.model_validate(TINY_MAT | {"protocol": [{"kind": "relax"}]}).numerics.quasi_static.damping_time == 2e-5
    loose, weight, advice = _falling_pair(tmp_path, None)
    assert len(advice) == 1 and "rest_speed = 0.05 m/s is above 0.01 m/s" in advice[0]   # the summary says so
    assert loose["converged"][-1] == 1.0 and loose["relax_steps"][-1] == 1000
    assert loose["pressure_bottom_pa"][-1] == 0.0
    strict, _, advice = _falling_pair(tmp_path, 0.05)
    assert advice == []
    assert strict["converged"][-1] == 1.0 and strict["relax_steps"][-1] > 10_000
    assert abs(strict["pressure_bottom_pa"][-1] / weight - 1.0) <= 0.05, (strict["pressure_bottom_pa"][-1], weight)


def test_with_a_weight_tolerance_the_pressure_test_of_a_light_mat_needs_its_weight_carried(tmp_path):
    """In a compress or unload relaxation the pressures must balance, ``|P_top - (P_bottom - w)| <=
    tol max(P_top, P_bottom) + floor``; the floor is pressure_floor (5 Pa), more than this pair's weight
    (2.71 Pa), so a pair the top wall has just pushed off into the air passes with both walls carrying
    nothing. ``weight_tolerance`` f makes the floor f w (the balance of the statics, bottom = top + w):
    the relaxation then goes on until the pair has landed."""
    nudge = {"kind": "compress", "target_strain": 1e-4, "strain_increment": 1e-4}
    loose, weight, _ = _falling_pair(tmp_path, None, nudge)
    assert loose["relax_steps"][-1] == 1000 and loose["converged"][-1] == 1.0   # the wall touched: relaxed
    assert loose["pressure_top_pa"][-1] == 0.0 and loose["pressure_bottom_pa"][-1] == 0.0
    strict, _, _ = _falling_pair(tmp_path, 0.05, nudge)
    bottom = strict["pressure_bottom_pa"][-1]
    assert strict["converged"][-1] == 1.0 and strict["relax_steps"][-1] > 10_000
    assert strict["pressure_top_pa"][-1] == 0.0 and abs(bottom - weight) <= 0.1 * bottom + 0.05 * weight, bottom


def test_a_move_that_disturbs_the_mat_without_ending_on_it_is_relaxed(tmp_path):
    """A compress move that ends with the top wall out of touch skipped the relaxation, as a wall still
    approaching the mat has nothing to relax; but a move can touch the mat and lose it again. Here the
    wall starts on the falling pair and follows it at 1 cm/s, slower than its terminal 4 cm/s: the move
    ends with the pair falling clear of the wall at four times the rest speed. The row used to be
    recorded there and then as converged (relax_steps 0, KE 1.9e-14 J, both walls carrying nothing;
    the demo's rows of KE / elastic 10 and twice its weight on the bottom wall, measured 2026-12-14);
    now it is relaxed until the pair rests on the bottom wall (with weight_tolerance, so that landed
    means carried)."""
    follow = {"kind": "compress", "target_strain": 0.01, "strain_increment": 0.01, "wall_speed": 0.01}
    rows, weight, _ = _falling_pair(tmp_path, 0.05, follow, rest_speed=0.01)
    bottom = rows["pressure_bottom_pa"][-1]
    assert rows["pressure_top_pa"][-1] == 0.0 and rows["converged"][-1] == 1.0
    assert rows["relax_steps"][-1] > 10_000, rows["relax_steps"]
    assert abs(bottom - weight) <= 0.1 * bottom + 0.05 * weight, (bottom, weight)


def test_a_mass_scaled_deposit_is_the_real_deposit_in_slow_motion(tiny_run, tmp_path):
    """Under mass scaling s the deposit maps the fall speed and the drag to their real-density values at
    the same real-time speed (engine.protocol, _deposit), so x100 settles the tiny mat like real density:
    the fall takes the same number of steps (within 5 %; dt grows by sqrt(s) as the motion slows by it)
    and the settled SVF agrees within 6 %, the spread of this 24-fibre mat between runs whose masses
    differ by 1e-9 (0.419, 0.419, 0.438, measured). With the fall at the unscaled speed the fibres struck
    the mat with 100 x the real impact energy: this mat fell in 19,000 steps and settled at SVF 0.341,
    and the demo mat at 0.093 instead of 0.266 (docs/performance.md)."""
    real = tiny_run[1].summary["stages"][0]
    spec = {**TINY_MAT, "protocol": [{"kind": "deposit"}], "outputs": {"plots": False},
            "numerics": {"mass_scaling": 100.0}}
    scaled = run_spec(Spec.model_validate(spec), output=str(tmp_path / "x100.h5")).summary["stages"][0]
    assert scaled["converged"] and real["converged"]
    assert abs(scaled["fall_steps"] / real["fall_steps"] - 1.0) < 0.05, (scaled, real)
    assert abs(scaled["settled_svf"] / real["settled_svf"] - 1.0) < 0.06, (scaled, real)


def test_a_cancelled_run_keeps_what_it_computed(tmp_path):
    spec = Spec.model_validate(TINY)
    calls = {"rows": 0}

    def progress(stage, fraction, message):
        return stage == 1 and fraction > 0.2

    out = tmp_path / "cancelled.h5"
    outcome = run_spec(spec, output=str(out), progress=progress, plots=False)
    assert outcome.summary["status"] == "cancelled"
    summary, _, curves = read_summary(out)
    assert summary["status"] == "cancelled"
    # (A later run to the same file reads no progress by it: its stages did not all run.)
    from engine.cli import _earlier_progress
    assert _earlier_progress(str(out), spec) is None
    assert curves["step"].shape[0] >= 2        # the deposit row and at least one increment
    assert summary["stages"][-1]["kind"] == "compress"
    del calls


def test_a_result_network_starts_from_the_final_state(tiny_run, tmp_path):
    spec, outcome, out = tiny_run
    follow = Spec.model_validate({**TINY, "network": {"kind": "result", "path": str(out)},
                                  "protocol": [{"kind": "run", "steps": 10}]})
    scene, sim = make_simulation(follow)
    assert np.array_equal(sim.particles.position, outcome.sim.particles.position)
    # Bond rest frames come along: the bonds carry the same elastic energy as at the end of the run.
    assert sim.energies()["bond_bending"] == pytest.approx(outcome.sim.energies()["bond_bending"], rel=1e-12)
    # Stiffness k = E A / l_0 and the critical step come from the bonds' rest lengths, not from the
    # stretched bonds of the final state (with those, every bond of a deformed network was a distinct
    # case for the critical step: 64 s at 20,000 bonds before the run started).
    assert np.array_equal(sim.bonds.stiffness, outcome.sim.bonds.stiffness)
    assert np.array_equal(sim.bonds.length0, outcome.sim.bonds.length0)
    assert sim.critical_dt == outcome.sim.critical_dt


def test_a_result_network_takes_this_specs_material_and_mass_scaling(tiny_run):
    """Motion comes from the file, material from the new spec: with mass_scaling 100 the masses (and
    the automatic dt, as sqrt(100)) follow the new spec, and the run stays stable (it used to keep the
    old masses under the new, larger dt and blow up within a few steps)."""
    spec, outcome, out = tiny_run
    follow = Spec.model_validate({**TINY, "network": {"kind": "result", "path": str(out)},
                                  "numerics": {"mass_scaling": 100.0},
                                  "material": {**TINY["material"], "friction": 0.0},
                                  "protocol": [{"kind": "run", "steps": 3000}]})
    scene, sim = make_simulation(follow)
    assert np.allclose(sim.particles.mass, 100.0 * outcome.sim.particles.mass, rtol=1e-12)
    assert sim.dt == pytest.approx(10.0 * outcome.sim.dt, rel=1e-9)
    assert sim.law.friction == 0.0
    again = run_spec(follow)
    assert again.summary["status"] == "completed", again.summary["reason"]
    # Its clock counts on from the earlier run's steps; its rate is of its own 3000 (until 2026-12-14
    # it divided all of them by its own wall clock).
    s = again.summary
    assert s["steps"] == outcome.sim.step + 3000 and s["steps_computed"] == 3000
    assert s["sphere_steps_per_s"] == pytest.approx(s["spheres"] * 3000 / s["wall_clock_s"], rel=1e-12)


BOND_MODES = tuple(f"bond_{mode}" for mode in MODES)     # the energies' names of the bond modes


def test_a_result_network_set_in_its_current_shape_starts_unstrained(tiny_run):
    """``rest_shape: current``: the fibres take their shape in the earlier run's final state as their
    rest shape. A bond at its rest frames has zero relative rotation (theta = log(f_i* f_j) = 0: no
    bending, no twist) and its chord along the mid frame's axis at the rest length (s = 0: no shear, no
    stretch; engine.bonds), so all four bond energies vanish (to rounding: below 1e-9 of what the
    bonds hold); ``kept`` starts with the earlier run's bond energies (to 1e-9, the same formula on the
    same state). The rest lengths are the chords' and the stiffness is this spec's: k_n = E_b pi r^2 / l_0
    (thesis Appendix I), here with E_b ten times the earlier run's."""
    spec, outcome, out = tiny_run

    def follow(rest_shape, bond_modulus):
        return Spec.model_validate({**TINY, "network": {"kind": "result", "path": str(out), "rest_shape": rest_shape},
                                    "material": {**TINY["material"], "bond_modulus": bond_modulus},
                                    "protocol": [{"kind": "run", "steps": 10}]})

    before = outcome.sim.energies()
    held = sum(before[m] for m in BOND_MODES)
    assert held > 0.0 and before["bond_bending"] > 0.0     # the deposit and the cycle bent the fibres
    e_b = spec.material.bond_modulus
    _, kept = make_simulation(follow("kept", e_b))
    for m in BOND_MODES:
        assert kept.energies()[m] == pytest.approx(before[m], rel=1e-9, abs=1e-9 * held)
    _, current = make_simulation(follow("current", 10.0 * e_b))
    for m in BOND_MODES:
        assert abs(current.energies()[m]) <= 1e-9 * held, m
    b, ps = current.bonds, current.particles
    chord = ps.position[b.j] - ps.position[b.i] + b.image * current.box_length
    assert np.allclose(b.length0, np.linalg.norm(chord, axis=1), rtol=1e-12, atol=0.0)
    r = ps.radius[b.i]
    assert np.allclose(b.stiffness[:, 0], 10.0 * e_b * math.pi * r**2 / b.length0, rtol=1e-12)
    # The earlier run's rest lengths differ from the chords (its fibres are stretched a little): the
    # test would not see a 'current' that kept them.
    assert not np.allclose(kept.bonds.length0, current.bonds.length0, rtol=1e-13, atol=0.0)
    again = run_spec(follow("current", 10.0 * e_b))
    assert again.summary["status"] == "completed", again.summary["reason"]


def test_a_checkpoint_resumes_bitwise(tmp_path):
    spec = Spec.model_validate({**TINY, "protocol": [{"kind": "run", "steps": 10}]})
    _, a = make_simulation(spec)
    a.run(3000, chunk=3000)
    _, b = make_simulation(spec)
    b.run(1700, chunk=1700)
    with h5py.File(tmp_path / "ck.h5", "w") as f:
        write_state(f.create_group("state"), b.state())
    _, c = make_simulation(spec)
    with h5py.File(tmp_path / "ck.h5") as f:
        c.load_state(read_state(f["state"]))
    c.run(1300, chunk=1300)
    assert c.step == a.step
    assert np.array_equal(c.particles.position, a.particles.position)
    assert np.array_equal(c.particles.velocity, a.particles.velocity)


def test_a_checkpoint_from_a_machine_that_rounded_dt_differently_resumes_on_its_dt():
    """A checkpoint written where the automatic dt came out one ulp apart (LAPACK and libm kernels are
    chosen per CPU) resumes under the checkpoint's dt, bitwise as the run would have gone on where it
    started; a dt the spec fixed, or one further off than rounding, is refused with both values."""
    import engine.simulation as simulation

    spec = Spec.model_validate({**TINY, "protocol": [{"kind": "run", "steps": 10}]})
    _, here = make_simulation(spec)
    assert here.dt_is_automatic
    elsewhere_dt = float(np.nextafter(here.dt, 0.0) * (1.0 - 3 * 2.0**-53))      # a few ulp below
    assert elsewhere_dt != here.dt and abs(elsewhere_dt - here.dt) <= simulation.DT_ROUNDING * here.dt
    fixed = spec.model_copy(update={"numerics": spec.numerics.model_copy(update={"dt": elsewhere_dt})})
    _, there = make_simulation(fixed)              # the run as the other machine made it
    there.run(1700, chunk=1700)
    checkpoint = {k: np.array(v) for k, v in there.state().items()}    # (state() holds live arrays)
    there.run(1300, chunk=1300)

    _, resumed = make_simulation(spec)
    resumed.load_state(checkpoint)
    assert resumed.dt == elsewhere_dt
    resumed.run(1300, chunk=1300)
    assert np.array_equal(resumed.particles.position, there.particles.position)
    assert np.array_equal(resumed.particles.velocity, there.particles.velocity)

    # Not rounding: a dt 1e-9 apart, or any difference where the spec fixed dt.
    far = dict(checkpoint, clock=np.array([checkpoint["clock"][0], here.dt * (1.0 - 1e-9)]))
    _, other = make_simulation(spec)
    with pytest.raises(ValueError, match="state was computed with dt"):
        other.load_state(far)
    _, pinned = make_simulation(spec.model_copy(update={"numerics": spec.numerics.model_copy(
        update={"dt": here.dt})}))
    with pytest.raises(ValueError, match="fixed by the caller"):
        pinned.load_state(checkpoint)


def test_cli_run_show_plot(tmp_path):
    """run, show and plot; -o in a folder that does not exist yet makes it (before the run: until
    2026-12-14 a run found out at its end that it could not write its file, and lost it)."""
    spec = {**TINY, "protocol": [{"kind": "deposit"}], "outputs": {"plots": False}}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "out" / "cli.h5"
    run = subprocess.run([sys.executable, "-m", "engine.cli", "run", str(path), "-o", str(out), "-q"],
                         cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "settled_svf" in run.stdout
    show = subprocess.run([sys.executable, "-m", "engine.cli", "show", str(out), "--json"], cwd=ROOT,
                          capture_output=True, text=True)
    assert json.loads(show.stdout)["summary"]["settled_svf"] > 0
    plot = subprocess.run([sys.executable, "-m", "engine.cli", "plot", str(out)], cwd=ROOT,
                          capture_output=True, text=True)
    assert plot.returncode == 0, plot.stderr
    assert (tmp_path / "out" / "cli_pressure.png").exists()
    # Run again to the same file: the bar reads its progress by the run it replaces.
    again = subprocess.run([sys.executable, "-m", "engine.cli", "run", str(path), "-o", str(out)],
                           cwd=ROOT, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert f"progress: read by the steps each stage took in {out}, which ran the same spec" in again.stderr


def _stop_cli_run_in_its_second_stage(command):
    """Start ``command`` (a two-stage ``fibredem run`` with its progress bar), send it SIGTERM once
    the bar shows the second stage, and check that it exits 130 (cancelled)."""
    import signal
    import threading

    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    in_second_stage = threading.Event()
    seen = []

    def watch():
        for chunk in iter(lambda: proc.stderr.read(64), ""):
            seen.append(chunk)
            if "stage 2/2" in "".join(seen[-3:]):
                in_second_stage.set()

    threading.Thread(target=watch, daemon=True).start()
    try:
        assert in_second_stage.wait(timeout=300), "".join(seen)[-500:]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 130
    finally:
        proc.kill()


def test_cli_run_stopped_by_sigterm_keeps_what_it_computed(tmp_path):
    """kill / docker stop send SIGTERM: the run stops after its current chunk, exits 130 (cancelled)
    and writes its file with the rows recorded so far (here the deposit's), never a partial file."""
    spec = {**TINY, "protocol": [{"kind": "deposit"}, {"kind": "run", "steps": 10**9}],
            "outputs": {"plots": False}}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "term.h5"
    _stop_cli_run_in_its_second_stage([sys.executable, "-m", "engine.cli", "run", str(path), "-o", str(out)])
    summary, _, curves = read_summary(out)
    assert summary["status"] == "cancelled" and summary["stages"][0]["kind"] == "deposit"
    assert curves["stage"][0] == 0 and summary["settled_svf"] > 0
    assert not list(tmp_path.glob(".tmp-*"))


def test_cli_run_with_a_checkpoint_resumes_where_it_was_stopped(tmp_path):
    """``fibredem run --checkpoint PATH``: stopped by SIGTERM in its second stage, a run keeps the
    checkpoint its first stage saved; the same command resumes from it, ends bitwise where an
    uninterrupted run ends and removes the checkpoint. A checkpoint of another spec is refused with an
    error that names the option, and nothing runs."""
    fibre = {"centres": [[k * 18e-6, 0.0, 5e-4] for k in range(20)],
             "constraints": [{"spheres": [0], "clamp": True}]}
    spec = {"box": {"length": [1e-3, 1e-3, 1e-3], "periodic": [False, False, False]},
            "network": {"kind": "explicit", "fibres": [fibre]},
            "body": {"gravity": [0.0, 0.0, -9.81], "damping": 1e-7},
            "protocol": [{"kind": "run", "steps": 100_000}, {"kind": "run", "steps": 1_000_000}],
            "numerics": {"chunk_steps": 5000}, "outputs": {"plots": False}}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out, checkpoint = tmp_path / "cantilever.h5", tmp_path / "cantilever.ckpt.h5"
    command = [sys.executable, "-m", "engine.cli", "run", str(path), "-o", str(out), "--checkpoint",
               str(checkpoint)]
    _stop_cli_run_in_its_second_stage(command)
    assert read_summary(out)[0]["status"] == "cancelled"
    with h5py.File(checkpoint) as f:
        assert f.attrs["stage_index"] == 1
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**spec, "seed": 7}))
    refused = subprocess.run([sys.executable, "-m", "engine.cli", "run", str(other), "--checkpoint",
                              str(checkpoint)], cwd=ROOT, capture_output=True, text=True)
    assert refused.returncode == 2
    assert refused.stderr.startswith(f"--checkpoint: {checkpoint}: the checkpoint belongs to a different spec")
    resumed = subprocess.run(command + ["-q"], cwd=ROOT, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming from the checkpoint {checkpoint}" in resumed.stderr
    assert not checkpoint.exists() and not list(tmp_path.glob(".tmp-*"))
    whole = run_spec(Spec.model_validate(spec))
    summary, _, curves = read_summary(out)
    assert summary["status"] == "completed" and summary["steps"] == whole.sim.step == 1_100_000
    with h5py.File(out) as f:
        assert np.array_equal(read_state(f["state"])["particles/position"], whole.sim.particles.position)


@pytest.mark.parametrize("options, message", [
    (["--checkpoint", "{tmp}/spec.json/run.ckpt.h5"], "--checkpoint: cannot make the folder {tmp}/spec.json: "),
    (["-o", "{tmp}/spec.json/out.h5"], "-o: cannot make the folder {tmp}/spec.json: "),
    (["--checkpoint", "{tmp}/run.ckpt.h5", "--checkpoint-every-s", "-1"],
     "--checkpoint-every-s: must be a number of seconds >= 0 (got -1.0)"),
    (["--checkpoint", "{tmp}/out.h5", "-o", "{tmp}/out.h5"], "--checkpoint: must not be the result file (-o)"),
    (["--checkpoint", "{tmp}/spec.json"], "--checkpoint: {tmp}/spec.json: not a readable checkpoint"),
])
def test_cli_run_refuses_a_bad_output_or_checkpoint_option_before_it_runs(tmp_path, capsys, options, message):
    from engine.cli import main

    path = tmp_path / "spec.json"
    path.write_text(json.dumps({**TINY, "protocol": [{"kind": "deposit"}]}))
    tmp = str(tmp_path)
    assert main(["run", str(path)] + [o.format(tmp=tmp) for o in options]) == 2
    assert capsys.readouterr().err.startswith(message.format(tmp=tmp))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.json"]


def test_cli_run_without_an_output_says_that_nothing_is_saved(tmp_path, capsys):
    from engine.cli import main

    spec = json.loads((ROOT / "examples" / "cantilever.json").read_text())
    spec["protocol"] = [{"kind": "run", "steps": 10}]
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    assert main(["run", str(path), "-q"]) == 0
    assert "advice: no -o: the summary is printed at the end and nothing is saved" in capsys.readouterr().err
    assert main(["run", str(path), "-q", "-o", str(tmp_path / "out.h5")]) == 0
    assert "no -o" not in capsys.readouterr().err
    # Without -o a completed run's checkpoint is its only copy: it stays.
    checkpoint = tmp_path / "run.ckpt.h5"
    assert main(["run", str(path), "-q", "--checkpoint", str(checkpoint)]) == 0
    assert checkpoint.exists() and "the only copy without -o" in capsys.readouterr().err


@pytest.mark.parametrize("change, message", [
    ({"protocol": [{"kind": "compress", "target_svf": 0.2, "target_pressure": 100}]},
     "exactly one of target_svf, target_strain, target_pressure"),
    ({"network": {"kind": "generated", "fibres": {"length": {"kind": "fixed", "value": 0.2e-3}}},
      "box": {"length": [0.16e-3, 0.16e-3, 1e-3]}}, "shorter than 0.9 x the box"),
    ({"network": {"kind": "generated", "fibres": {"length": {"kind": "fixed", "value": -1.0}}}},
     "greater than 0"),
    ({"network": {"kind": "generated", "fibres": {"count": 10**6,
                                                    "length": {"kind": "fixed", "value": 0.1e-3}}},
      "numerics": {"max_spheres": 1000}}, "above numerics.max_spheres = 1000"),
    ({"protocol": [{"kind": "unload", "ke_ratio": 0.0}]}, r"protocol\.0\.unload\.ke_ratio\n.*greater than 0"),
    ({"network": {"kind": "result", "path": "out.h5", "rest_shape": "straight"}},
     r"network\.result\.rest_shape\n.*'kept' or 'current'"),
])
def test_bad_protocol_and_network_specs_are_refused(change, message):
    with pytest.raises(ValidationError, match=message):
        Spec.model_validate({**TINY, **change})


def test_a_checkpoint_of_an_earlier_build_without_the_fields_added_since_is_the_same_spec(tmp_path):
    """A job requeued across an upgrade resumes: its checkpoint's spec, written by a build that did not
    have a field added since (here network.numbering, 2026-12-15, and network.rest_shape, 2026-12-20,
    whose defaults are what every run did before), is the same spec. One that differs in a value, or
    has a field this build does not know, is refused."""
    from engine.results import CheckpointError, check_checkpoint

    def checkpoint_of(doc):
        path = tmp_path / f"ck{len(list(tmp_path.iterdir()))}.h5"
        with h5py.File(path, "w") as f:
            f.attrs["spec"] = json.dumps(doc)
        return path

    generated = Spec.model_validate(TINY)
    older = json.loads(generated.model_dump_json())
    del older["network"]["numbering"]
    check_checkpoint(checkpoint_of(older), generated)
    result = Spec.model_validate({**TINY, "network": {"kind": "result", "path": "out.h5"}})
    older = json.loads(result.model_dump_json())
    del older["network"]["rest_shape"]
    check_checkpoint(checkpoint_of(older), result)
    for other in ({**older, "seed": older["seed"] + 1},
                  {**older, "network": {**older["network"], "rest_shape": "current"}},
                  {**older, "network": {**older["network"], "smoothing": 1}}):
        with pytest.raises(CheckpointError, match="belongs to a different spec"):
            check_checkpoint(checkpoint_of(other), result)


def test_a_run_resumed_from_its_stage_checkpoint_matches_an_uninterrupted_run(tiny_run, tmp_path):
    """A job stopped after its first stage and started again from the checkpoint (as a redelivered
    worker task does) ends bitwise where the uninterrupted run ended (and said it loaded the
    checkpoint)."""
    spec, whole, _ = tiny_run
    checkpoint = tmp_path / "job.ckpt.h5"

    def stop_after_deposit(stage, fraction, message):
        return stage >= 1

    first = run_spec(spec, progress=stop_after_deposit, checkpoint=str(checkpoint))
    assert first.summary["status"] == "cancelled" and checkpoint.exists()
    said = []
    resumed = run_spec(spec, output=str(tmp_path / "resumed.h5"), checkpoint=str(checkpoint), plots=False,
                       activity=said.append)
    assert [m for m in said[2:] if m != COMPILING] == ["loading the checkpoint", "writing the result file resumed.h5"]
    assert resumed.summary["status"] == "completed"
    assert resumed.sim.step == whole.sim.step
    assert np.array_equal(resumed.sim.particles.position, whole.sim.particles.position)
    a, b = resumed.runner.recorder.columns(), whole.runner.recorder.columns()
    assert np.array_equal(a["pressure_top_pa"], b["pressure_top_pa"])


def test_a_run_resumed_from_a_mid_stage_checkpoint_matches_an_uninterrupted_run(tiny_run, tmp_path):
    """Checkpoints after every increment (period 0 s); the run is stopped inside the compression once
    a mid-stage checkpoint exists, then resumed: it ends bitwise where the uninterrupted run ended."""
    spec, whole, _ = tiny_run
    checkpoint = tmp_path / "mid.ckpt.h5"

    def counting(stage, fraction, message):
        if stage != 1 or message != "relaxing" or not checkpoint.exists():
            return False
        with h5py.File(checkpoint) as f:
            return json.loads(f.attrs["stage_state"]) is not None

    first = run_spec(spec, progress=counting, checkpoint=str(checkpoint), checkpoint_every_s=0.0)
    assert first.summary["status"] == "cancelled"
    with h5py.File(checkpoint) as f:
        state = json.loads(f.attrs["stage_state"])
        earlier_s = float(f.attrs["wall_clock_s"])
    assert state is not None and state["fraction"] > 0.0      # a mid-stage checkpoint
    reports = []
    resumed = run_spec(spec, checkpoint=str(checkpoint), plots=False,
                       progress=lambda stage, fraction, message: reports.append((stage, fraction, message)))
    assert resumed.summary["status"] == "completed"
    # Its wall clock and rate take in the first run's time to the checkpoint, as its steps do.
    assert 0.0 < earlier_s < first.summary["wall_clock_s"]
    assert resumed.runner.earlier_wall_clock_s == earlier_s < resumed.summary["wall_clock_s"]
    # So does each stage's: the deposit keeps the first run's seconds, and the compression's run from
    # where the first run began it, through both runs (more than the first run's part of it).
    clocks = [stage["wall_clock_s"] for stage in resumed.runner.stage_results]
    assert clocks[0] == first.runner.stage_results[0]["wall_clock_s"] > 0.0
    assert clocks[1] > earlier_s - state["first_wall_clock_s"] > 0.0
    assert [stage["wall_clock_s"] for stage in resumed.summary["stages"]] == clocks
    assert sum(clocks) <= resumed.summary["wall_clock_s"]
    assert resumed.summary["steps_computed"] == whole.sim.step
    # Its progress goes on from where the checkpoint left it, and never goes back.
    assert reports[0] == (1, state["fraction"], "compress resumed")
    compressing = [f for stage, f, _ in reports if stage == 1]
    assert compressing == sorted(compressing) and compressing[-1] == 1.0
    assert np.array_equal(resumed.sim.particles.position, whole.sim.particles.position)
    a, b = resumed.runner.recorder.columns(), whole.runner.recorder.columns()
    assert np.array_equal(a["pressure_top_pa"], b["pressure_top_pa"])
    assert [s["rows"] for s in resumed.runner.stage_results] == [s["rows"] for s in whole.runner.stage_results]
    # The levels its fraction reached before the checkpoint came with it (engine.progress).
    assert [s["progress_steps"] for s in resumed.runner.stage_results] == \
        [s["progress_steps"] for s in whole.runner.stage_results]


def test_a_suspended_run_checkpoints_at_its_next_increment_and_resumes_bitwise(tiny_run, tmp_path):
    """SUSPEND (a worker shutting down) inside the compression's first relaxation: the run goes on to
    the end of that increment, checkpoints there although no periodic checkpoint is due, stops
    without writing a result file, and a run started from that checkpoint ends bitwise where the
    uninterrupted run ended."""
    from engine.protocol import SUSPEND

    spec, whole, _ = tiny_run
    checkpoint = tmp_path / "suspend.ckpt.h5"
    asked = []

    def shut_down(stage, fraction, message):
        if stage == 1 and message == "relaxing":
            asked.append(message)
            return SUSPEND
        return False

    out = tmp_path / "suspended.h5"
    first = run_spec(spec, output=str(out), progress=shut_down, checkpoint=str(checkpoint),
                     checkpoint_every_s=1e9)
    assert first.summary["status"] == "suspended" and asked
    assert not out.exists() and not list(tmp_path.glob(".tmp-*"))
    with h5py.File(checkpoint) as f:
        state = json.loads(f.attrs["stage_state"])
        assert f.attrs["stage_index"] == 1 and state["increment"] == 1    # the end of its first increment
    assert 0 < first.sim.step < whole.sim.step
    resumed = run_spec(spec, checkpoint=str(checkpoint), plots=False)
    assert resumed.summary["status"] == "completed"
    assert np.array_equal(resumed.sim.particles.position, whole.sim.particles.position)
    a, b = resumed.runner.recorder.columns(), whole.runner.recorder.columns()
    assert np.array_equal(a["pressure_top_pa"], b["pressure_top_pa"])


def test_suspend_now_stops_at_once_and_resumes_from_the_last_checkpoint(tiny_run, tmp_path):
    """SUSPEND_NOW (the worker's grace period is over) stops after the current chunk; the run resumes
    from the last checkpoint it saved (here: the end of the deposit) and still ends bitwise."""
    from engine.protocol import SUSPEND_NOW

    spec, whole, _ = tiny_run
    checkpoint = tmp_path / "now.ckpt.h5"

    def now(stage, fraction, message):
        return SUSPEND_NOW if stage == 1 and message == "relaxing" else False

    first = run_spec(spec, progress=now, checkpoint=str(checkpoint), checkpoint_every_s=1e9)
    assert first.summary["status"] == "suspended"
    with h5py.File(checkpoint) as f:
        assert f.attrs["stage_index"] == 1 and json.loads(f.attrs["stage_state"]) is None
    resumed = run_spec(spec, checkpoint=str(checkpoint), plots=False)
    assert np.array_equal(resumed.sim.particles.position, whole.sim.particles.position)


@pytest.mark.parametrize("phase", ["fall", "settle"])
def test_a_deposit_resumed_from_a_mid_stage_checkpoint_matches_an_uninterrupted_run(tiny_run, tmp_path, phase):
    """A deposit checkpoints at its checks too (a thesis-size deposit takes hours): stopped in its fall
    or its settle once such a checkpoint exists, then resumed, the run ends bitwise where the
    uninterrupted run ended."""
    spec, whole, _ = tiny_run
    checkpoint = tmp_path / "deposit.ckpt.h5"

    def stop_in_phase(stage, fraction, message):
        if stage != 0 or not checkpoint.exists():
            return False
        with h5py.File(checkpoint) as f:
            state = json.loads(f.attrs["stage_state"])
        return state is not None and state["phase"] == phase

    first = run_spec(spec, progress=stop_in_phase, checkpoint=str(checkpoint), checkpoint_every_s=0.0)
    assert first.summary["status"] == "cancelled"
    with h5py.File(checkpoint) as f:
        assert json.loads(f.attrs["stage_state"])["phase"] == phase
    resumed = run_spec(spec, checkpoint=str(checkpoint), plots=False)
    assert resumed.summary["status"] == "completed"
    assert resumed.sim.step == whole.sim.step
    assert np.array_equal(resumed.sim.particles.position, whole.sim.particles.position)
    a, b = resumed.runner.recorder.columns(), whole.runner.recorder.columns()
    assert np.array_equal(a["pressure_top_pa"], b["pressure_top_pa"])
    # (The same stage outcome; the seconds it took are the machine's.)
    assert {**resumed.runner.stage_results[0], "wall_clock_s": None} == \
        {**whole.runner.stage_results[0], "wall_clock_s": None}


def test_result_files_get_the_mode_of_an_ordinary_file(tmp_path):
    """A result is written under a temporary name (mkstemp, mode 0600) and renamed; the renamed file
    must be readable as any file the user writes (0666 less the umask), not only by its owner."""
    import os
    import stat

    from engine.results import atomic_write

    previous = os.umask(0o022)
    try:
        out = tmp_path / "r.bin"
        atomic_write(str(out), lambda tmp: open(tmp, "wb").write(b"x"))
        assert stat.S_IMODE(out.stat().st_mode) == 0o644
        os.umask(0o077)
        atomic_write(str(out), lambda tmp: open(tmp, "wb").write(b"y"))
        assert stat.S_IMODE(out.stat().st_mode) == 0o600
    finally:
        os.umask(previous)


def test_a_stage_ke_ratio_replaces_the_numerics_one_for_that_stage_only(tiny_run, tmp_path):
    """A compress stage's own ke_ratio relaxes it exactly as the same global threshold would (rows
    bitwise equal), while the unload stage without one goes back to numerics.quasi_static.ke_ratio
    (fewer relaxation steps than under the strict global threshold). The rest test is off, so only
    the KE ratio ends a relaxation."""
    _, _, deposited = tiny_run
    base = {k: v for k, v in TINY.items() if k not in ("network", "protocol", "numerics")}
    base["network"] = {"kind": "result", "path": str(deposited)}
    base["outputs"] = {"snapshot_every": 0, "plots": False}
    compress = {"kind": "compress", "target_pressure": 3e4, "strain_increment": 0.02, "wall_speed": 0.5}
    unload = {"kind": "unload", "strain_increment": 0.005, "wall_speed": 0.5}
    qs = {"max_relax_steps": 20000, "rest_speed": 0.0}
    runs = {
        "global": {**base, "protocol": [compress, unload], "numerics": {"quasi_static": {**qs, "ke_ratio": 0.01}}},
        "stage": {**base, "protocol": [{**compress, "ke_ratio": 0.01}, unload],
                  "numerics": {"quasi_static": {**qs, "ke_ratio": 0.3}}},
    }
    cols = {}
    for name, doc in runs.items():
        out = tmp_path / f"{name}.h5"
        run_spec(Spec.model_validate(doc), output=str(out), plots=False)
        cols[name] = read_summary(out)[2]
    load = {n: c["stage"] == 0 for n, c in cols.items()}
    for column in ("step", "svf", "pressure_pa", "relax_steps"):
        assert np.array_equal(cols["global"][column][load["global"]], cols["stage"][column][load["stage"]]), column
    relax_unload = {n: c["relax_steps"][~load[n]].sum() for n, c in cols.items()}
    assert relax_unload["stage"] < relax_unload["global"], relax_unload
