"""Bond model against beam theory (closed forms cited in each test)."""
import math

import numpy as np
import pytest

import engine
from conftest import D, R, relax, section, straight_fibre


def _clamped_chain(n_bonds, damping_ratio=0.0, damping=0.0, angular_damping=0.0):
    material = engine.FibreMaterial(bond_damping_ratio=damping_ratio)
    scene = engine.Scene.from_fibres([straight_fibre(n_bonds + 1)], material=material, gravity=(0, 0, 0),
                                     damping=damping, angular_damping=angular_damping)
    scene.clamp([0])
    return scene


def _mass():
    return 1000.0 * 4 / 3 * math.pi * R**3


def test_axial_stiffness_of_a_chain():
    """Series springs: tip displacement u = F L / (E A) (rod in tension). Tolerance 1e-6 relative."""
    n = 10
    e, g, a, i_, j_ = section()
    scene = _clamped_chain(n, damping_ratio=1.0, damping=2e-4)
    force = 1e-6
    scene.apply_force([n], (force, 0.0, 0.0))
    sim = engine.Simulation(scene)
    relax(sim, tol=1e-12, probe=lambda s: s.particles.position[-1:, 0].copy())
    u = sim.particles.position[-1, 0] - n * D
    expected = force * n * D / (e * a)
    assert u == pytest.approx(expected, rel=1e-6)


def test_torsion_of_a_chain():
    """Torsion of a rod: twist angle phi = T L / (G J). Tolerance 1e-6 relative."""
    n = 10
    e, g, a, i_, j_ = section()
    scene = _clamped_chain(n, damping_ratio=1.0, angular_damping=1e-14)
    torque = 1e-12
    scene.apply_torque([n], (torque, 0.0, 0.0))
    sim = engine.Simulation(scene)
    relax(sim, tol=1e-12, probe=lambda s: s.particles.orientation[-1:].copy())
    q = sim.particles.orientation[-1]
    angle = 2 * math.atan2(q[1], q[0])
    assert angle == pytest.approx(torque * n * D / (g * j_), rel=1e-6)


def _cantilever_deflection(n):
    """Tip deflection of a clamped chain of n bonds under a transverse tip force, and Timoshenko's value
    w = F L^3 / (3 E I) + F L / (G A) (Timoshenko & Gere, Mechanics of Materials; shear factor 1 as in
    the bond's k_s = G A / l)."""
    e, g, a, i_, j_ = section()
    length = n * D
    force = 1e-9
    m = _mass()
    # Critically damp the first bending mode, omega_1 = 1.8751^2 sqrt(E I / (mu L^4)): the static answer
    # does not depend on damping.
    omega1 = 1.8751**2 * math.sqrt(e * i_ / (m / D * length**4))
    scene = _clamped_chain(n, damping_ratio=0.3, damping=2 * m * omega1)
    scene.apply_force([n], (0.0, 0.0, force))
    sim = engine.Simulation(scene)
    relax(sim, tol=1e-9, probe=lambda s: s.particles.position[-1:, 2].copy(), chunk=5000)
    return sim.particles.position[-1, 2], force * length**3 / (3 * e * i_) + force * length / (g * a)


def test_cantilever_tip_deflection_converges_to_timoshenko():
    """Within 1 % for N >= 10, error shrinking as N grows. The chain's bending part is a trapezoid rule
    over exact nodal rotations, so its error is -1/(4 N^2) of the bending deflection (derived in
    engine/bonds.py); checked too, to 5 % of that error."""
    e, g, a, i_, j_ = section()
    errors = {}
    for n in (5, 10, 20, 40):
        w, expected = _cantilever_deflection(n)
        errors[n] = w / expected - 1
        bending = 1e-9 * (n * D) ** 3 / (3 * e * i_)
        predicted = -bending / (4 * n * n) / expected
        assert errors[n] == pytest.approx(predicted, rel=0.05, abs=2e-5)
    for n in (10, 20, 40):
        assert abs(errors[n]) < 0.01
    assert abs(errors[5]) > abs(errors[10]) > abs(errors[20]) > abs(errors[40])


def test_cantilever_first_natural_frequency():
    """f_1 = 1.8751^2 / (2 pi) sqrt(E I / (mu L^4)) (Euler-Bernoulli cantilever) within 2 %.
    mu = m / D (one sphere per diameter); L = (N + 1/2) D: the clamped sphere's centre is the root and the
    free end carries the tip sphere's half diameter of fibre beyond its centre."""
    n = 40
    e, g, a, i_, j_ = section()
    m = _mass()
    scene = _clamped_chain(n)
    # Initial shape: the static deflection under a small tip load, then released.
    scene.apply_force([n], (0.0, 0.0, 1e-9))
    sim = engine.Simulation(scene)
    omega1 = 1.8751**2 * math.sqrt(e * i_ / (m / D * (n * D) ** 4))
    relaxed = engine.Scene.from_fibres([straight_fibre(n + 1)], gravity=(0, 0, 0),
                                       damping=2 * m * omega1, material=engine.FibreMaterial(bond_damping_ratio=0.3))
    relaxed.clamp([0])
    relaxed.apply_force([n], (0.0, 0.0, 1e-9))
    rsim = engine.Simulation(relaxed, dt=sim.dt)
    relax(rsim, tol=1e-9, probe=lambda s: s.particles.position[-1:, 2].copy(), chunk=5000)
    sim.particles.position[:] = rsim.particles.position
    sim.particles.orientation[:] = rsim.particles.orientation
    sim.constraints.applied_force[:] = 0.0
    tip = []
    times = []
    for _ in range(4000):
        sim.run(25)
        tip.append(sim.particles.position[-1, 2])
        times.append(sim.time)
    tip = np.array(tip) - np.mean(tip)
    times = np.array(times)
    crossings = []
    for k in range(1, len(tip)):
        if tip[k - 1] < 0 <= tip[k]:
            crossings.append(times[k - 1] + (times[k] - times[k - 1]) * -tip[k - 1] / (tip[k] - tip[k - 1]))
    period = np.mean(np.diff(crossings))
    length = (n + 0.5) * D
    expected = 1.8751**2 / (2 * math.pi) * math.sqrt(e * i_ / (m / D * length**4))
    assert 1 / period == pytest.approx(expected, rel=0.02)


def test_euler_buckling_of_a_clamped_column():
    """Clamped-free column, P_cr = pi^2 E I / (4 L^2) (Euler; Timoshenko & Gere, Theory of Elastic
    Stability, sec. 2.1). Below it, a lateral tip load H gives the tip deflection
    delta = H (tan(kL) - kL) / (P k), k = sqrt(P / E I); we fit the bending stiffness that reproduces the
    simulated delta at P = 0.9 P_cr and check the buckling load it implies within 3 %. Above P_cr
    (1.05 P_cr) the straight column must buckle (tip deflection past L/10)."""
    n = 20
    e, g, a, i_, j_ = section()
    length = n * D
    p_cr = math.pi**2 * e * i_ / (4 * length**2)
    m = _mass()
    omega1 = 1.8751**2 * math.sqrt(e * i_ / (m / D * length**4))

    def column(p, lateral, damping=2 * m * omega1):
        scene = engine.Scene.from_fibres([straight_fibre(n + 1, direction=(0, 0, 1))], gravity=(0, 0, 0),
                                         damping=damping,
                                         material=engine.FibreMaterial(bond_damping_ratio=0.3))
        scene.clamp([0])
        scene.apply_force([n], (lateral, 0.0, -p))
        return engine.Simulation(scene)

    h = 1e-4 * p_cr
    p = 0.9 * p_cr
    sim = column(p, h)
    relax(sim, tol=1e-9, probe=lambda s: s.particles.position[-1:, 0].copy(), chunk=5000)
    delta = sim.particles.position[-1, 0]

    def model(ei):
        k = math.sqrt(p / ei)
        return h * (math.tan(k * length) - k * length) / (p * k)

    lo, hi = 0.5 * e * i_, 2.0 * e * i_
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if math.sqrt(p / mid) * length >= math.pi / 2 or model(mid) > delta:
            lo = mid
        else:
            hi = mid
    p_cr_sim = math.pi**2 * lo / (4 * length**2)
    assert p_cr_sim == pytest.approx(p_cr, rel=0.03)

    sim = column(1.05 * p_cr, 1e-6 * p_cr, damping=0.2 * m * omega1)
    for _ in range(500):
        sim.run(2000)
        if abs(sim.particles.position[-1, 0]) > length / 10:
            break
    assert abs(sim.particles.position[-1, 0]) > length / 10


def test_curled_fibre_is_stress_free_and_bond_order_does_not_matter(rng):
    """The rest state is the initial geometry: a curled, twisted fibre carries no load at rest. Listing
    each bond's spheres the other way round gives the same loads (to rounding)."""
    # A helix (radius 3 D, rising 0.8 D per turn of 1 rad) with a random kink: curled, twisted, no self-contact.
    t = np.arange(13) * 0.3
    centres = np.stack([3 * D * np.cos(t), 3 * D * np.sin(t), 0.8 * D * t], axis=1)
    centres[7:] += rng.normal(size=3) * 0.2 * D
    for k in range(1, 13):  # respace to one diameter, keeping directions
        step = centres[k] - centres[k - 1]
        centres[k:] += step / np.linalg.norm(step) * D - step
    centres += 1e-4
    scene = engine.Scene.from_fibres([centres], gravity=(0, 0, 0))
    sim = engine.Simulation(scene)
    sim._initial_loads()
    assert sim.contacts() == 0
    # Rounding of k_n ~ 6e4 N/m times positions ~ 1e-4 m * 1e-16.
    assert np.abs(sim.particles.force).max() < 1e-14
    # Rounding: 1/2 k_n (1e-20 m)^2 ~ 3e-36 J per bond.
    assert sum(v for k, v in sim.energies().items() if k.startswith("bond")) < 1e-33

    def loads(pairs):
        s = engine.Scene.from_fibres([centres], gravity=(0, 0, 0))
        s.bond_pairs = pairs
        s.angular_velocity = np.zeros((13, 3))
        s.angular_velocity[5] = (3e3, -2e3, 1e3)
        s.velocity = np.zeros((13, 3))
        s.velocity[7] = (0.01, 0.02, -0.01)
        sim = engine.Simulation(s, dt=1e-9)
        sim.run(50)
        sim._initial_loads()
        return sim.particles.force.copy(), sim.particles.torque.copy()

    forward = scene.bond_pairs
    f1, t1 = loads(forward)
    f2, t2 = loads(forward[:, ::-1].copy())
    # Strains are differences of positions ~1e-4 m whose last bit is 1.4e-20 m: loads agree to
    # k_n x 100 ulp, not to the loads' own rounding.
    k_n = engine.bonds.section_stiffness(R, D, 4e9, 0.3)[0]
    ulp = np.spacing(np.abs(centres).max())
    assert np.abs(f1 - f2).max() < 100 * k_n * ulp
    assert np.abs(t1 - t2).max() < 100 * k_n * ulp * D


def test_bond_damping_does_not_depend_on_dt():
    """Bond dashpots are physical (c = 2 zeta sqrt(m_eff k)): the decay of a vibration over a fixed
    time is the same at dt and dt/2 (to the integrator's O(dt^2), here < 1 %)."""
    def decayed(dt):
        scene = _clamped_chain(10, damping_ratio=0.05)
        scene.velocity = np.zeros((11, 3))
        scene.velocity[10] = (0.0, 0.0, 0.05)
        sim = engine.Simulation(scene, dt=dt)
        e0 = sim.kinetic_energy()[0]
        steps = int(round(2e-5 / dt))
        sim.run(steps)
        e = sim.energies()
        return (e["kinetic_translational"] + e["kinetic_rotational"] + e["bond_normal"] + e["bond_shear"]
                + e["bond_twist"] + e["bond_bending"]) / e0

    probe = engine.Simulation(_clamped_chain(10, damping_ratio=0.05))
    dt = 0.4 * probe.critical_dt
    assert decayed(dt) == pytest.approx(decayed(dt / 2), rel=0.01)
    assert decayed(dt) < 0.9


@pytest.mark.parametrize("angle", [1e-7, 1e-3, 0.05, 0.1000, 0.10004, 0.1001, 0.3, 1.5])
def test_bond_strain_of_a_rotated_end_is_exact_on_both_sides_of_the_small_angle_series(angle):
    """One bond of length l along x, sphere j turned by ``angle`` about the bond axis (pure twist) or
    about y (bending). Closed forms of the model (module docstring), as the amplitude sqrt(2 E / k) of
    each mode's energy: twist a; bending a, with the chord tilted by a/2 in the mid frame, so shear
    l sin(a/2) and stretch l - l cos(a/2). Relative rotations below 0.1 rad (|sin(a/2)| < 0.05) go
    through the series of engine._quaternion.qlog and engine.bonds._bond_geometry, larger ones through
    atan2 and a square root: both must agree with the closed forms to 1e-12 relative, also at the switch (a = 0.10004), or to
    1e-15 rad (1e-15 l) absolute: a relative rotation is a difference of products of quaternion
    components of order one, so that much is rounding whatever the formula."""
    e, g, a_, i_, j_ = section()
    stiffness = {"bond_normal": e * a_ / D, "bond_shear": g * a_ / D, "bond_twist": g * j_ / D,
                 "bond_bending": e * i_ / D}
    half = 0.5 * angle
    for axis, expected, scale in (
        ((1.0, 0.0, 0.0), {"bond_twist": angle, "bond_bending": 0.0}, 1.0),
        ((0.0, 1.0, 0.0), {"bond_bending": angle, "bond_twist": 0.0}, 1.0),
        ((0.0, 1.0, 0.0), {"bond_shear": D * math.sin(half), "bond_normal": D - D * math.cos(half)}, D),
    ):
        scene = engine.Scene.from_fibres([straight_fibre(2)], gravity=(0, 0, 0))
        sim = engine.Simulation(scene)
        sim.particles.orientation[1] = (math.cos(half), *(math.sin(half) * c for c in axis))
        energies = sim.energies()
        for mode, amplitude in expected.items():
            measured = math.sqrt(2.0 * energies[mode] / stiffness[mode])
            assert measured == pytest.approx(amplitude, rel=1e-12, abs=1e-15 * scale), (axis, mode)


def test_a_scene_with_rest_lengths_takes_its_stiffness_and_rest_state_from_them():
    """A deformed network (an earlier result's final state) gives its bonds' rest lengths: stiffness
    k = E A / l_0 (thesis Appendix I) is of the rest length, and the stretch is measured from it, so a
    chain stretched by 1 % starts loaded (force k_n 0.01 l_0 on each end). A wrong count is refused."""
    stretched = np.array([[0.0, 0.0, 0.0], [1.01 * D, 0.0, 0.0]])
    scene = engine.Scene.from_fibres([stretched], diameter=D, gravity=(0.0, 0.0, 0.0))
    scene.bond_rest_length = np.array([D])
    sim = engine.Simulation(scene)
    k = engine.bonds.section_stiffness(R, D, scene.material.bond_modulus, scene.material.poisson_ratio)
    assert np.array_equal(sim.bonds.stiffness[0], k)
    sim.run(0)      # the loads of the initial state, no step
    # Pulled back towards each other: the force on sphere 1 is -k_n x 0.01 D along x.
    assert sim.particles.force[1, 0] == pytest.approx(-k[0] * 0.01 * D, rel=1e-9)
    assert sim.particles.force[0, 0] == pytest.approx(k[0] * 0.01 * D, rel=1e-9)
    scene.bond_rest_length = np.array([D, D])
    with pytest.raises(ValueError, match="bond_rest_length"):
        engine.Simulation(scene)


def _rest_state_by_python_loop(pairs, position, orientation, box_length, periodic):
    """The Python loop ``make_bonds`` ran until 2026-12-20 (7 s for the thesis' 327,000 bonds), kept as the
    reference of its compiled replacement: rest frames, rest lengths and images, bond by bond."""
    from engine._quaternion import qmul, vector_norm

    def frame_along(n):
        if n[2] < -1.0 + 1e-12:
            return np.array([0.0, 1.0, 0.0, 0.0])
        q = np.array([1.0 + n[2], -n[1], n[0], 0.0])
        return q / vector_norm(q)

    nb = pairs.shape[0]
    rest_qi, rest_qj, length0 = np.zeros((nb, 4)), np.zeros((nb, 4)), np.zeros(nb)
    image = np.zeros((nb, 3), dtype=np.int8)
    for b, (i, j) in enumerate(pairs):
        d = position[j] - position[i]
        for k in range(3):
            if periodic[k]:
                image[b, k] = -int(np.round(d[k] / box_length[k]))
                d[k] += image[b, k] * box_length[k]
        length = vector_norm(d)
        f0 = frame_along(d / length)
        rest_qi[b] = qmul(*(orientation[i] * np.array([1.0, -1.0, -1.0, -1.0])), *f0)
        rest_qj[b] = qmul(*(orientation[j] * np.array([1.0, -1.0, -1.0, -1.0])), *f0)
        length0[b] = length
    return rest_qi, rest_qj, length0, image


def test_the_compiled_rest_state_is_the_python_loop_it_replaced_to_the_last_bit(rng):
    """A result's run depends on the last bit of every rest length and frame: the compiled make_bonds
    gives exactly what the Python loop gave, on curled fibres across periodic boundaries, with random
    sphere orientations, bonds listed both ways and a bond pointing straight down (the frame's special
    case). Its geometry against the closed form: the rest frame turns e_z onto the bond's direction
    (R(q_i q_i0) e_z = d / |d|, to 1e-15), and the sphere lists hold every bond at both its ends."""
    from engine.bonds import make_bonds
    from engine.network import place_fibres
    from engine.spec import FibresSpec, ShapeSpec
    from engine._quaternion import qmatrix, qmul

    box = np.array([0.4e-3, 0.4e-3, 1e-3])
    fibres = place_fibres([30] * 40, D, box[:2], D, 40 * D, FibresSpec(orientation={"kind": "isotropic"}).orientation,
                          ShapeSpec(curl=0.2, kink_probability=0.1, kink_angle=0.8), rng)
    position = np.concatenate(fibres + [np.array([[1e-4, 1e-4, 5e-4], [1e-4, 1e-4, 5e-4 - D]])])
    pairs = np.array([(30 * f + s, 30 * f + s + 1) for f in range(40) for s in range(29)] + [(1200, 1201)])
    pairs[::7] = pairs[::7, ::-1]
    q = rng.normal(size=(position.shape[0], 4))
    q /= np.sqrt((q**2).sum(axis=1))[:, None]
    for periodic in ((1, 1, 0), (1, 1, 1), (0, 0, 0)):
        periodic = np.array(periodic, dtype=np.uint8)
        bonds = make_bonds(pairs, position, q, np.ones((len(pairs), 4)), box, periodic)
        for name, value in zip(("rest_qi", "rest_qj", "length0", "image"),
                               _rest_state_by_python_loop(pairs, position, q, box, periodic)):
            assert np.array_equal(getattr(bonds, name), value) and getattr(bonds, name).dtype == value.dtype, name
    for b in (0, 7, len(pairs) - 1):
        i, j = pairs[b]
        d = position[j] - position[i] + bonds.image[b] * box
        frame = qmatrix(*qmul(*q[i], *bonds.rest_qi[b]))
        assert np.allclose(np.array(frame).reshape(3, 3)[:, 2], d / np.linalg.norm(d), rtol=0, atol=1e-15)
    for s in (0, 15, 1201):
        listed = bonds.sphere_bond[bonds.sphere_start[s]:bonds.sphere_start[s + 1]]
        assert sorted(listed) == [b for b, (i, j) in enumerate(pairs) if s in (i, j)]


def test_a_bond_joining_a_sphere_to_itself_to_its_twin_or_to_no_sphere_is_refused():
    from engine.bonds import make_bonds

    position = np.array([[0.0, 0.0, 0.0], [D, 0.0, 0.0], [D, 0.0, 0.0]])
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    box, periodic = np.ones(3), np.zeros(3, dtype=np.uint8)
    for pairs, message in (([(0, 1), (1, 1)], "bond 1 joins sphere 1 to itself"),
                           ([(0, 1), (1, 2)], "bond 1 joins spheres 1 and 2 at the same position"),
                           ([(0, 3)], r"outside 0\.\.2"), ([(-1, 0)], r"outside 0\.\.2")):
        with pytest.raises(ValueError, match=message):
            make_bonds(np.array(pairs), position, q, np.zeros((len(pairs), 4)), box, periodic)


def test_every_bond_gets_the_stiffness_of_its_own_section_and_rest_length():
    """Simulation computes k once per distinct (radius, rest length) and hands it to every bond of that
    section: each bond's four stiffnesses are exactly section_stiffness of its own r and l_0 (thesis
    Appendix I), on fibres of two diameters with every segment a little different."""
    rng = np.random.default_rng(11)
    fibres = [np.cumsum(np.column_stack([d * (1 + 0.01 * rng.random(8)), np.zeros(8), np.zeros(8)]), axis=0)
              + [1e-4, 1e-4 + 4 * D * f, 1e-4] for f, d in enumerate((D, D, 0.8 * D))]
    scene = engine.Scene.from_fibres(fibres, gravity=(0, 0, 0))
    scene.radius[16:] = 0.4 * D
    sim = engine.Simulation(scene)
    mat = scene.material
    for b, (i, j) in enumerate(zip(sim.bonds.i, sim.bonds.j)):
        r = min(scene.radius[i], scene.radius[j])
        assert np.array_equal(sim.bonds.stiffness[b], engine.bonds.section_stiffness(
            r, sim.bonds.length0[b], mat.bond_modulus, mat.poisson_ratio)), b
