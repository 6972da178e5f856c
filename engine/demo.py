"""A small real scene for the README's first command: random straight fibres settle onto a wall.

Fibres are placed without overlaps in a dilute layer of a box periodic in x and y, then fall under an
amplified gravity with viscous damping (as the thesis' deposition, sped up) onto a bottom wall.
"""
import math
import time

import numpy as np

from .scene import Box, FibreMaterial, Scene, Wall
from .simulation import Simulation


def random_fibres(n_fibres, spheres_per_fibre, box_xy, z_min, layer_height, diameter, rng, max_tries=10000):
    """Straight fibres, random in-plane orientation, random centres in a layer, no sphere closer than
    1.05 D to another fibre's (minimum image in x and y). A hash grid of cell D keeps each try local."""
    fibres = []
    grid = {}
    ncell = max(int(box_xy // diameter), 1)
    cell = box_xy / ncell
    clearance2 = (1.05 * diameter) ** 2
    half = 0.5 * (spheres_per_fibre - 1) * diameter
    offsets = np.linspace(-half, half, spheres_per_fibre)

    def key(p):
        return (int(p[0] // cell) % ncell, int(p[1] // cell) % ncell, int(p[2] // cell))

    def clear(spheres):
        for p in spheres:
            kx, ky, kz = key(p)
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for dz in (-1, 0, 1):
                        for q in grid.get(((kx + dx) % ncell, (ky + dy) % ncell, kz + dz), ()):
                            d = p - q
                            d[:2] -= box_xy * np.round(d[:2] / box_xy)
                            if d @ d < clearance2:
                                return False
        return True

    for f in range(n_fibres):
        for _ in range(max_tries):
            angle = rng.uniform(0.0, math.pi)
            direction = np.array([math.cos(angle), math.sin(angle), 0.0])
            centre = np.array([rng.uniform(0, box_xy), rng.uniform(0, box_xy),
                               rng.uniform(z_min, z_min + layer_height)])
            spheres = centre + offsets[:, None] * direction
            if not clear(spheres):
                continue
            fibres.append(spheres)
            for p in spheres:
                grid.setdefault(key(p), []).append(p)
            break
        else:
            raise RuntimeError(f"could not place fibre {f} without overlap in {max_tries} tries")
    return fibres


def run_demo(n_fibres=40, spheres_per_fibre=20, steps=40000, seed=1, progress=print):
    diameter = 18e-6
    box_xy = 0.6e-3
    rng = np.random.default_rng(seed)
    fibres = random_fibres(n_fibres, spheres_per_fibre, box_xy, 0.6 * diameter, 6 * diameter, diameter, rng)
    scene = Scene.from_fibres(
        fibres, diameter=diameter,
        material=FibreMaterial(restitution=0.5, bond_damping_ratio=0.1),
        box=Box(length=(box_xy, box_xy, 1.0), periodic=(True, True, False)),
        walls=[Wall(origin=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))],
        gravity=(0.0, 0.0, -2.0e5), damping=3e-7,
    )
    scene.velocity = np.zeros((scene.n_spheres, 3))
    scene.velocity[:, 2] = -1.0
    sim = Simulation(scene)
    t0 = time.perf_counter()

    def report(s):
        progress(f"  step {s.step:>7d}/{steps}  t = {s.time * 1e6:8.2f} us  contacts = {s.contacts():5d}")

    sim.run(steps, chunk=max(steps // 8, 1), callback=lambda s: report(s))
    wall = time.perf_counter() - t0
    z = sim.particles.position[:, 2]
    top = float(np.percentile(z, 99)) + 0.5 * diameter
    svf = scene.fibre_volume() / (box_xy * box_xy * top)
    energies = sim.energies()
    return {
        "spheres": scene.n_spheres,
        "fibres": n_fibres,
        "steps": sim.step,
        "dt_s": sim.dt,
        "critical_dt_s": sim.critical_dt,
        "simulated_time_s": sim.time,
        "wall_clock_s": wall,
        "sphere_steps_per_s": scene.n_spheres * sim.step / wall,
        "mat_height_m": top,
        "svf": svf,
        "contacts_per_fibre": 2.0 * sim.contacts() / n_fibres,
        "bottom_wall_pressure_pa": float(sim.wall_pressures()[0]),
        "energies_j": energies,
    }
