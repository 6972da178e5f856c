"""Numerics presets: settings of the run-time-vs-error study, with the error each was measured at.

``numerics.preset`` in a spec fills the numerics fields (and the fields of compress and unload stages:
``moves`` for both, ``compress`` and ``unload`` for one) that the spec does not set itself; what the
spec sets wins (a ``numerics.quasi_static.ke_ratio`` of the spec's own keeps the preset's stage
``ke_ratio`` out, so every stage relaxes to it). The result file's ``parameters``
hold the spec after defaults, so the preset's name and every value it filled are recorded.

The numbers come from ``benchmarks/accuracy.py --study thesis-like`` (docs/performance.md, "The
thesis-like mat", 2026-12-13): the 150-fibre, aspect-ratio-40 mat of ``examples/thesis_like_mat.json``
(6,000 spheres) deposited once, compressed to 5 kPa in 2 % wall steps and unloaded in 1 % steps; each
preset's errors are against the study's conservative reference (real density, dt = 0.1 x critical,
1/32 m/s, KE / elastic < 0.01 and pressures within 2 % on three checks; 8.92 M steps, 78 min on one
core). "P at matched SVF" is the pressure error on the loading rows at the same wall gap above 100 Pa
(9 rows, 0.19-5.8 kPa), "SVF at P" the largest error of the SVF read at 0.3, 1 and 3 kPa on loading,
"unloaded SVF" the error of the SVF at 0.1 kPa on unloading. Two runs of the same numerics whose
deposits differ by 1e-12 m per sphere agree within 0.11 % in pressure at 1/16 m/s, so these errors are
the numerics', not chance.

What sets the cost is the wall: the loading curve converges as the wall slows (halving 1/16 -> 1/32
m/s moves it by 3 %, 0.5 -> 0.25 m/s by 53 %), and at a slow wall most steps are the wall's travel, so
the presets differ in wall speed. What sets the error is the moves' inertial number, which falls as
1 / sqrt(P) at a given speed, and the relaxation of the first, softest increments: ``balanced`` and
``fast`` move the wall at 1/32 and 1/16 m/s where the mat is soft and speed it up where the pressure
allows (``speed_up_to_inertial_number``, engine.protocol). ``balanced`` (since the sixth session of
2026-12-13) compresses to I = 0.005 and relaxes the compression to KE / elastic < 0.03 (the stage's
own ``ke_ratio``), and unloads to I = 0.008 at the thesis' 0.1: the slower speed-up alone lifts the
rows above 1 kPa to the reference, the stricter relaxation alone brings the rows at 0.2-0.6 kPa down
to it, and together every row but the one at 0.33 kPa is within 1.6 % (that one +1.1 to +2.3 % over
five twins whose relaxation checks fall 400-600 steps apart). The strict test is on the compression
only because on the unloading it waits out the free-standing mat's creep under its weight after the
wall lets go (KE / elastic ~0.05 for 10^5 steps). A faster unloading (1/16 m/s to I = 0.02) was 23x
but 5-8 % off on the unloading curve, which the hysteresis is read off. The speed-ups are against the
reference as run; 2.0 M of its 8.92 M steps are its last relaxation (the same creep, capped), which
no error reads: without each run's last relaxation ``balanced`` is 16.7x (docs/performance.md, "The
relaxation and the speed-up changed together"). The earlier ``balanced`` (1/32 m/s to I = 0.008 on both stages,
KE < 0.1: 24.6x at 2.6 % max, 1.6 % RMS) was biased by +2.6 % on the row at 0.33 kPa and -2.0 % at
2.4 kPa; its twins differed by up to 1.9 % on a row, while the reference's own twin agrees with it
within 0.9 %. dt at 0.9 x critical instead of
0.5 moves the curve by 1.5 % and saves 43 % of the steps. Mass scaling does not pay on this mat: x100 at 0.5 m/s took 1.08x the steps
of the 1/16 m/s wall at real density (its unloading relaxations are long) and was 31 % off in
pressure; and it cannot make a slow wall cheaper, because the moves' inertial number grows as
sqrt(mass) while dt grows only as fast. (Until 2026-12-13 the presets came from a mat of short fibres,
aspect ratio 20, whose loading curve was too steep for a pressure comparison; ``balanced`` and ``fast``
were mass scaling x100 at 0.5 m/s: docs/performance.md keeps that study.) Rerun on 2026-12-14
(eleventh session) with the reference rerun too: ``balanced`` 20.9x at 1.58 % max, 0.78 % RMS,
unloaded SVF 0.16 %; a faster floor (1/16 m/s) or a faster wall below 10 Pa only
(``low_pressure_wall_speed``), which would shorten the crossing of a deep mat's sparse top, were
3.4-6.8 % off, so every preset keeps the 1/32 m/s floor (docs/performance.md, "The floor and the
sparse top").
"""

PRESETS = {
    "accurate": {
        "numerics": {"safety_factor": 0.5, "mass_scaling": 1.0},
        "moves": {"wall_speed": 0.03125},
        "measured": "1.38 M steps for the study's cycle (5 kPa and back, deposit not counted), 6.5x "
                    "fewer than the study's conservative reference; against it: P at matched SVF max "
                    "2.5 %, RMS 1.1 %; SVF at 0.3-3 kPa 0.04 %; unloaded SVF 0.11 %; contacts per fibre "
                    "RMS 1.2 % (benchmarks/accuracy.py --study thesis-like, 2026-12-13)",
    },
    "balanced": {
        "numerics": {"safety_factor": 0.9, "mass_scaling": 1.0},
        "moves": {"wall_speed": 0.03125},
        "compress": {"speed_up_to_inertial_number": 0.005, "ke_ratio": 0.03},
        "unload": {"speed_up_to_inertial_number": 0.008},
        "measured": "436,000 steps for the study's cycle, 20.5x fewer than the study's conservative "
                    "reference (dt 0.1 x critical, 1/32 m/s, strict relaxation; 8.92 M steps, of which "
                    "2.0 M are its last relaxation, capped, after the wall lost contact: without it "
                    "16.7x); against it: P at matched SVF max 1.7 %, RMS 0.8 % (over five twins whose "
                    "relaxation checks fall 400-600 steps apart: 19.9-21.2x, max 1.2-2.3 %, RMS "
                    "0.8-1.0 %, their mean within 1.7 % on every row); SVF at "
                    "0.3-3 kPa 0.05 %; unloaded SVF 0.15 %; contacts per fibre RMS 2.3 %; unloading "
                    "pressure RMS 3.3 % (benchmarks/accuracy.py --study thesis-like, 2026-12-13, sixth "
                    "session)",
    },
    "fast": {
        "numerics": {"safety_factor": 0.9, "mass_scaling": 1.0},
        "moves": {"wall_speed": 0.0625, "speed_up_to_inertial_number": 0.01},
        "measured": "291,000 steps for the study's cycle, 30.6x fewer than the study's conservative "
                    "reference; against it: P at matched SVF max 5.1 %, RMS 2.8 %; SVF at 0.3-3 kPa "
                    "0.15 %; unloaded SVF 0.52 %; contacts per fibre RMS 3.0 % (benchmarks/accuracy.py "
                    "--study thesis-like, 2026-12-13)",
    },
}


def stage_fields(preset, kind):
    """The fields a preset gives a ``kind`` stage (compress or unload) that does not set them: its
    ``moves`` (both stages), then its ``kind`` entry's (that stage only)."""
    return {**preset["moves"], **preset.get(kind, {})}


def apply_preset(data):
    """A raw spec document with its preset's values filled in where the document is silent."""
    if not isinstance(data, dict):
        return data
    numerics = data.get("numerics")
    if not isinstance(numerics, dict) or numerics.get("preset") not in PRESETS:
        return data       # no preset, or an unknown name: the field's own validation reports it
    preset = PRESETS[numerics["preset"]]
    filled = {k: v for k, v in preset["numerics"].items() if k != "quasi_static"}
    filled.update({k: v for k, v in numerics.items() if k != "quasi_static"})
    quasi_static = dict(preset["numerics"].get("quasi_static", {}))
    given = numerics.get("quasi_static")
    if isinstance(given, dict):
        quasi_static.update(given)
    filled["quasi_static"] = quasi_static
    # A stage's ke_ratio from the preset stands in for the global one; where the spec gives the global
    # one itself, that is what the spec set, and it wins over the preset here too.
    own_ke_ratio = isinstance(given, dict) and "ke_ratio" in given
    protocol = data.get("protocol")
    if isinstance(protocol, list):
        protocol = [{**{k: v for k, v in stage_fields(preset, s["kind"]).items()
                        if not (own_ke_ratio and k == "ke_ratio")}, **s}
                    if isinstance(s, dict) and s.get("kind") in ("compress", "unload") else s for s in protocol]
    return {**data, "numerics": filled, **({"protocol": protocol} if protocol is not None else {})}
