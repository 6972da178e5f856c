"""The LIGGGHTS input that ``benchmarks/vs_liggghts.py`` writes is the scene it was given (no LIGGGHTS
needed).

The benchmark's own checks compare loads and paths with LIGGGHTS where one is installed; these keep the
writer honest where none is: every sphere and material value is the simulation's, to the last bit
(floats are written as ``repr``), the damping maps back onto the dashpot, and the unbonded scene has
no bonds and no rotational background damping (LIGGGHTS-PUBLIC has neither)."""
import math
import os
import sys

import numpy as np
import pytest

import engine
from conftest import D, crossing_scene, data_file_section
from engine.contact_hertz_mindlin import effective_moduli

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import vs_lammps  # noqa: E402
import vs_liggghts  # noqa: E402


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    scene = crossing_scene(walls=[
        engine.Wall(origin=(0.0, 0.0, 1e-4 - 0.495 * D), friction=0.4),
        engine.Wall(origin=(0.0, 0.0, 1e-4 + 1.49 * D), normal=(0.0, 0.0, -1.0), restitution=0.8,
                    modulus=20e9, poisson_ratio=0.25)])
    sim = vs_liggghts.unbonded(vs_lammps.common_scene(engine.Simulation(scene)))
    directory = tmp_path_factory.mktemp("liggghts")
    script = vs_liggghts.write_liggghts(sim, str(directory), [100, 200])
    with open(os.path.join(directory, "scene.data")) as data, open(script) as deck:
        return sim, data.read(), deck.read()


def _values(script, prefix):
    line = next(line for line in script.splitlines() if line.startswith(prefix))
    return [float(x) for x in line[len(prefix):].split()]


def test_the_unbonded_scene_keeps_every_sphere_and_drops_what_liggghts_cannot_express(scene_files):
    sim, _, _ = scene_files
    assert sim.bonds is None and sim.body.angular_damping == 0.0
    assert sim.particles.position.shape[0] == 11 and sim.body.damping == 1e-7
    np.testing.assert_array_equal(sim.particles.velocity, 0.0)
    assert sim.energies()["contact"] > 0.0        # the crossing touches: loads to compare


def test_every_sphere_is_written_to_the_last_bit(scene_files):
    sim, data, _ = scene_files
    ps = sim.particles
    atoms = data_file_section(data, "Atoms")
    assert atoms.shape == (ps.position.shape[0], 7)         # id type diameter density x y z
    np.testing.assert_array_equal(atoms[:, 0], np.arange(1, ps.position.shape[0] + 1))
    np.testing.assert_array_equal(atoms[:, 1], 1)
    np.testing.assert_array_equal(atoms[:, 2], 2.0 * ps.radius)
    np.testing.assert_array_equal(atoms[:, 4:7], ps.position)
    np.testing.assert_allclose(4.0 / 3.0 * math.pi * (atoms[:, 2] / 2) ** 3 * atoms[:, 3], ps.mass, rtol=1e-14)
    assert "3 atom types" in data                              # the spheres, then one type per wall
    assert "0.0 0.0004 xlo xhi" in data and "0.0 0.0004 ylo yhi" in data


def test_the_materials_give_the_simulation_s_laws(scene_files):
    sim, _, script = scene_files
    moduli = _values(script, "fix m1 all property/global youngsModulus peratomtype")
    poisson = _values(script, "fix m2 all property/global poissonsRatio peratomtype")
    restitution = np.array(_values(script, "fix m3 all property/global coefficientRestitution peratomtypepair")[1:])
    friction = np.array(_values(script, "fix m4 all property/global coefficientFriction peratomtypepair")[1:])
    restitution, friction = restitution.reshape(3, 3), friction.reshape(3, 3)
    # LIGGGHTS forms E*, G* per type pair with the formulas fibredem uses: the same laws.
    assert effective_moduli(moduli[0], poisson[0], moduli[0], poisson[0]) == (sim.law.e_eff, sim.law.g_eff)
    for k in range(2):
        e_eff, g_eff = effective_moduli(moduli[0], poisson[0], moduli[1 + k], poisson[1 + k])
        assert e_eff == pytest.approx(sim.walls.e_eff[k], rel=1e-15)
        assert g_eff == pytest.approx(sim.walls.g_eff[k], rel=1e-15)
    assert friction[0, 0] == sim.law.friction and [friction[0, 1], friction[0, 2]] == sim.walls.friction.tolist()
    np.testing.assert_array_equal(restitution, restitution.T)
    np.testing.assert_array_equal(friction, friction.T)

    def dashpot(e):     # LIGGGHTS's hertz: 2 sqrt(5/6) |beta|, beta = ln e / sqrt(ln^2 e + pi^2)
        return 2.0 * math.sqrt(5.0 / 6.0) * abs(math.log(e)) / math.sqrt(math.log(e) ** 2 + math.pi**2)

    assert dashpot(restitution[0, 0]) == pytest.approx(sim.law.damping_coefficient, rel=1e-12)
    assert dashpot(restitution[0, 1]) == pytest.approx(sim.walls.damping_coefficient[0], rel=1e-12)
    assert dashpot(restitution[0, 2]) == pytest.approx(sim.walls.damping_coefficient[1], rel=1e-12)


def test_walls_body_forces_and_numerics_are_the_simulation_s(scene_files):
    sim, _, script = scene_files
    walls = [line.split() for line in script.splitlines() if " wall/gran " in line]
    assert [(w[-3], w[-1]) for w in walls] == [("2", repr(float(sim.walls.origin[0, 2]))),
                                               ("3", repr(float(sim.walls.origin[1, 2])))]
    assert "fix gravity all gravity 200.0 vector 0.0 0.0 -1.0" in script
    assert "fix damping all viscous 1e-07" in script and "viscous/sphere" not in script
    assert f"timestep {sim.dt!r}" in script and f"neighbor {sim.skin!r} bin" in script
    assert "boundary p p f" in script and "fix integrate all nve/sphere" in script
    assert script.rstrip().endswith("run 100 post no\nrun 200 post no")


def test_the_lattice_touches_its_six_neighbours_and_both_walls():
    """``lattice-NXxNYxNZ``: every sphere touches its x and y neighbours across the periodic faces, and
    its z neighbours: 2 n + (nz - 1) nx ny contacts (the benchmark's 24 x 24 x 20: 33,984), each
    squeezed by 1e-3 D; the bottom and top layers touch their walls."""
    nx, ny, nz = 4, 5, 3
    sim = vs_liggghts.scene_of(f"lattice-{nx}x{ny}x{nz}")
    n = nx * ny * nz
    assert sim.particles.position.shape[0] == n and sim.contacts() == 2 * n + (nz - 1) * nx * ny
    sim.run(1)
    assert int(sim.walls.touching.sum()) == 2 * nx * ny


def test_a_restitution_beyond_the_dashpot_s_reach_is_refused():
    with pytest.raises(ValueError, match="no restitution"):
        vs_liggghts.liggghts_restitution(2.0 * math.sqrt(5.0 / 6.0))
    assert vs_liggghts.liggghts_restitution(0.0) == 1.0
