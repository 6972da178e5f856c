"""Bitwise reproducibility across thread counts and repeated runs, and compiled-out features."""
import math

import numba
import numpy as np
import pytest

import engine
from engine.network import random_fibres
from engine.runner import run_spec
from engine.spec import Spec

D = 18e-6


def _settling_mat(seed=7):
    rng = np.random.default_rng(seed)
    box = 0.3e-3
    fibres = random_fibres(20, 16, box, 0.6 * D, 3 * D, D, rng)
    scene = engine.Scene.from_fibres(
        fibres, material=engine.FibreMaterial(restitution=0.5, bond_damping_ratio=0.1),
        box=engine.Box((box, box, 1.0), (True, True, False)), walls=[engine.Wall()],
        gravity=(0.0, 0.0, -2e5), damping=3e-7)
    scene.velocity = np.zeros((scene.n_spheres, 3))
    scene.velocity[:, 2] = -2.0
    return engine.Simulation(scene, dt=2e-9)


def _run(threads):
    numba.set_num_threads(threads)
    try:
        sim = _settling_mat()
        sim.run(8000)
        return sim
    finally:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)


def test_results_are_bitwise_identical_on_1_and_2_threads_and_across_runs():
    """Per-bond and per-pair loads, then a per-sphere gather in fixed order: no thread-count-dependent
    sums. The scene has bonds, contacts with friction, a wall and periodic wrapping."""
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba sees one CPU: the 2-thread run is not possible on this machine")
    one = _run(1)
    two = _run(2)
    again = _run(2)
    assert one.contacts() > 0 and one.rebuilds > 0 and np.abs(one.wall_forces()).sum() > 0
    for field in ("position", "velocity", "orientation", "angular_velocity", "force", "torque"):
        a, b, c = (getattr(s.particles, field) for s in (one, two, again))
        assert np.array_equal(a, b), field
        assert np.array_equal(b, c), field
    assert np.array_equal(one.history, two.history)
    assert np.array_equal(one.wall_forces(), two.wall_forces())


def test_a_run_split_into_chunks_is_bitwise_the_same_as_one_chunk():
    """A chunk opens with the same kick-drift kernel that continues a step inside a chunk, so
    checkpoints at any chunk boundary resume exactly: 8000 steps in one chunk against chunks of 1, 7
    and 993 steps. (A fused full kick inside chunks would round differently: tried, this test fails.)"""
    whole = _settling_mat()
    whole.run(8000, chunk=8000)
    split = _settling_mat()
    split.run(1, chunk=1)
    split.run(7 * 143, chunk=7)
    split.run(8000 - 1 - 7 * 143, chunk=993)
    assert whole.contacts() > 0 and whole.rebuilds > 0
    for field in ("position", "velocity", "orientation", "angular_velocity", "force", "torque"):
        assert np.array_equal(getattr(whole.particles, field), getattr(split.particles, field)), field
    assert np.array_equal(whole.history, split.history)


def test_shared_sphere_constants_give_the_per_sphere_arithmetic_bit_for_bit(monkeypatch):
    """Where every sphere has one radius and mass (every scene a spec builds) the step kernels read
    them once (``integrator.SphereConstants``) instead of per sphere: the same values, so the same
    trajectory to the last bit as the per-sphere arrays give. Here the settling mat (bonds, friction,
    a wall, rebuilds) both ways."""
    from engine import integrator
    shared = _settling_mat()
    assert integrator.sphere_constants(shared.particles).same
    shared.run(8000)
    monkeypatch.setattr(integrator, "sphere_constants",
                        lambda ps: integrator.SphereConstants(False, 0.0, 0.0, 0.0, 0.0))
    per_sphere = _settling_mat()
    per_sphere.run(8000)
    assert shared.contacts() > 0 and shared.rebuilds > 0 and np.abs(shared.wall_forces()).sum() > 0
    for field in ("position", "velocity", "orientation", "angular_velocity", "force", "torque"):
        assert np.array_equal(getattr(shared.particles, field), getattr(per_sphere.particles, field)), field
    assert np.array_equal(shared.history, per_sphere.history)
    assert np.array_equal(shared.wall_forces(), per_sphere.wall_forces())


def test_a_state_written_before_the_reverse_load_slots_resumes_bitwise():
    """Checkpoints and result files written before 2026-12-15 hold the pair list with ``torque_j`` in
    pair order and no ``rev_slot``/``rev_load`` (engine.neighbors); they load, the slots derived from
    the reverse index, and the run goes on to the last bit as from today's state."""
    a = _settling_mat()
    a.run(4000)
    today = {k: np.array(v) for k, v in a.state().items()}
    assert a.contacts() > 0 and np.abs(today["pairs/rev_load"]).max() > 0.0
    older = {k: v for k, v in today.items() if k not in ("pairs/rev_slot", "pairs/rev_load")}
    older["pairs/torque_j"] = np.empty((today["pairs/i"].shape[0], 3))
    older["pairs/torque_j"][today["pairs/rev_pair"]] = today["pairs/rev_load"][:, 3:]
    # Today's state carries that older layout too, for an engine of before to load it.
    assert np.array_equal(today["pairs/torque_j"], older["pairs/torque_j"])
    assert all(f"pairs/{k}" in today for k in ("i", "j", "image", "start", "rev_start", "rev_pair", "force_j",
                                                "torque_i", "torque_j"))
    ends = []
    for state in (today, older):
        c = _settling_mat()
        c.load_state(state)
        assert np.array_equal(c.pairs.rev_slot, today["pairs/rev_slot"])
        assert np.array_equal(c.pairs.rev_load, today["pairs/rev_load"])
        c.run(4000)
        ends.append(c)
    a.run(4000)
    assert a.rebuilds > int(today["counters"][1])
    for c in ends:
        for field in ("position", "velocity", "angular_velocity", "force", "torque"):
            assert np.array_equal(getattr(c.particles, field), getattr(a.particles, field)), field


def test_parallel_kernels_keep_their_writes():
    """numba 0.68 drops writes made through a namedtuple attribute inside a parfor body (see
    engine/_jit.py); our kernels write from serial block workers. Every sphere of a falling mat must
    carry its load (gravity at least) after a step, on 2 threads."""
    numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
    try:
        sim = _settling_mat()
        sim.run(10)
    finally:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    assert np.abs(sim.particles.force[:, 2]).min() > 0.0
    assert np.abs(sim.bonds.force_j).max() > 0.0


def test_disabled_features_are_compiled_out():
    """Frictionless scenes carry no tangential history, wall-less scenes no wall arrays, and the step
    kernel is compiled for those None types (no per-pair branch on a flag)."""
    fibre = [np.arange(4)[:, None] * np.array([D, 0, 0])]
    frictionless = engine.Simulation(engine.Scene.from_fibres(
        fibre, material=engine.FibreMaterial(friction=0.0), gravity=(0, 0, 0)))
    assert frictionless.history is None and frictionless.walls is None
    assert frictionless.constraints is None and frictionless.bond_damping is None
    frictionless.run(5)
    from engine import integrator
    signatures = [str(s) for s in integrator.run_chunk.signatures]
    assert any("none" in s for s in signatures)


def test_pair_list_holds_every_touching_pair():
    """After a settling run with rebuilds and periodic wrapping, every pair of non-bonded spheres that
    touch (brute force, minimum image) is in the Verlet list."""
    sim = _settling_mat()
    sim.run(8000)
    ps = sim.particles
    box = sim.box_length
    x = ps.position
    d = x[None, :, :] - x[:, None, :]
    d[..., :2] -= box[:2] * np.round(d[..., :2] / box[:2])
    dist = np.sqrt((d**2).sum(axis=-1))
    bonded = set(map(tuple, np.sort(np.stack([sim.bonds.i, sim.bonds.j], axis=1), axis=1)))
    listed = set(zip(sim.pairs.i.tolist(), sim.pairs.j.tolist()))
    i, j = np.nonzero(np.triu(dist < 2 * ps.radius[0] + 0.5 * sim.skin, k=1))
    missing = [(a, b) for a, b in zip(i.tolist(), j.tolist()) if (a, b) not in bonded and (a, b) not in listed]
    assert sim.contacts() > 0
    assert missing == []
    # The reverse index and the slots the pair kernel writes j's loads to are each other's inverse,
    # and j's force in its slot is the pair's force on j.
    pairs = sim.pairs
    assert np.array_equal(pairs.rev_pair[pairs.rev_slot], np.arange(pairs.i.shape[0]))
    assert np.array_equal(pairs.j[pairs.rev_pair], np.repeat(np.arange(ps.position.shape[0]),
                                                             np.diff(pairs.rev_start)))
    assert np.array_equal(pairs.rev_load[pairs.rev_slot, :3], pairs.force_j)


def test_compiling_the_step_changes_nothing_and_leaves_nothing_for_the_run_to_compile():
    """``Simulation.compile_step`` (a run's set-up calls it so that a first run compiles before its
    first progress report) must not touch the state, and must compile the very kernels the run then
    calls: the run adds no signature to any of them. The run after it is bitwise the run without it."""
    from engine import integrator

    warmed, cold = _settling_mat(), _settling_mat()
    before = {k: np.array(v, copy=True) for k, v in warmed.state().items()}
    warmed.compile_step()
    after = warmed.state()
    assert before.keys() == after.keys()
    for name in before:
        assert np.array_equal(before[name], after[name]), name
    kernels = (integrator.run_chunk, integrator.compute_pair_forces, integrator.compute_bond_forces,
               integrator.gather_kick)
    compiled = [set(k.signatures) for k in kernels]
    assert all(compiled)
    warmed.run(3000)
    assert [set(k.signatures) for k in kernels] == compiled
    cold.run(3000)
    assert warmed.contacts() > 0
    assert np.array_equal(warmed.particles.position, cold.particles.position)
    assert np.array_equal(warmed.particles.velocity, cold.particles.velocity)
    # The deposit's fall gives a network without constraints carrier forces: another signature,
    # compiled beforehand where asked, the simulation's own constraints left as they were.
    n = warmed.particles.position.shape[0]
    warmed.compile_step(integrator.free_constraints(n))
    assert warmed.constraints is None
    compiled = [set(k.signatures) for k in kernels]
    warmed.constraints = integrator.free_constraints(n)
    warmed._loads_known = False
    warmed.run(200)
    assert [set(k.signatures) for k in kernels] == compiled


def _falling_fibre(speed, contact_modulus, steps):
    """A 4-sphere fibre just above a wall, launched at it (tests/test_stability.py's scene), one run
    stage in a single chunk of numerics.chunk_steps."""
    fibre = {"centres": [[1e-4 + k * D, 1e-4, 0.505 * D] for k in range(4)], "velocity": [0.0, 0.0, -speed]}
    return Spec.model_validate({
        "box": {"length": [4e-4, 4e-4, 4e-4]}, "material": {"contact_modulus": contact_modulus},
        "body": {"gravity": [0.0, 0.0, -9.81]}, "walls": [{}], "network": {"kind": "explicit", "fibres": [fibre]},
        "protocol": [{"kind": "run", "steps": steps}], "numerics": {"chunk_steps": 10**6},
        "outputs": {"plots": False}})


def test_a_chunk_longer_than_report_every_s_runs_in_pieces_with_the_same_numbers(monkeypatch):
    """engine.protocol's _advance runs a chunk that would outlast REPORT_EVERY_S in pieces, reporting
    after each (numerics.chunk_steps of a large network left a service job silent past stale_after_s,
    which took it for lost). With the limit at 0 s every piece is the guard's 100 steps: a run stage of
    3,000 steps in one chunk of 10**6 reports after 30 pieces instead of 2 (a first 100 steps measure
    the pace), and ends bitwise where the
    whole chunk does; a run the overlap guard stops (soft contacts at 20 m/s) stops at the same step
    with the same words, since the pieces end only where the guard checks anyway."""
    import engine.protocol

    def run(spec, report_every_s):
        monkeypatch.setattr(engine.protocol, "REPORT_EVERY_S", report_every_s)
        reports = []
        out = run_spec(spec, progress=lambda stage, fraction, message: reports.append(fraction))
        return out, reports

    spec = _falling_fibre(1.0, 1e9, 3000)
    whole, whole_reports = run(spec, math.inf)
    pieces, piece_reports = run(spec, 0.0)
    assert whole.summary["status"] == pieces.summary["status"] == "completed"
    # The stage reports at its start and end; between, one report per piece: the whole chunk's first
    # 100 steps (which measure the pace) and the rest, or 30 pieces of 100.
    assert len(whole_reports) == 2 + 2 and len(piece_reports) == 2 + 30, (whole_reports, len(piece_reports))
    assert np.array_equal(whole.sim.particles.position, pieces.sim.particles.position)
    assert np.array_equal(whole.sim.particles.velocity, pieces.sim.particles.velocity)
    soft = _falling_fibre(20.0, 1e5, 3000)
    whole, _ = run(soft, math.inf)
    pieces, _ = run(soft, 0.0)
    assert whole.summary["status"] == pieces.summary["status"] == "failed"
    assert whole.summary["reason"] == pieces.summary["reason"] and "overlap" in whole.summary["reason"]
    assert whole.summary["steps_computed"] == pieces.summary["steps_computed"]


def test_a_run_that_changes_its_thread_count_between_pieces_ends_bitwise_where_a_fixed_count_does(monkeypatch):
    """engine.thread_count.AdaptiveThreads switches numba's thread count between pieces of a run
    (run_spec(adaptive_threads=True)); the step's results do not depend on the count, so a run told to
    switch at every probe (probe_every_s 0, a margin no pace fails) ends bitwise where runs at 1 and at
    2 threads do, and leaves the count as it found it."""
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba sees one CPU: there is no second count to switch to")
    import engine.protocol
    import engine.runner
    from engine.thread_count import AdaptiveThreads

    monkeypatch.setattr(engine.protocol, "REPORT_EVERY_S", 0.0)      # pieces of the guard's 100 steps
    made = []

    def always_switching(most):
        made.append(AdaptiveThreads(most, probe_every_s=0.0, probe_s=0.0, margin=-1e9))
        return made[-1]

    monkeypatch.setattr(engine.runner, "AdaptiveThreads", always_switching)
    # 24 fibres of 12 spheres in 4 layers 0.02 D apart, the upper ones launched onto the lower: more
    # spheres and bonds than one BLOCK, so that 2 threads share the work.
    fibres = [{"centres": [[5e-5 + k * D, 5e-5 + 3 * (j % 6) * D, (0.52 + 1.02 * (j // 6)) * D]
                           for k in range(12)], "velocity": [0.0, 0.0, -0.2 * (j // 6)]} for j in range(24)]
    spec = Spec.model_validate({
        "box": {"length": [4e-4, 4e-4, 4e-4]}, "body": {"gravity": [0.0, 0.0, -2e5]}, "walls": [{}],
        "network": {"kind": "explicit", "fibres": fibres}, "protocol": [{"kind": "run", "steps": 3000}],
        "outputs": {"plots": False}})
    numba.set_num_threads(2)
    switching = run_spec(spec, adaptive_threads=True)
    assert numba.get_num_threads() == 2
    assert len(made) == 1 and len(made[0].switches) >= 10, made[0].switches
    assert {pair for pair in made[0].switches} == {(2, 1), (1, 2)}
    # ... and its summary says so: the count it was given, and each switch in order.
    assert switching.summary["adaptive_threads"] is True and switching.summary["numba_threads"] == 2
    assert switching.summary["thread_switches"] == [list(pair) for pair in made[0].switches]
    fixed = {}
    for threads in (1, 2):
        numba.set_num_threads(threads)
        try:
            fixed[threads] = run_spec(spec)
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    for threads in (1, 2):
        assert fixed[threads].summary["adaptive_threads"] is False
        assert fixed[threads].summary["numba_threads"] == threads and fixed[threads].summary["thread_switches"] == []
    for field in ("position", "velocity", "orientation", "angular_velocity"):
        for threads in (1, 2):
            assert np.array_equal(getattr(switching.sim.particles, field),
                                  getattr(fixed[threads].sim.particles, field)), (field, threads)
    assert switching.summary["steps"] == fixed[1].summary["steps"] == 3000
    assert switching.sim.particles.position.shape[0] == 288 and switching.sim.contacts() > 0
