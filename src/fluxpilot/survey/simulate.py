"""Simulated flights as raw sensor readings: what a drone flying a path would log.

* **Schedule.** Observation ``t`` of a flight starts on arrival at its cell and lasts the
  sensor's sampling time (``samples_per_observation * sample_interval_s``, 12 x 10 s = 120 s
  in the paper); the drone then flies to the next cell centre at ``flight.speed_m_s``. The
  first observation starts at 0 s. Simulated readings are taken at ``arrival + r *
  sample_interval_s``, ``r = 0 .. samples - 1``, at the cell centre and the flight altitude.
"""

from __future__ import annotations

import math

import numpy as np

from fluxpilot.config.scenario import Scenario, check_scenario
from fluxpilot.errors import FluxpilotError
from fluxpilot.model import sensing
from fluxpilot.kernels.streams import seeded_generator
from fluxpilot.model.footprint import Footprint
from fluxpilot.model.grid import centre_of, off_grid, whole_indices
from fluxpilot.survey.logs import MAX_PPM, FlightLog

__all__ = ["checked_cells", "observation_schedule", "simulate_log"]


def _cell_centres(cells, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    return centre_of(c[:, 0], c[:, 1], cell_size_m=scenario.grid.cell_size_m)


def checked_cells(cells, scenario: Scenario) -> np.ndarray:
    """A path's observation cells as int64 ``(n, 2)``, each an integer cell of the grid.

    Raises
    ------
    ValueError
        A cell that is not two integers, or one off the grid (numpy would wrap a negative
        index round to the far edge's readings).
    """
    raw = np.asarray(cells)
    if not whole_indices(raw):
        raise ValueError(f"cells must be integer cell indices (i, j), got {raw.dtype} values")
    if raw.size and (raw.ndim != 2 or raw.shape[1] != 2):
        # a reshape would pair the columns of (n, 3) cells across rows
        raise ValueError(f"cells must be shaped (n, 2): one (i, j) per observation, got "
                         f"shape {raw.shape}")
    r = raw.reshape(-1, 2)
    g = scenario.grid
    # compared before the cast, which would turn 1e20 into -9223372036854775808
    off = np.flatnonzero(off_grid(r, g.nx, g.ny))
    if off.size:
        x0, y0 = r[off[0]]
        raise ValueError(f"cell ({x0:g}, {y0:g}), observation {off[0] + 1} of the path, is off "
                         f"the {g.nx} x {g.ny} grid")
    return r.astype(np.int64)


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


def simulate_log(cells, scenario: Scenario, footprint: Footprint | None, *, flux: float,
                 rng: np.random.Generator | int, k=None, wind=None,
                 observed=None) -> FlightLog:
    """Raw sensor readings of a flight over the scenario's plume, as a flight log.

    At each observation cell the drone takes ``sensor.samples_per_observation`` readings
    ``b + k flux + e``, ``e ~ N(0, noise_sd^2)`` independent, at the cell centre and the flight
    altitude, timed by :func:`observation_schedule`. A sensor reports no negative
    concentration: readings below 0 ppm (possible only with a background within a few noise
    sds of 0) are written as 0, which raises the observations' means (``infer`` counts such
    readings and warns; ``simulate`` too).

    A flight flown closed loop has already drawn its observations, and its policy chose its
    cells from them: given ``observed``, each observation's readings are drawn given their
    mean, ``observed + noise_sd (z - mean(z))`` with ``z`` standard normal (the readings'
    conditional law given their mean), so the log's means are the observations the policy
    saw and ``infer`` on the log gives the belief the drone had.

    Parameters
    ----------
    cells : array_like of int, shape (n, 2)
        Observation cells in flight order (a policy's path).
    flux : float
        True source flux (mg m^-2 s^-1), > 0.
    rng : numpy.random.Generator or int
        Source of the noise (an int seeds a new generator); required, so that a log is
        never drawn from an unseeded one.
    k : array_like, shape (n,), optional
        The true source's footprint at each observation, instead of ``footprint`` at the
        cells: a survey flight's, under its own weather
        (:func:`fluxpilot.experiments.evaluation.fly_one`).
    wind : (array_like, array_like), optional
        Wind speed (m/s) and direction (degrees) of each observation, written into the
        log's wind columns for every reading of it.
    observed : array_like, shape (n,), optional
        Each observation's mean reading (ppm) as a closed-loop flight drew it
        (:class:`fluxpilot.experiments.evaluation.SimulatedFlight`); None: drawn here.

    Returns
    -------
    FlightLog
        ``n * samples`` readings, no ``sigma_ppm``.

    Raises
    ------
    FluxpilotError
        The flux (or the background and noise alone) would give readings above the log
        format's :data:`~fluxpilot.survey.logs.MAX_PPM`.
    ValueError
        A cell off the grid or not of integers (:func:`checked_cells`).

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> from fluxpilot.model.footprint import build_footprint
    >>> log = simulate_log([(2, 7), (3, 7)], PAPER, build_footprint(PAPER), flux=250.0, rng=1)
    >>> len(log), log.time_s[:2].tolist(), float(log.x_m[0]), float(log.z_m[0])
    (24, [0.0, 10.0], 250.0, 10.0)
    """
    rng = seeded_generator(rng)
    s = check_scenario(scenario)
    flux = float(flux)
    if not (math.isfinite(flux) and flux > 0):
        raise FluxpilotError(f"flux = {flux!r} is not allowed: must be a number > 0 "
                             "(mg m^-2 s^-1)")
    cells = checked_cells(cells, s)
    if len(cells) == 0:
        raise ValueError("`cells` is empty: a flight has at least one observation cell")
    if k is None and footprint is None:
        raise ValueError("simulate_log needs the source's `footprint` (a Footprint) or its "
                         "footprint `k` at each observation")
    k = (footprint.at(cells[:, 0], cells[:, 1]) if k is None
         else np.asarray(k, dtype=float).reshape(-1))
    if k.shape != (len(cells),) or not (np.all(np.isfinite(k)) and np.all(k >= 0)):
        raise ValueError(f"`k` must be one finite footprint >= 0 per observation cell "
                         f"({len(cells)}; ppm per mg m^-2 s^-1), got shape {k.shape}")
    b = s.weather.background_ppm
    noise = s.sensor.noise_sd_ppm
    if observed is not None:
        observed = np.asarray(observed, dtype=float).reshape(-1)
        if observed.shape != k.shape:
            raise FluxpilotError(f"{observed.size} observed values for {k.size} observations")
        if not np.all(np.isfinite(observed)):
            i = int(np.argmax(~np.isfinite(observed)))
            raise FluxpilotError(f"observed value {i + 1} is {float(observed[i])!r}: the "
                                 "observations' means must be finite (ppm)")
    peak = (b + float(k.max(initial=0.0)) * flux if observed is None
            else float(observed.max(initial=b))) + 6.0 * noise
    if not b + 6.0 * noise <= MAX_PPM:
        # no flux helps: the background and the noise alone reach the log's limit
        raise FluxpilotError(f"the scenario's weather.background_ppm = {b:g} and "
                             f"sensor.noise_sd_ppm = {noise:g} give readings up to about "
                             f"{b + 6.0 * noise:.0f} ppm (6 noise sds) at any flux, above the "
                             f"flight log's limit of {MAX_PPM:g} ppm: lower either")
    if not peak <= MAX_PPM:
        raise FluxpilotError(f"flux = {flux:g} mg m^-2 s^-1 is not allowed: on this path it "
                             f"gives readings up to about {peak:.0f} ppm, above the flight log's "
                             f"limit of {MAX_PPM:g} ppm")
    n = s.sensor.samples_per_observation
    if observed is None:
        readings = sensing.raw_readings(flux, k, background_ppm=b, noise_sd_ppm=noise,
                                        samples=n, rng=rng)         # (locations, samples)
    else:
        z = rng.standard_normal((k.size, n))
        readings = observed[:, None] + noise * (z - z.mean(axis=1, keepdims=True))
    arrival, _ = observation_schedule(cells, s)
    t = arrival[:, None] + s.sensor.sample_interval_s * np.arange(n)
    x, y = _cell_centres(cells, s)
    shape = (k.size, n)
    speed = direction = None
    if wind is not None:
        speed = np.repeat(np.asarray(wind[0], dtype=float), n)
        direction = np.repeat(np.asarray(wind[1], dtype=float), n)
    return FlightLog(x_m=np.broadcast_to(x[:, None], shape).ravel().copy(),
                     y_m=np.broadcast_to(y[:, None], shape).ravel().copy(),
                     z_m=np.full(k.size * n, s.grid.altitude_m),
                     co2_ppm=np.maximum(readings, 0.0).ravel(), time_s=t.ravel(),
                     name="<simulated>", wind_speed_m_s=speed, wind_direction_deg=direction)
