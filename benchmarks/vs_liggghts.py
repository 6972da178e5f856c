"""fibredem against LIGGGHTS on the contact part of the same scene. Run on demand:
``python benchmarks/vs_liggghts.py``.

LIGGGHTS is not a dependency of fibredem. Debian packages LIGGGHTS-PUBLIC 3.8.0 (``apt-get install
liggghts``, its OpenMPI with it; ``/usr/bin/liggghts``). That build has no bond style at all (``liggghts
-h`` lists none), and LIGGGHTS-PUBLIC has no bonded-particle model: a fibre network as the thesis builds
it (bead chains joined by bonds with normal, shear, twist and bending stiffness) cannot be written as a
LIGGGHTS-PUBLIC deck. (Bonded fibres live in forks, e.g. "LIGGGHTS Flexible Fibers", not packaged.) So
this compares what both codes can express: the scene's spheres with their bonds taken away, every one
a free sphere, between the same walls under the same gravity. That is the contact half of a fibre
simulation (pair list, Hertz-Mindlin contacts with history, walls, integration); the bonds, 68 % of
LAMMPS's time on the demo mat (``benchmarks/vs_lammps.py``), are not in it.

The scenes are ``benchmarks/vs_lammps.py``'s cases (``dilute-11200``, ``demo-5kpa-NXxNY``,
``lattice-NXxNYxNZ``, ...) made
into one both codes start from exactly (``vs_lammps.common_scene``: positions at rest, no contact
history, walls where they are, the same body forces, dt and skin), then unbonded (``unbonded``), and
its rotational background damping set to zero: LIGGGHTS has ``fix viscous`` but no rotational one.

fibredem's contact law is written in the form LIGGGHTS uses (``engine/contact_hertz_mindlin.py``), so
the mapping is one to one:

=========================  ================================  =========================================
fibredem                   LIGGGHTS 3.8                      mapping
=========================  ================================  =========================================
Hertz normal               ``pair_style gran model hertz``   E, nu per atom type (the walls a type of
4/3 E* sqrt(R* d) d                                          their own): the same E*, G* formulas
Mindlin tangential,        ``tangential history``            8 G* sqrt(R* d), mu per type pair
Coulomb limit
damping c sqrt(S m*)       2 sqrt(5/6) |beta(e')| sqrt(S m*) e' solves 2 sqrt(5/6) |beta(e')| = c,
(normal and tangential)    beta = ln e' / sqrt(ln^2 e' + pi^2)  ``coefficientRestitution`` per type pair
plane walls                ``fix wall/gran model hertz       zplane at the walls' heights, the walls'
                           tangential history primitive``    E, nu, mu, e'
gravity, damping           ``fix gravity``, ``fix viscous``  the scene's gamma (gamma_rot set to 0)
velocity Verlet            ``fix nve/sphere``                the same dt
pair list skin             ``neighbor SKIN bin``             fibredem's skin, rebuilt at half of it
=========================  ================================  =========================================

Checks before any timing (as ``vs_lammps.py``): the load on every sphere at the first step
within ``--load-tolerance`` (default 1e-6) of the largest force, torques of it times the largest
radius; the paths after ``--check-steps`` steps (default 1000), the RMS difference of the two codes'
positions over the RMS displacement: with friction off (``frictionless``) within ``--path-tolerance``
(default 1e-6), and as the scene is, within ``--friction-path-tolerance`` (default 5e-2).
Measured (2026-12-21, LIGGGHTS-PUBLIC 3.8.0): loads 2e-16 (dilute-11200) and 3e-14 (demo-5kpa-4x4);
frictionless paths 0 and 1.4e-12; with friction dilute-11200 0 (its spheres barely touch) and
demo-5kpa-4x4 0.9e-2 after 10 steps, 1.5e-2 after 100, 2.0e-2 after 1000. So every part but the
tangential law is the same arithmetic. LIGGGHTS's tangential history (``tangential_model_history.h``)
differs from fibredem's twice: it adds v_t dt before it projects onto the tangent plane (fibredem
rotates the old spring, keeping its length, then adds), and in sliding it caps the spring alone and
drops the dashpot (fibredem caps spring plus dashpot). Measured with each emulated in a scratch copy
of fibredem's kernel (not landed): the order changes nothing (1e-9 of the gap); with LIGGGHTS's cap
the paths agree to 6.9e-10 after 10 steps, 2.1e-4 after 100 and 7.5e-4 after 1000 (the same with both
emulated), so the cap is the gap, but for a 1e-4 residual that grows after the first 10 steps and was
not traced.

Timing in ``--rounds`` paired rounds (default 3): fibredem in a child process with
``NUMBA_NUM_THREADS=k`` (``vs_lammps.time_windows`` on the unbonded scene), then LIGGGHTS under
``mpirun -np k`` (its parallel mode), median of the loop times of ``--repeats`` runs of ``--steps``
steps after the same warm-up. The figure is the median over rounds of each round's ratio
LIGGGHTS / fibredem, with its range. Prints a table, then one JSON line per case and thread count.
"""
import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import vs_lammps  # noqa: E402
from vs_lammps import _gravity_and_damping, _num, _read_dump  # noqa: E402


def liggghts_restitution(c):
    """The ``coefficientRestitution`` e' whose LIGGGHTS hertz dashpot, 2 sqrt(5/6) |beta(e')| sqrt(S m*)
    with beta = ln e' / sqrt(ln^2 e' + pi^2), is fibredem's c sqrt(S m*): |beta| = c / (2 sqrt(5/6)),
    e' = exp(-pi |beta| / sqrt(1 - beta^2)). |beta| < 1 for every e' > 0, so a c of 2 sqrt(5/6) or more
    has no e'."""
    beta = c / (2.0 * math.sqrt(5.0 / 6.0))
    if beta >= 1.0:
        raise ValueError(f"damping coefficient {c:.4g} needs |beta| = {beta:.4g} >= 1: LIGGGHTS's hertz "
                         "dashpot has no restitution that strong")
    return math.exp(-math.pi * beta / math.sqrt(1.0 - beta * beta))


def unbonded(sim):
    """``sim`` (a ``vs_lammps.common_scene``) with its bonds taken away and no rotational background
    damping: every sphere free, touching its former bond partners as any other sphere (at rest they
    sit one diameter apart, so at zero overlap)."""
    import engine

    scene = sim.scene
    fresh = dataclasses.replace(scene, bond_pairs=np.zeros((0, 2), dtype=np.int64), bond_rest_length=None,
                                angular_damping=0.0, position=sim.particles.position.copy())
    return engine.Simulation(fresh, dt=sim.dt, skin=sim.skin, max_overlap_ratio=float(sim.guard_limits[0]))


def frictionless(sim):
    """``sim`` with friction off on every contact and wall: the check that leaves out the one place
    the two codes' laws part (the tangential law, see the module docstring)."""
    import engine

    scene = sim.scene
    fresh = dataclasses.replace(scene, material=dataclasses.replace(scene.material, friction=0.0),
                                walls=[dataclasses.replace(w, friction=0.0) for w in scene.walls],
                                position=sim.particles.position.copy())
    return engine.Simulation(fresh, dt=sim.dt, skin=sim.skin, max_overlap_ratio=float(sim.guard_limits[0]))


def _check_supported(sim):
    vs_lammps._check_supported(sim)
    if sim.bonds is not None:
        raise SystemExit("LIGGGHTS-PUBLIC has no bonds: pass an unbonded() scene")
    if sim.body.angular_damping > 0.0:
        raise SystemExit("LIGGGHTS has no rotational background damping")


def write_liggghts(sim, directory, runs, dump_loads=False, dump_positions=False):
    """Write ``scene.data`` and ``in.fibredem`` for ``sim`` (an ``unbonded`` scene) into ``directory``.
    ``runs``: the step counts of the ``run`` commands. Atom type 1 is the spheres, type 2 + k wall k
    (LIGGGHTS takes a wall's material from the atom type its ``primitive`` names). Returns the input
    file's path."""
    _check_supported(sim)
    ps = sim.particles
    n = ps.position.shape[0]
    L = sim.box_length
    periodic = sim.periodic.astype(bool)
    r = ps.radius
    z = ps.position[:, 2]
    walls = sim.walls
    walls_z = walls.origin[:, 2] if walls is not None else np.zeros(0)
    n_walls = walls_z.shape[0]
    # LIGGGHTS's "f" bounds are fixed: spheres leaving them are lost, so leave room above and below.
    z_lo = float(min([z.min() - 4 * r.max(), *(walls_z - 4 * r.max())]))
    z_hi = float(max([z.max() + 4 * r.max(), *(walls_z + 4 * r.max())]))
    density = ps.mass / (4.0 / 3.0 * math.pi * r**3)
    x_lo, x_hi = (0.0, L[0]) if periodic[0] else (float(ps.position[:, 0].min() - 4 * r.max()),
                                                  float(ps.position[:, 0].max() + 4 * r.max()))
    y_lo, y_hi = (0.0, L[1]) if periodic[1] else (float(ps.position[:, 1].min() - 4 * r.max()),
                                                  float(ps.position[:, 1].max() + 4 * r.max()))
    lines = ["fibredem scene for LIGGGHTS (benchmarks/vs_liggghts.py)", "", f"{n} atoms",
             f"{1 + n_walls} atom types", "", f"{_num(x_lo)} {_num(x_hi)} xlo xhi",
             f"{_num(y_lo)} {_num(y_hi)} ylo yhi", f"{_num(z_lo)} {_num(z_hi)} zlo zhi", "", "Atoms", ""]
    for i in range(n):
        x, y, zz = ps.position[i]
        lines.append(f"{i + 1} 1 {_num(2 * r[i])} {_num(density[i])} {_num(x)} {_num(y)} {_num(zz)}")
    with open(os.path.join(directory, "scene.data"), "w") as f:
        f.write("\n".join(lines) + "\n")

    material = sim.scene.material
    wall_specs = sim.scene.walls
    moduli = [material.contact_modulus] + [w.modulus for w in wall_specs]
    poisson = [material.poisson_ratio] + [w.poisson_ratio for w in wall_specs]
    # Per type pair: spheres with spheres take the contact law, spheres with wall k that wall's law;
    # wall with wall never meet (any value).
    types = 1 + n_walls
    restitution = np.ones((types, types))
    friction = np.zeros((types, types))
    law = sim.law
    restitution[0, 0] = liggghts_restitution(law.damping_coefficient)
    friction[0, 0] = law.friction
    for k in range(n_walls):
        restitution[0, 1 + k] = restitution[1 + k, 0] = liggghts_restitution(walls.damping_coefficient[k])
        friction[0, 1 + k] = friction[1 + k, 0] = walls.friction[k]

    def pairs(table):
        return " ".join(_num(x) for x in table.reshape(-1))

    body = sim.body
    g = np.array([body.gx, body.gy, body.gz])
    script = [
        "units si", "atom_style granular", "atom_modify map array", "dimension 3",
        f"boundary {'p' if periodic[0] else 'f'} {'p' if periodic[1] else 'f'} f",
        "newton off", "communicate single vel yes",
        f"read_data {os.path.join(directory, 'scene.data')}",
        f"neighbor {_num(sim.skin)} bin", "neigh_modify delay 0 every 1 check yes",
        "hard_particles yes",      # the walls' 10 GPa is above LIGGGHTS's default limit of 1 GPa in SI
        f"fix m1 all property/global youngsModulus peratomtype {' '.join(_num(e) for e in moduli)}",
        f"fix m2 all property/global poissonsRatio peratomtype {' '.join(_num(v) for v in poisson)}",
        f"fix m3 all property/global coefficientRestitution peratomtypepair {types} {pairs(restitution)}",
        f"fix m4 all property/global coefficientFriction peratomtypepair {types} {pairs(friction)}",
        "pair_style gran model hertz tangential history",
        "pair_coeff * *",
        f"timestep {_num(sim.dt)}",
    ]
    for k in range(n_walls):
        script.append(f"fix wall{k} all wall/gran model hertz tangential history primitive type {2 + k} "
                      f"zplane {_num(walls.origin[k, 2])}")
    script += _gravity_and_damping(g, body.damping)
    script += ["fix integrate all nve/sphere", "thermo 0", "thermo_style custom step ke"]
    float_format = " ".join(["%d"] + ["%.17g"] * 6)
    if dump_loads:
        script += [f"dump loads all custom 1 {os.path.join(directory, 'loads.dump')} id fx fy fz tqx tqy tqz",
                   f'dump_modify loads sort id format "{float_format}"', "run 0", "undump loads"]
    for steps in runs:
        script.append(f"run {int(steps)} post no")
    if dump_positions:
        fmt = " ".join(["%d"] + ["%.17g"] * 3)
        script += [f"dump positions all custom 1 {os.path.join(directory, 'positions.dump')} id x y z",
                   f'dump_modify positions sort id format "{fmt}"', "run 0", "undump positions"]
    path = os.path.join(directory, "in.fibredem")
    with open(path, "w") as f:
        f.write("\n".join(script) + "\n")
    return path


def run_liggghts(liggghts, mpirun, ranks, script, directory):
    """Run ``script`` on ``ranks`` MPI ranks; (loop seconds of each run, the log's text)."""
    log_path = os.path.join(directory, "log.liggghts")
    command = [liggghts, "-in", script, "-log", log_path, "-screen", "none", "-nocite"]
    if ranks > 1:
        if not mpirun:
            raise SystemExit(f"{ranks} LIGGGHTS ranks need an mpirun: none on PATH; pass --mpirun")
        command = [mpirun, "--allow-run-as-root", "--oversubscribe", "-np", str(ranks)] + command
    env = dict(os.environ, OMP_NUM_THREADS="1", OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    return vs_lammps.run_logged("LIGGGHTS", command, env, directory, log_path)


def check_scene(sim, liggghts, mpirun, check_steps):
    """Compare fibredem's ``sim`` (an ``unbonded`` scene, not yet advanced) with LIGGGHTS on one rank:
    ``load_difference`` at the first step (forces over the largest force, torques over it times the
    largest radius), ``path_difference`` after ``check_steps`` steps (RMS over the RMS displacement
    ``rms_displacement_m``)."""
    with tempfile.TemporaryDirectory() as directory:
        start = sim.particles.position.copy()
        script = write_liggghts(sim, directory, [check_steps], dump_loads=True, dump_positions=True)
        run_liggghts(liggghts, mpirun, 1, script, directory)
        theirs = _read_dump(os.path.join(directory, "loads.dump"), 6)
        end_theirs = _read_dump(os.path.join(directory, "positions.dump"), 3)
    return {**vs_lammps.load_difference(sim, theirs), **vs_lammps.path_difference(sim, start, end_theirs, check_steps)}


def scene_of(case):
    """A ``vs_lammps.build`` case (``lattice-NXxNYxNZ`` among them), unbonded."""
    return unbonded(vs_lammps.common_scene(vs_lammps.build(case)))


def fibredem_child(case, threads, steps, repeats, warmup_steps):
    """Timed in a child process with NUMBA_NUM_THREADS = threads (as vs_lammps.fibredem_child)."""
    return vs_lammps.time_windows(scene_of(case), steps, repeats, warmup_steps)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    vs_lammps.add_common_arguments(parser, "dilute-11200,demo-5kpa-4x4,lattice-24x24x20", "LIGGGHTS")
    parser.add_argument("--path-tolerance", type=float, default=1e-6, help="frictionless paths")
    parser.add_argument("--friction-path-tolerance", type=float, default=5e-2, help="paths with friction")
    parser.add_argument("--liggghts", default=shutil.which("liggghts") or "liggghts")
    parser.add_argument("--mpirun", default=shutil.which("mpirun"))
    args = parser.parse_args()
    if args.child:
        print(json.dumps(fibredem_child(args.child[0], int(args.child[1]), args.steps, args.repeats,
                                        args.warmup_steps)))
        return
    if not os.path.exists(args.liggghts) and shutil.which(args.liggghts) is None:
        raise SystemExit(f"no LIGGGHTS at {args.liggghts!r}: apt-get install liggghts (see this file's "
                         "docstring) and pass --liggghts")
    results = []
    for case in args.cases.split(","):
        sim = scene_of(case)
        n = sim.particles.position.shape[0]
        smooth = check_scene(frictionless(sim), args.liggghts, args.mpirun, args.check_steps)
        check = check_scene(sim, args.liggghts, args.mpirun, args.check_steps)
        check["frictionless_path_difference"] = smooth["path_difference"]
        print(f"{case} (unbonded): loads at the first step agree to {check['load_difference']:.2e} of the "
              f"largest ({check['largest_force_n']:.3g} N); after {args.check_steps} steps (RMS displacement "
              f"{check['rms_displacement_m']:.3g} m) the paths differ by {check['path_difference']:.2e} of it, "
              f"{smooth['path_difference']:.2e} with friction off", file=sys.stderr)
        if (check["load_difference"] > args.load_tolerance or smooth["path_difference"] > args.path_tolerance
                or check["path_difference"] > args.friction_path_tolerance):
            raise SystemExit(f"{case}: the two codes do not compute the same scene (loads "
                             f"{check['load_difference']:.3g} against {args.load_tolerance}, frictionless paths "
                             f"{smooth['path_difference']:.3g} against {args.path_tolerance}, paths "
                             f"{check['path_difference']:.3g} against {args.friction_path_tolerance}); no timing")
        for threads in (int(t) for t in args.threads.split(",")):
            def run_theirs():
                with tempfile.TemporaryDirectory() as directory:
                    script = write_liggghts(sim, directory, [args.warmup_steps] + [args.steps] * args.repeats)
                    loops, log = run_liggghts(args.liggghts, args.mpirun, threads, script, directory)
                return loops[1:], (re.search(r"LIGGGHTS \(Version ([^,)]*)", log) or [None, "?"])[1]

            rounds, version = vs_lammps.paired_rounds(__file__, case, threads, args, run_theirs)
            results.append({"scene": case if case.startswith("lattice-") else f"{case}-unbonded", "spheres": n,
                            "threads": threads, "steps": args.steps,
                            **vs_lammps.summarize(rounds, n, args.steps, "liggghts"), "rounds": rounds, **check,
                            "check_steps": args.check_steps, "liggghts_version": version})
    vs_lammps.print_results(results, "liggghts", "LIGGGHTS")


if __name__ == "__main__":
    main()
