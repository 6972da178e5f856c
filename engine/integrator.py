"""Time integration: velocity Verlet with an exponential-map rotation update, and the step loop.

Order of one step (Verlet, in kick-drift-kick form; Allen & Tildesley 2017, sec. 3.2)::

    v += F/m dt/2,  w += T/I dt/2          half kick
    x += v dt,      q = exp(w dt) q        drift (q rotated by the rotation vector w dt)
    walls move; pair list rebuilt if a sphere moved more than skin/2 since the last build
    F, T = bonds + contacts + walls + body forces + applied loads     (velocity terms use the half-step v)
    v += F/m dt/2,  w += T/I dt/2          half kick

Spheres have isotropic inertia I = 2/5 m R^2, so Euler's equations reduce to I dw/dt = T (no gyroscopic
term) and the rotation over a step at constant half-step w is exactly exp(w dt): the scheme is second
order and time-reversible for conservative torques (Omelyan 1998, Comput. Phys. 12:97, for the
rotational leapfrog of this form). Within a chunk the closing half kick of one step, the opening half
kick of the next and its drift are one pass over the spheres (``gather_kick_drift``), but two adds, not
one fused full kick, so that chunked runs and checkpoints are bitwise exact.

Body forces (thesis Appendix I): ``F = m g - gamma v`` and ``T = -gamma_rot w``.
Constraints per sphere: translation fixed (it moves with its prescribed velocity, zero for a clamp),
rotation fixed (prescribed angular velocity), applied force and torque.

Every kernel writes only what its iteration owns: per-bond and per-pair loads first, then a per-sphere
gather in a fixed order, so results are bitwise the same on any number of threads.
"""
import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

from ._jit import BLOCK
from ._quaternion import qexp_rotvec, qmul
from .bonds import _bond_forces_block, compute_bond_forces, gather_bond_load, max_bond_strain
from .contact_hertz_mindlin import _pair_forces_block, compute_pair_forces, gather_pair_load, max_overlap_ratio
from .walls import max_wall_overlap_ratio, wall_load

Particles = namedtuple(
    "Particles",
    [
        "position", "velocity",              # [n, 3] m, m/s
        "orientation", "angular_velocity",   # [n, 4] unit quaternion (w, x, y, z), [n, 3] rad/s
        "force", "torque",                   # [n, 3] N, N m: loads at the end of the last chunk
        "radius", "mass", "inertia",         # [n] m, kg, kg m^2
        "inv_mass", "inv_inertia",           # [n]
        "position_at_build",                 # [n, 3] positions at the last pair-list build
        "block_displacement2",               # [n_blocks] largest squared displacement since the last
                                             # build, per block of BLOCK spheres
    ],
)

Body = namedtuple("Body", ["gx", "gy", "gz", "damping", "angular_damping"])

#: The radius, mass and inverse mass and inertia every sphere shares, when they all share them (one
#: fibre material of one diameter: every scene a spec builds); ``same`` False: the per-sphere arrays
#: of ``Particles`` hold them. The step kernels then read four numbers instead of 32 bytes a sphere:
#: the same values, so the same arithmetic bit for bit, with less memory traffic on a large mat.
SphereConstants = namedtuple("SphereConstants", ["same", "radius", "mass", "inv_mass", "inv_inertia"])


def sphere_constants(ps):
    """``SphereConstants`` of the particles: ``same`` when radius, mass, inverse mass and inverse inertia
    are each one value, exactly, on every sphere."""
    arrays = (ps.radius, ps.mass, ps.inv_mass, ps.inv_inertia)
    if ps.radius.shape[0] and all(bool(np.all(a == a[0])) for a in arrays):
        return SphereConstants(True, *(float(a[0]) for a in arrays))
    return SphereConstants(False, 0.0, 0.0, 0.0, 0.0)

Constraints = namedtuple(
    "Constraints",
    [
        "fixed_translation", "fixed_rotation",                  # [n] uint8
        "prescribed_velocity", "prescribed_angular_velocity",   # [n, 3]
        "applied_force", "applied_torque",                      # [n, 3]
    ],
)


def free_constraints(n):
    """Constraints of ``n`` spheres that constrain nothing and apply nothing (to be filled in)."""
    return Constraints(np.zeros(n, np.uint8), np.zeros(n, np.uint8), np.zeros((n, 3)), np.zeros((n, 3)),
                       np.zeros((n, 3)), np.zeros((n, 3)))

# Outcomes of a chunk.
DONE = 0
REBUILD = 1
GUARD = 2
# Guard codes.
GUARD_NONFINITE = 1
GUARD_OVERLAP = 2
GUARD_SPEED = 3
GUARD_BOND = 4
GUARD_WALL_OVERLAP = 5


@njit(cache=True, _nrt=False, inline="always")
def _kick_drift_sphere(i, ps, same, constraints, fx, fy, fz, tx, ty, tz, kick, dt):
    """Kick sphere i by ``kick`` seconds of the loads (fx .. tz), then drift it; returns its squared
    displacement since the last pair-list build.

    The one place a step's opening half kick and drift are written: a chunk's first step and every
    later step (``_gather_kick_drift_block``) run this same code, so a run split into chunks is
    bitwise one chunk.
    """
    s = (same.inv_mass if same.same else ps.inv_mass[i]) * kick
    r = (same.inv_inertia if same.same else ps.inv_inertia[i]) * kick
    vx = ps.velocity[i, 0] + fx * s
    vy = ps.velocity[i, 1] + fy * s
    vz = ps.velocity[i, 2] + fz * s
    wx = ps.angular_velocity[i, 0] + tx * r
    wy = ps.angular_velocity[i, 1] + ty * r
    wz = ps.angular_velocity[i, 2] + tz * r
    if constraints is not None:
        if constraints.fixed_translation[i]:
            vx = constraints.prescribed_velocity[i, 0]
            vy = constraints.prescribed_velocity[i, 1]
            vz = constraints.prescribed_velocity[i, 2]
        if constraints.fixed_rotation[i]:
            wx = constraints.prescribed_angular_velocity[i, 0]
            wy = constraints.prescribed_angular_velocity[i, 1]
            wz = constraints.prescribed_angular_velocity[i, 2]
    ps.velocity[i, 0] = vx
    ps.velocity[i, 1] = vy
    ps.velocity[i, 2] = vz
    ps.angular_velocity[i, 0] = wx
    ps.angular_velocity[i, 1] = wy
    ps.angular_velocity[i, 2] = wz
    px = ps.position[i, 0] + vx * dt
    py = ps.position[i, 1] + vy * dt
    pz = ps.position[i, 2] + vz * dt
    ps.position[i, 0] = px
    ps.position[i, 1] = py
    ps.position[i, 2] = pz
    ex = px - ps.position_at_build[i, 0]
    ey = py - ps.position_at_build[i, 1]
    ez = pz - ps.position_at_build[i, 2]
    rw, rx, ry, rz = qexp_rotvec(wx * dt, wy * dt, wz * dt)
    q = ps.orientation
    qw, qx, qy, qz = qmul(rw, rx, ry, rz, q[i, 0], q[i, 1], q[i, 2], q[i, 3])
    # Renormalise against rounding drift. The product of two unit quaternions has |q|^2 = 1 + e with e
    # of a few ulp, where 1/sqrt(1 + e) = 1 - e/2 + O(e^2) is exact to rounding (for |e| < 1e-8 the
    # first term left out is below 4e-17): no square root and no division on every sphere and step.
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    if abs(n2 - 1.0) < 1e-8:
        inv = 1.5 - 0.5 * n2
    else:
        inv = 1.0 / math.sqrt(n2)
    q[i, 0] = qw * inv
    q[i, 1] = qx * inv
    q[i, 2] = qy * inv
    q[i, 3] = qz * inv
    return ex * ex + ey * ey + ez * ez


@njit(cache=True, _nrt=False, fastmath={"contract"})
def _kick_drift_block(blk, lo, hi, ps, same, constraints, kick, dt):
    worst = 0.0
    force = ps.force
    torque = ps.torque
    for i in range(lo, hi):
        worst = max(worst, _kick_drift_sphere(i, ps, same, constraints, force[i, 0], force[i, 1], force[i, 2],
                                              torque[i, 0], torque[i, 1], torque[i, 2], kick, dt))
    ps.block_displacement2[blk] = worst


@njit(cache=True, _nrt=False, parallel=True)
def kick_drift(ps, same, constraints, kick, dt):
    """Half kick with the stored loads, then drift: the first half of a chunk's first step."""
    n = ps.position.shape[0]
    for blk in prange((n + BLOCK - 1) // BLOCK):
        _kick_drift_block(blk, blk * BLOCK, min(n, (blk + 1) * BLOCK), ps, same, constraints, kick, dt)


@njit(cache=True, _nrt=False, inline="always")
def _sphere_load(i, ps, same, bonds, pairs, walls, wall_history, constraints, body, dt):
    """Force and torque on sphere i: body forces, bonds, contacts, walls, applied loads, in that order.

    Returned, not stored: only a chunk's last step keeps them in ``ps.force``/``ps.torque``
    (``gather_kick``), for the next chunk's opening half kick. The steps between use them at once, and
    storing 48 bytes a sphere a step nobody reads is memory traffic the thesis-size mat pays for.
    """
    velocity = ps.velocity
    angular_velocity = ps.angular_velocity
    m = same.mass if same.same else ps.mass[i]
    fx = m * body.gx - body.damping * velocity[i, 0]
    fy = m * body.gy - body.damping * velocity[i, 1]
    fz = m * body.gz - body.damping * velocity[i, 2]
    tx = -body.angular_damping * angular_velocity[i, 0]
    ty = -body.angular_damping * angular_velocity[i, 1]
    tz = -body.angular_damping * angular_velocity[i, 2]
    if bonds is not None:
        a = gather_bond_load(i, bonds)
        fx += a[0]
        fy += a[1]
        fz += a[2]
        tx += a[3]
        ty += a[4]
        tz += a[5]
    if pairs is not None:
        a = gather_pair_load(i, pairs)
        fx += a[0]
        fy += a[1]
        fz += a[2]
        tx += a[3]
        ty += a[4]
        tz += a[5]
    if walls is not None:
        a = wall_load(i, ps.position, ps.velocity, ps.angular_velocity, ps.radius, ps.mass, same, walls,
                      wall_history, dt)
        fx += a[0]
        fy += a[1]
        fz += a[2]
        tx += a[3]
        ty += a[4]
        tz += a[5]
    if constraints is not None:
        fx += constraints.applied_force[i, 0]
        fy += constraints.applied_force[i, 1]
        fz += constraints.applied_force[i, 2]
        tx += constraints.applied_torque[i, 0]
        ty += constraints.applied_torque[i, 1]
        tz += constraints.applied_torque[i, 2]
    return fx, fy, fz, tx, ty, tz


@njit(cache=True, _nrt=False, inline="always")
def _kick_sphere(i, ps, same, constraints, fx, fy, fz, tx, ty, tz, kick):
    """Kick sphere i by ``kick`` seconds of the loads; constrained velocities stay prescribed."""
    s = (same.inv_mass if same.same else ps.inv_mass[i]) * kick
    r = (same.inv_inertia if same.same else ps.inv_inertia[i]) * kick
    ps.velocity[i, 0] += fx * s
    ps.velocity[i, 1] += fy * s
    ps.velocity[i, 2] += fz * s
    ps.angular_velocity[i, 0] += tx * r
    ps.angular_velocity[i, 1] += ty * r
    ps.angular_velocity[i, 2] += tz * r
    if constraints is not None:
        if constraints.fixed_translation[i]:
            for k in range(3):
                ps.velocity[i, k] = constraints.prescribed_velocity[i, k]
        if constraints.fixed_rotation[i]:
            for k in range(3):
                ps.angular_velocity[i, k] = constraints.prescribed_angular_velocity[i, k]


@njit(cache=True, _nrt=False, fastmath={"contract"})
def _gather_kick_block(lo, hi, ps, same, bonds, pairs, walls, wall_history, constraints, body, kick, dt):
    for i in range(lo, hi):
        fx, fy, fz, tx, ty, tz = _sphere_load(i, ps, same, bonds, pairs, walls, wall_history, constraints, body,
                                              dt)
        ps.force[i, 0] = fx
        ps.force[i, 1] = fy
        ps.force[i, 2] = fz
        ps.torque[i, 0] = tx
        ps.torque[i, 1] = ty
        ps.torque[i, 2] = tz
        _kick_sphere(i, ps, same, constraints, fx, fy, fz, tx, ty, tz, kick)


@njit(cache=True, _nrt=False, parallel=True)
def gather_kick(ps, same, bonds, pairs, walls, wall_history, constraints, body, kick, dt):
    """Loads on each sphere into ``ps.force``/``ps.torque``, then a kick of ``kick`` seconds: the
    second half of a chunk's last step (``kick`` 0: the loads of the current state only)."""
    n = ps.position.shape[0]
    for blk in prange((n + BLOCK - 1) // BLOCK):
        _gather_kick_block(blk * BLOCK, min(n, (blk + 1) * BLOCK), ps, same, bonds, pairs, walls,
                           wall_history, constraints, body, kick, dt)


@njit(cache=True, _nrt=False, fastmath={"contract"})
def _gather_kick_drift_block(blk, lo, hi, ps, same, bonds, pairs, walls, wall_history, constraints, body,
                             kick, dt):
    worst = 0.0
    for i in range(lo, hi):
        fx, fy, fz, tx, ty, tz = _sphere_load(i, ps, same, bonds, pairs, walls, wall_history, constraints, body,
                                              dt)
        _kick_sphere(i, ps, same, constraints, fx, fy, fz, tx, ty, tz, kick)
        worst = max(worst, _kick_drift_sphere(i, ps, same, constraints, fx, fy, fz, tx, ty, tz, kick, dt))
    ps.block_displacement2[blk] = worst


@njit(cache=True, _nrt=False, parallel=True)
def gather_kick_drift(ps, same, bonds, pairs, walls, wall_history, constraints, body, kick, dt):
    """Loads, the closing half kick of this step, the next step's opening half kick and its drift, in
    one pass over the spheres: the same arithmetic, in the same order, as ``gather_kick`` followed by
    ``kick_drift``, with one read of each sphere instead of two."""
    n = ps.position.shape[0]
    for blk in prange((n + BLOCK - 1) // BLOCK):
        _gather_kick_drift_block(blk, blk * BLOCK, min(n, (blk + 1) * BLOCK), ps, same, bonds, pairs, walls,
                                 wall_history, constraints, body, kick, dt)


@njit(cache=True, _nrt=False, parallel=True)
def compute_interactions(ps, same, bonds, bond_damping, pairs, law, history, box_length, dt):
    """Bond and contact loads in one parallel pass: bond blocks first, then pair blocks."""
    nb = 0 if bonds is None else bonds.i.shape[0]
    npairs = 0 if pairs is None else pairs.i.shape[0]
    bond_blocks = (nb + BLOCK - 1) // BLOCK
    pair_blocks = (npairs + BLOCK - 1) // BLOCK
    for blk in prange(bond_blocks + pair_blocks):
        if blk < bond_blocks:
            if bonds is not None:
                _bond_forces_block(blk * BLOCK, min(nb, (blk + 1) * BLOCK), ps.position, ps.velocity,
                                   ps.orientation, ps.angular_velocity, bonds, bond_damping, box_length)
        else:
            if pairs is not None:
                p = blk - bond_blocks
                _pair_forces_block(p * BLOCK, min(npairs, (p + 1) * BLOCK), ps.position, ps.velocity,
                                   ps.angular_velocity, ps.radius, ps.mass, same, pairs, law, history,
                                   box_length, dt)


@njit(cache=True, _nrt=False)
def _move_walls(walls, dt):
    if walls is not None:
        for w in range(walls.origin.shape[0]):
            for k in range(3):
                walls.origin[w, k] += walls.velocity[w, k] * dt


@njit(cache=True)
def check_guards(ps, bonds, pairs, walls, box_length, dt, max_overlap, max_step_fraction, max_bond_stretch):
    """(code, sphere, value) of the first failed stability guard, or (0, -1, 0.0)."""
    n = ps.position.shape[0]
    fastest = 0.0
    who = -1
    for i in range(n):
        ok = True
        for k in range(3):
            if not (math.isfinite(ps.position[i, k]) and math.isfinite(ps.velocity[i, k])
                    and math.isfinite(ps.angular_velocity[i, k])):
                ok = False
        if not ok:
            return GUARD_NONFINITE, i, np.nan
        v2 = ps.velocity[i, 0] ** 2 + ps.velocity[i, 1] ** 2 + ps.velocity[i, 2] ** 2
        frac = math.sqrt(v2) * dt / ps.radius[i]
        if frac > fastest:
            fastest = frac
            who = i
    if fastest > max_step_fraction:
        return GUARD_SPEED, who, fastest
    if pairs is not None:
        worst, where = max_overlap_ratio(ps.position, ps.radius, pairs, box_length)
        if worst > max_overlap:
            return GUARD_OVERLAP, where, worst
    if walls is not None:
        worst, where = max_wall_overlap_ratio(ps.position, ps.radius, walls)
        if worst > max_overlap:
            return GUARD_WALL_OVERLAP, where, worst
    if bonds is not None:
        worst, where = max_bond_strain(ps.position, ps.orientation, bonds, box_length)
        if worst > max_bond_stretch:
            return GUARD_BOND, bonds.i[where], worst
    return 0, -1, 0.0


@njit(cache=True)
def run_chunk(ps, same, bonds, bond_damping, pairs, law, history, walls, wall_history, constraints, body,
              box_length, half_skin, dt, nsteps, mid_step, guard_every, guard_limits):
    """Advance up to ``nsteps`` steps. Returns (outcome, steps_done, guard_code, sphere, value).

    Entry: velocities synchronised with positions and ``ps.force`` holding the last loads, unless
    ``mid_step`` (the call follows a REBUILD return, the drift of the current step already done).
    Exit DONE: ``nsteps`` steps done, state synchronised. REBUILD: the pair list must be rebuilt before
    the forces of step ``steps_done``; call again with ``mid_step=True``. GUARD: a stability guard failed.
    """
    if not mid_step:
        kick_drift(ps, same, constraints, 0.5 * dt, dt)
        _move_walls(walls, dt)
    limit2 = half_skin * half_skin
    for s in range(nsteps):
        if pairs is not None:
            worst = 0.0
            for blk in range(ps.block_displacement2.shape[0]):
                worst = max(worst, ps.block_displacement2[blk])
            if worst > limit2:
                # A blown-up state must stop here, not reach the pair-list build.
                code, sphere, value = check_guards(ps, bonds, pairs, walls, box_length, dt, guard_limits[0],
                                                   guard_limits[1], guard_limits[2])
                if code != 0:
                    return GUARD, s, code, sphere, value
                return REBUILD, s, 0, -1, 0.0
        compute_interactions(ps, same, bonds, bond_damping, pairs, law, history, box_length, dt)
        last = s == nsteps - 1
        # Closing half kick, then (unless last) the next step's opening half kick and drift in the
        # same pass, as two half kicks: a run split into chunks is bitwise the same as one chunk, so
        # a checkpoint at any chunk boundary resumes exactly. (One fused full kick would save an add
        # but round differently.)
        if last:
            gather_kick(ps, same, bonds, pairs, walls, wall_history, constraints, body, 0.5 * dt, dt)
        else:
            gather_kick_drift(ps, same, bonds, pairs, walls, wall_history, constraints, body, 0.5 * dt, dt)
            _move_walls(walls, dt)
        if last or (s + 1) % guard_every == 0:
            code, sphere, value = check_guards(ps, bonds, pairs, walls, box_length, dt, guard_limits[0],
                                               guard_limits[1], guard_limits[2])
            if code != 0:
                return GUARD, s + 1, code, sphere, value
    return DONE, nsteps, 0, -1, 0.0
