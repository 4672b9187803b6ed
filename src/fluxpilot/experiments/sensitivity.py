"""The sensitivity of a sweep: final CRPS against each varied scenario key, per policy.

A point of a line is the mean over seeds of the cells' mean final CRPS (the flights of every
start pooled), with a standard error from the seeds and the flights (:func:`combine_seeds`).
In a one-at-a-time sweep the other axes are at the base scenario's values; in a grid the
point averages over the other axes' combinations (a main effect). Those combinations fly the
same flights (common random numbers), so their means are correlated, strongly where an axis
changes the scores little: the error of their mean comes from the flight-by-flight means
(:func:`paired_strata`), else from the bound of :func:`combine_strata`. A point some of whose
cells (seeds, combinations) are not done is left out, and its panel says so.
The figure itself is :func:`fluxpilot.viz.sweep.sensitivity_figure`; this module computes
its plain data.
"""

from __future__ import annotations

import math
import re
from dataclasses import fields
from typing import Any, Mapping, Sequence

import numpy as np

from fluxpilot.config.scenario import SECTIONS, TRUE_FLUX
from fluxpilot.config.stability import STABILITY_LETTERS
from fluxpilot.config.validation import Range
from fluxpilot.errors import is_number
from fluxpilot.experiments.sweep import Sweep, canonical, scenario_value
from fluxpilot.viz.sweep import SensitivityLine, SensitivityPanel

__all__ = ["axis_label", "combine_seeds", "combine_strata", "paired_strata",
           "sensitivity_panels"]


def combine_seeds(means: Sequence[float], sems: Sequence[float]) -> tuple[float, float]:
    """Mean over seeds of per-seed mean final CRPS, and its standard error.

    The error is the larger of the spread between seeds, sd(means) / sqrt(n), which holds
    the flights' noise too, and the flights' own error, sqrt(mean(sem^2) / n): with few
    seeds the spread can be small by chance; with one seed it is the flights' error alone.

    Examples
    --------
    >>> combine_seeds([10.0], [0.5])
    (10.0, 0.5)
    >>> m, se = combine_seeds([9.0, 11.0], [0.1, 0.1]); m, round(se, 6)
    (10.0, 1.0)
    """
    m = np.asarray(means, dtype=float)
    e = np.asarray(sems, dtype=float)
    n = m.size
    flights = math.sqrt(float(np.mean(e**2)) / n)
    spread = float(m.std(ddof=1)) / math.sqrt(n) if n > 1 else 0.0
    return float(m.mean()), max(spread, flights)


def combine_strata(stats: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """Mean of K stratum means (the other axes' combinations) and a bound of its error,
    sum(se) / K, which holds however the strata correlate.

    The strata of a sweep fly the same flights, so their means are positively correlated
    and sqrt(sum se^2) / K, their error if independent, is too small (by 1.3 to 1.5 times in
    the paper scenario's grids); :func:`paired_strata` gives the error itself where the
    flights are at hand.

    Examples
    --------
    >>> combine_strata([(2.0, 0.3), (4.0, 0.4)])
    (3.0, 0.35)
    """
    m = np.array([s[0] for s in stats], dtype=float)
    e = np.array([s[1] for s in stats], dtype=float)
    return float(m.mean()), float(e.mean())


def paired_strata(strata: Sequence[Mapping[str, np.ndarray]]) -> tuple[float, float] | None:
    """Mean final CRPS of K strata flown on the same flights, and its standard error.

    Each stratum maps a start's name to its flights' final CRPS, shape (flights,). The mean
    of the K strata is taken flight by flight (flight i of every stratum flew the same draws),
    so the error of those means holds the strata's correlation: per start sd / sqrt(flights),
    then over the starts sqrt(sum_k sem_k^2) / n_starts, as a cell's own summary. Pairing by
    flight is sound whether or not the strata correlate. None where the strata's starts or
    flight counts differ (no flight-by-flight pairing).

    Examples
    --------
    >>> a = {"upwind": np.array([1.0, 3.0])}; b = {"upwind": np.array([2.0, 4.0])}
    >>> paired_strata([a, b])            # the strata move together: only the flights vary
    (2.5, 1.0)
    """
    first = strata[0]
    if any(set(s) != set(first) or any(np.shape(s[k]) != np.shape(first[k]) for k in first)
           for s in strata):
        return None
    per_start = [np.mean([np.asarray(s[k], dtype=float) for s in strata], axis=0)
                 for k in first]
    with np.errstate(invalid="ignore", over="ignore"):   # overflowed scores: the cells warn
        sems = [float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else 0.0
                for a in per_start]
        return (float(np.concatenate(per_start).mean()),
                float(math.sqrt(sum(e**2 for e in sems)) / len(sems)))


def axis_label(key: str) -> str:
    """The x-axis label of a scenario key, with its unit (``weather.wind_speed_m_s [m/s]``;
    exponents as matplotlib mathtext, ``mg m$^{-2}$ s$^{-1}$``). A key of names (a gas, a
    source location) or of lists (cells) has no unit.

    Examples
    --------
    >>> axis_label("evaluation.flux"), axis_label("gas.name")
    ('evaluation.flux [mg m$^{-2}$ s$^{-1}$]', 'gas.name')
    """
    if key == "weather.stability":
        return "weather.stability [Pasquill-Gifford class]"
    parts = key.split(".")
    if parts[0] == "starts":
        return f"{key} [cell index]"
    if parts[0] not in SECTIONS or len(parts) != 2:
        return key
    section, name = SECTIONS[parts[0]], parts[1]
    if (parts[0], name) == ("evaluation", "flux"):   # a number or "prior": no Range field
        return f"{key} [{_mathtext(TRUE_FLUX.unit)}]"
    lookup = "median" if (parts[0], name) == ("prior", "mode") else name
    f = {f.name: f for f in fields(section)}.get(lookup)
    rule = f.metadata.get("range") if f is not None else None
    if isinstance(rule, Range) and rule.unit:
        return f"{key} [{_mathtext(rule.unit)}]"
    if isinstance(rule, Range) and rule.integer:
        return f"{key} [count]"
    if f is not None and (isinstance(f.default, (str, bool)) or "tuple" in str(f.type)):
        return key                          # names, or lists of cells: no one unit
    return f"{key} [dimensionless]"


def _mathtext(unit: str) -> str:
    """``mg m^-2 s^-1`` -> ``mg m$^{-2}$ s$^{-1}$`` (drawn as superscripts)."""
    return re.sub(r"\^(-?\d+)", r"$^{\1}$", unit)


def sensitivity_panels(sweep: Sweep, records: Mapping[str, dict],
                       flights: Mapping[str, Mapping[str, np.ndarray]] | None = None
                       ) -> list[SensitivityPanel]:
    """The data of the sensitivity figure: final CRPS against each scenario axis, one line
    per policy, from the done cells.

    A point is the mean over seeds of the cells' mean final CRPS (flights of every start
    pooled) with the error of :func:`combine_seeds`. In a one-at-a-time sweep the other axes
    are at the base; in a grid, the point averages the other axes' combinations (a main
    effect): per seed by :func:`paired_strata` where ``flights`` (cell id -> start -> final
    CRPS of every flight, :func:`~fluxpilot.experiments.sweep.cell_flights`) holds the
    point's cells, else with the bound of :func:`combine_strata`. A point some of whose cells
    (seeds, the other axes' combinations) are not done is left out; the panel's note counts
    them.
    """
    base_values = {a.key: scenario_value(sweep.base_point, a.key) for a in sweep.axes}
    panels = []
    for axis in sweep.axes:
        groups: dict[str, dict[Any, dict[tuple, list]]] = {}
        # a point is drawn only once all its cells are done (every other axes' combination
        # in a grid, every seed): a mean over some of them (cells failed, a sweep stopped)
        # can turn a trend round, the seeds' and strata's own effects taken for the axis's
        wanted: dict[tuple, int] = {}
        done: dict[tuple, int] = {}
        for c in sweep.cells:
            vals = dict(c.values)
            if sweep.design == "one-at-a-time" and any(
                    canonical(vals[k]) != canonical(base_values[k]) for k in vals
                    if k != axis.key):
                continue
            others = tuple((k, canonical(v)) for k, v in vals.items() if k != axis.key)
            x = vals[axis.key]
            x = tuple(x) if isinstance(x, list) else x
            wanted[c.policy, x] = wanted.get((c.policy, x), 0) + 1
            rec = records.get(c.id)
            if rec is None:
                continue
            done[c.policy, x] = done.get((c.policy, x), 0) + 1
            fc = rec["summary"]["final_crps"]
            groups.setdefault(c.policy, {}).setdefault(x, {}).setdefault(others, []).append(
                (c.seed, c.id, fc["mean"], fc["sem"]))
        xs_all = sorted({x for g in groups.values() for x in g}, key=_sort_key)
        numeric = all(is_number(x) for x in xs_all)
        if axis.key == "weather.stability":
            positions = {x: float(x) for x in xs_all}
            ticks = ([float(x) for x in xs_all], [STABILITY_LETTERS[x] for x in xs_all])
        elif numeric:
            positions = {x: float(x) for x in xs_all}
            ticks = None
        else:
            positions = {x: float(i) for i, x in enumerate(xs_all)}
            ticks = (list(positions.values()), [str(list(x) if isinstance(x, tuple) else x)
                                                for x in xs_all])
        lines = []
        left_out = 0
        for policy, by_x in groups.items():
            whole = {x for x in by_x if done[policy, x] == wanted[policy, x]}
            left_out += len(by_x) - len(whole)
            by_x = {x: by_x[x] for x in whole}
            if not by_x:
                continue
            xs = sorted(by_x, key=_sort_key)
            stats = [_point(list(by_x[x].values()), flights) for x in xs]
            lines.append(SensitivityLine(policy, np.array([positions[x] for x in xs]),
                                         np.array([s[0] for s in stats]),
                                         np.array([s[1] for s in stats])))
        lo_hi = [p for p in positions.values()]
        # no log axis for a class or an angle (10 -> 30 deg as wide as 30 -> 100)
        log = (numeric and axis.key != "weather.stability" and not axis.key.endswith("_deg")
               and min(lo_hi, default=0) > 0
               and max(lo_hi, default=1) / min(lo_hi, default=1) >= 10)
        note = ("other axes at the base" if sweep.design == "one-at-a-time"
                else "mean over the other axes")
        note = note if len(sweep.axes) > 1 else ""
        if left_out:
            note = (f"{note}; " if note else "") + (
                f"{left_out} point{'s' if left_out > 1 else ''} left out: not all of "
                f"{'their' if left_out > 1 else 'its'} cells (seeds, other axes) are done")
        panels.append(SensitivityPanel(axis.key, axis_label(axis.key), lines, ticks=ticks,
                                       log_x=log, note=note))
    return panels


def _point(strata: list[list[tuple]], flights) -> tuple[float, float]:
    """Mean and error of a point from its strata, each a list of (seed, id, mean, sem) by
    seed: paired by flight within each seed where every cell's flights are at hand."""
    seeds = [[e[0] for e in v] for v in strata]
    if flights is not None and all(s == seeds[0] for s in seeds) and all(
            e[1] in flights for v in strata for e in v):
        per_seed = [paired_strata([flights[v[j][1]] for v in strata])
                    for j in range(len(seeds[0]))]
        if all(p is not None for p in per_seed):
            return combine_seeds([p[0] for p in per_seed], [p[1] for p in per_seed])
    return combine_strata([combine_seeds([e[2] for e in v], [e[3] for e in v])
                           for v in strata])


def _sort_key(x):
    return (0, float(x), "") if is_number(x) else (1, 0.0, str(x))
