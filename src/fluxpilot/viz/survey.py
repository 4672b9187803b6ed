"""Figures of field use (``fluxpilot infer --plot``): prior vs posterior, and the flight.

Built on :class:`matplotlib.figure.Figure` without pyplot, like :mod:`fluxpilot.viz.figures`,
whose :func:`~fluxpilot.viz.figures.draw_field` and :func:`~fluxpilot.viz.figures.save_figure` it
reuses.
"""

from __future__ import annotations

import textwrap
from dataclasses import replace

import numpy as np
from matplotlib.figure import Figure

from fluxpilot.config.distributions import Distribution, wrap_degrees
from fluxpilot.config.scenario import Scenario
from fluxpilot.survey.infer import Inference
from fluxpilot.survey.logs import Observations
from fluxpilot.model.footprint import Footprint
from fluxpilot.viz.figures import PATH_COLOURS, draw_field, map_legend, plain

__all__ = ["field_scenario", "inference_figure"]


def field_scenario(scenario: Scenario, obs: Observations, *, rotation_deg: float = 0.0
                   ) -> tuple[Scenario | None, str]:
    """The scenario whose field the figure draws under the flight, and its wind in words.

    The wind is the grid frame's, as the axes are; on a grid turned ``rotation_deg`` from
    north the words give its true bearing too (a log's 350 degrees read "320 deg" before,
    with nothing to say that it was turned 30).

    Where the log carries the wind, the inference computed the plume under it
    (:meth:`~fluxpilot.survey.logs.Observations.plume_wind`: the flight's mean, or each
    observation's where the direction drifts): the field is drawn under its mean over the
    readings (speed, and circular mean of the directions), not the scenario's. Without it
    the inference takes the scenario's steady wind (no drift: a log without wind cannot say
    how it drifted). Several sources, or a stability class known only as a distribution,
    have no one field: ``(None, why)``.
    """
    w = scenario.weather
    words = "the scenario's wind, {:.3g} m/s from {:.0f} deg"
    changes = {"direction_drift_deg": 0.0}
    wind = obs.plume_wind() if obs.wind_speed_m_s is not None else None
    if wind is not None:
        weight = np.asarray(obs.readings, dtype=float)
        rad = np.radians(wind[1])
        changes.update(
            wind_speed_m_s=float(np.average(wind[0], weights=weight)),
            wind_direction_deg=wrap_degrees(float(np.degrees(np.arctan2(
                np.average(np.sin(rad), weights=weight),
                np.average(np.cos(rad), weights=weight))))))
        words = "the log's mean wind, {:.3g} m/s from {:.0f} deg"
    w = replace(w, **changes)
    drawn = replace(scenario, weather=w)
    if rotation_deg:
        words += (f" in the grid frame ({wrap_degrees(w.wind_direction_deg + rotation_deg):.0f}"
                  " deg true)")
    if drawn.paper_world:
        return drawn, words.format(w.wind_speed_m_s, w.wind_direction_deg)
    if not (scenario.source.known and scenario.source.count == 1):
        return None, "the scenario has several sources"
    if isinstance(w.stability, Distribution):
        return None, "the stability class is drawn per flight"
    return None, "the weather varies between flights and the log has no wind"


def _source_positions(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Where the known sources are (m): ``x_m, y_m``, or the centres of ``cells``."""
    src, size = scenario.source, scenario.grid.cell_size_m
    if src.cells is None:
        return np.array([src.x_m]), np.array([src.y_m])
    c = np.asarray(src.cells, dtype=float)
    return (c[:, 0] + 0.5) * size, (c[:, 1] + 0.5) * size


def _spread_repeats(obs: Observations, cell_size_m: float
                    ) -> tuple[np.ndarray, np.ndarray, bool]:
    """Where to draw each observation (m): at its position, except that the observations
    of a cell visited more than once go round a ring of 0.3 cells about their positions,
    the first at the top and on clockwise, so that none hides another (a hover's 12
    observations had shown only the last). Also whether any cell was repeated."""
    x, y = np.array(obs.x_m, dtype=float), np.array(obs.y_m, dtype=float)
    cells = np.asarray(obs.cell).reshape(-1, 2)
    _, group, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    group = group.reshape(-1)
    repeated = bool(np.any(counts > 1))
    for g in np.flatnonzero(counts > 1):
        members = np.flatnonzero(group == g)
        angle = 2 * np.pi * np.arange(members.size) / members.size
        x[members] += 0.3 * cell_size_m * np.sin(angle)
        y[members] += 0.3 * cell_size_m * np.cos(angle)
    return x, y, repeated


def inference_figure(scenario: Scenario, obs: Observations, result: Inference, *,
                     title: str = "", footprint: Footprint | None = None,
                     rotation_deg: float = 0.0) -> Figure:
    """Left: the flight's observations over the field at the posterior median flux.
    Right: prior, exact posterior and ES-MDA ensemble of the flux, with their 90 % intervals.

    Densities are per unit ln(flux), both axes logarithmic, so a prior and a posterior
    orders of magnitude narrower share one panel.

    Parameters
    ----------
    obs : Observations
        The assimilated observations (positions in m, observed ppm).
    result : Inference
        From :func:`fluxpilot.survey.infer.infer_flux` on ``obs``.
    rotation_deg : float
        The grid's bearing from north (degrees) where the log was placed by lat/lon: the
        title gives the wind's true bearing beside the grid frame's.
    """
    fig = Figure(figsize=(12.0, 4.8), layout="constrained")
    ax0, ax1 = fig.subplots(1, 2, width_ratios=[1.1, 1.0])

    # -- the flight over the field, under the wind the inference used
    drawn, wind = field_scenario(scenario, obs, rotation_deg=rotation_deg)
    # an uncertain background was inferred with the flux: the field and the excesses are
    # drawn over its posterior mean, as the inference modelled the readings
    background = (scenario.weather.background_ppm if result.background is None
                  else float(result.background[0]))
    if drawn is not None:
        same = drawn.weather == scenario.weather and result.background is None
        drawn = replace(drawn, weather=replace(drawn.weather, background_ppm=background))
        draw_field(ax0, drawn, result.exact.median, log=True,
                   footprint=footprint if same else None)
        where = (f"field at the posterior median {result.exact.median:.4g} mg m$^{{-2}}$ "
                 f"s$^{{-1}}$ under {wind}")
    else:
        g = scenario.grid
        ax0.set_xlim(0, g.nx * g.cell_size_m)
        ax0.set_ylim(0, g.ny * g.cell_size_m)
        ax0.set_aspect("equal")
        ax0.set_xlabel("x [m]")
        ax0.set_ylabel("y [m]")
        sx, sy = _source_positions(scenario)
        ax0.plot(sx, sy, marker="x", color="black", ms=9, mew=2, ls="none",
                 label="source" if sx.size == 1 else "sources")
        where = f"no one field to draw: {wind}"
    excess = np.asarray(obs.obs_ppm) - background
    ax0.plot(obs.x_m, obs.y_m, color="0.25", lw=1.0, alpha=0.8, label="flight")
    px, py, repeated = _spread_repeats(obs, scenario.grid.cell_size_m)
    sc = ax0.scatter(px, py, c=excess, cmap="viridis", s=36, edgecolors="black",
                     linewidths=0.6, zorder=3,
                     label="observations" + ("\n(a cell's repeats around it)" if repeated
                                             else ""))
    ax0.plot(obs.x_m[0], obs.y_m[0], marker="s", color="black", ms=8, ls="none", label="first")
    g = scenario.grid      # as tall as the map, as draw_field's bar (a 14 x 5 grid: thrice)
    cb = fig.colorbar(sc, ax=ax0, location="left", shrink=min(1.0, max(0.3, g.ny / g.nx)))
    cb.set_label("observed above background [ppm]" if result.background is None else
                 f"observed above background [ppm]\n(inferred: {background:.4g} ppm)")
    # wrapped by hand: matplotlib's wrap= breaks at the figure's edge, and a title centred
    # over the left panel then ran off the figure's left side
    text = title or f"{plain(scenario.name)}: {len(obs)} observations; {where}"
    # no break inside the unit (no-break spaces: textwrap breaks at ASCII ones only)
    text = text.replace("mg m$^{-2}$ s$^{-1}$", "mg\u00a0m$^{-2}$\u00a0s$^{-1}$")
    ax0.set_title(textwrap.fill(text, 80), fontsize=9)
    map_legend(ax0, fontsize=7)

    # -- prior vs posterior, per unit ln(flux)
    p = scenario.prior
    post = result.posterior
    ens = np.asarray(result.ensemble_log_flux)
    # the posterior's grid reaches far into its tails (a flight that saw nothing: 1e-3 to
    # 1e6): the axis ends where its density is a thousandth of its peak
    seen = post.log_flux[post.density >= 1e-3 * float(post.density.max())]
    lo = min(p.log_mean - 4 * p.log_sd, seen[0], ens.min())
    hi = max(p.log_mean + 4 * p.log_sd, seen[-1], ens.max())
    u = np.linspace(lo, hi, 2000)
    prior_density = (np.exp(-0.5 * ((u - p.log_mean) / p.log_sd) ** 2)
                     / (p.log_sd * np.sqrt(2 * np.pi)))
    ax1.plot(np.exp(u), prior_density, color="black", lw=2, label="prior")
    span = max(float(np.ptp(ens)), 0.01 * p.log_sd)   # a collapsed ensemble still gets bins
    bins = np.linspace(ens.min() - 0.05 * span, ens.max() + 0.05 * span, 26)
    _draw_posteriors(ax1, post, ens, result, bins, labelled=True)
    ax1.set_xscale("log")
    ax1.set_xlim(np.exp(lo), np.exp(hi))
    # log densities: a posterior a hundred times narrower than the prior stays readable
    ax1.set_yscale("log")
    peak = max(float(prior_density.max()), float(post.density.max()))
    ax1.set_ylim(1e-3 * float(prior_density.max()), 3.0 * peak)
    ax1.set_xlabel(f"source flux [mg {scenario.gas.name} m$^{{-2}}$ s$^{{-1}}$]")
    ax1.set_ylabel("probability density per unit ln(flux)")
    tonnes = result.exact.median * result.tonnes_per_year_per_flux
    # four significant digits below 1,000 t/yr: a small leak over 10 m cells, 0.3156 t/yr,
    # had been titled "0 t CH4/yr"
    ax1.set_title(f"posterior median {result.exact.median:.4g} mg m$^{{-2}}$ s$^{{-1}}$ = "
                  f"{f'{tonnes:,.0f}' if tonnes >= 1000 else f'{tonnes:.4g}'} t "
                  f"{scenario.gas.name}/yr", fontsize=9)
    _zoom_posterior(ax1, post, ens, result, bins, hi - lo)
    # below the panel, as the map's: inside, a peak in the left half of the axis (where the
    # y limit puts the posterior's top) lay under it, with its median and intervals
    map_legend(ax1, fontsize=7, ncol=2)
    return fig


ZOOM_BELOW = 0.05
"""An informative flight's posterior spans less of the prior's log axis than this (its 90%
intervals): the flux panel gets an inset on a linear axis around it."""


def _draw_posteriors(ax, post, ens: np.ndarray, result: Inference, bins: np.ndarray, *,
                     labelled: bool, lw: float = 2.0, median_lw: float = 1.2, flux=None,
                     density=None) -> None:
    """The exact posterior (its ``flux`` and ``density``, default all of ``post``'s), the
    ES-MDA ensemble ``ens`` (ln flux) as a histogram over ``bins`` (ln flux), per unit
    ln(flux), and both 90% intervals and medians; with legend labels where ``labelled``."""
    def named(text):
        return text if labelled else None

    ax.plot(post.flux if flux is None else flux, post.density if density is None else density,
            color=PATH_COLOURS[0], lw=lw, label=named("exact posterior"))
    per_member = 1.0 / (ens.size * (bins[1] - bins[0]))   # histogram per unit ln(flux)
    ax.hist(np.exp(ens), bins=np.exp(bins), weights=np.full(ens.size, per_member),
            color=PATH_COLOURS[1], alpha=0.45, label=named(f"ES-MDA ensemble ({ens.size} "
                                                           "members)"))
    for summary, colour, name in ((result.exact, PATH_COLOURS[0], "exact"),
                                  (result.enkf, PATH_COLOURS[1], "ES-MDA")):
        ax.axvspan(summary.lower, summary.upper, color=colour, alpha=0.12,
                   label=named(f"90% interval, {name}"))
        ax.axvline(summary.median, color=colour, ls="--", lw=median_lw,
                   label=named(f"median, {name}"))


def _zoom_posterior(ax, post, ens: np.ndarray, result: Inference, bins: np.ndarray,
                    log_span: float) -> None:
    """Where the posteriors' 90% intervals cover under :data:`ZOOM_BELOW` of the panel's
    ln-flux span (``log_span``), an inset over them on a linear flux axis: on the prior's
    decades they are a spike a few pixels wide (246.8-259.1 on 1.5-7,000)."""
    lower = min(result.exact.lower, result.enkf.lower)
    upper = max(result.exact.upper, result.enkf.upper)
    if np.log(upper / lower) >= ZOOM_BELOW * log_span:
        return
    pad = 0.6 * (upper - lower)
    a, b = max(lower - pad, 0.0), upper + pad
    # in the upper corner away from the spike (the prior's peak lies lower, near the middle)
    left, right = ax.get_xlim()
    at = np.log(result.exact.median / left) / np.log(right / left)
    inset = ax.inset_axes([0.03 if at > 0.5 else 0.63, 0.56, 0.34, 0.38])
    inside = (post.flux >= a) & (post.flux <= b)
    _draw_posteriors(inset, post, ens, result, bins, labelled=False, lw=1.5, median_lw=1.0,
                     flux=post.flux[inside], density=post.density[inside])
    inset.set_xlim(a, b)
    inset.set_ylim(0, None)
    inset.tick_params(labelsize=6)
    inset.set_yticks([])        # its labels had printed over the panel's own axis
    inset.set_title("zoom (linear flux axis)", fontsize=7)
    inset.set_xlabel("mg m$^{-2}$ s$^{-1}$", fontsize=6, labelpad=1)
