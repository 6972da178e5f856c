"""Simulation: turns a Scene into kernel arrays and advances it.

Order of one step (written once, here; the kernels are in ``engine.integrator``)::

    half kick -> drift (spheres, walls) -> pair list rebuilt if needed -> contact loads -> bond loads
    -> gather loads per sphere (+ walls, body forces, applied loads) -> half kick
    every ``guard_every`` steps: stability guards

A feature a scene does not use costs nothing: its arrays are passed to the kernels as ``None`` and numba
compiles that specialisation without the feature's code (no friction: no tangential history; no walls:
no wall loop; no contact partners: no pair kernel).
"""
import math
import time

import numba
import numpy as np

from . import integrator as itg
from ._jit import BLOCK
from .bonds import bond_damping, bond_energies, make_bonds, section_stiffness
from .contact_hertz_mindlin import contact_energy, contact_law
from .errors import StabilityError, TimeStepError
from .neighbors import build_pairs, carry_history, refresh_bond_images, wrap_positions
from .timestep import (bond_critical_time_steps, critical_time_step, damping_factor, hertz_time_step,
                       rayleigh_time_step)
from .walls import make_walls, wall_contact_energy, wall_totals

#: Relative difference of an automatic dt from a checkpoint's below which the two are one step rounded
#: on two machines (``Simulation.load_state``): LAPACK's and libm's last bits differ by a few ulp
#: (2.2e-16 each), while any change of material, geometry or safety factor moves dt by far more.
DT_ROUNDING = 1e-12

_GUARD_CAUSES = {
    itg.GUARD_NONFINITE: "a position or velocity is NaN or infinite (time step too large, or a force law "
                         "evaluated outside its range)",
    itg.GUARD_OVERLAP: "contact overlap {value:.3g} x radius exceeds the limit {limit:.3g} (time step too "
                       "large for the impact speed, or contacts far too soft)",
    itg.GUARD_SPEED: "sphere moves {value:.3g} x its radius per step, above {limit:.3g}: kinetic energy is "
                     "blowing up (time step above the stable limit, or an unbounded load)",
    itg.GUARD_WALL_OVERLAP: "wall overlap {value:.3g} x radius exceeds the limit {limit:.3g} (time step "
                            "too large for the impact speed, or contacts far too soft)",
    itg.GUARD_BOND: "bond stretch {value:.3g} x rest length exceeds {limit:.3g} (bond blow-up: time step "
                    "too large or loads far beyond the elastic range)",
}


def step_compiled_before_here():
    """Whether numba's on-disk cache holds the step kernel (``integrator.run_chunk``) compiled on this
    machine for any scene: where it does not, this is the machine's first run, whose kernels compile
    as they are first used, the set-up's included (the demo's network placement and set-up took 45 s
    of an empty cache's 125 s before its first step, on 2 cores, 2026-12-21), so a run can say so
    before it builds anything. A cheap look: the kernel's cache index, without loading any code."""
    cache = getattr(itg.run_chunk, "_cache", None)
    if cache is None or not hasattr(cache, "_cache_file"):
        return True                         # no on-disk cache (NUMBA_DISABLE_JIT, or not cache=True)
    magic = itg.run_chunk.targetctx.codegen().magic_tuple()
    return any(key[1] == magic for key in cache._cache_file._load_index())


class Simulation:
    """Advance a ``Scene``. ``dt=None`` takes ``safety_factor`` x the critical step; a given dt above the
    critical step is refused. ``skin`` (m) defaults to half the largest radius."""

    def __init__(self, scene, dt=None, safety_factor=0.5, skin=None, guard_every=100,
                 max_overlap_ratio=0.1, max_step_fraction=0.1, max_bond_stretch=0.5):
        self.scene = scene
        n = scene.n_spheres
        mat = scene.material
        box_length = np.array(scene.box.length, dtype=np.float64)
        periodic = np.array(scene.box.periodic, dtype=np.uint8)
        self.box_length = box_length
        self.periodic = periodic
        radius = np.ascontiguousarray(scene.radius, dtype=np.float64)
        mass = scene.mass()
        inertia = 0.4 * mass * radius**2
        self.skin = float(0.5 * radius.max()) if (skin is None and n) else float(skin or 0.0)
        if n:
            cut = 2.0 * radius.max() + self.skin
            for k in range(3):
                if periodic[k] and box_length[k] <= 2.0 * cut:
                    raise ValueError(f"box.length[{k}] = {box_length[k]:.4g} m must exceed twice the "
                                     f"contact cutoff 2 x (2 R_max + skin) = {2 * cut:.4g} m")
        position = np.array(scene.position, dtype=np.float64).reshape(n, 3)
        wrap_positions(position, box_length, periodic)
        orientation = np.zeros((n, 4))
        orientation[:, 0] = 1.0
        velocity = np.zeros((n, 3)) if scene.velocity is None else np.array(scene.velocity, dtype=np.float64)
        angular_velocity = (np.zeros((n, 3)) if scene.angular_velocity is None
                            else np.array(scene.angular_velocity, dtype=np.float64))
        self.particles = itg.Particles(
            position, velocity, orientation, angular_velocity, np.zeros((n, 3)), np.zeros((n, 3)),
            radius, mass, inertia, 1.0 / mass, 1.0 / inertia, position.copy(),
            np.zeros((n + BLOCK - 1) // BLOCK))

        # Bonds.
        self.bonds = None
        self.bond_damping = None
        if len(scene.bond_pairs):
            pairs = np.asarray(scene.bond_pairs, dtype=np.int64)
            r_bond = np.minimum(radius[pairs[:, 0]], radius[pairs[:, 1]])
            self.bonds = make_bonds(pairs, position, orientation, np.zeros((len(pairs), 4)), box_length,
                                    periodic)
            if scene.bond_rest_length is not None:
                # The positions are a deformed state (an earlier result): k = E A / l_0 and the critical
                # step need the rest lengths, not the stretched ones.
                rest = np.asarray(scene.bond_rest_length, dtype=np.float64).reshape(-1)
                if rest.shape[0] != len(pairs) or not np.all(rest > 0.0):
                    raise ValueError(f"scene.bond_rest_length: {rest.shape[0]} values for {len(pairs)} "
                                     f"bonds, each must be a positive length (m)")
                self.bonds.length0[:] = rest
            # Stiffness from the rest length (make_bonds measures it by minimum image, or the scene's).
            # Once per distinct (radius, rest length): a generated network has a handful, not one per bond.
            sections, which = np.unique(np.column_stack([r_bond, self.bonds.length0]), axis=0,
                                        return_inverse=True)
            per_section = np.array([section_stiffness(r, l, mat.bond_modulus, mat.poisson_ratio)
                                    for r, l in sections]).reshape(-1, 4)
            self.bonds.stiffness[:] = per_section[which.reshape(-1)]
            if mat.bond_damping_ratio > 0.0:
                self.bond_damping = bond_damping(self.bonds, mass, inertia, mat.bond_damping_ratio)

        # Contacts.
        self.law = contact_law(mat.contact_modulus, mat.poisson_ratio, mat.contact_modulus,
                               mat.poisson_ratio, mat.friction, mat.restitution)
        self.friction = mat.friction > 0.0
        self.pairs = build_pairs(position, radius, self.skin, self.bonds, box_length, periodic) if n else None
        self.history = np.zeros((self.pairs.i.shape[0], 3)) if (self.friction and n) else None

        # Walls.
        self.walls = None
        self.wall_history = None
        if scene.walls:
            laws = [contact_law(mat.contact_modulus, mat.poisson_ratio, w.modulus, w.poisson_ratio,
                                w.friction, w.restitution) for w in scene.walls]
            self.walls = make_walls([w.origin for w in scene.walls], [w.normal for w in scene.walls],
                                    [w.velocity for w in scene.walls], laws, n)
            if any(w.friction > 0.0 for w in scene.walls):
                self.wall_history = np.zeros((len(scene.walls), n, 3))

        # Constraints and body forces.
        self.constraints = None
        if scene.fixed_translation is not None or scene.applied_force is not None:
            scene._ensure_constraints()
            self.constraints = itg.Constraints(
                np.asarray(scene.fixed_translation, dtype=np.uint8),
                np.asarray(scene.fixed_rotation, dtype=np.uint8),
                np.asarray(scene.prescribed_velocity, dtype=np.float64).reshape(n, 3),
                np.asarray(scene.prescribed_angular_velocity, dtype=np.float64).reshape(n, 3),
                np.asarray(scene.applied_force, dtype=np.float64).reshape(n, 3),
                np.asarray(scene.applied_torque, dtype=np.float64).reshape(n, 3),
            )
        g = scene.gravity
        self.body = itg.Body(float(g[0]), float(g[1]), float(g[2]), float(scene.damping),
                             float(scene.angular_damping))

        # Time step.
        self.critical_dt, self.critical_dt_limit = self._critical_time_step(max_overlap_ratio, max_step_fraction)
        #: dt computed here (True) or given by the caller: only a computed one may take a checkpoint's
        #: rounding of itself on resume (``load_state``).
        self.dt_is_automatic = dt is None
        if dt is None:
            self.dt = safety_factor * self.critical_dt
        else:
            if not dt > 0.0:
                raise TimeStepError(f"dt must be positive, got {dt}")
            if dt > self.critical_dt:
                raise TimeStepError(
                    f"dt = {dt:.4g} s is above the stable limit {self.critical_dt:.4g} s "
                    f"(set by {self.critical_dt_limit}); use dt <= {self.critical_dt:.4g} s or dt = auto")
            self.dt = float(dt)
        self.guard_every = int(guard_every)
        self.guard_limits = np.array([max_overlap_ratio, max_step_fraction, max_bond_stretch])
        self.step = 0
        self.start_step = 0         # the step this state started from (a loaded state's own)
        self.time = 0.0
        self.rebuilds = 0
        self.rebuild_seconds = 0.0
        self._loads_known = False

    # -- time step ---------------------------------------------------------------------------------
    def _critical_time_step(self, max_overlap_ratio, max_step_fraction=0.1):
        ps = self.particles
        mat = self.scene.material
        candidates = {}
        if ps.radius.shape[0] == 0:
            return math.inf, "nothing (empty scene)"
        if self.bonds is not None:
            # One estimate per distinct bond (sphere pair and stiffness); fibres share a few.
            # Rows (m, I, l_0, k x 4, c x 4) made unique exactly first, then keyed with l_0 rounded to 1e-15 m.
            i, j = self.bonds.i, self.bonds.j
            dashpots = (np.zeros((i.shape[0], 4)) if self.bond_damping is None else self.bond_damping)
            rows = np.unique(np.column_stack([np.minimum(ps.mass[i], ps.mass[j]),
                                              np.minimum(ps.inertia[i], ps.inertia[j]),
                                              self.bonds.length0, self.bonds.stiffness, dashpots]), axis=0)
            keys = {}
            for row in rows:
                keys[(row[0], row[1], round(row[2], 15), tuple(row[3:7]), tuple(row[7:11]))] = True
            # All distinct bonds in one batched call (the same numbers as one call per bond).
            m, inertia, length, stiffness, dashpots = (np.array(column) for column in zip(*keys))
            candidates["bonds (chain modes)"] = float(bond_critical_time_steps(
                m, inertia, length, stiffness, dashpots, self.body.damping, self.body.angular_damping).min())
        r_min = float(ps.radius.min())
        # Damping ratio of a Hertz contact with the calibrated dashpot, as of a linear spring with the
        # same restitution: -ln e / sqrt(pi^2 + ln^2 e).
        log_e = math.log(max(mat.restitution, 1e-12))
        contact_factor = damping_factor(-log_e / math.sqrt(math.pi**2 + log_e**2))
        g_mod = mat.contact_modulus / (2.0 * (1.0 + mat.poisson_ratio))
        candidates["contact Rayleigh step"] = contact_factor * rayleigh_time_step(
            r_min, mat.density, g_mod, mat.poisson_ratio)
        candidates["Hertz contact stiffness at the overlap limit"] = contact_factor * hertz_time_step(
            r_min, float(ps.mass.min()), self.law.e_eff, max_overlap_ratio)
        # Resolution, not stability: a sphere launched fast must not cross more than the guard's
        # fraction of its radius per step, or a collision is over in a few steps (found by the
        # property test: a soft contact's Rayleigh step is 0.14 R per step at 10 m/s).
        speed = float(np.sqrt((ps.velocity**2).sum(axis=1)).max())
        if speed > 0.0:
            candidates["initial speed (the guard's step fraction of a radius per step)"] = (
                max_step_fraction * r_min / speed)
        if self.walls is not None:
            # Sphere on a wall: R* = R and m* = m, twice the pair values.
            e_w = float(self.walls.e_eff.max())
            candidates["Hertz wall contact at the overlap limit"] = contact_factor * hertz_time_step(
                2.0 * r_min, 2.0 * float(ps.mass.min()), e_w, 0.5 * max_overlap_ratio)
        return critical_time_step(candidates)

    # -- running -----------------------------------------------------------------------------------
    def _rebuild(self):
        started = time.perf_counter()
        ps = self.particles
        wrap_positions(ps.position, self.box_length, self.periodic)
        if self.bonds is not None:
            refresh_bond_images(ps.position, self.bonds, self.box_length, self.periodic)
        new = build_pairs(ps.position, ps.radius, self.skin, self.bonds, self.box_length, self.periodic)
        if self.history is not None:
            self.history = carry_history(self.pairs, self.history, new)
        self.pairs = new
        ps.position_at_build[:] = ps.position
        ps.block_displacement2[:] = 0.0
        self.rebuilds += 1
        self.rebuild_seconds += time.perf_counter() - started

    def _initial_load_calls(self, constraints):
        """The kernels that give the loads at the current state without advancing (a zero-length kick),
        each with its arguments."""
        ps = self.particles
        same = itg.sphere_constants(ps)
        calls = []
        if self.pairs is not None:
            calls.append((itg.compute_pair_forces, (ps.position, ps.velocity, ps.angular_velocity, ps.radius,
                                                    ps.mass, same, self.pairs, self.law, self.history,
                                                    self.box_length, 0.0)))
        if self.bonds is not None:
            calls.append((itg.compute_bond_forces, (ps.position, ps.velocity, ps.orientation, ps.angular_velocity,
                                                    self.bonds, self.bond_damping, self.box_length)))
        calls.append((itg.gather_kick, (ps, same, self.bonds, self.pairs, self.walls, self.wall_history,
                                        constraints, self.body, 0.0, 0.0)))
        return calls

    def _initial_loads(self):
        """Loads at the current state without advancing: a zero-length kick."""
        for kernel, args in self._initial_load_calls(self.constraints):
            kernel(*args)
        self._loads_known = True

    def _chunk_args(self, same, nsteps, mid_step, constraints):
        return (self.particles, same, self.bonds, self.bond_damping, self.pairs, self.law, self.history,
                self.walls, self.wall_history, constraints, self.body, self.box_length, 0.5 * self.skin,
                self.dt, nsteps, mid_step, self.guard_every, self.guard_limits)

    def compile_step(self, constraints=None):
        """Compile the step's kernels for this simulation's arrays (with ``constraints`` in place of its
        own, where given: the deposit's fall adds carrier forces to a network that has none), or load
        them from numba's cache, without calling them (``Dispatcher.compile`` with the arguments' numba
        types, the signature a call would dispatch on). A run's set-up calls it, so that a machine's
        first run compiles them before its first progress report instead of in its first chunks,
        whose pace the first ETA read: the cantilever example's first ETA said 1,205 s for a run that
        ended at 71 s."""
        for kernel, signature in self._step_signatures(constraints):
            kernel.compile(signature)

    def step_compiled(self, constraints=None):
        """Whether every kernel ``compile_step`` would compile is compiled in this process or in numba's
        on-disk cache for this machine, so that ``compile_step`` only loads: a run's set-up says
        when a first run on a machine is about to compile for minutes. (A cached kernel is loaded
        here and again by ``compile_step``; on a warm cache the check costs that second load.)"""
        for kernel, signature in self._step_signatures(constraints):
            if signature in kernel.overloads:
                continue
            if kernel._cache.load_overload(signature, kernel.targetctx) is None:
                return False
        return True

    def _step_signatures(self, constraints):
        """(kernel, numba signature) of the step's kernels for these arrays (see ``compile_step``)."""
        if self.particles.position.shape[0] == 0:
            return []
        constraints = self.constraints if constraints is None else constraints
        calls = self._initial_load_calls(constraints)
        same = itg.sphere_constants(self.particles)
        calls.append((itg.run_chunk, self._chunk_args(same, 0, False, constraints)))
        return [(kernel, tuple(numba.typeof(a) for a in args)) for kernel, args in calls]

    def run(self, steps, chunk=1000, callback=None):
        """Advance ``steps`` steps in chunks; ``callback(sim)`` after each chunk may return True to stop.
        Returns the number of steps done. Raises StabilityError when a guard trips."""
        if self.particles.position.shape[0] == 0:
            self.step += steps
            self.time += steps * self.dt
            return steps
        if not self._loads_known:
            self._initial_loads()
        # Read each call: a state loaded since (load_state) may bring other arrays.
        same = itg.sphere_constants(self.particles)
        done = 0
        while done < steps:
            todo = min(chunk, steps - done)
            mid = False
            progressed = 0
            while True:
                outcome, k, code, sphere, value = itg.run_chunk(
                    *self._chunk_args(same, todo - progressed, mid, self.constraints))
                progressed += k
                if outcome == itg.REBUILD:
                    self._rebuild()
                    mid = True
                    continue
                break
            self.step += progressed
            self.time += progressed * self.dt
            done += progressed
            if outcome == itg.GUARD:
                # A guard stops mid-chunk, where ps.force still holds the last chunk's loads.
                self._loads_known = False
                limit = {itg.GUARD_OVERLAP: self.guard_limits[0], itg.GUARD_WALL_OVERLAP: self.guard_limits[0],
                         itg.GUARD_SPEED: self.guard_limits[1],
                         itg.GUARD_BOND: self.guard_limits[2]}.get(code, 0.0)
                cause = _GUARD_CAUSES[code].format(value=value, limit=limit)
                if self.step - self.start_step <= self.guard_every:
                    # At the first check the start is as likely a cause as the step: explicit spheres
                    # placed overlapping (the spec cannot check every pair) meet their contacts' whole
                    # stiffness at once.
                    cause += (f"; it tripped within the first {self.guard_every} steps from this state: check "
                              f"the starting positions too (spheres overlapping each other or a wall)")
                raise StabilityError(self.step, int(sphere), cause, float(value))
            if callback is not None and callback(self):
                break
        return done

    # -- observables (output steps only) -----------------------------------------------------------
    def kinetic_energy(self):
        ps = self.particles
        trans = 0.5 * float(np.sum(ps.mass * np.sum(ps.velocity**2, axis=1)))
        rot = 0.5 * float(np.sum(ps.inertia * np.sum(ps.angular_velocity**2, axis=1)))
        return trans, rot

    def energies(self):
        """Energies (J): kinetic translational/rotational, bond modes, contact and wall contact."""
        ps = self.particles
        trans, rot = self.kinetic_energy()
        out = {"kinetic_translational": trans, "kinetic_rotational": rot}
        if self.bonds is not None:
            e = bond_energies(ps.position, ps.orientation, self.bonds, self.box_length)
        else:
            e = np.zeros(4)
        out.update(bond_normal=e[0], bond_shear=e[1], bond_twist=e[2], bond_bending=e[3])
        out["contact"] = 0.0
        if self.pairs is not None:
            out["contact"], _ = contact_energy(ps.position, ps.radius, self.pairs, self.law, self.history,
                                               self.box_length)
        out["wall_contact"] = 0.0
        if self.walls is not None:
            out["wall_contact"], _ = wall_contact_energy(ps.position, ps.radius, self.walls,
                                                         self.wall_history)
        return {k: float(v) for k, v in out.items()}

    def contacts(self):
        """Number of touching sphere pairs (not bonded)."""
        if self.pairs is None:
            return 0
        ps = self.particles
        return int(contact_energy(ps.position, ps.radius, self.pairs, self.law, self.history,
                                  self.box_length)[1])

    def wall_forces(self):
        """[nw, 3] total force of the spheres on each wall (N)."""
        if self.walls is None:
            return np.zeros((0, 3))
        return wall_totals(self.walls)

    def wall_pressures(self):
        """Normal pressure on each wall (Pa): force along the wall's outward normal over the box area."""
        f = self.wall_forces()
        if f.shape[0] == 0:
            return np.zeros(0)
        area = self.box_length[0] * self.box_length[1]
        return -np.einsum("wk,wk->w", f, self.walls.normal) / area

    def memory_bytes(self):
        """Bytes held in the engine's arrays (state, bonds, pair list, walls, histories, constraints)."""
        total = 0
        for part in (self.particles, self.bonds, self.pairs, self.walls, self.constraints):
            if part is not None:
                total += sum(a.nbytes for a in part if isinstance(a, np.ndarray))
        for a in (self.history, self.wall_history, self.bond_damping):
            if a is not None:
                total += a.nbytes
        return total

    def total_force(self):
        """Sum of all loads on the spheres (N), for momentum checks."""
        return self.particles.force.sum(axis=0)

    # -- body forces and state ---------------------------------------------------------------------
    def set_body(self, gravity=None, damping=None, angular_damping=None):
        """Change body forces between chunks (floats only: the kernels are not recompiled)."""
        b = self.body
        g = (b.gx, b.gy, b.gz) if gravity is None else tuple(float(x) for x in gravity)
        self.body = itg.Body(g[0], g[1], g[2], b.damping if damping is None else float(damping),
                             b.angular_damping if angular_damping is None else float(angular_damping))

    def state(self):
        """Every array that the next step reads, by name: a checkpoint from which ``load_state`` resumes
        bitwise (positions, velocities, orientations, bond rest frames, pair list with tangential
        history, walls with their history, counters)."""
        out = {f"particles/{k}": v for k, v in self.particles._asdict().items()}
        for name, part in (("bonds", self.bonds), ("pairs", self.pairs), ("walls", self.walls)):
            if part is not None:
                out.update({f"{name}/{k}": v for k, v in part._asdict().items()})
        if self.pairs is not None:
            # j's torques in pair order too, as states before 2026-12-15 had them: a checkpoint or
            # result file of this build still loads in an engine of before (a worker not yet updated).
            out["pairs/torque_j"] = self.pairs.rev_load[self.pairs.rev_slot, 3:]
        for name in ("history", "wall_history", "bond_damping"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        out["body"] = np.array(self.body, dtype=np.float64)
        out["counters"] = np.array([self.step, self.rebuilds, int(self._loads_known)], dtype=np.int64)
        out["clock"] = np.array([self.time, self.dt])
        return out

    def load_state(self, state, same_dt=True):
        """Restore a ``state()`` of a simulation of the same scene (same spheres and bonds). With
        ``same_dt`` (a checkpoint) the time step must match; without (a new run that starts from an
        earlier result) the state is taken as the initial condition under this simulation's dt.

        A checkpoint may come from another machine (a job requeued to another worker host). The
        automatic dt goes through LAPACK and libm (``engine.timestep``), whose last bit may depend on the
        CPU's kernels, so an automatic dt within ``DT_ROUNDING`` (relative) of the checkpoint's is that
        same step rounded elsewhere: the run goes on with the checkpoint's, as it would have where it
        started. Any larger difference, or a dt the spec fixed, is a different run and is refused."""
        n = self.particles.position.shape[0]
        if state["particles/position"].shape[0] != n:
            raise ValueError(f"state has {state['particles/position'].shape[0]} spheres, the scene {n}")
        theirs = float(state["clock"][1])
        if same_dt and theirs != self.dt:
            if not (self.dt_is_automatic and abs(theirs - self.dt) <= DT_ROUNDING * self.dt):
                raise ValueError(f"state was computed with dt = {theirs!r} s, this simulation has "
                                 f"{self.dt!r} s" + ("" if self.dt_is_automatic else " (fixed by the caller)"))
            self.dt = theirs

        def rebuild(cls, name):
            return cls(*[np.array(state[f"{name}/{k}"]) for k in cls._fields])

        from .bonds import Bonds
        from .neighbors import pairs_from_state
        from .walls import Walls
        material = self.particles
        self.particles = rebuild(itg.Particles, "particles")
        if not same_dt:
            # Motion from the state; what the material sets (density, mass scaling) from this scene.
            for k in ("radius", "mass", "inertia", "inv_mass", "inv_inertia"):
                getattr(self.particles, k)[:] = getattr(material, k)
        if self.bonds is not None:
            stiffness = self.bonds.stiffness
            self.bonds = rebuild(Bonds, "bonds")
            if not same_dt:
                self.bonds.stiffness[:] = stiffness   # rest frames from the state, material from the scene
        if "pairs/i" in state:
            self.pairs = pairs_from_state(state)
        if self.walls is not None:
            laws = self.walls
            self.walls = rebuild(Walls, "walls")
            if not same_dt:
                for k in ("e_eff", "g_eff", "friction", "damping_coefficient"):
                    getattr(self.walls, k)[:] = getattr(laws, k)
        for name in ("history", "wall_history"):
            if getattr(self, name) is not None:
                setattr(self, name, np.array(state[name]))
        self.step, self.rebuilds, loads = (int(x) for x in state["counters"])
        self.start_step = self.step
        self._loads_known = bool(loads) and same_dt
        if same_dt:
            self.body = itg.Body(*[float(x) for x in state["body"]])
        self.time = float(state["clock"][0])
