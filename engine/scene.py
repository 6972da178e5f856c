"""A scene: spheres, fibres, materials, box, walls, body forces and per-sphere constraints, in SI units.

A scene is plain data. ``Scene.from_fibres`` takes fibres as lists of sphere centres (m), joins
consecutive spheres of a fibre by bonds whose rest state is that geometry, and fills the per-sphere arrays.
``engine.simulation.Simulation`` turns a scene into kernel arrays and runs it.
"""
import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class FibreMaterial:
    """Material of the fibres (thesis, table of typical inputs; SI units)."""

    density: float = 1000.0            # kg/m^3
    contact_modulus: float = 1.0e9     # E_c, Pa (Young's modulus in Hertz-Mindlin contacts)
    bond_modulus: float = 4.0e9        # E_b, Pa (bond Young's modulus)
    poisson_ratio: float = 0.3         # nu; bond shear modulus G_b = E_b / (2 (1 + nu))
    friction: float = 0.3              # mu, fibre-fibre
    restitution: float = 1.0           # coefficient of restitution of fibre-fibre contacts
    bond_damping_ratio: float = 0.0    # zeta of the bond dashpots (0: undamped bonds)


@dataclass
class Wall:
    """A plane wall through ``origin`` with ``normal`` into the domain, moving at ``velocity`` (m/s)."""

    origin: tuple = (0.0, 0.0, 0.0)
    normal: tuple = (0.0, 0.0, 1.0)
    velocity: tuple = (0.0, 0.0, 0.0)
    modulus: float = 10.0e9            # E_w, Pa
    poisson_ratio: float = 0.3
    friction: float = 0.3              # mu_w, sphere-wall
    restitution: float = 1.0


@dataclass
class Box:
    """Simulation box [0, length) per axis; periodic axes wrap (minimum image)."""

    length: tuple = (1.0, 1.0, 1.0)
    periodic: tuple = (False, False, False)


@dataclass
class Scene:
    position: np.ndarray                      # [n, 3] sphere centres (m)
    radius: np.ndarray                        # [n] (m)
    fibre_id: np.ndarray                      # [n] int64
    index_in_fibre: np.ndarray                # [n] int64
    bond_pairs: np.ndarray                    # [nb, 2] int64
    material: FibreMaterial = field(default_factory=FibreMaterial)
    box: Box = field(default_factory=Box)
    walls: list = field(default_factory=list)
    gravity: tuple = (0.0, 0.0, -9.81)        # m/s^2
    damping: float = 0.0                      # gamma, N s/m (F = -gamma v on every sphere)
    angular_damping: float = 0.0              # gamma_rot, N m s (T = -gamma_rot w)
    velocity: np.ndarray = None               # [n, 3] initial velocity (m/s), zero if None
    angular_velocity: np.ndarray = None       # [n, 3] initial angular velocity (rad/s)
    fixed_translation: np.ndarray = None      # [n] bool
    fixed_rotation: np.ndarray = None         # [n] bool
    prescribed_velocity: np.ndarray = None    # [n, 3] m/s, used where translation is fixed
    prescribed_angular_velocity: np.ndarray = None  # [n, 3] rad/s, used where rotation is fixed
    applied_force: np.ndarray = None          # [n, 3] N
    applied_torque: np.ndarray = None         # [n, 3] N m
    initial_state: dict = None                # a Simulation.state() to start from (an earlier result)
    bond_rest_length: np.ndarray = None       # [nb] rest length of each bond (m) where the positions are
                                              # not the rest state (an earlier result's deformed network)

    @classmethod
    def from_fibres(cls, fibres, diameter=18e-6, **kwargs):
        """Scene of fibres given as sequences of sphere centres (m), each at least one sphere long."""
        position = []
        fibre_id = []
        index = []
        pairs = []
        offset = 0
        for f, centres in enumerate(fibres):
            c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
            if c.shape[0] == 0:
                raise ValueError(f"fibre {f} has no spheres")
            position.append(c)
            fibre_id.append(np.full(c.shape[0], f, dtype=np.int64))
            index.append(np.arange(c.shape[0], dtype=np.int64))
            pairs.extend((offset + k, offset + k + 1) for k in range(c.shape[0] - 1))
            offset += c.shape[0]
        n = offset
        position = np.concatenate(position) if position else np.zeros((0, 3))
        return cls(
            position=position,
            radius=np.full(n, 0.5 * diameter),
            fibre_id=np.concatenate(fibre_id) if fibre_id else np.zeros(0, dtype=np.int64),
            index_in_fibre=np.concatenate(index) if index else np.zeros(0, dtype=np.int64),
            bond_pairs=np.array(pairs, dtype=np.int64).reshape(-1, 2),
            **kwargs,
        )

    @property
    def n_spheres(self):
        return self.position.shape[0]

    def _ensure_constraints(self):
        n = self.n_spheres
        if self.fixed_translation is None:
            self.fixed_translation = np.zeros(n, dtype=bool)
            self.fixed_rotation = np.zeros(n, dtype=bool)
            self.prescribed_velocity = np.zeros((n, 3))
            self.prescribed_angular_velocity = np.zeros((n, 3))
        if self.applied_force is None:
            self.applied_force = np.zeros((n, 3))
            self.applied_torque = np.zeros((n, 3))

    def clamp(self, spheres):
        """Fix position and rotation of ``spheres``."""
        self._ensure_constraints()
        self.fixed_translation[spheres] = True
        self.fixed_rotation[spheres] = True
        self.prescribed_velocity[spheres] = 0.0
        self.prescribed_angular_velocity[spheres] = 0.0

    def prescribe_velocity(self, spheres, velocity):
        self._ensure_constraints()
        self.fixed_translation[spheres] = True
        self.prescribed_velocity[spheres] = velocity

    def prescribe_angular_velocity(self, spheres, angular_velocity):
        self._ensure_constraints()
        self.fixed_rotation[spheres] = True
        self.prescribed_angular_velocity[spheres] = angular_velocity

    def apply_force(self, spheres, force):
        self._ensure_constraints()
        self.applied_force[spheres] = force

    def apply_torque(self, spheres, torque):
        self._ensure_constraints()
        self.applied_torque[spheres] = torque

    def mass(self):
        return self.material.density * 4.0 / 3.0 * math.pi * self.radius**3

    def fibre_volume(self):
        """Fibre volume as the thesis counts it: cross-section area x fibre length (m^3), where a fibre
        of k spheres has length k diameters."""
        return float(np.sum(math.pi * self.radius**2 * 2.0 * self.radius))
