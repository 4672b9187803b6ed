"""The sensitivity figure of a sweep: final CRPS against each varied scenario key.

Plain data in (:class:`SensitivityPanel`, built by
:func:`fluxpilot.experiments.sensitivity.sensitivity_panels`), a
:class:`matplotlib.figure.Figure` out, without pyplot.
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator, ScalarFormatter

from fluxpilot.viz.figures import PATH_COLOURS, plain

__all__ = ["SensitivityLine", "SensitivityPanel", "sensitivity_figure"]

CRPS_LABEL = "final CRPS [mg m$^{-2}$ s$^{-1}$]"


def _plain(v, _pos=None) -> str:
    """A tick as a plain number (``20``, ``0.5``), not ``2 x 10^1``."""
    return f"{v:g}"


def _plain_2_5(v, _pos=None) -> str:
    """Label the minor log ticks at 2 and 5 times a power of ten only."""
    lead = f"{v:.0e}"[0]
    return f"{v:g}" if lead in "25" else ""


@dataclass(frozen=True)
class SensitivityLine:
    """One policy's points on one panel.

    Attributes
    ----------
    label : str
        The policy (``rl-crps``, ``tomax``).
    x : ndarray, shape (points,)
        Positions on the panel's x axis.
    mean, err : ndarray, shape (points,)
        Final CRPS (mg m^-2 s^-1) and its standard error (the error bar, +- 1 se).
    """

    label: str
    x: np.ndarray
    mean: np.ndarray
    err: np.ndarray


@dataclass(frozen=True)
class SensitivityPanel:
    """One varied key: its axis label (with units), the lines, optional tick labels.

    ``ticks`` is ``(positions, labels)`` for categorical axes (stability letters, names);
    ``log_x`` draws the x axis on a log scale; ``note`` says how the other axes were held.
    """

    key: str
    xlabel: str
    lines: Sequence[SensitivityLine]
    ticks: tuple | None = None
    log_x: bool = False
    note: str = ""


def sensitivity_figure(panels: Sequence[SensitivityPanel], *, title: str = "",
                       ylabel: str = CRPS_LABEL) -> Figure:
    """Final CRPS against each panel's key, one line (colour) per policy, +- 1 se bars.

    Parameters
    ----------
    panels : sequence of SensitivityPanel
        One panel per varied scenario key (at least one).
    title : str
        Suptitle (the sweep's name and its budget).
    ylabel : str
        The y axis of every panel (final CRPS with its unit by default).
    """
    if not panels:
        raise ValueError("a sensitivity figure needs at least one panel")
    n = len(panels)
    cols = 1 if n == 1 else 2 if n <= 4 else 3
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(4.6 * cols, 3.6 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    labels = sorted({ln.label for p in panels for ln in p.lines},
                    key=lambda s: (not s.startswith("rl-"), s))
    colour = {lab: PATH_COLOURS[i % len(PATH_COLOURS)] for i, lab in enumerate(labels)}
    markers = "osD^vP*X"
    means = np.concatenate([ln.mean for p in panels for ln in p.lines] or [np.ones(1)])
    positive = means[np.isfinite(means) & (means > 0)]
    log_y = positive.size > 0 and positive.max() / positive.min() >= 20
    for k, (ax, panel) in enumerate(zip(axes.flat, panels)):
        xs = np.unique(np.concatenate([ln.x for ln in panel.lines] or [np.zeros(0)]))
        # dodge the lines a little so that their error bars do not hide each other
        if panel.log_x and xs.size:
            spread = np.log(xs.max() / xs.min()) if xs.size > 1 else 1.0
        else:
            spread = (xs.max() - xs.min()) if xs.size > 1 else 1.0
        for i, ln in enumerate(sorted(panel.lines, key=lambda ln: labels.index(ln.label))):
            shift = 0.012 * spread * (labels.index(ln.label) - (len(labels) - 1) / 2)
            x = ln.x * np.exp(shift) if panel.log_x else ln.x + shift
            ax.errorbar(x, ln.mean, yerr=ln.err, color=colour[ln.label],
                        marker=markers[labels.index(ln.label) % len(markers)], ms=4.5, lw=1.4,
                        capsize=3, label=ln.label)
        if panel.log_x:
            ax.set_xscale("log")
            ax.xaxis.set_major_locator(FixedLocator(xs))
            ax.xaxis.set_minor_locator(NullLocator())
            ax.xaxis.set_major_formatter(ScalarFormatter())
        if panel.ticks is not None:
            ax.set_xticks(panel.ticks[0], [plain(t) for t in panel.ticks[1]])
        elif not panel.log_x and xs.size <= 8:
            ax.set_xticks(xs)
        if log_y:
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(FuncFormatter(_plain))
            ax.yaxis.set_minor_formatter(FuncFormatter(_plain_2_5))
        ax.set_xlabel(panel.xlabel)
        ax.set_ylabel(ylabel)
        if panel.note:
            ax.set_title(panel.note, fontsize=9, color="0.35")
        ax.grid(True, which="major", color="0.9", lw=0.6)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    seen: dict[str, object] = {}
    for ax in axes.flat[:n]:
        for h, name in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(name, h)
    names = sorted(seen, key=labels.index)
    fig.legend([seen[s] for s in names], names, loc="outside lower center",
               ncols=min(len(names), 6), frameon=False)
    if title:
        # about 11 characters per inch at this size: a one-panel figure wraps the title
        # rather than cutting it at both edges
        width = max(40, int(11 * 4.6 * cols))
        fig.suptitle(textwrap.fill(title, width), fontsize=11)
    return fig
