"""Numerics presets: settings of the run-time-vs-error study, with the error each was measured at.

``numerics.preset`` in a spec fills the numerics fields (and the ``wall_speed`` of compress and unload
stages) that the spec does not set itself; what the spec sets wins. The result file's ``parameters``
hold the spec after defaults, so the preset's name and every value it filled are recorded.

The numbers come from ``benchmarks/accuracy.py`` (docs/performance.md), rerun on 2026-12-12 after the
deposit settled to rest and the rest test stopped depending on mass scaling: one deposited network of
1,200 spheres (aspect ratio 20) compressed to 10 kPa and unloaded, each setting against a reference
with real density, dt = 0.1 x critical, a 0.1 m/s wall and KE/elastic < 0.01. "SVF at P" is the
largest error of the SVF read at 0.3, 1 and 3 kPa on loading, "unloaded SVF" the error of the SVF at
0.1 kPa on unloading, "P at matched SVF" the pressure error on the loading rows at the reference's wall
gaps above 100 Pa; "x fewer steps" is the reference's steps over the setting's.

Read the pressure errors with the curve's steepness in mind: that network's loading curve rises from
2 Pa to 11 kPa within three wall steps (d ln P / d ln SVF ~ 70), so a 0.1 % shift in SVF is a 7 % change
in pressure, the same numerics perturbed by 1e-12 m differ by 3-34 % in pressure at matched SVF (the
noise floor at these wall speeds), and no setting came within 25 % of the reference there, while the SVF
at a given pressure agrees within 0.5-1.4 %. Mass scaling x1000 and a 2 m/s wall with mass scaling stop
on the overlap guard (the wall drives the heavier spheres into one another), so no preset uses them;
slower walls with mass scaling converge to a state 2.3-3.2 % in SVF from the reference
(docs/performance.md), so the mass-scaled presets keep 0.5 m/s.

``accurate`` was dt = 0.25 x critical at 0.5 m/s until this rerun; on both grids (before and after the
settle fix) the default dt with a 0.25 m/s wall was cheaper and closer to the reference (worst SVF
error 1.19 % and 0.48 % against 1.43 % and 1.14 %), so ``accurate`` is now that.
"""

PRESETS = {
    "accurate": {
        "numerics": {"safety_factor": 0.5, "mass_scaling": 1.0},
        "wall_speed": 0.25,
        "measured": "18x fewer steps than the reference; SVF at 0.3-3 kPa: 0.48 %; unloaded SVF: 0.06 %; "
                    "loading pressure at matched SVF: max 91 %, RMS 64 % (2 rows; noise floor 3-34 %); "
                    "contacts per fibre RMS 2.9 % (benchmarks/accuracy.py, 2026-12-12)",
    },
    "balanced": {
        "numerics": {"safety_factor": 0.5, "mass_scaling": 100.0},
        "wall_speed": 0.5,
        "measured": "145x fewer steps than the reference; SVF at 0.3-3 kPa: 1.4 %; unloaded SVF: 0.88 %; "
                    "loading pressure at matched SVF: max 54 %, RMS 50 % (3 rows; noise floor of this "
                    "setting 3-12 %); contacts per fibre RMS 24 % (benchmarks/accuracy.py, 2026-12-12)",
    },
    "fast": {
        "numerics": {"safety_factor": 0.5, "mass_scaling": 100.0, "quasi_static": {"ke_ratio": 0.3}},
        "wall_speed": 0.5,
        "measured": "144x fewer steps than the reference (no fewer than balanced on that network, whose "
                    "relaxations end on the pressure balance, not the KE ratio); SVF at 0.3-3 kPa: 1.4 %; "
                    "unloaded SVF: 0.90 %; loading pressure at matched SVF: max 55 %, RMS 51 % "
                    "(benchmarks/accuracy.py, 2026-12-12)",
    },
}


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
    protocol = data.get("protocol")
    if isinstance(protocol, list):
        protocol = [dict(s, wall_speed=preset["wall_speed"])
                    if isinstance(s, dict) and s.get("kind") in ("compress", "unload") and "wall_speed" not in s
                    else s for s in protocol]
    return {**data, "numerics": filled, **({"protocol": protocol} if protocol is not None else {})}
