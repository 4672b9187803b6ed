"""Inference of the source flux from one flight's observations (a field log).

Design notes:

* **Inference.** By default whole-flight ES-MDA (:func:`~fluxpilot.inference.esmda.esmda_flight`) with the
  scenario's members, iterations, inflation and step limit (``assimilation.step_limit``:
  off by default; 3 keeps the ensemble with the exact posterior for true fluxes far in the
  prior's tail, where the plain update overshoots by orders of magnitude), from a prior
  ensemble drawn with the generator passed in, the log-flux clipped to the prior's +-12 sd
  after every iteration
  (the range the exact posterior's quadrature covers, so that readings far from what the
  prior expects cannot overflow ``exp``). Beside it the exact posterior by quadrature
  (:func:`~fluxpilot.inference.exact.exact_posterior`). The ES-MDA summary is read off the
  final ensemble's members (median, mean, 5 % and 95 % quantiles, linear interpolation); the
  exact one off the quadrature. The 90 % credible interval runs from the 5 % to the 95 %
  quantile. (A lognormal fit of the ensemble gives a wider interval: with the paper's 4
  iterations ES-MDA leaves a few members of the prior's tails behind, which inflate the
  ensemble's sd more than its quantiles; ``benchmarks/bench_coverage.py`` measures both.)
  With ``sequential=True`` the observations are assimilated one at a time in flight order
  (:func:`~fluxpilot.inference.esmda.esmda_sequential`), the paper's scheme, which matches
  the exact posterior's width on hotspot flights (median ratio 0.99; 1.22 on a grid
  survey) where the whole-flight update with 4 iterations stays wider (1.3 to 2.4 times on
  hotspot flights, median 1.8).
* **Units.** Fluxes in mg m^-2 s^-1 over the source cell; as a mass rate of the gas
  ``flux * cell_size_m**2 * 1e-9 t/mg * 31,557,600 s/yr`` (Julian year), in t per year:
  250 mg m^-2 s^-1 over a 100 m x 100 m cell is 78,894 t CO2 per year.
* **Diagnostics**, each with a warning in words:

  - *crossed the plume*: at least one observation's expected signal at the exact
    posterior's median flux, ``k_i * median``, reaches its noise sd. Otherwise the log never
    saw the plume and the posterior is essentially the prior.
  - *constrained*: the exact posterior's 90 % interval of ln flux is less than 90 % as wide
    as the prior's (the data narrowed it by at least 10 %). At an unknown cell, the same test
    on the flux marginal (a mixture over the cells).
  - *model fits*: the chi-square of the observations at the exact posterior median,
    ``sum ((c_i - b - k_i m) / sd_i)^2``, is below its 99.9 % point for ``n`` degrees of
    freedom. A misfit (readings far below background, a plume far stronger than any flux
    the prior allows, a wind direction or source position that misplaces the plume) is
    reported, with what to check from the clean-air observations (:func:`_misfit_hint`);
    the numbers stay finite. A wrong wind speed is not reported: the plume scales as flux /
    speed, so the readings cannot tell it from a stronger source; a wrong stability class
    (a narrower or wider plume) a noisy sensor barely sees, a precise one as a misfit. An
    uncertain
    background inferred over :data:`BACKGROUND_SDS` prior sds from its prior mean is
    reported too, and the readings' unit checked as for a misfit (the background can absorb
    a wrong unit while the model fits).
  - ES-MDA and the exact posterior *disagree* when the ensemble's 90 % interval holds less
    than :data:`HELD_MIN` of the exact posterior's probability (it should hold about 0.9;
    intervals that do not overlap hold none) or is over 10 times wider than the exact one
    (in ln flux): the ensemble's linear updates have failed, as they do for readings far
    outside what the prior expects.
  - the readings' median height is more than max(2 m, 20 %) away from ``grid.altitude_m``,
    the height the scenario's plans and policies fly at (the footprints are computed at the
    readings' own heights, so the flux is only as right as they are; above it, the
    warning reminds that heights above sea level need the ground's subtracted). Every
    path says it: a known source, an unknown cell and ``next`` (:func:`log_warnings`).
  - *wind turned*: where the scenario holds the wind steady within a flight
    (``weather.direction_drift_deg = 0``) the log's plume is computed under one mean wind;
    full observations' measured mean direction, averaged over a few consecutive ones (a
    turn persists, gusts scatter), more than :data:`~fluxpilot.survey.logs.WIND_TURN_DEG`
    from it (a wind that turned, or a log of several flights) is reported with its remedy:
    within one flight a direction drift > 0, which gives each observation its own measured
    wind; several flights inferred one by one (each its own wind and stability class).
  - *near field*: some readings see a candidate source's plume over
    :data:`~fluxpilot.survey.logs.NEAR_FIELD_RATIO` times more strongly than a waypoint
    (a cell centre at the flight altitude) ever does
    (:class:`~fluxpilot.survey.logs.NearField`): close to a ground-level source the
    point-source plume diverges and those readings decide the estimate.
  - *repeats*: readings that repeat the one before them exactly, in runs too long (or too
    many in all) for new readings of the log's noise at its resolution
    (:class:`~fluxpilot.survey.logs.Repeats`): a stuck sensor, a logger faster than its
    sensor, rows written twice.
  - *strays* (:class:`~fluxpilot.survey.logs.Strays`): readings whose position fix jumped
    away from the readings either side and back faster than the scenario's drone flies (a
    GPS glitch, a dropout written as (0, 0)), and readings logged on the ground in a log
    that flies higher (a landing, a battery swap), which count toward no observation of
    the flight's, and readings of a value loggers write for a missing one (9999 ppm) far
    from their observation's others.
  - *units*: readings that look like a mole fraction or a percentage (a median below 1
    against a background of 100 ppm or more, which 1e6 or 1e4 brings within a factor e of
    it; else "far below the background", which names ``weather.background_ppm``), or,
    when the model does not fit, a mass concentration in mg m^-3 (their lowest tenth
    within 15 % of the background's mg m^-3 at the scenario's temperature and pressure),
    say which factor brings them to ppm.

* **Many observations.** Above :data:`MAX_ENSEMBLE_OBSERVATIONS` observations (the ES-MDA
  solve is cubic in their number), or when the solve is singular in floating point (a prior
  whose ensemble predicts concentrations some 1e8 noise sds apart), ES-MDA assimilates one
  compressed observation instead,
  ``phi_hat = sum(k_i (c_i - b) / R_i) / I`` with variance ``1 / I``, ``I = sum k_i^2 / R_i``:
  by the Sherman-Morrison identity the update is then the same in distribution, since the
  forward model is linear in the flux.
"""

from __future__ import annotations

import contextlib
import math
import re
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from fluxpilot.config.scenario import LIGHT_WIND_M_S, Assimilation, Scenario, check_scenario
from fluxpilot.errors import FluxpilotError, PrecisionError
from fluxpilot.inference.esmda import esmda_flight, esmda_sequential, prior_log_ensemble
from fluxpilot.kernels.streams import seeded_generator
from fluxpilot.inference.exact import (ExactPosterior, background_posterior, exact_posterior,
                                       sufficient_statistics)
from fluxpilot.model.plume import gm3_to_ppm
from fluxpilot.survey.logs import (CALM_WIND_M_S, WIND_TURN_DEG, Observations,
                                   stability_classes)

__all__ = ["BACKGROUND_SDS", "HELD_MIN", "MAX_ENSEMBLE_OBSERVATIONS", "SECONDS_PER_YEAR",
           "FluxSummary", "Inference", "LocationInference", "infer_location",
           "candidates_named", "fit_warnings", "flux_to_tonnes_per_year", "geometric_sd_text",
           "infer_flux", "log_warnings", "name_candidates"]

SECONDS_PER_YEAR = 31_557_600.0
"""Seconds in a Julian year (365.25 days), for t per year."""
MAX_ENSEMBLE_OBSERVATIONS = 400
"""Above this many observations ES-MDA assimilates their compressed equivalent (notes)."""
HELD_MIN = 0.5
"""The least exact-posterior probability ES-MDA's 90 % interval must hold not to be reported
as disagreeing. On 16 hotspot observations of the paper scenario (30 logs per flux) a sound
ensemble held at least 0.63 from a true flux of 30 up (a median of 0.98 at 100); at a true 5,
a median of 0.55 and as little as 0.33."""
BACKGROUND_SDS = 4.0
"""An inferred background further than this many prior sds from ``weather.background_ppm``
is warned of (the readings' unit or calibration, or the prior, is wrong), and the readings'
unit is checked as for a misfit."""
_Z95 = 1.6448536269514722  # standard normal 95 % quantile: the 90 % interval is mu +- _Z95 s
_LOG_RANGE_SD = 12.0       # prior sds either side of the prior median kept by both methods


def flux_to_tonnes_per_year(flux, scenario: Scenario):
    """Mass rate (t of the gas per year) of a source-cell flux (mg m^-2 s^-1).

    ``flux * cell_size_m**2 * 1e-9 * SECONDS_PER_YEAR``.

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> round(float(flux_to_tonnes_per_year(250.0, PAPER)))
    78894
    """
    area = scenario.grid.cell_size_m ** 2
    return np.asarray(flux, dtype=float) * area * 1e-9 * SECONDS_PER_YEAR


@dataclass(frozen=True)
class FluxSummary:
    """A flux belief in four numbers (mg m^-2 s^-1 over the source cell).

    Attributes
    ----------
    median, mean : float
    lower, upper : float
        The 5 % and 95 % quantiles: the 90 % credible interval.
    """

    median: float
    mean: float
    lower: float
    upper: float

    @classmethod
    def lognormal(cls, log_mean: float, log_sd: float) -> "FluxSummary":
        """Summary of ln(flux) ~ N(log_mean, log_sd^2)."""
        return cls(median=math.exp(log_mean), mean=math.exp(log_mean + 0.5 * log_sd**2),
                   lower=math.exp(log_mean - _Z95 * log_sd),
                   upper=math.exp(log_mean + _Z95 * log_sd))

    @classmethod
    def ensemble(cls, log_flux) -> "FluxSummary":
        """Summary of an ensemble of ln(flux): its members' median, mean and 5 %, 95 % quantiles."""
        u = np.asarray(log_flux, dtype=float)
        # an ensemble the linear updates threw past ln flux 709 (a 9999 ppm sentinel in a
        # CH4 log, assimilated one observation at a time) is inf, not an OverflowError
        with np.errstate(over="ignore"):
            q05, q50, q95 = (float(v) for v in np.exp(np.quantile(u, [0.05, 0.5, 0.95])))
            mean = float(np.mean(np.exp(u)))
        return cls(median=q50, mean=mean, lower=q05, upper=q95)

    def covers(self, flux: float) -> bool:
        """Whether ``flux`` lies inside the 90 % interval."""
        return self.lower <= flux <= self.upper

    def as_dict(self, tonnes_per_year_per_flux: float) -> dict:
        """JSON-ready: the four numbers in mg m^-2 s^-1 and in t per year."""
        v = dict(median=self.median, mean=self.mean, interval90=[self.lower, self.upper])
        v["t_per_year"] = dict(median=self.median * tonnes_per_year_per_flux,
                               mean=self.mean * tonnes_per_year_per_flux,
                               interval90=[self.lower * tonnes_per_year_per_flux,
                                           self.upper * tonnes_per_year_per_flux])
        return v

    def _finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.median, self.mean, self.lower, self.upper))


@dataclass(frozen=True)
class Inference:
    """The flux inferred from one flight's observations.

    Attributes
    ----------
    enkf, exact, prior : FluxSummary
        Whole-flight ES-MDA (the ensemble's members), the exact posterior, the prior.
    observations, readings : int
        Observations assimilated and the readings averaged into them.
    crossed_plume, constrained, model_fits : bool
        The diagnostics of the module notes.
    warnings : tuple of str
        One sentence per failed diagnostic.
    tonnes_per_year_per_flux : float
        t per year of 1 mg m^-2 s^-1 over the source cell.
    ensemble_log_flux : ndarray, shape (members,)
        Final ES-MDA ensemble of ln(flux).
    posterior : ExactPosterior
        The exact posterior on its quadrature grid.
    chi_square : float
        Misfit at the exact posterior median.
    """

    enkf: FluxSummary
    exact: FluxSummary
    prior: FluxSummary
    observations: int
    readings: int
    crossed_plume: bool
    constrained: bool
    model_fits: bool
    warnings: tuple[str, ...]
    tonnes_per_year_per_flux: float
    ensemble_log_flux: np.ndarray = field(repr=False)
    posterior: ExactPosterior = field(repr=False)
    chi_square: float = math.nan
    method: str = "whole-flight"
    """ES-MDA scheme: ``"whole-flight"`` (all observations at once) or ``"sequential"``."""
    background: tuple[float, float] | None = None
    """Posterior mean and sd of the background (ppm), when it was inferred
    (``weather.background_sd_ppm > 0``)."""


def _prior_range(scenario: Scenario) -> tuple[float, float]:
    """The prior's +-12 sd in ln flux; the scenario's ranges (median <= 1e10, geometric sd <=
    1000) keep it within +-106, where exp(u)**2 sums stay finite in float64."""
    p = scenario.prior
    return p.log_mean - _LOG_RANGE_SD * p.log_sd, p.log_mean + _LOG_RANGE_SD * p.log_sd


def _compressed(c, k, R, b, sb: float = 0.0):
    """One observation carrying all the information of ``c``, ``k``, ``R`` (module notes)."""
    info, score = sufficient_statistics(c, k, background_ppm=b, obs_var=R, background_sd_ppm=sb)
    if not info > 0:   # no observation sees the plume: nothing to assimilate
        return np.array([b]), np.array([0.0]), np.array([1.0])
    return np.array([b + score / info]), np.array([1.0]), np.array([1.0 / info])


def _exact(c: np.ndarray, k: np.ndarray, R: np.ndarray, s: Scenario
           ) -> tuple[ExactPosterior, tuple[float, float, float]]:
    """The exact posterior of a known source's flux and its 5 %, 50 % and 95 % quantiles
    (mg m^-2 s^-1), from the observations ``c`` (ppm), footprints ``k`` (ppm per
    mg m^-2 s^-1) and noise variances ``R`` (ppm^2), all (observations,).

    Raises FluxpilotError where the posterior lies beyond the prior's +-12 sd."""
    p = s.prior
    try:
        post = exact_posterior(c, k, background_ppm=s.weather.background_ppm, obs_var=R,
                               prior_median=p.median, prior_geometric_sd=p.geometric_sd,
                               background_sd_ppm=s.weather.background_sd_ppm)
        q = tuple(float(v) for v in post.quantile([0.05, 0.5, 0.95]))
        ok = math.isfinite(post.mean) and 0 < q[0] <= q[1] <= q[2] < math.inf
    except (IndexError, ValueError, ZeroDivisionError, FloatingPointError):
        ok = False   # no node of the quadrature grid is within reach of the likelihood's peak
    if not ok:
        raise FluxpilotError(
            "the readings and the scenario's prior are incompatible: the posterior lies beyond "
            f"the prior's +-12 sd (median {p.median:g}, geometric sd "
            f"{geometric_sd_text(p.geometric_sd)} "
            "mg m^-2 s^-1), where the quadrature cannot follow it; check prior.median and "
            "prior.geometric_sd")
    return post, q


def _whole_flight_esmda(u, c, k, R, s: Scenario, rng, bounds):
    """ES-MDA of all observations at once; their compressed equivalent when there are too many
    for the (n, n) solve, or when that solve is singular in floating point (an ensemble
    predicting concentrations some 1e8 times the noise)."""
    kw = dict(background_ppm=s.weather.background_ppm, iterations=s.assimilation.iterations,
              alpha=s.assimilation.alpha, rng=rng, log_bounds=bounds,
              step_limit=s.assimilation.step_limit)
    sb = s.weather.background_sd_ppm
    if c.size <= MAX_ENSEMBLE_OBSERVATIONS:
        try:
            a = esmda_flight(u, c[None, :], k[None, :], obs_var=R[None, :],
                             background_sd_ppm=sb, **kw)
            if np.all(np.isfinite(a.log_flux)):
                return a
        except np.linalg.LinAlgError:
            pass
    c1, k1, R1 = _compressed(c, k, R, s.weather.background_ppm, sb)
    return esmda_flight(u, c1[None, :], k1[None, :], obs_var=R1[None, :], **kw)


def geometric_sd_text(gsd: float) -> str:
    """A geometric sd in six digits, or as many as it takes not to read as 1 (which the
    scenario refuses): 1.001 had been shown as 1.

    >>> geometric_sd_text(3.0), geometric_sd_text(1.0000001), geometric_sd_text(1000.0)
    ('3', '1.0000001', '1000')
    """
    text = f"{gsd:g}"
    return text if float(text) > 1.0 else f"{gsd:.15g}"


def _prior_words(width: float, prior_log_sd: float) -> str:
    """What an unconstrained posterior of 90% width ``width`` (in ln flux) is: near the
    prior, or wider than it, which no data that fit the model give (a mixture over cells
    or a misfit: 178% of the prior's width had been called "essentially the prior")."""
    if width <= 1.1 * 2.0 * _Z95 * prior_log_sd:
        return "the estimate is essentially the prior"
    return ("it is wider than the prior's, which readings that fit the model do not give: "
            "see the other warnings")


def _height_warnings(obs: Observations, scenario: Scenario) -> list[str]:
    """A log flown away from the scenario's altitude: the footprints are computed at the
    readings' heights, so the flux is only as right as they are (2 m too high moved a
    paper flight's flux by 11 %, outside its interval; heights above sea level at a site
    35 m up, 94 times)."""
    alt = scenario.grid.altitude_m
    z = np.asarray(obs.z_m, dtype=float)
    dz = float(np.median(np.abs(z - alt)))
    if dz <= max(2.0, 0.2 * alt):
        return []
    return [f"the readings were taken about {dz:.3g} m away from the scenario's flight "
            f"altitude of {alt:g} m (grid.altitude_m): the footprints are computed at the "
            "readings' heights, so the flux is only as right as those heights (a log's "
            "heights are above the ground"
            # GPS altitude in place of height: a flux tens to 1e14 times too high
            + ("; altitudes above sea level need the ground's subtracted"
               if np.median(z) > alt else "")
            + "), and the scenario's plans and policies fly at that altitude"]


def log_warnings(obs: Observations, scenario: Scenario) -> list[str]:
    """Warnings about how the log was flown, shared by the flux and the location inference
    and by ``next``, which steers by the same footprints:
    readings in a source's near field, readings that repeat the one before them in runs too
    long for new readings (a stuck sensor), readings away from the flight altitude (their
    heights set the footprints), readings at a floor of 0 ppm, and observations in
    winds too light for a plume (the log's measured wind, or the scenario's steady one that
    the plume used without it), and a measured wind so much faster than the scenario's that
    its column may be in km/h."""
    from fluxpilot.config.distributions import Distribution

    out = [] if obs.near_field is None else [obs.near_field.describe()]
    if obs.repeats is not None:
        out.append(obs.repeats.describe())
    out.extend(v.describe() for v in (obs.sentinels, obs.jumps, obs.grounded) if v is not None)
    out.extend(_height_warnings(obs, scenario))
    if obs.zero_readings:
        out.append(f"{obs.zero_readings} of {int(np.sum(obs.readings))} readings are exactly "
                   "0 ppm: a sensor (or simulate, with a background within a few noise sds "
                   "of 0) that writes negative readings as 0 raises the observations' means, "
                   "which the noise model takes as unclipped: the flux comes out too high")
    wind = obs.plume_wind()      # the wind the footprints were computed under
    steady = scenario.weather.wind_speed_m_s
    speed = (wind[0] if wind is not None else None if isinstance(steady, Distribution)
             else np.full(len(obs), max(float(steady), CALM_WIND_M_S)))
    if speed is not None:
        light = speed < LIGHT_WIND_M_S
        if light.any():
            least = float(np.min(speed))
            least = (f"calm, at most {CALM_WIND_M_S:g} m/s" if least <= CALM_WIND_M_S else
                     f"{least:.2g} m/s")
            out.append(f"{int(light.sum())} of {len(obs)} observations had a mean wind below "
                       f"{LIGHT_WIND_M_S:g} m/s (the lightest {least}): a "
                       "Gaussian plume does not describe such near-calm air (no regulatory "
                       "model applies one), so the estimate may be off by more than its "
                       "interval says")
    out.extend(_wind_units(obs, scenario))
    out.extend(_turned_wind(obs, scenario))
    return out


WIND_UNIT_RATIO = 2.5
"""A log's median measured wind this many times the scenario's typical one or more, and
above any wind the scenario draws, is warned of as a column in another unit (km/h reads
3.6 times its m/s)."""


def _typical_wind(speed) -> tuple[float, float]:
    """The scenario's typical wind speed and the most it draws (m/s): a steady wind is
    both; a distribution's middle is a uniform's midpoint, a normal's mean or a choice's
    median value, and its top a uniform's or a choice's largest or a normal's mean + 3 sd."""
    from fluxpilot.config.distributions import Distribution

    if not isinstance(speed, Distribution):
        return float(speed), float(speed)
    if speed.kind == "normal":
        return float(speed.params[0]), float(speed.params[0] + 3.0 * speed.params[1])
    middle = np.median(speed.params) if speed.kind == "choice" else np.mean(speed.params)
    return float(middle), float(speed.support[1])


def _wind_units(obs: Observations, scenario: Scenario) -> list[str]:
    """A measured wind far stronger than the scenario's, as a list of none or one warning.

    The footprints use the log's wind, and a larger flux makes up for a faster wind exactly
    (the plume is proportional to flux / speed), so no misfit shows it: a 4 m/s wind
    written in km/h had given a flux 3.5 times too high, and its interval, without a word.
    Knots (1.94 times) and mph (2.24) are named but not caught: a flight's wind can differ
    from the scenario's guess by that much."""
    from fluxpilot.config.distributions import Distribution

    if obs.wind_speed_m_s is None:
        return []
    speed = scenario.weather.wind_speed_m_s
    typical, top = _typical_wind(speed)
    measured = float(np.median(obs.wind_speed_m_s))
    if measured < WIND_UNIT_RATIO * typical or measured <= top:
        return []
    return [f"the log's measured winds (median {measured:.3g} m/s) are {measured / typical:.2g} "
            f"times the scenario's weather.wind_speed_m_s ({typical:g} m/s"
            + (" in the middle)" if isinstance(speed, Distribution) else ")")
            + ": a wind column in km/h reads 3.6 times its m/s (mph 2.24, knots 1.94), and "
            "the flux then comes out as many times too high, interval and all (a faster "
            "wind and a larger flux fit the readings alike); if the column is in m/s, the "
            "scenario's wind is not this flight's (the footprints use the log's)"]


def _turned_wind(obs: Observations, scenario: Scenario) -> list[str]:
    """The *wind turned* warning (module notes), as a list of none or one.

    A turn persists where gusts scatter: each observation's mean direction is averaged over
    a few consecutive full observations (up to 4, half of them in a short log) before it is
    compared with the flight's mean. Twelve readings of 30-degree gusts give observation
    means some 9 degrees apart, which the raw comparison had taken for a turn in 2 of 3
    steady flights (whose remedy, each observation's own wind, then made the interval
    worse); averaged, about 1 in 1,000 flights of 16 observations and at most 2 in 100 of 2
    to 5 (simulated), while a 30-degree turn within a flight of 16 is found 19 times in 20
    (a short log's, less often)."""
    if (scenario.weather.direction_drift_deg > 0 or obs.wind_direction_deg is None
            or obs.plume_direction_deg is None):
        return []
    per = obs.per_observation or scenario.sensor.samples_per_observation
    full = obs.full(per)          # a pass's few readings are gusts
    n = int(full.sum())
    if n < 2:
        return []
    rad = np.radians(np.asarray(obs.wind_direction_deg, dtype=float)[full])
    w = max(1, min(4, (n + 1) // 2))
    kernel = np.ones(w)
    window = np.degrees(np.arctan2(np.convolve(np.sin(rad), kernel, "valid"),
                                   np.convolve(np.cos(rad), kernel, "valid")))
    plume = float(obs.plume_direction_deg[0])
    off = (window - plume + 180.0) % 360.0 - 180.0
    if not np.max(np.abs(off)) > WIND_TURN_DEG:
        return []
    budget = scenario.flight.observations
    averaged = (f"averaged over {w} observations at a time, " if w > 1 else "")
    head = (f"the measured wind turned over the log: {averaged}its direction lies "
            f"{np.min(off):+.0f} to {np.max(off):+.0f} deg from the one mean wind "
            f"({plume:.0f} deg) that the plume is computed under, as the scenario holds the "
            "wind steady within a flight (weather.direction_drift_deg = 0), so the plume may "
            "fall on other cells than the readings saw")
    if n > budget:     # several flights: each has its own wind, and perhaps its own class
        return [f"{head}. The log holds {n} observations, more than one flight's {budget}: "
                "if it is several flights, infer each flight's log on its own (each its own "
                "wind and stability class)"]
    return [f"{head}. Set weather.direction_drift_deg > 0 in the scenario infer reads: each "
            "observation then has its own measured mean wind (a scenario of varying "
            "weather, in which plan and next offer no optimal)"]


def _interval(lo: float, hi: float) -> str:
    """``lo to hi`` with the digits that tell them apart (``249.997 to 250.003``, not
    ``250 to 250``), at least 4 significant ones.

    Examples
    --------
    >>> _interval(16.41, 609.25), _interval(249.9971, 250.0032)
    ('16.41 to 609.2', '249.997 to 250.003')
    """
    scale = max(abs(lo), abs(hi))
    digits = 4 if hi <= lo or scale == 0 else max(4, math.ceil(math.log10(scale / (hi - lo))) + 1)
    return f"{lo:.{min(digits, 15)}g} to {hi:.{min(digits, 15)}g}"


def _check_observations(obs) -> None:
    """A TypeError where ``obs`` is not :class:`Observations`: a FlightLog given before
    :func:`group_readings` had failed with "'FlightLog' object has no attribute
    'footprints'"."""
    if not isinstance(obs, Observations):
        raise TypeError("`obs` must be the Observations of a flight (group_readings(log, "
                        f"scenario) averages a FlightLog into them), got {type(obs).__name__}")


def infer_flux(obs: Observations, scenario: Scenario, *,
               rng: np.random.Generator | int,
               sequential: bool = False) -> Inference:
    """Posterior of the source flux from one flight's observations (module notes).

    Parameters
    ----------
    obs : Observations
        From :func:`fluxpilot.survey.logs.group_readings`; at least one observation.
    scenario : Scenario
        Prior, background, assimilation settings and the cell area.
    rng : numpy.random.Generator or int
        Source of the ES-MDA prior ensemble and perturbations (an int seeds a new
        generator); required, so that the same observations give the same numbers.
    sequential : bool
        Assimilate the observations one at a time in flight order (the paper's scheme)
        instead of all at once (module notes).

    Returns
    -------
    Inference

    Raises
    ------
    FluxpilotError
        No observations, observations of a source at an unknown cell (those are
        :func:`infer_location`'s), or readings so far from the prior that the posterior lies
        beyond the prior's +-12 sd.

    Examples
    --------
    Twelve observations at the hotspot of the paper's plume, at a true flux of 250:

    >>> from fluxpilot.config.scenario import PAPER
    >>> from fluxpilot.model.footprint import build_footprint
    >>> from fluxpilot.survey.logs import group_readings
    >>> from fluxpilot.survey.simulate import simulate_log
    >>> k = build_footprint(PAPER)
    >>> log = simulate_log([(2, 7)] * 12, PAPER, k, flux=250.0, rng=3)
    >>> res = infer_flux(group_readings(log, PAPER), PAPER, rng=4)
    >>> res.observations, res.crossed_plume, res.constrained
    (12, True, True)
    >>> res.exact.covers(250.0) and res.enkf.covers(250.0)
    True
    """
    rng = seeded_generator(rng)
    s = check_scenario(scenario)
    _check_observations(obs)
    n = len(obs)
    if n < 1:
        raise FluxpilotError("no observations to assimilate")
    if obs.footprints is not None or not s.source.known:
        # obs.footprint is then the first candidate's: the flux of a source in cell (0, 0)
        # (or wherever the list starts), the prior where the plume was elsewhere
        raise FluxpilotError("the scenario's source is at an unknown cell: use infer_location")
    lo, hi = _prior_range(s)
    p, b = s.prior, s.weather.background_ppm
    c = np.asarray(obs.obs_ppm, dtype=float)
    k = np.asarray(obs.footprint, dtype=float)
    R = np.asarray(obs.sd_ppm, dtype=float) ** 2

    sb = s.weather.background_sd_ppm
    if sequential and sb > 0:
        raise FluxpilotError("--sequential assimilates the observations as independent ones, "
                             "and an unknown background (weather.background_sd_ppm = "
                             f"{sb:g}) ties them together: leave out --sequential (the "
                             "whole-flight update takes the shared background into account) or "
                             "set weather.background_sd_ppm = 0")
    # -- exact posterior by quadrature
    post, (q05, q50, q95) = _exact(c, k, R, s)
    exact = FluxSummary(median=q50, mean=post.mean, lower=q05, upper=q95)

    # -- whole-flight ES-MDA (API names -> the paper's: c, k, R)
    u = prior_log_ensemble(p.median, p.geometric_sd, 1, s.assimilation.members, rng)
    if sequential:
        a = esmda_sequential(u, c[None, :], k[None, :], background_ppm=b, obs_var=R[None, :],
                             iterations=s.assimilation.iterations, alpha=s.assimilation.alpha,
                             rng=rng, step_limit=s.assimilation.step_limit)
    else:
        a = _whole_flight_esmda(u, c, k, R, s, rng, (lo, hi))
    ens = a.log_flux[0]
    enkf = FluxSummary.ensemble(ens)
    prior = FluxSummary.lognormal(p.log_mean, p.log_sd)

    # -- diagnostics
    sd = np.sqrt(R)
    warnings = []
    # at the flux the data point to: at the prior's median a weak path to a strong source
    # (40 ppm over a noise of 8.7 at a true 1,000) was said never to have crossed the plume
    signal = k * q50
    crossed = bool(np.any(signal >= sd))
    if not crossed:
        warnings.append(
            f"the log never crossed the plume: at the posterior median flux ({q50:.4g} "
            f"mg m^-2 s^-1) the strongest expected signal of any observation is "
            f"{signal.max():.3g} ppm, below its noise sd of {sd[np.argmax(signal)]:.3g} ppm")
    width = math.log(q95) - math.log(q05)
    constrained = bool(width < 0.9 * 2.0 * _Z95 * p.log_sd)
    if not constrained:
        warnings.append(
            "the data cannot constrain the flux: the posterior's 90% interval is "
            f"{100 * width / (2 * _Z95 * p.log_sd):.0f}% as wide as the prior's (in log "
            "flux); " + _prior_words(width, p.log_sd))
    fits, chi2, misfit, units = _fit_warnings(c, k, R, q50, s, obs=obs)
    warnings.extend(misfit)
    enkf_width = math.log(enkf.upper) - math.log(enkf.lower)
    # the exact posterior's probability of the ensemble's 90 % interval: a sound interval holds
    # about 0.9 of it; well under half, the ensemble is somewhere else, even where the two
    # intervals overlap (below the prior median the linear updates stay too high and too narrow)
    held = float(np.diff(np.interp(np.log([enkf.lower, enkf.upper]), post.log_flux,
                                   post.cdf()))[0])
    if held < HELD_MIN or enkf_width > 10.0 * width:
        intervals = (f"90% intervals {_interval(enkf.lower, enkf.upper)} and "
                     f"{_interval(exact.lower, exact.upper)} mg m^-2 s^-1")
        if held >= HELD_MIN:
            # the ensemble holds the exact posterior, only far wider: its members cannot
            # resolve a posterior this narrow (a tiny noise); no restriction of steps helps
            warnings.append(f"ES-MDA and the exact posterior disagree ({intervals}: the "
                            "ensemble's is over 10 times wider): its "
                            f"{s.assimilation.members} members cannot resolve a posterior this "
                            "narrow; use the exact posterior")
        else:
            how = ("do not overlap" if enkf.upper < exact.lower or enkf.lower > exact.upper
                   else f"the ensemble's holds {held:.0%} of the exact posterior's probability")
            warnings.append(f"ES-MDA and the exact posterior disagree ({intervals}: {how}): "
                            "the ensemble's linear updates fail for readings this far from "
                            "what the prior expects" + _own_settings(s.assimilation)
                            + "; use the exact posterior"
                            # the restriction tames overshoots into the upper tail only
                            + ("" if s.assimilation.step_limit > 0
                               or enkf.median < exact.median or exact.median < p.median
                               else ", or restrict ES-MDA's steps (assimilation.step_limit = "
                               "3 in the scenario file)"))
    warnings[0:0] = units
    warnings.extend(log_warnings(obs, s))
    background = None
    if sb > 0:
        phi = post.flux
        w = post.density / phi * np.gradient(phi)           # mass per node, in flux
        w /= w.sum()
        m1 = float(np.sum(w * phi))
        background = background_posterior(c, k, background_ppm=b, obs_var=R,
                                          background_sd_ppm=sb, flux_mean=m1,
                                          flux_var=float(np.sum(w * phi**2)) - m1 * m1)
    res = Inference(enkf=enkf, exact=exact, prior=prior, observations=n,
                    readings=int(np.sum(obs.readings)), crossed_plume=crossed,
                    constrained=constrained, model_fits=fits, warnings=tuple(warnings),
                    tonnes_per_year_per_flux=float(flux_to_tonnes_per_year(1.0, s)),
                    ensemble_log_flux=ens, posterior=post, chi_square=chi2,
                    method="sequential" if sequential else "whole-flight",
                    background=background)
    if exact._finite() and not (enkf._finite() and np.all(np.isfinite(ens))):
        raise FluxpilotError(
            "ES-MDA's ensemble overflowed (its members' ln flux past 709: the linear updates "
            "diverged for readings this far from what the prior expects), where the exact "
            f"posterior's median is {exact.median:.6g} mg m^-2 s^-1 (90% {exact.lower:.6g} to "
            f"{exact.upper:.6g}): check the readings ({_sentinel_words(obs)}) and the "
            "scenario" + ("" if s.assimilation.step_limit > 0 else
                          ", or restrict ES-MDA's steps (assimilation.step_limit = 3 in the "
                          "scenario file)"))
    if not (enkf._finite() and exact._finite() and np.all(np.isfinite(ens))):
        raise FluxpilotError("the posterior could not be computed in floating point for these "
                             f"readings (ES-MDA {enkf}, exact {exact}); check the scenario")
    return res


def _own_settings(assim: Assimilation) -> str:
    """A warning's clause naming the scenario's ES-MDA settings that can part the ensemble
    from the exact posterior more than the paper's do (fewer iterations, other members than
    the paper's 100 (more are no nearer: :class:`~fluxpilot.config.scenario.Assimilation`),
    an inflation other than the iteration count, a step limit under the suggested 3), or
    nothing."""
    paper = Assimilation()
    changed = []
    for name, worse in (("iterations", assim.iterations < paper.iterations),
                        ("members", assim.members != paper.members),
                        # the default inflation is the iteration count (sum 1/alpha = 1)
                        ("inflation", assim.alpha != assim.iterations),
                        ("step_limit", 0 < assim.step_limit < 3)):
        if worse:
            value = assim.alpha if name == "inflation" else getattr(assim, name)
            changed.append(f"assimilation.{name} = {value!r}")
    if not changed:
        return ""
    return (f", or with the scenario's own ES-MDA settings ({', '.join(changed)}; the "
            "paper's are the defaults)")


CLEAN_AIR_SIGNAL = 0.1
"""An observation whose expected plume signal at the fitted flux is under this fraction of
its noise sd reads clean air: the readings there tell the sensor's offset and noise from
the plume model's faults."""


def _misfit_hint(c: np.ndarray, signal: np.ndarray, R: np.ndarray, fitted: float,
                 scatter: tuple[np.ndarray, np.ndarray] | None = None) -> str:
    """What a misfit's warning tells the user to check, from the clean-air observations.

    ``c``: (observations,) ppm in flight order; ``signal``: (observations,) their expected
    plume signal at the fitted flux, ppm; ``R``: their noise variances, ppm^2; ``fitted``:
    the background they are fitted with (ppm: the scenario's, or the one an uncertain
    background implies); ``scatter``: (observations,)
    each observation's :attr:`~fluxpilot.survey.logs.Observations.scatter_chi2` and its
    degrees of freedom (readings - 1). Among the observations that read clean air
    (:data:`CLEAN_AIR_SIGNAL`):

    - readings scattering about their means past the 99.9 % point point at the sensor's
      noise where the observation before read clean air too, and at an inlet lag where only
      the observations just after the plume scatter (its air carried into the next hover);
    - means below the background (by over 3 sems) point at the background or the
      calibration, for a plume the model misplaced can only raise them;
    - means above it, evenly (their scatter about their own mean within the noise), point at
      the background or the calibration too, unevenly at a plume the model misplaced (the
      wind, the stability class, the source).

    Else the plume's settings, the inlet lag or a drift.
    """
    from scipy import stats

    clean = signal < CLEAN_AIR_SIGNAL * np.sqrt(R)
    n = int(clean.sum())
    where = f"the {n} observations where the plume model expects clean air"

    def scatters(rows: np.ndarray) -> float | None:
        """The readings' scatter over their noise (a ratio of sds) where it is past the
        99.9 % point in the observations ``rows``, else None."""
        chi2, dof = float(np.sum(scatter[0][rows])), int(np.sum(scatter[1][rows]))
        if dof >= 5 and stats.chi2.sf(chi2, dof) < 1e-3:
            return math.sqrt(chi2 / dof)
        return None

    if scatter is not None and n:
        after_clean = clean & np.r_[True, clean[:-1]]
        ratio = scatters(after_clean)
        if ratio is not None:
            return (f"; the readings of {where} scatter {ratio:.2g} times as far about their "
                    "means as their noise sds allow: check the sensor's noise "
                    "(sensor.noise_sd_ppm, or the log's sigma_ppm)")
        ratio = scatters(clean)
        if ratio is not None:
            return (f"; the readings of {where} scatter {ratio:.2g} times as far about their "
                    "means as their noise sds allow where the plume was just before: check "
                    "the inlet lag (sensor.inlet_lag_s), which carries its air into the next "
                    "hover")
    if n:
        w = 1.0 / R[clean]
        level = float(np.sum(w * c[clean]) / np.sum(w))
        dev, sem = level - fitted, float(1.0 / np.sqrt(np.sum(w)))     # ppm
        uneven = n >= 2 and stats.chi2.sf(float(np.sum(w * (c[clean] - level) ** 2)),
                                          n - 1) < 1e-3
        if abs(dev) > 3.0 * sem and not (dev > 0 and uneven):
            return (f"; {where} average {abs(dev):.3g} ppm {'below' if dev < 0 else 'above'} "
                    f"the background of {fitted:.6g} ppm: check weather.background_ppm (the "
                    "site's ambient level) and the sensor's calibration and drift")
        if dev > 3.0 * sem:
            return (f"; {where} average {dev:.3g} ppm above the background of {fitted:.6g} "
                    "ppm, unevenly: a plume where the model has none (check the wind, the "
                    "stability class and the source position in the scenario) or the "
                    "sensor's drift")
    return ("; check the wind, the stability class, the source position and the prior in the "
            "scenario, the inlet lag (sensor.inlet_lag_s) between the positions and the "
            "readings, and the sensor's drift")


def _sentinel_words(obs: Observations) -> str:
    """The log's sentinels in a few words (:attr:`~fluxpilot.survey.logs.Observations.sentinels`:
    how many, and the first one's line), or what to look for where it has none."""
    v = obs.sentinels
    if v is None:
        return "a sentinel such as 9999 ppm"
    where = f" on {v.line_name} {v.lines[0][0]}" if v.lines else ""
    return (f"{v.readings} reading{'s' if v.readings > 1 else ''} of a value that loggers "
            f"write for a missing one{where}{', the first' if v.readings > 1 and where else ''}")


def _one_observation(c: np.ndarray, k: np.ndarray, R: np.ndarray, fitted: float,
                     obs: Observations) -> str:
    """The misfit's hint where one observation holding a sentinel alone makes it, else "".

    ``c``, ``k``, ``R`` as :func:`_fit_warnings`'; ``fitted`` the background (ppm). The
    flux is refitted by weighted least squares (at least 0) without each observation in
    turn: where the readings fit nowhere with them all but do, at the 99.9 % point,
    without one that carries at least 3/4 of the chi-square and holds a sentinel
    (:attr:`~fluxpilot.survey.logs.Observations.sentinels`), that one is named with its
    sentinel (a 9999 ppm for a missing reading had moved a flux of 250 to 330 mg m^-2 s^-1,
    and the warning had sent the user to check the wind, the stability class and the
    source). One observation without a sentinel is not blamed: a wind 3 degrees off, on a
    precise sensor, misfits most where the plume is strongest, and leaving that observation
    out gave 224 for 250 without a word.
    """
    from scipy import stats

    n, sentinels = c.size, obs.sentinels
    if n < 3 or sentinels is None or sentinels.flagged is None:
        return ""
    w, d = 1.0 / R, c - fitted
    skd, skk, sdd = np.sum(w * k * d), np.sum(w * k * k), np.sum(w * d * d)

    def chi2(kd, kk, dd):
        """The least chi-square over fluxes of at least 0 of sums of weighted k d, k k, d d."""
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(kk > 0, np.maximum(kd / kk, 0.0), 0.0)
        return dd - 2.0 * q * kd + q * q * kk, q

    whole = float(chi2(skd, skk, sdd)[0])
    if stats.chi2.sf(whole, n - 1) >= 1e-3:
        return ""                    # the prior, not one observation, keeps them from fitting
    without, q = chi2(skd - w * k * d, skk - w * k * k, sdd - w * d * d)
    o = int(np.argmin(without))
    held = sentinels.flagged["observation"] == o
    if (not held.any() or 4.0 * without[o] > whole
            or stats.chi2.sf(float(without[o]), n - 2) < 1e-3):
        return ""
    name = obs.line_name
    first, last = (int(v) for v in obs.lines[o])
    where = (f", {name}s {first} to {last}" if first >= 0 and last > first
             else f", {name} {first}" if first >= 0 else "")
    i, j = (int(v) for v in obs.cell[o])
    head = (f"; observation {o + 1} (cell ({i}, {j}){where}) alone makes the misfit: without "
            f"it the chi-square is {float(without[o]):.3g} for {n - 1} observations, at "
            f"{float(q[o]):.4g} mg m^-2 s^-1")
    k_held = int(held.sum())
    ppm = float(sentinels.flagged["ppm"][held][0])
    line = int(sentinels.flagged["line"][held][0])
    one = k_held == 1
    return (head + f". It holds {k_held} reading{'' if one else 's'} of "
            f"{'a value' if one else 'values'} that loggers write for a missing one "
            f"({ppm:.6g} ppm"
            + (f" on {name} {line}" if line >= 0 else "")
            + ("" if one else ", the first")
            + f"): leave {'it' if one else 'them'} out where the logger wrote "
            f"{'it' if one else 'them'} for a missing reading")


def _scatter(obs: Observations) -> tuple[np.ndarray, np.ndarray] | None:
    """Each observation's readings' scatter chi-square and its degrees of freedom."""
    if obs.scatter_chi2 is None:
        return None
    return np.asarray(obs.scatter_chi2, dtype=float), np.asarray(obs.readings) - 1


def _fit_warnings(c: np.ndarray, k: np.ndarray, R: np.ndarray, q50: float, s: Scenario,
                  at: str = "the posterior median", obs: Observations | None = None
                  ) -> tuple[bool, float, list[str], list[str]]:
    """Whether the plume model fits the readings, and what to say where it does not.

    ``c``: (observations,) the observations (ppm); ``k``: (observations,) the footprint
    they are fitted with (ppm per mg m^-2 s^-1; in a survey, the most probable cell's);
    ``R``: (observations,) their noise variances (ppm^2); ``q50``: the flux (mg m^-2 s^-1)
    they are fitted at, which ``at`` names in the warning; ``obs`` the observations they
    are (for :func:`_one_observation` and :func:`_misfit_hint`'s scatter). Returns ``fits``, the
    chi-square, the misfit's warning (if any) and the warnings about the readings' unit,
    which go first.
    """
    from scipy import stats

    n = c.size
    b, sb = s.weather.background_ppm, s.weather.background_sd_ppm
    sd = np.sqrt(R)
    warnings: list[str] = []
    fitted = b
    if sb > 0:
        # an inferred background: the one the readings imply at the median flux (its
        # conditional posterior mean), not the prior's, which a real offset would fail
        fitted = float((b / sb**2 + np.sum((c - k * q50) / R)) / (1.0 / sb**2 + np.sum(1.0 / R)))
    chi2 = float(np.sum(((c - fitted - k * q50) / sd) ** 2))
    fits = bool(stats.chi2.sf(chi2, n) >= 1e-3)
    if not fits:
        hint = ((_one_observation(c, k, R, fitted, obs) if obs is not None else "")
                or _misfit_hint(c, k * q50, R, fitted, None if obs is None else _scatter(obs)))
        at = f"{at} and the background it implies" if sb > 0 else at
        warnings.append(f"the plume model does not fit the readings (chi-square {chi2:.4g} for "
                        f"{n} observations at {at}){hint}")
    # an uncertain background can absorb a wrong unit (mg m^-3 of CO2 read as ppm fitted
    # with a background of 700 +- 9 ppm under a prior of 400 +- 50, the flux 1.8 times too
    # high): one far out in its prior's tail is as suspect as a misfit
    far = sb > 0 and abs(fitted - b) > BACKGROUND_SDS * sb
    if fits and far:
        warnings.append(f"the readings imply a background of {fitted:.4g} ppm at {at}, "
                        f"{abs(fitted - b) / sb:.1f} prior sds from weather.background_ppm = "
                        f"{b:g} (sd {sb:g}): check the readings' unit and calibration and the "
                        "background's prior")
    suspect = not fits or far
    units: list[str] = []
    level = float(np.median(c))
    low = float(np.quantile(c, 0.1))
    # mg m^-3 of the gas per ppm at the readings' air: the log's where it has the columns
    # (at 795 hPa the scenario's sea level had missed mg m^-3 and blamed the background)
    air = 1.0 if obs is None or obs.air_factor is None else float(np.median(obs.air_factor))
    per_ppm = 1e3 / float(gm3_to_ppm(1.0, temperature=s.weather.temperature_k,
                                     pressure=s.weather.pressure_pa,
                                     molar_mass=s.gas.molar_mass_g_mol)) / air
    # a mole fraction (0.0004 of CO2) or a percentage (0.04 %): below 1 no CO2-sized
    # background's reading in ppm can be; for a gas of a small background (CH4's 1.9 ppm
    # is 1.9e-6) the misfit and clean air (the lowest tenth) at that scale tell it
    near = ({scale: abs(math.log(max(low, 1e-300) * scale / b)) < 0.15 for scale in (1e6, 1e4)}
            if b > 0 else {})
    # a scale must bring them near the background: N2O's 0.33 ppm read against the 400 of
    # a scenario that kept CO2's default had been told to multiply by 1e4 (to 3,300 ppm)
    fraction = (0 < level < 1.0 and b >= 100.0
                and min(abs(math.log(level * scale / b)) for scale in (1e4, 1e6)) < 1.0)
    if fraction or (suspect and any(near.values())):
        # the scale that brings the readings nearer the background
        percent = (abs(math.log(level * 1e4 / b)) < abs(math.log(level * 1e6 / b))
                   if fraction else near[1e4])
        what, scale = ("a percentage", 1e4) if percent else ("a mole fraction", 1e6)
        units.append(f"the readings look like {what}, not ppm (median {level:.3g}, "
                     f"against a background of {b:g} ppm): {b / scale:.3g}"
                     f"{' %' if percent else ''} is {b:g} ppm; multiply the concentration "
                     f"column by {scale:.0e}".replace("e+0", "e"))
    elif (suspect and b > 0 and abs(math.log(per_ppm)) > 0.3
          and abs(math.log(max(low, 1e-300) / (b * per_ppm))) < 0.15):
        # (where a ppm is about a mg m^-3, as CO2's is at 4-6 km, the two cannot be told)
        # a mass concentration: clean air (the lowest tenth) at the background's mg m^-3
        units.append(f"the readings look like a mass concentration in mg m^-3, not ppm "
                     f"(their lowest tenth at {low:.4g}, where the background of {b:g} ppm "
                     f"is {b * per_ppm:.4g} mg m^-3 of {s.gas.name} at "
                     + (f"{s.weather.temperature_k - 273.15:.3g} C and "
                        f"{s.weather.pressure_pa / 100:.4g} hPa" if air == 1.0 else
                        "the log's air temperature and pressure")
                     + f"): divide the concentration column by {per_ppm:.4g}")
    elif suspect and b > 0 and abs(math.log(max(low, 1e-300) / (1e3 * b))) < 0.15:
        # ppb: a gas of a small background (CH4's 1.9 ppm, N2O's 0.33) passes the range
        # check as ppb, where CO2's 400,000 does not
        units.append(f"the readings look like ppb, not ppm (their lowest tenth at {low:.4g}, "
                     f"a thousand times the scenario's background of {b:g} ppm): divide the "
                     "concentration column by 1000")
    elif 0 < level < 0.01 * b:
        units.append(f"the readings (median {level:.3g}) are far below the scenario's "
                     f"background of {b:g} ppm: check their unit (ppm expected, not % or "
                     "mg m^-3) and weather.background_ppm"
                     + (f" (400 ppm, its default, is CO2's, not {s.gas.name}'s)"
                        if b == 400.0 and s.gas.formula != "CO2" else ""))
    return fits, chi2, warnings, units


@dataclass(frozen=True)
class LocationInference:
    """Where the source is and how strong, from one flight's log (a source at an unknown cell).

    Attributes
    ----------
    cells : ndarray of int, shape (candidates, 2)
        The candidate cells.
    p : ndarray, shape (candidates,)
        Posterior probability of each.
    flux : FluxSummary
        The flux marginal (a mixture over the cells): median, mean, 90 % interval.
    prior : FluxSummary
        The flux prior.
    observations, readings : int
    location_entropy : float
        Nats; ``ln(candidates)`` is no information.
    warnings : tuple of str
    tonnes_per_year_per_flux : float
    chi_square : float
        Of the observations at the most probable (stability class, cell) and its flux.
    model_fits : bool
        Whether that chi-square is plausible (p >= 0.001).
    background : (float, float) or None
        Posterior mean and sd of the background (ppm), a mixture over the cells, where
        the scenario has it uncertain (``weather.background_sd_ppm > 0``).
    """

    cells: np.ndarray
    p: np.ndarray
    flux: FluxSummary
    prior: FluxSummary
    observations: int
    readings: int
    location_entropy: float
    warnings: tuple[str, ...]
    tonnes_per_year_per_flux: float
    chi_square: float = math.nan
    model_fits: bool = True
    background: tuple[float, float] | None = None

    def top(self, n: int = 5) -> list[tuple[tuple[int, int], float]]:
        """The ``n`` most probable cells with their probabilities, most probable first."""
        order = np.argsort(-self.p, kind="stable")[:n]
        return [((int(self.cells[i, 0]), int(self.cells[i, 1])), float(self.p[i]))
                for i in order]

    def map_of(self, nx: int, ny: int) -> np.ndarray:
        """The probabilities on the grid, shape (nx, ny) (0 off the candidates)."""
        m = np.zeros((nx, ny))
        m[self.cells[:, 0], self.cells[:, 1]] = self.p
        return m


def name_candidates(message: str, cells: np.ndarray, classes: tuple[int, ...]) -> str:
    """A location kernel's message about "candidate N (flight 0)" of one log's sums (class
    major over ``classes``, the stability class numbers) as the cell and class it is."""
    from fluxpilot.config.stability import STABILITY_LETTERS

    def name(m: re.Match) -> str:
        k, c = divmod(int(m.group(1)), len(cells))
        cls = f", stability class {STABILITY_LETTERS[classes[k]]}" if len(classes) > 1 else ""
        return f"candidate cell ({int(cells[c][0])}, {int(cells[c][1])}){cls}"
    return re.sub(r"candidate (\d+),? ?(?:\(flight 0\))?", name, message)


@contextlib.contextmanager
def candidates_named(cells: np.ndarray, classes: tuple[int, ...]) -> Iterator[None]:
    """Within it, a location kernel's :class:`~fluxpilot.errors.PrecisionError` about one
    log's sums names the candidates' cells and classes (:func:`name_candidates`), not the
    kernel's indices."""
    try:
        yield
    except PrecisionError as exc:
        raise PrecisionError(name_candidates(str(exc), cells, classes)) from None


def _location_posterior(obs: Observations, s: Scenario):
    """The exact (class, cell, flux) posterior of the observations (infer_location) and
    their information and score sums, each (1, classes x candidates)."""
    from fluxpilot.inference.location import location_posterior

    p = s.prior
    R = np.asarray(obs.sd_ppm, dtype=float) ** 2
    info, score = sufficient_statistics(obs.obs_ppm, obs.footprints,
                                        background_ppm=s.weather.background_ppm, obs_var=R,
                                        background_sd_ppm=s.weather.background_sd_ppm)
    I, S = np.asarray(info)[None, :], np.asarray(score)[None, :]
    cells = np.array(s.candidate_cells, dtype=np.int64).reshape(-1, 2)
    with candidates_named(cells, stability_classes(s)):
        post = location_posterior(I, S, prior_log_mean=p.log_mean, prior_log_sd=p.log_sd)
    return post, I, S


def _equally_fitting_cells(I, S, cells: np.ndarray, classes: int) -> int:
    """How many candidate cells fit the observations within a chi-square of 4 of the best
    fit: the readings cannot tell those apart, and the flux prior picks among them.

    ``I``, ``S``: the observations' information and score sums (:func:`_location_posterior`,
    (1, classes x cells)); each candidate's least chi-square over fluxes of at least 0 is
    the same sum less S^2 / I where S > 0. One cell's readings under one wind fit every
    candidate upwind of it alike; where one candidate alone lies upwind, or a turning wind
    swept the plume over the cell, the readings decide, and a warning on the count of cells
    flown had called those the prior's."""
    i, s_ = np.asarray(I, dtype=float)[0], np.asarray(S, dtype=float)[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = np.where((i > 0) & (s_ > 0), s_ * s_ / i, 0.0)
    best = gain.reshape(classes, len(cells)).max(axis=0)     # each cell's best class
    return int(np.sum(best > best.max() - 4.0))


def _location_fit(obs: Observations, s: Scenario, post) -> tuple[bool, float, list[str],
                                                                   list[str]]:
    """:func:`_fit_warnings` of a source at an unknown cell: the known source's fit and
    unit checks at the most probable (class, cell) of the location posterior ``post`` and
    its conditional median flux (where that candidate misfits, so do the others)."""
    best = int(np.argmax(post.p[0]))
    return _fit_warnings(
        np.asarray(obs.obs_ppm, dtype=float), np.asarray(obs.footprints, dtype=float)[:, best],
        np.asarray(obs.sd_ppm, dtype=float) ** 2, float(np.exp(post.mean_log[0, best])), s,
        at="the most probable cell and its posterior median flux", obs=obs)


def fit_warnings(obs: Observations, scenario: Scenario) -> list[str]:
    """The warnings about the readings' unit and the plume model's fit that :func:`infer_flux`
    and :func:`infer_location` give (module notes: *model fits*, *units*), alone, for a
    flight still being flown (``next``): a log in mg m^-3 or a plume the model does not
    describe misleads the belief a policy steers by as it biases the flux. A known source's
    are tested at the exact posterior's median, an unknown one's at the most probable
    (class, cell) and its median. Not the warnings that an unfinished flight expects (the
    plume not yet crossed, the flux not yet constrained).

    Raises
    ------
    FluxpilotError
        No observations, or readings so far from a known source's prior that its posterior
        lies beyond the prior's +-12 sd (as infer_flux).
    """
    if len(obs) < 1:
        raise FluxpilotError("no observations to assimilate")
    if obs.footprints is not None:
        post, _, _ = _location_posterior(obs, scenario)
        _, _, misfit, units = _location_fit(obs, scenario, post)
    else:
        c = np.asarray(obs.obs_ppm, dtype=float)
        k = np.asarray(obs.footprint, dtype=float)
        R = np.asarray(obs.sd_ppm, dtype=float) ** 2
        _, (_, q50, _) = _exact(c, k, R, scenario)
        _, _, misfit, units = _fit_warnings(c, k, R, q50, scenario, obs=obs)
    return units + misfit


def infer_location(obs: Observations, scenario: Scenario) -> LocationInference:
    """The exact posterior over (location, flux) of one flight's observations.

    Every observation carries the footprints of every candidate cell under the wind it
    measured (:func:`fluxpilot.survey.logs.group_readings`); an uncertain background
    (``weather.background_sd_ppm``) is integrated out in the sums
    (:func:`~fluxpilot.inference.exact.sufficient_statistics`), and a stability class the
    scenario lets vary (a log measures none) is summed out: each (class, cell) pair is a
    candidate of the exact posterior, with the class prior uniform over the allowed ones.

    Raises
    ------
    FluxpilotError
        No observations, or observations without candidates' footprints (a known source).

    Examples
    --------
    >>> from fluxpilot.config import scenario_from_mapping
    >>> from fluxpilot.survey.logs import parse_log, group_readings
    >>> s = scenario_from_mapping({"source": {"location": "unknown",
    ...                                       "candidates": [[1, 8], [6, 3]]}})
    >>> log = parse_log("x_m,y_m,z_m,co2_ppm\\n" + "250,750,10,600\\n" * 12, s)
    >>> res = infer_location(group_readings(log, s), s)
    >>> res.top(1)[0][0], res.top(1)[0][1] > 0.99
    ((1, 8), True)
    """
    from fluxpilot.inference.location import PRIOR_CONFLICT_SDS
    from fluxpilot.inference.marginal import flux_quantiles

    check_scenario(scenario)
    _check_observations(obs)
    if len(obs) < 1:
        raise FluxpilotError("no observations to assimilate")
    if obs.footprints is None:
        raise FluxpilotError("the scenario's source is at a known position: use infer_flux")
    s, p = scenario, scenario.prior
    b = s.weather.background_ppm
    R = np.asarray(obs.sd_ppm, dtype=float) ** 2
    post, I, S = _location_posterior(obs, s)
    cells = np.array(s.candidate_cells, dtype=np.int64).reshape(-1, 2)
    C = len(cells)
    classes = I.shape[1] // C      # the stability classes the scenario allows, class-major
    q05, q50, q95 = flux_quantiles(post, I, S, [0.05, 0.5, 0.95], prior_log_mean=p.log_mean,
                                   prior_log_sd=p.log_sd)[0]
    flux = FluxSummary(median=float(q50), mean=float(post.marginal_mean_flux[0]),
                       lower=float(q05), upper=float(q95))
    warnings = []
    signal = np.max(obs.footprints, axis=1) * float(q50)
    if not np.any(signal >= np.sqrt(R)):
        warnings.append("the log never crossed the plume of any candidate cell: at the "
                        f"posterior median flux ({float(q50):.4g} mg m^-2 s^-1) no observation "
                        "expects a signal as large as its noise; the location is the prior's")
    # the known source's test on the marginal: a log that leaves the flux at its prior had
    # warned only about the location
    width = math.log(float(q95)) - math.log(float(q05))
    z = (math.log(float(q50)) - p.log_mean) / p.log_sd if q50 > 0 else -math.inf
    conflict = len(cells) > 1 and abs(z) > PRIOR_CONFLICT_SDS
    # a marginal as wide as a narrow prior's but 11.9 prior sds from it had been called
    # "essentially the prior" beside the conflict's own warning, which names the cause
    if width >= 0.9 * 2.0 * _Z95 * p.log_sd and not conflict:
        warnings.append(
            "the data cannot constrain the flux: its marginal's 90% interval is "
            f"{100 * width / (2 * _Z95 * p.log_sd):.0f}% as wide as the prior's (in log "
            "flux); " + _prior_words(width, p.log_sd))
    p_cell = post.p[0].reshape(classes, C).sum(axis=0)         # the classes summed out
    H = float(-np.sum(np.where(p_cell > 0, p_cell * np.log(np.maximum(p_cell, 1e-300)), 0.0)))
    H = H if H > 0.0 else 0.0      # a certain cell: 0, not the -0.0 --json had printed
    # one candidate: the location is known (its p sums the classes' to 1 - 1e-16, an
    # entropy of 1e-16 above the bound of 0)
    if len(cells) > 1 and H > 0.9 * math.log(len(cells)):
        warnings.append(f"the location is barely constrained: its posterior's entropy is "
                        f"{H:.2f} nats of at most {math.log(len(cells)):.2f}")
    # a planner that never left its start (a flux far above the prior: hovering to halve
    # the flux's variance was worth more than any move) gave P 0.999 to the wrong cell, and
    # a flux of 76,603 for 1e6 with a 90% interval 0.01% wide, without a word
    visited = np.unique(np.asarray(obs.cell, dtype=np.int64).reshape(-1, 2), axis=0)
    if len(cells) > 1 and len(visited) == 1:
        alike = _equally_fitting_cells(I, S, cells, classes)
        if alike > 1:
            i, j = (int(v) for v in visited[0])
            warnings.append(f"every observation was taken at one cell, ({i}, {j}), whose "
                            f"readings {alike} candidate cells fit alike (within a chi-square "
                            "of 4 of the best), each with its own flux: the flux prior picks "
                            "among them (the one whose flux lies nearest the prior's); "
                            "observe at other cells to tell them apart")
    if conflict:
        warnings.append(f"the flux's posterior median, {float(q50):.4g} mg m^-2 s^-1, lies "
                        f"{abs(z):.1f} prior sds {'above' if z > 0 else 'below'} the prior "
                        f"median, {math.exp(p.log_mean):.4g}: the prior all but rules it out, "
                        "and where the readings leave the location open it is the prior that "
                        "picks the cell; check prior.median and prior.geometric_sd")
    c = np.asarray(obs.obs_ppm, dtype=float)
    fits, chi2, misfit, units = _location_fit(obs, s, post)
    warnings = units + warnings + misfit
    warnings.extend(log_warnings(obs, s))
    background = None
    sb = s.weather.background_sd_ppm
    if sb > 0:
        # each candidate's background given its flux moments, mixed over the candidates by
        # their probabilities
        mean, sd = background_posterior(c, obs.footprints, background_ppm=b, obs_var=R,
                                        background_sd_ppm=sb, flux_mean=post.mean_flux[0],
                                        flux_var=post.var_flux[0])
        w = post.p[0]
        m = float(np.sum(w * mean))
        background = (m, math.sqrt(max(float(np.sum(w * (sd * sd + mean * mean))) - m * m,
                                       0.0)))
    return LocationInference(cells=cells, p=p_cell, flux=flux,
                             prior=FluxSummary.lognormal(p.log_mean, p.log_sd),
                             observations=len(obs), readings=int(np.sum(obs.readings)),
                             location_entropy=H, warnings=tuple(warnings),
                             tonnes_per_year_per_flux=float(flux_to_tonnes_per_year(1.0, s)),
                             chi_square=chi2, model_fits=fits, background=background)
