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
the periodic x and y). A hash grid of cell D keeps each try local, so placing N spheres costs O(N).
"""
import math

import numpy as np


def spheres_per_fibre(lengths, diameter):
    """Spheres of fibres of the given lengths (m): round(L / D), at least 2 (one bond)."""
    return np.maximum(np.rint(np.asarray(lengths) / diameter).astype(np.int64), 2)


def draw_lengths(distribution, count, rng):
    """Fibre lengths (m) from a length-distribution spec (``engine.spec.LengthSpec`` variants)."""
    kind = distribution.kind
    if kind == "fixed":
        return np.full(count, distribution.value)
    if kind == "normal":
        out = rng.normal(distribution.mean, distribution.std, count)
    elif kind == "lognormal":
        # Parameters are the mean and std of the length itself, not of its logarithm.
        s2 = math.log(1.0 + (distribution.std / distribution.mean) ** 2)
        out = rng.lognormal(math.log(distribution.mean) - 0.5 * s2, math.sqrt(s2), count)
    elif kind == "table":
        w = np.asarray(distribution.weights, dtype=float)
        out = rng.choice(np.asarray(distribution.lengths, dtype=float), size=count, p=w / w.sum())
    else:
        raise ValueError(f"unknown length distribution {kind!r}")
    return np.clip(out, distribution.min, distribution.max)


def _unit_normal_to(t, rng):
    a = rng.normal(size=3)
    a -= (a @ t) * t
    return a / np.linalg.norm(a)


def _rotate(v, axis, angle):
    """Rodrigues rotation of v about a unit axis."""
    return (v * math.cos(angle) + np.cross(axis, v) * math.sin(angle)
            + axis * (axis @ v) * (1.0 - math.cos(angle)))


def first_direction(orientation, rng):
    if orientation.kind == "isotropic":
        v = rng.normal(size=3)
        return v / np.linalg.norm(v)
    angle = rng.uniform(0.0, math.pi)
    tilt = rng.normal(0.0, orientation.tilt) if orientation.tilt > 0.0 else 0.0
    return np.array([math.cos(angle) * math.cos(tilt), math.sin(angle) * math.cos(tilt), math.sin(tilt)])


def fibre_shape(k, diameter, direction, shape, rng):
    """Centres [k, 3] of a fibre with its centroid at the origin."""
    t = direction / np.linalg.norm(direction)
    centres = np.zeros((k, 3))
    for s in range(1, k):
        if s > 1:
            turn = abs(rng.normal(0.0, shape.curl)) if shape.curl > 0.0 else 0.0
            if shape.kink_probability > 0.0 and rng.uniform() < shape.kink_probability:
                turn += shape.kink_angle
            if turn > 0.0:
                t = _rotate(t, _unit_normal_to(t, rng), turn)
        centres[s] = centres[s - 1] + diameter * t
    return centres - centres.mean(axis=0)


class _HashGrid:
    """Sphere centres binned in cubic cells of edge >= D, periodic in x and y."""

    def __init__(self, box_xy, diameter):
        self.box = np.asarray(box_xy, dtype=float)
        self.n = np.maximum((self.box // diameter).astype(int), 1)
        self.cell = self.box / self.n
        self.dz = diameter
        self.cells = {}

    def key(self, p):
        return (int(p[0] // self.cell[0]) % self.n[0], int(p[1] // self.cell[1]) % self.n[1],
                int(math.floor(p[2] / self.dz)))

    def clear(self, spheres, limit2):
        for p in spheres:
            kx, ky, kz = self.key(p)
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for dz in (-1, 0, 1):
                        found = self.cells.get(((kx + dx) % self.n[0], (ky + dy) % self.n[1], kz + dz))
                        if not found:
                            continue
                        d = np.asarray(found) - p
                        d[:, :2] -= self.box * np.round(d[:, :2] / self.box)
                        if np.min(np.einsum("ij,ij->i", d, d)) < limit2:
                            return False
        return True

    def add(self, spheres):
        for p in spheres:
            self.cells.setdefault(self.key(p), []).append(p.copy())


def _self_clear(centres, limit2, box_xy):
    k = centres.shape[0]
    if k < 3:
        return True
    d = centres[:, None, :] - centres[None, :, :]
    d[..., :2] -= box_xy * np.round(d[..., :2] / box_xy)
    r2 = np.einsum("ijk,ijk->ij", d, d)
    far = np.abs(np.arange(k)[:, None] - np.arange(k)[None, :]) >= 2
    return bool(np.all(r2[far] >= limit2))


def place_fibres(sphere_counts, diameter, box_xy, z_min, z_max, orientation, shape, rng,
                 clearance=1.05, max_tries=20000):
    """Fibres (list of [k, 3] centre arrays) placed without overlap with centres in [z_min, z_max].

    Raises ValueError naming the fibre when no free place is found in ``max_tries`` tries (the layer is
    too dense for the requested fibres: make it taller).
    """
    box_xy = np.asarray(box_xy, dtype=float)
    grid = _HashGrid(box_xy, diameter)
    limit2 = (clearance * diameter) ** 2
    fibres = []
    for f, k in enumerate(sphere_counts):
        for _ in range(max_tries):
            centres = fibre_shape(int(k), diameter, first_direction(orientation, rng), shape, rng)
            lo, hi = centres[:, 2].min(), centres[:, 2].max()
            if hi - lo > z_max - z_min:
                continue
            offset = np.array([rng.uniform(0.0, box_xy[0]), rng.uniform(0.0, box_xy[1]),
                               rng.uniform(z_min - lo, z_max - hi)])
            spheres = centres + offset
            if not _self_clear(spheres, limit2, box_xy) or not grid.clear(spheres, limit2):
                continue
            grid.add(spheres)
            fibres.append(spheres)
            break
        else:
            raise ValueError(f"could not place fibre {f} of {k} spheres without overlap in {max_tries} "
                             f"tries: the spawn layer [{z_min:.3g}, {z_max:.3g}] m is too dense")
    return fibres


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
