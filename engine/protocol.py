"""Test protocols: the stages of a run (deposit, relax, compress, unload, hold, run) on a Simulation.

A stage handler moves walls and changes body forces between chunks; the kernels never see a protocol.
After every wall increment the network relaxes until it is quasi-static (thesis, section on numerics):

* kinetic energy / elastic energy < ``ke_ratio`` (0.1, Abd El-Rahman & Tucker as cited by the thesis;
  elastic energy = bonds + contacts + wall contacts; a compress or unload stage may set its own),
  or the kinetic energy is below that of every
  sphere moving at ``rest_speed`` with its real-density mass (a motion's kinetic energy does not
  change with mass scaling, so the test does not either);
* the top and bottom wall pressures agree: ``|P_top - (P_bottom - w)| <= tol max(P_top, P_bottom) +
  p_floor``, with w the network's weight per area (the bottom wall also carries the weight). With
  ``weight_tolerance`` f (off by default) the floor is f w instead, and an unconfined relaxation (no
  top wall, or a relax stage begun with the top wall out of touch) asks ``|P_bottom - w| <= f w``.
  Why: under the quasi-static drag a mat falls at its terminal speed g tau, and where rest_speed is
  above that (the default 1 mm/s at real gravity: g tau = 0.2 mm/s) a mat bouncing off its walls
  passes the kinetic test, and where w is below ``p_floor`` the pressure test too. It is a net, not a
  cure: the demo mat at rest_speed 5 mm/s with f = 0.05 still read 2.4 fibre contacts per fibre after
  unloading against 3.8 at 1 mm/s (measured 2026-12-14). rest_speed should be well below g tau
  (``Spec.advisories`` says so above a quarter of it): the defaults are not at real gravity (g tau
  = 0.2 mm/s); the examples' g = 200 m/s^2 gives g tau = 4 mm/s;
* both held at ``checks_in_a_row`` consecutive checks, ``check_every`` steps apart; capped at
  ``max_relax_steps`` (a capped increment is recorded with ``converged = 0``).

During quasi-static stages a viscous background damping with time constant ``damping_time`` acts on
every sphere (F = -(m/tau) v, T = -(I/tau) w): it vanishes at rest, so it does not change the relaxed
state, only how fast it is reached.

Every increment records one row (``Recorder``): wall gap, SVF, bulk SVF, pressures, contacts per fibre,
energies by mode, kinetic energy, the quasi-static ratio, steps spent. A stage handler calls
``self.tick`` between chunks: it reports progress and raises ``Cancelled`` when asked to stop, so what was
recorded stays. A progress callback that returns ``SUSPEND`` instead asks the run to stop for good at
the next point a checkpoint can be taken (the end of an increment, a deposit's check, or a stage), to
save one there and raise ``Suspended``: a worker that shuts down hands its job on with nothing lost.
``SUSPEND_NOW`` stops at once (the job resumes from its last checkpoint).
"""
import math
import time

import numba
import numpy as np

from . import integrator as itg
from .analysis import fibre_contacts, orientation_scalars, svf_around_fibres, toll_contacts
from .contact_hertz_mindlin import max_overlap_ratio, pair_overlaps
from .network import fibre_directions
from .progress import completed_levels, record_levels, record_levels_of_line


BRAKE_CHECK = 200     # steps between overlap checks while a wall moves
#: The longest a run goes between two progress reports, s, whatever numerics.chunk_steps (_advance):
#: well under the service's stale_after_s (600 s), and what a cancel or the wall-clock limit waits.
REPORT_EVERY_S = 5.0
BRAKE_OVERLAP = 0.6   # a moving wall stops when the largest overlap passes this x the guard limit


def inertial_number_of_move(wall_speed, gap, diameter, density, pressure):
    """I = (v / gap) D sqrt(rho / P) of a wall move (GDR MiDi 2004, Eur. Phys. J. E 14:341; da Cruz
    et al. 2005, Phys. Rev. E 72:021309); NaN without a speed, a gap or a positive pressure."""
    if not (wall_speed and gap > 0 and pressure > 0):
        return math.nan
    return wall_speed / gap * diameter * math.sqrt(density / pressure)


def wall_speed_at_inertial_number(inertial_number, gap, diameter, density, pressure):
    """The wall speed v whose move has inertial number I = (v / gap) D sqrt(rho / P) (GDR MiDi 2004,
    Eur. Phys. J. E 14:341; da Cruz et al. 2005, Phys. Rev. E 72:021309): v = I gap sqrt(P / rho) / D.
    Its strain rate v / gap is I times the inverse of the time a sphere of diameter D and density rho
    takes to move by D under the pressure P."""
    return inertial_number * gap * math.sqrt(pressure / density) / diameter


def wall_move_speed(wall_speed, max_wall_speed, inertial_number, gap, diameter, density, pressure,
                    low_pressure_wall_speed=None, low_pressure=0.0):
    """``wall_speed``, or with an ``inertial_number`` and a positive ``pressure`` the speed at that
    inertial number where it is faster, never above ``max_wall_speed`` (nor below ``wall_speed``);
    with a ``low_pressure_wall_speed``, that speed wherever ``pressure`` is below ``low_pressure``."""
    if low_pressure_wall_speed is not None and not pressure >= low_pressure:
        return low_pressure_wall_speed
    if inertial_number is None or not pressure > 0:
        return wall_speed
    faster = wall_speed_at_inertial_number(inertial_number, gap, diameter, density, pressure)
    return min(max(wall_speed, faster), max(max_wall_speed, wall_speed))


def _log_fraction(p_start, p, p_end):
    """How far a pressure has fallen from ``p_start`` towards ``p_end``, on a log scale, in [0, 1]:
    an unloading's progress (its pressure falls by decades while the wall moves in equal steps)."""
    if not (p_start > p_end > 0.0):
        return 1.0 if p <= p_end else 0.0
    return min(max(math.log(p_start / max(p, p_end)) / math.log(p_start / p_end), 0.0), 1.0)


def compress_fraction(gap0, approach_end, gap, pressure, target_pressure):
    """A compress stage's progress towards ``target_pressure`` in [0, 1] at wall gap ``gap`` and top
    pressure ``pressure``: first the wall's approach from the gap it started at, ``gap0``, down to
    ``approach_end`` (the mat's height when the stage began), through the sparse top where the wall
    carries almost nothing; then the rise of the top pressure towards the target on a log scale, from
    1 Pa (or a tenth of a target below 10 Pa). The approach gets half the stage where it is at least an
    eighth of the start gap, in proportion below that: min(0.5, 4 (gap0 - h) / gap0), h =
    ``approach_end``. Its share of the steps varies with the mat (measured: 49 % of the thesis patch's
    first compression, 80-90 % of the demo's, 94 % of the tiny test mat's), so this is an estimate that
    moves, not a clock; a pressure measure alone stood still while the wall crossed the top (0 on the
    demo until its last rows; below 10 Pa for 57 % of the patch's 1.73 M steps)."""
    if gap0 > approach_end > 0.0:
        share = min(0.5, 4.0 * (gap0 - approach_end) / gap0)
        approach = min(max((gap0 - gap) / (gap0 - approach_end), 0.0), 1.0)
    else:
        share, approach = 0.0, 1.0
    low = min(1.0, 0.1 * target_pressure)
    if not target_pressure > low > 0.0:
        rise = 1.0 if pressure >= target_pressure else 0.0
    else:
        rise = min(max(math.log(max(pressure, low) / low) / math.log(target_pressure / low), 0.0), 1.0)
    return share * approach + (1.0 - share) * rise


def settle_fraction(kinetic_start, kinetic, calm_limit, streak, checks_in_a_row):
    """A deposit's settle progress in [0, 1]: nine tenths for the fall of the kinetic energy from
    ``kinetic_start`` to ``calm_limit`` on a log scale (it decays about exponentially under the settle's
    drag), one tenth for the checks in a row that end the settle."""
    calm = _log_fraction(kinetic_start, kinetic, calm_limit)
    return 0.9 * calm + 0.1 * min(streak / max(checks_in_a_row, 1), 1.0)


class Cancelled(Exception):
    """The progress callback asked to stop; the runner keeps what was recorded."""


class Suspended(Exception):
    """The progress callback asked to suspend: the run stopped to be resumed from its checkpoint."""


#: What a progress callback may return besides a truth value (True: cancel).
SUSPEND = "suspend"
SUSPEND_NOW = "suspend now"


ROW_FIELDS = (
    "stage", "increment", "step", "time_s", "wall_gap_m", "svf", "bulk_svf", "pressure_top_pa",
    "pressure_bottom_pa", "pressure_pa", "contacts_per_fibre", "sphere_contacts", "sphere_contacts_per_fibre",
    "toll_contacts_per_fibre",
    "toll_f", "toll_g", "svf_around_fibres", "toll_contacts_per_fibre_around", "energy_bond_normal_j",
    "energy_bond_shear_j", "energy_bond_twist_j", "energy_bond_bending_j", "energy_contact_j",
    "energy_wall_contact_j", "energy_kinetic_j", "ke_ratio", "wall_speed_m_s", "inertial_number",
    "relax_steps", "converged",
)
#: Columns that are not defined for every scene or row and hold NaN there ("not applicable", never a
#: value of the dynamics): pressures without that wall, SVF without a wall gap, bulk SVF of a mat
#: thinner than its margins, Toll's terms without fibre directions (or, around the fibres, without
#: spheres), the KE ratio without elastic energy, the wall speed outside wall moves, the inertial
#: number there too or without pressure on the top wall.
MAY_BE_UNDEFINED = (
    "wall_gap_m", "svf", "bulk_svf", "pressure_top_pa", "pressure_bottom_pa", "pressure_pa",
    "toll_contacts_per_fibre", "toll_f", "toll_g", "svf_around_fibres", "toll_contacts_per_fibre_around",
    "ke_ratio", "inertial_number", "wall_speed_m_s",
)


class Geometry:
    """What the measurements need to know about the scene: walls, areas, fibre sizes."""

    def __init__(self, scene, sim, bulk_margin):
        self.area = float(sim.box_length[0] * sim.box_length[1])
        self.segment_volume = np.pi * scene.radius**2 * 2.0 * scene.radius
        self.fibre_volume = float(self.segment_volume.sum())
        self.fibre_id = scene.fibre_id
        self.n_fibres = int(scene.fibre_id.max()) + 1 if scene.n_spheres else 0
        self.aspect_ratio = (scene.n_spheres / self.n_fibres) if self.n_fibres else 0.0
        self.bulk_margin = bulk_margin
        self.bottom = self.top = None
        if sim.walls is not None:
            nz = sim.walls.normal[:, 2]
            ups = np.nonzero(nz > 0.999)[0]
            downs = np.nonzero(nz < -0.999)[0]
            if ups.size:
                self.bottom = int(ups[np.argmin(sim.walls.origin[ups, 2])])
            if downs.size:
                self.top = int(downs[np.argmax(sim.walls.origin[downs, 2])])

    def require_walls(self, kind):
        if self.bottom is None or self.top is None:
            raise ValueError(f"a {kind} stage needs a bottom wall (normal +z) and a top wall (normal -z)")


class Recorder:
    """Rows of measurements per stage, and position snapshots."""

    def __init__(self):
        self.rows = {name: [] for name in ROW_FIELDS}
        self.snapshots = []          # (step, time, positions float32 [n, 3])

    def add(self, row):
        for name in ROW_FIELDS:
            self.rows[name].append(row.get(name, math.nan))

    def columns(self):
        return {k: np.asarray(v, dtype=np.float64) for k, v in self.rows.items()}

    def __len__(self):
        return len(self.rows["step"])


class ProtocolRunner:
    """Runs ``spec.protocol`` on ``sim``. ``progress(stage_index, fraction, message)`` is called between
    chunks; returning True cancels (``Cancelled`` is raised after the current chunk)."""

    def __init__(self, spec, scene, sim, progress=None, recorder=None, on_stage_end=None):
        self.spec = spec
        self.scene = scene
        self.sim = sim
        self.progress = progress
        self.recorder = recorder or Recorder()
        q = spec.numerics.quasi_static
        self.qs = q
        self.ke_ratio = q.ke_ratio      # the running stage's (its own ke_ratio field, where it has one)
        self.geometry = Geometry(scene, sim, spec.outputs.bulk_margin * scene.radius.max() * 2.0)
        scale = spec.numerics.mass_scaling
        self.mass_scaling = scale
        self.gravity = tuple(g / scale for g in spec.body.gravity)   # m g unchanged by mass scaling
        self.base_damping = spec.body.damping * scale
        self.base_angular_damping = spec.body.angular_damping * scale
        self.mass = float(np.mean(sim.particles.mass)) if scene.n_spheres else 0.0
        self.inertia = float(np.mean(sim.particles.inertia)) if scene.n_spheres else 0.0
        self.stage_index = 0
        self.increment = 0
        # The run's own work, for its rate: a result network's clock counts on from the earlier run's
        # steps, and a run resumed from a checkpoint brings the wall clock its earlier runs took to
        # get there (engine.results.save_checkpoint).
        self.first_step = sim.step
        self.earlier_wall_clock_s = 0.0
        self.started = time.perf_counter()
        self.stage_fraction = 0.0
        self.stage_message = ""
        #: The steps into the running stage at which its fraction first reached each level
        #: (engine.progress.record_levels): its record's ``progress_steps``, what a later run of the
        #: same spec reads its progress by.
        self.stage_levels = []
        self._stage_first = None
        self.stage_results = []
        self.on_stage_end = on_stage_end     # called with the runner after each completed stage
        #: Mid-stage checkpoints: ``on_checkpoint(runner)`` after an increment (a deposit: after a check)
        #: when ``checkpoint_every_s`` has passed since the last one; ``stage_state`` holds what the
        #: stage's loop needs to go on.
        self.on_checkpoint = None
        self.checkpoint_every_s = None
        self.stage_state = None
        self._resume_state = None
        self._last_checkpoint = time.monotonic()
        self._suspend_requested = False
        #: The longest a chunk runs between two reports, s (_advance); the pace is measured per piece.
        self.report_every_s = REPORT_EVERY_S
        self._seconds_per_step = None
        #: An ``engine.thread_count.AdaptiveThreads`` choosing numba's thread count per piece, or None
        #: (the count stays as set).
        self.adaptive_threads = None

    # -- plumbing ----------------------------------------------------------------------------------
    def wall_clock_s(self):
        """Wall clock of the run so far: since ``started``, plus what earlier runs took to reach the
        checkpoint this one resumed from."""
        return self.earlier_wall_clock_s + time.perf_counter() - self.started

    def tick(self, fraction, message=""):
        """Report the stage's progress, which never goes back within a stage: the measures the stages
        read it from can (a relaxed pressure falls back a little between rows, a settle's kinetic
        energy rises again), so the highest shown so far stands (``run`` resets it per stage)."""
        self.stage_fraction = min(max(fraction, self.stage_fraction), 1.0)
        self.stage_message = message
        if self._stage_first is not None:
            record_levels(self.stage_levels, self.stage_fraction, self.sim.step - self._stage_first[1])
        if self.progress is None:
            return
        answer = self.progress(self.stage_index, self.stage_fraction, message)
        if isinstance(answer, str):
            if answer == SUSPEND_NOW or self.on_checkpoint is None:
                raise Suspended("suspended; resumes from the last checkpoint")
            if answer != SUSPEND:
                raise ValueError(f"progress returned {answer!r}: expected a bool, SUSPEND or SUSPEND_NOW")
            self._suspend_requested = True
        elif answer:
            raise Cancelled()

    def _advance(self, steps, fraction_from=None, fraction_to=None, message=None):
        """Run ``steps`` steps in chunks, reporting progress between chunks (with ``message``, or the
        last one reported: a caller that reports its own after the chunk must not blank it between).

        A chunk that would run longer than ``report_every_s`` at the pace measured so far is run in
        pieces with a report after each: numerics.chunk_steps of a large network (up to 1e7 steps, or
        2,000 at thesis size on a slow or shared machine) left a job silent past the service's
        stale_after_s, which then took it for lost and ran it again, and deaf to cancel and to the
        wall-clock limit. A piece is a multiple of the simulation's guard_every steps and ends inside
        its chunk, so the guards check the same steps as the whole chunk would (a guard checks every
        guard_every steps of a ``Simulation.run`` chunk and at its end), and chunking is exact
        (tests/test_determinism.py): the numbers do not depend on the machine's pace."""
        message = self.stage_message if message is None else message
        chunk = self.spec.numerics.chunk_steps
        every = self.sim.guard_every
        done = 0
        while done < steps:
            k = min(chunk, steps - done)
            within = 0
            while within < k:
                piece = k - within
                if self._seconds_per_step is None:
                    piece = min(piece, every)        # a first piece to measure the pace on
                elif piece * self._seconds_per_step > self.report_every_s:
                    fits = int(self.report_every_s / max(self._seconds_per_step, 1e-15)) // every * every
                    piece = min(piece, max(fits, every))
                tuner = self.adaptive_threads
                if tuner is not None:
                    threads = tuner.threads()
                    if tuner.probing is not None and self._seconds_per_step is not None:
                        # A probe's pieces stay short: the probed count may be the slow one.
                        fits = int(tuner.probe_s / max(self._seconds_per_step, 1e-15)) // every * every
                        piece = min(piece, max(fits, every))
                    if threads != numba.get_num_threads():
                        numba.set_num_threads(threads)
                started = time.perf_counter()
                self.sim.run(piece, chunk=piece)
                elapsed = time.perf_counter() - started
                self._seconds_per_step = elapsed / piece
                if tuner is not None:
                    tuner.record(threads, piece, elapsed)
                within += piece
                done += piece
                if fraction_from is not None:
                    if fraction_to > fraction_from and self._stage_first is not None:
                        # The levels this piece passed fall at their exact steps, not at the piece's
                        # end: pieces follow the machine's pace, and a stage's record must not.
                        into = self.sim.step - done - self._stage_first[1]
                        record_levels_of_line(self.stage_levels, fraction_from, fraction_to, steps, done, into)
                    self.tick(fraction_from + (fraction_to - fraction_from) * done / steps, message)
                elif self.progress is not None:
                    self.tick(self.stage_fraction, message)

    def _quasi_static_body(self, tau=None):
        tau = self.qs.damping_time if tau is None else tau
        extra = (self.mass / tau, self.inertia / tau) if tau else (0.0, 0.0)
        self.sim.set_body(gravity=self.gravity, damping=self.base_damping + extra[0],
                          angular_damping=self.base_angular_damping + extra[1])

    def weight_pressure(self):
        g = -self.sim.body.gz
        return float(np.sum(self.sim.particles.mass) * g / self.geometry.area)

    def _resumed(self):
        """The loop state saved by a mid-stage checkpoint of this stage (once), or None."""
        state, self._resume_state = self._resume_state, None
        return state

    def _increment_done(self, **loop):
        """Record the loop state after an increment (or a deposit's check); checkpoint if one is due."""
        first, started, clock = self._stage_first
        self.stage_state = {"first_row": first, "first_step": started, "first_wall_clock_s": clock,
                            "increment": self.increment, "fraction": self.stage_fraction,
                            "progress_steps": list(self.stage_levels), **loop}
        if self.on_checkpoint is None:
            return
        if self._suspend_requested:
            self.on_checkpoint(self)
            raise Suspended("suspended at a checkpoint inside the stage")
        if self.checkpoint_every_s is not None and time.monotonic() - self._last_checkpoint >= self.checkpoint_every_s:
            self.on_checkpoint(self)
            self._last_checkpoint = time.monotonic()

    # -- measurements ------------------------------------------------------------------------------
    def wall_gap(self):
        geo = self.geometry
        if geo.top is None or geo.bottom is None:
            return math.nan
        w = self.sim.walls
        return float(w.origin[geo.top, 2] - w.origin[geo.bottom, 2])

    def mat_height(self):
        """Height of an unconfined mat above the bottom wall: 99th percentile of the sphere tops."""
        z = self.sim.particles.position[:, 2] + self.sim.particles.radius
        base = self.sim.walls.origin[self.geometry.bottom, 2] if self.geometry.bottom is not None else 0.0
        return float(np.percentile(z, 99.0) - base)

    def pressures(self):
        geo = self.geometry
        p = self.sim.wall_pressures()
        top = float(p[geo.top]) if geo.top is not None else math.nan
        bottom = float(p[geo.bottom]) if geo.bottom is not None else math.nan
        return top, bottom

    def _largest_overlap_ratio(self):
        sim = self.sim
        ps = sim.particles
        worst = 0.0
        if sim.pairs is not None and sim.pairs.i.shape[0]:
            worst = float(max_overlap_ratio(ps.position, ps.radius, sim.pairs, sim.box_length)[0])
        if sim.walls is not None:
            height = ((ps.position[:, None, :] - sim.walls.origin[None, :, :]) * sim.walls.normal[None]).sum(-1)
            worst = max(worst, float(np.max((ps.radius[:, None] - height) / ps.radius[:, None])))
        return worst

    def top_wall_touched(self):
        return bool(self.sim.walls.touching[self.geometry.top].any())

    def elastic_energy(self, e):
        return (e["bond_normal"] + e["bond_shear"] + e["bond_twist"] + e["bond_bending"] + e["contact"]
                + e["wall_contact"])

    def move_speed(self, stage, gap):
        """The speed of a compress or unload stage's next move: ``stage.wall_speed``, or with
        ``speed_up_to_inertial_number`` the faster speed whose inertial number at the top pressure
        now is that number (``wall_speed_at_inertial_number``), capped at ``max_wall_speed``.

        Why: the error of the step-and-relax loading is set by the moves' inertial number (GDR MiDi
        2004; da Cruz et al. 2005), not by the speed itself, and I falls as 1 / sqrt(P): a wall slow
        enough where the mat is soft is needlessly slow at high pressure. On the thesis-like mat a
        1/32 m/s wall sped up to I = 0.008 took fewer steps than a uniform 1/16 m/s wall (24.6x
        against 20.8x fewer than the conservative reference) at 2.6 % instead of 4.5 % in pressure
        at matched SVF (docs/performance.md).

        ``low_pressure_wall_speed`` (off by default and in every preset) replaces both where the move
        starts below ``low_pressure``: the sparse top of a deep mat, which the floor crosses in most
        of a first compression's steps. It is not free: on the thesis-like mat, where it changes only
        the first two moves of the loading, 1/16 and 1/8 m/s there put the loading rows up to 4.7
        and 6.8 % off the conservative reference, against 1.6 % for `balanced` (docs/performance.md,
        "The floor and the sparse top")."""
        return wall_move_speed(stage.wall_speed, stage.max_wall_speed, stage.speed_up_to_inertial_number,
                               gap, *self._inertia_scales(), self.pressures()[0],
                               stage.low_pressure_wall_speed, stage.low_pressure)

    def _inertia_scales(self):
        """(D, rho) of the inertial number: the largest sphere's diameter and the density the dynamics
        has (mass scaling included)."""
        return (2.0 * float(self.sim.particles.radius.max()),
                self.spec.material.density * self.spec.numerics.mass_scaling)

    def inertial_number(self, wall_speed, gap, pressure):
        """I = (v / gap) D sqrt(rho / P) of the wall's move into this row (GDR MiDi 2004, Eur. Phys. J.
        E 14:341; da Cruz et al. 2005, Phys. Rev. E 72:021309): strain rate times the time a sphere
        of density rho (mass scaling included: that is the inertia the dynamics has) takes to move
        by its diameter under the pressure P. Quasi-static loading needs I << 1 (dense flow starts
        near 1e-2); docs/performance.md measures what it costs in pressure error."""
        return inertial_number_of_move(wall_speed, gap, *self._inertia_scales(), pressure)

    def measure(self, relax_steps=0, converged=True, confined=True, wall_speed=None):
        sim = self.sim
        geo = self.geometry
        ps = sim.particles
        e = sim.energies()
        kinetic = e["kinetic_translational"] + e["kinetic_rotational"]
        elastic = self.elastic_energy(e)
        gap = self.wall_gap() if confined else self.mat_height()
        svf = geo.fibre_volume / (geo.area * gap) if gap > 0 else math.nan
        bulk = math.nan
        if geo.bottom is not None and gap > 2.0 * geo.bulk_margin:
            z = ps.position[:, 2] - sim.walls.origin[geo.bottom, 2]
            inside = (z >= geo.bulk_margin) & (z <= gap - geo.bulk_margin)
            bulk = float(geo.segment_volume[inside].sum() / (geo.area * (gap - 2.0 * geo.bulk_margin)))
        per_fibre, sphere_contacts = fibre_contacts(ps.position, ps.radius, sim.pairs, sim.box_length,
                                                    geo.fibre_id)
        directions = fibre_directions(ps.position, self.scene.bond_pairs, geo.fibre_id, sim.box_length,
                                      sim.periodic)
        f, g = orientation_scalars(directions)
        phi_for_toll = bulk if math.isfinite(bulk) else svf
        # The density the fibres themselves see (other fibres within one D in height: where a touching
        # sphere can be), for Toll's count in a mat whose density varies with height (analysis).
        around = svf_around_fibres(ps.position[:, 2], geo.segment_volume, geo.fibre_id, geo.area,
                                   2.0 * float(ps.radius.max()) if ps.radius.size else 0.0)
        p_top, p_bottom = self.pressures()
        row = {
            "stage": self.stage_index, "increment": self.increment, "step": sim.step, "time_s": sim.time,
            "wall_gap_m": gap, "svf": svf, "bulk_svf": bulk, "pressure_top_pa": p_top,
            "pressure_bottom_pa": p_bottom, "pressure_pa": 0.5 * (p_top + p_bottom) if confined else p_bottom,
            "contacts_per_fibre": float(per_fibre.mean()) if per_fibre.size else 0.0,
            "sphere_contacts": sphere_contacts,
            # Each touching sphere pair is a contact of both its fibres (a DEM code's particle contacts).
            "sphere_contacts_per_fibre": 2.0 * sphere_contacts / geo.n_fibres if geo.n_fibres else 0.0,
            "toll_contacts_per_fibre": toll_contacts(phi_for_toll, geo.aspect_ratio, f, g),
            "toll_f": f, "toll_g": g, "svf_around_fibres": around,
            "toll_contacts_per_fibre_around": toll_contacts(around, geo.aspect_ratio, f, g),
            "energy_bond_normal_j": e["bond_normal"], "energy_bond_shear_j": e["bond_shear"],
            "energy_bond_twist_j": e["bond_twist"], "energy_bond_bending_j": e["bond_bending"],
            "energy_contact_j": e["contact"], "energy_wall_contact_j": e["wall_contact"],
            "energy_kinetic_j": kinetic, "ke_ratio": kinetic / elastic if elastic > 0 else math.nan,
            "wall_speed_m_s": wall_speed if wall_speed else math.nan,
            "inertial_number": self.inertial_number(wall_speed, gap, p_top) if confined else math.nan,
            "relax_steps": relax_steps, "converged": 1.0 if converged else 0.0,
        }
        self.recorder.add(row)
        every = self.spec.outputs.snapshot_every
        if every and (len(self.recorder) - 1) % every == 0:
            self.snapshot()
        return row

    def snapshot(self):
        s = self.recorder.snapshots
        if s and s[-1][0] == self.sim.step:
            return
        with np.errstate(over="ignore"):
            position = self.sim.particles.position.astype(np.float32)
        # A blown-up state (the guard stopped the run) is not a snapshot; that includes positions still
        # finite in float64 but beyond float32's 3.4e38, which the cast turns into infinity.
        if not np.isfinite(position).all():
            return
        s.append((self.sim.step, self.sim.time, position))

    # -- quasi-static relaxation -------------------------------------------------------------------
    def kinetic_and_calm_limits(self, e=None):
        """(kinetic energy, ke_ratio x elastic energy, the kinetic energy of the network at rest_speed)
        (J) from the energies ``e`` (``sim.energies()`` where not given): the network is calm when its
        kinetic energy is at or below either limit."""
        e = self.sim.energies() if e is None else e
        kinetic = e["kinetic_translational"] + e["kinetic_rotational"]
        # The kinetic energy of a motion is the same at every mass scaling (speeds fall as 1/sqrt(s)
        # when masses grow by s), so the rest threshold uses the real-density mass: with the scaled
        # mass a run at x100 would call a network at rest that moves 10 x rest_speed in real terms.
        resting = 0.5 * float(np.sum(self.sim.particles.mass)) / self.mass_scaling * self.qs.rest_speed**2
        return kinetic, self.ke_ratio * self.elastic_energy(e), resting

    def is_quasi_static(self, check_pressure=True, e=None):
        q = self.qs
        kinetic, elastic_limit, resting = self.kinetic_and_calm_limits(e)
        calm = kinetic <= elastic_limit or kinetic <= resting
        if not calm:
            return False
        unconfined = not check_pressure or self.geometry.top is None
        if unconfined and q.weight_tolerance is None:
            return True
        top, bottom = self.pressures()
        w = self.weight_pressure()
        if unconfined:
            # With weight_tolerance the bottom wall must carry the weight (a falling mat is slow enough
            # for the kinetic test where rest_speed > g damping_time).
            return self.geometry.bottom is None or w <= 0.0 or abs(bottom - w) <= q.weight_tolerance * w
        floor = q.pressure_floor if q.weight_tolerance is None else q.weight_tolerance * w
        return abs(top - (bottom - w)) <= q.pressure_tolerance * max(top, bottom, 0.0) + floor

    def relax(self, max_steps=None, min_steps=0, check_pressure=True, message="relaxing", fraction_to=None):
        """Run until quasi-static (see the module docstring) or ``max_steps``; (steps, converged).

        With ``fraction_to`` (a number, or a function of nothing read at every check), the stage's
        progress moves from where it stands towards that value as the kinetic energy falls to the calm
        limit and the checks in a row pile up (``settle_fraction``), never backwards: an unloading's
        rows relax towards the progress their pressure reads once the mat has let go of the wall (the
        demo's unloading is one row whose wall leaves the mat while it relaxes, 36 % of the demo's
        steps, and it stood at 0 throughout)."""
        q = self.qs
        cap = q.max_relax_steps if max_steps is None else max_steps
        done = 0
        streak = 0
        fraction_from, kinetic_start, shown = self.stage_fraction, None, 0.0
        while done < cap:
            k = min(q.check_every, cap - done)
            self._advance(k, message=message)
            done += k
            if done < min_steps:
                continue
            e = None
            if fraction_to is not None:
                e = self.sim.energies()      # shared with the test below: the same energies, once
                kinetic, elastic_limit, resting = self.kinetic_and_calm_limits(e)
                kinetic_start = kinetic if kinetic_start is None else kinetic_start
            streak = streak + 1 if self.is_quasi_static(check_pressure, e=e) else 0
            if fraction_to is not None:
                shown = max(shown, settle_fraction(kinetic_start, kinetic, max(elastic_limit, resting), streak,
                                                   q.checks_in_a_row))
                to = fraction_to() if callable(fraction_to) else fraction_to
                self.tick(fraction_from + (to - fraction_from) * shown, message)
            if streak >= q.checks_in_a_row:
                return done, True
        return done, False

    # -- wall motion -------------------------------------------------------------------------------
    def move_top_wall(self, distance, speed, fraction, message, brake_at=None):
        """Move the top wall by ``distance`` (m, negative: down) at ``speed`` (m/s), landing exactly.
        ``fraction`` is the stage's progress to report while it moves: a number, or a function of the
        wall gap, called between chunks.

        With ``brake_at`` (a fraction of the overlap guard's limit), the move stops early once the
        largest contact overlap passes it (checked every ``BRAKE_CHECK`` steps): a jammed stack of
        crossings between the walls takes wall travel as overlap, whatever the speed, and the caller
        then relaxes and continues with smaller steps instead of tripping the guard. Returns True when
        the wall went the whole way.
        """
        sim = self.sim
        top = self.geometry.top
        steps = max(int(math.ceil(abs(distance) / (speed * sim.dt))), 1)
        target = float(sim.walls.origin[top, 2] + distance)
        sim.walls.velocity[top, :] = 0.0
        sim.walls.velocity[top, 2] = distance / (steps * sim.dt)
        limit = None if brake_at is None else brake_at * float(sim.guard_limits[0])
        done = 0
        try:
            while done < steps:
                k = min(BRAKE_CHECK if limit is not None else self.spec.numerics.chunk_steps, steps - done)
                self._advance(k)
                done += k
                self.tick(fraction(self.wall_gap()) if callable(fraction) else fraction, message)
                if limit is not None and done < steps and self._largest_overlap_ratio() > limit:
                    return False
        finally:
            sim.walls.velocity[top, :] = 0.0
        sim.walls.origin[top, 2] = target    # no drift from summing velocity x dt
        return True

    # -- stages ------------------------------------------------------------------------------------
    def run(self):
        handlers = {"deposit": self._deposit, "relax": self._relax, "compress": self._compress,
                    "unload": self._unload, "hold": self._hold, "run": self._run}
        for index in range(self.stage_index, len(self.spec.protocol)):
            self.stage_index = index
            self.increment = 0
            stage = self.spec.protocol[index]
            first = len(self.recorder)
            started = self.sim.step
            clock = self.wall_clock_s()
            self.stage_fraction = 0.0
            self.stage_levels = []
            begins = "started"
            if self._resume_state is not None:        # resuming inside this stage
                first, started = self._resume_state["first_row"], self._resume_state["first_step"]
                # (A checkpoint from before the stage's clock was kept: its time is not known.)
                clock = self._resume_state.get("first_wall_clock_s")
                self.increment = self._resume_state["increment"]
                # (A checkpoint from before the fraction was kept: from 0, up at the stage's first report.)
                self.stage_fraction = self._resume_state.get("fraction", 0.0)
                # (From before the levels were kept: those the fraction had reached fall at this step.)
                self.stage_levels = list(self._resume_state.get("progress_steps", []))
                begins = "resumed"
            self._stage_first = (first, started, clock)
            own = getattr(stage, "ke_ratio", None)
            self.ke_ratio = self.qs.ke_ratio if own is None else own
            outcome = {"interrupted": True}
            try:
                self.tick(0.0, f"{stage.kind} {begins}")
                outcome = handlers[stage.kind](stage) or {}
            finally:
                # A stage that was cancelled or failed keeps its rows, marked as interrupted.
                self.snapshot()
                # The stage's wall clock, s, over every attempt that ran it (a resumed run's clock goes
                # on from its checkpoint's); a run's first stage also holds the kernels' compiling.
                spent = None if clock is None else self.wall_clock_s() - clock
                steps = self.sim.step - started
                levels = (self.stage_levels if outcome.get("interrupted") else
                          completed_levels(self.stage_levels, steps))
                self.stage_results.append({"index": index, "kind": stage.kind, "first_row": first,
                                           "rows": len(self.recorder) - first, "steps": steps,
                                           "wall_clock_s": spent, "progress_steps": list(levels), **outcome})
            self.stage_index = index + 1          # what a checkpoint taken now resumes from
            self.stage_state = None
            self._last_checkpoint = time.monotonic()
            if self.on_stage_end is not None:
                self.on_stage_end(self)
                if self._suspend_requested and index + 1 < len(self.spec.protocol):
                    raise Suspended("suspended at the end of a stage")
            self.stage_index = index
            self.tick(1.0, f"{stage.kind} done")
        self.stage_index = len(self.spec.protocol)

    def _steps_of(self, stage):
        return stage.steps if stage.steps is not None else max(int(round(stage.time / self.sim.dt)), 1)

    def _run(self, stage):
        self.sim.set_body(gravity=self.gravity, damping=self.base_damping,
                          angular_damping=self.base_angular_damping)
        self._advance(self._steps_of(stage), 0.0, 1.0, "running")
        self.measure(confined=self._confined())
        return {}

    def _hold(self, stage):
        self._quasi_static_body()
        self._advance(self._steps_of(stage), 0.0, 1.0, "holding")
        self.measure(confined=self._confined())
        return {}

    def _relax(self, stage):
        self._quasi_static_body()
        steps, ok = self.relax(max_steps=stage.max_steps, check_pressure=self._confined())
        self.measure(steps, ok, confined=self._confined())
        return {"converged": ok}

    def _confined(self):
        geo = self.geometry
        return geo.top is not None and self.top_wall_touched()

    def _landed_fibres(self):
        """Fibres touching the bottom wall, or touching (through any chain of contacts) one that does."""
        sim = self.sim
        fid = self.geometry.fibre_id
        ps = sim.particles
        landed = np.zeros(self.geometry.n_fibres, dtype=bool)
        landed[np.unique(fid[sim.walls.touching[self.geometry.bottom] != 0])] = True
        if sim.pairs is None or sim.pairs.i.shape[0] == 0:
            return landed
        touching = pair_overlaps(ps.position, ps.radius, sim.pairs, sim.box_length) > 0.0
        a = fid[sim.pairs.i[touching]]
        b = fid[sim.pairs.j[touching]]
        while True:
            grow = landed[a] != landed[b]
            if not grow.any():
                return landed
            landed[a[grow]] = True
            landed[b[grow]] = True

    def _deposit(self, stage):
        """Fibres fall at a terminal speed until they land, then the network settles under gravity.

        Falling: a carrier force m g_fall (g_fall = fall_speed / tau) against a drag m / tau
        (tau = fall_damping_time) gives the terminal speed fall_speed. Every ``check_every`` steps a
        fibre that touches the bottom wall, or a chain of fibres that does, loses its carrier force; one
        that bounces off gets it back. So the mat is never loaded by the amplified force that sped up
        the fall, only by true gravity. The fall ends when every fibre has landed at least once.
        Settling: true gravity g with a drag of time constant sqrt(D / g) (about critical for a sphere
        sinking by one diameter), until the bottom wall carries the weight within 5 % and the network
        is at rest by the relaxations' own kinetic-energy test (``is_quasi_static``: KE / elastic <
        ke_ratio, or every sphere slower than rest_speed), at ``checks_in_a_row`` checks in a row. (A
        looser test, KE below a tenth of the work of lowering the network by one diameter, stopped a mat
        of long stiff fibres while it was still sinking at ~1 cm/s with a third of its fibres out of
        contact at that instant; docs/validation.md.)
        Under mass scaling s every force of the deposit keeps its value at the same real-time speed
        (fall speed and drag time are mapped, see below; contact and bond damping scale with sqrt(m)),
        so the deposit takes about the same number of steps as at real density (dt grows by sqrt(s))
        and settles to the same mat within the spread between runs: mass scaling buys nothing here but
        costs nothing either. (With the fall at the unscaled fall_speed, s x the real impact energy,
        and the rest test in scaled mass, the demo mat deposited at SVF 0.093 instead of 0.266 under
        mass scaling x100, the balanced preset then; docs/performance.md.)
        """
        ps = self.sim.particles
        self.geometry.require_walls("deposit")
        resumed = self._resumed() or {}       # the loop state of a mid-stage checkpoint of this deposit
        if resumed.get("phase", "fall") == "fall":
            fall_steps, fibres_landed = self._deposit_fall(stage, resumed)
            resumed = {}
        else:
            fall_steps, fibres_landed = resumed["fall_steps"], resumed["fibres_landed"]
            resumed = {k[len("settle_"):]: v for k, v in resumed.items() if k.startswith("settle_")}
        g = -self.gravity[2]
        diameter = 2.0 * float(ps.radius.mean())
        tau_settle = math.sqrt(diameter / g) if g > 0 else self.qs.damping_time
        self._quasi_static_body(tau_settle)
        weight = self.weight_pressure()
        done = resumed.get("done", 0)
        streak = resumed.get("streak", 0)
        # Progress: how far the kinetic energy has fallen, on a log scale, from its first check to
        # the calm limit, then the checks in a row. (Against max_steps, a cap, a settle stood near the
        # start of its half for the whole settle.)
        kinetic_start = resumed.get("kinetic_start")
        ok = False
        while done < stage.max_steps:
            k = min(self.qs.check_every, stage.max_steps - done)
            self._advance(k)
            done += k
            carried = self.pressures()[1]
            held = abs(carried - weight) <= 0.05 * weight
            e = self.sim.energies()
            kinetic, elastic_limit, resting = self.kinetic_and_calm_limits(e)
            kinetic_start = kinetic if kinetic_start is None else kinetic_start
            streak = streak + 1 if held and self.is_quasi_static(check_pressure=False, e=e) else 0
            settled = settle_fraction(kinetic_start, kinetic, max(elastic_limit, resting), streak,
                                      self.qs.checks_in_a_row)
            self.tick(0.5 + 0.5 * settled,
                      f"settling: bottom wall carries {carried / weight if weight else 0:.2f} of the weight")
            if streak >= self.qs.checks_in_a_row:
                ok = True
                break
            self._increment_done(phase="settle", fall_steps=fall_steps, fibres_landed=fibres_landed,
                                 settle_done=done, settle_streak=streak, settle_kinetic_start=kinetic_start)
        settle_steps = done
        row = self.measure(settle_steps, ok, confined=False)
        return {"fall_steps": fall_steps, "settle_steps": settle_steps, "converged": ok,
                "fibres_landed": fibres_landed, "settled_svf": row["svf"], "mat_height_m": row["wall_gap_m"]}

    def _deposit_fall(self, stage, resumed):
        """The deposit's fall (see ``_deposit``), from its start or from a mid-stage checkpoint's loop
        state; (steps, fibres landed). Every check may checkpoint (``_increment_done``): a deposit of a
        thesis-size network takes hours, and a lost worker must not lose them."""
        sim = self.sim
        ps = sim.particles
        geo = self.geometry
        fid = geo.fibre_id
        had_constraints = sim.constraints is not None
        if not had_constraints:
            sim.constraints = itg.free_constraints(len(fid))
        carrier = sim.constraints.applied_force
        base_force = carrier.copy()
        # Under mass scaling s the deposit is the real-density deposit in slow motion (time x sqrt(s)):
        # fall speed / sqrt(s) and drag time x sqrt(s) keep the carrier force and the drag force at a
        # given real-time speed; the settle's drag time sqrt(D / g) already scales so (g / s).
        stretch = math.sqrt(self.mass_scaling)
        fall_speed = stage.fall_speed / stretch
        tau = stage.fall_damping_time * stretch
        g_fall = fall_speed / tau
        sim.set_body(gravity=self.gravity, damping=self.base_damping + self.mass / tau,
                     angular_damping=self.base_angular_damping + self.inertia / tau)
        if resumed:
            done, expected = resumed["done"], resumed["expected"]
            landed = np.asarray(resumed["landed"], dtype=bool)
            ever = np.asarray(resumed["ever"], dtype=bool)
        else:
            ps.velocity[:, :] = 0.0
            ps.velocity[:, 2] = -fall_speed
            height = float(ps.position[:, 2].max() - sim.walls.origin[geo.bottom, 2])
            expected = max(int(height / fall_speed / sim.dt), 1)
            landed = np.zeros(geo.n_fibres, dtype=bool)
            ever = np.zeros(geo.n_fibres, dtype=bool)
            done = 0
        def carry(landed):       # the carrier force on fibres still falling, none on landed ones
            carrier[:, 2] = np.where(landed[fid], base_force[:, 2], base_force[:, 2] - ps.mass * g_fall)

        carry(landed)
        try:
            while done < stage.max_steps:
                k = min(self.qs.check_every, stage.max_steps - done)
                self._advance(k)
                done += k
                landed = self._landed_fibres()
                ever |= landed
                carry(landed)
                self.tick(0.5 * min(done / expected, 1.0), f"falling: {int(ever.sum())}/{geo.n_fibres} landed")
                # Every fibre has reached the mat once: the fall is over. (Waiting for all to touch at the
                # same check can take forever: a few fibres on top chatter in and out of contact.)
                if ever.all():
                    break
                self._increment_done(phase="fall", done=done, expected=expected,
                                     landed=landed.astype(int).tolist(), ever=ever.astype(int).tolist())
        finally:
            carrier[:] = base_force
            if not had_constraints:
                sim.constraints = None
        return done, int(ever.sum())

    def _place_top_wall_on_mat(self):
        """Bring a top wall that does not touch the network down onto its highest sphere."""
        sim = self.sim
        geo = self.geometry
        if not self.top_wall_touched():
            highest = float(np.max(sim.particles.position[:, 2] + sim.particles.radius))
            sim.walls.origin[geo.top, 2] = min(float(sim.walls.origin[geo.top, 2]), highest)

    def _compress(self, stage):
        self.geometry.require_walls("compress")
        geo = self.geometry
        resumed = self._resumed()
        if resumed is None:
            self._place_top_wall_on_mat()
        self._quasi_static_body()
        gap0 = self.wall_gap() if resumed is None else resumed["gap0"]
        # Progress (compress_fraction): where the wall's approach through the sparse top ends. A
        # checkpoint from before it was kept: no approach, as the progress was then.
        approach_end = self.mat_height() if resumed is None else resumed.get("approach_end", gap0)
        target_gap = 0.0
        if stage.target_svf is not None:
            target_gap = geo.fibre_volume / (geo.area * stage.target_svf)
        elif stage.target_strain is not None:
            target_gap = gap0 * (1.0 - stage.target_strain)
        if target_gap >= gap0 and stage.target_pressure is None:
            self.measure(0, True)
            return {"reached": True, "note": f"already at or beyond the target (gap {gap0:.4g} m)"}
        step = stage.strain_increment * gap0
        min_gap = geo.fibre_volume / (geo.area * stage.max_svf)
        reached = False
        jammed = None
        min_step = stage.strain_increment * gap0 / 256.0
        limit = BRAKE_OVERLAP * float(self.sim.guard_limits[0])
        done = 0
        if resumed is not None:
            step, done = resumed["step"], resumed["done"]
        while done < stage.max_increments:
            done += 1
            gap = self.wall_gap()
            if step <= min_step and self._largest_overlap_ratio() > limit:
                # Even the smallest step overloads a contact: the stack is jammed; stop here rather
                # than trip the guard, and say so.
                jammed = (f"jammed at SVF {geo.fibre_volume / (geo.area * gap):.4g}: largest overlap "
                          f"{self._largest_overlap_ratio():.3g} R with wall steps of {min_step:.3g} m")
                break
            if stage.target_pressure is not None:
                p = self.pressures()[0]      # relaxed: the move's pressure is not a state to report

                def fraction(at_gap, p=p):
                    return compress_fraction(gap0, approach_end, at_gap, p, stage.target_pressure)
                new_gap = max(gap - self._landing_step(stage, step, min_step), min_gap)
            else:
                def fraction(at_gap):
                    return (gap0 - at_gap) / (gap0 - target_gap)
                new_gap = max(gap - step, target_gap)
            self.increment += 1
            speed = self.move_speed(stage, gap)
            whole = self.move_top_wall(new_gap - gap, speed, fraction, "compressing",
                                       brake_at=BRAKE_OVERLAP)
            new_gap = self.wall_gap()
            # A wall still approaching the mat has nothing to relax, unless the move disturbed it (the
            # wall touched it and lost it again): such a row was recorded unrelaxed, as converged.
            calm = not self.top_wall_touched() and self.is_quasi_static()
            steps, ok = (0, True) if calm else self.relax()
            row = self.measure(steps, ok, wall_speed=speed)
            # Jammed load paths take wall travel as overlap: smaller steps while overlaps are large.
            if not whole or self._largest_overlap_ratio() > 0.4 * self.sim.guard_limits[0]:
                step = max(0.5 * step, min_step)
            self._increment_done(gap0=gap0, step=step, done=done, approach_end=approach_end)
            if stage.target_pressure is not None:
                if row["pressure_pa"] >= stage.target_pressure:
                    reached = True
                    break
                if new_gap <= min_gap:
                    break
            elif new_gap <= target_gap * (1.0 + 1e-12):
                reached = True
                break
        return {"reached": reached, "increments": self.increment, "jammed": jammed}

    def _landing_step(self, stage, step, min_step):
        """The next compress step towards ``target_pressure``: ``step``, or with
        ``target_pressure_tolerance`` f the step that lands on the target where ``step`` would overshoot
        it by more than f. The prediction is the power law P ~ gap^-n through this stage's last two rows
        (n from their pressures and gaps: a local exponent). The exponent changes along the curve, so a
        landing may overshoot a little or fall short, and one that falls short is followed by another,
        shorter step: the demo closes in from below (562, 1766, 3363, 4531, 4893, 4898, 5041 Pa for
        5 kPa), as its exponent falls near the top of its jam."""
        tol = stage.target_pressure_tolerance
        first = self._stage_first[0]
        gaps = self.recorder.rows["wall_gap_m"][first:]
        pressures = self.recorder.rows["pressure_pa"][first:]
        if tol is None or len(gaps) < 2:
            return step
        g1, p1, g2, p2 = gaps[-2], pressures[-2], gaps[-1], pressures[-1]
        if not (p1 > 0.0 and p2 > p1 and g1 > g2 > step):
            return step
        n = math.log(p2 / p1) / math.log(g1 / g2)
        target = stage.target_pressure
        if p2 * (g2 / (g2 - step)) ** n <= target * (1.0 + tol):
            return step
        return max(g2 * (1.0 - (p2 / target) ** (1.0 / n)), min_step)

    def _unload(self, stage):
        self.geometry.require_walls("unload")
        geo = self.geometry
        resumed = self._resumed()
        self._quasi_static_body()
        gap0 = self.wall_gap() if resumed is None else resumed["gap0"]
        # The top pressure the unloading starts from: progress is its fall on a log scale ...
        if resumed is None:
            p_start = self.pressures()[0]
        elif "p_start" in resumed:
            p_start = resumed["p_start"]
        else:   # a checkpoint from before p_start was kept: the row the stage started from
            first = self._stage_first[0]
            tops = self.recorder.rows["pressure_top_pa"]
            p_start = tops[first - 1] if first > 0 else (tops[first] if len(tops) > first else 0.0)
        # ... down to the target pressure, or to 1 Pa where the stage runs until the wall loses the mat.
        p_end = stage.target_pressure if stage.target_pressure else 1.0
        step = stage.strain_increment * gap0
        target_gap = math.inf
        if stage.target_svf is not None:
            target_gap = geo.fibre_volume / (geo.area * stage.target_svf)
        reached = False
        done = 0 if resumed is None else resumed["done"]
        while done < stage.max_increments:
            done += 1
            gap = self.wall_gap()
            new_gap = min(gap + step, target_gap)
            self.increment += 1
            if stage.target_svf is not None:
                def fraction(at_gap):
                    return (at_gap - gap0) / max(target_gap - gap0, 1e-300)
            else:
                def fraction(at_gap):
                    return _log_fraction(p_start, self.pressures()[0], p_end)
            speed = self.move_speed(stage, gap)
            self.move_top_wall(new_gap - gap, speed, fraction(gap), "unloading")
            # The relaxation moves the progress towards what the row will read (where the mat lets go
            # of the wall, 1: then what is left of the stage is the mat coming to rest).
            steps, ok = self.relax(fraction_to=lambda: fraction(self.wall_gap()))
            row = self.measure(steps, ok, wall_speed=speed)
            self._increment_done(gap0=gap0, done=done, p_start=p_start)
            if new_gap >= target_gap * (1.0 - 1e-12):
                reached = True
                break
            if stage.target_pressure is not None and row["pressure_top_pa"] <= stage.target_pressure:
                reached = True
                break
            if not self.top_wall_touched():
                reached = True
                break
        return {"reached": reached, "increments": self.increment}
