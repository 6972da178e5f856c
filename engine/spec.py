"""The run specification: one JSON document, declared once here and used by the CLI and the engine.

Units are SI throughout (m, s, kg, N, Pa). Every field has a description with its unit and default;
``fibredem schema`` prints the JSON Schema. Bad values are refused with the field, the value and the
allowed range (pydantic's ValidationError names the field path).

This first version covers explicit scenes (fibres given as sphere centres, with per-sphere constraints
and loads) and ``run`` stages; the network generators and the compression protocols extend it.
"""
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .scene import Box, FibreMaterial, Scene, Wall

Vector = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class MaterialSpec(_Strict):
    """Fibre material; defaults are the thesis' typical inputs."""

    diameter: float = Field(18e-6, gt=0, le=1e-3, description="sphere (fibre) diameter D, m")
    density: float = Field(1000.0, gt=0, le=1e5, description="particle density, kg/m^3")
    contact_modulus: float = Field(1.0e9, gt=0, le=1e12, description="E_c, contact Young's modulus, Pa")
    bond_modulus: float = Field(4.0e9, gt=0, le=1e12, description="E_b, bond Young's modulus, Pa")
    poisson_ratio: float = Field(0.3, ge=0, lt=0.5, description="nu; bond shear modulus E_b / (2 (1 + nu))")
    friction: float = Field(0.3, ge=0, le=10, description="fibre-fibre friction coefficient mu")
    restitution: float = Field(1.0, gt=0, le=1, description="fibre-fibre coefficient of restitution")
    bond_damping_ratio: float = Field(0.0, ge=0, le=10, description="damping ratio of the bond dashpots")


class WallSpec(_Strict):
    origin: Vector = Field([0.0, 0.0, 0.0], description="a point of the plane, m")
    normal: Vector = Field([0.0, 0.0, 1.0], description="unit normal into the domain")
    velocity: Vector = Field([0.0, 0.0, 0.0], description="prescribed velocity, m/s")
    modulus: float = Field(10.0e9, gt=0, le=1e13, description="E_w, wall Young's modulus, Pa")
    poisson_ratio: float = Field(0.3, ge=0, lt=0.5)
    friction: float = Field(0.3, ge=0, le=10, description="sphere-wall friction coefficient")
    restitution: float = Field(1.0, gt=0, le=1, description="sphere-wall coefficient of restitution")

    @model_validator(mode="after")
    def _normal_not_zero(self):
        if not any(self.normal):
            raise ValueError("normal must not be the zero vector")
        return self


class BoxSpec(_Strict):
    length: Vector = Field([1e-3, 1e-3, 1e-3], description="box edge lengths, m")
    periodic: Annotated[list[bool], Field(min_length=3, max_length=3)] = Field(
        [True, True, False], description="periodic axes (x, y, z)")

    @model_validator(mode="after")
    def _positive(self):
        for k, v in enumerate(self.length):
            if not v > 0:
                raise ValueError(f"length[{k}] must be > 0 m, got {v}")
        return self


class SphereConstraint(_Strict):
    """Constraint or load on spheres of one fibre (indices along the fibre, from 0)."""

    spheres: list[Annotated[int, Field(ge=0)]] = Field(description="indices along the fibre")
    clamp: bool = Field(False, description="fix position and rotation")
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
                    raise ValueError(f"constraint sphere index {s} is out of range: the fibre has {n} spheres")
        return self


class ExplicitNetwork(_Strict):
    kind: Literal["explicit"] = "explicit"
    fibres: list[ExplicitFibre] = Field(min_length=1)


class RunStage(_Strict):
    kind: Literal["run"] = "run"
    steps: int | None = Field(None, ge=1, le=10**10, description="number of steps")
    time: float | None = Field(None, gt=0, description="simulated time, s (instead of steps)")

    @model_validator(mode="after")
    def _one_of(self):
        if (self.steps is None) == (self.time is None):
            raise ValueError("give exactly one of steps or time")
        return self


class NumericsSpec(_Strict):
    dt: float | Literal["auto"] = Field("auto", description="time step, s, or 'auto' (safety x critical)")
    safety_factor: float = Field(0.5, gt=0, le=1, description="auto dt as a fraction of the critical step")
    skin: float | None = Field(None, ge=0, description="Verlet skin, m; default half a radius")
    max_spheres: int = Field(2_000_000, ge=1, description="refuse scenes with more spheres than this")


class BodySpec(_Strict):
    gravity: Vector = Field([0.0, 0.0, -9.81], description="m/s^2")
    damping: float = Field(0.0, ge=0, description="viscous damping gamma, N s/m (F = -gamma v)")
    angular_damping: float = Field(0.0, ge=0, description="gamma_rot, N m s (T = -gamma_rot w)")


class Spec(_Strict):
    """A fibredem run."""

    material: MaterialSpec = MaterialSpec()
    box: BoxSpec = BoxSpec()
    walls: list[WallSpec] = []
    body: BodySpec = BodySpec()
    network: Union[ExplicitNetwork] = Field(discriminator="kind")
    protocol: list[Annotated[Union[RunStage], Field(discriminator="kind")]] = Field(min_length=1)
    numerics: NumericsSpec = NumericsSpec()
    seed: int = Field(0, ge=0, description="random seed")

    @model_validator(mode="after")
    def _size(self):
        n = sum(len(f.centres) for f in self.network.fibres)
        if n > self.numerics.max_spheres:
            raise ValueError(f"network has {n} spheres, above numerics.max_spheres = {self.numerics.max_spheres}")
        return self


def build_scene(spec: Spec) -> Scene:
    """The engine scene described by an explicit-network spec."""
    m = spec.material
    fibres = [np.array(f.centres, dtype=float) for f in spec.network.fibres]
    scene = Scene.from_fibres(
        fibres, diameter=m.diameter,
        material=FibreMaterial(m.density, m.contact_modulus, m.bond_modulus, m.poisson_ratio, m.friction,
                               m.restitution, m.bond_damping_ratio),
        box=Box(tuple(spec.box.length), tuple(spec.box.periodic)),
        walls=[Wall(tuple(w.origin), tuple(w.normal), tuple(w.velocity), w.modulus, w.poisson_ratio,
                    w.friction, w.restitution) for w in spec.walls],
        gravity=tuple(spec.body.gravity), damping=spec.body.damping,
        angular_damping=spec.body.angular_damping)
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
