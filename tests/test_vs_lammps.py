"""The LAMMPS input that ``benchmarks/vs_lammps.py`` writes is the scene it was given (no LAMMPS needed).

The benchmark's own checks compare loads and paths with LAMMPS where one is installed; these keep the
writer honest where none is: every sphere, bond and coefficient is the simulation's, to the last bit
(floats are written as ``repr``), and the damping maps back onto the dashpot."""
import math
import os
import sys

import numpy as np
import pytest

import engine
from conftest import D, crossing_scene, data_file_section

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import vs_lammps  # noqa: E402


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    scene = crossing_scene(walls=[
        engine.Wall(origin=(0.0, 0.0, 1e-4 - 0.495 * D)),
        engine.Wall(origin=(0.0, 0.0, 1e-4 + 1.49 * D), normal=(0.0, 0.0, -1.0), restitution=0.8)])
    sim = vs_lammps.common_scene(engine.Simulation(scene))
    directory = tmp_path_factory.mktemp("lammps")
    script = vs_lammps.write_lammps(sim, str(directory), [100, 200])
    with open(os.path.join(directory, "scene.data")) as data, open(script) as deck:
        return sim, data.read(), deck.read()


def test_every_sphere_and_bond_is_written_to_the_last_bit(scene_files):
    sim, data, _ = scene_files
    ps = sim.particles
    atoms = data_file_section(data, "Atoms # bpm/sphere")
    assert atoms.shape == (ps.position.shape[0], 8)
    np.testing.assert_array_equal(atoms[:, 0], np.arange(1, ps.position.shape[0] + 1))
    np.testing.assert_array_equal(atoms[:, 1], sim.scene.fibre_id + 1)           # molecule = fibre
    np.testing.assert_array_equal(atoms[:, 5:8], ps.position)
    np.testing.assert_array_equal(atoms[:, 3], 2.0 * ps.radius)
    # Density back to mass as LAMMPS computes it (4/3 pi r^3 rho): the mass to rounding.
    np.testing.assert_allclose(4.0 / 3.0 * math.pi * (atoms[:, 3] / 2) ** 3 * atoms[:, 4], ps.mass,
                               rtol=1e-14)
    bonds = data_file_section(data, "Bonds")
    np.testing.assert_array_equal(bonds[:, 2:4] - 1, np.column_stack([sim.bonds.i, sim.bonds.j]))
    assert "0.0 0.0004 xlo xhi" in data and "0.0 0.0004 ylo yhi" in data


def test_the_laws_are_the_simulation_s(scene_files):
    sim, data, script = scene_files
    law = sim.law
    pair = next(line for line in script.splitlines() if line.startswith("pair_coeff")).split()
    assert float(pair[4]) == 4.0 / 3.0 * law.e_eff and float(pair[8]) == 8.0 * law.g_eff
    assert float(pair[9]) == math.sqrt(4.0 * law.g_eff / law.e_eff) and float(pair[10]) == law.friction
    # The restitution handed to damping tsuji maps back onto our dashpot (22 Jul 2025 convention).
    assert vs_lammps.tsuji_alpha(float(pair[5])) == pytest.approx(law.damping_coefficient * math.sqrt(1.5),
                                                                  rel=1e-12)
    coefficients = {int(line.split()[1]): [float(x) for x in line.split()[2:6]]
                    for line in script.splitlines() if line.startswith("bond_coeff")}
    types = data_file_section(data, "Bonds")[:, 1].astype(int)
    assert [coefficients[t] for t in types] == sim.bonds.stiffness.tolist()   # k_n, k_s, k_t, k_b of each bond
    walls = [line.split() for line in script.splitlines() if " wall/gran " in line]
    assert [w[-2:] for w in walls] == [[repr(float(sim.walls.origin[0, 2])), "NULL"],
                                       ["NULL", repr(float(sim.walls.origin[1, 2]))]]
    top = walls[1]
    assert vs_lammps.tsuji_alpha(float(top[7])) == pytest.approx(
        sim.walls.damping_coefficient[1] * math.sqrt(1.5), rel=1e-12)
    assert "fix gravity all gravity 200.0 vector 0.0 0.0 -1.0" in script
    assert "fix damping all viscous 1e-07" in script and "fix angular_damping all viscous/sphere 1e-18" in script
    assert f"timestep {sim.dt!r}" in script and f"neighbor {sim.skin!r} bin" in script
    assert script.rstrip().endswith("run 100 post no\nrun 200 post no")


def test_both_codes_start_at_rest_with_every_bond_unstrained(scene_files):
    sim, _, _ = scene_files
    np.testing.assert_array_equal(sim.particles.velocity, 0.0)
    n = sim.particles.position.shape[0]
    np.testing.assert_array_equal(sim.particles.orientation, np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))
    e = sim.energies()
    assert e["contact"] > 0.0                     # the crossing touches: a scene with loads to compare
    assert max(e[f"bond_{mode}"] for mode in ("normal", "shear", "twist", "bending")) < 1e-20 * e["contact"]
