"""The critical time step, computed from what each interaction demands.

Velocity Verlet is stable for ``dt < 2 / omega_max`` (the highest angular frequency of the linearised
system). For bonds we take omega_max of an infinite straight chain of the bond's spheres (Bloch waves,
exact for the chain, a tight upper bound for finite fibres):

* stretch and twist: ``omega^2 = 4 k_n / m`` and ``4 k_t / I`` (zone boundary);
* shear and bending are coupled through the shear couple; per unit cell with transverse displacement W
  and rotation Phi at wave number kappa, the shear strain is ``W (e^{i kappa} - 1) - l Phi (1 + e^{i kappa})/2``
  and the bending strain ``Phi (e^{i kappa} - 1)``; omega_max is the largest eigenvalue of
  ``M^-1/2 K(kappa) M^-1/2`` over kappa in [0, pi]. At kappa = 0 the spheres spin against the chord with
  ``omega^2 = k_s l^2 / I``, which for the thesis' fibres is within 2 % of the stretch mode
  ``4 k_n / m``, the fastest (so scaling the rotational inertia alone would not lengthen the step).

For contacts the Rayleigh-wave step ``T_R = pi R sqrt(rho / G) / (0.1631 nu + 0.8766)`` (Li, Xu & Thornton
2005, Powder Technol. 160:219) bounds the step of sphere packings; we also bound it by the Hertz normal
stiffness at the largest overlap the guard allows, ``k = 2 E* sqrt(R* delta_max)``, acting on m* (that
bound matters only for very stiff contacts).

Damping lowers the limit: for the central-difference (Verlet) scheme with a dashpot of damping ratio
zeta the limit is ``(2 / omega) (sqrt(1 + zeta^2) - zeta)`` (Belytschko, Liu & Moran 2000, Nonlinear Finite
Elements for Continua and Structures, eq. 6.3.29). For bonds the damped chain's amplification matrix is
checked per Bloch wave number directly; contacts use the factor with the damping ratio of their dashpot.

``Simulation`` adds one bound of resolution rather than stability: at its initial speed no sphere may
cross more than the speed guard's fraction of its radius (0.1) in one step, or a fast impact on a soft
contact would be over in a handful of steps.

``critical_time_step`` is the minimum of these; the automatic step is ``safety_factor`` times it.
"""
import math

import numpy as np


def damping_factor(zeta):
    """Reduction of the Verlet stability limit by a damping ratio zeta (Belytschko et al. 2000)."""
    return math.sqrt(1.0 + zeta * zeta) - zeta


def chain_omega_max(mass, inertia, length, stiffness):
    """Highest angular frequency (rad/s) of K infinite chains of spheres (arrays of K masses and
    inertias) joined by bonds of rest length ``length`` and stiffness ``[k_n, k_s, k_t, k_b]`` ((K, 4)).

    The chains are independent; each Bloch wave number's 2x2 eigenproblems of all K go to LAPACK in
    one stacked call (numpy runs the same routine on each matrix), so a network of K distinct bonds
    (explicit fibres with measured centres) costs no Python loop per bond."""
    mass, inertia, length = (np.asarray(a, dtype=np.float64) for a in (mass, inertia, length))
    stiffness = np.asarray(stiffness, dtype=np.float64).reshape(-1, 4)
    k_n, k_s, k_t, k_b = stiffness.T
    omega2 = np.maximum(4.0 * k_n / mass, 4.0 * k_t / inertia)
    minv = np.zeros((mass.shape[0], 2, 2))
    minv[:, 0, 0] = 1.0 / np.sqrt(mass)
    minv[:, 1, 1] = 1.0 / np.sqrt(inertia)
    for kappa in np.linspace(0.0, math.pi, 181):
        z = np.exp(1j * kappa)
        shear = np.empty((mass.shape[0], 2), dtype=complex)
        shear[:, 0] = z - 1.0
        shear[:, 1] = -length * (1.0 + z) / 2.0
        bend = np.array([0.0, z - 1.0])
        k = (k_s[:, None, None] * (shear.conj()[:, :, None] * shear[:, None, :])
             + k_b[:, None, None] * np.outer(bend.conj(), bend)[None])
        omega2 = np.maximum(omega2, np.linalg.eigvalsh(minv @ k @ minv).max(axis=1))
    return np.sqrt(omega2)


def _bloch_matrices(length, coefficients, kappa):
    """(K, 4, 4) Hermitian matrices per unit cell for K chains' per-mode coefficients [normal, shear,
    twist, bending] ((K, 4): springs or dashpots) and rest lengths. DOFs: axial u, transverse w,
    rotation phi (bending plane), twist psi."""
    coefficients = np.asarray(coefficients, dtype=np.float64).reshape(-1, 4)
    n = coefficients.shape[0]
    z = np.exp(1j * kappa)
    mat = np.zeros((n, 4, 4), dtype=complex)
    axial = np.array([z - 1.0, 0, 0, 0])
    shear = np.zeros((n, 4), dtype=complex)
    shear[:, 1] = z - 1.0
    shear[:, 2] = -np.asarray(length) * (1.0 + z) / 2.0
    bend = np.array([0, 0, z - 1.0, 0])
    twist = np.array([0, 0, 0, z - 1.0])
    for column, a in ((0, axial), (1, shear), (3, bend), (2, twist)):
        outer = (a.conj()[:, :, None] * a[:, None, :]) if a.ndim == 2 else np.outer(a.conj(), a)[None]
        mat += coefficients[:, column, None, None] * outer
    return mat


def _verlet_stable(kt, ct, dt):
    """Spectral radius <= 1 of the kick-drift-kick map with dashpots on the half-step velocity, for K
    systems (kt, ct: (K, n, n); dt: K steps): a boolean per system."""
    n = kt.shape[1]
    eye = np.eye(n)
    d = dt[:, None, None]
    amp = np.empty((kt.shape[0], 2 * n, 2 * n), dtype=np.result_type(kt, ct))
    amp[:, :n, :n] = eye
    amp[:, :n, n:] = eye
    amp[:, n:, :n] = -d * d * kt
    amp[:, n:, n:] = eye - d * ct - d * d * kt
    return np.abs(np.linalg.eigvals(amp)).max(axis=1) <= 1.0 + 1e-9


def bond_critical_time_steps(mass, inertia, length, stiffness, bond_damping=None, damping=0.0,
                             angular_damping=0.0):
    """Largest stable Verlet step of K infinite straight chains: arrays of K masses, inertias, rest
    lengths, (K, 4) stiffnesses, (K, 4) dashpots ``bond_damping`` [c_n, c_s, c_t, c_b] (None: none),
    and body damping gamma (N s/m), gamma_rot (N m s).

    Undamped this is 2 / omega_max; with damping the amplification matrix of the scheme is checked per
    Bloch wave number (the lagged-velocity dashpot lowers the limit as (2/omega)(sqrt(1+zeta^2) - zeta)
    for a single mode: Belytschko, Liu & Moran 2000, eq. 6.3.29), bisecting where it is unstable.
    Batched over the chains since 2026-12-14: the same steps to the last bit as the one-bond-at-a-time
    code it replaced (kept in tests/test_integrator.py as the reference)."""
    mass, inertia, length = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (mass, inertia, length))
    stiffness = np.asarray(stiffness, dtype=np.float64).reshape(-1, 4)
    bond_damping = (np.zeros_like(stiffness) if bond_damping is None
                    else np.asarray(bond_damping, dtype=np.float64).reshape(-1, 4))
    limit = 2.0 / chain_omega_max(mass, inertia, length, stiffness)
    damped = np.any(bond_damping != 0.0, axis=1) | (damping != 0.0) | (angular_damping != 0.0)
    if not damped.any():
        return limit
    idx = np.flatnonzero(damped)
    m, inert = mass[idx], inertia[idx]
    m_inv = np.zeros((idx.shape[0], 4, 4))
    m_inv[:, 0, 0] = m_inv[:, 1, 1] = 1.0 / m
    m_inv[:, 2, 2] = m_inv[:, 3, 3] = 1.0 / inert
    body = np.diag([damping, damping, angular_damping, angular_damping])
    sub = limit[idx].copy()
    for kappa in np.linspace(0.0, math.pi, 61):
        kt = m_inv @ _bloch_matrices(length[idx], stiffness[idx], kappa)
        ct = m_inv @ (_bloch_matrices(length[idx], bond_damping[idx], kappa) + body)
        unstable = ~_verlet_stable(kt, ct, sub)
        if not unstable.any():
            continue
        u = np.flatnonzero(unstable)
        lo, hi = np.zeros(u.shape[0]), sub[u].copy()
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            ok = _verlet_stable(kt[u], ct[u], mid)
            lo = np.where(ok, mid, lo)
            hi = np.where(ok, hi, mid)
        sub[u] = lo
    limit[idx] = sub
    return limit


def bond_critical_time_step(mass, inertia, length, stiffness, bond_damping=(0.0, 0.0, 0.0, 0.0),
                            damping=0.0, angular_damping=0.0):
    """``bond_critical_time_steps`` of one bond (scalars and 4-sequences)."""
    return float(bond_critical_time_steps([mass], [inertia], [length], [stiffness], [bond_damping], damping,
                                          angular_damping)[0])


def rayleigh_time_step(radius, density, shear_modulus, poisson_ratio):
    return math.pi * radius * math.sqrt(density / shear_modulus) / (0.1631 * poisson_ratio + 0.8766)


def hertz_time_step(radius, mass, e_eff, max_overlap_ratio):
    """Bound from the Hertz stiffness of two equal spheres at the guard's largest overlap."""
    r_eff = 0.5 * radius
    m_eff = 0.5 * mass
    k = 2.0 * e_eff * math.sqrt(r_eff * max_overlap_ratio * radius)
    return 2.0 * math.sqrt(m_eff / k)


def critical_time_step(candidates):
    """Smallest of a dict of named limits; returns (dt, name of the binding limit)."""
    name = min(candidates, key=candidates.get)
    return candidates[name], name
