"""A run's progress over its stages (engine.progress): equal shares with nothing known, and read by an
earlier run of the same spec. (The runs that record ``progress_steps`` are in test_protocol.py.)"""
import pytest

from engine import __version__ as VERSION
from engine.progress import (PROFILE_LEVELS, RunProgress, completed_levels, earlier_progress, record_levels,
                             record_levels_of_line, run_key, same_run)

PROTOCOL = [{"kind": "deposit", "max_steps": 100}, {"kind": "compress", "target_pressure": 5e3},
            {"kind": "unload"}]
SPEC = {"material": {"friction": 0.3}, "network": {"kind": "generated", "fibres": {"count": 60}},
        "protocol": PROTOCOL, "outputs": {"snapshot_every": 5, "plots": True}, "seed": 1}


def _levels(steps, at_half):
    """A stage's progress_steps whose fraction rose in a line to one half by ``at_half`` steps and then
    in a line to 1 at ``steps``."""
    half = PROFILE_LEVELS // 2
    return ([round(at_half * k / half) for k in range(1, half + 1)]
            + [round(at_half + (steps - at_half) * k / half) for k in range(1, half + 1)])


def _stages(steps, at_half):
    return [{"index": k, "kind": stage["kind"], "steps": n, "progress_steps": _levels(n, h)}
            for k, (stage, n, h) in enumerate(zip(PROTOCOL, steps, at_half))]


def test_with_nothing_known_every_stage_is_an_equal_share_taken_as_reported():
    progress = RunProgress(4)
    assert progress(0, 0.0) == 0.0
    assert progress(1, 0.5) == pytest.approx(0.375)
    assert progress(3, 1.0) == 1.0
    assert progress(2, 7.0) == pytest.approx(0.75)        # a fraction is held to [0, 1]
    assert not progress.learned


def test_an_earlier_run_gives_each_stage_its_steps_share_and_maps_its_fraction_onto_its_steps():
    """Steps 600, 300, 100: the stages are 0.6, 0.3 and 0.1 of the run. The deposit reached half its
    fraction at its 60th step (its fall is quick, its settle slow): a deposit at one half now is 60 of
    its 600 steps, so 0.06 of the run, where equal shares would say 1/6."""
    earlier = earlier_progress(SPEC, SPEC, _stages([600, 300, 100], [60, 150, 90]), VERSION)
    progress = RunProgress(3, earlier)
    assert progress.learned
    assert progress(0, 0.5) == pytest.approx(0.6 * 60 / 600)
    assert progress(0, 0.25) == pytest.approx(0.6 * 30 / 600)     # linear between levels
    assert progress(0, 1.0) == pytest.approx(0.6)
    assert progress(1, 0.0) == pytest.approx(0.6)
    assert progress(1, 0.75) == pytest.approx(0.6 + 0.3 * 225 / 300)
    assert progress(2, 0.5) == pytest.approx(0.9 + 0.1 * 0.9)
    assert progress(2, 1.0) == pytest.approx(1.0)
    values = [progress(stage, f / 40) for stage in range(3) for f in range(41)]
    assert values == sorted(values)                                # it never goes back


def test_a_stage_recorded_before_its_levels_were_kept_keeps_its_steps_share_and_its_fraction():
    stages = _stages([600, 300, 100], [60, 150, 90])
    del stages[0]["progress_steps"]
    stages[1]["progress_steps"] = stages[1]["progress_steps"][:5]       # malformed: too short
    progress = RunProgress(3, earlier_progress(SPEC, SPEC, stages, VERSION))
    assert progress(0, 0.5) == pytest.approx(0.3)
    assert progress(1, 0.5) == pytest.approx(0.6 + 0.15)
    assert progress(2, 0.5) == pytest.approx(0.9 + 0.1 * 0.9)


def test_only_a_run_of_the_same_spec_apart_from_its_outputs_is_the_same_run():
    """The same recipe at another seed or friction is another network, whose stages took 2-4x the
    steps (benchmarks/results/eta_demo.txt): read by one, the ETA came no closer. A run of the same
    spec is read only where this engine version made it."""
    assert same_run(SPEC, dict(SPEC, outputs={"snapshot_every": 0, "plots": False}))
    assert same_run(SPEC, {k: v for k, v in SPEC.items() if k != "outputs"})
    assert not same_run(SPEC, dict(SPEC, seed=2))
    assert not same_run(SPEC, dict(SPEC, material={"friction": 0.2}))
    assert not same_run(SPEC, dict(SPEC, network={"kind": "generated", "fibres": {"count": 61}}))
    assert not same_run(SPEC, {k: v for k, v in SPEC.items() if k != "seed"})
    assert not same_run(SPEC, None)
    stages = _stages([600, 300, 100], [60, 150, 90])
    assert earlier_progress(SPEC, dict(SPEC, outputs={}), stages, VERSION) is not None
    assert earlier_progress(SPEC, dict(SPEC, seed=2), stages, VERSION) is None
    # The same spec run by another engine version (or one that did not say) may have taken other steps.
    assert earlier_progress(SPEC, SPEC, stages, "0.0.9") is None
    assert earlier_progress(SPEC, SPEC, stages, None) is None


def test_a_spec_s_run_key_is_the_same_where_it_computes_the_same_run():
    """run_key (the catalog's column the worker finds earlier jobs by): a SHA-256 of the spec without
    its outputs, whatever the keys' order; another where same_run says another run."""
    key = run_key(SPEC)
    assert len(key) == 64 and int(key, 16) >= 0
    reordered = {k: SPEC[k] for k in reversed(list(SPEC))}
    reordered["material"] = {"friction": 0.3}
    assert run_key(reordered) == key == run_key(dict(SPEC, outputs={"plots": False}))
    assert run_key({k: v for k, v in SPEC.items() if k != "outputs"}) == key
    assert len({key, run_key(dict(SPEC, seed=2)), run_key(dict(SPEC, material={"friction": 0.2})),
                run_key(dict(SPEC, material={"friction": 0.3, "restitution": 0.5}))}) == 4
    with pytest.raises(TypeError, match="dict"):
        run_key(None)


@pytest.mark.parametrize("change", ["another protocol", "another kind", "a stage missing", "steps missing",
                                    "negative steps", "no steps at all", "out of order"])
def test_an_earlier_run_of_another_protocol_or_without_its_stages_tells_nothing(change):
    protocol, stages = [dict(s) for s in PROTOCOL], _stages([600, 300, 100], [60, 150, 90])
    if change == "another protocol":
        protocol[1]["target_pressure"] = 5e4
    elif change == "another kind":
        stages[2]["kind"] = "hold"
    elif change == "a stage missing":
        stages = stages[:2]
    elif change == "steps missing":
        del stages[1]["steps"]
    elif change == "negative steps":
        stages[1]["steps"] = -1
    elif change == "no steps at all":
        stages = [dict(s, steps=0, progress_steps=None) for s in stages]
    elif change == "out of order":
        stages[0]["index"], stages[1]["index"] = 1, 0
    assert earlier_progress(dict(SPEC, protocol=protocol), SPEC, stages, VERSION) is None


def test_a_stage_s_levels_are_the_steps_at_which_its_fraction_first_reached_each_twentieth():
    levels = []
    record_levels(levels, 0.0, 0)
    assert levels == []
    record_levels(levels, 0.12, 40)            # past 1/20 and 2/20 in one report
    assert levels == [40, 40]
    record_levels(levels, 0.12, 80)            # no new level: nothing recorded
    record_levels(levels, 0.15, 90)            # 3/20 exactly
    assert levels == [40, 40, 90]
    # A compression's last relaxation reports 1 only after its record is made: the levels it had not
    # reached fall at its end.
    assert completed_levels(levels, 500) == [40, 40, 90] + [500] * (PROFILE_LEVELS - 3)


def test_a_fraction_that_rises_in_a_line_records_each_level_at_the_step_the_line_reaches_it():
    """A run or hold stage reports after pieces whose length follows the machine's pace; its levels
    must not. Over 1000 steps from 0 to 1, level k/20 falls at step 50 k, reported in any pieces."""
    for pieces in ([1000], [7, 300, 693], [333, 333, 334], [1] * 1000):
        levels, done = [], 0
        for piece in pieces:
            done += piece
            record_levels_of_line(levels, 0.0, 1.0, 1000, done, 0)
        assert levels == [50 * k for k in range(1, PROFILE_LEVELS + 1)]
    # Begun 200 steps into the stage, from fraction 0.5: the levels above one half, 100 steps apart.
    levels = list(range(1, 11))
    record_levels_of_line(levels, 0.5, 1.0, 1000, 1000, 200)
    assert levels[10:] == [200 + 100 * k for k in range(1, 11)]
