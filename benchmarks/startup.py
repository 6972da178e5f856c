"""What an explicit network costs before its first step: the critical time step over distinct bonds.

    python benchmarks/startup.py                      # 100, 1,000 and 10,000 distinct bonds
    python benchmarks/startup.py --bonds 2000 --json benchmarks/results/startup.json

A generated network has one bond case (every bond the same sphere pair at the same rest length), so
its critical step is one chain problem. An explicit network of measured sphere centres has as many
cases as bonds: each is the chain's Bloch-wave eigenproblems of ``engine.timestep`` (181 undamped,
61 damped wave numbers). ``Simulation`` evaluates them in one batched call
(``bond_critical_time_steps``); this times its setup against one call per bond, as it was made
until 2026-12-14 (``bond_critical_time_step``, run on the first ``--loop-bonds`` bonds and scaled),
and checks on those bonds that both give the same steps to the last bit (np.round to 1e-15 m, as
``Simulation`` keys its bonds, is Python's round for these lengths). The one-bond code that the
batched one replaced is kept as ``tests/test_integrator.py``'s reference; per call it cost about
the same (3.0 ms a bond in the loop before, 2026-12-14). Medians of ``--repeats``.
Prints a table, then one JSON line per size.

    python benchmarks/startup.py --spec examples/thesis_size_mat.json

times instead what a spec's run costs before its first step: building its scene (placing the fibres)
and setting up the ``Simulation`` (bond table, stiffness, critical step, pair list), medians of
``--repeats``, with the bond-table build (``make_bonds``) timed on its own.
"""
import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

D = 18e-6


def explicit_fibres(n_bonds, spheres_per_fibre=101, seed=5):
    """Straight fibres whose sphere spacings scatter by 1 % (distinct rest lengths), laid side by side."""
    rng = np.random.default_rng(seed)
    fibres = []
    for f in range(-(-n_bonds // (spheres_per_fibre - 1))):
        steps = D * (1.0 + 0.01 * rng.random(spheres_per_fibre))
        steps[0] = 0.0
        x = np.cumsum(steps)
        fibres.append(np.column_stack([x + 1e-4, np.full_like(x, 1e-4 + 3 * D * f), np.full_like(x, 1e-4)]))
    return fibres


def measure(n_bonds, loop_bonds, repeats):
    import engine
    from engine.timestep import bond_critical_time_step, bond_critical_time_steps

    fibres = explicit_fibres(n_bonds)
    width = 3 * D * len(fibres) + 2e-4
    scene = engine.Scene.from_fibres(fibres, gravity=(0, 0, 0), box=engine.Box(
        length=(fibres[0][-1, 0] + 2e-4, width, 4e-4), periodic=(False, False, False)))
    times, sim = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        sim = engine.Simulation(scene)
        times.append(time.perf_counter() - started)
    ps, bonds = sim.particles, sim.bonds
    n = min(loop_bonds, bonds.i.shape[0])
    i, j = bonds.i[:n], bonds.j[:n]
    cases = (np.minimum(ps.mass[i], ps.mass[j]), np.minimum(ps.inertia[i], ps.inertia[j]),
             np.round(bonds.length0[:n], 15), bonds.stiffness[:n],
             sim.bond_damping[:n] if sim.bond_damping is not None else np.zeros((n, 4)))
    started = time.perf_counter()
    loop = [bond_critical_time_step(*(float(c[b]) for c in cases[:3]), tuple(cases[3][b]), tuple(cases[4][b]),
                                    sim.body.damping, sim.body.angular_damping) for b in range(n)]
    loop_s = (time.perf_counter() - started) * bonds.i.shape[0] / n
    batched = bond_critical_time_steps(*cases, sim.body.damping, sim.body.angular_damping)
    distinct = len({round(v, 15) for v in bonds.length0})
    return {"bonds": int(bonds.i.shape[0]), "distinct_lengths": distinct,
            "simulation_setup_s": statistics.median(times), "per_bond_loop_s": loop_s,
            "loop_over_setup": loop_s / statistics.median(times),
            "checked_bonds": n, "same_as_loop": bool(np.array_equal(batched, loop)),
            "critical_dt_s": sim.critical_dt}


def measure_spec(path, repeats):
    import engine
    from engine.bonds import make_bonds
    from engine.spec import Spec, build_scene

    spec = Spec.model_validate_json(open(path).read())
    scene_s, setup_s, bonds_s = [], [], []
    for _ in range(repeats):
        started = time.perf_counter()
        scene = build_scene(spec)
        scene_s.append(time.perf_counter() - started)
        started = time.perf_counter()
        sim = engine.Simulation(scene)
        setup_s.append(time.perf_counter() - started)
        started = time.perf_counter()
        make_bonds(np.asarray(scene.bond_pairs), sim.particles.position, sim.particles.orientation,
                   sim.bonds.stiffness, sim.box_length, sim.periodic)
        bonds_s.append(time.perf_counter() - started)
    return {"spec": path, "spheres": int(scene.n_spheres), "bonds": int(sim.bonds.i.shape[0]),
            "build_scene_s": statistics.median(scene_s), "simulation_setup_s": statistics.median(setup_s),
            "make_bonds_s": statistics.median(bonds_s), "critical_dt_s": sim.critical_dt}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bonds", default="100,1000,10000", help="comma-separated bond counts")
    parser.add_argument("--loop-bonds", type=int, default=300, help="bonds the per-bond loop times")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="write the rows as JSON here")
    parser.add_argument("--spec", help="time this spec's scene building and Simulation set-up instead")
    args = parser.parse_args()
    if args.spec:
        row = measure_spec(args.spec, args.repeats)
        print(f"{'spheres':>8}{'bonds':>8}{'scene s':>9}{'setup s':>9}{'of it bonds s':>15}")
        print(f"{row['spheres']:>8}{row['bonds']:>8}{row['build_scene_s']:>9.2f}{row['simulation_setup_s']:>9.2f}"
              f"{row['make_bonds_s']:>15.2f}")
        print(json.dumps(row))
        return
    measure(10, 10, 1)          # imports and first calls out of the timings
    rows = [measure(int(b), args.loop_bonds, args.repeats) for b in args.bonds.split(",")]
    print(f"{'bonds':>8}{'distinct':>10}{'setup s':>10}{'loop s':>10}{'ratio':>8}  same dt (bonds checked)")
    for r in rows:
        print(f"{r['bonds']:>8}{r['distinct_lengths']:>10}{r['simulation_setup_s']:>10.2f}"
              f"{r['per_bond_loop_s']:>10.2f}{r['loop_over_setup']:>7.1f}x  {r['same_as_loop']} ({r['checked_bonds']})")
    if args.json:
        with open(args.json + ".tmp", "w") as fh:
            json.dump(rows, fh, indent=1)
        os.replace(args.json + ".tmp", args.json)
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
