"""What designers read off a compression: van Wyk fit, Toll's contact equation, SVF at a pressure.

* van Wyk (1946, J. Text. Inst. 37:T285), as the thesis writes it (Eq. 1)::

      P = k (phi^n - phi0^n)

  fitted by least squares on log P (pressure spans decades; a linear fit would only see the top points),
  over the points with P above ``p_min``. n = 3 for isotropic networks (van Wyk), n = 5 for planar ones
  (Toll & Manson 1995, J. Appl. Mech. 62:223). phi0 is the threshold SVF.
* Toll's contact equation (Toll 1993, Polym. Eng. Sci. 33:1214; thesis Eq. 2)::

      N_c = (8/pi) phi r f + 4 phi (g + 1)

  with r = L/D and the orientation scalars f = <|p x p'|>, g = <|p . p'|> over pairs of fibre directions:
  f = pi/4, g = 1/2 for 3D random; f = g = 2/pi for planar random; f = 0, g = 1 for aligned fibres.
* Maximum unforced packing (thesis Eq. 4): phi_max = (pi/8) gamma / r with the caging number gamma.
* Unloaded SVF: the SVF where a loading curve first reaches 0.1 kPa (thesis, Paper III), interpolated
  in log P; and, as ``*_sustained``, where it reaches 0.1 kPa for good (the two differ only where a
  loading's pressure rises through 0.1 kPa and falls back, as on fibres standing above a mat).
* Cycle checks (thesis Paper III, case i: with elastic contacts the second loading starts at the
  first one's SVF and the contacts on unloading retrace those of loading): ``contacts_retrace``
  compares each unloading row with the loading curve interpolated at the same SVF;
  ``unloaded_svf_change`` is the relative change of the unloaded SVF from one loading to the next;
  ``unloaded_bulk_svf_change`` the same on the bulk SVF (a layer left out at each wall), which tells a
  bulk rearrangement from a flattening of the mat's faces.
"""
import math

import numpy as np
from numba import njit

from .contact_hertz_mindlin import pair_overlaps


def van_wyk_fit(svf, pressure, p_min=1.0):
    """Fit ``P = k (phi^n - phi0^n)``; returns dict(k_pa, n, phi0, r2, points, at_bound) or None with
    fewer than 4 points. ``at_bound``: the optimum sits on a bound of n in [0.5, 20] or phi0 < min(phi),
    so the numbers describe no power law and must not be quoted as one.

    R^2 is that of log P (the quantity fitted). Uses scipy's bounded least squares (trust region), which
    handles the phi0 < min(phi) bound that a hand-rolled Gauss-Newton would need to enforce itself.
    """
    from scipy.optimize import least_squares

    phi = np.asarray(svf, dtype=float)
    p = np.asarray(pressure, dtype=float)
    keep = np.isfinite(phi) & np.isfinite(p) & (p > p_min)
    phi, p = phi[keep], p[keep]
    if phi.size < 4:
        return None
    log_p = np.log(p)
    top = float(phi.min())

    def residual(x):
        n, ratio = x
        phi0 = ratio * top
        inner = phi**n - phi0**n
        log_k = np.mean(log_p - np.log(inner))
        return log_k + np.log(inner) - log_p

    best = None
    for n0 in (2.0, 3.0, 5.0, 8.0):
        for r0 in (0.3, 0.7, 0.95):
            sol = least_squares(residual, [n0, r0], bounds=([0.5, 0.0], [20.0, 0.9999]))
            if best is None or sol.cost < best.cost:
                best = sol
    n, ratio = best.x
    phi0 = ratio * top
    inner = phi**n - phi0**n
    k = float(np.exp(np.mean(log_p - np.log(inner))))
    ss_res = float(np.sum(best.fun**2))
    ss_tot = float(np.sum((log_p - log_p.mean()) ** 2))
    # A solution on a bound is not a fit of the model (too few points, or a curve of another shape).
    at_bound = bool(n <= 0.5 + 1e-6 or n >= 20.0 - 1e-6 or ratio >= 0.9999 - 1e-6)
    return {"k_pa": k, "n": float(n), "phi0": float(phi0),
            "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0, "points": int(phi.size),
            "at_bound": at_bound}


def van_wyk_pressure(fit, svf):
    phi = np.asarray(svf, dtype=float)
    return fit["k_pa"] * np.clip(phi**fit["n"] - fit["phi0"] ** fit["n"], 0.0, None)


@njit(cache=True)
def _orientation_scalars(p):
    nf = p.shape[0]
    f = 0.0
    g = 0.0
    for a in range(nf):
        for b in range(nf):
            if a == b:
                continue
            dot = p[a, 0] * p[b, 0] + p[a, 1] * p[b, 1] + p[a, 2] * p[b, 2]
            cx = p[a, 1] * p[b, 2] - p[a, 2] * p[b, 1]
            cy = p[a, 2] * p[b, 0] - p[a, 0] * p[b, 2]
            cz = p[a, 0] * p[b, 1] - p[a, 1] * p[b, 0]
            g += abs(dot)
            f += math.sqrt(cx * cx + cy * cy + cz * cz)
    pairs = nf * (nf - 1)
    return f / pairs, g / pairs


def orientation_scalars(directions):
    """Toll's f = <|p x p'|> and g = <|p . p'|> over all ordered pairs of distinct fibres."""
    p = np.ascontiguousarray(directions, dtype=np.float64)
    if p.shape[0] < 2:
        return float("nan"), float("nan")
    f, g = _orientation_scalars(p)
    return float(f), float(g)


@njit(cache=True)
def _svf_around_spheres(z, segment_volume, fibre_id, half_window):
    """Per sphere: the volume of other fibres' segments whose centres lie within ``half_window`` of its
    height, both ends included (a prefix sum over the sorted heights, less its own fibre's segments in
    the same window)."""
    n = z.shape[0]
    order = np.argsort(z)
    zs = z[order]
    prefix = np.zeros(n + 1)
    for k in range(n):
        prefix[k + 1] = prefix[k] + segment_volume[order[k]]
    around = np.empty(n)
    for k in range(n):
        lo = np.searchsorted(zs, z[k] - half_window, side="left")
        hi = np.searchsorted(zs, z[k] + half_window, side="right")
        around[k] = prefix[hi] - prefix[lo]
    # own fibre: spheres grouped by fibre (a stable sort keeps each fibre's spheres together)
    by_fibre = np.argsort(fibre_id, kind="mergesort")
    start = 0
    while start < n:
        stop = start
        while stop < n and fibre_id[by_fibre[stop]] == fibre_id[by_fibre[start]]:
            stop += 1
        for a in range(start, stop):
            ia = by_fibre[a]
            for b in range(start, stop):
                ib = by_fibre[b]
                if abs(z[ib] - z[ia]) <= half_window:
                    around[ia] -= segment_volume[ib]
        start = stop
    return around


def svf_around_fibres(z, segment_volume, fibre_id, area, half_window):
    """The SVF a mat's fibres see: for each sphere, the volume of the *other* fibres' segments centred
    within ``half_window`` above or below it, over ``area x 2 half_window``, averaged first over each
    fibre's spheres and then over the fibres. With ``half_window`` = D it is the density of the heights
    from which another sphere can touch: the density that Toll's count, derived locally (contacts of a
    segment = number density of other fibres x excluded volume), needs in a mat whose density varies
    with height. In a homogeneous layer of thickness H it is the SVF times 1 - half_window / (2 H) (the
    window reaches out of the layer near its faces); in a mat with a sparse halo of standing fibres it
    is the dense part's SVF, where the whole-mat and bulk SVF (over the 99th-percentile height) are
    diluted by the halo. NaN without spheres."""
    z = np.ascontiguousarray(z, dtype=np.float64)
    fibre_id = np.ascontiguousarray(fibre_id, dtype=np.int64)
    if z.size == 0 or area <= 0.0 or half_window <= 0.0:
        return float("nan")
    around = _svf_around_spheres(z, np.ascontiguousarray(segment_volume, dtype=np.float64), fibre_id,
                                 float(half_window)) / (area * 2.0 * half_window)
    spheres = np.bincount(fibre_id)
    per_fibre = np.bincount(fibre_id, around)[spheres > 0] / spheres[spheres > 0]
    return float(per_fibre.mean())


def toll_contacts(svf, aspect_ratio, f, g):
    """Toll's mean number of contacts per fibre, N_c = (8/pi) phi r f + 4 phi (g + 1)."""
    return 8.0 / math.pi * svf * aspect_ratio * f + 4.0 * svf * (g + 1.0)


def max_unforced_packing(aspect_ratio, caging_number=8.0):
    """Thesis Eq. 4: phi_max = (pi/8) gamma / r."""
    return math.pi / 8.0 * caging_number / aspect_ratio


def svf_at_pressure(svf, pressure, target=100.0, sustained=False):
    """SVF where the curve first reaches ``target`` (Pa), interpolated in log P; NaN if it never does.

    With ``sustained``, where it reaches ``target`` for good: the first row from which every later row
    is at or above it (interpolated with the row before; NaN if the curve ends below ``target``). The
    two agree on a curve that rises through ``target`` once; they differ where a loading carries the
    target pressure on a few fibres standing above the mat before they fold and the pressure falls
    back (docs/validation.md: a 3D-spawned mat), where the first reading is that spike's and the
    sustained one the mat's."""
    phi = np.asarray(svf, dtype=float)
    p = np.asarray(pressure, dtype=float)
    above = p >= target
    if sustained:
        below = np.nonzero(~above)[0]
        if above.size == 0 or not above[-1]:
            return float("nan")
        k = int(below[-1]) + 1 if below.size else 0
    else:
        hits = np.nonzero(above)[0]
        if hits.size == 0:
            return float("nan")
        k = int(hits[0])
    if k == 0:
        return float(phi[0])
    p0 = max(float(p[k - 1]), 1e-300)
    w = (math.log(target) - math.log(p0)) / (math.log(float(p[k])) - math.log(p0)) if p[k] > p0 else 1.0
    return float(phi[k - 1] + w * (phi[k] - phi[k - 1]))


@njit(cache=True)
def _fibre_contacts(i, j, touching, fibre_id, nf):
    """Distinct touching fibre pairs: sort keys a * nf + b (a < b) and count unique ones per fibre."""
    keys = np.empty(i.shape[0], dtype=np.int64)
    m = 0
    for p in range(i.shape[0]):
        if not touching[p]:
            continue
        a = fibre_id[i[p]]
        b = fibre_id[j[p]]
        if a == b:
            continue
        if a > b:
            a, b = b, a
        keys[m] = a * nf + b
        m += 1
    keys = np.sort(keys[:m])
    per_fibre = np.zeros(nf, dtype=np.int64)
    sphere_contacts = m
    for q in range(m):
        if q > 0 and keys[q] == keys[q - 1]:
            continue
        per_fibre[keys[q] // nf] += 1
        per_fibre[keys[q] % nf] += 1
    return per_fibre, sphere_contacts


def fibre_contacts(position, radius, pairs, box_length, fibre_id):
    """Per fibre: number of other fibres it touches (thesis' contacts per fibre); and the number of
    touching sphere pairs between different fibres."""
    nf = int(fibre_id.max()) + 1 if fibre_id.size else 0
    if pairs is None or nf == 0:
        return np.zeros(nf, dtype=np.int64), 0
    touching = pair_overlaps(position, radius, pairs, box_length) > 0.0
    per_fibre, sphere_contacts = _fibre_contacts(pairs.i, pairs.j, touching, fibre_id, nf)
    return per_fibre, int(sphere_contacts)


#: Unloading rows below this pressure (Pa) are left out of the retrace check: near zero load the
#: mat is lifting off the wall and its SVF is the wall gap's, not the network's.
RETRACE_MIN_PRESSURE = 10.0


def contacts_retrace(load_svf, load_contacts, unload_svf, unload_contacts, unload_pressure,
                     p_min=RETRACE_MIN_PRESSURE):
    """Relative difference of contacts per fibre on unloading against loading at the same SVF.

    The loading curve is interpolated linearly in SVF at each unloading row whose pressure is at least
    ``p_min`` (Pa) and whose SVF lies inside the loading curve's range (no extrapolation). Returns the
    per-row SVF, pressure and relative differences (unload / load - 1), their RMS and largest magnitude
    (NaN when no row qualifies)."""
    phi = np.asarray(load_svf, dtype=float)
    order = np.argsort(phi, kind="stable")
    phi, n_load = phi[order], np.asarray(load_contacts, dtype=float)[order]
    u_phi = np.asarray(unload_svf, dtype=float)
    u_n = np.asarray(unload_contacts, dtype=float)
    u_p = np.asarray(unload_pressure, dtype=float)
    keep = (u_p >= p_min) & (u_phi >= phi[0]) & (u_phi <= phi[-1]) if phi.size else np.zeros(u_phi.shape, bool)
    reference = np.interp(u_phi[keep], phi, n_load) if phi.size else np.zeros(0)
    rel = u_n[keep] / reference - 1.0
    return {
        "svf": u_phi[keep], "pressure_pa": u_p[keep], "relative_difference": rel,
        "rms": float(np.sqrt(np.mean(rel**2))) if rel.size else math.nan,
        "max_abs": float(np.max(np.abs(rel))) if rel.size else math.nan,
    }


def unloaded_svf_change(unloaded_svf_per_loading):
    """Relative change of the unloaded SVF (read at 0.1 kPa) from each loading to the next."""
    phi = [math.nan if v is None else float(v) for v in unloaded_svf_per_loading]
    return [phi[k + 1] / phi[k] - 1.0 for k in range(len(phi) - 1)]


def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def summarize(columns, stages, aspect_ratio, read_at=100.0):
    """Summary metrics of a run from its recorded rows and stage outcomes (JSON-ready; NaN -> None)."""
    out = {"rows": int(columns["step"].shape[0]), "stages": []}
    loadings = []
    last_loading_rows = None     # the rows of the latest compress stage, which an unloading retraces
    for s in stages:
        a, b = s["first_row"], s["first_row"] + s["rows"]
        rows = {k: v[a:b] for k, v in columns.items()}
        entry = {"index": s["index"], "kind": s["kind"], "rows": s["rows"], "steps": s["steps"],
                 "wall_clock_s": s.get("wall_clock_s"), "progress_steps": s.get("progress_steps")}
        entry.update({k: v for k, v in s.items() if k in ("converged", "reached", "settled_svf", "mat_height_m",
                                                            "fall_steps", "settle_steps", "increments", "jammed")})
        if s["rows"]:
            last = {k: v[-1] for k, v in rows.items()}
            # (files written before a column was added lack it)
            entry["final"] = {k: _finite(last[k]) for k in (
                "svf", "bulk_svf", "pressure_pa", "pressure_top_pa", "pressure_bottom_pa", "contacts_per_fibre",
                "sphere_contacts_per_fibre", "toll_contacts_per_fibre", "toll_f", "toll_g", "svf_around_fibres",
                "toll_contacts_per_fibre_around", "wall_gap_m") if k in last}
            entry["unconverged_increments"] = int(np.sum(rows["converged"] == 0.0))
        if s["kind"] == "deposit" and s["rows"]:
            out["settled_svf"] = _finite(rows["svf"][-1])
            out["deposited_contacts_per_fibre"] = _finite(rows["contacts_per_fibre"][-1])
            out["deposited_toll_contacts_per_fibre"] = _finite(rows["toll_contacts_per_fibre"][-1])
            if "sphere_contacts_per_fibre" in rows:
                out["deposited_sphere_contacts_per_fibre"] = _finite(rows["sphere_contacts_per_fibre"][-1])
            if "toll_contacts_per_fibre_around" in rows:
                out["deposited_svf_around_fibres"] = _finite(rows["svf_around_fibres"][-1])
                out["deposited_toll_contacts_per_fibre_around"] = _finite(rows["toll_contacts_per_fibre_around"][-1])
        if s["kind"] == "compress" and s["rows"]:
            phi, p = rows["svf"], rows["pressure_pa"]
            fit = van_wyk_fit(phi, p, p_min=read_at)
            entry["van_wyk"] = fit
            entry["svf_at_read_pressure"] = _finite(svf_at_pressure(phi, p, read_at))
            entry["svf_at_read_pressure_sustained"] = _finite(svf_at_pressure(phi, p, read_at, sustained=True))
            # The same reading on the bulk SVF: a cycle that only flattened the mat's faces moves the
            # first and not this one (docs/validation.md).
            entry["bulk_svf_at_read_pressure"] = _finite(svf_at_pressure(rows["bulk_svf"], p, read_at))
            entry["max_pressure_pa"] = _finite(np.max(p))
            # The fastest move that counts: where the network carries load (read_at and above).
            inertial = rows["inertial_number"][(p >= read_at) & np.isfinite(rows["inertial_number"])] \
                if "inertial_number" in rows else np.zeros(0)
            entry["max_inertial_number"] = _finite(np.max(inertial)) if inertial.size else None
            entry["max_svf"] = _finite(np.max(phi))
            crossover = np.nonzero(rows["energy_contact_j"] > rows["energy_bond_bending_j"])[0]
            entry["svf_contact_energy_exceeds_bending"] = _finite(phi[crossover[0]]) if crossover.size else None
            loadings.append(entry)
            last_loading_rows = rows
        if s["kind"] == "unload" and s["rows"]:
            phi, p = rows["svf"][::-1], rows["pressure_top_pa"][::-1]
            entry["svf_at_read_pressure"] = _finite(svf_at_pressure(phi, p, read_at))
            entry["final_svf"] = _finite(rows["svf"][-1])
            if last_loading_rows is not None:
                load = last_loading_rows
                retrace = contacts_retrace(load["svf"], load["contacts_per_fibre"], rows["svf"],
                                           rows["contacts_per_fibre"], rows["pressure_pa"], RETRACE_MIN_PRESSURE)
                entry["contacts_retrace_rows"] = int(retrace["svf"].size)
                entry["contacts_retrace_rms"] = _finite(retrace["rms"])
                entry["contacts_retrace_max_abs"] = _finite(retrace["max_abs"])
                if "sphere_contacts_per_fibre" in rows:    # (files written before it was recorded lack it)
                    # The same check on the particle count, the count the thesis' numbers read as.
                    pairs = contacts_retrace(load["svf"], load["sphere_contacts_per_fibre"], rows["svf"],
                                             rows["sphere_contacts_per_fibre"], rows["pressure_pa"],
                                             RETRACE_MIN_PRESSURE)
                    entry["sphere_contacts_retrace_rms"] = _finite(pairs["rms"])
                    entry["sphere_contacts_retrace_max_abs"] = _finite(pairs["max_abs"])
        out["stages"].append(entry)
    out["read_pressure_pa"] = read_at
    out["unloaded_svf_per_loading"] = [e["svf_at_read_pressure"] for e in loadings]
    out["unloaded_svf_change"] = [_finite(c) for c in unloaded_svf_change(out["unloaded_svf_per_loading"])]
    out["unloaded_svf_sustained_per_loading"] = [e["svf_at_read_pressure_sustained"] for e in loadings]
    out["unloaded_svf_sustained_change"] = [
        _finite(c) for c in unloaded_svf_change(out["unloaded_svf_sustained_per_loading"])]
    out["unloaded_bulk_svf_per_loading"] = [e["bulk_svf_at_read_pressure"] for e in loadings]
    out["unloaded_bulk_svf_change"] = [_finite(c) for c in unloaded_svf_change(out["unloaded_bulk_svf_per_loading"])]
    if loadings and loadings[0].get("van_wyk"):
        fit = loadings[0]["van_wyk"]
        out["van_wyk_n"] = fit["n"]
        out["van_wyk_k_pa"] = fit["k_pa"]
        out["threshold_svf"] = fit["phi0"]
        out["van_wyk_r2"] = fit["r2"]
    if loadings:
        out["unloaded_svf"] = loadings[0]["svf_at_read_pressure"]
        out["max_pressure_pa"] = max((e["max_pressure_pa"] or 0.0) for e in loadings)
    out["aspect_ratio"] = aspect_ratio
    if columns["step"].shape[0]:
        out["final_svf"] = _finite(columns["svf"][-1])
        out["final_contacts_per_fibre"] = _finite(columns["contacts_per_fibre"][-1])
        if "sphere_contacts_per_fibre" in columns:    # (files written before it was recorded lack it)
            out["final_sphere_contacts_per_fibre"] = _finite(columns["sphere_contacts_per_fibre"][-1])
    return out
