"""Figures (matplotlib; PNG, PDF or SVG by the file's extension; units on every axis).

Figures are built on :class:`matplotlib.figure.Figure` directly, without pyplot, so they work
on machines without a display and never touch global plotting state.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.ticker import FuncFormatter, MaxNLocator, NullFormatter
from matplotlib.figure import Figure
from matplotlib.transforms import offset_copy

from fluxpilot.config.scenario import Scenario
from fluxpilot.config.stability import STABILITY_LETTERS
from fluxpilot.errors import InputFileError
from fluxpilot.files import atomic_path
from fluxpilot.model.footprint import Footprint, build_footprint, plume_parameters
from fluxpilot.model.plume import concentration_ppm, flux_to_emission

__all__ = ["FIGURE_FORMATS", "crps_by_step_figure", "draw_field", "draw_path", "field_figure",
           "figure_format", "label_colours", "learning_curves_figure", "moving_average",
           "path_figure", "reward_figure", "save_figure"]

PATH_COLOURS = ("#d95f02", "#1b9e77", "#7570b3", "#e7298a", "#66a61e", "#e6ab02")
LINE_STYLES = ("-", "--", ":", "-.")
MARKERS = ("o", "s", "^", "D", "v", "P")
FIGURE_FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg"}
"""File extensions a figure may be written to, and the format each names."""


def figure_format(path) -> str:
    """The format (``png``, ``pdf`` or ``svg``) that ``path``'s extension names.

    Raises
    ------
    InputFileError
        Any other extension, or none.

    Examples
    --------
    >>> figure_format("field.PDF")
    'pdf'
    """
    from pathlib import Path

    suffix = Path(str(path)).suffix.lower()
    if suffix not in FIGURE_FORMATS:
        raise InputFileError(f"{str(path)[:200]}: a figure is written as PNG, PDF or SVG, chosen "
                             f"by the extension (.png, .pdf, .svg); got "
                             f"{repr(suffix[:20]) if suffix else 'no extension'}")
    return FIGURE_FORMATS[suffix]


def save_figure(fig: Figure, path, *, force: bool = False, dpi: int = 120):
    """Write ``fig`` atomically (temporary file, then rename) in the format its extension
    names (:func:`figure_format`)."""
    fmt = figure_format(path)
    with atomic_path(path, force=force, suffix="." + fmt) as tmp:
        # a tight box: a long title or a wide colour bar's labels widen the picture rather
        # than being cut at its edge
        try:
            fig.savefig(tmp, format=fmt, dpi=dpi, metadata=_METADATA[fmt],
                        bbox_inches="tight", pad_inches=0.1)
        except OSError:
            raise
        except Exception as exc:
            # the PDF backend, closing its file after a failed write (a full disk), raises
            # its own error from the OSError: the OSError is what the user needs
            cause = exc.__context__
            while cause is not None and not isinstance(cause, OSError):
                cause = cause.__context__
            if cause is None:
                raise
            raise cause from None
    return path


# no creation date in PDF/SVG, so that a figure's bytes depend on its content only
_METADATA = {"png": None, "pdf": {"CreationDate": None}, "svg": {"Date": None}}


def _fine_field(scenario: Scenario, flux: float, n: int = 300):
    g = scenario.grid
    x = np.linspace(0, g.nx * g.cell_size_m, n)
    y = np.linspace(0, g.ny * g.cell_size_m, n)
    X, Y = np.meshgrid(x, y, indexing="xy")
    q = flux_to_emission(flux, g.cell_size_m)
    C = concentration_ppm(q, X, Y, g.altitude_m, background_ppm=scenario.weather.background_ppm,
                          **plume_parameters(scenario))
    return X, Y, C


def plain_log_axis(axis) -> None:
    """Label a log axis (``ax.yaxis``) with plain numbers, 40 rather than 4x10^1, some minor
    ticks too where the axis spans under two decades (a CRPS from 1.7 to 100 had shown only
    10 and 100), every one under half a decade."""
    from matplotlib.ticker import LogFormatter

    axis.set_major_formatter(LogFormatter())
    axis.set_minor_formatter(LogFormatter(minor_thresholds=(2, 0.4)))


PROBABILITY_FLOOR = 1e-4
"""The least probability a map of cells draws in its own colour; below it, the floor's."""


def floor_ticks(cb) -> None:
    """Ticks of a probability colour bar on a log scale from :data:`PROBABILITY_FLOOR` to 1,
    the floor's read as "<= 1e-4": the cells drawn there are mostly far below it, many exactly
    0, and a plain 10^-4 had said they were that."""
    ticks = [10.0 ** e for e in range(round(math.log10(PROBABILITY_FLOOR)), 1)]
    cb.set_ticks(ticks)
    cb.set_ticklabels([r"$\leq 10^{%d}$" % round(math.log10(ticks[0]))]
                      + [r"$10^{%d}$" % round(math.log10(t)) for t in ticks[1:-1]] + ["1"])
    cb.minorticks_off()


def log_ticks(lo: float, hi: float, most: int = 7) -> list[float]:
    """Ticks for a log colour bar from ``lo`` to ``hi`` (> 0): evenly spaced ones where the
    range is under a decade (a background of 400 ppm to a plume of 1,000: 500, 600, ...),
    else 1, 2, 5 times the powers of ten inside it, thinned to at most ``most``.

    Examples
    --------
    >>> log_ticks(400.0, 1004.0)
    [450.0, 600.0, 750.0, 900.0]
    >>> log_ticks(1.9, 550.0)
    [3.0, 10.0, 30.0, 100.0, 300.0]
    >>> log_ticks(1e-6, 204.0)
    [1e-06, 0.0001, 0.01, 1.0, 100.0]
    """
    if hi <= 10.0 * lo:
        ticks = [float(f"{v:.12g}") for v in MaxNLocator(6).tick_values(lo, hi)
                 if lo <= v <= hi]
        return ticks if len(ticks) >= 2 else [float(lo), float(hi)]
    ticks = []
    for subs in ((1.0,), (1.0, 3.0), (1.0, 2.0, 5.0)):
        found = [m * 10.0 ** e for e in range(math.floor(math.log10(lo)),
                                              math.ceil(math.log10(hi)) + 1)
                 for m in subs if lo <= m * 10.0 ** e <= hi]
        if len(found) > most and ticks:
            break
        ticks = found
    step = max(1, math.ceil(len(ticks) / most))
    return [float(f"{v:.12g}") for v in ticks[::step]]


def plain(text: str) -> str:
    r"""A user's text (a scenario's name, a start's, a run's) as matplotlib shows it
    verbatim: a ``$`` would begin math markup, garbling ``a $5 and $6`` and raising on
    ``$\foo$``.

    Examples
    --------
    >>> plain("site $5")
    'site \\$5'
    """
    return str(text).replace("$", r"\$")


MIN_LABELLED_CELLS = 4
"""A map fewer cells across than this, either way, has no room for the isoline's own label
(it ran past a 12 x 2 map's top edge): the legend alone gives its ppm."""


def _inmost_point(cs, g) -> tuple[float, float]:
    """The point of the contour ``cs`` farthest inside the grid's domain (m), for its label:
    matplotlib's own placement put it where the line meets the edge of a narrow map, and
    the axes cut it ("408.7 p")."""
    pts = np.concatenate([seg for seg in cs.allsegs[0] if len(seg)])
    w, h = g.nx * g.cell_size_m, g.ny * g.cell_size_m
    inside = np.minimum(np.minimum(pts[:, 0], w - pts[:, 0]) / w,
                        np.minimum(pts[:, 1], h - pts[:, 1]) / h)
    x, y = pts[int(np.argmax(inside))]
    return float(x), float(y)


def draw_field(ax, scenario: Scenario, flux: float, *, log: bool = False, colorbar: bool = True,
               isoline: bool = True, footprint: Footprint | None = None):
    """Draw the noise-free field at ``flux`` (mg m^-2 s^-1) as cells on ``ax`` (axes in m).

    Marks the source with a cross and draws the isoline at background + observation noise sd.
    ``footprint`` is the scenario's, if the caller has it (built here otherwise).
    """
    g = scenario.grid
    field = (build_footprint(scenario) if footprint is None else footprint).field(flux)
    xe = np.arange(g.nx + 1) * g.cell_size_m
    ye = np.arange(g.ny + 1) * g.cell_size_m
    bg = scenario.weather.background_ppm
    # no background (background_ppm = 0): four decades below the peak, not 1e-6 ppm, or a
    # cell of no signal is coloured as if it had some
    low = bg if bg > 0 else max(float(field.max()) * 1e-4, 1e-6)
    norm = LogNorm(vmin=low, vmax=max(field.max(), low * 1.001 + 1e-6)) if log else None
    mesh = ax.pcolormesh(xe, ye, field.T, cmap="Reds", norm=norm,
                         **cell_edges(g.nx, g.ny, 0.3))
    if colorbar:
        # as tall as a map wider than high (nx = 24, ny = 5 had a bar thrice its height)
        cb = ax.figure.colorbar(mesh, ax=ax, shrink=min(1.0, max(0.3, g.ny / g.nx)))
        cb.set_label(f"{scenario.gas.name} concentration [ppm{', log scale' if log else ''}]")
        if log:  # plain numbers rather than 6x10^2 on a log scale
            cb.set_ticks(log_ticks(norm.vmin, norm.vmax))
            cb.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            cb.ax.yaxis.set_minor_formatter(NullFormatter())
            cb.minorticks_off()     # unlabelled log minor ticks between the labelled ones
    if isoline:
        level = bg + scenario.sensor.observation_sd_ppm
        X, Y, C = _fine_field(scenario, flux)
        if C.max() > level:
            cs = ax.contour(X, Y, C, levels=[level], colors="0.3", linewidths=1.2)
            text = f"{level:.{scenario.sensor.display_decimals}f} ppm"
            if min(g.nx, g.ny) >= MIN_LABELLED_CELLS:
                ax.clabel(cs, fmt={level: text}, fontsize=8, manual=[_inmost_point(cs, g)])
            # what the line is, in the legend: where the plume first rises above the noise
            ax.plot([], [], color="0.3", lw=1.2, label=f"background + observation sd ({text})")
    # under the path drawn over the map (lines are at zorder 2): a path's dot in the source's
    # cell and its hover count stay visible
    ax.plot(scenario.source.x_m, scenario.source.y_m, marker="x", color="black", ms=9, mew=2,
            ls="none", label="source", zorder=1.9)
    ax.set_xlim(0, g.nx * g.cell_size_m)
    ax.set_ylim(0, g.ny * g.cell_size_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return mesh


def map_legend(ax, *, fontsize: float, ncol: int = 4):
    """The legend of a map, below it: inside, it would hide the cells under it (a path's end
    or the most probable cell in a corner). At most ``ncol`` columns."""
    handles, labels = ax.get_legend_handles_labels()
    # a fixed distance below the axes (the tick labels, the x label and their pads at the
    # default 10 pt): a share of the axes' height put it over the label on a grid wider than
    # it is long
    below = offset_copy(ax.transAxes, fig=ax.figure, y=-36.0, units="points")
    return ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0),
                     bbox_transform=below, ncol=min(ncol, max(1, len(labels))), fontsize=fontsize,
                     frameon=False)


def path_cells(cells, scenario: Scenario, what: str = "the path") -> np.ndarray:
    """A path's cells checked for drawing: int64 ``(n, 2)``, ``n >= 1``, each an integer cell
    of the grid; a ValueError naming ``what`` otherwise (a line off the axes, a third column
    dropped or cells between centres had been drawn without a word)."""
    from fluxpilot.survey.simulate import checked_cells

    try:
        c = checked_cells(cells, scenario)
    except ValueError as exc:
        raise ValueError(f"{what}: {exc}") from None
    if len(c) == 0:
        raise ValueError(f"{what} has no cells: give at least one (i, j)")
    return c


def cell_map(p, scenario: Scenario, what: str) -> np.ndarray:
    """A map of probabilities over the grid's cells checked for drawing: shape ``(nx, ny)``,
    finite, in [0, 1]; a ValueError naming ``what`` otherwise."""
    g = scenario.grid
    a = np.asarray(p, dtype=float)
    if a.shape != (g.nx, g.ny):
        raise ValueError(f"{what} must be shaped (nx, ny) = ({g.nx}, {g.ny}), got {a.shape}")
    if not (np.all(np.isfinite(a)) and a.min() >= 0.0 and a.max() <= 1.0 + 1e-9):
        raise ValueError(f"{what} must hold probabilities in [0, 1], got values from "
                         f"{np.nanmin(a):g} to {np.nanmax(a):g}")
    return a


def draw_path(ax, scenario: Scenario, cells: Sequence[Sequence[int]], *, colour: str, label: str,
              dots: bool = False, lw: float = 2.0, offset: float = 0.0, ls: str = "-",
              hovers: bool = True, hover_slot: int = 0):
    """Draw a path of cell indices over a field drawn by :func:`draw_field`.

    ``offset`` (m) shifts the line so that paths sharing cells stay visible side by side;
    ``hovers`` writes, in the path's colour, the number of observations taken in every cell
    it observes more than once (``x6``), in corner ``hover_slot`` of the cell
    (:func:`draw_hover_counts`) so that the counts of several paths in one cell do not cover
    each other.
    """
    c = scenario.grid.cell_size_m
    cells = path_cells(cells, scenario, f"path {label!r}")
    xy = (cells + 0.5) * c + offset
    ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=lw, ls=ls, alpha=0.85, label=plain(label),
            zorder=4)
    ax.plot(xy[0, 0], xy[0, 1], marker="s", color=colour, ms=7, ls="none", zorder=4.5)
    if dots:
        ax.plot(xy[:, 0], xy[:, 1], marker="o", color=colour, ms=4, ls="none", zorder=4.5)
    if hovers:
        draw_hover_counts(ax, cells, c, colour=colour, slot=hover_slot)


EDGED_CELLS = 60
"""Most cells across a map whose cells get white edges: beyond, a cell is a few pixels wide
and its edges hid it (a 200 x 200 grid's map was white, its one probable cell unseen)."""


def cell_edges(nx: int, ny: int, linewidth: float) -> dict:
    """``pcolormesh`` keywords for a map of ``nx`` x ``ny`` cells: white edges of ``linewidth``
    points, none over :data:`EDGED_CELLS` cells across."""
    if max(int(nx), int(ny)) > EDGED_CELLS:
        return {"edgecolors": "none", "linewidth": 0.0}
    return {"edgecolors": "white", "linewidth": linewidth}


def draw_hover_counts(ax, cells: np.ndarray, cell_size_m: float, *, colour: str, slot: int = 0):
    """Write ``xn`` in every cell that ``cells`` (int ``(n, 2)``) observes ``n > 1`` times, in
    ``colour``, in corner ``slot`` (0-2: top left, top right, bottom left) of the cell: a dot
    drawn over a dot does not show that the drone hovered there. The corners leave the
    cell's centre, where the paths arrive, free (three lines down its middle had hidden
    them)."""
    c = cell_size_m
    cells_t = [tuple(int(v) for v in cell) for cell in cells]
    (fx, ha), (fy, va) = _HOVER_CORNERS[slot % 3]
    for cell in dict.fromkeys(cells_t):
        n = cells_t.count(cell)
        if n > 1:
            ax.text((cell[0] + fx) * c, (cell[1] + fy) * c, f"\u00d7{n}",
                    color=colour, fontsize=6, fontweight="bold", ha=ha, va=va,
                    bbox=dict(boxstyle="round,pad=0.04", fc="white", ec="none", alpha=0.8),
                    zorder=5)


_HOVER_CORNERS = (((0.05, "left"), (0.95, "top")), ((0.95, "right"), (0.95, "top")),
                  ((0.05, "left"), (0.05, "bottom")))
"""Where :func:`draw_hover_counts` writes a count of slot 0, 1, 2 in a cell (a share of the
cell from its lower left corner, and the text's alignment)."""


def _marker_legend(ax, dots: bool = False) -> None:
    """Legend entries for the marks every path shares: its start square and, with
    ``dots``, its observations' dots (drawn in each path's colour)."""
    ax.plot([], [], marker="s", color="0.35", ms=7, ls="none", label="start")
    if dots:
        ax.plot([], [], marker="o", color="0.35", ms=4, ls="none", label="observations")


def wind_words(scenario: Scenario) -> str:
    """``wind 4 m/s from 320 deg, class B`` for a scenario of one weather (the map's field
    and plume follow it), as the inference figure says it; ``""`` where a value is drawn per
    flight."""
    w = scenario.weather
    values = (w.wind_speed_m_s, w.wind_direction_deg, w.stability)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return ""
    letter = STABILITY_LETTERS.get(int(w.stability), str(w.stability))
    return (f"wind {w.wind_speed_m_s:.3g} m/s from {w.wind_direction_deg:.0f} deg, "
            f"class {letter}")


def field_figure(scenario: Scenario, flux: float, *, footprint: Footprint | None = None
                 ) -> Figure:
    """Heatmap of the concentration field at ``flux`` with the source and the noise isoline."""
    fig = Figure(figsize=(6.4, 5.2), layout="constrained")
    ax = fig.add_subplot()
    # log colours, as a path's map: a field of 400 to 20,000 ppm had shown its hotspot alone
    draw_field(ax, scenario, flux, log=True, footprint=footprint)
    wind = wind_words(scenario)
    ax.set_title(f"{plain(scenario.name)}: field at {flux:g} mg m$^{{-2}}$ s$^{{-1}}$, "
                 f"z = {scenario.grid.altitude_m:g} m" + (f"\n{wind}" if wind else ""),
                 fontsize=10)
    map_legend(ax, fontsize=8)
    return fig


def path_figure(scenario: Scenario, paths: dict, *, title: str = "", flux: float | None = None,
                footprint: Footprint | None = None) -> Figure:
    """Paths (label -> list of cells) over the field at ``flux`` (default: the evaluation
    flux, or the prior median where evaluation fluxes are drawn from the prior)."""
    flux = scenario.evaluation.flux if flux is None else flux
    if isinstance(flux, str) and flux == "prior":
        flux = scenario.prior.median
    fig = Figure(figsize=(6.4, 5.2), layout="constrained")
    ax = fig.add_subplot()
    draw_field(ax, scenario, flux, log=True, footprint=footprint)
    for i, (label, cells) in enumerate(paths.items()):
        draw_path(ax, scenario, cells, colour=PATH_COLOURS[i % len(PATH_COLOURS)], label=label,
                  dots=True, offset=(i - (len(paths) - 1) / 2) * 0.06 * scenario.grid.cell_size_m,
                  ls=LINE_STYLES[i % len(LINE_STYLES)], hover_slot=i)
    _marker_legend(ax, dots=True)
    wind = wind_words(scenario)
    ax.set_title(f"{title or plain(scenario.name) + ': flight paths'}\nover the field at "
                 f"{flux:.4g} mg m$^{{-2}}$ s$^{{-1}}$" + (f", {wind}" if wind else ""),
                 fontsize=10)
    map_legend(ax, fontsize=8, ncol=3)      # four columns were wider than the figure
    return fig


def moving_average(x, window: int) -> np.ndarray:
    """Trailing moving average over ``window`` values (over fewer at the start), same length.

    Examples
    --------
    >>> moving_average([1.0, 2.0, 3.0, 4.0], 2).tolist()
    [1.0, 1.5, 2.5, 3.5]
    """
    x = np.asarray(x, dtype=float)
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(1, x.size + 1)
    lo = np.maximum(i - int(window), 0)
    return (c[i] - c[lo]) / (i - lo)


def label_colours(labels) -> dict[str, str]:
    """One colour per label in order, matplotlib's ten defaults (``C0``, ``C1``, ...): a
    report passes the same mapping to each of its figures, so that a policy keeps its colour
    from the learning curves to the curves by observation.

    Examples
    --------
    >>> label_colours(["PPO", "DQN", "PPO"])
    {'PPO': 'C0', 'DQN': 'C1'}
    """
    return {name: f"C{i % 10}" for i, name in enumerate(dict.fromkeys(labels))}


def learning_curves_figure(curves: dict, *, window: int = 1000, points: int = 3000,
                           ylabel: str | None = None, colours: dict | None = None,
                           taught: dict | None = None) -> Figure:
    """Learning curves: the moving average of the sum of rewards per episode.

    ``curves`` maps a label to the returns of every episode. Without ``ylabel`` each curve's
    returns are first scaled to [0, 1] by their own minimum and maximum and then averaged, the
    order of the paper's Fig. 2 ("the range normalized sum of rewards per episode ... a moving
    average over 1,000 episodes is shown"), so rewards of different units share one axis; with
    it (curves of one reward) they are drawn as they are, in the units the label names.
    ``colours`` maps labels to colours (default :func:`label_colours` in the curves' order).
    ``taught`` maps a label to its first episodes flown by a teacher (PPO's ``teacher``), not
    by the policy: drawn dotted and averaged apart from the policy's own, and said in the
    legend (they had read as the policy's early returns).
    """
    taught = {k: int(v) for k, v in (taught or {}).items() if v}
    colours = {**label_colours(curves), **(colours or {})}
    if not curves:
        raise ValueError("`curves` is empty: give at least one label -> returns")
    fig = Figure(figsize=(7.0, 4.2), layout="constrained")
    ax = fig.add_subplot()
    for i, (label, returns) in enumerate(curves.items()):
        r = np.asarray(returns, dtype=float)
        if r.ndim != 1 or r.size == 0 or not np.all(np.isfinite(r)):
            raise ValueError(f"the returns of {label!r} must be a non-empty 1-D array of "
                             f"finite numbers (one per episode), got shape {r.shape}")
        name = label
        if ylabel is None:
            lo, hi = r.min(), r.max()
            # a constant curve has no range: drawn at mid-height, said in the legend (at 0
            # it read as the worst of the rewards)
            r = (r - lo) / (hi - lo) if hi > lo else np.full_like(r, 0.5)
            if not hi > lo:
                name = f"{label} (constant {lo:.4g})"
        n_t = min(taught.get(label, 0), r.size)
        step = max(1, r.size // points)
        ep = np.arange(1, r.size + 1)
        ls = LINE_STYLES[i % len(LINE_STYLES)]
        # the first window - 1 averages are over fewer episodes (noisier): left out where the
        # curve is long enough to show without them
        if n_t:
            mt = moving_average(r[:n_t], window)
            first = window - 1 if n_t > 4 * window else 0
            ax.plot(ep[:n_t][first::step], mt[first::step], color=colours[label], lw=1.0,
                    ls=ls, alpha=0.4)
            name = f"{name} (faint: its first {n_t:,} episodes, flown by the teacher)"
        m = moving_average(r[n_t:], window)
        first = window - 1 if m.size > 4 * window else 0
        ax.plot(ep[n_t:][first::step], m[first::step], color=colours[label], lw=1.4, ls=ls,
                label=name)
    ax.set_xlabel("episode")
    if ylabel is None:
        ax.set_ylabel(f"range-normalised sum of rewards\n({window}-episode moving average)")
        ax.set_ylim(-0.05, 1.05)
    else:
        ax.set_ylabel(f"{ylabel}\n({window}-episode moving average)")
    ax.grid(alpha=0.3)
    # below the axes, as a map's: inside, a legend of long labels (a teacher's note, a wind
    # range) had covered a whole curve, washed out as a teacher's faint part is
    labels = ax.get_legend_handles_labels()[1]
    map_legend(ax, fontsize=8, ncol=1 if max(map(len, labels)) > 40 else 3)
    return fig


def reward_figure(scenario: Scenario, title: str, paths: dict, grid_cells, posteriors: dict,
                  *, flux: float, grid_posterior=None, footprint: Footprint | None = None,
                  colours: dict | None = None) -> Figure:
    """Left: field (log colours) with the paths from each start and the grid survey in grey,
    each path in its own colour and line style, shifted sideways where paths share cells,
    with the number of observations in every cell observed more than once (``x6``).
    Right: prior, true flux and the lognormal fits of individual flights' final posteriors.

    ``paths`` maps a start label to its cells; ``posteriors`` maps the same labels to
    ``(log_means, log_sds)`` arrays of the flights to draw; ``grid_posterior`` likewise;
    ``colours`` maps labels to colours (default :data:`PATH_COLOURS` in order).
    """
    colours = dict(colours or {})
    for i, label in enumerate(paths):
        colours.setdefault(label, PATH_COLOURS[i % len(PATH_COLOURS)])
    from scipy import stats

    fig = Figure(figsize=(12.0, 4.8), layout="constrained")
    ax0, ax1 = fig.subplots(1, 2, width_ratios=[1.1, 1.0])
    draw_field(ax0, scenario, flux, log=True, footprint=footprint)
    gx = (path_cells(grid_cells, scenario, "`grid_cells`") + 0.5) * scenario.grid.cell_size_m
    ax0.plot(gx[:, 0], gx[:, 1], color="0.6", lw=1.2, label="grid path")
    ax0.plot(gx[:, 0], gx[:, 1], "o", color="0.5", ms=4)
    n = len(paths)
    for i, (label, cells) in enumerate(paths.items()):
        draw_path(ax0, scenario, cells, colour=colours[label], label=label,
                  offset=(i - (n - 1) / 2) * 0.08 * scenario.grid.cell_size_m,
                  ls=LINE_STYLES[i % len(LINE_STYLES)], hover_slot=i)
    _marker_legend(ax0)
    ax0.set_title(title)
    map_legend(ax0, fontsize=7)

    p = scenario.prior
    hi = 2.0 * flux
    x = np.linspace(hi / 4000, hi, 4000)
    ax1.plot(x, stats.lognorm.pdf(x, s=p.log_sd, scale=p.median), color="black", lw=2,
             label="prior")
    ax1.axvline(flux, color="black", ls="--", lw=1.5, label="true flux")
    peak = 0.0
    groups = list(posteriors.items()) + ([("grid path", grid_posterior)] if grid_posterior else [])
    for i, (label, (means, sds)) in enumerate(groups):
        colour = "0.6" if label == "grid path" else colours[label]
        for j, (m, s) in enumerate(zip(means, sds)):
            y = stats.lognorm.pdf(x, s=max(s, 1e-6), scale=np.exp(m))
            peak = max(peak, float(np.nanmax(y)))
            # dotted: the grid's grey had been hard to tell from a start's colour
            ax1.plot(x, y, color=colour, alpha=0.45, lw=1, label=label if j == 0 else None,
                     ls=":" if label == "grid path" else "-")
    ax1.set_xlim(0, hi)
    ax1.set_xlabel(f"source flux [mg {scenario.gas.name} m$^{{-2}}$ s$^{{-1}}$]")
    ax1.set_ylabel("probability density [(mg m$^{-2}$ s$^{-1}$)$^{-1}$]")
    shown = max((len(means) for means, _ in posteriors.values()), default=0)
    ax1.set_title(f"prior and final posteriors of {shown} flight{'s' * (shown != 1)} per path "
                  "(lognormal fits)")
    ax1.legend(loc="upper left", fontsize=8)
    return fig


def crps_by_step_figure(rows: list[dict], starts: list[str], *,
                        labels: dict | None = None, colours: dict | None = None) -> Figure:
    """Mean CRPS after each observation, one panel per start, one line per policy.

    ``rows`` are dicts with keys ``policy``, ``start`` (name) and ``crps_by_step``;
    ``labels`` maps policy names to legend names (e.g. ``rl-kl`` to ``r = D_KL``). Trained
    policies (``rl-*``) are solid lines told apart by their markers, placed at different
    observations, so that policies flying the same path, whose lines coincide, stay visible.
    ``colours`` maps legend names to colours (default :func:`label_colours` in the rows'
    order).
    """
    labels = labels or {}
    if not starts or not rows:
        raise ValueError("crps_by_step_figure needs at least one start and one row")
    fig = Figure(figsize=(4.2 * len(starts), 4.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(starts), sharey=True))
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    colours = {**label_colours(labels.get(p, p) for p in policies), **(colours or {})}
    rl = [p for p in policies if p.startswith("rl-")]
    others = [p for p in policies if p not in rl]
    dashes = ("--", "-.", ":", (0, (5, 1, 1, 1)), (0, (1, 3)))
    styles = {}
    for i, p in enumerate(policies):
        if p in rl:
            k = rl.index(p)
            styles[p] = dict(color=colours[labels.get(p, p)], ls="-", marker=MARKERS[k % 6],
                             ms=5, markevery=(k, len(rl)), lw=1.5 + 0.8 * (len(rl) - 1 - k))
        else:
            styles[p] = dict(color=colours[labels.get(p, p)],
                             ls=dashes[others.index(p) % len(dashes)], lw=1.3)
    for ax, start in zip(axes, starts):
        for r in rows:
            if r["start"] != start:
                continue
            y = np.asarray(r["crps_by_step"])
            ax.plot(np.arange(1, y.size + 1), y, alpha=0.9, label=labels.get(r["policy"],
                                                                              r["policy"]),
                    **styles[r["policy"]])
        ax.set_yscale("log")
        plain_log_axis(ax.yaxis)
        ax.set_xlabel("observation number")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))   # no observation 2.5
        ax.set_title(f"start {start}")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("mean CRPS [mg m$^{-2}$ s$^{-1}$]")
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=8, loc="outside lower center", ncol=min(4, len(names)))
    return fig
