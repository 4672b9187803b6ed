"""Figures of a survey with the source at an unknown cell: where the belief puts the source
as a flight goes on, and the scores of each policy after every observation.

Plain data in (arrays, dicts), PNG out; built on :class:`matplotlib.figure.Figure` without
pyplot like :mod:`fluxpilot.viz.figures`.
"""

from __future__ import annotations

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from fluxpilot.config.scenario import Scenario
from fluxpilot.viz.figures import (PATH_COLOURS, PROBABILITY_FLOOR, cell_edges, cell_map,
                                   draw_hover_counts, floor_ticks, label_colours, path_cells,
                                   plain_log_axis)

__all__ = ["METRIC_LABELS", "location_maps_figure", "metric_curves_figure"]

METRIC_LABELS = {
    "crps": "flux CRPS [mg m$^{-2}$ s$^{-1}$]",
    "p_true_cell": "P(true cell)",
    "map_correct": "share of flights with the right MAP cell",
    "location_error_m": "location error (posterior mean) [m]",
    "coverage_90": "90% flux interval coverage (share)",
}


def location_maps_figure(scenario: Scenario, cells, maps: dict, *, true_cell, title: str = "",
                         mark: str = "source") -> Figure:
    """The location posterior after chosen observations of one flight, with its path.

    Parameters
    ----------
    scenario : Scenario
    cells : array_like of int, shape (observations, 2)
        The flight's observation cells.
    maps : dict of int to ndarray (nx, ny)
        Observation number (1-based) -> posterior probability of the source in each cell.
    true_cell : (int, int)
        The cell to mark: where the source is (a simulation) or the most probable one.
    mark : str
        The legend's name of that mark.
    """
    g = scenario.grid
    c = g.cell_size_m
    cells = path_cells(cells, scenario, "`cells`")
    path_cells([true_cell], scenario, "`true_cell`")
    if not maps:
        raise ValueError("`maps` is empty: give at least one observation number -> map")
    maps = {step: cell_map(p, scenario, f"the map after observation {step}")
            for step, p in maps.items()}
    for step in maps:
        if not (isinstance(step, (int, np.integer)) and 1 <= step <= len(cells)):
            raise ValueError(f"`maps` keys are observation numbers 1 to {len(cells)} (the "
                             f"path's), got {step!r}")
    xe, ye = np.arange(g.nx + 1) * c, np.arange(g.ny + 1) * c
    # the height follows the maps' shape (a 14 x 5 grid had a thin strip under its title)
    fig = Figure(figsize=(3.4 * len(maps) + 1.0, 0.9 + 2.7 * min(1.5, max(0.6, g.ny / g.nx))),
                 layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(maps), sharey=True))
    xy = (cells + 0.5) * c
    norm = LogNorm(vmin=PROBABILITY_FLOOR, vmax=1.0)
    mesh = None
    for ax, (step, p) in zip(axes, maps.items()):
        mesh = ax.pcolormesh(xe, ye, np.clip(p.T, PROBABILITY_FLOOR, 1.0), cmap="magma_r",
                             norm=norm, **cell_edges(g.nx, g.ny, 0.2))
        ax.plot(xy[:step, 0], xy[:step, 1], color=PATH_COLOURS[2], lw=1.6, marker="o", ms=3,
                label="path so far")
        ax.plot(*xy[0], marker="s", color=PATH_COLOURS[2], ms=6, ls="none")
        draw_hover_counts(ax, cells[:step], c, colour=PATH_COLOURS[2])
        ax.plot((true_cell[0] + 0.5) * c, (true_cell[1] + 0.5) * c, marker="x", color="cyan",
                ms=10, mew=2.5, ls="none", label=mark)
        ax.set_title(f"after observation {step}", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
    axes[0].set_ylabel("y [m]")
    # below the maps: inside one it hid the cells under it (the mark in a corner)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=2,
               fontsize=7, frameon=False)
    # open below: the cells under the floor (most, many exactly 0) are drawn in its colour
    cb = fig.colorbar(mesh, ax=axes.tolist(), shrink=0.85, extend="min")
    floor_ticks(cb)
    cb.set_label("posterior probability of the source's cell")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def metric_curves_figure(curves: dict, *, metrics=("crps", "p_true_cell", "location_error_m",
                                                   "coverage_90"), title: str = "",
                         colours: dict | None = None) -> Figure:
    """Each metric after every observation, one line per policy.

    Parameters
    ----------
    curves : dict of str to dict of str to array_like
        Policy -> metric -> mean over flights after each observation.
    colours : dict of str to colour, optional
        Each policy's colour (default :func:`~fluxpilot.viz.figures.label_colours` in the
        curves' order).
    """
    colours = {**label_colours(curves), **(colours or {})}
    metrics = tuple(metrics)
    unknown = [m for m in metrics if m not in METRIC_LABELS]
    if not metrics or unknown or not curves:
        raise ValueError(f"metric_curves_figure needs curves and metrics among "
                         f"{', '.join(METRIC_LABELS)}; got metrics {list(metrics)}"
                         + (" and no curves" if not curves else ""))
    for name, by in curves.items():
        missing = [m for m in metrics if m not in by]
        if missing:
            raise ValueError(f"the curves of {name!r} have no {', '.join(missing)}")
    fig = Figure(figsize=(3.6 * len(metrics), 3.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(metrics)))
    styles = ("-", "--", "-.", ":")
    for ax, m in zip(axes, metrics):
        for i, (name, by) in enumerate(curves.items()):
            y = np.asarray(by[m], dtype=float)
            ax.plot(np.arange(1, y.size + 1), y, color=colours[name], ls=styles[i % 4], lw=1.5,
                    label=name)
        if m == "crps":
            ax.set_yscale("log")
            plain_log_axis(ax.yaxis)
        if m == "coverage_90":
            ax.axhline(0.9, color="0.5", lw=0.8, ls=":")
        ax.set_xlabel("observation number")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))   # no observation 2.5
        ax.set_ylabel(METRIC_LABELS[m], fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
