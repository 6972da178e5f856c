"""fibredem against LAMMPS on the same scene. Run on demand: ``python benchmarks/vs_lammps.py``.

LAMMPS is not a dependency of fibredem; this needs a build with the GRANULAR and BPM packages, e.g. the
PyPI wheel (22 Jul 2025 when this was written) with its MPICH::

    python -m venv /tmp/lmp && /tmp/lmp/bin/pip install "lammps[mpi]"
    python benchmarks/vs_lammps.py --lmp /tmp/lmp/bin/lmp

(``--mpiexec`` defaults to the one beside ``--lmp``, and the wheel's own ``lib`` goes on
``LD_LIBRARY_PATH`` for its MPICH.)

The scene is a case of ``benchmarks/throughput.py`` (``dilute-11200``, ``result-NXxNY:PATH``, ...) or
``demo-5kpa-NXxNY`` (the demo's mat compressed to 5 kPa, tiled; ``demo_mat``) or ``lattice-NXxNYxNZ``
(free spheres on a squeezed cubic lattice, three contacts per sphere: the contact law's cost), made
into one both codes can start from exactly: its positions, at rest, with no contact history and every bond
unstrained (LAMMPS' ``bpm/rotational`` takes its bonds' rest state from the positions at its first run,
so fibredem is given the same rest state), every orientation the identity. The same walls (at their
current heights), gravity, background damping and dt. The models map one to one:

=========================  ================================  =========================================
fibredem                   LAMMPS                            mapping
=========================  ================================  =========================================
four-mode bonds (Wang      ``bond_style bpm/rotational       K_r, K_s, K_t, K_b = k_n, k_s, k_t, k_b per
2009 mid frame)            break no`` (Wang 2009)            bond type; breaking forces 1e30, no damping
Hertz normal               ``pair_style granular``           ``hertz`` with k_n = 4/3 E*
Mindlin tangential,        ``tangential mindlin``            k_t = 8 G*, x_gamma_t = sqrt(S_t / S_n)
Coulomb limit                                                = sqrt(4 G* / E*), mu
restitution damping        ``damping tsuji``                 gamma = c sqrt(2 E* a m*) here, alpha(e')
c sqrt(S_n m*)                                               sqrt(m* F_n / delta) there (22 Jul 2025):
                                                             e' solves alpha(e') = c sqrt(3/2)
                                                             (``--tsuji-sqrt2``: see tsuji_restitution)
bonded pairs never touch   ``special_bonds lj 0 1 1 coul     bonded pairs left out of the pair list
                           0 1 1``
plane walls                ``fix wall/gran granular          the same law with the wall's E*, G*, c
                           ... zplane``
gravity, damping           ``fix gravity``, ``fix viscous``, the scene's gamma, gamma_rot
                           ``fix viscous/sphere``
velocity Verlet            ``fix nve/bpm/sphere``            the same dt
pair list skin             ``neighbor SKIN bin``, rebuilt    fibredem's skin, rebuilt at half of it
                           when a sphere moved half of it
=========================  ================================  =========================================

Two checks before any timing, so that the times are of the same physics:

* the load on every sphere at the first step (contacts, walls, gravity; every bond is at its rest
  state in both, and LAMMPS's bonds are switched off for this, as they read rounding at rest, see
  ``check_scene``): forces within ``--load-tolerance`` (default 1e-6) of the largest force, torques
  of it times the largest radius;
* after ``--check-steps`` steps (default 1000) the spheres' paths agree: the RMS difference of the two
  codes' positions over the RMS displacement, within ``--path-tolerance`` (default 1e-2). Measured
  (2026-12-21, LAMMPS 22 Jul 2025): dilute-11200 1.3e-6; demo-5kpa-4x4 3.0e-3, and 3.3e-5 with
  friction off. Most of the rest with friction is the one place the tangential laws part in LAMMPS's
  source: its contact point's velocity takes the spheres' full radii (``wr = radi omegai + radj
  omegaj``) where its torque, and fibredem throughout, take the lever R - delta / 2. With that lever
  emulated in a scratch copy of fibredem (pairs and walls), the mat's paths part by 1.7e-4
  (``benchmarks/results/vs_lammps_lever_emulation.txt``).

Timing, in ``--rounds`` paired rounds (default 3): fibredem in a child process with
``NUMBA_NUM_THREADS=k``, median of ``--repeats`` windows of ``--steps`` steps after a warm-up (as
``throughput.py``), then LAMMPS's ``lmp`` under ``mpiexec -n k`` (its parallel mode here: GRANULAR and
BPM have no OpenMP styles), median of the loop times it reports for ``--repeats`` runs of ``--steps``
steps in one invocation after the same warm-up. The figure is the median over rounds of each round's
ratio LAMMPS / fibredem, with its range: on a shared machine the load drifts over minutes, and a
round's two codes run minutes apart at most. Prints a table, then one JSON line per case and thread
count.
"""
import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import throughput  # noqa: E402


def tsuji_alpha(e):
    """Tsuji, Tanaka & Ishida (1992)'s damping ratio alpha(e) as LAMMPS's ``damping tsuji`` fits it
    (Marshall 2009, Eq. 53): a polynomial in the restitution coefficient e."""
    return (1.2728 - 4.2783 * e + 11.087 * e**2 - 22.348 * e**3 + 27.467 * e**4 - 18.022 * e**5
            + 4.8218 * e**6)


def tsuji_restitution(c, sqrt2=False):
    """The e' whose ``damping tsuji`` gives fibredem's dashpot of coefficient ``c``.

    fibredem: gamma = c sqrt(S_n m*), S_n = 2 E* a (``contact_hertz_mindlin``). LAMMPS 22 Jul 2025:
    gamma = alpha(e') sqrt(m* F_n / delta), F_n / delta = 4/3 E* a; equal when alpha(e') = c sqrt(3/2).
    Later LAMMPS sources multiply alpha by sqrt(2) ("for effective mass convention",
    gran_sub_mod_damping.cpp), as Tsuji's alpha is defined with the spheres' mass, not m*; ``sqrt2``
    maps onto that: alpha(e') = c sqrt(3/4), and then e' is e within a few per cent
    (``tests/test_contacts.py``: our c(e) is Tsuji's alpha(e) so). The path check tells which one a
    LAMMPS build has: the wrong one parts the paths of the demo mat by 2e-2 in 10 steps.
    alpha falls monotonically from 1.27 at e = 0 to about 0 at e = 1, so bisection finds e'."""
    target = c * math.sqrt(0.75 if sqrt2 else 1.5)
    if target <= tsuji_alpha(1.0):
        return 1.0
    if target >= tsuji_alpha(0.0):
        raise ValueError(f"damping coefficient {c:.4g} needs alpha = {target:.4g}, beyond damping tsuji's largest "
                         f"alpha(0) = {tsuji_alpha(0.0):.4g}: this restitution has no e' in this convention")
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if tsuji_alpha(mid) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


#: The demo's mat compressed to 5 kPa, made once by ``demo_mat`` (benchmarks/.cache is not tracked).
DEMO_MAT = os.path.join(HERE, ".cache", "demo_5kpa.h5")


def demo_mat():
    """The path of ``DEMO_MAT``, made first where missing: ``examples/demo.json`` without its unloading
    (deposit, then compress to 5 kPa; about 2 minutes on 2 cores), so its final state is a real
    compressed mat, contacts loaded, top wall held."""
    if not os.path.exists(DEMO_MAT):
        from engine.runner import run_spec
        from engine.spec import Spec

        with open(os.path.join(os.path.dirname(HERE), "examples", "demo.json")) as f:
            doc = json.load(f)
        doc["protocol"] = [stage for stage in doc["protocol"] if stage["kind"] != "unload"]
        os.makedirs(os.path.dirname(DEMO_MAT), exist_ok=True)
        print(f"making {DEMO_MAT} (the demo's deposit and compression to 5 kPa) ...", file=sys.stderr)
        run_spec(Spec.model_validate(doc), output=DEMO_MAT, plots=False)
    return DEMO_MAT


def build(case):
    """``throughput.build``, plus ``demo-5kpa-NXxNY``: ``DEMO_MAT`` tiled NX x NY times (4x4: 11,520
    spheres, about the size of dilute-11200), and ``lattice-NXxNYxNZ`` (``lattice``)."""
    if case.startswith("demo-5kpa-"):
        return throughput.build(f"result-{case[len('demo-5kpa-'):]}:{demo_mat()}")
    if case.startswith("lattice-"):
        nx, ny, nz = (int(k) for k in case[len("lattice-"):].split("x"))
        return lattice(nx, ny, nz)
    return throughput.build(case)


def lattice(nx, ny, nz, squeeze=1e-3):
    """A contact-dense scene that stays dense without bonds: nx x ny x nz free spheres of the thesis'
    D on a simple cubic lattice of spacing (1 - squeeze) D (each pair overlapping by squeeze D),
    periodic in x and y, between a bottom and a top wall that each overlap their layer by half as much,
    under the demo's gravity (200 m/s^2) and material (restitution 0.5, friction 0.3). Every sphere
    touches its six neighbours (three contacts per sphere, against about 0.2 in the demo's mat at
    5 kPa): the contact law's cost."""
    import engine

    D = 18e-6
    a = (1.0 - squeeze) * D
    grid = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    position = (grid + 0.5) * a
    position[:, 2] = 0.5 * D * (1.0 - squeeze) + grid[:, 2] * a
    top = float(position[:, 2].max() + 0.5 * D * (1.0 - squeeze))
    n = position.shape[0]
    scene = engine.Scene(position=position, radius=np.full(n, 0.5 * D), fibre_id=np.arange(n, dtype=np.int64),
                         index_in_fibre=np.zeros(n, dtype=np.int64), bond_pairs=np.zeros((0, 2), dtype=np.int64),
                         material=engine.FibreMaterial(restitution=0.5, friction=0.3),
                         box=engine.Box(length=(nx * a, ny * a, 2.0 * top), periodic=(True, True, False)),
                         walls=[engine.Wall(restitution=0.5),
                                engine.Wall(origin=(0.0, 0.0, top), normal=(0.0, 0.0, -1.0), restitution=0.5)],
                         gravity=(0.0, 0.0, -200.0))
    return engine.Simulation(scene)


def common_scene(sim):
    """A fibredem simulation of ``sim``'s spheres as both codes can start from: at rest, no contact
    history, bonds unstrained in the current positions, orientations the identity, walls where they
    are now, the body forces ``sim`` has now, its dt and skin."""
    import engine

    scene = sim.scene
    n = sim.particles.position.shape[0]
    walls = [dataclasses.replace(w, origin=tuple(float(x) for x in sim.walls.origin[k]),
                                 velocity=(0.0, 0.0, 0.0))
             for k, w in enumerate(scene.walls)]
    body = sim.body
    fresh = dataclasses.replace(
        scene, position=sim.particles.position.copy(), velocity=np.zeros((n, 3)),
        angular_velocity=np.zeros((n, 3)), bond_rest_length=None, initial_state=None, walls=walls,
        gravity=(body.gx, body.gy, body.gz), damping=body.damping, angular_damping=body.angular_damping,
        box=engine.Box(length=tuple(float(x) for x in sim.box_length),
                       periodic=tuple(bool(p) for p in sim.periodic)))
    # The fresh simulation takes its masses from the scene's density (where a spec's mass scaling
    # is): they must be the masses the case ran with, as LAMMPS gets its density from them.
    out = engine.Simulation(fresh, dt=sim.dt, skin=sim.skin, max_overlap_ratio=float(sim.guard_limits[0]))
    if not np.allclose(out.particles.mass, sim.particles.mass, rtol=1e-12, atol=0.0):
        raise SystemExit("the case's spheres carry a scaled mass; set its density in the scene instead")
    return out


def _gravity_and_damping(g, damping):
    """``fix gravity`` and ``fix viscous`` for gravity ``g`` (m/s^2) and damping (kg/s): written alike
    for LAMMPS and LIGGGHTS."""
    lines = []
    if np.linalg.norm(g) > 0.0:
        u = g / np.linalg.norm(g)
        lines.append(f"fix gravity all gravity {_num(np.linalg.norm(g))} "
                     f"vector {_num(u[0])} {_num(u[1])} {_num(u[2])}")
    if damping > 0.0:
        lines.append(f"fix damping all viscous {_num(damping)}")
    return lines


def _check_supported(sim):
    if sim.periodic[2]:
        raise SystemExit("a box periodic in z is not mapped here (walls bound z)")
    if sim.constraints is not None:
        raise SystemExit("constrained spheres (clamps, applied loads) are not mapped to LAMMPS here")
    if sim.bond_damping is not None:
        raise SystemExit("bond dashpots are not mapped to LAMMPS here (its bond damping is another model)")
    if sim.walls is not None:
        normals = sim.walls.normal
        if not all(abs(abs(nz) - 1.0) < 1e-12 for nz in normals[:, 2]):
            raise SystemExit("only walls normal to z map onto LAMMPS's zplane")


def write_lammps(sim, directory, runs, dump_loads=False, dump_positions=False, bonds_off=False,
                 tsuji_sqrt2=False):
    """Write ``scene.data`` and ``in.fibredem`` for ``sim`` (a ``common_scene``) into ``directory``.
    ``runs``: the step counts of the ``run`` commands, in order. ``bonds_off``: ``bond_style zero`` (the
    bonds kept, and kept out of the pair list, but without forces). Returns the input file's path."""
    _check_supported(sim)
    ps = sim.particles
    n = ps.position.shape[0]
    L = sim.box_length
    periodic = sim.periodic.astype(bool)
    # Non-periodic bounds shrink-wrap (LAMMPS "m"), so a sphere that bounces up is never lost; these
    # are their starting extents: the spheres' and the walls', with a margin.
    z = ps.position[:, 2]
    r = ps.radius
    walls_z = sim.walls.origin[:, 2] if sim.walls is not None else np.zeros(0)
    z_lo = float(min([z.min() - 2 * r.max(), *walls_z]))
    z_hi = float(max([z.max() + 2 * r.max(), *walls_z]))
    density = ps.mass / (4.0 / 3.0 * math.pi * r**3)
    bonds = sim.bonds
    types = np.zeros(0, dtype=np.int64)
    table = np.zeros((0, 4))
    if bonds is not None:
        table, types = np.unique(bonds.stiffness, axis=0, return_inverse=True)
        types = types.reshape(-1)
    lines = ["fibredem scene for LAMMPS (benchmarks/vs_lammps.py)", "",
             f"{n} atoms", "1 atom types"]
    if bonds is not None:
        per_sphere = int(np.bincount(np.concatenate([bonds.i, bonds.j]), minlength=n).max())
        lines += [f"{bonds.i.shape[0]} bonds", f"{table.shape[0]} bond types",
                  f"{per_sphere} extra bond per atom"]
    x_hi = L[0] if periodic[0] else float(ps.position[:, 0].max() + 2 * r.max())
    y_hi = L[1] if periodic[1] else float(ps.position[:, 1].max() + 2 * r.max())
    x_lo = 0.0 if periodic[0] else float(ps.position[:, 0].min() - 2 * r.max())
    y_lo = 0.0 if periodic[1] else float(ps.position[:, 1].min() - 2 * r.max())
    lines += ["", f"{_num(x_lo)} {_num(x_hi)} xlo xhi", f"{_num(y_lo)} {_num(y_hi)} ylo yhi",
              f"{_num(z_lo)} {_num(z_hi)} zlo zhi", "", "Atoms # bpm/sphere", ""]
    fid = sim.scene.fibre_id
    for i in range(n):
        x, y, zz = ps.position[i]
        lines.append(f"{i + 1} {int(fid[i]) + 1} 1 {_num(2 * r[i])} {_num(density[i])} "
                     f"{_num(x)} {_num(y)} {_num(zz)}")
    if bonds is not None:
        lines += ["", "Bonds", ""]
        for b in range(bonds.i.shape[0]):
            lines.append(f"{b + 1} {types[b] + 1} {bonds.i[b] + 1} {bonds.j[b] + 1}")
    with open(os.path.join(directory, "scene.data"), "w") as f:
        f.write("\n".join(lines) + "\n")

    law = sim.law
    big = 1e30

    def granular(e_eff, g_eff, friction, damping_coefficient):
        e = tsuji_restitution(damping_coefficient, tsuji_sqrt2)
        x_gamma_t = math.sqrt(4.0 * g_eff / e_eff)
        return (f"hertz {_num(4.0 / 3.0 * e_eff)} {_num(e)} tangential mindlin {_num(8.0 * g_eff)} "
                f"{_num(x_gamma_t)} {_num(friction)} damping tsuji")

    body = sim.body
    g = np.array([body.gx, body.gy, body.gz])
    script = [
        "units si", "atom_style bpm/sphere", "dimension 3",
        f"boundary {'p' if periodic[0] else 'm'} {'p' if periodic[1] else 'm'} m",
        "newton on", "comm_modify vel yes",
        "special_bonds lj 0 1 1 coul 0 1 1",
        f"read_data {os.path.join(directory, 'scene.data')}",
        "pair_style granular",
        f"pair_coeff * * {granular(law.e_eff, law.g_eff, law.friction, law.damping_coefficient)}",
    ]
    if bonds is not None and bonds_off:
        script += ["bond_style zero", "bond_coeff *"]
    elif bonds is not None:
        script.append("bond_style bpm/rotational break no smooth no")
        for t, (kn, ks, kt, kb) in enumerate(table):
            # K_r K_s K_t K_b, breaking force/torque thresholds (never reached), no bond damping.
            script.append(f"bond_coeff {t + 1} {_num(kn)} {_num(ks)} {_num(kt)} {_num(kb)} "
                          f"{big} {big} {big} {big} 0 0 0 0")
    script += [f"neighbor {_num(sim.skin)} bin", "neigh_modify delay 0 every 1 check yes",
               f"timestep {_num(sim.dt)}", "fix integrate all nve/bpm/sphere"]
    if sim.walls is not None:
        w = sim.walls
        for k in range(w.origin.shape[0]):
            lo, hi = ("NULL", _num(w.origin[k, 2])) if w.normal[k, 2] < 0 else (_num(w.origin[k, 2]), "NULL")
            script.append(f"fix wall{k} all wall/gran granular "
                          f"{granular(w.e_eff[k], w.g_eff[k], w.friction[k], w.damping_coefficient[k])} "
                          f"zplane {lo} {hi}")
    script += _gravity_and_damping(g, body.damping)
    if body.angular_damping > 0.0:
        script.append(f"fix angular_damping all viscous/sphere {_num(body.angular_damping)}")
    script += ["thermo 0", "thermo_style custom step ke"]
    if dump_loads:
        script += ["run 0",
                   f"write_dump all custom {os.path.join(directory, 'loads.dump')} id fx fy fz tqx tqy tqz "
                   "modify sort id format float %.17g"]
    for steps in runs:
        script.append(f"run {int(steps)} post no")
    if dump_positions:
        script.append(f"write_dump all custom {os.path.join(directory, 'positions.dump')} id x y z "
                      "modify sort id format float %.17g")
    path = os.path.join(directory, "in.fibredem")
    with open(path, "w") as f:
        f.write("\n".join(script) + "\n")
    return path


def _num(x):
    """A float as LAMMPS reads it back to the last bit."""
    return repr(float(x))


def _read_dump(path, columns):
    with open(path) as f:
        lines = f.read().splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith("ITEM: ATOMS")) + 1
    data = np.array([[float(x) for x in line.split()] for line in lines[start:] if line.strip()])
    return data[np.argsort(data[:, 0]), 1:1 + columns]


def lammps_environment(lmp):
    """The environment for ``lmp``: its prefix's ``lib`` (the wheel's MPICH) on LD_LIBRARY_PATH."""
    env = dict(os.environ)
    lib = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(lmp))), "lib")
    if os.path.isdir(lib):
        earlier = [env["LD_LIBRARY_PATH"]] if env.get("LD_LIBRARY_PATH") else []
        env["LD_LIBRARY_PATH"] = os.pathsep.join([lib] + earlier)
    env["OMP_NUM_THREADS"] = "1"
    return env


def run_lammps(lmp, mpiexec, ranks, script, directory):
    """Run ``script`` on ``ranks`` MPI ranks; (loop seconds of each run, the log's text)."""
    log_path = os.path.join(directory, "log.lammps")
    command = [lmp, "-in", script, "-log", log_path, "-screen", "none"]
    if ranks > 1 and not mpiexec:
        raise SystemExit(f"{ranks} LAMMPS ranks need an mpiexec: none beside {lmp} or on PATH; pass --mpiexec")
    if mpiexec:
        command = [mpiexec, "-n", str(ranks)] + command
    return run_logged("LAMMPS", command, lammps_environment(lmp), directory, log_path)


def run_logged(name, command, env, directory, log_path):
    """Run a LAMMPS-family ``command`` in ``directory``; (the loop seconds its log reports for each
    run, the log's text). A failure, or an ERROR in the log, stops with the log's tail."""
    out = subprocess.run(command, env=env, capture_output=True, text=True, cwd=directory)
    log = ""
    if os.path.exists(log_path):
        with open(log_path) as f:
            log = f.read()
    if out.returncode != 0 or "ERROR" in log:
        tail = "\n".join((log or out.stderr or out.stdout).splitlines()[-15:])
        raise SystemExit(f"{name} failed ({' '.join(command)}):\n{tail}")
    loops = [float(m.group(1)) for m in re.finditer(r"Loop time of ([0-9.eE+-]+) on (\d+) procs", log)]
    return loops, log


def check_scene(sim, lmp, mpiexec, check_steps, tsuji_sqrt2=False):
    """Compare fibredem's ``sim`` (a ``common_scene``, not yet advanced) with LAMMPS on one rank.

    Returns a dict: ``load_difference``, the largest difference of the loads at the first step (forces
    over the largest force, torques over it times the largest radius) with LAMMPS's bonds switched off;
    ``lammps_rest_bond_force_n``, the largest force LAMMPS's unstrained bonds put on a sphere there
    (rounding: ``bpm/rotational`` measures the shear angle as acos of a dot product, so a bond at its
    rest state reads up to sqrt(2 eps) ~ 2e-8 rad; fibredem's log map reads 1e-16); ``path_difference``,
    the RMS difference of the positions after ``check_steps`` steps over the RMS displacement
    ``rms_displacement_m``. At rest every bond is unstrained in both codes, so the first-step loads test
    the contacts, walls and gravity; the bonds are tested by the paths."""
    with tempfile.TemporaryDirectory() as directory:
        start = sim.particles.position.copy()
        run_lammps(lmp, mpiexec, 1, write_lammps(sim, directory, [], dump_loads=True, bonds_off=True,
                                                 tsuji_sqrt2=tsuji_sqrt2), directory)
        unbonded = _read_dump(os.path.join(directory, "loads.dump"), 6)
        script = write_lammps(sim, directory, [check_steps], dump_loads=True, dump_positions=True,
                              tsuji_sqrt2=tsuji_sqrt2)
        run_lammps(lmp, mpiexec, 1, script, directory)
        bonded = _read_dump(os.path.join(directory, "loads.dump"), 6)
        end_theirs = _read_dump(os.path.join(directory, "positions.dump"), 3)
    loads = load_difference(sim, unbonded)
    rest_bond_force = float(np.abs(bonded[:, :3] - unbonded[:, :3]).max())
    return {**loads, "lammps_rest_bond_force_n": rest_bond_force,
            **path_difference(sim, start, end_theirs, check_steps)}


def load_difference(sim, theirs):
    """``load_difference``: the largest difference between ``sim``'s loads at its first step and
    ``theirs`` ([n, 6] forces and torques), forces over the largest force, torques over it times the
    largest radius; ``largest_force_n``."""
    sim._initial_loads()
    ours = np.concatenate([sim.particles.force, sim.particles.torque], axis=1)
    # A component zero in one code and rounding (1e-16 of the load) in the other is no difference.
    force_scale = max(float(np.abs(ours[:, :3]).max()), 1e-300)
    scale = np.array([force_scale] * 3 + [force_scale * float(sim.particles.radius.max())] * 3)
    return {"load_difference": float((np.abs(ours - theirs).max(axis=0) / scale).max()),
            "largest_force_n": force_scale}


def path_difference(sim, start, end_theirs, steps):
    """Advance ``sim`` ``steps`` steps from positions ``start``; ``path_difference``, the RMS difference
    of its positions and ``end_theirs`` over ``rms_displacement_m``, its RMS displacement (both across
    the periodic faces by the minimum image)."""
    sim.run(steps)
    L = sim.box_length
    periodic = sim.periodic.astype(bool)

    def unwrap(d):
        d = d.copy()
        for k in range(3):
            if periodic[k]:
                d[:, k] -= L[k] * np.round(d[:, k] / L[k])
        return d

    moved = float(np.sqrt(np.mean(np.sum(unwrap(sim.particles.position - start)**2, axis=1))))
    apart = float(np.sqrt(np.mean(np.sum(unwrap(sim.particles.position - end_theirs)**2, axis=1))))
    return {"path_difference": apart / moved if moved > 0 else apart, "rms_displacement_m": moved}


def fibredem_child(case, threads, steps, repeats, warmup_steps):
    """Timed in a child process with NUMBA_NUM_THREADS = threads (as throughput.measure)."""
    return time_windows(common_scene(build(case)), steps, repeats, warmup_steps)


def time_windows(sim, steps, repeats, warmup_steps):
    """The median of ``repeats`` windows of ``steps`` steps after ``warmup_steps``, with the windows,
    the contacts and the rebuilds."""
    sim.run(warmup_steps)
    windows = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sim.run(steps, chunk=steps)
        windows.append(time.perf_counter() - t0)
    return {"seconds": float(np.median(windows)), "windows_s": windows, "contacts": sim.contacts(),
            "rebuilds": sim.rebuilds}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(parser, "dilute-11200,demo-5kpa-4x4", "LAMMPS")
    parser.add_argument("--path-tolerance", type=float, default=1e-2)
    parser.add_argument("--tsuji-sqrt2", action="store_true",
                        help="map the contact damping onto a LAMMPS whose damping tsuji multiplies alpha by "
                             "sqrt(2) (later than 22 Jul 2025; see tsuji_restitution)")
    parser.add_argument("--lmp", default=shutil.which("lmp") or "lmp")
    parser.add_argument("--mpiexec", default=None, help="default: mpiexec beside --lmp, else on PATH")
    args = parser.parse_args()
    if args.child:
        print(json.dumps(fibredem_child(args.child[0], int(args.child[1]), args.steps, args.repeats,
                                        args.warmup_steps)))
        return
    mpiexec = args.mpiexec or (os.path.join(os.path.dirname(args.lmp), "mpiexec")
                               if os.path.exists(os.path.join(os.path.dirname(args.lmp), "mpiexec"))
                               else shutil.which("mpiexec"))
    if not os.path.exists(args.lmp) and shutil.which(args.lmp) is None:
        raise SystemExit(f"no LAMMPS at {args.lmp!r}: install one (see this file's docstring) and pass --lmp")
    results = []
    for case in args.cases.split(","):
        sim = common_scene(build(case))
        n = sim.particles.position.shape[0]
        check = check_scene(sim, args.lmp, mpiexec, args.check_steps, args.tsuji_sqrt2)
        print(f"{case}: loads at the first step agree to {check['load_difference']:.2e} of the largest "
              f"({check['largest_force_n']:.3g} N; LAMMPS's unstrained bonds add up to "
              f"{check['lammps_rest_bond_force_n']:.3g} N of rounding); after {args.check_steps} steps (RMS "
              f"displacement {check['rms_displacement_m']:.3g} m) the paths differ by "
              f"{check['path_difference']:.2e} of it", file=sys.stderr)
        if check["load_difference"] > args.load_tolerance or check["path_difference"] > args.path_tolerance:
            raise SystemExit(f"{case}: the two codes do not compute the same scene (loads "
                             f"{check['load_difference']:.3g} against {args.load_tolerance}, paths "
                             f"{check['path_difference']:.3g} against {args.path_tolerance}); no timing")
        for threads in (int(t) for t in args.threads.split(",")):
            def run_theirs():
                with tempfile.TemporaryDirectory() as directory:
                    script = write_lammps(sim, directory, [args.warmup_steps] + [args.steps] * args.repeats,
                                          tsuji_sqrt2=args.tsuji_sqrt2)
                    loops, log = run_lammps(args.lmp, mpiexec, threads, script, directory)
                return loops[1:], (re.search(r"LAMMPS \(([^)]*)\)", log) or [None, "?"])[1]

            rounds, version = paired_rounds(__file__, case, threads, args, run_theirs)
            results.append({"scene": case, "spheres": n, "threads": threads, "steps": args.steps,
                            **summarize(rounds, n, args.steps, "lammps"), "rounds": rounds, **check,
                            "check_steps": args.check_steps, "lammps_version": version})
    print_results(results, "lammps", "LAMMPS")


def add_common_arguments(parser, cases, name):
    """The cases, timing and load-check options both comparisons take (``name``: the other code)."""
    parser.add_argument("--cases", default=cases)
    parser.add_argument("--threads", default="1,2", help=f"fibredem threads and {name} MPI ranks")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5, help="timed windows (runs) per code per round")
    parser.add_argument("--rounds", type=int, default=3, help=f"paired rounds: fibredem then {name}, each time")
    parser.add_argument("--warmup-steps", type=int, default=200)
    parser.add_argument("--check-steps", type=int, default=1000)
    parser.add_argument("--load-tolerance", type=float, default=1e-6)
    parser.add_argument("--child", nargs=2, help=argparse.SUPPRESS)


def paired_rounds(script, case, threads, args, run_theirs):
    """``args.rounds`` rounds, each fibredem's windows (``script --child`` in a process of its own with
    NUMBA_NUM_THREADS = threads), then the other code's (``run_theirs()``: its window seconds and
    version), back to back: the ratio of a round's two medians is the figure, as the machine's load
    drifts over minutes. Returns (rounds, version)."""
    rounds, version = [], "?"
    for _ in range(args.rounds):
        env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
        out = subprocess.run([sys.executable, script, "--child", case, str(threads), "--steps", str(args.steps),
                              "--repeats", str(args.repeats), "--warmup-steps", str(args.warmup_steps)],
                             env=env, capture_output=True, text=True)
        if out.returncode != 0:
            sys.stderr.write(out.stderr)
            raise SystemExit(f"fibredem on {case}, {threads} threads, failed")
        ours = json.loads(out.stdout.strip().splitlines()[-1])
        windows, version = run_theirs()
        rounds.append({"fibredem_s": ours["seconds"], "other_s": float(np.median(windows)),
                       "fibredem_windows_s": ours["windows_s"], "other_windows_s": windows,
                       "contacts_fibredem": ours["contacts"]})
    return rounds, version


def summarize(rounds, n, steps, other):
    """Medians over ``rounds`` and the median and range of their ratios, ``other`` naming the keys
    (``lammps_s``, ...); the rounds' own keys are renamed to match."""
    for r in rounds:
        r[f"{other}_s"] = r.pop("other_s")
        r[f"{other}_windows_s"] = r.pop("other_windows_s")
    ratios = [r[f"{other}_s"] / r["fibredem_s"] for r in rounds]
    fibredem_s = float(np.median([r["fibredem_s"] for r in rounds]))
    other_s = float(np.median([r[f"{other}_s"] for r in rounds]))
    return {"fibredem_s": fibredem_s, f"{other}_s": other_s, "speedup": float(np.median(ratios)),
            "speedup_range": [min(ratios), max(ratios)], "fibredem_sphere_steps_per_s": n * steps / fibredem_s,
            f"{other}_sphere_steps_per_s": n * steps / other_s}


def print_results(results, other, name):
    """The table (``name``: the other code as printed), then one JSON line per result."""
    width = max([26] + [len(r["scene"]) + 2 for r in results])
    ratio = f"{name}/fibredem"
    header = (f"{'scene':<{width}}{'spheres':>9}{'thr':>5}{'steps':>7}{'fibredem s':>12}{name + ' s':>12}"
              f"{ratio:>{len(ratio) + 2}}{'rounds':>14}")
    print(header)
    print("-" * len(header))
    for r in results:
        low, high = r["speedup_range"]
        print(f"{r['scene']:<{width}}{r['spheres']:>9}{r['threads']:>5}{r['steps']:>7}{r['fibredem_s']:>12.3f}"
              f"{r[other + '_s']:>12.3f}{r['speedup']:>{len(ratio) + 2}.2f}{f'{low:.2f}-{high:.2f}':>14}")
    for r in results:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
