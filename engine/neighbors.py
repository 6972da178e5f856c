"""Verlet pair list built from a cell list, for sphere-sphere contacts.

The list holds every pair (i < j) of spheres closer than ``R_i + R_j + skin`` that are not bonded to each
other, in CSR form sorted by (i, j), with the periodic image of j seen from i. It is rebuilt only when
some sphere has moved more than half the skin since the last build (then no pair can come into contact
unseen: Allen & Tildesley 2017, Computer Simulation of Liquids, sec. 5.3). At a build, spheres are
wrapped into the periodic box and bond images are refreshed; between builds positions are left
unwrapped so that stored images stay valid and no kernel needs a minimum-image branch.

Everything a build writes is in a fixed order (counting sort of cells, rows sorted by j, reverse index
filled in pair order), so the list is the same on any thread count. Tangential contact history moves to
the new list by (i, j) lookup, so it survives rebuilds.
"""
import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

Pairs = namedtuple(
    "Pairs",
    [
        "i", "j",          # [P] int64, i < j
        "image",           # [P, 3] int8: j + image * box is the image of j next to i
        "start",           # [n + 1] CSR rows by i
        "rev_start",       # [n + 1] CSR of pairs by j ...
        "rev_pair",        # [P] ... listing pair indices in increasing order
        "rev_slot",        # [P] the slot of pair p in that listing: rev_pair[rev_slot[p]] == p
        "force_j", "torque_i",  # [P, 3] per-pair outputs: force on j, torque on i, in pair order
        "rev_load",        # [P, 6] force on j and torque on j, in the order of rev_pair
    ],
)
# Why ``rev_load``: the gather sums a sphere's loads as i (its own rows, contiguous) and as j (rows
# anywhere in the list). Read by pair index, the j side costs two loads at random places per pair,
# and each stalls the gather on a large mat; the pair kernel instead writes j's share once, into the
# slot the gather then reads in sequence. A write does not stall: it waits in the store buffer. Each
# pair owns its slot (rev_slot is a permutation), so blocks of pairs write disjoint rows on any number
# of threads.


@njit(cache=True)
def wrap_positions(position, box_length, periodic):
    for i in range(position.shape[0]):
        for k in range(3):
            if periodic[k]:
                position[i, k] -= box_length[k] * math.floor(position[i, k] / box_length[k])


@njit(cache=True)
def refresh_bond_images(position, bonds, box_length, periodic):
    for b in range(bonds.i.shape[0]):
        for k in range(3):
            if periodic[k]:
                d = position[bonds.j[b], k] - position[bonds.i[b], k]
                bonds.image[b, k] = -int(np.round(d / box_length[k]))


@njit(cache=True)
def _bonded(i, j, bonds):
    if bonds is None:
        return False
    for e in range(bonds.sphere_start[i], bonds.sphere_start[i + 1]):
        b = bonds.sphere_bond[e]
        if bonds.i[b] == j or bonds.j[b] == j:
            return True
    return False


@njit(cache=True)
def _cell_grid(position, box_length, periodic, cell_min):
    n = position.shape[0]
    lo = np.zeros(3)
    ncell = np.ones(3, dtype=np.int64)
    size = np.ones(3)
    for k in range(3):
        if periodic[k]:
            lo[k] = 0.0
            span = box_length[k]
        else:
            lo[k] = position[:, k].min() if n > 0 else 0.0
            span = (position[:, k].max() - lo[k]) if n > 0 else 0.0
        ncell[k] = max(1, int(span / cell_min))
        size[k] = span / ncell[k] if span > 0.0 else cell_min
    # Keep the grid no larger than a few cells per sphere (a sparse scene in a tall box).
    while ncell[0] * ncell[1] * ncell[2] > 4 * n + 64:
        k = np.argmax(ncell)
        if periodic[k] and ncell[k] <= 3:
            break
        ncell[k] = max(1, ncell[k] // 2)
        span = box_length[k] if periodic[k] else position[:, k].max() - lo[k]
        size[k] = span / ncell[k] if span > 0.0 else cell_min
    return lo, size, ncell


@njit(cache=True)
def _bin(position, lo, size, ncell):
    n = position.shape[0]
    cell_of = np.empty(n, dtype=np.int64)
    for i in range(n):
        c = 0
        for k in range(3):
            ck = int((position[i, k] - lo[k]) / size[k])
            ck = min(max(ck, 0), ncell[k] - 1)
            c = c * ncell[k] + ck
        cell_of[i] = c
    total = ncell[0] * ncell[1] * ncell[2]
    cell_start = np.zeros(total + 1, dtype=np.int64)
    for i in range(n):
        cell_start[cell_of[i] + 1] += 1
    for c in range(total):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    members = np.empty(n, dtype=np.int64)
    for i in range(n):
        members[fill[cell_of[i]]] = i
        fill[cell_of[i]] += 1
    return cell_of, cell_start, members


@njit(cache=True)
def _visit(i, position, radius, skin, bonds, box_length, periodic, lo, size, ncell, cell_start, members,
           out_j, out_image, offset, count_only):
    """Count (and unless count_only, write from offset) the list partners j > i of sphere i."""
    c = np.empty(3, dtype=np.int64)
    for k in range(3):
        ck = int((position[i, k] - lo[k]) / size[k])
        c[k] = min(max(ck, 0), ncell[k] - 1)
    found = 0
    for ox in range(-1, 2):
        cx = c[0] + ox
        if periodic[0]:
            cx %= ncell[0]
        elif cx < 0 or cx >= ncell[0]:
            continue
        if ncell[0] == 1 and ox != 0:
            continue
        for oy in range(-1, 2):
            cy = c[1] + oy
            if periodic[1]:
                cy %= ncell[1]
            elif cy < 0 or cy >= ncell[1]:
                continue
            if ncell[1] == 1 and oy != 0:
                continue
            for oz in range(-1, 2):
                cz = c[2] + oz
                if periodic[2]:
                    cz %= ncell[2]
                elif cz < 0 or cz >= ncell[2]:
                    continue
                if ncell[2] == 1 and oz != 0:
                    continue
                if ncell[0] == 2 and ox == 1 and periodic[0]:
                    continue
                if ncell[1] == 2 and oy == 1 and periodic[1]:
                    continue
                if ncell[2] == 2 and oz == 1 and periodic[2]:
                    continue
                cell = (cx * ncell[1] + cy) * ncell[2] + cz
                for e in range(cell_start[cell], cell_start[cell + 1]):
                    j = members[e]
                    if j <= i:
                        continue
                    d0 = position[j, 0] - position[i, 0]
                    d1 = position[j, 1] - position[i, 1]
                    d2 = position[j, 2] - position[i, 2]
                    m0 = -np.round(d0 / box_length[0]) if periodic[0] else 0.0
                    m1 = -np.round(d1 / box_length[1]) if periodic[1] else 0.0
                    m2 = -np.round(d2 / box_length[2]) if periodic[2] else 0.0
                    d0 += m0 * box_length[0]
                    d1 += m1 * box_length[1]
                    d2 += m2 * box_length[2]
                    cut = radius[i] + radius[j] + skin
                    if d0 * d0 + d1 * d1 + d2 * d2 >= cut * cut:
                        continue
                    if _bonded(i, j, bonds):
                        continue
                    if not count_only:
                        out_j[offset + found] = j
                        out_image[offset + found, 0] = np.int8(m0)
                        out_image[offset + found, 1] = np.int8(m1)
                        out_image[offset + found, 2] = np.int8(m2)
                    found += 1
    return found


@njit(cache=True, parallel=True)
def build_pairs(position, radius, skin, bonds, box_length, periodic):
    """Pair list of ``position`` (already wrapped) for contacts within ``R_i + R_j + skin``."""
    n = position.shape[0]
    cell_min = 2.0 * (radius.max() if n > 0 else 0.0) + skin
    lo, size, ncell = _cell_grid(position, box_length, periodic, cell_min)
    cell_of, cell_start, members = _bin(position, lo, size, ncell)
    counts = np.zeros(n, dtype=np.int64)
    dummy_j = np.empty(0, dtype=np.int64)
    dummy_img = np.empty((0, 3), dtype=np.int8)
    for i in prange(n):
        counts[i] = _visit(i, position, radius, skin, bonds, box_length, periodic, lo, size, ncell,
                           cell_start, members, dummy_j, dummy_img, 0, True)
    start = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        start[i + 1] = start[i] + counts[i]
    npairs = start[n]
    pj = np.empty(npairs, dtype=np.int64)
    image = np.empty((npairs, 3), dtype=np.int8)
    for i in prange(n):
        _visit(i, position, radius, skin, bonds, box_length, periodic, lo, size, ncell, cell_start, members,
               pj, image, start[i], False)
        # Insertion sort of the row by j: rows come out in cell order.
        for a in range(start[i] + 1, start[i + 1]):
            key = pj[a]
            k0 = image[a, 0]
            k1 = image[a, 1]
            k2 = image[a, 2]
            b = a - 1
            while b >= start[i] and pj[b] > key:
                pj[b + 1] = pj[b]
                image[b + 1, 0] = image[b, 0]
                image[b + 1, 1] = image[b, 1]
                image[b + 1, 2] = image[b, 2]
                b -= 1
            pj[b + 1] = key
            image[b + 1, 0] = k0
            image[b + 1, 1] = k1
            image[b + 1, 2] = k2
    pi = np.empty(npairs, dtype=np.int64)
    for i in prange(n):
        for p in range(start[i], start[i + 1]):
            pi[p] = i
    rev_start = np.zeros(n + 1, dtype=np.int64)
    for p in range(npairs):
        rev_start[pj[p] + 1] += 1
    for i in range(n):
        rev_start[i + 1] += rev_start[i]
    fill = rev_start[:-1].copy()
    rev_pair = np.empty(npairs, dtype=np.int64)
    rev_slot = np.empty(npairs, dtype=np.int64)
    for p in range(npairs):
        rev_pair[fill[pj[p]]] = p
        rev_slot[p] = fill[pj[p]]
        fill[pj[p]] += 1
    return Pairs(pi, pj, image, start, rev_start, rev_pair, rev_slot,
                 np.zeros((npairs, 3)), np.zeros((npairs, 3)), np.zeros((npairs, 6)))


def pairs_from_state(state, prefix="pairs/"):
    """``Pairs`` from a ``Simulation.state()`` mapping; a state saved before ``rev_slot`` and
    ``rev_load`` existed (it has ``torque_j`` in pair order) gets them derived from its reverse index."""
    if prefix + "rev_slot" in state:
        return Pairs(*[np.array(state[prefix + k]) for k in Pairs._fields])
    rev_pair = np.array(state[prefix + "rev_pair"])
    rev_slot = np.empty_like(rev_pair)
    rev_slot[rev_pair] = np.arange(rev_pair.shape[0])
    rev_load = np.concatenate([np.array(state[prefix + "force_j"])[rev_pair],
                               np.array(state[prefix + "torque_j"])[rev_pair]], axis=1).reshape(-1, 6)
    fields = {k: np.array(state[prefix + k]) for k in Pairs._fields if k not in ("rev_slot", "rev_load")}
    return Pairs(**fields, rev_slot=rev_slot, rev_load=rev_load)


@njit(cache=True, parallel=True)
def carry_history(old, old_history, new):
    """Tangential history of the new list, copied from the old one for pairs present in both."""
    n = new.start.shape[0] - 1
    history = np.zeros((new.i.shape[0], 3))
    for i in prange(n):
        a0 = old.start[i]
        a1 = old.start[i + 1]
        for p in range(new.start[i], new.start[i + 1]):
            j = new.j[p]
            lo = a0
            hi = a1
            while lo < hi:
                mid = (lo + hi) // 2
                if old.j[mid] < j:
                    lo = mid + 1
                else:
                    hi = mid
            if lo < a1 and old.j[lo] == j:
                history[p, 0] = old_history[lo, 0]
                history[p, 1] = old_history[lo, 1]
                history[p, 2] = old_history[lo, 2]
    return history
