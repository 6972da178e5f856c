"""The run specification: one JSON document, declared once here and used by the CLI and the engine.

Units are SI throughout (m, s, kg, N, Pa). Every field has a description with its unit and default;
``fibredem schema`` prints the JSON Schema. Bad values are refused with the field, the value and the
allowed range (pydantic's ValidationError names the field path); every number must be finite; a check
across fields (a fibre too long for the box, a wall across a periodic axis, a stage without the walls
it needs) names the field to change, and ``field_errors`` places it there for the CLI and the API.

A number is a JSON number and a switch is true or false, as the schema says: ``"60"`` or ``true`` for a
fibre count, ``"no"`` or ``0`` for a switch, are refused at the field rather than read as 60, 1 and false
(pydantic's lax mode reads them so). A number with nothing after its point (``1e6``, ``60.0``, what
Python's json writes for a float) is a whole number, so an integer field takes it, as JSON Schema's
"integer" does; so does a numpy integer, and a switch a numpy bool.
"""
import difflib
import functools
import json
import math
import re
import types
from typing import Annotated, Literal, Union, get_args, get_origin

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, StrictBool, model_validator

from .presets import PRESETS, apply_preset
from .scene import Box, FibreMaterial, Scene, Wall


#: The spec's number and switch types (see the module docstring): every field of a spec uses these.
#: pydantic's strict mode refuses text and true/false for a number (a float takes an integer) and
#: anything but true/false for a switch, and keeps each field's bounds in the JSON Schema;
#: ``_Strict`` first turns a whole float, a numpy integer and a numpy bool into what they stand for.
Float = Annotated[float, Strict()]
Int = Annotated[int, Strict()]
Bool = StrictBool

Vector = Annotated[list[Float], Field(min_length=3, max_length=3)]


@functools.cache
def _exact_fields(model):
    """{field name: (int or bool, whether a list of them)} of a model's Int and Bool fields."""
    kinds = {name: _exact_kind(field.annotation) for name, field in model.model_fields.items()}
    return {name: kind for name, kind in kinds.items() if kind is not None}


def _exact_kind(annotation):
    """(int or bool, whether a list of them) where an annotation takes an integer or a switch (or null)."""
    origin, args = get_origin(annotation), get_args(annotation)
    if annotation is int or annotation is bool:
        return annotation, False
    if origin is Annotated:
        return _exact_kind(args[0])
    if origin is Union or origin is types.UnionType:
        kinds = {_exact_kind(a) for a in args if a is not type(None)}
        return kinds.pop() if len(kinds) == 1 else None
    if origin is list:
        kind = _exact_kind(args[0])
        return (kind[0], True) if kind is not None and not kind[1] else None
    return None


def _as_exact(value, kind):
    """``value`` as a Python int or bool where it is one written otherwise: a whole number with a
    point (1e6, 60.0: what Python's json writes for a float; JSON Schema's "integer" takes it), a
    numpy integer or numpy bool. Else ``value`` itself, for strict mode to judge."""
    if kind is int and ((type(value) is float and value.is_integer()) or isinstance(value, np.integer)):
        return int(value)
    if kind is bool and isinstance(value, np.bool_):
        return bool(value)
    return value


class _Strict(BaseModel):
    # Every number of a spec is finite: JSON as Python and pydantic read it takes NaN and Infinity,
    # which a bound such as gt=0 lets through (inf) or cannot order (nan), and a NaN gravity or an
    # infinite target pressure is a run that fails hours on, or never ends, rather than a clear 422.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _exact_numbers(cls, data):
        if not isinstance(data, dict):
            return data
        fixed = None
        for name, (kind, many) in _exact_fields(cls).items():
            value = data.get(name)
            if many and isinstance(value, list):
                exact = [_as_exact(v, kind) for v in value]
                changed = any(e is not v for e, v in zip(exact, value))
            else:
                exact = _as_exact(value, kind)
                changed = exact is not value
            if changed:
                fixed = dict(data) if fixed is None else fixed
                fixed[name] = exact
        return data if fixed is None else fixed


class MaterialSpec(_Strict):
    """Fibre material; defaults are the thesis' typical inputs."""

    diameter: Float = Field(18e-6, gt=0, le=1e-3, description="sphere (fibre) diameter D, m")
    density: Float = Field(1000.0, gt=0, le=1e5, description="particle density, kg/m^3")
    contact_modulus: Float = Field(1.0e9, gt=0, le=1e12, description="E_c, contact Young's modulus, Pa")
    bond_modulus: Float = Field(4.0e9, gt=0, le=1e12, description="E_b, bond Young's modulus, Pa")
    poisson_ratio: Float = Field(0.3, ge=0, lt=0.5, description="nu; bond shear modulus E_b / (2 (1 + nu))")
    friction: Float = Field(0.3, ge=0, le=10, description="fibre-fibre friction coefficient mu")
    restitution: Float = Field(1.0, gt=0, le=1, description="fibre-fibre coefficient of restitution")
    bond_damping_ratio: Float = Field(0.0, ge=0, le=10, description="damping ratio of the bond dashpots")


class WallSpec(_Strict):
    origin: Vector = Field([0.0, 0.0, 0.0], description="a point of the plane, m")
    normal: Vector = Field([0.0, 0.0, 1.0], description="unit normal into the domain")
    velocity: Vector = Field([0.0, 0.0, 0.0], description="prescribed velocity, m/s")
    modulus: Float = Field(10.0e9, gt=0, le=1e13, description="E_w, wall Young's modulus, Pa")
    poisson_ratio: Float = Field(0.3, ge=0, lt=0.5)
    friction: Float = Field(0.3, ge=0, le=10, description="sphere-wall friction coefficient")
    restitution: Float = Field(1.0, gt=0, le=1, description="sphere-wall coefficient of restitution")

    @property
    def unit_normal(self):
        """``normal`` scaled to length 1 (a spec may give it at any length)."""
        norm = math.sqrt(sum(c * c for c in self.normal))
        return tuple(c / norm for c in self.normal)

    def distance_of(self, points):
        """Signed distance (m) of each of the (n, 3) ``points`` from the plane, positive in the domain."""
        return (np.asarray(points, dtype=float) - np.asarray(self.origin, dtype=float)) @ np.asarray(self.unit_normal)

    @model_validator(mode="after")
    def _normal_not_zero(self):
        if not any(self.normal):
            raise ValueError("normal: must not be the zero vector")
        return self


class BoxSpec(_Strict):
    length: Vector = Field([1e-3, 1e-3, 1e-3], description="box edge lengths, m")
    periodic: Annotated[list[Bool], Field(min_length=3, max_length=3)] = Field(
        [True, True, False], description="periodic axes (x, y, z)")

    @model_validator(mode="after")
    def _positive(self):
        for k, v in enumerate(self.length):
            if not v > 0:
                raise ValueError(f"length.{k}: must be > 0 m")
        return self


class SphereConstraint(_Strict):
    """Constraint or load on spheres of one fibre (indices along the fibre, from 0)."""

    spheres: list[Annotated[Int, Field(ge=0)]] = Field(description="indices along the fibre")
    clamp: Bool = Field(False, description="fix position and rotation")
    velocity: Vector | None = Field(None, description="prescribed velocity, m/s (translation then fixed)")
    angular_velocity: Vector | None = Field(None, description="prescribed angular velocity, rad/s")
    force: Vector | None = Field(None, description="applied force, N")
    torque: Vector | None = Field(None, description="applied torque, N m")


class ExplicitFibre(_Strict):
    centres: list[Vector] = Field(min_length=1, description="sphere centres, m, consecutive spheres bonded")
    velocity: Vector = Field([0.0, 0.0, 0.0], description="initial velocity of every sphere, m/s")
    constraints: list[SphereConstraint] = Field([], description="per-sphere constraints and loads")

    @model_validator(mode="after")
    def _indices_in_range(self):
        n = len(self.centres)
        for c in self.constraints:
            for s in c.spheres:
                if s >= n:
                    raise ValueError(f"constraints: sphere index {s} is out of range: the fibre has {n} spheres")
        return self


class ExplicitNetwork(_Strict):
    kind: Literal["explicit"] = "explicit"
    fibres: list[ExplicitFibre] = Field(min_length=1)

    def all_centres(self):
        """Every sphere centre, fibre after fibre, as an (n, 3) array, m."""
        return np.concatenate([np.asarray(f.centres, dtype=float) for f in self.fibres])

    def sphere_field(self, k):
        """The field that holds sphere k of all_centres(): ``network.fibres.F.centres.S``."""
        ends = np.cumsum([len(f.centres) for f in self.fibres])
        fibre = int(np.searchsorted(ends, k, side="right"))
        return f"network.fibres.{fibre}.centres.{k - (int(ends[fibre - 1]) if fibre else 0)}"


class _Length(_Strict):
    min: Float = Field(36e-6, gt=0, description="shortest fibre kept, m: a draw below is drawn again")
    max: Float = Field(10e-3, gt=0, description="longest fibre kept, m: a draw above is drawn again")

    @model_validator(mode="after")
    def _min_not_above_max(self):
        if self.min > self.max:
            raise ValueError(f"min: {self.min:g} m is above max = {self.max:g} m")
        return self


def _range_holds_the_distribution(length):
    """A normal or lognormal whose [min, max] keeps under MIN_LENGTH_FRACTION_IN_RANGE of it is refused:
    its draws would be set by the range, not the distribution (engine.network.draw_lengths)."""
    from .network import MIN_LENGTH_FRACTION_IN_RANGE, length_fraction_in_range

    fraction = length_fraction_in_range(length)
    if not fraction >= MIN_LENGTH_FRACTION_IN_RANGE:
        raise ValueError(f"only {fraction:.3g} of this {length.kind} distribution (mean {length.mean:g} m, std "
                         f"{length.std:g} m) lies within [min, max] = [{length.min:g}, {length.max:g}] m, "
                         f"where its draws are kept; at least {MIN_LENGTH_FRACTION_IN_RANGE:g} must")
    return length


class FixedLength(_Strict):
    kind: Literal["fixed"] = "fixed"
    value: Float = Field(0.36e-3, gt=0, le=0.1, description="fibre length, m")


class NormalLength(_Length):
    kind: Literal["normal"] = "normal"
    mean: Float = Field(gt=0, le=0.1, description="mean fibre length, m")
    std: Float = Field(ge=0, description="standard deviation, m")

    @model_validator(mode="after")
    def _range(self):
        return _range_holds_the_distribution(self)


class LognormalLength(_Length):
    kind: Literal["lognormal"] = "lognormal"
    mean: Float = Field(gt=0, le=0.1, description="mean of the length (not of its log), m")
    std: Float = Field(ge=0, description="standard deviation of the length, m")

    @model_validator(mode="after")
    def _range(self):
        return _range_holds_the_distribution(self)


class TableLength(_Length):
    kind: Literal["table"] = "table"
    lengths: list[Annotated[Float, Field(gt=0, le=0.1)]] = Field(min_length=1, description="m")
    weights: list[Annotated[Float, Field(ge=0)]] = Field(min_length=1, description="relative frequency")

    @model_validator(mode="after")
    def _match(self):
        if len(self.lengths) != len(self.weights):
            raise ValueError(f"weights: {len(self.weights)} entries for the {len(self.lengths)} lengths; give "
                             f"one weight per length")
        if sum(self.weights) <= 0:
            raise ValueError("weights: must not all be zero (they are the lengths' relative frequencies)")
        if not self.kept_lengths:
            raise ValueError(f"lengths: no entry lies within [min, max] = [{self.min:g}, {self.max:g}] m, the "
                             f"lengths a draw keeps")
        if sum(self.kept_weights) <= 0:
            raise ValueError(f"weights: the entries within [min, max] = [{self.min:g}, {self.max:g}] m all "
                             f"weigh zero")
        return self

    @property
    def kept_lengths(self):
        """The entries within [min, max]: the lengths a draw can give (engine.network.draw_lengths)."""
        return [length for length in self.lengths if self.min <= length <= self.max]

    @property
    def kept_weights(self):
        """The weights of kept_lengths, in the same order."""
        return [w for length, w in zip(self.lengths, self.weights) if self.min <= length <= self.max]


class ShapeSpec(_Strict):
    curl: Float = Field(0.0, ge=0, le=0.5, description="spread of the turn per segment, rad (0: straight)")
    kink_probability: Float = Field(0.0, ge=0, le=1, description="chance of a kink at each inner sphere")
    kink_angle: Float = Field(0.5, ge=0, le=math.pi / 2, description="turn at a kink, rad")


class PlanarOrientation(_Strict):
    kind: Literal["planar"] = "planar"
    tilt: Float = Field(0.1, ge=0, le=math.pi / 2,
                        description="spread (std) of the out-of-plane angle, rad")


class IsotropicOrientation(_Strict):
    kind: Literal["isotropic"] = "isotropic"


class FibresSpec(_Strict):
    count: Int = Field(100, ge=1, le=1_000_000, description="number of fibres")
    length: Union[FixedLength, NormalLength, LognormalLength, TableLength] = Field(
        FixedLength(), discriminator="kind", description="fibre length (distribution), m")
    shape: ShapeSpec = ShapeSpec()
    orientation: Union[PlanarOrientation, IsotropicOrientation] = Field(
        PlanarOrientation(), discriminator="kind")


class GeneratedNetwork(_Strict):
    """Random fibres placed without overlap in a dilute layer above the bottom wall (then a deposit
    stage lets them fall). Bottom wall at z = 0 and a top wall above the layer are added when the spec
    gives no walls."""

    kind: Literal["generated"] = "generated"
    fibres: FibresSpec = FibresSpec()
    spawn_svf: Float = Field(0.03, gt=0, le=0.2, description="SVF of the layer the fibres spawn in")
    clearance: Float = Field(1.05, ge=1.0, le=2.0, description="closest sphere approach at spawn, in D")
    numbering: Literal["placement", "spatial"] = Field(
        "placement",
        description="how the fibres are numbered: 'placement' in the order they were placed (as every "
                    "run before 2026-12-15), 'spatial' along a space-filling curve of their centres, so "
                    "that touching fibres sit near each other in memory: the same network and physics, "
                    "loads summed in another order; on a dense mat of the thesis' size, whose state "
                    "no longer fits the caches, steps were 12-34 % faster before the contact gather's "
                    "change of 2026-12-15 and are about 1 % faster since, within the machine's noise "
                    "(docs/performance.md, 'Numbering gap, remeasured')")


class ResultNetwork(_Strict):
    """The final state of an earlier result file (fibres, bonds with their rest state, velocities,
    walls); the new spec's material, body forces and numerics apply from here on."""

    kind: Literal["result"] = "result"
    path: str = Field(min_length=1, description="path of an earlier fibredem HDF5 result")
    rest_shape: Literal["kept", "current"] = Field(
        "kept",
        description="the fibres' rest shape: 'kept', the earlier run's (a fibre it bent is stressed and "
                    "springs back as far as its contacts let it); 'current', their shape in its final "
                    "state, unstressed: fibres set as they lie, e.g. deposited flexible (a low "
                    "material.bond_modulus, so that they drape onto the mat) and given this spec's stiffer "
                    "material, as a wet-formed web sets when it dries (docs/validation.md)")


#: The most steps one stage may take, given as steps or as a simulated time (time / dt).
MAX_STAGE_STEPS = 10**10


def check_stage_times(protocol, dt, max_time_s=None):
    """Raise ValueError, placed at the field, for the first stage whose simulated time is more than
    MAX_STAGE_STEPS steps of ``dt`` (s): the cap its steps have. The spec applies it where dt is given;
    the runner where dt is automatic, once the simulation has computed it (before any compiling).

    With ``max_time_s`` (a server's limit, service.settings.max_simulated_time_s) a run or hold stage
    is also refused above that much simulated time, whether given as ``time`` or as ``steps`` x dt.
    ``dt`` None (automatic, not known yet): only the checks that need no dt."""
    for k, stage in enumerate(protocol):
        t = getattr(stage, "time", None)
        if t is not None and dt is not None and t / dt > MAX_STAGE_STEPS:
            raise ValueError(f"protocol.{k}.time: {t:g} s is {t / dt:.3g} steps of dt = {dt:.3g} s, above the "
                             f"{MAX_STAGE_STEPS:.0e} steps a stage may take; at most {MAX_STAGE_STEPS * dt:.3g} s")
        if max_time_s is None:
            continue
        if t is not None and t > max_time_s:
            raise ValueError(f"protocol.{k}.time: {t:g} s of simulated time is above this server's limit of "
                             f"{max_time_s:g} s")
        steps = getattr(stage, "steps", None)
        if steps is not None and dt is not None and steps * dt > max_time_s:
            raise ValueError(f"protocol.{k}.steps: {steps} steps of dt = {dt:.3g} s are {steps * dt:.6g} s of "
                             f"simulated time, above this server's limit of {max_time_s:g} s; at most "
                             f"{int(max_time_s / dt)} steps")


class _Steps(_Strict):
    steps: Int | None = Field(None, ge=1, le=MAX_STAGE_STEPS, description="number of steps")
    time: Float | None = Field(None, gt=0, description=f"simulated time, s (instead of steps); at most "
                               f"{MAX_STAGE_STEPS:.0e} x dt")

    @model_validator(mode="after")
    def _one_of(self):
        if (self.steps is None) == (self.time is None):
            raise ValueError("give exactly one of steps or time")
        return self


class RunStage(_Steps):
    """Plain dynamics under the spec's body forces, walls as they are."""

    kind: Literal["run"] = "run"


class HoldStage(_Steps):
    """Walls fixed, quasi-static damping on, for a given time."""

    kind: Literal["hold"] = "hold"


class RelaxStage(_Strict):
    """Run until quasi-static (numerics.quasi_static) or max_steps."""

    kind: Literal["relax"] = "relax"
    max_steps: Int = Field(1_000_000, ge=1, le=MAX_STAGE_STEPS)


class DepositStage(_Strict):
    """Fibres fall at a terminal speed (a carrier force m fall_speed / fall_damping_time against a drag
    m / fall_damping_time) and lose the carrier force once they touch the bottom wall or a landed
    fibre; then the network settles under the spec's gravity (engine.protocol)."""

    kind: Literal["deposit"] = "deposit"
    fall_speed: Float = Field(1.0, gt=0, le=20, description="terminal speed of falling fibres, m/s")
    fall_damping_time: Float = Field(2e-5, gt=0, le=1, description="drag time constant while falling, s")
    max_steps: Int = Field(5_000_000, ge=1, le=MAX_STAGE_STEPS, description="cap on each of fall and settle")


#: The speed-up fields of compress and unload stages (engine.protocol.move_speed), declared once.
_SPEED_UP = Field(
    None, gt=0, le=1, description="null: the wall moves at wall_speed throughout. A number I: where "
    "the top pressure P allows, each move goes faster than wall_speed, at the speed whose inertial "
    "number (v / gap) D sqrt(rho / P) (P at the move's start, rho with mass scaling) is I, up to "
    "max_wall_speed; wall_speed stays the floor where P is low (engine.protocol, docs/performance.md)")
_MAX_WALL_SPEED = Field(0.5, gt=0, le=50, description="cap on a sped-up wall, m/s (with "
                        "speed_up_to_inertial_number; at least wall_speed)")


#: The light-load speed of compress and unload stages (engine.protocol.wall_move_speed), declared once.
_LOW_PRESSURE_WALL_SPEED = Field(
    None, gt=0, le=50, description="null: no special case. A speed, m/s: each move that starts with "
    "the top pressure below low_pressure goes at this speed instead of wall_speed and the speed-up "
    "(the sparse top of a deep mat, where a few standing fibres carry the wall at about the mat's own "
    "weight). Not free: 1/16 and 1/8 m/s there put the thesis-like study's loading 4.7 and 6.8 % off "
    "in pressure, so no preset sets it (engine.protocol, docs/performance.md)")
_LOW_PRESSURE = Field(10.0, gt=0, le=1e9, description="top pressure, Pa, below which a move goes at "
                      "low_pressure_wall_speed (with that field set)")


#: A compress or unload stage's own relaxation threshold, declared once.
_STAGE_KE_RATIO = Field(
    None, gt=0, le=10, description="this stage's relaxations end below this kinetic / elastic energy "
    "instead of numerics.quasi_static.ke_ratio (null: that one). The loading curve is read off the "
    "compression's relaxed states, the unloaded SVF off the unloading's: a preset can relax one more "
    "strictly than the other (engine.presets, docs/performance.md)")


def _check_speed_cap(stage):
    if stage.speed_up_to_inertial_number is not None and stage.max_wall_speed < stage.wall_speed:
        raise ValueError(f"max_wall_speed: {stage.max_wall_speed:g} m/s is below wall_speed = "
                         f"{stage.wall_speed:g} m/s; it caps the sped-up wall, so it must be at least that")
    return stage


class CompressStage(_Strict):
    """Top wall down in increments of strain_increment x the gap at the stage start, at wall_speed,
    relaxing to quasi-static after each; stops at exactly one target."""

    kind: Literal["compress"] = "compress"
    target_svf: Float | None = Field(None, gt=0, lt=1, description="stop at this SVF")
    target_strain: Float | None = Field(None, gt=0, lt=1, description="stop at this engineering strain")
    target_pressure: Float | None = Field(None, gt=0, description="stop when the mean pressure reaches, Pa")
    target_pressure_tolerance: Float | None = Field(
        None, gt=0, le=10, description="null: every step is strain_increment, and the last row may land "
        "far above target_pressure (a stiff mat multiplies its pressure by 10-1000 in one 2 % step). A "
        "fraction f: a step that the local power law of the last two rows predicts to overshoot the "
        "target by more than f is shortened to land on it (not below the stage's smallest step); "
        "the rows before are unchanged (engine.protocol)")
    strain_increment: Float = Field(0.02, gt=0, le=0.5, description="wall step / initial gap")
    wall_speed: Float = Field(0.0625, gt=0, le=50, description="top wall speed during a step, m/s; at "
                              "the default halving it moves the pressure at a given SVF by < 5 % (3.0 % "
                              "max on the thesis-like mat, docs/validation.md); 0.5 m/s is 1.7x cheaper "
                              "but 54 % off in pressure at matched SVF (docs/performance.md)")
    speed_up_to_inertial_number: Float | None = _SPEED_UP
    max_wall_speed: Float = _MAX_WALL_SPEED
    low_pressure_wall_speed: Float | None = _LOW_PRESSURE_WALL_SPEED
    low_pressure: Float = _LOW_PRESSURE
    ke_ratio: Float | None = _STAGE_KE_RATIO
    max_svf: Float = Field(0.6, gt=0, lt=1, description="never compress beyond this SVF")
    max_increments: Int = Field(1000, ge=1, le=100_000)

    @model_validator(mode="after")
    def _one_target(self):
        given = [t for t in (self.target_svf, self.target_strain, self.target_pressure) if t is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of target_svf, target_strain, target_pressure")
        if self.target_svf is not None and self.target_svf > self.max_svf:
            raise ValueError(f"target_svf: {self.target_svf:g} is above max_svf = {self.max_svf:g}, which the "
                             f"compression never passes")
        return _check_speed_cap(self)


class UnloadStage(_Strict):
    """Top wall up in increments until it loses contact with the network, or to a target."""

    kind: Literal["unload"] = "unload"
    target_svf: Float | None = Field(None, gt=0, lt=1, description="stop at this SVF")
    target_pressure: Float | None = Field(None, ge=0, description="stop when the top pressure falls to, Pa")
    strain_increment: Float = Field(0.02, gt=0, le=0.5, description="wall step / gap at the stage start")
    wall_speed: Float = Field(0.0625, gt=0, le=50, description="top wall speed during a step, m/s (the "
                              "compression's default, for the same reason)")
    speed_up_to_inertial_number: Float | None = _SPEED_UP
    max_wall_speed: Float = _MAX_WALL_SPEED
    low_pressure_wall_speed: Float | None = _LOW_PRESSURE_WALL_SPEED
    low_pressure: Float = _LOW_PRESSURE
    ke_ratio: Float | None = _STAGE_KE_RATIO
    max_increments: Int = Field(1000, ge=1, le=100_000)

    @model_validator(mode="after")
    def _speed_cap(self):
        return _check_speed_cap(self)


Stage = Annotated[Union[DepositStage, RelaxStage, CompressStage, UnloadStage, HoldStage, RunStage],
                  Field(discriminator="kind")]


#: The rest test tells a resting mat from a falling one only where every sphere's rest speed is well
#: below the speed g tau at which the quasi-static drag lets a fibre fall: the demo mat (g tau = 4 mm/s)
#: read as at rest at 5 and 2 mm/s while bouncing off its wall (0.17 and 2.8 fibre contacts per fibre
#: after unloading against 3.8 at 1 mm/s, measured 2026-12-14). ``Spec.advisories`` warns above this.
REST_SPEED_PER_TERMINAL_SPEED = 0.25


class QuasiStaticSpec(_Strict):
    """When a relaxation counts as quasi-static (see engine.protocol)."""

    ke_ratio: Float = Field(0.1, gt=0, le=10, description="kinetic / elastic energy below this")
    rest_speed: Float = Field(1e-3, ge=0, description="or KE below that of every sphere moving at this "
                              "speed at real density (mass scaling leaves KE unchanged), m/s (well below "
                              "wall speeds: inertia is negligible)")
    pressure_tolerance: Float = Field(0.1, gt=0, le=10, description="relative top/bottom pressure mismatch")
    pressure_floor: Float = Field(5.0, ge=0, description="absolute pressure mismatch allowed, Pa")
    weight_tolerance: Float | None = Field(
        None, gt=0, le=1, description="null: the pressure test allows pressure_floor. A fraction f: it "
        "allows f x the network's weight per area w instead, and an unconfined relaxation needs the "
        "bottom wall to carry w within f, as at the end of a deposit. For mats whose weight is "
        "below pressure_floor: there a mat bouncing off its walls (slow enough for the kinetic test when "
        "rest_speed is above the terminal speed g x damping_time) passes the pressure test. The runs "
        "recorded in docs/ used null")
    check_every: Int = Field(500, ge=1, le=10**7, description="steps between checks")
    checks_in_a_row: Int = Field(2, ge=1, le=100, description="consecutive passing checks needed")
    max_relax_steps: Int = Field(200_000, ge=1, le=10**9, description="cap per increment")
    damping_time: Float | None = Field(2e-5, gt=0, description="background damping time in quasi-static "
                                       "stages, s (F = -(m/tau) v); null: none")


#: The largest Verlet skin a spec may ask for, in sphere diameters. A mat at SVF 0.1 (the SVF of
#: engine.analysis: a cylinder of length D per sphere) holds 0.127 sphere centres per D^3, so a sphere
#: finds about 1 other within D + skin at the default skin (D / 4) and 14 at 2 D, bonded neighbours
#: included; a skin of a metre, which the spec took before, would list every pair of the scene.
MAX_SKIN_PER_DIAMETER = 2.0
#: The longest box edge, in sphere diameters (180 m at D = 18 um). float64 rounds a position to
#: 2.2e-16 of its size: at this limit to 2.8e-14 m, 0.4 % of the 7.2e-12 m Hertz overlap that carries
#: one sphere's weight at the thesis' defaults. A box of 1e300 m was accepted and its fibres, their
#: spheres rounded onto one point, "could not be placed: the spawn layer is too dense" (2026-12-25).
MAX_BOX_DIAMETERS = 1e7


class NumericsSpec(_Strict):
    preset: Literal[tuple(PRESETS)] | None = Field(
        None, description="accurate, balanced or fast (engine.presets, docs/performance.md): fills the "
                          "numerics fields and stage wall speeds this spec does not set; null: none")
    dt: Annotated[Float, Field(gt=0)] | Literal["auto"] = Field(
        "auto", description="time step, s, or 'auto' (safety x critical)")
    safety_factor: Float = Field(0.5, gt=0, le=1, description="auto dt as a fraction of the critical step")
    mass_scaling: Float = Field(1.0, ge=1, le=1e6, description="density x this (dt grows as its square "
                                "root); gravity / this and damping x this keep weights and damping rates")
    skin: Float | None = Field(None, ge=0, description="Verlet skin, m; default half a radius; at most "
                               "2 x material.diameter (MAX_SKIN_PER_DIAMETER)")
    max_spheres: Int = Field(2_000_000, ge=1, description="refuse scenes with more spheres than this")
    max_overlap_ratio: Float = Field(0.1, gt=0, le=1, description="guard: stop when a contact overlap "
                                     "exceeds this x radius")
    chunk_steps: Int = Field(2000, ge=1, le=10**7, description="steps between progress checks; a chunk "
                             "that would run longer than 5 s (engine.protocol.REPORT_EVERY_S) is reported in "
                             "pieces, with the same numbers")
    quasi_static: QuasiStaticSpec = QuasiStaticSpec()


class OutputsSpec(_Strict):
    snapshot_every: Int = Field(5, ge=0, description="position snapshot every this many recorded rows "
                                "(and at each stage end); 0: stage ends only")
    bulk_margin: Float = Field(2.0, ge=0, description="bulk SVF leaves out this many D at each wall")
    plots: Bool = Field(True, description="write PNG plots beside the HDF5 file")


class BodySpec(_Strict):
    gravity: Vector = Field([0.0, 0.0, -9.81], description="m/s^2")
    damping: Float = Field(0.0, ge=0, description="viscous damping gamma, N s/m (F = -gamma v)")
    angular_damping: Float = Field(0.0, ge=0, description="gamma_rot, N m s (T = -gamma_rot w)")


class Spec(_Strict):
    """A fibredem run."""

    material: MaterialSpec = MaterialSpec()
    box: BoxSpec = BoxSpec()
    walls: list[WallSpec] = []
    body: BodySpec = BodySpec()
    network: Union[ExplicitNetwork, GeneratedNetwork, ResultNetwork] = Field(discriminator="kind")
    protocol: list[Stage] = Field(min_length=1)
    numerics: NumericsSpec = NumericsSpec()
    outputs: OutputsSpec = OutputsSpec()
    seed: Int = Field(0, ge=0, le=2**63 - 1, description="random seed")

    @model_validator(mode="before")
    @classmethod
    def _preset(cls, data):
        return apply_preset(data)

    @model_validator(mode="after")
    def _size(self):
        # A check across fields starts its message with the path of the field to change:
        # ``field_errors`` places the error there.
        n = self.sphere_count()
        if n is not None and n > self.numerics.max_spheres:
            raise ValueError(f"network: {n} spheres, above numerics.max_spheres = {self.numerics.max_spheres}")
        skin_limit = MAX_SKIN_PER_DIAMETER * self.material.diameter
        if self.numerics.skin is not None and self.numerics.skin > skin_limit:
            raise ValueError(f"numerics.skin: {self.numerics.skin:g} m is above {MAX_SKIN_PER_DIAMETER:g} x "
                             f"material.diameter = {skin_limit:.4g} m: each sphere lists every sphere within "
                             f"D + skin, a count that grows as the cube of the skin")
        net = self.network
        if net.kind == "generated":
            d = self.material.diameter
            length = net.fibres.length
            if length.kind == "fixed":
                where, longest = "network.fibres.length.value", length.value
            elif length.kind == "table":
                where, longest = "network.fibres.length.lengths", max(length.kept_lengths)
            else:
                where, longest = "network.fibres.length.max", length.max
            if longest / d < 1.5:
                raise ValueError(f"{where}: {longest:.4g} m is shorter than 2 spheres of D = {d:.4g} m")
            span = min(self.box.length[0], self.box.length[1])
            if longest > 0.9 * span:
                drawn = ", the longest a draw can give," if length.kind in ("normal", "lognormal") else ""
                raise ValueError(f"{where}: the longest fibre ({longest:.4g} m{drawn}) must be shorter than "
                                 f"0.9 x the box's smaller side ({span:.4g} m)")
            if not (self.box.periodic[0] and self.box.periodic[1]):
                raise ValueError("box.periodic: a generated network needs a box periodic in x and y")
        return self

    @model_validator(mode="after")
    def _walls_box_and_stages(self):
        """Walls that a periodic axis would cut, stages without the walls they move or load, and a
        deposit without gravity towards its bottom wall are refused here rather than at the stage's
        start (after set-up and compiling) or never (a compression in a box periodic in z moved its
        wall for 11.8 M steps without reaching 100 Pa). A result network brings its own box and walls
        from its file, so only its stages' needs are left to the run."""
        if self.numerics.dt != "auto":
            check_stage_times(self.protocol, self.numerics.dt)
        net = self.network
        if net.kind == "result":
            return self
        longest = MAX_BOX_DIAMETERS * self.material.diameter
        for k, edge in enumerate(self.box.length):
            if edge > longest:
                raise ValueError(f"box.length.{k}: {edge:g} m is above {MAX_BOX_DIAMETERS:g} sphere diameters "
                                 f"({longest:g} m at material.diameter = {self.material.diameter:g} m): "
                                 f"positions that far out are rounded coarser than the contacts' overlaps")
        axes = "xyz"
        for k, wall in enumerate(self.walls):
            for axis in range(3):
                if self.box.periodic[axis] and abs(wall.unit_normal[axis]) > 1e-9:
                    raise ValueError(f"walls.{k}.normal: {wall.normal} has a component along {axes[axis]}, "
                                     f"which box.periodic makes periodic: a plane wall cannot cut a periodic axis")
        if net.kind == "explicit" and self.walls:
            # A sphere that starts behind a wall is pushed by the wall's whole modulus at once: the run
            # stopped at step 0 on the stability guard, whose words (a time step above the stable limit)
            # point elsewhere.
            centres = net.all_centres()
            for k, wall in enumerate(self.walls):
                side = wall.distance_of(centres)
                if side.min() < 0.0:
                    first = int(np.argmin(side >= 0.0))
                    raise ValueError(f"{net.sphere_field(first)}: the centre is behind walls.{k}, "
                                     f"{-side[first]:.3g} m on the far side of its plane (its normal points "
                                     f"into the domain)")
        if net.kind == "generated" and self.box.periodic[2]:
            raise ValueError("box.periodic: a generated network lies between a bottom and a top wall, "
                             "so z must not be periodic")
        walled = [k for k, stage in enumerate(self.protocol) if stage.kind in ("deposit", "compress", "unload")]
        if walled and (self.walls or net.kind == "explicit"):    # (a generated network's default walls fit)
            # As engine.protocol.Geometry finds them: a unit normal within 0.999 of +z or of -z.
            along_z = [w.unit_normal[2] for w in self.walls]
            bottom, top = any(z > 0.999 for z in along_z), any(z < -0.999 for z in along_z)
            if not (bottom and top):
                k = walled[0]
                raise ValueError(f"walls: protocol.{k} ({self.protocol[k].kind}) needs a bottom wall (normal "
                                 f"+z) and a top wall (normal -z); the walls given have "
                                 f"{'a' if bottom else 'no'} bottom and {'a' if top else 'no'} top wall")
        deposits = [k for k, stage in enumerate(self.protocol) if stage.kind == "deposit"]
        if deposits and not self.body.gravity[2] < 0.0:
            raise ValueError(f"body.gravity: protocol.{deposits[0]} (deposit) settles the fibres under gravity "
                             f"onto the bottom wall, so its z component must be negative")
        return self

    def advisories(self):
        """Settings that are valid but likely to give a wrong answer, each one sentence naming the fields,
        their values and the fix. ``fibredem validate`` and ``run`` print them, ``POST /jobs`` returns
        them, and the run's summary keeps them (``advisories``). A spec is never refused for one."""
        out = []
        q = self.numerics.quasi_static
        g = math.sqrt(sum(x * x for x in self.body.gravity))
        relaxes = any(s.kind in ("compress", "unload", "relax") for s in self.protocol)
        if relaxes and q.damping_time and g > 0 and q.weight_tolerance is None:
            # Under the drag F = -(m / tau) v a fibre falls at g tau (mass scaling s keeps weights and the
            # drag rate, so in the sim at g tau / s, which the rest test reads as g tau / sqrt(s)).
            terminal = g * q.damping_time / math.sqrt(self.numerics.mass_scaling)
            limit = REST_SPEED_PER_TERMINAL_SPEED * terminal
            if q.rest_speed > limit:
                out.append(
                    f"numerics.quasi_static.rest_speed = {q.rest_speed:g} m/s is above {limit:.3g} m/s, a "
                    f"quarter of the speed at which a fibre falls under the quasi-static drag (|g| x "
                    f"damping_time = {terminal:.3g} m/s): a mat still falling or bouncing off the bottom "
                    f"wall passes the rest test and its rows are recorded as quasi-static (engine.protocol). "
                    f"Set rest_speed to at most {limit:.3g} m/s, or set numerics.quasi_static."
                    f"weight_tolerance (e.g. 0.05)")
        if self.network.kind == "explicit":
            out += self._starting_overlap_advice()
        return out

    def _starting_overlap_advice(self):
        """Explicit spheres that start overlapping another sphere they are not bonded to, or a wall, by
        more than numerics.max_overlap_ratio x radius (the overlap guard's limit). Advice, not a refusal:
        the first steps push them apart with the contact's whole stiffness, which a run may or may not
        survive (two crossing fibres of the cantilever's: at 0.5 x radius the run went on, at 1 x radius
        it stopped on the guard at step 13; 2026-12-21)."""
        from scipy.spatial import cKDTree

        net = self.network
        centres = net.all_centres()
        fibre_of = np.repeat(np.arange(len(net.fibres)), [len(f.centres) for f in net.fibres])
        radius = 0.5 * self.material.diameter
        limit = self.numerics.max_overlap_ratio
        where = net.sphere_field

        out = []
        # A periodic axis wraps (cKDTree's boxsize); a closed one is given a period too wide to wrap.
        box = np.asarray(self.box.length, dtype=float)
        low = centres.min(axis=0)
        span = centres.max(axis=0) - low
        period = np.where(self.box.periodic, box, span + 8.0 * radius + 1.0)
        shifted = np.where(self.box.periodic, np.mod(centres, box), centres - low)
        tree = cKDTree(np.mod(shifted, period), boxsize=period)
        pairs = tree.query_pairs(2.0 * radius * (1.0 - 0.5 * limit), output_type="ndarray")
        bonded = (fibre_of[pairs[:, 0]] == fibre_of[pairs[:, 1]]) & (np.abs(pairs[:, 0] - pairs[:, 1]) == 1)
        pairs = pairs[~bonded]
        if len(pairs):
            gaps = centres[pairs[:, 1]] - centres[pairs[:, 0]]
            gaps -= np.where(self.box.periodic, box * np.round(gaps / box), 0.0)
            ratios = (2.0 * radius - np.linalg.norm(gaps, axis=1)) / radius
            worst = int(np.argmax(ratios))
            i, j = sorted(pairs[worst])
            more = f", and {len(pairs) - 1} more pair{'s' if len(pairs) > 2 else ''}" if len(pairs) > 1 else ""
            out.append(f"{where(i)} and {where(j)} start overlapping by {ratios[worst]:.3g} x radius, above "
                       f"numerics.max_overlap_ratio = {limit:g}{more}: the first steps push them apart with "
                       f"their contact's whole stiffness, and a run can stop there on the overlap guard. "
                       f"Move them apart (centres at least {2.0 * radius * (1.0 - 0.5 * limit):.3g} m apart)")
        for w, wall in enumerate(self.walls):
            ratios = (radius - wall.distance_of(centres)) / radius
            over = np.flatnonzero(ratios > limit)
            if len(over):
                k = int(over[np.argmax(ratios[over])])
                more = f", and {len(over) - 1} more sphere{'s' if len(over) > 2 else ''}" if len(over) > 1 else ""
                out.append(f"{where(k)} starts overlapping walls.{w} by {ratios[k]:.3g} x radius, above "
                           f"numerics.max_overlap_ratio = {limit:g}{more}: the wall pushes it out with its "
                           f"whole modulus at the first step. Move it at least "
                           f"{radius * (1.0 - limit):.3g} m in front of the wall's plane")
        return out

    def sphere_count(self):
        """Spheres of the network; for a length distribution the expected count of its draws
        (engine.network.mean_spheres_per_fibre; the drawn network is checked against numerics.max_spheres
        again when it is built); None for a result file."""
        from .network import mean_spheres_per_fibre

        net = self.network
        if net.kind == "explicit":
            return sum(len(f.centres) for f in net.fibres)
        if net.kind == "generated":
            return int(round(net.fibres.count * mean_spheres_per_fibre(net.fibres.length, self.material.diameter)))
        return None


def _material(spec):
    m = spec.material
    return FibreMaterial(m.density * spec.numerics.mass_scaling, m.contact_modulus, m.bond_modulus,
                         m.poisson_ratio, m.friction, m.restitution, m.bond_damping_ratio)


def _walls(spec):
    return [Wall(tuple(w.origin), tuple(w.normal), tuple(w.velocity), w.modulus, w.poisson_ratio,
                 w.friction, w.restitution) for w in spec.walls]


def _body(spec):
    scale = spec.numerics.mass_scaling
    return dict(gravity=tuple(g / scale for g in spec.body.gravity), damping=spec.body.damping * scale,
                angular_damping=spec.body.angular_damping * scale)


def build_scene(spec: Spec) -> Scene:
    """The engine scene a spec describes (for a ``result`` network: the earlier run's spheres and
    bonds; ``engine.runner`` then loads that run's final state into the simulation)."""
    kind = spec.network.kind
    if kind == "explicit":
        return _explicit_scene(spec)
    if kind == "generated":
        return _generated_scene(spec)
    return _result_scene(spec)


def _generated_scene(spec):
    from .network import draw_lengths, place_fibres, spatial_order, spheres_per_fibre

    net = spec.network
    d = spec.material.diameter
    rng = np.random.default_rng(spec.seed)
    counts = spheres_per_fibre(draw_lengths(net.fibres.length, net.fibres.count, rng), d)
    if counts.sum() > spec.numerics.max_spheres:
        raise ValueError(f"network: the drawn fibres have {counts.sum()} spheres, above "
                         f"numerics.max_spheres = {spec.numerics.max_spheres}")
    lx, ly = spec.box.length[0], spec.box.length[1]
    volume = float(counts.sum()) * math.pi * (0.5 * d) ** 2 * d
    height = volume / (lx * ly * net.spawn_svf)
    if net.fibres.orientation.kind == "isotropic":
        height = max(height, 1.1 * d * float(counts.max()))
    z_min = 0.5 * d * net.clearance + 0.5 * d
    z_max = z_min + max(height, 2.0 * d)
    fibres = place_fibres(counts, d, (lx, ly), z_min, z_max, net.fibres.orientation, net.fibres.shape, rng,
                          clearance=net.clearance)
    if net.numbering == "spatial":
        fibres = [fibres[k] for k in spatial_order(fibres, (lx, ly))]
    walls = _walls(spec)
    if not walls:
        walls = [Wall(origin=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0)),
                 Wall(origin=(0.0, 0.0, z_max + d), normal=(0.0, 0.0, -1.0))]
    box_z = max(spec.box.length[2], z_max + 2.0 * d)
    return Scene.from_fibres(fibres, diameter=d, material=_material(spec),
                             box=Box((lx, ly, box_z), tuple(spec.box.periodic)), walls=walls, **_body(spec))


def _result_scene(spec):
    from .results import read_final_state

    state, arrays = read_final_state(spec.network.path)
    position = state["particles/position"]
    n = position.shape[0]
    walls = []
    if "walls/origin" in state:
        defaults = spec.walls or [WallSpec()]
        for w in range(state["walls/origin"].shape[0]):
            ws = defaults[min(w, len(defaults) - 1)]
            walls.append(Wall(tuple(state["walls/origin"][w]), tuple(state["walls/normal"][w]), (0.0, 0.0, 0.0),
                              ws.modulus, ws.poisson_ratio, ws.friction, ws.restitution))
    scene = Scene(position=position.copy(), radius=arrays["radius"], fibre_id=arrays["fibre_id"],
                  index_in_fibre=arrays["index_in_fibre"], bond_pairs=arrays["bond_pairs"],
                  material=_material(spec), box=Box(tuple(arrays["box_length"]), tuple(arrays["periodic"])),
                  walls=walls, **_body(spec))
    scene.velocity = np.zeros((n, 3))
    scene.initial_state = state
    if spec.network.rest_shape == "current":
        _rest_state_of_the_current_shape(state, arrays)
    elif "bonds/length0" in state:
        scene.bond_rest_length = np.array(state["bonds/length0"])
    return scene


def _rest_state_of_the_current_shape(state, arrays):
    """Replace the bond rest state of ``state`` (an earlier result's final state) by the fibres' shape in
    it: the rest frames and lengths ``make_bonds`` takes from the current positions and orientations, so
    that every bond starts unstrained (its relative rotation and its chord in the mid frame are those of
    its rest state: zero bending, twist, shear and stretch). The scene then measures the same rest lengths
    from the same positions, and the stiffnesses k = E A / l_0 follow from them."""
    from .bonds import make_bonds

    if "bonds/i" not in state:
        return
    pairs = np.stack([np.asarray(state["bonds/i"]), np.asarray(state["bonds/j"])], axis=1)
    fresh = make_bonds(pairs, np.asarray(state["particles/position"], dtype=np.float64),
                       np.asarray(state["particles/orientation"], dtype=np.float64), np.zeros((len(pairs), 4)),
                       np.asarray(arrays["box_length"], dtype=np.float64), list(arrays["periodic"]))
    for name in ("rest_qi", "rest_qj", "length0", "image"):
        state[f"bonds/{name}"] = getattr(fresh, name)


def _explicit_scene(spec):
    m = spec.material
    fibres = [np.array(f.centres, dtype=float) for f in spec.network.fibres]
    scene = Scene.from_fibres(
        fibres, diameter=m.diameter, material=_material(spec),
        box=Box(tuple(spec.box.length), tuple(spec.box.periodic)), walls=_walls(spec), **_body(spec))
    scene.velocity = np.concatenate([np.tile(f.velocity, (len(f.centres), 1)) for f in spec.network.fibres])
    offset = 0
    for f in spec.network.fibres:
        for c in f.constraints:
            idx = [offset + s for s in c.spheres]
            if c.clamp:
                scene.clamp(idx)
            if c.velocity is not None:
                scene.prescribe_velocity(idx, c.velocity)
            if c.angular_velocity is not None:
                scene.prescribe_angular_velocity(idx, c.angular_velocity)
            if c.force is not None:
                scene.apply_force(idx, c.force)
            if c.torque is not None:
                scene.apply_torque(idx, c.torque)
        offset += len(f.centres)
    return scene


#: A message that starts with the path of the field it is about ("network.fibres.length.max: ...").
_FIELD_PATH = re.compile(r"^([A-Za-z_]\w*(?:\.\w+)*): (.+)$", re.DOTALL)
#: Inputs longer than this as JSON are not echoed back (the user has them; a network of explicit fibres
#: would fill an error message).
ECHO_LIMIT_CHARS = 2000


def field_errors(errors, document):
    """pydantic's errors of a spec (``ValidationError.errors()``) as a user should read them: a list of
    {"loc", "msg", "type", "input"} with

    * ``loc`` a path into ``document``, the JSON the user wrote: without the tag pydantic adds for a
      union member ("generated", "compress"), which no document holds; and for a check across fields (a
      model validator, whose loc is the model's) the field its message starts with;
    * ``msg`` without pydantic's "Value error, " and without that path;
    * ``input`` the value at loc in the document (None where the spec leaves it to its default, or where
      it is over ``ECHO_LIMIT_CHARS`` as JSON), not the whole model a model validator sees, and with
      non-finite numbers as strings ('nan', 'inf', '-inf'), which JSON cannot carry.
    """
    out = []
    for error in errors:
        msg = error["msg"]
        if error["type"] == "value_error" and msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        msg += _type_hint(error)
        raw_loc = error["loc"]
        if error["type"] == "extra_forbidden" and raw_loc:
            msg += _closest_field(raw_loc)
        if error["type"] in ("union_tag_invalid", "union_tag_not_found"):
            # pydantic places a union's unknown or missing kind at the union; the user wrote (or
            # left out) the kind, which is where a form should point
            discriminator = error.get("ctx", {}).get("discriminator", "").strip("'")
            expected = error.get("ctx", {}).get("expected_tags") or _union_tags(raw_loc)
            if discriminator and expected:
                raw_loc = (*raw_loc, discriminator)
                msg = ("Input should be one of " if error["type"] == "union_tag_invalid"
                       else "Field required: one of ") + expected
        loc, node, found = _document_path(document, raw_loc)
        match = _FIELD_PATH.match(msg)
        if match and found and isinstance(node, dict):
            rest = [int(p) if p.isdigit() else p for p in match.group(1).split(".")]
            if rest[0] in node or (not loc and rest[0] in Spec.model_fields):
                loc, node, found = _document_path(document, loc + rest)
                msg = match.group(2)
        echo = json_safe(node) if found else None
        if echo is not None and len(json.dumps(echo)) > ECHO_LIMIT_CHARS:
            echo = None
        limits = {k: json_safe(v) for k, v in error.get("ctx", {}).items() if k != "error"}
        same = next((e for e in out if e["loc"] == loc), None)
        if same is not None:                # each member of a union refused it: one error, both ways out
            same["msg"] += f"; or {msg[0].lower()}{msg[1:]}"
            continue
        out.append({"loc": loc, "msg": msg, "type": error["type"], "input": echo, **({"ctx": limits} if limits else {})})
    return out


def _annotation_at(loc):
    """The spec's annotation at pydantic's ``loc`` (which names each union member it passes through
    by its tag); None where ``loc`` leads nowhere in the spec's models."""
    annotation = Spec
    try:
        for key in loc:
            members = _union_members(annotation)
            if members:
                annotation = members[key]
            elif isinstance(key, int):
                annotation = get_args(_without_annotations(annotation))[0]
            else:
                annotation = _without_annotations(annotation).model_fields[key].annotation
    except (KeyError, IndexError, AttributeError, TypeError):
        return None
    return annotation


def _union_tags(loc):
    """The tags of the members of the discriminated union at pydantic's ``loc``, quoted as
    pydantic's expected_tags quotes them ("'fixed', 'normal'"); None where there is no such union."""
    members = _union_members(_annotation_at(loc))
    return ", ".join(repr(tag) for tag in members) if members else None


def _closest_field(loc):
    """For an unknown field at pydantic's ``loc``: "; did you mean 'friction'?" where the model it
    stands in has a field of a similar name (difflib's ratio of at least 0.6), "" otherwise."""
    model = _without_annotations(_annotation_at(loc[:-1]))
    if not (isinstance(model, type) and issubclass(model, BaseModel)) or not isinstance(loc[-1], str):
        return ""
    return did_you_mean(loc[-1], model.model_fields)


def closest_name(name, names):
    """The one of ``names`` closest to ``name`` (difflib's ratio of at least 0.6), None where none is
    that close: the guess every misspelt name gets, a spec's field, a request's key or parameter, a
    setting."""
    close = difflib.get_close_matches(name, list(names), n=1, cutoff=0.6)
    return close[0] if close else None


def did_you_mean(name, names):
    """"; did you mean 'friction'?" for ``closest_name``, "" where there is none."""
    close = closest_name(name, names)
    return f"; did you mean {close!r}?" if close else ""


def _without_annotations(annotation):
    """``annotation`` without Annotated's metadata and without an Optional's None."""
    while True:
        origin, args = get_origin(annotation), get_args(annotation)
        if origin is Annotated:
            annotation = args[0]
        elif (origin is Union or origin is types.UnionType) and type(None) in args and len(args) == 2:
            annotation = next(a for a in args if a is not type(None))
        else:
            return annotation


def _union_members(annotation):
    """{kind: model} of a union of models told apart by their ``kind``; {} for any other annotation."""
    annotation = _without_annotations(annotation)
    if get_origin(annotation) not in (Union, types.UnionType):
        return {}
    members = [a for a in get_args(annotation) if a is not type(None)]
    if not all(isinstance(m, type) and issubclass(m, BaseModel) and "kind" in m.model_fields for m in members):
        return {}
    return {get_args(m.model_fields["kind"].annotation)[0]: m for m in members}


def _type_hint(error):
    """What to write instead, for a value of the wrong JSON type (strict mode's int_type, float_type,
    bool_type): text that reads as a number or a switch, true/false for a number, a fraction for an
    integer, a number for a switch. "" otherwise."""
    kind, value = error["type"], error.get("input")
    if kind not in ("int_type", "float_type", "bool_type"):
        return ""
    if isinstance(value, str):
        text = value.strip()
        means = (text.lower() in ("true", "false") if kind == "bool_type"
                 else _reads_as_a_number(text, whole=kind == "int_type"))
        written = text.lower() if kind == "bool_type" else text
        return f": write {written}, not {json.dumps(value)}" if means else ", not text"
    if kind == "bool_type":
        return ": true or false"
    if isinstance(value, bool):
        return f", not {str(value).lower()}"
    if kind == "int_type" and isinstance(value, float):
        return ", not a number with a fractional part" if math.isfinite(value) else f", not {value}"
    return ""


def _reads_as_a_number(text, whole=False):
    try:
        number = float(text)
    except ValueError:
        return False
    return number.is_integer() if whole else math.isfinite(number)


def _document_path(document, loc):
    """(loc without union tags, the value there, whether the document holds it) for pydantic's ``loc``."""
    clean, node, found = [], document, True
    for key in loc:
        if found and isinstance(node, dict):
            if key in node:
                node = node[key]
            elif node.get("kind") == key or _is_member_tag(key):
                continue                    # a union member's tag: pydantic's, not the document's
            else:
                node, found = None, False
        elif found and isinstance(node, list) and isinstance(key, int) and 0 <= key < len(node):
            node = node[key]
        elif found and not isinstance(node, (dict, list)):
            continue                        # past a value: the tags of a union's members ("float")
        else:
            node, found = None, False
        clean.append(key)
    return clean, node, found


def _is_member_tag(key):
    """pydantic's name for a member of a union without a discriminator: a type ("float",
    "literal['auto']") or a model ("FixedLength"); every field of a spec is snake_case."""
    return isinstance(key, str) and ("[" in key or key[:1].isupper() or key in ("float", "int", "str", "bool"))


def json_safe(value):
    """``value`` with every non-finite float as its string ('nan', 'inf', '-inf'): JSON has no such numbers."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value
