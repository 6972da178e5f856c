"""A run's progress over its protocol: what share of the whole each stage is, and how a stage's own
fraction maps onto its steps.

Each stage reports its own fraction (``engine.protocol``) from what it measures: a deposit how many
fibres have landed and how far the kinetic energy has fallen, a compression how far the wall has
come and the pressure has risen. Nothing in a spec tells what a deposit or a pressure-targeted
compression costs before it runs, so with nothing else known the run's progress gives every stage
the same share and takes the stage's fraction as it comes. Neither is close to the time it takes:
the demo's deposit is 57 % of its steps, and its fibres have landed (half its fraction) after about
15 % of its time; an ETA read from that progress was off by a median factor of 2.03-2.19 in four
runs, and read as below by 1.05-1.35 (2026-12-22, ``benchmarks/eta.py``,
``benchmarks/results/eta_demo.txt``).

An earlier run of the same spec knows better, and ``RunProgress`` uses what it recorded: the steps
each stage took, for the stage's share, and ``progress_steps``, the steps into the stage at which its
fraction first reached each twentieth (``PROFILE_LEVELS``), to map the fraction reported now onto
steps. Steps rather than seconds, because they are the same on every machine (for the same spec and
seed exactly the same) and because a machine's first run spends a minute of its first stage
compiling the kernels; a step's cost varies less between stages than their lengths do (the demo's
deposit: 57 % of its steps, 56 % of its seconds).

Only a run of the same spec (``same_run``: apart from ``outputs``, which change what is written, not
a step) on the same engine version is read so. A run of the same recipe at another seed or friction is another network, whose
stages' steps differ by 2-4x: read by one, the demo's ETA was off by a median factor of 1.94-2.51
against 2.03-2.21 with equal shares, and the demo on 4x its area by 1.34 against 1.30 (2026-12-22).
"""
import hashlib
import json
import math

import numpy as np

from . import __version__

#: A stage's ``progress_steps`` has the steps at which its fraction first reached 1/20, 2/20, ... 1.
PROFILE_LEVELS = 20


def record_levels(profile, fraction, steps_into_stage):
    """Append to ``profile`` (a stage's ``progress_steps`` so far) ``steps_into_stage`` for each
    level the stage's ``fraction`` has now reached for the first time."""
    while len(profile) < PROFILE_LEVELS and fraction * PROFILE_LEVELS >= len(profile) + 1 - 1e-9:
        profile.append(int(steps_into_stage))


def record_levels_of_line(profile, fraction_from, fraction_to, steps, done, steps_before):
    """``record_levels`` for a fraction that rises in a line from ``fraction_from`` to ``fraction_to``
    over ``steps`` steps (a run or hold stage), of which ``done`` are done, begun ``steps_before``
    steps into the stage: each level reached is recorded at the first step at which the line reaches
    it, wherever the reports fall."""
    rise = fraction_to - fraction_from
    now = fraction_from + rise * done / steps
    while len(profile) < PROFILE_LEVELS and now * PROFILE_LEVELS >= len(profile) + 1 - 1e-9:
        level = (len(profile) + 1) / PROFILE_LEVELS
        first = max(math.ceil((level - fraction_from) / rise * steps - 1e-9), 0)
        profile.append(int(steps_before + min(first, done)))


def completed_levels(profile, stage_steps):
    """A completed stage's ``progress_steps``: the levels its fraction had not reached before it
    ended (a compression's last relaxation at its target reports 1 only once done) at its end."""
    return list(profile) + [int(stage_steps)] * (PROFILE_LEVELS - len(profile))


#: The spec's blocks that change what a run writes, not what it computes.
NOT_COMPUTED = ("outputs",)


def run_key(spec_json):
    """The SHA-256 (hex) of what a spec computes: its JSON (a dict with defaults filled in,
    ``json.loads(spec.model_dump_json())``) without ``NOT_COMPUTED``, keys sorted. Two specs compute
    the same steps where their keys are equal (``same_run``); the catalog keeps it as a column, so a
    job finds the earlier jobs of its spec by one indexed query instead of reading their specs."""
    if not isinstance(spec_json, dict):
        raise TypeError(f"a spec's JSON is a dict (got {type(spec_json).__name__})")
    computed = {k: v for k, v in spec_json.items() if k not in NOT_COMPUTED}
    text = json.dumps(computed, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def same_run(spec_json, earlier_spec_json):
    """Whether two specs (dicts with defaults filled in: ``json.loads(spec.model_dump_json())``)
    compute the same steps: equal apart from ``NOT_COMPUTED`` (their ``run_key`` is the same)."""
    if not isinstance(spec_json, dict) or not isinstance(earlier_spec_json, dict):
        return False
    return run_key(spec_json) == run_key(earlier_spec_json)


def earlier_progress(spec_json, earlier_spec_json, earlier_stages, earlier_engine_version):
    """What an earlier run recorded of each stage (``{"steps", "progress_steps"}``, the latter None
    where that run did not record it), where it ran the same spec (``same_run``) through its protocol
    to its end on this engine version: ``earlier_stages`` its stage records (``summary["stages"]``),
    one per stage, in order, and ``earlier_engine_version`` its ``summary["engine_version"]``. Else
    None: another version of the engine may take other steps for the same spec (a change to a model
    or to the quasi-static criteria), and its steps would misplace this run's stages."""
    if earlier_engine_version != __version__ or not same_run(spec_json, earlier_spec_json):
        return None
    protocol = spec_json.get("protocol")
    if not isinstance(protocol, list) or not isinstance(earlier_stages, list) or len(earlier_stages) != len(protocol):
        return None
    out = []
    for k, (stage, record) in enumerate(zip(protocol, earlier_stages)):
        if not isinstance(record, dict):
            return None
        n = record.get("steps")
        if record.get("index", k) != k or record.get("kind") != stage.get("kind") or type(n) is not int or n < 0:
            return None
        levels = record.get("progress_steps")
        good = (isinstance(levels, list) and len(levels) == PROFILE_LEVELS
                and all(type(v) is int and 0 <= v <= n for v in levels)
                and all(a <= b for a, b in zip(levels, levels[1:])))
        out.append({"steps": n, "progress_steps": levels if good else None})
    return out if sum(s["steps"] for s in out) > 0 else None


class RunProgress:
    """The run's progress, 0 to 1, at a stage's fraction: ``RunProgress(n)(stage, fraction)``.

    With ``earlier`` (``earlier_progress``), each stage's share is its steps in that run, and its
    fraction is mapped through that run's ``progress_steps`` onto the share of the stage's steps it
    had taken when it reported the same fraction (linear between levels). Without, equal shares and
    the fraction as reported."""

    def __init__(self, n_stages, earlier=None):
        if earlier is not None and len(earlier) != n_stages:
            raise ValueError(f"earlier: {len(earlier)} stages recorded for a protocol of {n_stages}")
        if earlier is None:
            self.shares = np.full(n_stages, 1.0 / max(n_stages, 1))
            self.profiles = [None] * n_stages
        else:
            steps = np.array([s["steps"] for s in earlier], dtype=np.float64)
            self.shares = steps / steps.sum()
            self.profiles = [None if s["progress_steps"] is None or s["steps"] == 0
                             else np.array([0] + s["progress_steps"], dtype=np.float64) / s["steps"]
                             for s in earlier]
        self.before = np.concatenate([[0.0], np.cumsum(self.shares)[:-1]]) if n_stages else np.zeros(0)
        self.levels = np.linspace(0.0, 1.0, PROFILE_LEVELS + 1)
        self.learned = earlier is not None

    def __call__(self, stage, fraction):
        fraction = min(max(float(fraction), 0.0), 1.0)
        profile = self.profiles[stage]
        within = fraction if profile is None else float(np.interp(fraction, self.levels, profile))
        return min(float(self.before[stage]) + float(self.shares[stage]) * within, 1.0)


class RemainingTime:
    """A run's ETA from its progress (0 to 1, ``RunProgress``) and the time (s): this run's pace since
    its first report, over what is left. A service job's ``eta_s`` (worker.execute) and the time left
    on `fibredem run`'s bar; ``benchmarks/eta.py`` measures it.

    An attempt that resumes from a checkpoint starts part-way through the run. Its elapsed time over
    the run's progress (the estimate until 2026-12-14) credited it with the earlier attempts' work: a
    job resumed at half way read an ETA 6x short after a tenth more. Here only the progress made since
    this attempt's first report counts, over the time it took; the setup before that report (the
    scene, numba's compiled kernels) is not the run's pace either. None until 1 % has been made.
    """

    def __init__(self):
        self.first = None      # (progress, time) of the first report

    def __call__(self, progress, t):
        if self.first is None:
            self.first = (progress, t)
        progress0, t0 = self.first
        made = progress - progress0
        return (t - t0) * (1.0 - progress) / made if made >= 0.01 else None
