"""Numerical stability stress test: dt from 0.1x to 1.5x the engine's estimated critical step.

    python benchmarks/stability.py [--steps 20000] [--json out.json] [--plot docs/img/stability.png]

Three undamped, frictionless (conservative) scenes, each run for the same number of steps at
``factor x critical_dt`` (the engine's estimate, ``Simulation.critical_dt``):

* ``single-fibre``: a free straight fibre of 20 spheres with random sphere velocities (0.05 m/s) and
  spins: every bond mode is excited, the chain's fastest mode included;
* ``sphere-gas``: 125 loose spheres with random velocities (1 m/s) in a periodic box: Hertz collisions
  only, no bonds;
* ``dense-network``: the 1,200-sphere network of ``benchmarks/accuracy.py`` deposited (many lasting
  contacts), elastic and frictionless, with random sphere velocities of 0.05 m/s added.

For each run: whether it stays bounded (no stability guard trips, everything finite), the energy
deviation ``max |E(t) - E(0)| / E(0)`` over samples every ``steps / 100`` steps (E = kinetic + bond +
contact + wall contact energy), and the drift: the mean energy of the last tenth of the samples against
the first tenth, over E(0). Velocity Verlet does not conserve E exactly but a nearby "shadow" energy, so
E fluctuates by about (omega dt)^2 / 8 of the energy in a mode of angular frequency omega, without a
trend (Hairer, Lubich & Wanner 2006, Geometric Numerical Integration, ch. IX): near the limit the
deviation is large but the drift stays small until the step passes the limit. The estimate is **conservative** if every run below 1x is bounded, and **tight**
if a scene whose step is set by its fastest mode blows up below 1.5x.
"""
import argparse
import json
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

D = 18e-6
FACTORS = (0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 1.0, 1.05, 1.1, 1.2, 1.3, 1.5)


def single_fibre(rng):
    import engine

    fibre = np.array([[1e-4 + k * D, 2e-4, 2e-4] for k in range(20)])
    scene = engine.Scene.from_fibres([fibre], gravity=(0.0, 0.0, 0.0), box=engine.Box(length=(1e-3, 1e-3, 1e-3)),
                                     material=engine.FibreMaterial(friction=0.0, restitution=1.0))
    scene.velocity = rng.normal(0.0, 0.05, (20, 3))
    scene.angular_velocity = rng.normal(0.0, 0.05 / (D / 2), (20, 3))
    return scene


def sphere_gas(rng):
    import engine

    side = 5
    box = side * 2.5 * D
    grid = (np.arange(side) + 0.5) * 2.5 * D
    pos = np.array([[x, y, z] for x in grid for y in grid for z in grid])
    scene = engine.Scene.from_fibres([[p] for p in pos], gravity=(0.0, 0.0, 0.0),
                                     box=engine.Box(length=(box, box, box), periodic=(True, True, True)),
                                     material=engine.FibreMaterial(friction=0.0, restitution=1.0))
    scene.velocity = rng.normal(0.0, 1.0, pos.shape)
    return scene


def dense_network(rng):
    """The accuracy benchmark's deposited mat, elastic, frictionless, no gravity, walls kept."""
    from accuracy import NETWORK, ensure_deposit
    from engine.spec import Spec, build_scene

    doc = {k: NETWORK[k] for k in ("box", "outputs", "seed")}
    doc["material"] = {"restitution": 1.0, "friction": 0.0}
    doc["body"] = {"gravity": [0.0, 0.0, 0.0]}
    doc["network"] = {"kind": "result", "path": ensure_deposit()}
    doc["protocol"] = [{"kind": "run", "steps": 1}]
    scene = build_scene(Spec.model_validate(doc))
    for w in scene.walls:
        w.friction = 0.0
        w.restitution = 1.0
    return scene


SCENES = {"single-fibre": single_fibre, "sphere-gas": sphere_gas, "dense-network": dense_network}


def total_energy(sim):
    return sum(sim.energies().values())


def run(scene_name, factor, steps, seed=1):
    import engine

    rng = np.random.default_rng(seed)
    scene = SCENES[scene_name](rng)
    sim = engine.Simulation(scene, safety_factor=factor)
    if scene.initial_state is not None:
        sim.load_state(scene.initial_state, same_dt=False)
        sim.particles.velocity[:] = rng.normal(0.0, 0.05, sim.particles.velocity.shape)
        sim.particles.angular_velocity[:] = 0.0
        sim._loads_known = False
    e0 = total_energy(sim)
    deviation = 0.0
    energies = [e0]
    out = {"scene": scene_name, "factor": factor, "dt_s": sim.dt, "critical_dt_s": sim.critical_dt,
           "limited_by": sim.critical_dt_limit, "spheres": scene.n_spheres, "steps": steps}
    every = max(steps // 100, 1)
    start = sim.step     # a loaded state keeps its step count
    try:
        while sim.step - start < steps:
            sim.run(min(every, steps - (sim.step - start)), chunk=every)
            e = total_energy(sim)
            if not math.isfinite(e):
                raise engine.StabilityError(sim.step, -1, "energy is not finite", e)
            deviation = max(deviation, abs(e - e0) / e0)
            energies.append(e)
        tenth = max(len(energies) // 10, 1)
        drift = abs(np.mean(energies[-tenth:]) - np.mean(energies[:tenth])) / e0
        out.update(bounded=True, energy_deviation=deviation, energy_drift=drift, guard=None)
    except engine.StabilityError as err:
        out.update(bounded=False, energy_deviation=deviation, energy_drift=math.nan, guard=str(err),
                   failed_at_step=err.step - start)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--scenes", default=",".join(SCENES))
    parser.add_argument("--json")
    parser.add_argument("--plot")
    args = parser.parse_args()
    sys.path.insert(0, HERE)
    rows = [run(s, f, args.steps) for s in args.scenes.split(",") for f in FACTORS]
    header = (f"{'scene':<15}{'factor':>7}{'dt, s':>11}{'bounded':>9}{'deviation':>11}{'drift':>11}"
              f"  limited by / guard")
    print(header)
    print("-" * len(header))
    for r in rows:
        note = r["limited_by"] if r["bounded"] else f"step {r['failed_at_step']}: {r['guard'][:70]}"
        print(f"{r['scene']:<15}{r['factor']:>7.2f}{r['dt_s']:>11.3e}{str(r['bounded']):>9}"
              f"{r['energy_deviation']:>11.2e}{r['energy_drift']:>11.2e}  {note}")
    verdict = {}
    for s in args.scenes.split(","):
        mine = [r for r in rows if r["scene"] == s]
        below = all(r["bounded"] for r in mine if r["factor"] < 1.0)
        first_blowup = min((r["factor"] for r in mine if not r["bounded"]), default=None)
        verdict[s] = {"conservative": below, "first_blowup_factor": first_blowup,
                      "tight": first_blowup is not None and first_blowup <= 1.5}
        print(f"{s}: conservative {below}, first blow-up at {first_blowup}x, tight {verdict[s]['tight']}")
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        for k, s in enumerate(args.scenes.split(",")):
            mine = [r for r in rows if r["scene"] == s]
            ok = [r for r in mine if r["bounded"]]
            bad = [r for r in mine if not r["bounded"]]
            ax.plot([r["factor"] for r in ok], [max(r["energy_deviation"], 1e-16) for r in ok], "o-",
                    color=f"C{k}", label=f"{s}: max deviation")
            ax.plot([r["factor"] for r in ok], [max(r["energy_drift"], 1e-16) for r in ok], "s--",
                    color=f"C{k}", alpha=0.6, ms=4, label=f"{s}: drift")
            ax.scatter([r["factor"] for r in bad], [1.0] * len(bad), marker="x", color=f"C{k}", s=60)
        ax.axvline(1.0, color="grey", ls=":")
        ax.set_yscale("log")
        ax.set_xlabel("dt / estimated critical dt")
        ax.set_ylabel(f"relative energy error over {args.steps} steps")
        ax.set_title("x at 1: the stability guard stopped the run")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "verdict": verdict}, fh, indent=1)
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
