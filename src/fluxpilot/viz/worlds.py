"""Figures of policies flown in the same example worlds: one flight each, side by side.

Plain data in (cells, maps), a :class:`matplotlib.figure.Figure` out, built without pyplot
like :mod:`fluxpilot.viz.figures`.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib import patheffects
from matplotlib.colors import LogNorm
from matplotlib.ticker import MaxNLocator
from matplotlib.figure import Figure

from fluxpilot.config.scenario import Scenario
from fluxpilot.viz.figures import (PROBABILITY_FLOOR, cell_edges, cell_map, floor_ticks,
                                   path_cells)

__all__ = ["example_worlds_figure"]


def example_worlds_figure(scenario: Scenario, worlds: list[dict], *, title: str = "") -> Figure:
    """One row per example world, one column per policy: the flight's path over its final
    location posterior, the true source and the wind.

    Parameters
    ----------
    scenario : Scenario
        The grid.
    worlds : list of dict
        Each ``{"label": str, "source": (i, j), "wind_direction_deg": float, "flights":
        {policy: {"cells": (T, 2) cells, "p": (nx, ny) final posterior, "text": str}}}``.
    """
    g = scenario.grid
    c = g.cell_size_m
    xe, ye = np.arange(g.nx + 1) * c, np.arange(g.ny + 1) * c
    if not worlds or not worlds[0]["flights"]:
        raise ValueError("`worlds` is empty: give at least one world with one policy's flight")
    names = list(worlds[0]["flights"])
    for world in worlds:
        if list(world["flights"]) != names:
            raise ValueError(f"every world must hold the same policies' flights ({names}); "
                             f"{world['label']!r} holds {list(world['flights'])}")
        path_cells([world["source"]], scenario, f"the source of {world['label']!r}")
        for name, f in world["flights"].items():
            where = f"{name!r} in {world['label']!r}"
            path_cells(f["cells"], scenario, f"the cells of {where}")
            cell_map(f["p"], scenario, f"the posterior `p` of {where}")
    fig = Figure(figsize=(2.7 * len(names) + 1.0, 2.8 * len(worlds) + 0.6), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(worlds), len(names), sharex=True, sharey=True))
    norm = LogNorm(vmin=PROBABILITY_FLOOR, vmax=1.0)
    mesh = None
    for r, world in enumerate(worlds):
        for k, name in enumerate(names):
            ax = axes[r, k]
            f = world["flights"][name]
            mesh = ax.pcolormesh(xe, ye, np.clip(np.asarray(f["p"]).T, PROBABILITY_FLOOR, 1.0),
                                 cmap="magma_r", norm=norm, **cell_edges(g.nx, g.ny, 0.15))
            xy = (np.asarray(f["cells"], dtype=float) + 0.5) * c
            ax.plot(xy[:, 0], xy[:, 1], color="#1b9e77", lw=1.6, marker="o", ms=2.5)
            ax.plot(*xy[0], marker="s", color="#1b9e77", ms=6, ls="none")
            sx, sy = ((np.asarray(world["source"], dtype=float) + 0.5) * c)
            ax.plot(sx, sy, marker="x", color="cyan", ms=9, mew=2.2, ls="none")
            # the wind blows toward (sin(D - 180), cos(D - 180)): an arrow in the corner no
            # named start uses (the north-east; the upwind start's had hidden it under the
            # path), outlined in white to show on dark cells, and under the paths (the grid
            # survey's turns at cell (8, 8), which it had covered)
            d = math.radians(world["wind_direction_deg"] - 180.0)
            # one length for both components: the axes are equal, so a length per axis
            # would turn the arrow on a grid that is not square
            x0, y0, length = 0.85 * g.nx * c, 0.85 * g.ny * c, 0.1 * min(g.nx, g.ny) * c
            ax.annotate("", xy=(x0 + length * math.sin(d), y0 + length * math.cos(d)),
                        xytext=(x0, y0),
                        arrowprops=dict(arrowstyle="->", color="#2166ac", lw=1.5,
                                        path_effects=[patheffects.withStroke(
                                            linewidth=3.5, foreground="white")]),
                        zorder=1.5)
            ax.set_title(f"{name}\n{f.get('text', '')}", fontsize=8)
            ax.set_aspect("equal")
            # no tick at the right edge: it ran into the next panel's 0 ("1000 0")
            ax.xaxis.set_major_locator(MaxNLocator(nbins=3, prune="upper"))
            if r == len(worlds) - 1:
                ax.set_xlabel("x [m]")
            if k == 0:
                ax.set_ylabel(f"{world['label']}\ny [m]", fontsize=8)
    cb = fig.colorbar(mesh, ax=axes.ravel().tolist(), shrink=0.8, extend="min")
    floor_ticks(cb)
    cb.set_label("final posterior probability of the source's cell")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
