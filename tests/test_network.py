"""Network generation and the analysis formulas, against closed forms."""
import math

import numpy as np
import pytest

from engine.analysis import (contacts_retrace, fibre_contacts, max_unforced_packing, orientation_scalars,
                             svf_around_fibres, svf_at_pressure, toll_contacts, unloaded_svf_change, van_wyk_fit)
from engine.neighbors import build_pairs
from engine.network import draw_lengths, fibre_directions, place_fibres, spheres_per_fibre
from engine.spec import FibresSpec, LognormalLength, NormalLength, ShapeSpec, TableLength

D = 18e-6


def test_length_distributions_have_the_requested_moments():
    """Sample moments of 20,000 draws within 2 % (standard error of the mean is 0.3 % here)."""
    rng = np.random.default_rng(0)
    for dist in (NormalLength(mean=1e-3, std=0.2e-3), LognormalLength(mean=1e-3, std=0.5e-3)):
        x = draw_lengths(dist, 20000, rng)
        assert x.mean() == pytest.approx(1e-3, rel=0.02)
        assert x.std() == pytest.approx(dist.std, rel=0.03)
    table = TableLength(lengths=[0.5e-3, 2e-3], weights=[3, 1])
    x = draw_lengths(table, 20000, rng)
    assert np.mean(x == 0.5e-3) == pytest.approx(0.75, abs=0.01)
    assert list(spheres_per_fibre([0.5e-3, 2e-3, 1e-6], D)) == [28, 111, 2]


def test_a_length_range_truncates_the_distribution_instead_of_piling_its_tails_at_the_ends():
    """Draws outside [min, max] are drawn again: the lengths follow the distribution conditioned on the
    range. Their mean is the truncated distribution's, in closed form (Johnson, Kotz & Balakrishnan,
    Continuous Univariate Distributions vol. 1, 2nd ed., Eq. 13.134 for the normal, and for the
    lognormal E[L; a < L < b] = exp(mu + s^2/2) [Phi((ln b - mu - s^2)/s) - Phi((ln a - mu - s^2)/s)],
    ch. 14), within 1 % (the standard error of 20,000 draws is under 0.3 % here); no draw sits at
    either end, where clipping put 6.4 % of examples/thesis_compression.json's fibres at its max; and
    the fraction of each distribution in its range is scipy's."""
    from scipy.stats import lognorm, norm

    from engine.network import length_fraction_in_range, mean_length

    rng = np.random.default_rng(1)
    Phi = norm.cdf
    normal = NormalLength(mean=1e-3, std=0.4e-3, min=0.5e-3, max=1.2e-3)
    a, b = (normal.min - normal.mean) / normal.std, (normal.max - normal.mean) / normal.std
    kept = Phi(b) - Phi(a)
    truncated_mean = normal.mean + normal.std * (norm.pdf(a) - norm.pdf(b)) / kept
    x = draw_lengths(normal, 20000, rng)
    assert x.min() > normal.min and x.max() < normal.max
    assert x.mean() == pytest.approx(truncated_mean, rel=0.01)
    assert mean_length(normal) == pytest.approx(truncated_mean, rel=1e-12)
    assert length_fraction_in_range(normal) == pytest.approx(kept, rel=1e-12)

    lognormal = LognormalLength(mean=0.8e-3, std=0.3e-3, min=0.2e-3, max=1.3e-3)     # thesis_compression.json
    s = math.sqrt(math.log(1 + (lognormal.std / lognormal.mean) ** 2))
    mu = math.log(lognormal.mean) - s * s / 2
    la, lb = math.log(lognormal.min), math.log(lognormal.max)
    kept = Phi((lb - mu) / s) - Phi((la - mu) / s)
    truncated_mean = math.exp(mu + s * s / 2) * (Phi((lb - mu - s * s) / s) - Phi((la - mu - s * s) / s)) / kept
    x = draw_lengths(lognormal, 20000, rng)
    assert x.min() > lognormal.min and x.max() < lognormal.max
    assert x.mean() == pytest.approx(truncated_mean, rel=0.01)
    assert mean_length(lognormal) == pytest.approx(truncated_mean, rel=1e-12)
    assert mean_length(LognormalLength(mean=0.8e-3, std=0.3e-3)) == pytest.approx(0.8e-3, rel=1e-3)  # barely cut
    scipy_kept = lognorm.cdf(lognormal.max, s, scale=math.exp(mu)) - lognorm.cdf(lognormal.min, s, scale=math.exp(mu))
    assert length_fraction_in_range(lognormal) == pytest.approx(scipy_kept, rel=1e-9)
    assert 1 - kept == pytest.approx(0.065, abs=0.005)       # what clipping had piled at the ends

    table = TableLength(lengths=[0.5e-3, 2e-3, 5e-3], weights=[3, 1, 1], max=3e-3)
    x = draw_lengths(table, 20000, rng)
    assert set(np.unique(x)) == {0.5e-3, 2e-3}
    assert np.mean(x == 0.5e-3) == pytest.approx(0.75, abs=0.01)
    assert length_fraction_in_range(table) == pytest.approx(0.8)
    assert mean_length(table) == pytest.approx((3 * 0.5e-3 + 2e-3) / 4)


def test_the_expected_spheres_per_fibre_is_the_mean_of_the_drawn_fibres_spheres():
    """engine.network.mean_spheres_per_fibre, E[max(round(L / D), 2)] of the truncated distribution
    (its probability summed over the length bins that round to each sphere count), against the mean
    of 200,000 drawn fibres' spheres: within 0.5 % (the standard error is under 0.1 % here). For fibres
    of 4-5 spheres the spheres of the mean length, which Spec.sphere_count used until 2026-12-22, are
    7 % short of the drawn mean; a fixed length and a table are exact."""
    from engine.network import mean_length, mean_spheres_per_fibre
    from engine.spec import FixedLength

    rng = np.random.default_rng(2)
    short = LognormalLength(mean=0.08e-3, std=0.02e-3, max=0.115e-3)
    cases = [short, LognormalLength(mean=0.8e-3, std=0.3e-3, min=0.2e-3, max=1.3e-3),
             NormalLength(mean=0.1e-3, std=0.05e-3, min=20e-6, max=0.2e-3)]     # the 2-sphere floor holds
    for distribution in cases:
        drawn = spheres_per_fibre(draw_lengths(distribution, 200_000, rng), D)
        assert mean_spheres_per_fibre(distribution, D) == pytest.approx(drawn.mean(), rel=0.005), distribution
    assert round(mean_length(short) / D) == 4 and mean_spheres_per_fibre(short, D) == pytest.approx(4.3, abs=0.05)
    assert mean_spheres_per_fibre(FixedLength(value=0.107e-3), D) == 6.0
    table = TableLength(lengths=[20e-6, 0.1e-3, 5e-3], weights=[1, 3, 1], min=10e-6, max=3e-3)
    assert mean_spheres_per_fibre(table, D) == pytest.approx((2 + 3 * 6) / 4)


def test_a_length_range_that_keeps_almost_none_of_its_distribution_is_refused():
    """Under MIN_LENGTH_FRACTION_IN_RANGE (1e-3) of the distribution in [min, max] (here a normal of
    mean 1 mm, std 0.1 mm kept between 1.4 and 2 mm: 3.2e-5) the range, not the distribution, would set
    the lengths, after over 1,000 draws a fibre: refused at the distribution, naming the fraction.
    A table with no entry in range, or none of weight, is refused at its lengths or weights."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=r"only 3.17e-05 of this normal distribution .* at least 0.001"):
        NormalLength(mean=1e-3, std=0.1e-3, min=1.4e-3, max=2e-3)
    with pytest.raises(ValidationError, match=r"lognormal distribution"):
        LognormalLength(mean=1e-3, std=0.1e-3, min=1.5e-3, max=2e-3)
    with pytest.raises(ValidationError, match=r"lengths: no entry lies within \[min, max\]"):
        TableLength(lengths=[5e-3, 6e-3], weights=[1, 1], max=3e-3)
    with pytest.raises(ValidationError, match=r"weights: the entries within \[min, max\] .* all weigh zero"):
        TableLength(lengths=[1e-3, 5e-3], weights=[0, 1], max=3e-3)
    NormalLength(mean=1e-3, std=0.0, min=0.5e-3, max=2e-3)      # a degenerate normal in range is taken


@pytest.mark.parametrize("orientation, f, g", [
    ({"kind": "isotropic"}, math.pi / 4, 0.5),
    ({"kind": "planar", "tilt": 0.0}, 2 / math.pi, 2 / math.pi),
])
def test_orientation_scalars_match_toll(orientation, f, g):
    """Toll (1993, Polym. Eng. Sci. 33:1214): f = pi/4, g = 1/2 for 3D random fibres; f = g = 2/pi for
    planar random. 1500 directions: sampling error ~1 %; tolerance 2 %."""
    spec = FibresSpec(orientation=orientation)
    from engine.network import first_direction
    rng = np.random.default_rng(1)
    p = np.array([first_direction(spec.orientation, rng) for _ in range(1500)])
    fm, gm = orientation_scalars(p)
    assert fm == pytest.approx(f, rel=0.02)
    assert gm == pytest.approx(g, rel=0.02)
    aligned = np.tile([1.0, 0.0, 0.0], (10, 1))
    assert orientation_scalars(aligned) == pytest.approx((0.0, 1.0))


def _numpy_walk(k, diameter, direction, shape, rng):
    """The sphere-by-sphere numpy walk that ``fibre_shape`` replaced (its draws in this order)."""
    def unit_normal_to(t):
        a = rng.normal(size=3)
        a -= (a @ t) * t
        return a / np.linalg.norm(a)

    def rotate(v, axis, angle):
        return (v * math.cos(angle) + np.cross(axis, v) * math.sin(angle)
                + axis * (axis @ v) * (1.0 - math.cos(angle)))

    t = direction / np.linalg.norm(direction)
    centres = np.zeros((k, 3))
    for s in range(1, k):
        if s > 1:
            turn = abs(rng.normal(0.0, shape.curl)) if shape.curl > 0.0 else 0.0
            if shape.kink_probability > 0.0 and rng.uniform() < shape.kink_probability:
                turn += shape.kink_angle
            if turn > 0.0:
                t = rotate(t, unit_normal_to(t), turn)
        centres[s] = centres[s - 1] + diameter * t
    return centres - centres.mean(axis=0)


@pytest.mark.parametrize("curl, kink_probability, kink_angle", [
    (0.0, 0.0, 0.0), (0.05, 0.0, 0.0), (0.4, 0.0, 0.0), (0.0, 0.2, 0.3), (0.1, 0.1, 0.5)])
def test_compiled_fibre_shape_is_the_numpy_walk_and_draws_the_same_stream(curl, kink_probability, kink_angle):
    """The compiled chain against the numpy walk it replaced, same seed: the same centres (to 1e-16 m,
    1e-11 D: bitwise where numpy's dot is fused, as on x86-64 with FMA) and the generator left in the
    same state, so every later draw (the fibre's offset, the next fibre) is the same; and each turn
    is the drawn angle between consecutive bonds."""
    from engine.network import fibre_shape, first_direction
    shape = ShapeSpec(curl=curl, kink_probability=kink_probability, kink_angle=kink_angle)
    orientation = FibresSpec(orientation={"kind": "planar", "tilt": 0.2}).orientation
    for k in (2, 3, 110):
        ours, walk = np.random.default_rng(7), np.random.default_rng(7)
        for _ in range(50):
            a = fibre_shape(k, D, first_direction(orientation, ours), shape, ours)
            b = _numpy_walk(k, D, first_direction(orientation, walk), shape, walk)
            np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-16)
            assert np.allclose(np.linalg.norm(np.diff(a, axis=0), axis=1), D, rtol=1e-12)
        assert ours.bit_generator.state == walk.bit_generator.state


def test_a_zero_curl_turn_keeps_the_walk_stream():
    """A curl draw of exactly 0 draws no axis in the walk; the one-call draw must not run ahead (the
    generator is forced to give a 0 by a curl whose product with the first draw underflows)."""
    from engine.network import fibre_shape
    shape = ShapeSpec(curl=5e-324, kink_probability=0.0, kink_angle=0.0)
    ours, walk = np.random.default_rng(3), np.random.default_rng(3)
    a = fibre_shape(40, D, np.array([1.0, 0.0, 0.0]), shape, ours)
    b = _numpy_walk(40, D, np.array([1.0, 0.0, 0.0]), shape, walk)
    np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-16)
    assert ours.bit_generator.state == walk.bit_generator.state


def _fused_norm_exactly(v):
    """The fused chain sqrt(fma(v_k, v_k, ... fma(v_1, v_1, v_0 v_0))) in exact rational arithmetic,
    each step rounded once to the nearest double (Fraction -> float rounds correctly; IEEE products
    and square roots are correctly rounded): what any conforming machine must give."""
    from fractions import Fraction
    s = float(v[0]) * float(v[0])
    for x in v[1:]:
        s = float(Fraction(float(x)) * Fraction(float(x)) + Fraction(s))
    return math.sqrt(s)


def test_vector_norm_is_the_fused_chain_to_the_last_bit():
    """engine._quaternion.vector_norm (the rest lengths, rest frames and first directions of every
    generated network) against the same chain in exact arithmetic: bitwise, for 3-, 4- and 7-vectors
    over 30 orders of magnitude, so it does not hang on which BLAS kernel a machine has."""
    from engine._quaternion import vector_norm
    rng = np.random.default_rng(11)
    for n in (3, 4, 7):
        for scale in (1e-15, 1e-5, 1.0, 1e15):
            for v in rng.normal(size=(300, n)) * scale:
                assert vector_norm(v) == _fused_norm_exactly(v)
    assert vector_norm(np.zeros(0)) == 0.0 and vector_norm(np.array([-3.0, 4.0, 0.0])) == 5.0


def test_networks_and_bond_rest_states_call_no_blas(monkeypatch):
    """Placing curled fibres in 3D and making their bonds must not reach numpy's BLAS-backed 1-D norm
    (its last bit depends on the machine's BLAS kernel, and a job requeued to another worker must
    give the same bits)."""
    from engine.bonds import make_bonds

    def blas(*args, **kwargs):
        raise AssertionError("np.linalg.norm (BLAS) called while building a network")

    rng = np.random.default_rng(5)
    shape = ShapeSpec(curl=0.2, kink_probability=0.1, kink_angle=0.8)
    box = (0.4e-3, 0.4e-3)
    monkeypatch.setattr(np.linalg, "norm", blas)
    for orientation in ({"kind": "isotropic"}, {"kind": "planar", "tilt": 0.2}):
        fibres = place_fibres([12] * 20, D, box, D, 20 * D, FibresSpec(orientation=orientation).orientation,
                              shape, rng)
        centres = np.concatenate(fibres)
        pairs = np.array([(12 * f + s, 12 * f + s + 1) for f in range(20) for s in range(11)])
        orientation_q = np.tile([1.0, 0.0, 0.0, 0.0], (centres.shape[0], 1))
        bonds = make_bonds(pairs, centres, orientation_q, np.ones((len(pairs), 4)),
                           np.array([box[0], box[1], 1.0]), np.array([1, 1, 0], dtype=np.uint8))
        assert np.allclose(bonds.length0, D, rtol=1e-12)


def _place_fibres_by_python_loop(sphere_counts, diameter, box_xy, z_min, z_max, orientation, shape, rng,
                                 clearance=1.05, max_tries=20000):
    """The placement that ``engine.network.place_fibres`` compiled (2026-12-21), kept as the reference:
    Python tries around the compiled chain and overlap tests, numpy's own draws (one call for a curled
    fibre's turns where it has no kinks), ``mean(axis=0)`` for the centroid."""
    from engine._quaternion import vector_norm
    from engine.network import _chain, _grid_add, _grid_clear, _HashGrid, _self_clear

    def first_direction():
        if orientation.kind == "isotropic":
            v = rng.normal(size=3)
            return v / vector_norm(v)
        angle = rng.uniform(0.0, math.pi)
        tilt = rng.normal(0.0, orientation.tilt) if orientation.tilt > 0.0 else 0.0
        return np.array([math.cos(angle) * math.cos(tilt), math.sin(angle) * math.cos(tilt), math.sin(tilt)])

    def turn_draws(k):
        turns, axes = np.zeros(k), np.zeros((k, 3))
        if k <= 2 or not (shape.curl > 0.0 or shape.kink_probability > 0.0):
            return turns, axes
        if shape.kink_probability == 0.0:
            state = rng.bit_generator.state
            z = rng.standard_normal(4 * (k - 2)).reshape(k - 2, 4)
            curl_turns = np.abs(shape.curl * z[:, 0])
            if np.all(curl_turns > 0.0):
                turns[2:], axes[2:] = curl_turns, z[:, 1:]
                return turns, axes
            rng.bit_generator.state = state
        for s in range(2, k):
            turn = abs(rng.normal(0.0, shape.curl)) if shape.curl > 0.0 else 0.0
            if shape.kink_probability > 0.0 and rng.uniform() < shape.kink_probability:
                turn += shape.kink_angle
            if turn > 0.0:
                axes[s] = rng.normal(size=3)
            turns[s] = turn
        return turns, axes

    def fibre_shape(k, direction):
        t = direction / vector_norm(np.asarray(direction, dtype=np.float64))
        centres = _chain(t, diameter, *turn_draws(k))
        return centres - centres.mean(axis=0)

    box_xy = np.asarray(box_xy, dtype=float)
    g = _HashGrid(box_xy, diameter, z_min, z_max, int(np.sum(sphere_counts)))
    limit2 = (clearance * diameter) ** 2
    fibres = []
    for f, k in enumerate(sphere_counts):
        for _ in range(max_tries):
            centres = fibre_shape(int(k), first_direction())
            lo, hi = centres[:, 2].min(), centres[:, 2].max()
            if hi - lo > z_max - z_min:
                continue
            offset = np.array([rng.uniform(0.0, box_xy[0]), rng.uniform(0.0, box_xy[1]),
                               rng.uniform(z_min - lo, z_max - hi)])
            spheres = centres + offset
            if not _grid_clear(spheres, limit2, g.points, g.head, g.next, g.box, g.cell, g.n, g.dz, g.z0) \
                    or not _self_clear(spheres, limit2, box_xy):
                continue
            g.count = _grid_add(spheres, g.points, g.head, g.next, g.cell, g.n, g.dz, g.z0, g.count)
            fibres.append(spheres)
            break
        else:
            raise ValueError(f"could not place fibre {f}")
    return fibres


@pytest.mark.parametrize("orientation, curl, kink_probability, layer_d, repeats", [
    ({"kind": "planar", "tilt": 0.2}, 0.05, 0.0, 24, 30),  # the thesis examples' fibres
    ({"kind": "planar", "tilt": 0.0}, 0.0, 0.0, 6, 12),    # straight, in the plane: no turn or tilt draws
    ({"kind": "isotropic"}, 0.2, 0.1, 50, 30),             # curled and kinked, some too tall for the layer
    ({"kind": "planar", "tilt": 0.3}, 0.0, 0.3, 30, 30),   # kinks only
])
def test_the_compiled_placement_is_the_python_loop_it_replaced_to_the_last_bit(orientation, curl,
                                                                               kink_probability, layer_d,
                                                                               repeats):
    """Every generated network of a recorded run must come out as it did: the compiled tries against the
    Python loop they replaced, same seed, fibres of 2-90 spheres at SVF 0.01-0.035 (1.8-23 overlap
    tests a fibre; tries refused for overlap with others, with themselves, or as taller than the layer): the same
    centres to the last bit, fibre by fibre, and the generator left in the same state, so the draws
    after the placement are the same too."""
    shape = ShapeSpec(curl=curl, kink_probability=kink_probability, kink_angle=0.8)
    spec = FibresSpec(orientation=orientation).orientation
    counts = np.array([2, 3, 30, 90, 7, 55] * repeats)
    box = (1.7e-3, 1.6e-3)
    ours, loop = np.random.default_rng(42), np.random.default_rng(42)
    a = place_fibres(counts, D, box, D, layer_d * D, spec, shape, ours)
    b = _place_fibres_by_python_loop(counts, D, box, D, layer_d * D, spec, shape, loop)
    assert len(a) == len(b) == len(counts)
    for f, (x, y) in enumerate(zip(a, b)):
        assert x.shape == (counts[f], 3) and np.array_equal(x, y), f
    assert ours.bit_generator.state == loop.bit_generator.state
    assert ours.uniform() == loop.uniform()


def test_a_layer_too_dense_for_the_fibres_is_refused_naming_the_fibre():
    """Four fibres of 30 spheres cannot lie apart in a 0.2 mm x 0.2 mm layer one diameter thick."""
    shape = ShapeSpec()
    spec = FibresSpec(orientation={"kind": "planar", "tilt": 0.0}).orientation
    with pytest.raises(ValueError, match=r"could not place fibre \d+ of 30 spheres without overlap in 200 "
                                         r"tries: the spawn layer .* is too dense"):
        place_fibres([30] * 40, D, (0.2e-3, 0.2e-3), D, D, spec, shape, np.random.default_rng(0),
                     max_tries=200)


def test_a_sparse_network_in_a_wide_box_is_placed_in_a_grid_its_spheres_fill():
    """The placement grid had cells of D over the whole box: for 60 fibres of 12 spheres in a 1 m box,
    55,555^2 x 5 cells, a 115 GiB allocation that failed (2026-12-25). Above MAX_PLACEMENT_CELLS it
    is coarsened to a few cells a sphere; the fibres placed still keep the clearance (1.05 D) from
    each other and their bond length. Within the budget the grid keeps its cells of D."""
    from engine.network import MAX_PLACEMENT_CELLS, _HashGrid

    wide = _HashGrid((1.0, 1.0), D, D, 3 * D, 720)
    assert wide.head.size <= MAX_PLACEMENT_CELLS and np.all(wide.cell >= D)
    thesis = _HashGrid((1e-2, 1e-2), D, D, 24 * D, 330_000)      # the thesis' 1 cm^2 network
    assert np.array_equal(thesis.n, [555, 555]) and thesis.head.size <= MAX_PLACEMENT_CELLS
    shape = ShapeSpec(curl=0.2, kink_probability=0.1, kink_angle=0.8)
    spec = FibresSpec(orientation={"kind": "planar", "tilt": 0.2})
    box = (1.0, 1.0)
    fibres = place_fibres([12] * 60, D, box, D, 3 * D, spec.orientation, shape, np.random.default_rng(5))
    centres = np.concatenate(fibres)
    fid, idx = np.repeat(np.arange(60), 12), np.tile(np.arange(12), 60)
    d = centres[:, None, :] - centres[None, :, :]
    d[..., :2] -= np.asarray(box) * np.round(d[..., :2] / np.asarray(box))
    r = np.sqrt((d**2).sum(-1))
    neighbour = (fid[:, None] == fid[None, :]) & (np.abs(idx[:, None] - idx[None, :]) <= 1)
    assert r[~neighbour].min() >= 1.05 * D * (1 - 1e-12)
    for f in fibres:
        assert np.allclose(np.linalg.norm(np.diff(f, axis=0), axis=1), D, rtol=1e-9)


def test_placed_fibres_do_not_overlap_and_keep_their_bond_length():
    rng = np.random.default_rng(2)
    shape = ShapeSpec(curl=0.2, kink_probability=0.1, kink_angle=0.8)
    spec = FibresSpec(orientation={"kind": "planar", "tilt": 0.2})
    box = (0.4e-3, 0.4e-3)
    fibres = place_fibres([12] * 80, D, box, D, 10 * D, spec.orientation, shape, rng)
    centres = np.concatenate(fibres)
    fid = np.repeat(np.arange(80), 12)
    d = centres[:, None, :] - centres[None, :, :]
    d[..., :2] -= np.asarray(box) * np.round(d[..., :2] / np.asarray(box))
    r = np.sqrt((d**2).sum(-1))
    idx = np.tile(np.arange(12), 80)
    neighbour = (fid[:, None] == fid[None, :]) & (np.abs(idx[:, None] - idx[None, :]) <= 1)
    assert r[~neighbour].min() >= 1.05 * D * (1 - 1e-12)
    for f in fibres:
        assert np.allclose(np.linalg.norm(np.diff(f, axis=0), axis=1), D, rtol=1e-12)
        assert f[:, 2].min() >= D - 1e-12 and f[:, 2].max() <= 10 * D + 1e-12


def test_van_wyk_fit_recovers_its_parameters():
    """Synthetic P = k (phi^n - phi0^n) with k = 2e7 Pa, n = 3.2, phi0 = 0.05: recovered to 1e-4."""
    phi = np.linspace(0.07, 0.3, 25)
    p = 2e7 * (phi**3.2 - 0.05**3.2)
    fit = van_wyk_fit(phi, p, p_min=0.0)
    assert fit["n"] == pytest.approx(3.2, rel=1e-4)
    assert fit["phi0"] == pytest.approx(0.05, rel=1e-4)
    assert fit["k_pa"] == pytest.approx(2e7, rel=1e-3)
    assert fit["r2"] > 0.999999


def test_svf_at_pressure_interpolates_in_log_pressure():
    phi = np.array([0.05, 0.06, 0.07])
    p = np.array([10.0, 1000.0, 1e5])
    assert svf_at_pressure(phi, p, 100.0) == pytest.approx(0.055, rel=1e-12)
    assert math.isnan(svf_at_pressure(phi, p, 1e6))
    # a rise that holds: the sustained reading is the first one
    assert svf_at_pressure(phi, p, 100.0, sustained=True) == pytest.approx(0.055, rel=1e-12)


def test_sustained_svf_at_pressure_skips_a_spike():
    """A loading that carries 400 Pa on a few standing fibres, falls to 10 Pa when they fold, and then
    rises through 100 Pa for good between SVF 0.08 (10 Pa) and 0.09 (1000 Pa): the first reading is on
    the spike's rise (from 0.05 at 10 Pa to 0.06 at 400 Pa, log-interpolated: 0.05 + 0.01 ln 10 /
    ln 40), the sustained one on the mat's (0.085); a curve that ends below the target has none."""
    phi = np.array([0.05, 0.06, 0.07, 0.08, 0.09, 0.10])
    p = np.array([10.0, 400.0, 10.0, 10.0, 1000.0, 5000.0])
    assert svf_at_pressure(phi, p, 100.0) == pytest.approx(0.05 + 0.01 * math.log(10) / math.log(40), rel=1e-12)
    assert svf_at_pressure(phi, p, 100.0, sustained=True) == pytest.approx(0.085, rel=1e-12)
    assert math.isnan(svf_at_pressure(phi[:4], p[:4], 100.0, sustained=True))
    assert svf_at_pressure(phi[4:], p[4:], 100.0, sustained=True) == pytest.approx(0.09)   # from the first row


def test_contacts_retrace_compares_unloading_with_loading_at_the_same_svf():
    """Loading contacts linear in SVF, N = 100 phi; unloading rows at SVFs between loading rows, 10 %
    fewer contacts: every kept row reads -0.1 to rounding. Rows below p_min, and an SVF outside the
    loading curve (no extrapolation), are left out."""
    load_phi = np.array([0.10, 0.11, 0.12, 0.13])
    load_n = 100.0 * load_phi
    unload_phi = np.array([0.125, 0.115, 0.105, 0.095, 0.101])
    unload_n = 0.9 * 100.0 * unload_phi
    unload_p = np.array([5e3, 1e3, 100.0, 50.0, 5.0])
    out = contacts_retrace(load_phi, load_n, unload_phi, unload_n, unload_p, p_min=10.0)
    np.testing.assert_allclose(out["svf"], [0.125, 0.115, 0.105])
    np.testing.assert_allclose(out["relative_difference"], -0.1, rtol=1e-12)
    assert out["rms"] == pytest.approx(0.1, rel=1e-12) and out["max_abs"] == pytest.approx(0.1, rel=1e-12)
    same = contacts_retrace(load_phi, load_n, load_phi[::-1], load_n[::-1], np.full(4, 1e3))
    assert same["rms"] == 0.0 and same["svf"].size == 4
    assert math.isnan(contacts_retrace(load_phi, load_n, unload_phi, unload_n, unload_p, p_min=1e4)["rms"])


def test_unloaded_svf_change_is_relative_to_the_previous_loading():
    assert unloaded_svf_change([0.1, 0.103, 0.103]) == pytest.approx([0.03, 0.0], abs=1e-12)
    assert math.isnan(unloaded_svf_change([0.1, None])[0]) and unloaded_svf_change([0.1]) == []


def test_summary_carries_the_cycle_checks_of_each_unloading():
    """summarize() on synthetic rows of deposit, loading (N = 100 phi, P = 10^(1 + 40 (phi - 0.1)) Pa),
    unloading with 5 % fewer contacts (2 % more touching sphere pairs), second loading shifted by
    +0.002 in SVF: the unload stage reads -5 % (+2 % on the pairs) on every row above 10 Pa, and the unloaded SVF (at 0.1 kPa, 0.125) changes by 0.002 / 0.125;
    the bulk SVF is read at the same pressure."""
    from engine.analysis import summarize
    from engine.protocol import ROW_FIELDS

    load = np.linspace(0.1, 0.13, 7)
    phi = np.concatenate([[0.09], load, load[::-1][1:], load + 0.002])
    stage = np.concatenate([[0], np.full(7, 1), np.full(6, 2), np.full(7, 3)])
    pressure = 10.0 ** (1.0 + 40.0 * (phi - 0.1))
    pressure[stage == 3] = 10.0 ** (1.0 + 40.0 * (phi[stage == 3] - 0.102))
    contacts = 100.0 * phi * np.where(stage == 2, 0.95, 1.0)
    pairs = 150.0 * phi * np.where(stage == 2, 1.02, 1.0)     # the particle count: 2 % more on unloading
    columns = {k: np.zeros(phi.size) for k in ROW_FIELDS}
    columns.update(stage=stage.astype(float), step=np.arange(phi.size, dtype=float), svf=phi,
                   pressure_pa=pressure, pressure_top_pa=pressure, pressure_bottom_pa=pressure,
                   contacts_per_fibre=contacts, sphere_contacts_per_fibre=pairs,
                   bulk_svf=1.1 * phi - 0.001 * (stage == 3))
    kinds = ["deposit", "compress", "unload", "compress"]
    stages, first = [], 0
    for k, kind in enumerate(kinds):
        rows = int(np.sum(stage == k))
        stages.append({"index": k, "kind": kind, "rows": rows, "steps": rows, "first_row": first})
        first += rows
    out = summarize(columns, stages, aspect_ratio=40.0)
    unload = out["stages"][2]
    assert unload["contacts_retrace_rows"] == 6
    assert unload["contacts_retrace_rms"] == pytest.approx(0.05, rel=1e-12)
    assert unload["contacts_retrace_max_abs"] == pytest.approx(0.05, rel=1e-12)
    assert unload["sphere_contacts_retrace_rms"] == pytest.approx(0.02, rel=1e-12)
    assert unload["sphere_contacts_retrace_max_abs"] == pytest.approx(0.02, rel=1e-12)
    assert out["unloaded_svf_per_loading"] == pytest.approx([0.125, 0.127], rel=1e-9)
    assert out["unloaded_svf_change"] == pytest.approx([0.002 / 0.125], rel=1e-9)
    # the bulk SVF (here 1.1 x the SVF, 0.001 lower on the second loading) read at the same pressure
    bulk = [1.1 * 0.125, 1.1 * 0.127 - 0.001]
    assert out["unloaded_bulk_svf_per_loading"] == pytest.approx(bulk, rel=1e-9)
    assert out["unloaded_bulk_svf_change"] == pytest.approx([bulk[1] / bulk[0] - 1], rel=1e-9)
    # these loadings rise through 0.1 kPa once: the sustained reading is the same
    assert out["unloaded_svf_sustained_per_loading"] == pytest.approx([0.125, 0.127], rel=1e-9)
    assert out["unloaded_svf_sustained_change"] == pytest.approx([0.002 / 0.125], rel=1e-9)


def test_toll_and_caging_formulas():
    """Thesis Eq. 2 and Eq. 4 by hand."""
    assert toll_contacts(0.1, 50, 2 / math.pi, 2 / math.pi) == pytest.approx(
        8 / math.pi * 0.1 * 50 * 2 / math.pi + 4 * 0.1 * (2 / math.pi + 1))
    assert max_unforced_packing(37.0, 8.0) == pytest.approx(math.pi / 8 * 8 / 37)


def test_svf_around_fibres_of_a_layered_stack_by_hand():
    """Straight fibres lying in five layers 0.7 D apart, four fibres of 10 spheres per layer: a sphere's
    window (one D above and below) holds its own layer and the adjacent ones (1.4 D is out), less its
    own fibre. By hand, with V the segment volume and the window 2 D high over the area A:
    inner layers (3 x 40 - 10) V / (2 D A), the two outer layers (2 x 40 - 10) V / (2 D A); the mean
    over the fibres weighs the five layers alike."""
    layers, per_layer, n = 5, 4, 10
    z = np.repeat(0.7 * D * np.arange(layers), per_layer * n).astype(float)
    fibre_id = np.repeat(np.arange(layers * per_layer), n)
    volume = np.full(z.size, math.pi / 4 * D**3)
    area = (60 * D) ** 2
    inner = (3 * per_layer * n - n) * volume[0] / (2 * D * area)
    outer = (2 * per_layer * n - n) * volume[0] / (2 * D * area)
    expected = (3 * inner + 2 * outer) / 5
    rng = np.random.default_rng(3)
    shuffle = rng.permutation(z.size)       # the order of the spheres must not matter
    assert svf_around_fibres(z[shuffle], volume[shuffle], fibre_id[shuffle], area, D) == pytest.approx(
        expected, rel=1e-12)


def test_svf_around_fibres_of_a_uniform_layer():
    """Segments at heights uniform in [0, H] with SVF phi, fibres of one segment each (nothing of the own
    fibre but the sphere itself to take off): the window of half-height w holds on average the SVF times
    its share inside the layer, 1 - w / (2 H) (the integral of the overlap of [z - w, z + w] with
    [0, H] over z, for w < H), less the sphere itself. 200,000 segments: the sampling error is about
    0.1 %; tolerance 0.5 %."""
    rng = np.random.default_rng(5)
    count, height, w = 200_000, 50 * D, D
    area = 4e-6
    volume = np.full(count, math.pi / 4 * D**3)
    phi = count * volume[0] / (area * height)
    z = rng.uniform(0.0, height, count)
    measured = svf_around_fibres(z, volume, np.arange(count), area, w)
    assert measured == pytest.approx(phi * (1.0 - w / (2.0 * height)), rel=5e-3)


def test_contacts_per_fibre_counts_fibres_not_sphere_pairs():
    """Fibre 0 lies on fibre 1 along four sphere contacts, fibre 2 crosses fibre 0 once: fibre 0 has 2
    contacts, fibres 1 and 2 have 1 each; 5 touching sphere pairs."""
    a = np.array([[k * D, 0.0, 0.0] for k in range(4)])
    b = a + [0.0, 0.0, -0.95 * D]
    c = np.array([[2.0 * D, -2 * D + k * D, 0.95 * D] for k in range(4)])
    position = np.concatenate([a, b, c])
    radius = np.full(12, 0.5 * D)
    fid = np.repeat([0, 1, 2], 4)
    pairs_b = np.array([(f * 4 + k, f * 4 + k + 1) for f in range(3) for k in range(3)])
    from engine.bonds import make_bonds
    box = np.array([1.0, 1.0, 1.0])
    periodic = np.zeros(3, dtype=np.uint8)
    bonds = make_bonds(pairs_b, position, np.tile([1.0, 0, 0, 0], (12, 1)), np.zeros((9, 4)), box, periodic)
    pairs = build_pairs(position, radius, 0.1 * D, bonds, box, periodic)
    per_fibre, sphere_contacts = fibre_contacts(position, radius, pairs, box, fid)
    assert list(per_fibre) == [2, 1, 1]
    assert sphere_contacts == 5
    directions = fibre_directions(position, pairs_b, fid, box, periodic)
    assert np.allclose(directions[2], [0.0, 1.0, 0.0])


def _bead_crossing_factor(theta, phases=48, images=12):
    """beta(theta): the chance that two long straight chains of spheres (diameter D, one D apart) whose
    axes cross at angle theta, a distance d apart (uniform in [-D, D]), touch, over the chains' phases
    along their axes (uniform). Cylinders always touch there (beta = 1): the beads' roughness."""
    grid = (np.arange(phases) + 0.5) / phases
    shift = np.arange(-images, images + 1, dtype=float)
    s = (grid[:, None] + shift[None, :])[:, None, :, None]
    t = (grid[:, None] + shift[None, :])[None, :, None, :]
    q = (s * s + t * t - 2.0 * s * t * math.cos(theta)).reshape(phases, phases, -1).min(axis=-1)
    return float(np.mean(np.sqrt(np.clip(1.0 - q, 0.0, None))))


@pytest.mark.parametrize("orientation", ["isotropic", "planar"])
def test_sphere_chains_placed_at_random_touch_as_toll_counts(orientation):
    """The ensemble Toll's equation describes (Toll 1993, Polym. Eng. Sci. 33:1214; thesis Eq. 2):
    straight fibres placed at random, overlaps allowed, here 5,000 chains of 40 spheres at SVF 0.1 in
    a periodic cube, counted by the engine's own pair list and contacts per fibre.

    Expected, exactly for such chains: rho * V_ex, with rho = phi / (pi D^2 L / 4) and V_ex the
    excluded volume of two spherocylinders of cylinder length L_c = (n - 1) D, the chain's axis
    (Onsager 1949, Ann. N. Y. Acad. Sci. 51:627): 2 L_c^2 D |sin theta| + 2 pi D^2 L_c + 4/3 pi D^3,
    the crossing term times the beads' ``_bead_crossing_factor`` (0.91 at right angles) averaged over
    the pair angles (density sin theta in 3D, uniform in plane). The end terms are left uncorrected for
    the beads (they are 10 % of the count; their own bead factor, 0.92 for parallel chains, moves it
    by about 1 %), and the crossing picture is least exact for the near-parallel pairs that planar
    fibres have more of: over four seeds the count is 0.9 % (3D) and 2.5 % (planar) below this, and one
    sample scatters by 0.7 %: tolerance 4 %.

    Against Toll's own equation with the measured f and g, such chains have 8-10 % fewer contacts
    (the beads, and the spherical ends that make the chain's axis a diameter shorter than L): within
    the 15 % of issue 3, where mats sedimented from a planar or a 3D spawn fall 32-41 % short at the SVF
    around their fibres (docs/validation.md)."""
    n, phi, count = 40, 0.1, 5000
    rng = np.random.default_rng(11)
    length = n * D
    side = (count * math.pi / 4 * D**2 * length / phi) ** (1.0 / 3.0)
    theta = np.linspace(0.0, math.pi, 91)[1:-1]      # pair angles, for the expected count
    if orientation == "isotropic":
        u = rng.normal(size=(count, 3))
        u /= np.linalg.norm(u, axis=1)[:, None]
        weight = np.sin(theta)
    else:
        a = rng.uniform(0.0, 2.0 * math.pi, count)
        u = np.stack([np.cos(a), np.sin(a), np.zeros(count)], axis=1)
        weight = np.ones_like(theta)
    along = (np.arange(n) - (n - 1) / 2.0) * D
    position = (rng.uniform(0.0, side, (count, 1, 3)) + along[None, :, None] * u[:, None, :]).reshape(-1, 3)
    box = np.full(3, side)
    position = np.ascontiguousarray(position % side)
    radius = np.full(position.shape[0], 0.5 * D)
    fibre_id = np.repeat(np.arange(count), n)
    pairs = build_pairs(position, radius, 0.05 * D, None, box, np.ones(3, dtype=np.uint8))
    per_fibre, _ = fibre_contacts(position, radius, pairs, box, fibre_id)
    measured = per_fibre.mean()

    beta_sin = np.sum(weight * np.sin(theta) * [_bead_crossing_factor(x) for x in theta]) / np.sum(weight)
    rho = phi / (math.pi / 4 * D**2 * length)
    l_c = (n - 1) * D
    expected = rho * (2 * l_c**2 * D * beta_sin + 2 * math.pi * D**2 * l_c + 4 / 3 * math.pi * D**3)
    assert measured == pytest.approx(expected, rel=0.04)

    f, g = orientation_scalars(u)
    toll = toll_contacts(phi, n, f, g)
    assert 0.85 < measured / toll < 0.95


def _patch_spec(numbering, count=60, side=2.5e-3):
    """A small curled planar mat of the thesis' fibres (110 spheres) in a periodic patch."""
    from engine.spec import Spec
    return Spec.model_validate({
        "box": {"length": [side, side, 3e-3]}, "body": {"gravity": [0.0, 0.0, -200.0]},
        "network": {"kind": "generated", "spawn_svf": 0.03, "numbering": numbering,
                    "fibres": {"count": count, "length": {"kind": "fixed", "value": 1.98e-3},
                               "orientation": {"kind": "planar", "tilt": 0.2}, "shape": {"curl": 0.05}}},
        "protocol": [{"kind": "deposit"}], "seed": 21})


def _fibres_of(scene):
    return [scene.position[scene.fibre_id == f] for f in range(int(scene.fibre_id.max()) + 1)]


def test_spatial_numbering_is_the_same_network_with_neighbours_near_in_order():
    """network.numbering = spatial renumbers the placed fibres along a Z-order curve of their centres
    (engine.network.spatial_order): every fibre is the placement's, bit for bit, and consecutive fibres
    lie near each other (on the thesis patch, 188 fibres, 0.26 mm apart on average against 1.37 mm in
    placement order); 'placement' stays the default, so earlier specs and checkpoints build what they built."""
    from engine.spec import GeneratedNetwork, build_scene
    assert GeneratedNetwork().numbering == "placement"
    placed = _fibres_of(build_scene(_patch_spec("placement")))
    spatial = _fibres_of(build_scene(_patch_spec("spatial")))
    key = lambda c: tuple(c[0])    # noqa: E731 - a fibre by its first centre
    assert sorted(map(key, placed)) == sorted(map(key, spatial))
    by_start = {key(c): c for c in placed}
    for c in spatial:
        assert np.array_equal(by_start[key(c)], c)
    side = 2.5e-3

    def mean_step(fibres):
        centres = np.array([c[:, :2].mean(axis=0) for c in fibres])
        d = np.diff(centres, axis=0)
        d -= side * np.round(d / side)
        return np.linalg.norm(d, axis=1).mean()
    # Random order: about 0.38 side apart (mean distance of two random points on a periodic square);
    # a Z-order curve through 60 fibres steps about side / sqrt(60) = 0.13 side.
    assert mean_step(spatial) < 0.5 * mean_step(placed)


def test_spatial_numbering_runs_the_same_physics():
    """The same mat numbered either way, thrown at 3 m/s down and sideways (a velocity field of the
    position, so each sphere gets its twin's) for 3,000 steps, until fibres touch each other and the
    wall: every sphere ends where its twin does, to rounding (measured 6e-17 m: the loads on a sphere are
    summed in another order where contacts gather). Tolerance 1e-14 m, 5e-10 D."""
    import engine
    from engine.spec import build_scene
    runs = []
    for numbering in ("placement", "spatial"):
        scene = build_scene(_patch_spec(numbering, count=40))
        p = scene.position
        scene.velocity = np.stack([3.0 * np.sin(2 * np.pi * p[:, 1] / 2.5e-4),
                                   3.0 * np.cos(2 * np.pi * p[:, 0] / 2.5e-4), np.full(len(p), -3.0)], axis=1)
        sim = engine.Simulation(scene, safety_factor=0.5)
        sim.run(3000)
        assert sim.contacts() > 0 and sim.walls.touching.sum() > 0
        fibres = [sim.particles.position[scene.fibre_id == f] for f in range(int(scene.fibre_id.max()) + 1)]
        starts = [tuple(c[0]) for c in _fibres_of(scene)]
        runs.append(dict(zip(starts, fibres)))
    placed, spatial = runs
    assert placed.keys() == spatial.keys()
    worst = max(float(np.abs(placed[k] - spatial[k]).max()) for k in placed)
    assert worst < 1e-14
