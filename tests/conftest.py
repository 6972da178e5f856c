import math

import numpy as np
import pytest

import engine

D = 18e-6          # sphere diameter (thesis), m
R = D / 2

#: A tiny generated mat (24 fibres of 6 spheres, 144 spheres) that deposits in seconds; tests add the
#: protocol. Gravity x20 so that it settles in ~1e5 steps (weight 5 Pa, far below 0.1 kPa).
TINY_MAT = {
    "box": {"length": [0.13e-3, 0.13e-3, 1e-3]},
    "material": {"restitution": 0.5},
    "body": {"gravity": [0.0, 0.0, -200.0]},
    "network": {"kind": "generated", "spawn_svf": 0.05,
                "fibres": {"count": 24, "length": {"kind": "fixed", "value": 0.108e-3},
                           "orientation": {"kind": "planar", "tilt": 0.3}, "shape": {"curl": 0.15}}},
    "seed": 3,
}


def straight_fibre(n_spheres, start=(0.0, 0.0, 0.0), direction=(1.0, 0.0, 0.0), spacing=D):
    d = np.asarray(direction, dtype=float)
    d /= np.linalg.norm(d)
    return np.asarray(start, dtype=float) + np.arange(n_spheres)[:, None] * spacing * d


def crossing_scene(walls):
    """Two straight fibres crossing 0.98 D apart (6 spheres along x over 5 along y), touching at one
    pair, between ``walls`` in a box periodic in x and y: the scene the benchmark writers' tests
    write out (tests/test_vs_lammps.py, tests/test_vs_liggghts.py)."""
    crossing = [np.array([1e-4, 1e-4, 1e-4]) + np.arange(6)[:, None] * D * np.array([1.0, 0.0, 0.0]),
                np.array([1e-4 + 2 * D, 1e-4 - 2 * D, 1e-4 + 0.98 * D])
                + np.arange(5)[:, None] * D * np.array([0.0, 1.0, 0.0])]
    return engine.Scene.from_fibres(
        crossing, material=engine.FibreMaterial(restitution=0.5, friction=0.3),
        box=engine.Box(length=(4e-4, 4e-4, 1e-3), periodic=(True, True, False)), walls=walls,
        gravity=(0.0, 0.0, -200.0), damping=1e-7, angular_damping=1e-18)


def data_file_section(text, name):
    """The rows of section ``name`` of a LAMMPS/LIGGGHTS data file, as floats."""
    lines = text.split(name + "\n", 1)[1].lstrip("\n").split("\n\n")[0].splitlines()
    return np.array([[float(x) for x in line.split()] for line in lines])

def section(material=None):
    """E, G, A, I, J of the thesis' fibre section."""
    m = material or engine.FibreMaterial()
    e = m.bond_modulus
    g = e / (2 * (1 + m.poisson_ratio))
    return e, g, math.pi * R**2, math.pi * R**4 / 4, math.pi * R**4 / 2


def relax(sim, tol=1e-10, probe=None, chunk=2000, max_steps=2_000_000):
    """Run until ``probe(sim)`` changes by less than ``tol`` relative between chunks."""
    probe = probe or (lambda s: s.particles.position.copy())
    prev = probe(sim)
    while sim.step < max_steps:
        sim.run(chunk)
        cur = probe(sim)
        if np.max(np.abs(cur - prev)) <= tol * max(np.max(np.abs(cur)), 1e-300):
            return cur
        prev = cur
    raise AssertionError(f"did not settle in {max_steps} steps")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
