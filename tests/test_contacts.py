"""Hertz-Mindlin contacts and walls against closed forms."""
import math

import numpy as np
import pytest

import engine
from engine import integrator
from engine.contact_hertz_mindlin import effective_moduli
from conftest import D, R, relax

MASS = 1000.0 * 4 / 3 * math.pi * R**3


def _collision(speed, restitution, dt=None, radius_ratio=1.0):
    """Two free spheres (radii R and ``radius_ratio`` R) approaching head-on at relative speed ``speed``;
    returns (duration, peak overlap, measured restitution)."""
    gap = 0.02 * D
    r2 = radius_ratio * R
    centres = [np.array([[0.0, 0.0, 0.0]]), np.array([[R + r2 + gap, 0.0, 0.0]])]
    scene = engine.Scene.from_fibres(centres, gravity=(0, 0, 0),
                                     material=engine.FibreMaterial(restitution=restitution, friction=0.0))
    scene.radius[1] = r2
    scene.velocity = np.array([[speed / 2, 0, 0], [-speed / 2, 0, 0]])
    e_eff, _ = effective_moduli(1e9, 0.3, 1e9, 0.3)
    m2 = MASS * radius_ratio**3
    m_eff, r_eff = MASS * m2 / (MASS + m2), R * r2 / (R + r2)
    t_hertz = 2.868 * (m_eff**2 / (r_eff * e_eff**2 * speed)) ** 0.2
    sim = engine.Simulation(scene, dt=dt or t_hertz / 500)
    # Run up to first touch, then record overlap every step.
    sim.run(max(int(gap / speed / sim.dt) - 5, 0))
    overlaps, times = [], []
    while True:
        sim.run(1)
        x = sim.particles.position
        overlaps.append(R + r2 - (x[1, 0] - x[0, 0]))
        times.append(sim.time)
        if len(overlaps) > 10 and overlaps[-1] < 0 and max(overlaps) > 0:
            break
    overlaps = np.array(overlaps)
    times = np.array(times)
    inside = np.nonzero(overlaps > 0)[0]
    a, b = inside[0], inside[-1]
    # Touch and release instants by linear interpolation of the overlap's zero crossings.
    t_in = times[a - 1] + (times[a] - times[a - 1]) * -overlaps[a - 1] / (overlaps[a] - overlaps[a - 1])
    t_out = times[b] + (times[b + 1] - times[b]) * overlaps[b] / (overlaps[b] - overlaps[b + 1])
    v = sim.particles.velocity
    return t_out - t_in, overlaps.max(), (v[1, 0] - v[0, 0]) / speed, t_hertz, m_eff, r_eff, e_eff


@pytest.mark.parametrize("speed", [0.01, 0.1, 1.0])
def test_hertz_collision_duration_and_peak_overlap(speed):
    """Head-on elastic impact (Johnson 1985, Contact Mechanics, eq. 11.24-11.25):
    duration 2.868 (m*^2 / (R* E*^2 v))^(1/5), peak overlap (15 m* v^2 / (16 E* sqrt(R*)))^(2/5),
    both within 1 %; undamped restitution 1 +- 1e-3."""
    duration, peak, e, t_hertz, m_eff, r_eff, e_eff = _collision(speed, 1.0)
    assert duration == pytest.approx(t_hertz, rel=0.01)
    assert peak == pytest.approx((15 * m_eff * speed**2 / (16 * e_eff * math.sqrt(r_eff))) ** 0.4, rel=0.01)
    assert e == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("radius_ratio", [0.5, 2.0])
def test_unequal_spheres_collide_by_their_effective_radius_and_mass(radius_ratio):
    """Spheres of radii R and R/2 (or 2R), masses in the ratio of their volumes: the same closed forms
    (Johnson 1985, eq. 11.24-11.25) with R* = R1 R2 / (R1 + R2) and m* = m1 m2 / (m1 + m2), within 1 %.
    Such a scene takes the kernels' per-sphere radius and mass (not ``SphereConstants``), and the
    damped restitution still depends on the dashpot coefficient alone (2 %)."""
    duration, peak, e, t_hertz, m_eff, r_eff, e_eff = _collision(0.1, 1.0, radius_ratio=radius_ratio)
    assert duration == pytest.approx(t_hertz, rel=0.01)
    assert peak == pytest.approx((15 * m_eff * 0.1**2 / (16 * e_eff * math.sqrt(r_eff))) ** 0.4, rel=0.01)
    assert e == pytest.approx(1.0, abs=1e-3)
    assert _collision(0.1, 0.5, radius_ratio=radius_ratio)[2] == pytest.approx(0.5, rel=0.02)


@pytest.mark.parametrize("speed", [0.01, 0.1, 1.0])
@pytest.mark.parametrize("target", [0.3, 0.5, 0.9])
def test_damped_collision_restitution(speed, target):
    """The calibrated Tsuji-type dashpot gives the requested restitution within 2 %, at every speed."""
    duration, peak, e = _collision(speed, target)[:3]
    assert e == pytest.approx(target, rel=0.02)


@pytest.mark.parametrize("restitution", [0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 0.99])
def test_the_calibrated_dashpot_is_tsuji_s_published_damping_ratio(restitution):
    """Tsuji, Tanaka & Ishida (1992, Powder Technol. 71:239) give the Hertzian dashpot as
    eta = alpha(e) sqrt(m k) delta^(1/4), F = k delta^(3/2), for two spheres of mass m; Marshall (2009,
    J. Comput. Phys. 228:1541, Eq. 53) fits their alpha(e) as a polynomial (the one LAMMPS's ``damping
    tsuji`` uses). Ours, solved from the collision itself, is gamma = c sqrt(2 E* a m*) =
    c sqrt(3/2) sqrt(m* k delta^(1/2)) with m* = m / 2: alpha = c sqrt(3/4). The two agree within 3 %
    from e = 0.1 to 0.99 (measured 0.6 % below to 2.3 % above: the fit's own scatter)."""
    from engine.contact_hertz_mindlin import restitution_damping_coefficient

    e = restitution
    alpha = (1.2728 - 4.2783 * e + 11.087 * e**2 - 22.348 * e**3 + 27.467 * e**4 - 18.022 * e**5
             + 4.8218 * e**6)
    assert restitution_damping_coefficient(e) * math.sqrt(0.75) == pytest.approx(alpha, rel=0.03)


@pytest.mark.parametrize("restitution", [0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99])
def test_the_solved_dashpot_is_liggghts_s_closed_form(restitution):
    """LIGGGHTS-PUBLIC 3.8 (doc ``gran_model_hertz``) gives the Hertzian dashpot of this form as
    gamma = -2 sqrt(5/6) beta sqrt(S_n m*), beta = ln e / sqrt(ln^2 e + pi^2): c = 2 sqrt(5/6) |beta|.
    Ours is solved from the collision itself; the two agree within 1e-5 (measured 0.2e-6 to 1.3e-6,
    ours always the larger: the solve's own error), so a LIGGGHTS deck given our e has our dashpot."""
    from engine.contact_hertz_mindlin import restitution_damping_coefficient

    log_e = math.log(restitution)
    closed_form = 2.0 * math.sqrt(5.0 / 6.0) * abs(log_e) / math.sqrt(log_e**2 + math.pi**2)
    assert restitution_damping_coefficient(restitution) == pytest.approx(closed_form, rel=1e-5)


def _sphere_on_wall(gravity=-9.81, friction=0.3, restitution=0.3, fix_rotation=False):
    scene = engine.Scene.from_fibres([np.array([[0.0, 0.0, 0.999 * R]])], gravity=(0, 0, gravity),
                                     walls=[engine.Wall(friction=friction, restitution=restitution)],
                                     material=engine.FibreMaterial(restitution=restitution))
    if fix_rotation:
        scene.prescribe_angular_velocity([0], (0.0, 0.0, 0.0))
    return scene


def test_sphere_resting_on_a_wall_sits_at_the_hertz_static_overlap():
    """m g = 4/3 E* sqrt(R) delta^(3/2) (Hertz; sphere on a half-space, E* from the sphere's E_c, nu and
    the wall's E_w = 10 GPa). Within 1e-6 relative once settled."""
    g = 2e5
    scene = _sphere_on_wall(gravity=-g)
    sim = engine.Simulation(scene)
    relax(sim, tol=1e-13, probe=lambda s: s.particles.position[:, 2].copy())
    e_eff, _ = effective_moduli(1e9, 0.3, 10e9, 0.3)
    delta = (3 * MASS * g / (4 * e_eff * math.sqrt(R))) ** (2 / 3)
    assert R - sim.particles.position[0, 2] == pytest.approx(delta, rel=1e-6)
    assert sim.wall_forces()[0, 2] == pytest.approx(-MASS * g, rel=1e-9)


def test_spheres_of_two_sizes_rest_on_a_wall_at_their_own_hertz_overlap():
    """Two spheres far apart, radii R and R/2, each resting on the wall under its own weight: each at
    m g = 4/3 E* sqrt(R) delta^(3/2) for its own m and R (Hertz), within 1e-6 relative."""
    g = 2e5
    scene = engine.Scene.from_fibres([np.array([[0.0, 0.0, 0.999 * R]]), np.array([[8 * D, 0.0, 0.499 * R]])],
                                     gravity=(0, 0, -g), walls=[engine.Wall(friction=0.3, restitution=0.3)],
                                     material=engine.FibreMaterial(restitution=0.3))
    scene.radius[1] = 0.5 * R
    sim = engine.Simulation(scene)
    assert not integrator.sphere_constants(sim.particles).same
    relax(sim, tol=1e-13, probe=lambda s: s.particles.position[:, 2].copy())
    e_eff, _ = effective_moduli(1e9, 0.3, 10e9, 0.3)
    for sphere, radius in ((0, R), (1, 0.5 * R)):
        mass = 1000.0 * 4 / 3 * math.pi * radius**3
        delta = (3 * mass * g / (4 * e_eff * math.sqrt(radius))) ** (2 / 3)
        assert radius - sim.particles.position[sphere, 2] == pytest.approx(delta, rel=1e-6)


def test_a_stack_of_two_spheres_rests_at_the_hertz_overlaps_of_true_gravity():
    """At g = 9.81 m/s^2 the static overlaps are picometres, a millionth of the radius, where rounding
    and the dashpot could hold a sphere off its rest: a sphere on a sphere on the wall, released at
    zero overlap. The wall carries 2 m g at m g = 4/3 E* sqrt(R) delta^(3/2) with 2 m g and the
    wall's E* (6.08 pm); the sphere pair carries m g with the pair's E* and R* = R / 2 (7.19 pm)
    (Hertz). Both within 1e-6 relative once settled (measured 1.5e-9 and 2.4e-9), the wall's force 2 m g
    within 1e-9, and both spheres at rest (measured 8e-14 m/s, against 1.1e-5 m/s for a free fall
    through the overlap)."""
    g = 9.81
    scene = engine.Scene.from_fibres([np.array([[0.0, 0.0, R]]), np.array([[0.0, 0.0, 3 * R]])],
                                     gravity=(0, 0, -g), walls=[engine.Wall(friction=0.3, restitution=0.3)],
                                     material=engine.FibreMaterial(restitution=0.3))
    sim = engine.Simulation(scene)
    relax(sim, tol=1e-15, probe=lambda s: s.particles.position[:, 2].copy())
    wall_e, _ = effective_moduli(1e9, 0.3, 10e9, 0.3)
    pair_e, _ = effective_moduli(1e9, 0.3, 1e9, 0.3)
    wall_delta = (3 * 2 * MASS * g / (4 * wall_e * math.sqrt(R))) ** (2 / 3)
    pair_delta = (3 * MASS * g / (4 * pair_e * math.sqrt(R / 2))) ** (2 / 3)
    z = sim.particles.position[:, 2]
    assert R - z[0] == pytest.approx(wall_delta, rel=1e-6)
    assert 2 * R - (z[1] - z[0]) == pytest.approx(pair_delta, rel=1e-6)
    assert sim.wall_forces()[0, 2] == pytest.approx(-2 * MASS * g, rel=1e-9)
    assert np.abs(sim.particles.velocity).max() < 1e-10


@pytest.mark.parametrize("ratio, slides", [(0.98, False), (1.02, True)])
def test_sliding_starts_at_the_coulomb_limit(ratio, slides):
    """A sphere pressed on a wall (rotation held, so it cannot roll) and pushed tangentially sticks while
    F_t < mu F_n and slides once F_t > mu F_n (Coulomb): at 0.98 mu F_n it creeps less than 1e-3 R, at
    1.02 mu F_n it slides more than R."""
    g = 2e5
    scene = _sphere_on_wall(gravity=-g, fix_rotation=True)
    sim = engine.Simulation(scene)
    relax(sim, tol=1e-12, probe=lambda s: s.particles.position[:, 2].copy())
    x0 = sim.particles.position[0, 0]
    sim.constraints.applied_force[0, 0] = ratio * 0.3 * MASS * g
    sim.run(20000)
    moved = sim.particles.position[0, 0] - x0
    if slides:
        assert moved > R
    else:
        assert abs(moved) < 1e-3 * R


def test_contact_history_survives_pair_list_rebuilds():
    """A sticking contact keeps its tangential spring when the pair list is rebuilt: the settled
    tangential force (here 2e-7 N, held by friction 0.5 x 1e-5 N) is the same after a forced rebuild
    to 1e-9 relative. Without the history it would drop to the dashpot's share, about zero."""
    scene = engine.Scene.from_fibres([np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.999 * D]])],
                                     gravity=(0, 0, 0), damping=1e-5,
                                     material=engine.FibreMaterial(friction=0.5, restitution=0.3))
    scene.clamp([0])
    scene.apply_force([1], (2e-7, 0.0, -1e-5))
    scene.prescribe_angular_velocity([1], (0.0, 0.0, 0.0))
    sim = engine.Simulation(scene)
    relax(sim, tol=1e-12, probe=lambda s: s.particles.position.copy())
    before = sim.pairs.force_j[0].copy()
    assert before[0] == pytest.approx(-2e-7, rel=1e-6)
    sim._rebuild()
    sim.run(1)
    assert sim.pairs.force_j[0, 0] == pytest.approx(before[0], rel=1e-9)


@pytest.mark.parametrize("restitution", [0.1, 0.05, 0.01])
def test_low_restitutions_calibrate_in_finite_time(restitution):
    """Strong dashpots: the dimensionless collision used to creep back without ever separating, and the
    calibration never returned (a spec with restitution 0.1 hung). The calibrated dashpot reproduces the
    target rebound of the dimensionless Tsuji collision to 1e-9."""
    from engine.contact_hertz_mindlin import _rebound_speed, restitution_damping_coefficient
    c = restitution_damping_coefficient(restitution)
    assert _rebound_speed(c) == pytest.approx(restitution, abs=1e-9)
