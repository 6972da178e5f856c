"""Hertz-Mindlin contact with Coulomb friction and restitution-calibrated damping.

Between spheres that are not bonded, and between a sphere and a wall (the wall as a sphere of infinite
radius and mass). Overlap ``delta = R_i + R_j - |d|``, unit normal ``n`` from i to j::

    normal      F_n = 4/3 E* sqrt(R* delta) delta  -  gamma_n v_n            (Hertz 1882)
    tangential  F_t = -k_t xi - gamma_t v_t,   k_t = 8 G* sqrt(R* delta),  |F_t| <= mu |F_n|   (Mindlin 1949)
    damping     gamma_n = c sqrt(S_n m*),  S_n = 2 E* sqrt(R* delta);   gamma_t = c sqrt(S_t m*),  S_t = 8 G* sqrt(R* delta)
    1/E* = (1-nu_i^2)/E_i + (1-nu_j^2)/E_j,  1/G* = 2(2-nu_i)(1+nu_i)/E_i + 2(2-nu_j)(1+nu_j)/E_j,
    1/R* = 1/R_i + 1/R_j,  1/m* = 1/m_i + 1/m_j.

The damping has the delta^(1/4) scaling of Tsuji, Tanaka & Ishida (1992, Powder Technol. 71:239) in the
form used by LIGGGHTS (``gamma = -2 sqrt(5/6) beta sqrt(S m*)``). For this model the coefficient of
restitution depends on ``c`` alone, not on the impact speed (shown by scaling, see
``restitution_damping_coefficient``), which solves the dimensionless collision once per ``e``, so a
head-on collision restitutes ``e`` (``tests/test_contacts.py``). LIGGGHTS's closed form,
``c = 2 sqrt(5/6) |beta|`` with ``beta = ln e / sqrt(ln^2 e + pi^2)``, gives the same ``c`` within 2e-6 for
e = 0.01-0.999 (measured 2026-12-21; the residual is the solve's own, a steady +1e-6): until then this
docstring said, unmeasured, that the closed form missed the Hertzian restitution by several per cent.
So a LIGGGHTS deck with our ``e`` has our dashpot (``benchmarks/vs_liggghts.py``).

The tangential spring ``xi`` is the contact's history: it is rotated onto the current tangent plane
(magnitude kept) each step, grows by ``v_t dt`` and, when sliding, is reset to the length that carries the
Coulomb force, ``xi = -(F_t + gamma_t v_t) / k_t`` (as LAMMPS ``gran/hertz/history``).
"""
import functools
import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

from ._jit import BLOCK
from ._quaternion import cross

#: Contact law parameters for one pair of materials.
ContactLaw = namedtuple("ContactLaw", ["e_eff", "g_eff", "friction", "damping_coefficient"])


def effective_moduli(e1, nu1, e2, nu2):
    """(E*, G*) of two elastic materials (Hertz, Mindlin). A rigid body has e = inf."""
    inv_e = (1.0 - nu1**2) / e1 + (1.0 - nu2**2) / e2
    inv_g = 2.0 * (2.0 - nu1) * (1.0 + nu1) / e1 + 2.0 * (2.0 - nu2) * (1.0 + nu2) / e2
    return 1.0 / inv_e, 1.0 / inv_g


@njit(cache=True)
def _rebound_speed(c):
    """Rebound speed of the dimensionless damped Hertz collision x'' = -x^1.5 - a x^0.25 x', x(0)=0, x'(0)=1.

    With delta = delta0 x, t = (delta0/v) tau and delta0 = (m* v^2 / k)^(2/5), k = 4/3 E* sqrt(R*), the
    damping term becomes a = c sqrt(3/2) whatever E*, R*, m* and v: restitution depends on c alone.
    Integrated with RK4 at 1e-4 of the collision time. A dashpot so strong that the spheres have not
    separated after 50 dimensionless times (an elastic collision takes 3.2) counts as no rebound:
    the separation then creeps towards zero, and without the cap the loop would never end.
    """
    a = c * math.sqrt(1.5)
    h = 1e-4
    x = 0.0
    u = 1.0
    for _ in range(500_000):
        k1x = u
        k1u = -max(x, 0.0) ** 1.5 - a * max(x, 0.0) ** 0.25 * u
        x2 = x + 0.5 * h * k1x
        u2 = u + 0.5 * h * k1u
        k2x = u2
        k2u = -max(x2, 0.0) ** 1.5 - a * max(x2, 0.0) ** 0.25 * u2
        x3 = x + 0.5 * h * k2x
        u3 = u + 0.5 * h * k2u
        k3x = u3
        k3u = -max(x3, 0.0) ** 1.5 - a * max(x3, 0.0) ** 0.25 * u3
        x4 = x + h * k3x
        u4 = u + h * k3u
        k4x = u4
        k4u = -max(x4, 0.0) ** 1.5 - a * max(x4, 0.0) ** 0.25 * u4
        xn = x + h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        un = u + h / 6.0 * (k1u + 2 * k2u + 2 * k3u + k4u)
        if xn <= 0.0:
            # Linear interpolation of the velocity at the crossing.
            frac = x / (x - xn)
            return -(u + frac * (un - u))
        x, u = xn, un
    return 0.0


@functools.lru_cache(maxsize=64)
def restitution_damping_coefficient(restitution):
    """The ``c`` for which a head-on damped Hertz collision has coefficient of restitution ``e``."""
    if not 0.0 < restitution <= 1.0:
        raise ValueError(f"restitution must be in (0, 1], got {restitution}")
    if restitution == 1.0:
        return 0.0
    lo, hi = 0.0, 1.0
    while _rebound_speed(hi) > restitution:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _rebound_speed(mid) > restitution:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def contact_law(e1, nu1, e2, nu2, friction, restitution):
    e_eff, g_eff = effective_moduli(e1, nu1, e2, nu2)
    return ContactLaw(e_eff, g_eff, float(friction), restitution_damping_coefficient(restitution))


@njit(cache=True, _nrt=False, inline="always")
def hertz_mindlin(delta, nx, ny, nz, vx, vy, vz, r_eff, m_eff, law, history, row, dt):
    """Force on body j of a contact of overlap ``delta`` > 0, normal n (i -> j), relative velocity v
    (j's contact point minus i's). ``history`` [*, 3] or None (frictionless: no tangential work at all)."""
    sqrt_rd = math.sqrt(r_eff * delta)
    vn = vx * nx + vy * ny + vz * nz
    s_n = 2.0 * law.e_eff * sqrt_rd
    gamma_n = law.damping_coefficient * math.sqrt(s_n * m_eff)
    fn = (2.0 / 3.0) * s_n * delta - gamma_n * vn
    fx = fn * nx
    fy = fn * ny
    fz = fn * nz
    if history is not None:
        tx = vx - vn * nx
        ty = vy - vn * ny
        tz = vz - vn * nz
        hx = history[row, 0]
        hy = history[row, 1]
        hz = history[row, 2]
        old = hx * hx + hy * hy + hz * hz
        if old > 0.0:
            hn = hx * nx + hy * ny + hz * nz
            hx -= hn * nx
            hy -= hn * ny
            hz -= hn * nz
            new = hx * hx + hy * hy + hz * hz
            if new > 0.0:
                scale = math.sqrt(old / new)
                hx *= scale
                hy *= scale
                hz *= scale
        hx += tx * dt
        hy += ty * dt
        hz += tz * dt
        s_t = 8.0 * law.g_eff * sqrt_rd
        gamma_t = law.damping_coefficient * math.sqrt(s_t * m_eff)
        ftx = -s_t * hx - gamma_t * tx
        fty = -s_t * hy - gamma_t * ty
        ftz = -s_t * hz - gamma_t * tz
        ft2 = ftx * ftx + fty * fty + ftz * ftz
        limit = law.friction * abs(fn)
        if ft2 > limit * limit:
            scale = limit / math.sqrt(ft2)
            ftx *= scale
            fty *= scale
            ftz *= scale
            hx = -(ftx + gamma_t * tx) / s_t
            hy = -(fty + gamma_t * ty) / s_t
            hz = -(ftz + gamma_t * tz) / s_t
        history[row, 0] = hx
        history[row, 1] = hy
        history[row, 2] = hz
        fx += ftx
        fy += fty
        fz += ftz
    return fx, fy, fz


@njit(cache=True, _nrt=False, fastmath={"contract"})
def _pair_forces_block(lo, hi, position, velocity, angular_velocity, radius, mass, same, pairs, law, history,
                       box_length, dt):
    pi = pairs.i
    pj = pairs.j
    image = pairs.image
    force_j = pairs.force_j
    torque_i = pairs.torque_i
    rev_slot = pairs.rev_slot
    rev_load = pairs.rev_load
    for p in range(lo, hi):
        i = pi[p]
        j = pj[p]
        dx = position[j, 0] - position[i, 0] + image[p, 0] * box_length[0]
        dy = position[j, 1] - position[i, 1] + image[p, 1] * box_length[1]
        dz = position[j, 2] - position[i, 2] + image[p, 2] * box_length[2]
        # One radius and one mass for all (``same``, integrator.SphereConstants): no loads of j's
        # entries, which lie anywhere in memory on a large mat.
        if same.same:
            ri = rj = same.radius
        else:
            ri = radius[i]
            rj = radius[j]
        rsum = ri + rj
        dist2 = dx * dx + dy * dy + dz * dz
        if dist2 >= rsum * rsum:
            for k in range(3):
                force_j[p, k] = 0.0
                torque_i[p, k] = 0.0
            q = rev_slot[p]
            for k in range(6):
                rev_load[q, k] = 0.0
            if history is not None:
                history[p, 0] = 0.0
                history[p, 1] = 0.0
                history[p, 2] = 0.0
            continue
        dist = math.sqrt(dist2)
        inv = 1.0 / dist
        nx = dx * inv
        ny = dy * inv
        nz = dz * inv
        delta = rsum - dist
        ci = ri - 0.5 * delta
        cj = rj - 0.5 * delta
        # Velocity of j's contact point minus i's: v + w x (c n) with the lever of each sphere.
        ax, ay, az = cross(angular_velocity[i, 0], angular_velocity[i, 1], angular_velocity[i, 2],
                           ci * nx, ci * ny, ci * nz)
        bx, by, bz = cross(angular_velocity[j, 0], angular_velocity[j, 1], angular_velocity[j, 2],
                           -cj * nx, -cj * ny, -cj * nz)
        vx = velocity[j, 0] + bx - velocity[i, 0] - ax
        vy = velocity[j, 1] + by - velocity[i, 1] - ay
        vz = velocity[j, 2] + bz - velocity[i, 2] - az
        if same.same:
            mi = mj = same.mass
        else:
            mi = mass[i]
            mj = mass[j]
        r_eff = ri * rj / rsum
        m_eff = mi * mj / (mi + mj)
        fx, fy, fz = hertz_mindlin(delta, nx, ny, nz, vx, vy, vz, r_eff, m_eff, law, history, p, dt)
        force_j[p, 0] = fx
        force_j[p, 1] = fy
        force_j[p, 2] = fz
        # Torque on i: (c_i n) x (-F_j); on j: (-c_j n) x F_j.
        tx, ty, tz = cross(nx, ny, nz, fx, fy, fz)
        torque_i[p, 0] = -ci * tx
        torque_i[p, 1] = -ci * ty
        torque_i[p, 2] = -ci * tz
        q = rev_slot[p]
        rev_load[q, 0] = fx
        rev_load[q, 1] = fy
        rev_load[q, 2] = fz
        rev_load[q, 3] = -cj * tx
        rev_load[q, 4] = -cj * ty
        rev_load[q, 5] = -cj * tz


@njit(cache=True, _nrt=False, parallel=True)
def compute_pair_forces(position, velocity, angular_velocity, radius, mass, same, pairs, law, history,
                        box_length, dt):
    """Contact force and torques of every listed pair into ``pairs.force_j``/``torque_i`` (pair order)
    and ``pairs.rev_load`` (j's force and torque, in the order the gather reads them).
    ``same``: the radius and mass of every sphere when they share them (``integrator.sphere_constants``)."""
    npairs = pairs.i.shape[0]
    for blk in prange((npairs + BLOCK - 1) // BLOCK):
        _pair_forces_block(blk * BLOCK, min(npairs, (blk + 1) * BLOCK), position, velocity, angular_velocity,
                           radius, mass, same, pairs, law, history, box_length, dt)


@njit(cache=True, _nrt=False, inline="always")
def gather_pair_load(sphere, pairs):
    """Sum of contact forces and torques on one sphere in the fixed order of its pair lists."""
    fx = fy = fz = tx = ty = tz = 0.0
    for p in range(pairs.start[sphere], pairs.start[sphere + 1]):
        fx -= pairs.force_j[p, 0]
        fy -= pairs.force_j[p, 1]
        fz -= pairs.force_j[p, 2]
        tx += pairs.torque_i[p, 0]
        ty += pairs.torque_i[p, 1]
        tz += pairs.torque_i[p, 2]
    rev_load = pairs.rev_load
    for e in range(pairs.rev_start[sphere], pairs.rev_start[sphere + 1]):
        fx += rev_load[e, 0]
        fy += rev_load[e, 1]
        fz += rev_load[e, 2]
        tx += rev_load[e, 3]
        ty += rev_load[e, 4]
        tz += rev_load[e, 5]
    return fx, fy, fz, tx, ty, tz


@njit(cache=True, inline="always")
def _pair_overlap(p, position, radius, pairs, box_length):
    """Overlap (m; negative: gap) of listed pair p, by the image stored in the list."""
    i = pairs.i[p]
    j = pairs.j[p]
    dx = position[j, 0] - position[i, 0] + pairs.image[p, 0] * box_length[0]
    dy = position[j, 1] - position[i, 1] + pairs.image[p, 1] * box_length[1]
    dz = position[j, 2] - position[i, 2] + pairs.image[p, 2] * box_length[2]
    return radius[i] + radius[j] - math.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True)
def pair_overlaps(position, radius, pairs, box_length):
    """Overlap of every listed pair (m; negative: not touching)."""
    out = np.empty(pairs.i.shape[0])
    for p in range(pairs.i.shape[0]):
        out[p] = _pair_overlap(p, position, radius, pairs, box_length)
    return out


@njit(cache=True)
def contact_energy(position, radius, pairs, law, history, box_length):
    """Elastic energy stored in sphere-sphere contacts (J): Hertz 8/15 E* sqrt(R*) delta^2.5 plus the
    tangential spring 1/2 k_t |xi|^2; and the number of touching pairs. Summed in pair order."""
    energy = 0.0
    touching = 0
    for p in range(pairs.i.shape[0]):
        delta = _pair_overlap(p, position, radius, pairs, box_length)
        if delta <= 0.0:
            continue
        i = pairs.i[p]
        j = pairs.j[p]
        touching += 1
        r_eff = radius[i] * radius[j] / (radius[i] + radius[j])
        energy += (8.0 / 15.0) * law.e_eff * math.sqrt(r_eff) * delta**2.5
        if history is not None:
            k_t = 8.0 * law.g_eff * math.sqrt(r_eff * delta)
            energy += 0.5 * k_t * (history[p, 0] ** 2 + history[p, 1] ** 2 + history[p, 2] ** 2)
    return energy, touching


@njit(cache=True)
def max_overlap_ratio(position, radius, pairs, box_length):
    """Largest contact overlap / smaller radius over listed pairs, and the sphere (i) it is on."""
    worst = 0.0
    where = -1
    for p in range(pairs.i.shape[0]):
        i = pairs.i[p]
        ratio = _pair_overlap(p, position, radius, pairs, box_length) / min(radius[i], radius[pairs.j[p]])
        if not ratio <= worst:
            worst = ratio
            where = i
    return worst, where
