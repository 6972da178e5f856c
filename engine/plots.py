"""PNG plots of a result's curves (matplotlib, Agg backend: no screen needed).

pressure vs SVF (log-log, with the van Wyk fit of each loading), contacts per fibre vs SVF with Toll's
equation, and the energy partition vs SVF. Each written atomically beside the HDF5 file.
"""
import os

import numpy as np

from .analysis import van_wyk_pressure
from .results import atomic_write

ENERGY_MODES = (("energy_bond_bending_j", "bending"), ("energy_bond_shear_j", "shear"),
                ("energy_bond_twist_j", "twist"), ("energy_bond_normal_j", "stretch"),
                ("energy_contact_j", "contact"), ("energy_wall_contact_j", "wall contact"))


def _figure():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path):
    """Write ``fig`` to ``path`` and close it, also where the disk refuses it: a worker draws the plots
    of job after job, and each figure left open kept its memory."""
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"), suffix=".png")
    finally:
        _figure().close(fig)


def _finish(plt, fig, ax, ylabel, path):
    ax.set_xlabel("solid volume fraction")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    _save(fig, path)
    return path


def write_plots(h5_path, columns, summary, stages):
    """Write the three plots; returns their paths."""
    plt = _figure()
    base = os.path.splitext(h5_path)[0]
    paths = []
    loaded = [s for s in stages if s["kind"] in ("compress", "unload") and s["rows"]]

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for s in loaded:
        sl = slice(s["first_row"], s["first_row"] + s["rows"])
        phi, p = columns["svf"][sl], columns["pressure_pa"][sl]
        keep = p > 0
        ax.loglog(phi[keep], p[keep], "o-" if s["kind"] == "compress" else "s--", ms=3,
                  label=f"stage {s['index']} {s['kind']}")
    for e in summary["stages"]:
        fit = e.get("van_wyk")
        if fit:
            sl = slice(stages[e["index"]]["first_row"], stages[e["index"]]["first_row"] + e["rows"])
            phi = np.linspace(max(fit["phi0"] * 1.001, columns["svf"][sl].min()), columns["svf"][sl].max(), 100)
            ax.loglog(phi, van_wyk_pressure(fit, phi), "k:",
                      label=f"van Wyk n={fit['n']:.2f}, phi0={fit['phi0']:.3f}, R2={fit['r2']:.3f}")
    ax.set_xlabel("solid volume fraction")
    ax.set_ylabel("pressure (Pa)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    else:   # a deposit-only run: say so rather than draw an empty frame
        ax.text(0.5, 0.5, "no loaded compress or unload rows in this run", ha="center", va="center",
                transform=ax.transAxes)
    ax.grid(True, which="both", alpha=0.3)
    paths.append(base + "_pressure.png")
    _save(fig, paths[-1])

    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(columns["svf"], columns["contacts_per_fibre"], "o", ms=3, label="simulated: other fibres touched")
    if "sphere_contacts_per_fibre" in columns:          # (not in files written before it was recorded)
        ax.plot(columns["svf"], columns["sphere_contacts_per_fibre"], "s", ms=2.5, mfc="none",
                label="simulated: touching sphere pairs")
    ax.plot(columns["svf"], columns["toll_contacts_per_fibre"], "-", label="Toll (measured f, g; bulk SVF)")
    if "toll_contacts_per_fibre_around" in columns:     # (not in files written before it was recorded)
        ax.plot(columns["svf"], columns["toll_contacts_per_fibre_around"], "--",
                label="Toll (measured f, g; SVF around the fibres)")
    paths.append(_finish(plt, fig, ax, "contacts per fibre", base + "_contacts.png"))

    fig, ax = plt.subplots(figsize=(6, 4.5))
    total = sum(columns[k] for k, _ in ENERGY_MODES)
    total = np.where(total > 0, total, np.nan)
    order = np.arange(columns["svf"].shape[0])
    for k, label in ENERGY_MODES:
        ax.plot(columns["svf"][order], columns[k][order] / total[order], ".", ms=4, label=label)
    paths.append(_finish(plt, fig, ax, "share of elastic energy", base + "_energy.png"))
    return paths
