"""Figures (matplotlib, PNG, units on every axis).

Figures are built on :class:`matplotlib.figure.Figure` directly, without pyplot, so they work
on machines without a display and never touch global plotting state.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

from fluxpilot import plume
from fluxpilot.files import atomic_path
from fluxpilot.scenario import Scenario

__all__ = ["draw_field", "field_figure", "save_figure"]

PATH_COLOURS = ("#d95f02", "#1b9e77", "#7570b3", "#e7298a", "#66a61e", "#e6ab02")


def save_figure(fig: Figure, path, *, force: bool = False, dpi: int = 120):
    """Write ``fig`` as PNG atomically (temporary file, then rename)."""
    with atomic_path(path, force=force, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def _fine_field(scenario: Scenario, flux: float, n: int = 300):
    g = scenario.grid
    x = np.linspace(0, g.nx * g.cell_size_m, n)
    y = np.linspace(0, g.ny * g.cell_size_m, n)
    X, Y = np.meshgrid(x, y, indexing="xy")
    q = plume.flux_to_emission(flux, g.cell_size_m)
    C = plume.concentration_ppm(q, X, Y, g.altitude_m, background_ppm=scenario.weather.background_ppm,
                                **plume.plume_parameters(scenario))
    return X, Y, C


def draw_field(ax, scenario: Scenario, flux: float, *, log: bool = False, colorbar: bool = True,
               isoline: bool = True):
    """Draw the noise-free field at ``flux`` (mg m^-2 s^-1) as cells on ``ax`` (axes in m).

    Marks the source with a cross and draws the isoline at background + observation noise sd.
    """
    g = scenario.grid
    field = plume.concentration_field(scenario, flux)
    xe = np.arange(g.nx + 1) * g.cell_size_m
    ye = np.arange(g.ny + 1) * g.cell_size_m
    bg = scenario.weather.background_ppm
    norm = LogNorm(vmin=max(bg, 1e-6), vmax=max(field.max(), bg * 1.001 + 1e-6)) if log else None
    mesh = ax.pcolormesh(xe, ye, field.T, cmap="Reds", norm=norm, edgecolors="white",
                         linewidth=0.3)
    if colorbar:
        cb = ax.figure.colorbar(mesh, ax=ax)
        cb.set_label(f"{scenario.gas.name} concentration [ppm]")
    if isoline:
        level = bg + scenario.sensor.observation_sd_ppm
        X, Y, C = _fine_field(scenario, flux)
        if C.max() > level:
            cs = ax.contour(X, Y, C, levels=[level], colors="0.3", linewidths=1.2)
            ax.clabel(cs, fmt={level: f"{level:.1f} ppm"}, fontsize=8)
    ax.plot(scenario.source.x_m, scenario.source.y_m, marker="x", color="black", ms=9, mew=2,
            ls="none", label="source")
    ax.set_xlim(0, g.nx * g.cell_size_m)
    ax.set_ylim(0, g.ny * g.cell_size_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return mesh


def draw_path(ax, scenario: Scenario, cells: Sequence[Sequence[int]], *, colour: str, label: str,
              dots: bool = False, lw: float = 2.0, offset: float = 0.0):
    """Draw a path of cell indices over a field drawn by :func:`draw_field`."""
    c = scenario.grid.cell_size_m
    xy = (np.asarray(cells, dtype=float) + 0.5) * c + offset
    ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=lw, alpha=0.85, label=label)
    ax.plot(xy[0, 0], xy[0, 1], marker="s", color=colour, ms=7, ls="none")
    if dots:
        ax.plot(xy[:, 0], xy[:, 1], marker="o", color=colour, ms=4, ls="none")


def field_figure(scenario: Scenario, flux: float) -> Figure:
    """Heatmap of the concentration field at ``flux`` with the source and the noise isoline."""
    fig = Figure(figsize=(6.4, 5.2), layout="constrained")
    ax = fig.add_subplot()
    draw_field(ax, scenario, flux)
    ax.set_title(f"{scenario.name}: field at {flux:g} mg m$^{{-2}}$ s$^{{-1}}$, "
                 f"z = {scenario.grid.altitude_m:g} m")
    ax.legend(loc="upper right", fontsize=8)
    return fig
