"""Plane walls: Hertz-Mindlin contact of a sphere with a half-space of its own material.

A wall is the plane through ``origin`` with unit ``normal`` pointing into the domain; a sphere of radius R
whose centre is at height ``h = (x - origin) . n`` overlaps it by ``R - h``. The contact law is the
sphere-sphere law of ``contact_hertz_mindlin`` with ``R* = R`` and ``m* = m`` (the wall is rigid in motion
and infinite in radius) and E*, G* from the sphere and wall materials (thesis: E_w = 10 GPa, mu_w = 0.3).
A wall moves with a prescribed velocity. Each sphere's reaction on each wall is kept, so the total force
and pressure on a wall are summed in sphere order: the same numbers on any thread count.
"""
from collections import namedtuple

import numpy as np
from numba import njit

from ._quaternion import cross
from .contact_hertz_mindlin import ContactLaw, hertz_mindlin

Walls = namedtuple(
    "Walls",
    [
        "origin",              # [nw, 3] a point of the plane (m), moves with velocity
        "normal",              # [nw, 3] unit normal into the domain
        "velocity",            # [nw, 3] prescribed velocity (m/s)
        "e_eff", "g_eff", "friction", "damping_coefficient",  # [nw] contact law with the spheres
        "force",               # [nw, n, 3] output: force of each sphere on the wall (N)
        "touching",            # [nw, n] uint8: sphere touched the wall at the last evaluation
    ],
)


def make_walls(origins, normals, velocities, laws, n_spheres):
    nw = len(origins)
    normal = np.array(normals, dtype=np.float64).reshape(nw, 3)
    norms = np.linalg.norm(normal, axis=1)
    if np.any(norms == 0.0):
        raise ValueError("a wall normal must not be the zero vector")
    return Walls(
        np.array(origins, dtype=np.float64).reshape(nw, 3),
        normal / norms[:, None],
        np.array(velocities, dtype=np.float64).reshape(nw, 3),
        np.array([law.e_eff for law in laws]),
        np.array([law.g_eff for law in laws]),
        np.array([law.friction for law in laws]),
        np.array([law.damping_coefficient for law in laws]),
        np.zeros((nw, n_spheres, 3)),
        np.zeros((nw, n_spheres), dtype=np.uint8),
    )


@njit(cache=True, _nrt=False, inline="always")
def wall_load(i, position, velocity, angular_velocity, radius, mass, same, walls, wall_history, dt):
    """Force and torque of all walls on sphere i; stores the reaction in ``walls.force[:, i]``.
    ``same``: the radius and mass of every sphere when they share them (``integrator.sphere_constants``)."""
    fx = fy = fz = tx = ty = tz = 0.0
    if same.same:
        r = same.radius
        m = same.mass
    else:
        r = radius[i]
        m = mass[i]
    for w in range(walls.origin.shape[0]):
        nx = walls.normal[w, 0]
        ny = walls.normal[w, 1]
        nz = walls.normal[w, 2]
        height = ((position[i, 0] - walls.origin[w, 0]) * nx + (position[i, 1] - walls.origin[w, 1]) * ny
                  + (position[i, 2] - walls.origin[w, 2]) * nz)
        delta = r - height
        if delta <= 0.0:
            # Clear a contact that just ended; spheres far from the wall touch no memory but a flag.
            if walls.touching[w, i]:
                walls.touching[w, i] = 0
                walls.force[w, i, 0] = 0.0
                walls.force[w, i, 1] = 0.0
                walls.force[w, i, 2] = 0.0
                if wall_history is not None:
                    wall_history[w, i, 0] = 0.0
                    wall_history[w, i, 1] = 0.0
                    wall_history[w, i, 2] = 0.0
            continue
        walls.touching[w, i] = 1
        lever = r - 0.5 * delta
        ax, ay, az = cross(angular_velocity[i, 0], angular_velocity[i, 1], angular_velocity[i, 2],
                           -lever * nx, -lever * ny, -lever * nz)
        vx = velocity[i, 0] + ax - walls.velocity[w, 0]
        vy = velocity[i, 1] + ay - walls.velocity[w, 1]
        vz = velocity[i, 2] + az - walls.velocity[w, 2]
        law = ContactLaw(walls.e_eff[w], walls.g_eff[w], walls.friction[w], walls.damping_coefficient[w])
        if wall_history is not None:
            gx, gy, gz = hertz_mindlin(delta, nx, ny, nz, vx, vy, vz, r, m, law,
                                       wall_history[w], i, dt)
        else:
            gx, gy, gz = hertz_mindlin(delta, nx, ny, nz, vx, vy, vz, r, m, law,
                                       None, i, dt)
        walls.force[w, i, 0] = -gx
        walls.force[w, i, 1] = -gy
        walls.force[w, i, 2] = -gz
        fx += gx
        fy += gy
        fz += gz
        cx, cy, cz = cross(-lever * nx, -lever * ny, -lever * nz, gx, gy, gz)
        tx += cx
        ty += cy
        tz += cz
    return fx, fy, fz, tx, ty, tz


@njit(cache=True)
def max_wall_overlap_ratio(position, radius, walls):
    """(largest sphere-wall overlap / radius, its sphere) for the stability guard."""
    worst = 0.0
    where = -1
    for w in range(walls.origin.shape[0]):
        for i in range(position.shape[0]):
            height = ((position[i, 0] - walls.origin[w, 0]) * walls.normal[w, 0]
                      + (position[i, 1] - walls.origin[w, 1]) * walls.normal[w, 1]
                      + (position[i, 2] - walls.origin[w, 2]) * walls.normal[w, 2])
            ratio = (radius[i] - height) / radius[i]
            if ratio > worst:
                worst = ratio
                where = i
    return worst, where


@njit(cache=True)
def wall_totals(walls):
    """Total force [nw, 3] of the spheres on each wall, summed in sphere order."""
    nw = walls.origin.shape[0]
    total = np.zeros((nw, 3))
    for w in range(nw):
        for i in range(walls.force.shape[1]):
            total[w, 0] += walls.force[w, i, 0]
            total[w, 1] += walls.force[w, i, 1]
            total[w, 2] += walls.force[w, i, 2]
    return total


@njit(cache=True)
def wall_contact_energy(position, radius, walls, wall_history):
    """Elastic energy of sphere-wall contacts (J) and number of touching sphere-wall pairs."""
    energy = 0.0
    touching = 0
    for w in range(walls.origin.shape[0]):
        for i in range(position.shape[0]):
            height = 0.0
            for k in range(3):
                height += (position[i, k] - walls.origin[w, k]) * walls.normal[w, k]
            delta = radius[i] - height
            if delta <= 0.0:
                continue
            touching += 1
            energy += (8.0 / 15.0) * walls.e_eff[w] * np.sqrt(radius[i]) * delta**2.5
            if wall_history is not None:
                k_t = 8.0 * walls.g_eff[w] * np.sqrt(radius[i] * delta)
                energy += 0.5 * k_t * (wall_history[w, i, 0] ** 2 + wall_history[w, i, 1] ** 2
                                       + wall_history[w, i, 2] ** 2)
    return energy, touching
