"""Random fibre networks: fibre lengths, shapes and orientations, placed without overlap in a dilute layer.

A fibre of ``k`` spheres is a chain of centres one diameter apart (the bond rest length), so its length is
``k D`` in the thesis' volume convention (cross-section area x length). Shapes:

* straight, or curled: at every inner sphere the tangent turns by an angle drawn from a half-normal of
  spread ``curl`` (rad) about a random axis normal to the tangent (a discrete worm-like chain);
* kinked: at each inner sphere, with probability ``kink_probability``, an extra turn of ``kink_angle``.

Orientation of the first segment: ``planar`` (in-plane angle uniform in [0, pi), out-of-plane tilt drawn
from a normal of spread ``tilt``, as air-laid pulp) or ``isotropic`` (uniform on the sphere).

Placement: each fibre gets a random centre in the layer and is kept only if no sphere comes closer than
``clearance`` x D to a sphere of an earlier fibre or a non-neighbour sphere of its own (minimum image in
the periodic x and y). A hash grid of cell D keeps each try local, so placing N spheres costs O(N). The
tries run compiled and draw from the caller's ``numpy.random.Generator`` as numpy's own calls would.
"""
import math

import numpy as np
from numba import njit

from ._quaternion import dot3, vector_norm


def spheres_per_fibre(lengths, diameter):
    """Spheres of fibres of the given lengths (m): round(L / D), at least 2 (one bond)."""
    return np.maximum(np.rint(np.asarray(lengths) / diameter).astype(np.int64), 2)


def draw_lengths(distribution, count, rng):
    """Fibre lengths (m) from a length-distribution spec (``engine.spec.LengthSpec`` variants), truncated
    to [min, max]: a draw outside the range is drawn again, so the lengths follow the distribution
    conditioned on the range. (Clipping them instead piled the tails at the two ends: 6.4 % of the fibres
    of ``examples/thesis_compression.json``'s lognormal were exactly its max.) A table keeps the entries
    within the range, at their weights. The spec refuses a range that holds under
    ``MIN_LENGTH_FRACTION_IN_RANGE`` of the distribution (``length_fraction_in_range``)."""
    kind = distribution.kind
    if kind == "fixed":
        return np.full(count, distribution.value)
    low, high = distribution.min, distribution.max
    if kind == "table":
        lengths, weights = _kept_table(distribution)
        return rng.choice(lengths, size=count, p=weights / weights.sum())
    if kind not in ("normal", "lognormal"):
        raise ValueError(f"unknown length distribution {kind!r}")
    fraction = length_fraction_in_range(distribution)
    if not fraction >= MIN_LENGTH_FRACTION_IN_RANGE:
        raise ValueError(f"only {fraction:.3g} of the {kind} distribution lies within [min, max]")
    kept = np.empty(0)
    while kept.size < count:
        # Each batch is sized to fill what is missing at the expected acceptance, with some to spare.
        batch = int(math.ceil((count - kept.size) / fraction * 1.1)) + 16
        if kind == "normal":
            out = rng.normal(distribution.mean, distribution.std, batch)
        else:
            # Parameters are the mean and std of the length itself, not of its logarithm.
            mu, sigma = _lognormal_parameters(distribution)
            out = rng.lognormal(mu, sigma, batch)
        kept = np.concatenate([kept, out[(out >= low) & (out <= high)]])
    return kept[:count]


#: A length range that keeps less of its distribution than this is refused (engine.spec): drawing
#: would take over 1,000 draws a fibre, and the range, not the distribution, would set the lengths.
MIN_LENGTH_FRACTION_IN_RANGE = 1e-3


def _kept_table(distribution):
    """(lengths, weights) of a table, the weights of entries outside [min, max] set to zero."""
    lengths = np.asarray(distribution.lengths, dtype=float)
    kept = (lengths >= distribution.min) & (lengths <= distribution.max)
    return lengths, np.where(kept, np.asarray(distribution.weights, dtype=float), 0.0)


def _standard_normal_cdf(x):
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


def _lognormal_parameters(distribution):
    """(mu, sigma) of log L for a lognormal of the given mean and std of L itself."""
    s2 = math.log(1.0 + (distribution.std / distribution.mean) ** 2)
    return math.log(distribution.mean) - 0.5 * s2, math.sqrt(s2)


def _underlying_normal(distribution):
    """(centre, spread, to_x) of the normal a normal or lognormal length distribution is of x = to_x(L):
    L itself, or log L."""
    if distribution.kind == "normal":
        return distribution.mean, distribution.std, float
    return (*_lognormal_parameters(distribution), math.log)


def length_fraction_in_range(distribution):
    """The fraction of a length distribution (``engine.spec.LengthSpec`` variants, not fixed) that lies
    within its [min, max]: the normal's or lognormal's probability there, or the table's weight."""
    low, high = distribution.min, distribution.max
    if distribution.kind == "table":
        _, weights = _kept_table(distribution)
        return float(weights.sum() / np.sum(distribution.weights))
    centre, spread, to_x = _underlying_normal(distribution)
    low_x, high_x = to_x(low), to_x(high)
    if spread == 0.0:
        return 1.0 if low_x <= centre <= high_x else 0.0
    return _standard_normal_cdf((high_x - centre) / spread) - _standard_normal_cdf((low_x - centre) / spread)


def mean_length(distribution):
    """The mean fibre length (m) that ``draw_lengths`` draws from: a fixed length; a table's kept entries
    at their weights; the normal or lognormal truncated to [min, max], in closed form (Johnson, Kotz &
    Balakrishnan, Continuous Univariate Distributions vol. 1, 2nd ed.: Eq. 13.134 for the normal; for the
    lognormal E[L | a < L < b] = exp(mu + s^2/2) [Phi((ln b - mu - s^2)/s) - Phi((ln a - mu - s^2)/s)]
    / [Phi((ln b - mu)/s) - Phi((ln a - mu)/s)], ch. 14)."""
    kind = distribution.kind
    if kind == "fixed":
        return float(distribution.value)
    low, high = distribution.min, distribution.max
    if kind == "table":
        lengths, weights = _kept_table(distribution)
        return float(np.sum(weights * lengths) / np.sum(weights))
    below = _standard_normal_cdf
    if kind == "normal":
        m, s = distribution.mean, distribution.std
        if s == 0.0:
            return float(m)
        a, b = (low - m) / s, (high - m) / s
        density = lambda x: math.exp(-0.5 * x * x) / math.sqrt(2.0 * math.pi)     # noqa: E731
        return m + s * (density(a) - density(b)) / (below(b) - below(a))
    mu, s = _lognormal_parameters(distribution)
    if s == 0.0:
        return float(distribution.mean)
    la, lb = math.log(low), math.log(high)
    kept = below((lb - mu) / s) - below((la - mu) / s)
    return math.exp(mu + 0.5 * s * s) * (below((lb - mu - s * s) / s) - below((la - mu - s * s) / s)) / kept


def mean_spheres_per_fibre(distribution, diameter):
    """The expected ``spheres_per_fibre`` of a fibre that ``draw_lengths`` draws: exact, not the spheres
    of the mean length (round(E[L] / D) was 7 % below the drawn networks' mean for lengths of 4-5 spheres,
    since the rounding and the two-sphere floor are not linear). A normal's or lognormal's truncated
    probability is summed over the length bins [(k - 1/2) D, (k + 1/2) D) that round to k spheres."""
    kind = distribution.kind
    if kind == "fixed":
        return float(spheres_per_fibre(distribution.value, diameter))
    if kind == "table":
        lengths, weights = _kept_table(distribution)
        return float(np.sum(weights * spheres_per_fibre(lengths, diameter)) / np.sum(weights))
    if distribution.std == 0.0:
        return float(spheres_per_fibre(distribution.mean, diameter))
    centre, spread, to_x = _underlying_normal(distribution)
    low, high = distribution.min, distribution.max
    ks = np.arange(int(np.rint(low / diameter)), int(np.rint(high / diameter)) + 1)
    edges = np.clip(np.append(ks - 0.5, ks[-1] + 0.5) * diameter, low, high)
    below = np.array([_standard_normal_cdf((to_x(e) - centre) / spread) for e in edges])
    chances = np.diff(below)
    return float(np.sum(chances * np.maximum(ks, 2)) / np.sum(chances))


def first_direction(orientation, rng):
    """Unit direction of a fibre's first segment drawn from an orientation spec (``_first_direction``)."""
    return _first_direction(rng, orientation.kind == "isotropic", float(getattr(orientation, "tilt", 0.0)))


def fibre_shape(k, diameter, direction, shape, rng):
    """Centres [k, 3] of a fibre with its centroid at the origin (``_centred_fibre``)."""
    return _centred_fibre(rng, int(k), float(diameter), np.asarray(direction, dtype=np.float64),
                          float(shape.curl), float(shape.kink_probability), float(shape.kink_angle))


# The draws below are numba's numpy.random.Generator, on the generator passed in: the same bit
# generator, the same algorithms (ziggurat normals, ``low + (high - low) * next_double`` uniforms), so
# the same stream as numpy's own calls to the last bit, and the caller's generator moves on as if
# numpy had drawn (tests/test_network.py holds the numpy code these replaced and compares).

@njit(cache=True)
def _first_direction(rng, isotropic, tilt):
    """Unit vector: uniform on the sphere (three normals, normalised), or in-plane angle uniform in
    [0, pi) with an out-of-plane angle drawn from a normal of spread ``tilt`` (none when 0)."""
    if isotropic:
        v = np.empty(3)
        for c in range(3):
            v[c] = rng.normal(0.0, 1.0)
        return v / vector_norm(v)
    angle = rng.uniform(0.0, math.pi)
    out_of_plane = rng.normal(0.0, tilt) if tilt > 0.0 else 0.0
    return np.array([math.cos(angle) * math.cos(out_of_plane), math.sin(angle) * math.cos(out_of_plane),
                     math.sin(out_of_plane)])


@njit(cache=True)
def _turn_draws(rng, k, curl, kink_probability, kink_angle):
    """Turn angle (rad) at each sphere ([k], 0 where none) and the raw normal draws of its axis ([k, 3]),
    drawn sphere by sphere: at each inner sphere the curl turn, the kink draw, then (for a turn above
    0) the axis, three normals."""
    turns = np.zeros(k)
    axes = np.zeros((k, 3))
    if k <= 2 or not (curl > 0.0 or kink_probability > 0.0):
        return turns, axes
    for s in range(2, k):
        turn = abs(rng.normal(0.0, curl)) if curl > 0.0 else 0.0
        if kink_probability > 0.0 and rng.uniform(0.0, 1.0) < kink_probability:
            turn += kink_angle
        if turn > 0.0:
            for c in range(3):
                axes[s, c] = rng.normal(0.0, 1.0)
        turns[s] = turn
    return turns, axes


@njit(cache=True)
def _centred_fibre(rng, k, diameter, direction, curl, kink_probability, kink_angle):
    """Centres [k, 3] of a fibre whose first segment points along ``direction``, centroid at the origin.
    The centroid is the rows summed in order and divided by k, as numpy's ``mean(axis=0)`` of a
    C-ordered [k, 3] array sums them."""
    t = direction / vector_norm(direction)
    turns, axes = _turn_draws(rng, k, curl, kink_probability, kink_angle)
    centres = _chain(t, diameter, turns, axes)
    sx, sy, sz = centres[0, 0], centres[0, 1], centres[0, 2]
    for s in range(1, k):
        sx += centres[s, 0]
        sy += centres[s, 1]
        sz += centres[s, 2]
    mx, my, mz = sx / k, sy / k, sz / k
    for s in range(k):
        centres[s, 0] -= mx
        centres[s, 1] -= my
        centres[s, 2] -= mz
    return centres


@njit(cache=True)
def _chain(t0, diameter, turns, axes):
    """Centres [k, 3] of a chain from the origin, bonds of length ``diameter``: the tangent starts at
    the unit vector ``t0`` and at sphere s > 1 turns by ``turns[s]`` about ``axes[s]`` made normal to
    it and unit (Rodrigues' rotation)."""
    k = turns.shape[0]
    centres = np.zeros((k, 3))
    tx, ty, tz = t0[0], t0[1], t0[2]
    for s in range(1, k):
        angle = turns[s]
        if s > 1 and angle > 0.0:
            ax, ay, az = axes[s, 0], axes[s, 1], axes[s, 2]
            along = dot3(ax, ay, az, tx, ty, tz)
            ax = ax - along * tx
            ay = ay - along * ty
            az = az - along * tz
            norm = math.sqrt(dot3(ax, ay, az, ax, ay, az))
            ax = ax / norm
            ay = ay / norm
            az = az / norm
            cos = math.cos(angle)
            sin = math.sin(angle)
            # v cos + (a x v) sin + a (a . v)(1 - cos), evaluated in that order.
            cx = ay * tz - az * ty
            cy = az * tx - ax * tz
            cz = ax * ty - ay * tx
            a_dot_t = dot3(ax, ay, az, tx, ty, tz)
            rest = 1.0 - cos
            tx, ty, tz = (tx * cos + cx * sin + ax * a_dot_t * rest,
                          ty * cos + cy * sin + ay * a_dot_t * rest,
                          tz * cos + cz * sin + az * a_dot_t * rest)
        centres[s, 0] = centres[s - 1, 0] + diameter * tx
        centres[s, 1] = centres[s - 1, 1] + diameter * ty
        centres[s, 2] = centres[s - 1, 2] + diameter * tz
    return centres


#: Cells of the placement grid (int64 heads: 128 MiB) below which it keeps cells of edge D.
MAX_PLACEMENT_CELLS = 1 << 24


class _HashGrid:
    """Placed sphere centres binned in cells of edge >= D (periodic in x and y, a slab in z), as linked
    lists in arrays that the compiled placement (``_place``) fills and tests (``_grid_add``,
    ``_grid_clear``)."""

    def __init__(self, box_xy, diameter, z_min, z_max, capacity):
        self.box = np.asarray(box_xy, dtype=float)
        self.dz = float(diameter)
        # Cells from one below the lowest possible centre to one above the highest.
        self.z0 = math.floor(z_min / self.dz) - 1
        nz = math.floor(z_max / self.dz) + 2 - self.z0
        # Cells of edge >= D in x and y, but not more than MAX_PLACEMENT_CELLS or a few per sphere to
        # place, whichever is more: 60 fibres in a 1 m box asked for 55,555^2 x 5 cells of D, 115 GiB
        # (2026-12-25). The grid finds the placed spheres near a new one in the 27 cells around it. A
        # grid within the budget is the one it was and places the same network; a coarser one looks
        # further, so it refuses every try a grid of D refuses, and may refuse one whose spheres lie
        # 1-1.05 D (the clearance) apart across two cells of D, which that grid let through.
        n = np.maximum(self.box // diameter, 1.0)
        budget = max(4 * capacity + 64, MAX_PLACEMENT_CELLS)
        while n[0] * n[1] * nz > budget and max(n[0], n[1]) > 1.0:
            k = 0 if n[0] >= n[1] else 1
            n[k] = max(1.0, math.floor(n[k] / 2.0))
        self.n = n.astype(np.int64)
        self.cell = self.box / self.n
        self.head = np.full((int(self.n[0]), int(self.n[1]), nz), -1, dtype=np.int64)
        self.next = np.full(capacity, -1, dtype=np.int64)
        self.points = np.zeros((capacity, 3))
        self.count = 0


@njit(cache=True, inline="always")
def _distance2_xy_periodic(p, q, box):
    """Squared distance of two points by minimum image in x and y."""
    ex = p[0] - q[0]
    ey = p[1] - q[1]
    ez = p[2] - q[2]
    ex -= box[0] * np.round(ex / box[0])
    ey -= box[1] * np.round(ey / box[1])
    return ex * ex + ey * ey + ez * ez


@njit(cache=True)
def _cell_of(p, cell, n, dz, z0):
    return (int(math.floor(p[0] / cell[0])) % n[0], int(math.floor(p[1] / cell[1])) % n[1],
            int(math.floor(p[2] / dz)) - z0)


@njit(cache=True)
def _grid_clear(spheres, limit2, points, head, nxt, box, cell, n, dz, z0):
    """True when no placed centre is closer than sqrt(limit2) to any of ``spheres`` (minimum image in x
    and y)."""
    nz = head.shape[2]
    for s in range(spheres.shape[0]):
        kx, ky, kz = _cell_of(spheres[s], cell, n, dz, z0)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dzz in (-1, 0, 1):
                    cz = kz + dzz
                    if cz < 0 or cz >= nz:
                        continue
                    j = head[(kx + dx) % n[0], (ky + dy) % n[1], cz]
                    while j >= 0:
                        if _distance2_xy_periodic(points[j], spheres[s], box) < limit2:
                            return False
                        j = nxt[j]
    return True


@njit(cache=True)
def _grid_add(spheres, points, head, nxt, cell, n, dz, z0, count):
    for s in range(spheres.shape[0]):
        kx, ky, kz = _cell_of(spheres[s], cell, n, dz, z0)
        points[count] = spheres[s]
        nxt[count] = head[kx, ky, kz]
        head[kx, ky, kz] = count
        count += 1
    return count


@njit(cache=True)
def _self_clear(centres, limit2, box_xy):
    """No two spheres of one fibre, other than neighbours, closer than sqrt(limit2) (minimum image)."""
    k = centres.shape[0]
    for i in range(k):
        for j in range(i + 2, k):
            if _distance2_xy_periodic(centres[i], centres[j], box_xy) < limit2:
                return False
    return True


def place_fibres(sphere_counts, diameter, box_xy, z_min, z_max, orientation, shape, rng,
                 clearance=1.05, max_tries=20000):
    """Fibres (list of [k, 3] centre arrays) placed without overlap with centres in [z_min, z_max].

    The tries run compiled (``_place``), drawing from ``rng`` as numpy would: a thesis-size network
    (3,000 fibres, some 685,000 tries) was placed at 45-80 us a try in Python around the compiled
    chain and overlap tests. Raises ValueError naming the fibre when no free place is found in
    ``max_tries`` tries (the layer is too dense for the requested fibres: make it taller).
    """
    box_xy = np.asarray(box_xy, dtype=np.float64)
    counts = np.asarray(sphere_counts, dtype=np.int64).reshape(-1)
    if counts.size == 0:
        return []
    grid = _HashGrid(box_xy, diameter, z_min, z_max, int(np.sum(counts)))
    failed, grid.count = _place(rng, counts, float(diameter), box_xy, float(z_min), float(z_max),
                                orientation.kind == "isotropic", float(getattr(orientation, "tilt", 0.0)),
                                float(shape.curl), float(shape.kink_probability), float(shape.kink_angle),
                                (clearance * diameter) ** 2, int(max_tries), grid.points, grid.head, grid.next,
                                grid.cell, grid.n, grid.dz, grid.z0)
    if failed >= 0:
        raise ValueError(f"could not place fibre {failed} of {counts[failed]} spheres without overlap in "
                         f"{max_tries} tries: the spawn layer [{z_min:.3g}, {z_max:.3g}] m is too dense")
    return np.split(grid.points, np.cumsum(counts)[:-1])


@njit(cache=True)
def _place(rng, counts, diameter, box_xy, z_min, z_max, isotropic, tilt, curl, kink_probability, kink_angle,
           limit2, max_tries, points, head, nxt, cell, n, dz, z0):
    """Place fibres of ``counts`` spheres one after another into the hash grid (``points`` in placement
    order); (index of the first fibre that found no place in ``max_tries`` tries or -1, spheres placed).

    A try: a shape (``_centred_fibre``), skipped without further draws when it is taller than the
    layer; a centre drawn uniform in x, y and in the heights that keep it inside [z_min, z_max]; kept
    when no sphere comes within sqrt(limit2) of a placed one or of a non-neighbour of its own."""
    count = 0
    for f in range(counts.shape[0]):
        k = counts[f]
        placed = False
        for _ in range(max_tries):
            centres = _centred_fibre(rng, k, diameter, _first_direction(rng, isotropic, tilt), curl,
                                     kink_probability, kink_angle)
            lo = centres[:, 2].min()
            hi = centres[:, 2].max()
            if hi - lo > z_max - z_min:
                continue
            ox = rng.uniform(0.0, box_xy[0])
            oy = rng.uniform(0.0, box_xy[1])
            oz = rng.uniform(z_min - lo, z_max - hi)
            for s in range(k):
                centres[s, 0] += ox
                centres[s, 1] += oy
                centres[s, 2] += oz
            if not _grid_clear(centres, limit2, points, head, nxt, box_xy, cell, n, dz, z0):
                continue
            if not _self_clear(centres, limit2, box_xy):
                continue
            count = _grid_add(centres, points, head, nxt, cell, n, dz, z0, count)
            placed = True
            break
        if not placed:
            return f, count
    return -1, count


def spatial_order(fibres, box_xy, bits=10):
    """Order of ``fibres`` (lists of centres) along a Z-order (Morton) curve of their mean centres,
    wrapped into the periodic box and binned on a 2^bits x 2^bits grid; fibres in one bin keep their
    placement order.

    Why: the per-sphere pass of a step gathers each sphere's contact loads through its partners'
    indices. Placed fibres are numbered in placement order, at random over the box, so a sphere's
    contact partners lie anywhere in memory; at the thesis' 330,000 spheres (195 MB of state) every such
    gather misses the caches. Numbered along a space-filling curve, a fibre's neighbours sit near it in
    memory (Morton 1966; the usual particle sort of MD codes, e.g. HOOMD-blue's SFCPack updater, Anderson
    et al. 2008, J. Comput. Phys. 227:5342). Measured on the thesis patch at 10 kPa tiled to 1 cm^2
    (``benchmarks/throughput.py``, docs/performance.md): steps 12-34 % faster numbered along this curve
    than with the fibres in random order (12 and 24 % in one invocation, 31 and 34 % in two later ones),
    with the engine before 2026-12-15; since, the gather reads j's loads in sequence (engine.neighbors,
    ``rev_load``), which sped up the random order most (1.62x against 1.28x), and the gap is about
    1 %, within the machine's noise (1.014x and 0.988 in two alternating-window runs of
    ``benchmarks/ab.py``, docs/performance.md "Numbering gap, remeasured").
    The network is the same; only its numbering, and with it the
    order in which loads are summed, changes.
    """
    box = np.asarray(box_xy, dtype=float)
    side = 1 << bits
    centres = np.array([np.asarray(c, dtype=float).reshape(-1, 3)[:, :2].mean(axis=0) for c in fibres]
                       ).reshape(-1, 2)
    cells = np.floor(np.mod(centres, box) / box * side).astype(np.int64).clip(0, side - 1)
    key = np.zeros(len(fibres), dtype=np.int64)
    for b in range(bits):
        key |= ((cells[:, 0] >> b) & 1) << (2 * b)
        key |= ((cells[:, 1] >> b) & 1) << (2 * b + 1)
    return np.lexsort((np.arange(len(fibres)), key))


def fibre_directions(position, bond_pairs, fibre_id, box_length, periodic):
    """Unit end-to-end vector of each fibre [nf, 3]: the sum of its bond vectors, each by minimum image,
    so a fibre that crosses a periodic boundary is measured whole."""
    nf = int(fibre_id.max()) + 1 if fibre_id.size else 0
    pairs = np.asarray(bond_pairs, dtype=np.int64).reshape(-1, 2)
    d = position[pairs[:, 1]] - position[pairs[:, 0]]
    for k in range(3):
        if periodic[k]:
            d[:, k] -= box_length[k] * np.round(d[:, k] / box_length[k])
    total = np.zeros((nf, 3))
    np.add.at(total, fibre_id[pairs[:, 0]], d)
    norm = np.linalg.norm(total, axis=1)
    norm[norm == 0.0] = 1.0
    return total / norm[:, None]


class _Planar:
    kind = "planar"
    tilt = 0.0


class _Straight:
    curl = 0.0
    kink_probability = 0.0
    kink_angle = 0.0


def random_fibres(n_fibres, spheres_per_fibre, box_xy, z_min, layer_height, diameter, rng):
    """Straight in-plane fibres of equal length, centres in [z_min, z_min + layer_height] (for tests and
    benchmarks that build scenes by hand)."""
    return place_fibres([spheres_per_fibre] * n_fibres, diameter, (box_xy, box_xy), z_min,
                        z_min + layer_height, _Planar, _Straight, rng)
