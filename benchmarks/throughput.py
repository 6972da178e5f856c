"""Throughput of the engine on the issue's scenes. Run on demand: ``python benchmarks/throughput.py``.

Cases (each in its own process, so that peak memory and the thread count are clean):
  dilute-11200  200 fibres x 56 spheres (D = 18 um, 1.008 mm) in a 1.512 mm square periodic box, stacked
                loosely ~22 D tall above a bottom wall; full physics (4-mode bonds, Hertz-Mindlin with
                friction 0.3, restitution 0.5, wall, gravity 2e5 m/s^2, damping 3e-6 N s/m), dt 2e-9 s.
  dilute-56000  the same with 1000 fibres; the box side grows by sqrt(5) so the layer stays as dilute.
  dense-11200   the dilute-11200 network squeezed by a top wall towards SVF 0.25 (prepared once, cached
                in benchmarks/.cache/): the wall comes down at up to 2 m/s, braking while the largest
                contact overlap is above 0.12 R, and stops at SVF 0.25 or where the overlap passes
                0.2 R at its slowest (these short, stiff fibres reach that far below SVF 0.25); the
                network relaxes 50,000 steps under the held wall. Timed like the others.
  scale-N       N / 56 fibres of 56 spheres (scale-10080, scale-50400, scale-201600), box grown to keep
                the layer as dilute: how time and memory grow with size.
  thesis-330000 the thesis' network size, 3000 fibres x 110 spheres (1.98 mm), same areal density.
  result:PATH   the final state of a result file, under the spec that wrote it (its parameters): a real
                run's deposit or compressed mat, e.g. ``result:benchmarks/.cache/thesis_patch.h5`` (the
                thesis patch at 10 kPa after its second loading). Its walls hold still, its body forces
                are those of the run's last step (since 2026-12-15; before, the spec's body block, which
                leaves out the damping the protocol sets: the same cost per step); no "+" toggles.
  result-NXxNY:PATH  the same state tiled NX x NY times in x and y (``result-4x4:PATH``: the 2.5 mm
                thesis patch as the thesis' 1 cm^2 network, 330,880 spheres): the rate of a real mat's
                contacts at a size whose arrays no longer fit the cache. Every copy is the file's state,
                its fibres joined across the tile boundaries, its pair list built for the larger box;
                ``result-1x1:PATH`` is the untiled state built the same way, the baseline to compare it
                with. ``result-NXxNY-shuffled:PATH`` numbers the tiled fibres in a random order, as
                a generated network's are by default (placed at random over the whole box), so that a
                sphere's contacts are no longer near it in memory; ``result-NXxNY-spatial:PATH`` along
                the Z-order curve of ``network.numbering: spatial``. These cases run as many steps per window as the
                untiled state would (not fewer
                with size): a state's pair-list rebuilds come in bursts, and windows of other lengths
                would sample other parts of them.
A case name may carry feature toggles after "+" (OPTIONS), e.g. ``dilute-11200+nofriction``: the cost of
a feature is the difference to the plain case measured in the same invocation.
Prints a table, then one JSON line per case. Medians of ``--repeats`` timed windows; larger cases run
fewer steps per window (about the same work per window).
"""
import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

D = 18e-6
#: Overlap guard of the dense scene (x radius): SVF 0.25 of aspect-56 fibres is far above their contact
#: threshold, and the largest static overlaps there pass the default 0.1 (as in docs/validation.md's
#: 10 kPa loading, which needed 0.3).
DENSE_MAX_OVERLAP = 0.3
#: ... and where its preparation stops short of the target SVF: overlaps grow as P^(2/3) and P steeply
#: with SVF (n ~ 9 on these mats), so SVF 0.25 of these short stiff fibres lies beyond any sane overlap.
DENSE_STOP_OVERLAP = 0.2


#: Feature toggles, appended to a case name with "+" (e.g. dilute-11200+nofriction): what each costs.
OPTIONS = {
    "nofriction": "friction 0 (no tangential history)",
    "nowalls": "no bottom wall",
    "noperiodic": "box not periodic in x and y",
    "energies": "all energies evaluated every 100 steps (as at output steps)",
    "snapshots": "positions copied to float32 every 100 steps (as for snapshots)",
}


def layout(case):
    """(fibres, spheres per fibre, box side m) of a case: dilute-11200 and dilute-56000 as in the issue,
    scale-N with N / 56 fibres of 56 spheres, thesis-330000 with 3000 fibres of 110 spheres; the box
    side grows with the square root of the sphere count so the layer stays as dilute."""
    if case.startswith("thesis-"):
        n_fibres, per = 3000, 110
    elif case.startswith("scale-"):
        n_fibres, per = int(case.split("-")[1]) // 56, 56
    else:
        n_fibres, per = (1000 if case == "dilute-56000" else 200), 56
    return n_fibres, per, 1.512e-3 * math.sqrt(n_fibres * per / 11200)


def _result_case(case):
    """(path, tiles in x, tiles in y, numbering) of a ``result:PATH``, ``result-NXxNY:PATH``,
    ``result-NXxNY-shuffled:PATH`` or ``result-NXxNY-spatial:PATH`` case, else None. Plain ``result:``
    is (path, 0, 0, "copies"): the file's state as it is, pair list and contact history included."""
    if not case.startswith("result"):
        return None
    head, sep, path = case.partition(":")
    if not sep or not path:
        raise SystemExit(f"case {case!r}: give the result file as result:PATH or result-NXxNY:PATH")
    if head == "result":
        return path, 0, 0, "copies"
    tiling, dash, numbering = (head[len("result-"):] if head.startswith("result-") else "").partition("-")
    tiles = tiling.split("x")
    if len(tiles) != 2 or not all(t.isdigit() and int(t) >= 1 for t in tiles) or \
            (dash and numbering not in ("shuffled", "spatial")):
        raise SystemExit(f"case {case!r}: the tiling must read result-NXxNY:PATH, result-NXxNY-shuffled:PATH "
                         f"or result-NXxNY-spatial:PATH with whole NX, NY >= 1 (e.g. result-4x4:PATH)")
    return path, int(tiles[0]), int(tiles[1]), numbering or "copies"


def case_spheres(case):
    """Sphere count of a case (read from the file for result cases)."""
    result = _result_case(case)
    if result is not None:
        import h5py
        path, nx, ny, _ = result
        with h5py.File(path, "r") as f:
            return int(f["particles/fibres/radius"].shape[0]) * max(nx, 1) * max(ny, 1)
    return math.prod(layout(case.split("+")[0])[:2])


def _result_simulation(path):
    """The final state of a result as a simulation, under the spec in the file's parameters (material,
    body forces, numerics), as a ``network: {kind: result}`` run starts."""
    from engine.results import read_summary
    from engine.runner import make_simulation
    from engine.spec import Spec

    _, parameters, _ = read_summary(path)
    doc = json.loads(parameters["spec"])
    doc["network"] = {"kind": "result", "path": path}
    doc["protocol"] = [{"kind": "hold", "steps": 1}]
    _, sim = make_simulation(Spec.model_validate(doc))
    # The body forces of the run's last step (the stage's damping, which the protocol sets), not the
    # spec's bare body block: undamped, the compressed patch rings for longer after the load (a sphere
    # against the top wall at up to 8 m/s) and its pair list rebuilds every 80 steps meanwhile.
    import h5py
    with h5py.File(path, "r") as f:
        body = f["state/body"][()]
    sim.set_body(gravity=body[:3], damping=body[3], angular_damping=body[4])
    sim.options = ()
    return sim


def _tiled_simulation(path, nx, ny, numbering="copies"):
    """The final state of a result tiled ``nx`` x ``ny`` times over a box as many times larger in x and y.

    Each fibre is first made whole (each sphere placed at the minimum image of its bonded predecessor),
    so that a fibre crossing the patch's periodic boundary continues into the next copy, as it did into
    its own image. Positions, velocities, orientations, bond rest frames and rest lengths, the walls'
    and the contacts' tangential springs are the file's in every copy; the pair list is built anew for
    the larger box (``result-1x1`` builds the untiled state the same way).

    ``numbering`` "copies": copies follow one another in memory, so a sphere's contacts lie within its
    own copy's spheres (a patch's worth, 12 MB for the thesis patch). "shuffled": the tiled fibres in a
    random order (seed 0), as a generated network numbers them by default (``network.numbering:
    placement``: in the order they were placed, at random over the whole box). "spatial": along the
    Z-order curve of ``network.numbering: spatial`` (``engine.network.spatial_order``)."""
    import dataclasses

    import numpy as np

    import engine

    base = _result_simulation(path)
    scene0, ps0 = base.scene, base.particles
    n = ps0.position.shape[0]
    pairs = np.asarray(scene0.bond_pairs, dtype=np.int64)
    if np.any(pairs[:, 1] != pairs[:, 0] + 1) or np.any(np.diff(pairs[:, 0]) <= 0):
        raise SystemExit(f"{path}: bonds are not chains in sphere order; cannot make its fibres whole")
    length = base.box_length
    periodic = base.periodic.astype(bool)
    whole = ps0.position.copy()
    for i, j in pairs:
        d = ps0.position[j] - ps0.position[i]
        for k in range(3):
            if periodic[k]:
                d[k] -= length[k] * np.round(d[k] / length[k])
        whole[j] = whole[i] + d
    copies = [(ix, iy) for iy in range(ny) for ix in range(nx)]
    count = len(copies)
    n_fibres = int(scene0.fibre_id.max()) + 1
    fibre_id = np.concatenate([scene0.fibre_id + c * n_fibres for c in range(count)])
    # order[k]: the sphere of the tiling in copy order that becomes sphere k; fibres stay contiguous.
    tiled_position = np.concatenate([whole + np.array([ix * length[0], iy * length[1], 0.0])
                                     for ix, iy in copies])
    if numbering == "copies":
        order = np.arange(fibre_id.shape[0])
    else:
        if numbering == "shuffled":
            fibre_order = np.random.default_rng(0).permutation(count * n_fibres)
        else:
            from engine.network import spatial_order
            fibre_order = spatial_order([tiled_position[fibre_id == f] for f in range(count * n_fibres)],
                                        (nx * length[0], ny * length[1]))
        fibre_rank = np.empty_like(fibre_order)
        fibre_rank[fibre_order] = np.arange(fibre_order.shape[0])
        order = np.lexsort((np.arange(fibre_id.shape[0]), fibre_rank[fibre_id]))
    new_index = np.empty_like(order)
    new_index[order] = np.arange(order.shape[0])
    bond_pairs = new_index[np.concatenate([pairs + c * n for c in range(count)])]
    bond_order = np.argsort(bond_pairs[:, 0], kind="stable")

    def tiled(a, axis=0):
        return None if a is None else np.take(np.concatenate([np.asarray(a)] * count, axis=axis), order, axis=axis)

    def tiled_bonds(a):
        return np.concatenate([np.asarray(a)] * count)[bond_order]

    scene = dataclasses.replace(
        scene0,
        position=tiled_position[order],
        radius=tiled(scene0.radius), index_in_fibre=tiled(scene0.index_in_fibre),
        fibre_id=np.unique(fibre_id[order], return_inverse=True)[1] if numbering != "copies" else fibre_id,
        bond_pairs=bond_pairs[bond_order],
        box=engine.Box(length=(nx * length[0], ny * length[1], length[2]), periodic=tuple(scene0.box.periodic)),
        velocity=tiled(ps0.velocity), angular_velocity=tiled(ps0.angular_velocity),
        bond_rest_length=tiled_bonds(base.bonds.length0), initial_state=None,
        **{k: tiled(getattr(scene0, k)) for k in ("fixed_translation", "fixed_rotation", "prescribed_velocity",
                                                  "prescribed_angular_velocity", "applied_force",
                                                  "applied_torque")})
    sim = engine.Simulation(scene, dt=base.dt, skin=base.skin, max_overlap_ratio=float(base.guard_limits[0]))
    sim.particles.orientation[:] = tiled(ps0.orientation)
    sim.bonds.rest_qi[:] = tiled_bonds(base.bonds.rest_qi)
    sim.bonds.rest_qj[:] = tiled_bonds(base.bonds.rest_qj)
    if sim.wall_history is not None:
        sim.wall_history[:] = tiled(base.wall_history, axis=1)
    if sim.history is not None and base.history is not None:
        # Each listed pair of the copies is a pair of the file's spheres (indices modulo n); its spring
        # is the file's, negated where the copy's pair lists the two spheres the other way round (the
        # spring is j's contact point's travel relative to i's).
        row = {(int(i), int(j)): r for r, (i, j) in enumerate(zip(base.pairs.i, base.pairs.j))}
        for p, (a, b) in enumerate(zip(order[sim.pairs.i] % n, order[sim.pairs.j] % n)):
            r = row.get((int(a), int(b)))
            if r is not None:
                sim.history[p] = base.history[r]
            else:
                r = row.get((int(b), int(a)))
                if r is not None:
                    sim.history[p] = -base.history[r]
    sim.walls.origin[:] = base.walls.origin
    sim.body = base.body
    sim.guard_limits[:] = base.guard_limits
    sim.options = ()
    sim.tiling_order = order
    sim.tiling_base = base    # the file's state, for tiling_mismatch
    return sim


def tiling_mismatch(sim):
    """Largest difference between the loads on a sphere of any copy of a tiled state and on the same
    sphere of the file's state (``result:PATH``), over the largest load of that component. Where the tiling
    is right that is rounding only: positions moved by whole box lengths round differently in their last
    bit, and the stiff bonds (k_n about 5.6e4 N/m) turn that 1e-18 m into 1e-14 N against loads of
    1e-9 N (up to 2e-6 on the thesis patch's deposit). A fibre cut at a tile boundary or a rest frame out of
    place shows as order 1 or more (1e7 with the rest frames shuffled, tried)."""
    import numpy as np

    one = sim.tiling_base
    one._initial_loads()
    sim._initial_loads()
    n = one.particles.position.shape[0]
    loads = np.concatenate([sim.particles.force, sim.particles.torque], axis=1)
    in_copy_order = np.empty_like(loads)
    in_copy_order[sim.tiling_order] = loads
    mine = in_copy_order.reshape(-1, n, 6)
    ref = np.concatenate([one.particles.force, one.particles.torque], axis=1)
    scale = np.abs(ref).max(axis=0)
    return float((np.abs(mine - ref[None]).max(axis=(0, 1)) / np.where(scale > 0, scale, 1.0)).max())


def build(case, friction=0.3, top_wall=None):
    import engine

    result = _result_case(case)
    if result is not None:
        if "+" in case:
            raise SystemExit("result cases take no '+' toggles (the state is the file's, physics its spec's)")
        path, nx, ny, numbering = result
        return _result_simulation(path) if nx == 0 else _tiled_simulation(path, nx, ny, numbering)
    case, *options = case.split("+")
    for o in options:
        if o not in OPTIONS:
            raise SystemExit(f"unknown option {o!r}; known: {', '.join(OPTIONS)}")
    if case == "dense-11200" and {"nowalls", "noperiodic"} & set(options):
        raise SystemExit("dense-11200 is a state squeezed between two walls in a periodic box: "
                         "+nowalls and +noperiodic do not apply to it")
    n_fibres, per, box = layout(case)
    fibres = _dilute_fibres(n_fibres, box, per)
    walls = [] if "nowalls" in options else [engine.Wall()]
    if case == "dense-11200":
        walls.append(engine.Wall(origin=(0.0, 0.0, top_wall or 24 * D), normal=(0.0, 0.0, -1.0)))
    periodic = "noperiodic" not in options
    scene = engine.Scene.from_fibres(
        fibres, material=engine.FibreMaterial(restitution=0.5, friction=0.0 if "nofriction" in options else friction),
        box=engine.Box(length=(box, box, 1.0), periodic=(periodic, periodic, False)),
        walls=walls, gravity=(0.0, 0.0, -2e5), damping=3e-6)
    sim = engine.Simulation(scene, dt=2e-9)
    if case == "dense-11200" and top_wall is None:
        sim = densified(box, options)
    sim.options = options
    return sim


def densified(box, options=(), target_svf=0.25, relax_steps=50_000):
    """The dilute-11200 layer squeezed by its top wall to ``target_svf`` (see the module docstring).

    A benchmark scene needs many contacts at the right density, not a quasi-static loading path, so
    the wall simply comes down (up to 2 m/s, halving its speed whenever the largest contact overlap
    passes 0.4 x DENSE_MAX_OVERLAP) and the network then relaxes under the held wall. The state is
    cached in benchmarks/.cache/."""
    import numpy as np

    from engine.contact_hertz_mindlin import max_overlap_ratio

    cache = os.path.join(HERE, ".cache", "dense-11200.npz")
    if not os.path.exists(cache):
        started = time.perf_counter()
        sim = build("dense-11200", top_wall=24 * D)
        fibre_volume = sim.particles.position.shape[0] * math.pi / 4 * D**3   # segment = one diameter
        target_gap = fibre_volume / (box * box * target_svf)
        sim.guard_limits[0] = DENSE_MAX_OVERLAP
        top = sim.walls.origin[1]
        speed = 2.0
        reported = 0
        worst = 0.0
        while top[2] > target_gap and not (speed <= 0.05 and worst > DENSE_STOP_OVERLAP):
            steps = max(1, min(1000, int((top[2] - target_gap) / (speed * sim.dt))))
            sim.walls.velocity[1, 2] = -speed
            sim.run(steps)
            # Brake where stacks of crossings jam, speed up again where the network gives way.
            worst = float(max_overlap_ratio(sim.particles.position, sim.particles.radius, sim.pairs,
                                            sim.box_length)[0])
            if worst > 0.4 * DENSE_MAX_OVERLAP:
                speed = max(speed / 2.0, 0.05)
            elif worst < 0.2 * DENSE_MAX_OVERLAP:
                speed = min(speed * 1.25, 2.0)
            if sim.step - reported >= 50_000:
                reported = sim.step
                print(f"  preparing dense-11200: step {sim.step}, SVF {fibre_volume / (box * box * top[2]):.3f}, "
                      f"wall {speed:.3g} m/s, largest overlap {worst:.3f} R ({time.perf_counter() - started:.0f} s)",
                      file=sys.stderr, flush=True)
        sim.walls.velocity[1, 2] = 0.0
        sim.run(relax_steps)
        gap = top[2] - sim.walls.origin[0, 2]
        print(f"  dense-11200 prepared: SVF {fibre_volume / (box * box * gap):.4f}, {sim.contacts()} contacts, "
              f"{sim.step} steps, {time.perf_counter() - started:.0f} s", file=sys.stderr)
        os.makedirs(os.path.dirname(cache), exist_ok=True)
        tmp = cache + ".tmp.npz"
        np.savez(tmp, **{k.replace("/", "__"): v for k, v in sim.state().items()})
        os.replace(tmp, cache)
    data = np.load(cache)
    state = {k.replace("__", "/"): data[k] for k in data.files}
    # The feature toggles apply to the timed scene (the prepared state is the same for all).
    sim = build("+".join(["dense-11200", *options]), top_wall=float(state["walls/origin"][1, 2]))
    sim.load_state(state)
    sim.guard_limits[0] = DENSE_MAX_OVERLAP
    return sim


def _dilute_fibres(n_fibres, box, per=56):
    import numpy as np

    from engine.network import random_fibres
    rng = np.random.default_rng(2024)
    return random_fibres(n_fibres, per, box, D, 22 * D, D, rng)


def _advance(sim, steps):
    """``steps`` steps, with the output work the case's options ask for every 100 steps."""
    if not ({"energies", "snapshots"} & set(sim.options)):
        sim.run(steps, chunk=steps)
        return
    done = 0
    while done < steps:
        k = min(100, steps - done)
        sim.run(k, chunk=k)
        done += k
        if "energies" in sim.options:
            sim.energies()
        if "snapshots" in sim.options:
            sim.particles.position.astype("float32")


def measure(case, threads, steps, repeats, warmup_steps=200):
    """Runs in a child process with NUMBA_NUM_THREADS set."""
    import numpy as np

    from engine import integrator as itg

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    sim = build(case)
    result = _result_case(case)
    mismatch = tiling_mismatch(sim) if result is not None and result[1] else None
    sim.run(warmup_steps)  # compile and settle
    n = sim.particles.position.shape[0]
    windows = []
    rebuild_seconds = []
    for _ in range(repeats):
        t_rebuild0 = sim.rebuild_seconds
        t0 = time.perf_counter()
        _advance(sim, steps)
        windows.append(time.perf_counter() - t0)
        rebuild_seconds.append(sim.rebuild_seconds - t_rebuild0)
    seconds = float(np.median(windows))
    per_step = seconds / steps
    # Shares: each kernel timed alone on the final state, scaled to the measured step.
    ps = sim.particles

    def timed(fn, calls=50):
        fn()
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        return (time.perf_counter() - t) / calls

    t_bonds = timed(lambda: itg.compute_bond_forces(ps.position, ps.velocity, ps.orientation,
                                                    ps.angular_velocity, sim.bonds, sim.bond_damping,
                                                    sim.box_length))
    t_pairs = timed(lambda: itg.compute_pair_forces(ps.position, ps.velocity, ps.angular_velocity, ps.radius,
                                                    ps.mass, itg.sphere_constants(ps), sim.pairs, sim.law,
                                                    None if sim.history is None else sim.history.copy(),
                                                    sim.box_length, 0.0))
    t_neigh = float(np.median(rebuild_seconds)) / steps
    rest = max(per_step - t_bonds - t_pairs - t_neigh, 0.0)
    total = t_bonds + t_pairs + t_neigh + rest
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {
        "scene": case, "spheres": n, "threads": threads, "steps": steps, "seconds": seconds,
        "sphere_steps_per_s": n * steps / seconds, "peak_rss_bytes": peak,
        "bytes_per_sphere": (peak - rss_before) / n,
        "state_bytes_per_sphere": sim.memory_bytes() / n,
        "share_neighbour_search": t_neigh / total, "share_contacts": t_pairs / total,
        "share_bonds": t_bonds / total, "share_integration": rest / total,
        "contacts": sim.contacts(), "pairs_listed": int(sim.pairs.i.shape[0]), "rebuilds": sim.rebuilds,
        "windows_s": windows, "warmup_steps": warmup_steps, "tiling_load_mismatch": mismatch,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", default="dilute-11200,dilute-56000")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup-steps", type=int, default=200,
                        help="steps run before the timed windows (compile and settle). A compressed mat's "
                             "result state wants 2000: its pair list rebuilds in a burst over the first "
                             "~1,500 steps after the load (on the thesis patch at 10 kPa a sphere against "
                             "the top wall rings at up to 8 m/s until the damping calms it)")
    parser.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.child[0], int(args.child[1]), args.steps, args.repeats, args.warmup_steps)))
        return
    results = []
    for case in args.cases.split(","):
        # About the same work per window whatever the size.
        spheres = case_spheres(case)
        if (_result_case(case) or (None, 0))[1]:
            spheres //= math.prod(_result_case(case)[1:3])
        steps = max(int(args.steps * 11200 / spheres), 50) if spheres > 11200 else args.steps
        for threads in (int(t) for t in args.threads.split(",")):
            env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
            out = subprocess.run([sys.executable, __file__, "--child", case, str(threads), "--steps", str(steps),
                                  "--repeats", str(args.repeats), "--warmup-steps", str(args.warmup_steps)],
                                 env=env, capture_output=True, text=True)
            if out.returncode != 0:
                sys.stderr.write(out.stderr)
                raise SystemExit(f"case {case} on {threads} threads failed")
            results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    header = (f"{'scene':<26}{'spheres':>9}{'thr':>5}{'steps':>7}{'seconds':>9}{'Msph-st/s':>11}"
              f"{'B/sphere':>10}{'neigh':>7}{'cont':>7}{'bonds':>7}{'integ':>7}{'contacts':>9}")
    print(header)
    print("-" * len(header))
    for r in results:
        print(f"{r['scene']:<26}{r['spheres']:>9}{r['threads']:>5}{r['steps']:>7}{r['seconds']:>9.3f}"
              f"{r['sphere_steps_per_s'] / 1e6:>11.2f}{r['bytes_per_sphere']:>10.0f}"
              f"{r['share_neighbour_search']:>7.1%}{r['share_contacts']:>7.1%}{r['share_bonds']:>7.1%}"
              f"{r['share_integration']:>7.1%}{r['contacts']:>9}")
    by = {(r["scene"], r["threads"]): r for r in results}
    for case in {r["scene"] for r in results}:
        if (case, 1) in by and (case, 2) in by:
            print(f"{case}: 2 threads / 1 thread = "
                  f"{by[(case, 2)]['sphere_steps_per_s'] / by[(case, 1)]['sphere_steps_per_s']:.2f}x")
    for r in results:
        if r["tiling_load_mismatch"] is not None:
            print(f"{r['scene']} ({r['threads']} threads): every copy's loads are the file state's to "
                  f"{r['tiling_load_mismatch']:.1e} of the largest load")
    for r in results:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
