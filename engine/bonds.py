"""Fibre bonds: four-mode elastic beam bonds between consecutive spheres of a fibre.

Model (thesis Appendix I, stiffnesses per mode)::

    normal   k_n = E_b A / l_b      shear    k_s = G_b A / l_b
    twist    k_t = G_b J / l_b      bending  k_b = E_b I / l_b
    A = pi r^2,  I = pi r^4 / 4,  J = pi r^4 / 2   (circular cross-section of the sphere, radius r)

The thesis gives the stiffnesses but not how a bond measures its deformation. We use the total (not
incremental) strain measures of a discretised geometrically exact Cosserat rod with frames on the
nodes (Lang, Linn & Arnold 2011, "Multi-body dynamics simulation of geometrically exact Cosserat rods",
Multibody Syst. Dyn. 25:285-312), evaluated in the bond's mid frame as in the rotational bonded-particle
model of Wang (2009, "A new algorithm to model the dynamics of 3-D bonded rigid bodies with rotations",
Acta Geotech. 4:117-127):

* Each sphere carries an orientation ``q``. At bond creation each end stores the bond frame ``f0`` (its
  z axis along the bond) in its own body frame, so the rest state is the initial geometry: a curled fibre
  is stress-free, and the result does not depend on which sphere is listed first.
* The relative rotation ``r = f_i* f_j`` of the two end frames, as a rotation vector ``theta = log(r)``,
  has the same components in the end frame and in the mid frame ``f_m = f_i sqrt(r)``: ``theta_z`` is
  twist, ``(theta_x, theta_y)`` is bending. Torque on j: ``-R_m diag(k_b, k_b, k_t) theta``, on i the
  opposite.
* The bond vector in the mid frame, ``s = R_m^T d - (0, 0, l_0)``, gives stretch (``s_z``) and shear
  (``s_x, s_y``, the chord's tilt against the mid frame: Timoshenko shear). Force on j:
  ``F_j = -R_m diag(k_s, k_s, k_n) s``, ``F_i = -F_j``; the couple ``d x F_j`` is balanced by
  ``-(d x F_j)/2`` on each sphere, so linear and angular momentum are conserved exactly.

For small deflections a clamped chain of N bonds gives the cantilever tip deflection
``F L^3/(3EI) (1 + 1/(4 N^2)) + F L/(G A)``: the bending part is a trapezoid rule over exact nodal
rotations (derivation in ``tests/test_bonds.py``).

Optional bond damping is a dashpot per mode on the strain rates, ``c = 2 zeta sqrt(m_eff k)`` with a
damping ratio ``zeta``: a physical viscosity, so it does not change when dt changes.
"""
import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

from ._jit import BLOCK
from ._quaternion import cross, fma, mat_t_vec, mat_vec, qconj_mul, qlog, qmatrix, qmul

MODES = ("normal", "shear", "twist", "bending")

#: Arrays of the bond table, one row per bond. ``stiffness``/``damping`` columns follow ``MODES``.
Bonds = namedtuple(
    "Bonds",
    [
        "i", "j",            # [nb] int64 sphere indices
        "rest_qi", "rest_qj",  # [nb, 4] bond frame in each end's body frame
        "length0",           # [nb] rest length (m)
        "stiffness",         # [nb, 4] k_n, k_s (N/m), k_t, k_b (N m/rad)
        "image",             # [nb, 3] int8 periodic image of j seen from i
        "force_j",           # [nb, 3] output: force on j (on i: the negative)
        "torque_i", "torque_j",  # [nb, 3] outputs
        "sphere_start",      # [n + 1] CSR: bonds of each sphere
        "sphere_bond",       # [2 nb] bond index
        "sphere_is_j",       # [2 nb] uint8: 1 if the sphere is the bond's j end
    ],
)


def section_stiffness(radius, length, youngs_modulus, poisson_ratio):
    """Per-mode stiffness ``[k_n, k_s, k_t, k_b]`` of a bond of circular section (thesis Appendix I)."""
    shear_modulus = youngs_modulus / (2.0 * (1.0 + poisson_ratio))
    area = math.pi * radius**2
    second_moment = math.pi * radius**4 / 4.0
    polar_moment = math.pi * radius**4 / 2.0
    return np.array(
        [
            youngs_modulus * area / length,
            shear_modulus * area / length,
            shear_modulus * polar_moment / length,
            youngs_modulus * second_moment / length,
        ]
    )


@njit(cache=True)
def _rest_state(bond_i, bond_j, position, orientation, box_length, periodic, rest_qi, rest_qj, length0, image):
    """Fill the rest state of each bond from the current geometry; returns -1, or the first bad bond.

    Per bond: the vector d from i to j by minimum image in periodic axes, its length, the frame
    ``f0`` rotating e_z onto d / |d| by the shortest arc (((1 + c), -n_y, n_x, 0) normalised, or
    (0, 1, 0, 0) where d points down -z), and f0 in each end's body frame, ``q_i* f0`` and ``q_j* f0``.
    Norms are summed in ``vector_norm``'s fused order, so the bits do not depend on the machine.
    """
    for b in range(bond_i.shape[0]):
        i = bond_i[b]
        j = bond_j[b]
        if i == j:
            return b
        d0 = position[j, 0] - position[i, 0]
        d1 = position[j, 1] - position[i, 1]
        d2 = position[j, 2] - position[i, 2]
        if periodic[0]:
            image[b, 0] = -int(np.rint(d0 / box_length[0]))
            d0 += image[b, 0] * box_length[0]
        if periodic[1]:
            image[b, 1] = -int(np.rint(d1 / box_length[1]))
            d1 += image[b, 1] * box_length[1]
        if periodic[2]:
            image[b, 2] = -int(np.rint(d2 / box_length[2]))
            d2 += image[b, 2] * box_length[2]
        length = math.sqrt(fma(d2, d2, fma(d1, d1, d0 * d0)))
        if length == 0.0:
            return b
        nx = d0 / length
        ny = d1 / length
        nz = d2 / length
        if nz < -1.0 + 1e-12:
            fw, fx, fy, fz = 0.0, 1.0, 0.0, 0.0
        else:
            qw = 1.0 + nz
            qx = -ny
            qy = nx
            norm = math.sqrt(fma(qy, qy, fma(qx, qx, qw * qw)))
            fw, fx, fy, fz = qw / norm, qx / norm, qy / norm, 0.0
        rest_qi[b, 0], rest_qi[b, 1], rest_qi[b, 2], rest_qi[b, 3] = qconj_mul(
            orientation[i, 0], orientation[i, 1], orientation[i, 2], orientation[i, 3], fw, fx, fy, fz)
        rest_qj[b, 0], rest_qj[b, 1], rest_qj[b, 2], rest_qj[b, 3] = qconj_mul(
            orientation[j, 0], orientation[j, 1], orientation[j, 2], orientation[j, 3], fw, fx, fy, fz)
        length0[b] = length
    return -1


@njit(cache=True)
def _sphere_bonds(bond_i, bond_j, n):
    """CSR of each sphere's bonds, in bond order: start [n + 1], bond index and is-j flag [2 nb]."""
    nb = bond_i.shape[0]
    start = np.zeros(n + 1, dtype=np.int64)
    for b in range(nb):
        start[bond_i[b] + 1] += 1
        start[bond_j[b] + 1] += 1
    for s in range(n):
        start[s + 1] += start[s]
    fill = start[:-1].copy()
    sphere_bond = np.zeros(2 * nb, dtype=np.int64)
    sphere_is_j = np.zeros(2 * nb, dtype=np.uint8)
    for b in range(nb):
        i = bond_i[b]
        j = bond_j[b]
        sphere_bond[fill[i]] = b
        fill[i] += 1
        sphere_bond[fill[j]] = b
        sphere_is_j[fill[j]] = 1
        fill[j] += 1
    return start, sphere_bond, sphere_is_j


def make_bonds(pairs, position, orientation, stiffness, box_length, periodic):
    """Bond table for ``pairs`` [nb, 2] with the current geometry as rest state.

    ``stiffness`` is [nb, 4] (see ``MODES``). Bond vectors use the minimum image in periodic axes.
    Raises ValueError naming the first bond that joins a sphere to itself or two spheres at one place.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    nb = pairs.shape[0]
    n = position.shape[0]
    bond_i = pairs[:, 0].copy()
    bond_j = pairs[:, 1].copy()
    if nb and (min(bond_i.min(), bond_j.min()) < 0 or max(bond_i.max(), bond_j.max()) >= n):
        raise ValueError(f"bond pairs name spheres outside 0..{n - 1}")
    rest_qi = np.zeros((nb, 4))
    rest_qj = np.zeros((nb, 4))
    length0 = np.zeros(nb)
    image = np.zeros((nb, 3), dtype=np.int8)
    bad = _rest_state(bond_i, bond_j, np.ascontiguousarray(position, dtype=np.float64),
                      np.ascontiguousarray(orientation, dtype=np.float64),
                      np.asarray(box_length, dtype=np.float64), np.asarray(periodic, dtype=np.uint8),
                      rest_qi, rest_qj, length0, image)
    if bad >= 0:
        i, j = int(bond_i[bad]), int(bond_j[bad])
        if i == j:
            raise ValueError(f"bond {bad} joins sphere {i} to itself")
        raise ValueError(f"bond {bad} joins spheres {i} and {j} at the same position")
    start, sphere_bond, sphere_is_j = _sphere_bonds(bond_i, bond_j, n)
    return Bonds(
        bond_i, bond_j, rest_qi, rest_qj, length0,
        np.ascontiguousarray(stiffness, dtype=np.float64).reshape(nb, 4), image,
        np.zeros((nb, 3)), np.zeros((nb, 3)), np.zeros((nb, 3)),
        start, sphere_bond, sphere_is_j,
    )


def bond_damping(bonds, mass, inertia, damping_ratio):
    """Dashpot coefficients [nb, 4] for a damping ratio ``zeta`` per mode: ``c = 2 zeta sqrt(m_eff k)``."""
    mi, mj = mass[bonds.i], mass[bonds.j]
    ii, ij = inertia[bonds.i], inertia[bonds.j]
    m_eff = mi * mj / (mi + mj)
    i_eff = ii * ij / (ii + ij)
    eff = np.stack([m_eff, m_eff, i_eff, i_eff], axis=1)
    return 2.0 * damping_ratio * np.sqrt(eff * bonds.stiffness)


@njit(cache=True, _nrt=False, inline="always")
def _bond_geometry(b, position, orientation, bonds, box_length):
    """Mid frame (row-major rotation matrix), lab bond vector, mid-frame bond vector and relative
    rotation vector of bond b."""
    i = bonds.i[b]
    j = bonds.j[b]
    dx = position[j, 0] - position[i, 0] + bonds.image[b, 0] * box_length[0]
    dy = position[j, 1] - position[i, 1] + bonds.image[b, 1] * box_length[1]
    dz = position[j, 2] - position[i, 2] + bonds.image[b, 2] * box_length[2]
    ri = bonds.rest_qi[b]
    rj = bonds.rest_qj[b]
    fi = qmul(orientation[i, 0], orientation[i, 1], orientation[i, 2], orientation[i, 3],
              ri[0], ri[1], ri[2], ri[3])
    fj = qmul(orientation[j, 0], orientation[j, 1], orientation[j, 2], orientation[j, 3],
              rj[0], rj[1], rj[2], rj[3])
    rw, rx, ry, rz = qconj_mul(fi[0], fi[1], fi[2], fi[3], fj[0], fj[1], fj[2], fj[3])
    # q and -q are the same rotation: take the end frame of j on the side of i's.
    sign = 1.0
    if rw < 0.0:
        sign = -1.0
        rw, rx, ry, rz = -rw, -rx, -ry, -rz
    # Mid frame f_i sqrt(r) = (f_i + f_j) / |f_i + f_j| (the quaternion slerp half-way point).
    mw = fi[0] + sign * fj[0]
    mx = fi[1] + sign * fj[1]
    my = fi[2] + sign * fj[2]
    mz = fi[3] + sign * fj[3]
    tx, ty, tz = qlog(rw, rx, ry, rz)
    if rx * rx + ry * ry + rz * rz < 2.5e-3:
        # Below 0.1 rad (as in qlog), |f_i + f_j| = sqrt(2 (1 + r_w)) for unit end frames, by its series
        # in d = 1 - r_w (first term left out 1e-20 relative): no square root, no division.
        d = 1.0 - rw
        inv = 0.5 + d * (0.125 + d * (3.0 / 64.0 + d * (5.0 / 256.0 + d * (35.0 / 4096.0
                                                                 + d * (63.0 / 16384.0)))))
    else:
        inv = 1.0 / math.sqrt(mw * mw + mx * mx + my * my + mz * mz)
    m = qmatrix(mw * inv, mx * inv, my * inv, mz * inv)
    sx, sy, sz = mat_t_vec(m, dx, dy, dz)
    sz -= bonds.length0[b]
    return m, (dx, dy, dz), (sx, sy, sz), (tx, ty, tz)


@njit(cache=True, _nrt=False, fastmath={"contract"})
def _bond_forces_block(lo, hi, position, velocity, orientation, angular_velocity, bonds, damping, box_length):
    for b in range(lo, hi):
        m, d, s, t = _bond_geometry(b, position, orientation, bonds, box_length)
        k = bonds.stiffness[b]
        # Local force on j and torque on j, mid frame.
        flx = -k[1] * s[0]
        fly = -k[1] * s[1]
        flz = -k[0] * s[2]
        tlx = -k[3] * t[0]
        tly = -k[3] * t[1]
        tlz = -k[2] * t[2]
        if damping is not None:
            i = bonds.i[b]
            j = bonds.j[b]
            c = damping[b]
            wx = 0.5 * (angular_velocity[i, 0] + angular_velocity[j, 0])
            wy = 0.5 * (angular_velocity[i, 1] + angular_velocity[j, 1])
            wz = 0.5 * (angular_velocity[i, 2] + angular_velocity[j, 2])
            cx, cy, cz = cross(wx, wy, wz, d[0], d[1], d[2])
            ux, uy, uz = mat_t_vec(m, velocity[j, 0] - velocity[i, 0] - cx,
                                   velocity[j, 1] - velocity[i, 1] - cy,
                                   velocity[j, 2] - velocity[i, 2] - cz)
            ox, oy, oz = mat_t_vec(m, angular_velocity[j, 0] - angular_velocity[i, 0],
                                   angular_velocity[j, 1] - angular_velocity[i, 1],
                                   angular_velocity[j, 2] - angular_velocity[i, 2])
            flx -= c[1] * ux
            fly -= c[1] * uy
            flz -= c[0] * uz
            tlx -= c[3] * ox
            tly -= c[3] * oy
            tlz -= c[2] * oz
        fx, fy, fz = mat_vec(m, flx, fly, flz)
        tx, ty, tz = mat_vec(m, tlx, tly, tlz)
        # Couple of the force pair, split equally between the two ends.
        hx, hy, hz = cross(d[0], d[1], d[2], fx, fy, fz)
        bonds.force_j[b, 0] = fx
        bonds.force_j[b, 1] = fy
        bonds.force_j[b, 2] = fz
        bonds.torque_j[b, 0] = tx - 0.5 * hx
        bonds.torque_j[b, 1] = ty - 0.5 * hy
        bonds.torque_j[b, 2] = tz - 0.5 * hz
        bonds.torque_i[b, 0] = -tx - 0.5 * hx
        bonds.torque_i[b, 1] = -ty - 0.5 * hy
        bonds.torque_i[b, 2] = -tz - 0.5 * hz


@njit(cache=True, _nrt=False, parallel=True)
def compute_bond_forces(position, velocity, orientation, angular_velocity, bonds, damping, box_length):
    """Fill ``bonds.force_j``, ``torque_i``, ``torque_j`` for every bond. ``damping``: [nb, 4] or None."""
    nb = bonds.i.shape[0]
    for blk in prange((nb + BLOCK - 1) // BLOCK):
        _bond_forces_block(blk * BLOCK, min(nb, (blk + 1) * BLOCK), position, velocity, orientation,
                           angular_velocity, bonds, damping, box_length)


@njit(cache=True, _nrt=False, inline="always")
def gather_bond_load(sphere, bonds):
    """Sum of bond forces and torques on one sphere, in the fixed order of its bond list."""
    fx = fy = fz = tx = ty = tz = 0.0
    for e in range(bonds.sphere_start[sphere], bonds.sphere_start[sphere + 1]):
        b = bonds.sphere_bond[e]
        if bonds.sphere_is_j[e]:
            fx += bonds.force_j[b, 0]
            fy += bonds.force_j[b, 1]
            fz += bonds.force_j[b, 2]
            tx += bonds.torque_j[b, 0]
            ty += bonds.torque_j[b, 1]
            tz += bonds.torque_j[b, 2]
        else:
            fx -= bonds.force_j[b, 0]
            fy -= bonds.force_j[b, 1]
            fz -= bonds.force_j[b, 2]
            tx += bonds.torque_i[b, 0]
            ty += bonds.torque_i[b, 1]
            tz += bonds.torque_i[b, 2]
    return fx, fy, fz, tx, ty, tz


@njit(cache=True)
def bond_energies(position, orientation, bonds, box_length):
    """Elastic energy per mode (J), summed in bond order: [normal, shear, twist, bending]."""
    e = np.zeros(4)
    for b in range(bonds.i.shape[0]):
        m, d, s, t = _bond_geometry(b, position, orientation, bonds, box_length)
        k = bonds.stiffness[b]
        e[0] += 0.5 * k[0] * s[2] * s[2]
        e[1] += 0.5 * k[1] * (s[0] * s[0] + s[1] * s[1])
        e[2] += 0.5 * k[2] * t[2] * t[2]
        e[3] += 0.5 * k[3] * (t[0] * t[0] + t[1] * t[1])
    return e


@njit(cache=True)
def max_bond_strain(position, orientation, bonds, box_length):
    """Largest |stretch| / l_0 over bonds and its bond index (stability guard)."""
    worst = 0.0
    where = -1
    for b in range(bonds.i.shape[0]):
        m, d, s, t = _bond_geometry(b, position, orientation, bonds, box_length)
        strain = math.sqrt(s[0] * s[0] + s[1] * s[1] + s[2] * s[2]) / bonds.length0[b]
        if not strain <= worst:  # also catches NaN
            worst = strain
            where = b
    return worst, where
