"""Run a Spec: build the scene, run its protocol, and write one result file.

One entry point for every door (CLI, the service's workers). ``progress(stage_index, fraction,
message)`` is called between chunks and may return True to stop; ``activity(message)`` hears what the
run does outside its stages (building the network, setting up, resuming, writing the result), which
moves no percent and no ETA: a thesis-size network takes some seconds to build and set up, and a first
run on a machine compiles its kernels for minutes before the first report (it says so, ``COMPILING``;
``fibredem compile`` does that ahead of time). A stop, a stability failure or a cancellation keeps
everything recorded so far: the result file is still written (``completed = false`` and the reason in
its summary), atomically. A suspension (``protocol.SUSPEND``) writes no result file: the run is not
over, and its checkpoint holds everything; status ``suspended``.
"""
import os

import numba

from . import __version__
from .analysis import summarize
from .errors import OutputWriteError, StabilityError
from .integrator import free_constraints
from .presets import PRESETS
from .protocol import Cancelled, ProtocolRunner, Suspended
from .simulation import Simulation, step_compiled_before_here
from .spec import Spec, build_scene, check_stage_times
from .thread_count import AdaptiveThreads


def make_simulation(spec: Spec, activity=None, max_simulated_time_s=None, max_spheres=None):
    """(scene, simulation) of a spec, with an earlier result's state loaded for ``result`` networks;
    ``activity(message)`` is told each part as it starts.

    A server's limits, each a ValueError before anything is compiled or run: ``max_simulated_time_s``
    on a run or hold stage's simulated time (check_stage_times), checked once dt is known;
    ``max_spheres`` on the network as built (a length distribution's drawn fibres can hold more spheres
    than Spec.sphere_count, the expected count of its draws, which the server checks at submission)."""
    say = activity or _silent
    first_run = not step_compiled_before_here()
    if first_run:
        say(FIRST_RUN)

    def say_setting_up(message):
        # A job's message shows only the latest activity: each set-up step repeats why it is slow.
        say(f"{message} ({FIRST_RUN_BRIEF})" if first_run else message)

    say_setting_up(_building_in_words(spec.network))
    scene = build_scene(spec)
    if max_spheres is not None and scene.n_spheres > max_spheres:
        raise ValueError(f"network: the network as built has {scene.n_spheres} spheres, above this server's "
                         f"limit of {max_spheres}")
    say_setting_up(f"setting up {scene.n_spheres} spheres and {len(scene.bond_pairs)} bonds")
    n = spec.numerics
    sim = Simulation(scene, dt=None if n.dt == "auto" else n.dt, safety_factor=n.safety_factor, skin=n.skin,
                     max_overlap_ratio=n.max_overlap_ratio)
    check_stage_times(spec.protocol, sim.dt, max_simulated_time_s)
    for advice in time_step_advice(spec, sim):
        say(f"advice: {advice}")
    if scene.initial_state is not None:
        sim.load_state(scene.initial_state, same_dt=False)
    variants = [None]
    if sim.constraints is None and any(stage.kind == "deposit" for stage in spec.protocol):
        variants.append(free_constraints(scene.n_spheres))      # the fall's carrier forces
    if not all(sim.step_compiled(c) for c in variants):
        say(COMPILING)
    for constraints in variants:
        sim.compile_step(constraints)
    return scene, sim


#: What a run says first on a machine whose numba cache holds no step kernel at all (its set-up
#: compiles too, for most of a minute on 2 cores, before ``COMPILING``).
FIRST_RUN = ("a first run on this machine: its kernels compile as they are first used, minutes in all "
             "(`fibredem compile` does it ahead of time)")
#: What each set-up message of such a run ends with, in brackets: a service job shows only its latest.
FIRST_RUN_BRIEF = "a first run on this machine: its kernels compile as they are first used"
#: What a run's set-up says when the step's kernels are not in numba's cache for this machine.
COMPILING = ("compiling the kernels: a first run on this machine takes minutes more "
             "(`fibredem compile` does it ahead of time)")


#: A given dt below this fraction of the stable step is said (advice: the run is accepted). The
#: thesis' 2e-9 s is 0.27 of its network's 7.3e-9 s; 2e-9 s kept under mass_scaling 1e4, whose
#: point is a larger step, is 0.0027 of it and takes 180 times the steps of dt = auto.
SMALL_DT_FRACTION = 0.01


def time_step_advice(spec, sim):
    """A given dt far below the stable step, which ``Spec.advisories`` cannot see (the stable step is
    known once the simulation is set up): a deposit, which runs until it settles, runs to its step
    caps instead, and a relaxation to its own. It was accepted without a word down to 1e-300 s
    (2026-12-25). Advice, not a refusal: a small step is slow, not wrong."""
    if spec.numerics.dt == "auto" or sim.dt >= SMALL_DT_FRACTION * sim.critical_dt:
        return []
    auto = spec.numerics.safety_factor * sim.critical_dt
    return [f"numerics.dt = {sim.dt:.3g} s is {sim.dt / sim.critical_dt:.3g} of the stable step "
            f"{sim.critical_dt:.3g} s (set by {sim.critical_dt_limit}): the run takes {auto / sim.dt:.3g} "
            f"times the steps of dt = auto ({auto:.3g} s) for the same simulated time"]


def _silent(message):
    return None


def _building_in_words(net):
    if net.kind == "generated":
        return f"building the network: placing {net.fibres.count} fibres"
    if net.kind == "result":
        return f"reading the network: the final state of {net.path}"
    return f"building the network: {len(net.fibres)} fibres given"


class RunOutcome:
    """What a run produced: the simulation, the protocol runner (rows, snapshots) and the summary."""

    def __init__(self, scene, sim, runner, summary, paths):
        self.scene = scene
        self.sim = sim
        self.runner = runner
        self.summary = summary
        self.paths = paths


def run_spec(spec: Spec, output=None, progress=None, plots=None, checkpoint=None, checkpoint_every_s=300.0,
             activity=None, max_simulated_time_s=None, max_spheres=None, adaptive_threads=False):
    """Run ``spec``; with ``output`` write the HDF5 result (+ XDMF, + PNG plots unless disabled).
    ``activity(message)``: see the module docstring. ``max_simulated_time_s``, ``max_spheres``: a
    server's limits, see make_simulation. ``adaptive_threads``: choose numba's thread count as the
    run goes, up to the count set when it starts (engine.thread_count; the numbers do not change),
    which is set again when it ends.

    With ``checkpoint`` (a path), the full state and everything recorded are saved there (atomically)
    after every completed stage and, inside deposit, compress and unload stages, after the first
    increment (deposit: check) that ends ``checkpoint_every_s`` after the last save; a run that finds the file resumes from it: a redelivered
    job gives the same result as an uninterrupted one (bitwise: chunked runs are exact). A save the
    file system refuses does not stop the run (``_checkpoint_saver``; the summary counts them).

    A result file the file system refuses raises ``OutputWriteError`` once the run is done; a
    checkpoint, if one was saved, holds its final state. A refused XDMF sidecar or plot is said and
    the run's outcome stands: its result file is written.
    """
    say = activity or _silent
    scene, sim = make_simulation(spec, say, max_simulated_time_s, max_spheres)
    runner = ProtocolRunner(spec, scene, sim, progress=progress)
    refused_saves = []
    if checkpoint is not None:
        from .results import load_checkpoint
        if os.path.exists(checkpoint):
            say("loading the checkpoint")
            load_checkpoint(checkpoint, spec, runner)
        runner.on_stage_end = _checkpoint_saver(checkpoint, spec, say, refused_saves)
        runner.on_checkpoint = runner.on_stage_end
        runner.checkpoint_every_s = checkpoint_every_s
    status, reason = "completed", None
    threads = numba.get_num_threads()
    if adaptive_threads and threads > 1:
        runner.adaptive_threads = AdaptiveThreads(threads)
    try:
        runner.run()
    except Cancelled:
        status, reason = "cancelled", "stopped on request"
    except Suspended as why:
        status, reason = "suspended", str(why)
    except StabilityError as err:
        status, reason = "failed", str(err)
    finally:
        numba.set_num_threads(threads)
    wall = runner.wall_clock_s()
    summary = summary_of(spec, scene, sim, runner, status, reason, wall)
    if refused_saves:
        summary["checkpoint_saves_refused"] = len(refused_saves)
        summary["checkpoint_refused_because"] = refused_saves[-1]
    paths = {}
    if output is not None and status != "suspended":
        from .results import write_result
        say(f"writing the result file {os.path.basename(output)}")
        paths["hdf5"] = os.path.abspath(output)
        try:
            paths["xdmf"] = write_result(output, spec=spec, scene=scene, sim=sim, recorder=runner.recorder,
                                         stages=runner.stage_results, summary=summary)
        except OutputWriteError as err:
            if err.path == output:
                raise
            say(f"{err}: the result file is written, without its XDMF sidecar")
        if (spec.outputs.plots if plots is None else plots) and len(runner.recorder):
            from .plots import write_plots
            say("drawing the plots")
            try:
                paths["plots"] = write_plots(output, runner.recorder.columns(), summary, runner.stage_results)
            except OutputWriteError as err:
                say(f"{err}: the result file is written; `fibredem plot {os.path.basename(output)}` draws "
                    "the plots from it")
    return RunOutcome(scene, sim, runner, summary, paths)


def _checkpoint_saver(checkpoint, spec, say, refused):
    """``save_checkpoint`` for the runner's callbacks, where a save that the file system refuses (a
    full disk) does not stop the run: the run goes on in memory, the checkpoint saved before stays
    whole under its name (``atomic_write``), and the next save tries again. A refused save raised
    out of the run, which lost everything computed since the last save (2026-12-25). Each refusal
    is appended to ``refused``; the first is said."""
    from .results import save_checkpoint

    def save(runner):
        try:
            save_checkpoint(checkpoint, spec, runner)
        except OutputWriteError as err:
            if not refused:
                kept = "; the checkpoint saved before is kept" if os.path.exists(checkpoint) else ""
                say(f"{err}: the run goes on{kept}; the next save tries again")
            refused.append(str(err))
    return save


def summary_of(spec, scene, sim, runner, status, reason, wall_clock_s):
    columns = runner.recorder.columns()
    computed = sim.step - runner.first_step
    summary = summarize(columns, runner.stage_results, runner.geometry.aspect_ratio)
    summary.update({
        "status": status,
        "completed": status == "completed",
        "reason": reason,
        "engine_version": __version__,
        "spheres": scene.n_spheres,
        "fibres": runner.geometry.n_fibres,
        "steps": sim.step,
        "steps_computed": computed,
        "simulated_time_s": sim.time,
        "dt_s": sim.dt,
        "critical_dt_s": sim.critical_dt,
        "critical_dt_limited_by": sim.critical_dt_limit,
        "wall_clock_s": wall_clock_s,
        "sphere_steps_per_s": scene.n_spheres * computed / wall_clock_s if wall_clock_s > 0 else None,
        "numerics_preset": spec.numerics.preset,
        "numerics_preset_measured": PRESETS[spec.numerics.preset]["measured"] if spec.numerics.preset else None,
        "mass_scaling": spec.numerics.mass_scaling,
        "advisories": spec.advisories() + time_step_advice(spec, sim),
        # The thread count the run was given, and with adaptive_threads the switches it made (from, to).
        "numba_threads": runner.adaptive_threads.most if runner.adaptive_threads else numba.get_num_threads(),
        "adaptive_threads": runner.adaptive_threads is not None,
        "thread_switches": [list(pair) for pair in runner.adaptive_threads.switches] if runner.adaptive_threads
        else [],
        "stages_completed": sum(1 for _ in runner.stage_results),
        "stages_total": len(spec.protocol),
    })
    return summary
