"""Field use: simulate a flight into raw readings, infer the flux from a log, plan flights.

Numerics only; :mod:`fluxpilot.cli.survey` parses flags and prints. Design notes:

* **Schedule.** Observation ``t`` of a flight starts on arrival at its cell and lasts the
  sensor's sampling time (``samples_per_observation * sample_interval_s``, 12 x 10 s = 120 s
  in the paper); the drone then flies to the next cell centre at ``flight.speed_m_s``. The
  first observation starts at 0 s. Simulated readings are taken at ``arrival + r *
  sample_interval_s``, ``r = 0 .. samples - 1``, at the cell centre and the flight altitude.
* **Inference.** Whole-flight ES-MDA (:func:`~fluxpilot.inference.assimilation.esmda_flight`) with the
  scenario's members, iterations and inflation, from a prior ensemble drawn with the
  generator passed in, the log-flux clipped to the prior's +-12 sd after every iteration
  (the range the exact posterior's quadrature covers, so that readings far from what the
  prior expects cannot overflow ``exp``). Beside it the exact posterior by quadrature
  (:func:`~fluxpilot.inference.assimilation.exact_posterior`). The ES-MDA summary is read off the
  final ensemble's members (median, mean, 5 % and 95 % quantiles, linear interpolation); the
  exact one off the quadrature. The 90 % credible interval runs from the 5 % to the 95 %
  quantile. (A lognormal fit of the ensemble gives a wider interval: with the paper's 4
  iterations ES-MDA leaves a few members of the prior's tails behind, which inflate the
  ensemble's sd more than its quantiles; ``benchmarks/bench_coverage.py`` measures both.)
* **Units.** Fluxes in mg m^-2 s^-1 over the source cell; as a mass rate of the gas
  ``flux * cell_size_m**2 * 1e-9 t/mg * 31,557,600 s/yr`` (Julian year), in t per year:
  250 mg m^-2 s^-1 over a 100 m x 100 m cell is 78,894 t CO2 per year.
* **Diagnostics**, each with a warning in words:

  - *crossed the plume*: at least one observation's expected signal at the prior median
    flux, ``k_i * median``, reaches its noise sd. Otherwise the log never saw the plume and
    the posterior is essentially the prior.
  - *constrained*: the exact posterior's 90 % interval of ln flux is less than 90 % as wide
    as the prior's (the data narrowed it by at least 10 %).
  - *model fits*: the chi-square of the observations at the exact posterior median,
    ``sum ((c_i - b - k_i m) / sd_i)^2``, is below its 99.9 % point for ``n`` degrees of
    freedom. A misfit (readings far below background, a plume far stronger than any flux
    the prior allows, a wrong wind) is reported; the numbers stay finite.
  - ES-MDA and the exact posterior *disagree* when their 90 % intervals do not overlap or
    the ensemble's is over 10 times wider (in ln flux): the ensemble's linear updates have
    failed, as they do for readings far outside what the prior expects.
  - the readings' median height is more than max(2 m, 20 %) away from ``grid.altitude_m``,
    the height the footprints are computed at.

* **Many observations.** Above :data:`MAX_ENSEMBLE_OBSERVATIONS` observations (the ES-MDA
  solve is cubic in their number), or when the solve is singular in floating point (a prior
  whose ensemble predicts concentrations some 1e8 noise sds apart), ES-MDA assimilates one
  compressed observation instead,
  ``phi_hat = sum(k_i (c_i - b) / R_i) / I`` with variance ``1 / I``, ``I = sum k_i^2 / R_i``:
  by the Sherman-Morrison identity the update is then the same in distribution, since the
  forward model is linear in the flux.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fluxpilot.model import plume
from fluxpilot.model import sensing
from fluxpilot.inference.assimilation import (ExactPosterior, esmda_flight, exact_posterior,
                                    prior_log_ensemble)
from fluxpilot.env.dynamics import ACTIONS, DX, DY
from fluxpilot.errors import FluxpilotError, ScenarioError
from fluxpilot.survey.logs import MAX_PPM, FlightLog, FlightPlan, Observations, local_to_lonlat
from fluxpilot.config.scenario import Scenario

__all__ = ["MAX_ENSEMBLE_OBSERVATIONS", "SECONDS_PER_YEAR", "FluxSummary",
           "Inference", "NextStep", "flight_plan", "flux_to_tonnes_per_year", "infer_flux",
           "next_step", "observation_schedule", "simulate_log"]

SECONDS_PER_YEAR = 31_557_600.0
"""Seconds in a Julian year (365.25 days), for t per year."""
MAX_ENSEMBLE_OBSERVATIONS = 400
"""Above this many observations ES-MDA assimilates their compressed equivalent (notes)."""
_Z95 = 1.6448536269514722  # standard normal 95 % quantile: the 90 % interval is mu +- _Z95 s
_LOG_RANGE_SD = 12.0       # prior sds either side of the prior median kept by both methods
_MAX_LOG_FLUX = 300.0      # |ln flux| beyond which exp(u)**2 sums could overflow float64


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


def _cell_centres(cells, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    c = (np.asarray(cells, dtype=float).reshape(-1, 2) + 0.5) * scenario.grid.cell_size_m
    return c[:, 0], c[:, 1]


def observation_schedule(cells, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Arrival time and hover time (s) of every observation of a path, each shape (n,).

    ``arrival[0] = 0``; ``arrival[t] = arrival[t-1] + hover + |centre_t - centre_{t-1}| /
    speed``; ``hover = sensor.sampling_time_s`` for every observation.

    Parameters
    ----------
    cells : array_like of int, shape (n, 2)
        Cells ``(i, j)`` of the observations, in flight order.

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> arrival, hover = observation_schedule([(0, 9), (1, 9), (1, 9)], PAPER)
    >>> arrival.tolist(), hover.tolist()    # 120 s per observation, 100 m at 5 m/s
    ([0.0, 140.0, 260.0], [120.0, 120.0, 120.0])
    """
    x, y = _cell_centres(cells, scenario)
    hover = np.full(x.size, scenario.sensor.sampling_time_s)
    transit = np.hypot(np.diff(x), np.diff(y)) / scenario.flight.speed_m_s
    arrival = np.concatenate([[0.0], np.cumsum(hover[:-1] + transit)])
    return arrival, hover


def simulate_log(cells, scenario: Scenario, *, flux: float,
                 rng: np.random.Generator | int | None = None) -> FlightLog:
    """Raw sensor readings of a flight over the scenario's plume, as a flight log.

    At each observation cell the drone takes ``sensor.samples_per_observation`` readings
    ``b + k flux + e``, ``e ~ N(0, noise_sd^2)`` independent, at the cell centre and the flight
    altitude, timed by :func:`observation_schedule`. A sensor reports no negative
    concentration: readings below 0 ppm (possible only with a background within a few noise
    sds of 0) are written as 0.

    Parameters
    ----------
    cells : array_like of int, shape (n, 2)
        Observation cells in flight order (a policy's path).
    flux : float
        True source flux (mg m^-2 s^-1), > 0.
    rng : numpy.random.Generator, int or None
        Source of the noise.

    Returns
    -------
    FlightLog
        ``n * samples`` readings, no ``sigma_ppm``.

    Raises
    ------
    FluxpilotError
        The flux would give readings above the log format's :data:`~fluxpilot.survey.logs.MAX_PPM`.

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> log = simulate_log([(2, 7), (3, 7)], PAPER, flux=250.0, rng=1)
    >>> len(log), log.time_s[:2].tolist(), float(log.x_m[0]), float(log.z_m[0])
    (24, [0.0, 10.0], 250.0, 10.0)
    """
    rng = np.random.default_rng(rng)
    s = scenario
    flux = float(flux)
    if not (math.isfinite(flux) and flux > 0):
        raise FluxpilotError(f"flux = {flux!r} is not allowed: must be a number > 0 "
                             "(mg m^-2 s^-1)")
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    k = plume.unit_footprint(s)[cells[:, 0], cells[:, 1]]
    b = s.weather.background_ppm
    peak = b + float(k.max(initial=0.0)) * flux + 6.0 * s.sensor.noise_sd_ppm
    if not peak <= MAX_PPM:
        raise FluxpilotError(f"flux = {flux:g} mg m^-2 s^-1 is not allowed: on this path it "
                             f"gives readings up to about {peak:.0f} ppm, above the flight log's "
                             f"limit of {MAX_PPM:g} ppm")
    n = s.sensor.samples_per_observation
    readings = sensing.raw_readings(flux, k, background_ppm=b, noise_sd_ppm=s.sensor.noise_sd_ppm,
                                    samples=n, rng=rng)             # (locations, samples)
    arrival, _ = observation_schedule(cells, s)
    t = arrival[:, None] + s.sensor.sample_interval_s * np.arange(n)
    x, y = _cell_centres(cells, s)
    shape = (k.size, n)
    return FlightLog(x_m=np.broadcast_to(x[:, None], shape).ravel().copy(),
                     y_m=np.broadcast_to(y[:, None], shape).ravel().copy(),
                     z_m=np.full(k.size * n, s.grid.altitude_m),
                     co2_ppm=np.maximum(readings, 0.0).ravel(), time_s=t.ravel(),
                     name="<simulated>")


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
        q05, q50, q95 = np.quantile(u, [0.05, 0.5, 0.95])
        return cls(median=math.exp(q50), mean=float(np.mean(np.exp(u))), lower=math.exp(q05),
                   upper=math.exp(q95))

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


def _check_prior_range(scenario: Scenario) -> tuple[float, float]:
    p = scenario.prior
    lo = p.log_mean - _LOG_RANGE_SD * p.log_sd
    hi = p.log_mean + _LOG_RANGE_SD * p.log_sd
    # the ensemble's moments square predicted concentrations ~ exp(u): keep exp(2u) finite
    if hi > _MAX_LOG_FLUX or lo < -_MAX_LOG_FLUX:
        key, value = (("prior.median", p.median) if abs(p.log_mean) >= _MAX_LOG_FLUX
                      else ("prior.geometric_sd", p.geometric_sd))
        raise ScenarioError(key, value, f"the prior's +-12 sd (median {p.median:g}, geometric "
                            f"sd {p.geometric_sd:g}) reach fluxes of exp({lo:.0f}) to "
                            f"exp({hi:.0f}) mg m^-2 s^-1, beyond what the assimilation can "
                            f"compute in floating point: ln(median) +- 12 ln(geometric sd) must "
                            f"stay within +-{_MAX_LOG_FLUX:g}")
    return lo, hi


def _compressed(c, k, R, b):
    """One observation carrying all the information of ``c``, ``k``, ``R`` (module notes)."""
    info = float(np.sum(k * k / R))
    if not info > 0:   # no observation sees the plume: nothing to assimilate
        return np.array([b]), np.array([0.0]), np.array([1.0])
    phi_hat = float(np.sum(k * (c - b) / R)) / info
    return np.array([b + phi_hat]), np.array([1.0]), np.array([1.0 / info])


def _whole_flight_esmda(u, c, k, R, s: Scenario, rng, bounds):
    """ES-MDA of all observations at once; their compressed equivalent when there are too many
    for the (n, n) solve, or when that solve is singular in floating point (an ensemble
    predicting concentrations some 1e8 times the noise)."""
    kw = dict(background_ppm=s.weather.background_ppm, iterations=s.assimilation.iterations,
              alpha=s.assimilation.alpha, rng=rng, log_bounds=bounds)
    if c.size <= MAX_ENSEMBLE_OBSERVATIONS:
        try:
            a = esmda_flight(u, c[None, :], k[None, :], obs_var=R[None, :], **kw)
            if np.all(np.isfinite(a.log_flux)):
                return a
        except np.linalg.LinAlgError:
            pass
    c1, k1, R1 = _compressed(c, k, R, s.weather.background_ppm)
    return esmda_flight(u, c1[None, :], k1[None, :], obs_var=R1[None, :], **kw)


def infer_flux(obs: Observations, scenario: Scenario, *,
               rng: np.random.Generator | int | None = None) -> Inference:
    """Posterior of the source flux from one flight's observations (module notes).

    Parameters
    ----------
    obs : Observations
        From :func:`fluxpilot.survey.logs.group_readings`; at least one observation.
    scenario : Scenario
        Prior, background, assimilation settings and the cell area.
    rng : numpy.random.Generator, int or None
        Source of the ES-MDA prior ensemble and perturbations.

    Returns
    -------
    Inference

    Raises
    ------
    ScenarioError
        A prior too wide for floating point.
    FluxpilotError
        No observations, or readings so far from the prior that the posterior lies beyond the
        prior's +-12 sd.

    Examples
    --------
    Twelve observations at the hotspot of the paper's plume, at a true flux of 250:

    >>> from fluxpilot.survey import logs as fieldlog
    >>> from fluxpilot.config.scenario import PAPER
    >>> log = simulate_log([(2, 7)] * 12, PAPER, flux=250.0, rng=3)
    >>> res = infer_flux(fieldlog.group_readings(log, PAPER), PAPER, rng=4)
    >>> res.observations, res.crossed_plume, res.constrained
    (12, True, True)
    >>> res.exact.covers(250.0) and res.enkf.covers(250.0)
    True
    """
    rng = np.random.default_rng(rng)
    s = scenario
    n = len(obs)
    if n < 1:
        raise FluxpilotError("no observations to assimilate")
    lo, hi = _check_prior_range(s)
    p, b = s.prior, s.weather.background_ppm
    c = np.asarray(obs.obs_ppm, dtype=float)
    k = np.asarray(obs.footprint, dtype=float)
    R = np.asarray(obs.sd_ppm, dtype=float) ** 2

    # -- exact posterior by quadrature
    try:
        post = exact_posterior(c, k, background_ppm=b, obs_var=R, prior_median=p.median,
                               prior_geometric_sd=p.geometric_sd)
        q05, q50, q95 = (float(v) for v in post.quantile([0.05, 0.5, 0.95]))
        ok = math.isfinite(post.mean) and 0 < q05 <= q50 <= q95 < math.inf
    except (IndexError, ValueError, ZeroDivisionError, FloatingPointError):
        ok = False   # no node of the quadrature grid is within reach of the likelihood's peak
    if not ok:
        raise FluxpilotError(
            "the readings and the scenario's prior are incompatible: the posterior lies beyond "
            f"the prior's +-12 sd (median {p.median:g}, geometric sd {p.geometric_sd:g} "
            "mg m^-2 s^-1), where the quadrature cannot follow it; check prior.median and "
            "prior.geometric_sd")
    exact = FluxSummary(median=q50, mean=post.mean, lower=q05, upper=q95)

    # -- whole-flight ES-MDA (API names -> the paper's: c, k, R)
    u = prior_log_ensemble(p.median, p.geometric_sd, 1, s.assimilation.members, rng)
    a = _whole_flight_esmda(u, c, k, R, s, rng, (lo, hi))
    ens = a.log_flux[0]
    enkf = FluxSummary.ensemble(ens)
    prior = FluxSummary.lognormal(p.log_mean, p.log_sd)

    # -- diagnostics
    from scipy import stats

    sd = np.sqrt(R)
    warnings = []
    signal = k * p.median
    crossed = bool(np.any(signal >= sd))
    if not crossed:
        warnings.append(
            f"the log never crossed the plume: at the prior median flux ({p.median:g} "
            f"mg m^-2 s^-1) the strongest expected signal of any observation is "
            f"{signal.max():.3g} ppm, below its noise sd of {sd[np.argmax(signal)]:.3g} ppm")
    width = math.log(q95) - math.log(q05)
    constrained = bool(width < 0.9 * 2.0 * _Z95 * p.log_sd)
    if not constrained:
        warnings.append(
            "the data cannot constrain the flux: the posterior's 90% interval is "
            f"{100 * width / (2 * _Z95 * p.log_sd):.0f}% as wide as the prior's (in log "
            "flux); the estimate is essentially the prior")
    chi2 = float(np.sum(((c - b - k * q50) / sd) ** 2))
    fits = bool(stats.chi2.sf(chi2, n) >= 1e-3)
    if not fits:
        mean_dev = float(np.sum((c - b) / R) / np.sum(1.0 / R))
        hint = (f"; the readings average {-mean_dev:.3g} ppm below the scenario's background of "
                f"{b:g} ppm: check weather.background_ppm and the sensor's calibration"
                if mean_dev < -3.0 * float(1.0 / np.sqrt(np.sum(1.0 / R))) else
                "; check the wind, the source position and the prior in the scenario")
        warnings.append(f"the plume model does not fit the readings (chi-square {chi2:.4g} for "
                        f"{n} observations at the posterior median){hint}")
    enkf_width = math.log(enkf.upper) - math.log(enkf.lower)
    if enkf.upper < exact.lower or enkf.lower > exact.upper or enkf_width > 10.0 * width:
        how = ("do not overlap" if enkf.upper < exact.lower or enkf.lower > exact.upper
               else "the ensemble's is over 10 times wider")
        warnings.append(f"ES-MDA and the exact posterior disagree (90% intervals "
                        f"{enkf.lower:.4g} to {enkf.upper:.4g} and {exact.lower:.4g} to "
                        f"{exact.upper:.4g} mg m^-2 s^-1: {how}): the ensemble's linear "
                        "updates fail for readings this far from what the prior expects; use "
                        "the exact posterior")
    alt = s.grid.altitude_m
    dz = float(np.median(np.abs(np.asarray(obs.z_m) - alt)))
    if dz > max(2.0, 0.2 * alt):
        warnings.append(f"the readings were taken about {dz:.3g} m away from the scenario's "
                        f"flight altitude of {alt:g} m (grid.altitude_m), where the footprints "
                        "are computed")
    res = Inference(enkf=enkf, exact=exact, prior=prior, observations=n,
                    readings=int(np.sum(obs.readings)), crossed_plume=crossed,
                    constrained=constrained, model_fits=fits, warnings=tuple(warnings),
                    tonnes_per_year_per_flux=float(flux_to_tonnes_per_year(1.0, s)),
                    ensemble_log_flux=ens, posterior=post, chi_square=chi2)
    if not (enkf._finite() and exact._finite() and np.all(np.isfinite(ens))):
        raise FluxpilotError("the posterior could not be computed in floating point for these "
                             f"readings (ES-MDA {enkf}, exact {exact}); check the scenario")
    return res


def flight_plan(cells, scenario: Scenario) -> FlightPlan:
    """Waypoints of a path of observation cells, timed by :func:`observation_schedule`.

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> plan = flight_plan([(0, 9), (1, 9), (1, 9), (1, 8)], PAPER)
    >>> plan.cell.tolist(), plan.arrival_s.tolist(), plan.hover_s.tolist()
    ([[0, 9], [1, 9], [1, 8]], [0.0, 140.0, 400.0], [120.0, 240.0, 120.0])
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    arrival, hover = observation_schedule(cells, scenario)
    new = np.ones(len(cells), dtype=bool)
    new[1:] = np.any(cells[1:] != cells[:-1], axis=1)
    way = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    x, y = _cell_centres(cells[first], scenario)
    lon = lat = None
    if scenario.site.has_origin:
        lon, lat = local_to_lonlat(x, y, scenario.site)
    z = np.full(x.size, scenario.grid.altitude_m)
    return FlightPlan(cell=cells[first], x_m=x, y_m=y, z_m=z,
                      arrival_s=arrival[first], hover_s=np.bincount(way, weights=hover),
                      observations=np.bincount(way).astype(np.int64), lon=lon, lat=lat)


@dataclass(frozen=True)
class NextStep:
    """What an ongoing flight does next.

    Attributes
    ----------
    observations, budget : int
        Observations so far (an incomplete one included) and the flight's total.
    cell : (int, int)
        Cell of the last observation: where the drone is.
    readings_missing : int
        Readings still to take there to complete its observation (0 when complete).
    done : bool
        The budget is used up: after any missing readings the flight is over.
    action : str or None
        Greedy action of the Q-table (``"+x"``, ``"-x"``, ``"+y"``, ``"-y"``, ``"hover"``).
    next_cell : (int, int) or None
        Cell of the next observation.
    x_m, y_m, z_m, lon, lat : float or None
        Its centre (m; WGS84 degrees with a site origin).
    transit_s, hover_s : float
        Flight time to it (s, after any missing readings) and the time to hover there (s).
    """

    observations: int
    budget: int
    cell: tuple[int, int]
    readings_missing: int
    done: bool
    action: str | None = None
    next_cell: tuple[int, int] | None = None
    x_m: float | None = None
    y_m: float | None = None
    z_m: float | None = None
    lon: float | None = None
    lat: float | None = None
    transit_s: float = 0.0
    hover_s: float = 0.0


def next_step(q: np.ndarray, obs: Observations, scenario: Scenario) -> NextStep:
    """Next waypoint of an ongoing flight: the greedy action of ``q`` at its current state.

    The state is the cell of the last observation and its index ``t = observations - 1``
    (the Q-table's time axis); an observation with fewer than ``samples_per_observation``
    readings is still being taken.

    Parameters
    ----------
    q : ndarray, shape (nx, ny, observations, 5)
        A trained Q-table (:mod:`fluxpilot.agents.qlearning`).
    obs : Observations
        The flight so far (:func:`fluxpilot.survey.logs.group_readings`).

    Examples
    --------
    >>> from fluxpilot.survey import logs as fieldlog
    >>> from fluxpilot.agents.qlearning import new_q_table
    >>> from fluxpilot.config.scenario import PAPER
    >>> q = new_q_table(10, 10, 16)   # all zero: ties go to the first action, +x
    >>> obs = fieldlog.group_readings(simulate_log([(0, 9)], PAPER, flux=100.0, rng=0), PAPER)
    >>> st = next_step(q, obs, PAPER)
    >>> st.observations, st.action, st.next_cell, st.transit_s, st.hover_s
    (1, '+x', (1, 9), 20.0, 120.0)
    """
    from fluxpilot.agents.qlearning import greedy_action

    s = scenario
    g = s.grid
    if q.ndim != 4 or q.shape[:2] != (g.nx, g.ny) or q.shape[3] != len(ACTIONS):
        raise ValueError(f"`q` must be shaped ({g.nx}, {g.ny}, T, {len(ACTIONS)}), got {q.shape}")
    n = len(obs)
    if n < 1:
        raise FluxpilotError("no observations yet: the flight starts at its first waypoint")
    budget = int(q.shape[2])
    x, y = (int(v) for v in obs.cell[-1])
    missing = max(0, s.sensor.samples_per_observation - int(obs.readings[-1]))
    if n >= budget:
        return NextStep(n, budget, (x, y), missing, True)
    a = int(greedy_action(q, x, y, n - 1)[0])
    nx_, ny_ = x + int(DX[a]), y + int(DY[a])
    cx, cy = _cell_centres([(nx_, ny_)], s)
    lon = lat = None
    if s.site.has_origin:
        lo, la = local_to_lonlat(cx, cy, s.site)
        lon, lat = float(lo[0]), float(la[0])
    transit = math.hypot(DX[a], DY[a]) * g.cell_size_m / s.flight.speed_m_s
    return NextStep(n, budget, (x, y), missing, False, ACTIONS[a], (nx_, ny_), float(cx[0]),
                    float(cy[0]), g.altitude_m, lon, lat, float(transit),
                    s.sensor.sampling_time_s)
