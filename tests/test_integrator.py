"""Integrator, time step, guards, momentum, periodic boundaries."""
import math

import numpy as np
import pytest

import engine
from conftest import D, straight_fibre


def _two_fibres(frictionless=True, gravity=(0.0, 0.0, 0.0), restitution=1.0):
    """Fibre A (12 spheres, along x) vibrating and moving towards fibre B (12 spheres, along y) below it."""
    a = straight_fibre(12, start=(1e-4, 1.5e-4, 1.4e-4))
    b = straight_fibre(12, start=(1.5e-4, 1e-4, 1.4e-4 - 1.3 * D), direction=(0, 1, 0))
    material = engine.FibreMaterial(friction=0.0 if frictionless else 0.3, restitution=restitution)
    scene = engine.Scene.from_fibres([a, b], gravity=gravity, material=material,
                                     box=engine.Box(length=(4e-4, 4e-4, 4e-4)))
    v = np.zeros((24, 3))
    s = np.arange(12)
    v[:12, 2] = -0.3 - 0.2 * np.sin(math.pi * s / 11)  # falls and bends: hits B mid-span
    scene.velocity = v
    return scene


def _total_energy(sim):
    return sum(sim.energies().values())


def test_undamped_system_conserves_energy_over_1e5_steps():
    """Undamped, frictionless: bonds + Hertz contacts are conservative; total energy within 0.1 % over
    1e5 steps at the automatic dt (velocity Verlet is symplectic: bounded energy error)."""
    scene = _two_fibres()
    sim = engine.Simulation(scene)
    e0 = _total_energy(sim)
    worst = 0.0
    touched = 0
    for k in range(1000):
        sim.run(100)
        touched = max(touched, sim.contacts())
        if k % 10 == 9:
            worst = max(worst, abs(_total_energy(sim) - e0) / e0)
    assert sim.step == 100_000
    assert touched > 0, "the fibres must collide for this test to mean anything"
    assert worst < 1e-3


def test_guard_trips_above_the_critical_time_step():
    """At 1.2 x the critical step the same system blows up and the guard names step, sphere and cause."""
    scene = _two_fibres()
    probe = engine.Simulation(scene)
    sim = engine.Simulation(_two_fibres(), safety_factor=1.2)
    assert sim.dt == pytest.approx(1.2 * probe.critical_dt)
    with pytest.raises(engine.StabilityError) as err:
        sim.run(20000)
    assert err.value.step > 0 and 0 <= err.value.sphere < 24
    assert "time step" in str(err.value)
    # The hint that the start may be the cause comes with a guard at the first check only.
    assert ("check the starting positions" in str(err.value)) == (err.value.step <= sim.guard_every)


def test_a_guard_at_the_first_check_points_at_the_starting_positions_too():
    """Two fibres placed crossing with axes 2 um apart (their nearest spheres 12.9 um apart, overlapping
    by 0.57 radius, as an explicit scene's spheres may be placed)
    meet the contacts' whole stiffness at once: the guard trips at the first check, and since the
    time step is not the likelier cause there, its message says to check the starting positions."""
    a = straight_fibre(6, start=(1e-4, 1.5e-4, 1.4e-4))
    b = straight_fibre(6, start=(1.45e-4, 1.05e-4, 1.4e-4 + 2e-6), direction=(0, 1, 0))
    sim = engine.Simulation(engine.Scene.from_fibres([a, b], gravity=(0.0, 0.0, 0.0),
                                                     box=engine.Box(length=(4e-4, 4e-4, 4e-4))))
    with pytest.raises(engine.StabilityError) as err:
        sim.run(5000)
    assert err.value.step <= sim.guard_every and "overlap" in err.value.cause
    assert "check the starting positions too (spheres overlapping each other or a wall)" in str(err.value)


@pytest.mark.parametrize("zeta", [0.0, 0.2, 0.7])
def test_critical_time_step_is_conservative_and_tight(zeta):
    """A fibre with random velocities runs 5000 steps at 0.98 x the estimated critical dt and blows up
    at 1.1 x (the estimate is the damped chain's exact Verlet limit)."""
    def run(factor):
        scene = engine.Scene.from_fibres([straight_fibre(30)], gravity=(0, 0, 0),
                                         material=engine.FibreMaterial(bond_damping_ratio=zeta))
        rng = np.random.default_rng(3)
        scene.velocity = rng.normal(size=(30, 3)) * 1e-3
        scene.angular_velocity = rng.normal(size=(30, 3)) * 1e2
        sim = engine.Simulation(scene, safety_factor=factor)
        try:
            sim.run(5000)
        except engine.StabilityError:
            return False
        return True

    assert run(0.98)
    assert not run(1.1)


# The one-bond-at-a-time critical step that engine.timestep's batched code replaced on 2026-12-14 (as it
# was in engine/timestep.py until then): the reference the batched code must equal to the last bit, so
# that a rerun of a recorded result takes the same dt and the same steps.
def _reference_omega_max(mass, inertia, length, stiffness):
    """Highest angular frequency (rad/s) of an infinite chain of spheres (mass, inertia) joined by bonds
    of rest length ``length`` and stiffness ``[k_n, k_s, k_t, k_b]``."""
    k_n, k_s, k_t, k_b = stiffness
    omega2 = max(4.0 * k_n / mass, 4.0 * k_t / inertia)
    minv = np.diag([1.0 / math.sqrt(mass), 1.0 / math.sqrt(inertia)])
    for kappa in np.linspace(0.0, math.pi, 181):
        z = np.exp(1j * kappa)
        shear = np.array([z - 1.0, -length * (1.0 + z) / 2.0])
        bend = np.array([0.0, z - 1.0])
        k = k_s * np.outer(shear.conj(), shear) + k_b * np.outer(bend.conj(), bend)
        omega2 = max(omega2, float(np.linalg.eigvalsh(minv @ k @ minv).max()))
    return math.sqrt(omega2)


def _reference_bloch(length, coefficients, kappa):
    """4x4 Hermitian matrix per unit cell for per-mode coefficients [normal, shear, twist, bending] (springs
    or dashpots). DOFs: axial u, transverse w, rotation phi (bending plane), twist psi."""
    c_n, c_s, c_t, c_b = coefficients
    z = np.exp(1j * kappa)
    mat = np.zeros((4, 4), dtype=complex)
    axial = np.array([z - 1.0, 0, 0, 0])
    shear = np.array([0, z - 1.0, -length * (1.0 + z) / 2.0, 0])
    bend = np.array([0, 0, z - 1.0, 0])
    twist = np.array([0, 0, 0, z - 1.0])
    for c, a in ((c_n, axial), (c_s, shear), (c_b, bend), (c_t, twist)):
        mat += c * np.outer(a.conj(), a)
    return mat


def _reference_stable(kt, ct, dt):
    """Spectral radius <= 1 of the kick-drift-kick map with dashpots on the half-step velocity."""
    n = kt.shape[0]
    eye = np.eye(n)
    amp = np.block([[eye, eye], [-dt * dt * kt, eye - dt * ct - dt * dt * kt]])
    return np.abs(np.linalg.eigvals(amp)).max() <= 1.0 + 1e-9


def _reference_bond_step(mass, inertia, length, stiffness, bond_damping=(0.0, 0.0, 0.0, 0.0),
                         damping=0.0, angular_damping=0.0):
    """Largest stable Verlet step of an infinite straight chain with these bonds, dashpots
    ``bond_damping`` [c_n, c_s, c_t, c_b] and body damping gamma (N s/m), gamma_rot (N m s).

    Undamped this is 2 / omega_max; with damping the amplification matrix of the scheme is checked per
    Bloch wave number (the lagged-velocity dashpot lowers the limit as (2/omega)(sqrt(1+zeta^2) - zeta)
    for a single mode: Belytschko, Liu & Moran 2000, eq. 6.3.29).
    """
    omega = _reference_omega_max(mass, inertia, length, stiffness)
    undamped = 2.0 / omega
    if not any(bond_damping) and damping == 0.0 and angular_damping == 0.0:
        return undamped
    m_inv = np.diag([1.0 / mass, 1.0 / mass, 1.0 / inertia, 1.0 / inertia])
    body = np.diag([damping, damping, angular_damping, angular_damping])
    limit = undamped
    for kappa in np.linspace(0.0, math.pi, 61):
        kt = m_inv @ _reference_bloch(length, stiffness, kappa)
        ct = m_inv @ (_reference_bloch(length, bond_damping, kappa) + body)
        if _reference_stable(kt, ct, limit):
            continue
        lo, hi = 0.0, limit
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if _reference_stable(kt, ct, mid):
                lo = mid
            else:
                hi = mid
        limit = lo
    return limit


def test_the_batched_bond_step_is_the_per_bond_step_to_the_last_bit():
    """bond_critical_time_steps (one call for every distinct bond of a network) returns exactly what
    the one-bond code it replaced returns bond by bond: undamped, with body damping, and with dashpots
    strong enough that the damped chain's bisection runs; a recorded result's dt, and so its run, do
    not change with the batching. And an explicit network whose bonds all differ gets its critical
    step from the same per-bond minimum."""
    from engine.timestep import bond_critical_time_steps

    rng = np.random.default_rng(7)
    k = 24
    mass = 3.05e-12 * (1 + 0.5 * rng.random(k))
    inertia = 9.9e-23 * (1 + 0.5 * rng.random(k))
    length = D * (1 + 0.1 * rng.standard_normal(k))
    stiffness = np.column_stack([5e4 * (1 + rng.random(k)), 1.9e4 * (1 + rng.random(k)),
                                 1e-6 * (1 + rng.random(k)), 1e-6 * (1 + rng.random(k))])
    for dashpot_scale, body in ((0.0, (0.0, 0.0)), (0.0, (1.5e-7, 1e-18)), (3e-6, (3e-5, 3e-16))):
        dashpots = dashpot_scale * rng.random((k, 4)) * np.array([1.0, 1.0, 0.0, 1e-10])
        one_by_one = [_reference_bond_step(mass[b], inertia[b], length[b], tuple(stiffness[b]),
                                           tuple(dashpots[b]), *body) for b in range(k)]
        assert np.array_equal(bond_critical_time_steps(mass, inertia, length, stiffness, dashpots, *body),
                              one_by_one)
    # An explicit fibre with every segment a little different: one distinct bond each.
    centres = np.cumsum(np.column_stack([D * (1 + 0.01 * rng.random(20)), np.zeros(20), np.zeros(20)]), axis=0)
    scene = engine.Scene.from_fibres([centres + 1e-4], gravity=(0, 0, 0),
                                     material=engine.FibreMaterial(bond_damping_ratio=0.2))
    sim = engine.Simulation(scene)
    ps, bonds = sim.particles, sim.bonds
    # (Simulation keys the bonds by their rest length to 1e-15 m, so that bonds of one fibre share one.)
    per_bond = min(_reference_bond_step(
        min(ps.mass[i], ps.mass[j]), min(ps.inertia[i], ps.inertia[j]), round(bonds.length0[b], 15),
        tuple(bonds.stiffness[b]), tuple(sim.bond_damping[b]), sim.body.damping, sim.body.angular_damping)
        for b, (i, j) in enumerate(zip(bonds.i, bonds.j)))
    assert sim.critical_dt_limit == "bonds (chain modes)" and sim.critical_dt == per_bond


def test_a_dt_above_the_limit_is_refused_with_the_limit_named():
    scene = _two_fibres()
    critical = engine.Simulation(scene).critical_dt
    with pytest.raises(engine.TimeStepError, match=f"{critical:.4g}"):
        engine.Simulation(_two_fibres(), dt=1.01 * critical)
    assert engine.Simulation(_two_fibres(), dt=2e-9).dt == 2e-9  # the thesis' dt is allowed


def test_total_force_on_an_isolated_system_is_zero():
    """Newton's third law: the loads on an isolated system (bonds, contacts, no walls, no gravity) sum
    to zero to rounding, here 1e-12 of the largest sphere load."""
    sim = engine.Simulation(_two_fibres(frictionless=False, restitution=0.5))
    largest = 0.0
    for _ in range(30):
        sim.run(500)
        largest = max(largest, np.abs(sim.particles.force).max())
        assert np.abs(sim.total_force()).max() <= 1e-12 * largest
    assert sim.contacts() > 0 or largest > 0


def test_angular_momentum_of_an_isolated_system_is_conserved():
    """Bond couples and contact torques balance: total angular momentum sum(r x m v + I w) is constant to
    1e-9 relative over the collision."""
    sim = engine.Simulation(_two_fibres(frictionless=False, restitution=0.5))

    def momentum(s):
        ps = s.particles
        return (np.cross(ps.position, ps.mass[:, None] * ps.velocity).sum(axis=0)
                + (ps.inertia[:, None] * ps.angular_velocity).sum(axis=0))

    l0 = momentum(sim)
    scale = np.abs(l0).max()
    for _ in range(20):
        sim.run(1000)
        assert np.abs(momentum(sim) - l0).max() < 1e-9 * scale


def test_fibre_across_the_periodic_boundary_behaves_like_the_same_fibre_inside():
    """The same two touching fibres, once straddling the periodic x and y boundaries and once shifted
    inside the box, give the same positions (modulo the box) after 5000 steps, to 1e-12 m."""
    box = 4e-4

    def run(shift):
        a = straight_fibre(12, start=(box - 5 * D + shift, box - 0.2 * D + shift, 2e-4))
        b = straight_fibre(12, start=(box - D + shift, box - 6 * D + shift, 2e-4 - 0.98 * D),
                           direction=(0, 1, 0))
        scene = engine.Scene.from_fibres([a, b], gravity=(0, 0, -1e4), damping=1e-6,
                                         material=engine.FibreMaterial(restitution=0.5, friction=0.3),
                                         box=engine.Box(length=(box, box, 1.0), periodic=(True, True, False)),
                                         walls=[engine.Wall(origin=(0, 0, 1.7e-4))])
        scene.velocity = np.zeros((24, 3))
        scene.velocity[:12] = (0.05, 0.02, -0.3)
        sim = engine.Simulation(scene, dt=2e-9)
        touching = 0
        for _ in range(50):
            sim.run(100)
            touching = max(touching, sim.contacts())
        pos = sim.particles.position.copy()
        pos[:, :2] = np.mod(pos[:, :2] - shift, box)
        return pos, touching

    across, contacts = run(0.0)
    inside, _ = run(-0.3 * box)
    assert contacts > 0
    wrapped = np.abs(across - inside)
    wrapped[:, :2] = np.minimum(wrapped[:, :2], box - wrapped[:, :2])
    assert wrapped.max() < 1e-12


def test_a_box_too_small_for_the_minimum_image_is_refused():
    scene = engine.Scene.from_fibres([straight_fibre(2)], box=engine.Box((2 * D, 1.0, 1.0), (True, False, False)))
    with pytest.raises(ValueError, match=r"box.length\[0\]"):
        engine.Simulation(scene)


def test_an_empty_scene_runs():
    scene = engine.Scene.from_fibres([])
    sim = engine.Simulation(scene)
    assert sim.run(10) == 10


def test_engine_arrays_stay_under_one_kilobyte_per_sphere():
    """All arrays of a walled, frictional, periodic fibre scene: under 1 KB per sphere."""
    fibres = [straight_fibre(56, start=(1e-5, 2e-5 + k * 1.2 * D, 2e-5)) for k in range(10)]
    scene = engine.Scene.from_fibres(fibres, box=engine.Box((1.2e-3, 1.2e-3, 1.0), (True, True, False)),
                                     walls=[engine.Wall(), engine.Wall(origin=(0, 0, 1e-4), normal=(0, 0, -1))])
    sim = engine.Simulation(scene)
    assert sim.memory_bytes() / scene.n_spheres < 1024
