"""Flight plans: waypoints with arrival and hover times, their formats, a user's path, and
the next waypoint of an ongoing flight.

A plan is the path of a policy turned into waypoints (consecutive observations in one cell
share a waypoint), timed by :func:`~fluxpilot.survey.simulate.observation_schedule`, written
as CSV (:func:`format_plan_csv`) or GeoJSON (:func:`plan_geojson`). :func:`read_path` reads a
path back, from such a file or from ``x,y;x,y;...`` text, for ``fluxpilot evaluate path:FILE``.
"""

from __future__ import annotations

import copy
import csv
import errno
import io
import json
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fluxpilot.agents.base import Policy
from fluxpilot.config.scenario import Scenario
from fluxpilot.config.toml import MAX_TOML_BYTES
from fluxpilot.env.dynamics import Observation
from fluxpilot.errors import FluxpilotError, InputFileError
from fluxpilot.files import os_error, read_at_most
from fluxpilot.inference.esmda import esmda_sequential, prior_log_ensemble
from fluxpilot.model.grid import (ACTIONS, DX, DY, HOVER, available_actions, cell_runs,
                                  centre_of, is_transit, off_grid, transit_target)
from fluxpilot.model.weather import WeatherDraw, scenario_kernels
from fluxpilot.survey.geo import local_to_lonlat
from fluxpilot.survey.logs import Observations, no_stability_class
from fluxpilot.survey.simulate import checked_cells, observation_schedule

__all__ = ["CLASS_DOUBT", "FlightPlan", "NextStep", "antimeridian_parts", "flight_observation",
           "flight_plan", "format_plan_csv", "hold_s", "inlet_wait", "next_step",
           "plan_geojson", "read_path", "seconds_text", "stability_probabilities"]

CLASS_DOUBT = 0.9
"""``next`` warns where the most probable stability class of a log (source at an unknown
cell) is below this probability: the waypoint may hang on the class."""


@dataclass(frozen=True)
class FlightPlan:
    """Waypoints of a flight; consecutive observations in one cell share a waypoint.

    All arrays are shaped (waypoints,) (``cell``: (waypoints, 2)).

    Attributes
    ----------
    cell : ndarray of int
        Grid cell ``(i, j)``.
    x_m, y_m, z_m : ndarray
        Cell centre (m along the grid's x and y axes from its corner: east and north when
        the grid is not turned, ``--rotation-deg`` 0) and the flight altitude.
    arrival_s, hover_s : ndarray
        Arrival time from the start (s) and the time to hover there (s).
    observations : ndarray of int
        Observations to take at the waypoint (``hover_s / sampling_time_s``).
    lon, lat : ndarray or None
        WGS84 degrees, when the scenario has a site origin.
    rotation_deg : float
        Bearing of the grid's +y axis (degrees clockwise from north) the lon/lat were turned
        by; the mission writers draw the grid's outline with it.
    """

    cell: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray
    arrival_s: np.ndarray
    hover_s: np.ndarray
    observations: np.ndarray
    lon: np.ndarray | None = None
    lat: np.ndarray | None = None
    rotation_deg: float = 0.0

    def __len__(self) -> int:
        return int(self.arrival_s.size)

    @property
    def duration_s(self) -> float:
        """From the first waypoint's arrival to the last one's end (s): the way back is
        :attr:`return_m`."""
        return float(self.arrival_s[-1] + self.hover_s[-1])

    @property
    def return_m(self) -> float:
        """The straight way back from the last waypoint to the first (m), which a mission's
        return to launch flies (the take-off point is the first waypoint), at the flight
        altitude; its climb and landing are the autopilot's."""
        return float(math.hypot(self.x_m[-1] - self.x_m[0], self.y_m[-1] - self.y_m[0]))


def hold_s(hover_s: float) -> float:
    """A hover time as a mission writes it (s): rounded up to the millisecond, never below
    the time the observations take (rounded to 0.1 s, 0.25 s had been 0.2 s: the drone left
    before its last reading, and 0.04 s had been no hover at all)."""
    return math.ceil(round(float(hover_s) * 1000.0, 6)) / 1000.0


def seconds_text(t_s: float) -> str:
    """A plan's time in a table: to 0.1 s where that is exact (``120.0``), else to the
    millisecond, rounded up (:func:`hold_s`)."""
    t = hold_s(t_s)
    return f"{t:.1f}" if abs(t * 10.0 - round(t * 10.0)) < 1e-6 else f"{t:.3f}"


def format_plan_csv(plan: FlightPlan) -> str:
    """A flight plan as CSV text, one row per waypoint.

    Columns ``waypoint, cell_x, cell_y, x_m, y_m, z_m[, lon, lat], arrival_s, hover_s,
    observations``: metres in the grid frame, WGS84 degrees when the plan has them, seconds
    from the start of the flight.
    """
    geo = plan.lon is not None
    cols = (["waypoint", "cell_x", "cell_y", "x_m", "y_m", "z_m"] + (["lon", "lat"] if geo else [])
            + ["arrival_s", "hover_s", "observations"])
    out = [",".join(cols)]
    for w in range(len(plan)):
        cells = [str(w), str(int(plan.cell[w, 0])), str(int(plan.cell[w, 1])),
                 f"{plan.x_m[w]:.3f}", f"{plan.y_m[w]:.3f}", f"{plan.z_m[w]:.3f}"]
        if geo:
            cells += [f"{plan.lon[w]:.7f}", f"{plan.lat[w]:.7f}"]
        cells += [f"{plan.arrival_s[w]:.1f}", seconds_text(plan.hover_s[w]),
                  str(int(plan.observations[w]))]
        out.append(",".join(cells))
    return "\n".join(out) + "\n"


def plan_geojson(plan: FlightPlan, properties: dict | None = None) -> dict:
    """A flight plan as a GeoJSON (RFC 7946) FeatureCollection in WGS84 lon/lat.

    The first feature is the path, a ``LineString`` through the waypoints (its properties:
    ``properties`` plus the totals: ``waypoints``, ``observations``, ``duration_s``,
    ``return_m``), cut at the 180th meridian into a ``MultiLineString`` where it crosses it
    (RFC 7946, 3.1.9: viewers draw a line across it the long way round the globe); then one
    ``Point`` per waypoint with ``index``,
    ``cell``, ``x_m``, ``y_m``, ``z_m`` (height above ground), ``arrival_s``, ``hover_s`` and
    ``observations``.

    Raises
    ------
    ValueError
        The plan has no lon/lat (the scenario has no site origin).
    """
    if plan.lon is None:
        raise ValueError("the plan has no lon/lat: its scenario has no site origin")
    coords = [[round(float(lo), 7), round(float(la), 7)] for lo, la in zip(plan.lon, plan.lat)]
    line = coords if len(coords) > 1 else coords * 2   # a LineString needs two positions
    parts = antimeridian_parts(line)
    geometry = ({"type": "LineString", "coordinates": parts[0]} if len(parts) == 1 else
                {"type": "MultiLineString", "coordinates": parts})
    features = [{"type": "Feature", "geometry": geometry,
                 "properties": dict(properties or {}, waypoints=len(plan),
                                    observations=int(plan.observations.sum()),
                                    duration_s=round(plan.duration_s, 1),
                                    return_m=round(plan.return_m, 1))}]
    for w in range(len(plan)):
        features.append({"type": "Feature",
                         "geometry": {"type": "Point", "coordinates": coords[w]},
                         "properties": {"index": w,
                                        "cell": [int(plan.cell[w, 0]), int(plan.cell[w, 1])],
                                        "x_m": round(float(plan.x_m[w]), 3),
                                        "y_m": round(float(plan.y_m[w]), 3),
                                        "z_m": round(float(plan.z_m[w]), 3),
                                        "arrival_s": round(float(plan.arrival_s[w]), 1),
                                        "hover_s": hold_s(plan.hover_s[w]),
                                        "observations": int(plan.observations[w])}})
    return {"type": "FeatureCollection", "features": features}


def antimeridian_parts(coords: list) -> list[list]:
    """A line's ``[lon, lat]`` positions cut where a step crosses the 180th meridian (a
    longitude step over 180 degrees: the short way round), each cut ending and starting on
    it at the latitude where the step crosses it; one part where none does. A waypoint on
    the meridian itself (a longitude rounded to 180) gives no part of no length.

    Examples
    --------
    >>> antimeridian_parts([[179.0, 10.0], [-179.0, 12.0]])
    [[[179.0, 10.0], [180.0, 11.0]], [[-180.0, 11.0], [-179.0, 12.0]]]
    >>> antimeridian_parts([[-180.0, 0.0], [179.5, 1.0]])
    [[[180.0, 0.0], [179.5, 1.0]]]
    """
    parts = [[list(coords[0])]]
    for (lo0, la0), (lo1, la1) in zip(coords[:-1], coords[1:]):
        step = lo1 - lo0
        if abs(step) > 180.0:
            edge = 180.0 if step < 0 else -180.0        # the side the line leaves by
            across = step + (360.0 if step < 0 else -360.0)
            f = (edge - lo0) / across if across else 0.0
            lat = round(la0 + f * (la1 - la0), 7)
            parts[-1].append([edge, lat])
            parts.append([[-edge, lat]])
        parts[-1].append([lo1, la1])
    if len(parts) > 1:
        # cut at a waypoint on the meridian, a part is one point repeated: invalid to GEOS
        parts = [p for p in ([q for k, q in enumerate(part) if k == 0 or q != part[k - 1]]
                             for part in parts) if len(p) > 1] or [list(map(list, coords))]
    return parts


def flight_plan(cells, scenario: Scenario, *, rotation_deg: float = 0.0) -> FlightPlan:
    """Waypoints of a path of observation cells, timed by :func:`observation_schedule`.

    ``lon``/``lat`` come with a site origin, for a grid whose +y axis points at the bearing
    ``rotation_deg`` (degrees clockwise from north; :mod:`fluxpilot.survey.geo`).

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> plan = flight_plan([(0, 9), (1, 9), (1, 9), (1, 8)], PAPER)
    >>> plan.cell.tolist(), plan.arrival_s.tolist(), plan.hover_s.tolist()
    ([[0, 9], [1, 9], [1, 8]], [0.0, 140.0, 400.0], [120.0, 240.0, 120.0])
    """
    cells = checked_cells(cells, scenario)
    if len(cells) == 0:
        raise ValueError("a flight plan needs at least one observation cell")
    arrival, hover = observation_schedule(cells, scenario)
    _, way, first = cell_runs(cells[:, 0], cells[:, 1])
    x, y = centre_of(cells[first, 0], cells[first, 1], cell_size_m=scenario.grid.cell_size_m)
    lon = lat = None
    if scenario.site.has_origin:
        lon, lat = local_to_lonlat(x, y, scenario.site, rotation_deg=rotation_deg)
    z = np.full(x.size, scenario.grid.altitude_m)
    return FlightPlan(cell=cells[first], x_m=x, y_m=y, z_m=z,
                      arrival_s=arrival[first], hover_s=np.bincount(way, weights=hover),
                      observations=np.bincount(way).astype(np.int64), lon=lon, lat=lat,
                      rotation_deg=float(rotation_deg))


@dataclass(frozen=True)
class NextStep:
    """What an ongoing flight does next.

    Attributes
    ----------
    observations, budget : int
        Observations so far (an incomplete one included; passes between waypoints and visits'
        tails left out: :meth:`~fluxpilot.survey.logs.Observations.flight_observations`) and
        the flight's total.
    cell : (int, int)
        Cell of the last observation: where the drone is.
    readings_missing : int
        Readings still to take there to complete its observation (0 when complete), at the
        log's rate (:func:`~fluxpilot.survey.logs.readings_per_observation`).
    done : bool
        The budget is used up: after any missing readings the flight is over.
    action : str or None
        The policy's action (``"+x"``, ``"-x"``, ``"+y"``, ``"-y"``, ``"hover"``, or
        ``"transit"`` to a cell further away).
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
    wait_s: float = 0.0
    """Time the missing readings take (s)."""
    per_observation: int = 0
    """Readings of a full observation at the log's rate."""
    passes: int = 0
    """Observations the flight does not count: passes between waypoints and visits' tails
    (:meth:`~fluxpilot.survey.logs.Observations.flight_observations`)."""
    in_the_inlet: bool = False
    """Under an inlet lag: the observation at ``cell``, where the drone has arrived, has all
    its readings still in the inlet (:func:`next_step`'s ``drone``)."""
    unread: tuple[tuple[int, int], ...] = ()
    """Under an inlet lag longer than a hover and a transit: the cells the drone has hovered
    at since the newest reading's air was sampled, all their readings still in the inlet,
    counted among :attr:`observations` by its position fixes (:func:`next_step`'s
    ``trace``)."""


def flight_observation(obs: Observations, scenario: Scenario,
                       rng: np.random.Generator) -> Observation:
    """What a policy would see after the flight's observations so far.

    The cell of the last observation, its index ``t`` among the flight's observations
    (:meth:`~fluxpilot.survey.logs.Observations.flight_observations`: passes between
    waypoints and visits' tails before the last left out), and the belief the scenario's
    world keeps, every observation assimilated
    (:class:`~fluxpilot.env.dynamics.SamplingDynamics`):

    * a known source: a prior ensemble drawn from ``rng``, the observations assimilated one
      at a time in flight order (the in-flight scheme,
      :func:`~fluxpilot.inference.esmda.esmda_sequential`), with each observation's
      footprint where its readings were (:func:`~fluxpilot.survey.logs.group_readings`);
    * a source at an unknown cell: the exact (location, flux) posterior of the observations
      (:func:`~fluxpilot.inference.location.location_posterior`, an uncertain background
      integrated out as :func:`~fluxpilot.survey.infer.infer_location` does).

    Outside the paper's world the policy also sees the flight's weather and its plume kernel:
    the wind the last observation's plume was computed under (the flight's mean measured
    wind, that observation's own where the scenario's direction drifts, the scenario's
    steady wind when the log measured none), and the stability class. A log cannot tell the
    class; when the scenario allows several, the most probable one under the location
    posterior is taken (the classes are summed out by ``infer``, not here: a policy acts on
    one weather).
    """
    p, a = scenario.prior, scenario.assimilation
    x, y = (np.array([int(v)]) for v in obs.cell[-1])
    per = _per_observation(obs, scenario)
    t = np.array([int(obs.flight_observations(per).sum()) - 1])
    horizon = scenario.flight.observations
    R = obs.sd_ppm**2
    if scenario.source.known:
        u = prior_log_ensemble(p.median, p.geometric_sd, 1, a.members, rng)
        belief = esmda_sequential(u, obs.obs_ppm[None, :], obs.footprint[None, :],
                                  background_ppm=scenario.weather.background_ppm,
                                  obs_var=R[None, :], iterations=a.iterations,
                                  alpha=a.alpha, rng=rng, step_limit=a.step_limit)
        view = Observation(x, y, t, horizon, belief.log_flux, belief.mean, belief.sd,
                           u.mean(axis=1), u.std(axis=1))
        if scenario.paper_world:
            return view
        weather = _flight_weather(obs, scenario, None)
        return replace(view, weather=weather, kernels=scenario_kernels(scenario, weather))
    from fluxpilot.inference.location import location_posterior

    from fluxpilot.survey.infer import candidates_named

    classes, info, score = _class_statistics(obs, scenario)
    cells = np.array(scenario.candidate_cells, dtype=np.int64).reshape(-1, 2)
    with candidates_named(cells, classes):      # the kernel's indices, in the log's words
        distinct, p_class = _by_class(classes, _class_probabilities(info, score, scenario))
    # a class the choice lists twice has its rows twice (the same ones): the first serves
    cls = classes.index(distinct[int(np.argmax(p_class))])
    with candidates_named(cells, (classes[cls],)):
        post = location_posterior(info[cls][None, :], score[cls][None, :],
                                  prior_log_mean=p.log_mean, prior_log_sd=p.log_sd)
    weather = _flight_weather(obs, scenario, classes[cls])
    return Observation(x, y, t, horizon, np.empty((1, 0)), post.marginal_mean_log,
                       post.marginal_sd_log, np.array([p.log_mean]), np.array([p.log_sd]),
                       weather, scenario_kernels(scenario, weather), cells, post)


def stability_probabilities(obs: Observations, scenario: Scenario
                            ) -> tuple[tuple[int, ...], np.ndarray]:
    """How probable each stability class the scenario allows is after a log's observations,
    with the source at an unknown cell: the classes (numbers, 1 = A) and their posterior
    probabilities, shape ``(classes,)``, the location and the flux summed out under the
    scenario's prior (each entry of the choice equally probable a priori, so a class listed
    twice twice as probable; each class is returned once). A known source has no such
    posterior: a ValueError.

    :func:`flight_observation` steers by the most probable class; where it is near a coin
    flip the waypoint hangs on which, and only the class observed on site settles it.
    """
    if scenario.source.known:
        raise ValueError("stability_probabilities: the source is known; the class is the "
                         "flight's (--stability), not inferred")
    classes, info, score = _class_statistics(obs, scenario)
    return _by_class(classes, _class_probabilities(info, score, scenario))


def _by_class(classes: tuple[int, ...], p: np.ndarray) -> tuple[tuple[int, ...], np.ndarray]:
    """The probabilities ``p`` of a choice's entries summed by class: each class once, in
    the order the choice first names it.

    >>> _by_class((2, 2, 4), np.array([0.25, 0.25, 0.5]))
    ((2, 4), array([0.5, 0.5]))
    """
    distinct = tuple(dict.fromkeys(classes))
    summed = np.array([p[[i for i, c in enumerate(classes) if c == d]].sum() for d in distinct])
    return distinct, summed


def _class_statistics(obs: Observations, scenario: Scenario
                      ) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
    """The scenario's stability classes and the exact posterior's sufficient statistics of
    the observations at every (class, candidate cell): ``info``, ``score`` shaped
    ``(classes, candidates)``."""
    from fluxpilot.inference.exact import sufficient_statistics
    from fluxpilot.survey.logs import stability_classes

    info, score = sufficient_statistics(obs.obs_ppm, obs.footprints,
                                        background_ppm=scenario.weather.background_ppm,
                                        obs_var=obs.sd_ppm**2,
                                        background_sd_ppm=scenario.weather.background_sd_ppm)
    classes = stability_classes(scenario)
    C = len(scenario.candidate_cells)
    return classes, np.reshape(info, (len(classes), C)), np.reshape(score, (len(classes), C))


def _class_probabilities(info: np.ndarray, score: np.ndarray, scenario: Scenario) -> np.ndarray:
    """P(class | observations), shape ``(classes,)``: the joint (class, cell) posterior's
    marginal (one class: ``[1.0]``)."""
    from fluxpilot.inference.location import location_posterior

    if info.shape[0] == 1:
        return np.ones(1)
    p = scenario.prior
    joint = location_posterior(info.reshape(1, -1), score.reshape(1, -1),
                               prior_log_mean=p.log_mean, prior_log_sd=p.log_sd)
    return joint.p[0].reshape(info.shape).sum(axis=1)


def _flight_weather(obs: Observations, scenario: Scenario, stability: int | None
                    ) -> WeatherDraw:
    """The weather a policy sees at the end of the flight so far, one flight: the wind the
    last observation's plume was computed under (the flight's mean measured wind where the
    scenario holds it steady within a flight, that observation's own where it drifts; the
    scenario's when the log measured none) and ``stability`` (the scenario's one class when
    None)."""
    from fluxpilot.config.distributions import Distribution

    w = scenario.weather
    wind = obs.plume_wind()
    if wind is not None:
        speed, direction = float(wind[0][-1]), float(wind[1][-1])
    else:   # group_readings has refused a log without wind in a world whose wind varies
        speed, direction = float(w.wind_speed_m_s), float(w.wind_direction_deg)
    if stability is None:
        if isinstance(w.stability, Distribution):
            raise FluxpilotError(no_stability_class(w))
        stability = int(w.stability)
    return WeatherDraw(np.array([speed]), np.array([direction]),
                       np.array([int(stability)], dtype=np.int64))


def _per_observation(obs: Observations, scenario: Scenario) -> int:
    """Readings of a full observation in the log: those
    :func:`~fluxpilot.survey.logs.group_readings` recorded, else (observations built
    otherwise) the scenario sensor's."""
    return obs.per_observation or scenario.sensor.samples_per_observation


def _leaving(policy: Policy, obs: Observations, scenario: Scenario, per: int,
             rng: np.random.Generator) -> tuple[bool, int | None]:
    """Whether the log's last observation is the drone leaving rather than an observation
    begun, and the action it is leaving on (None where there is none to give).

    Leaving, for a few readings (under half a full observation's): once the budget is used
    up, anywhere (the way home); in the cell of the last full observation, where the policy,
    asked at the flight's state after that one, moves on (it would hover for the next); on
    the way of the transit the policy chose there, short of its target (readings logged in
    transit, every short stretch since that observation between its cell and the target).
    The policy is asked on a copy of ``rng``, so that an observation begun is stepped from
    the generator as it would be without the question. A policy that draws its actions
    (``deterministic`` False) cannot be asked what it did: its readings count as an
    observation begun.
    """
    n = len(obs)
    is_full = obs.full(per)
    if n < 2 or is_full[-1]:
        return False, None
    # the full observations before the last stretch: a short one among them is a pass or a
    # tail (counting the one before the last as being taken had read a transit reading after
    # 15 of 16 as the way home, and skipped the last waypoint)
    if int(is_full.sum()) >= scenario.flight.observations:
        return True, None      # the budget was used up: the drone can only be going home
    full = np.flatnonzero(is_full)
    if full.size == 0 or not getattr(policy, "deterministic", False):
        return False, None
    j = int(full[-1])              # the last full observation: all after it are short
    here = obs.cell[j]
    probe = copy.deepcopy(rng)
    view = flight_observation(obs.head(j + 1), scenario, probe)
    mask = available_actions(view.x, view.y, scenario.grid.nx, scenario.grid.ny)
    a = int(policy.act(view, mask, probe)[0])
    if np.all(obs.cell[j + 1:] == here):       # still in the cell of that observation
        return (a != HOVER), (a if a != HOVER else None)
    if not is_transit(a):
        return False, None
    target = np.array(transit_target(a, scenario.grid.ny), dtype=np.int64)
    lo, hi = np.minimum(here, target), np.maximum(here, target)
    since = obs.cell[j + 1:]
    on_the_way = np.all((since >= lo) & (since <= hi))
    if on_the_way and np.any(obs.cell[-1] != target):
        return True, a             # in transit: the answer is to fly on to the target
    return False, None


def next_step(policy: Policy, obs: Observations, scenario: Scenario, *,
              rng: np.random.Generator, rotation_deg: float = 0.0,
              drone: tuple[tuple[int, int], float] | None = None,
              trace: tuple[tuple[tuple[int, int], float, float, float], ...] | None = None
              ) -> NextStep:
    """Next waypoint of an ongoing flight: the policy's action at the flight's state.

    The policy sees what it would have seen in flight: the cell of the last observation, its
    index ``t = observations - 1``, and the belief after the observations so far
    (:func:`flight_observation`). The last observation, with fewer than a full one's
    readings, is still being taken; before it, one of under half a full one's is a pass
    between waypoints (readings logged in transit) or the tail of a visit, which the belief
    assimilates and the flight's count leaves out. A few readings at the end in the cell of
    a full observation are the next one begun if the policy hovers there, the drone leaving
    if it moves on (then the answer is that move); a few on the way of the transit the
    policy chose after its last full observation, short of the target, are the drone in
    transit (the answer: fly on to the target); after the budget, the way home
    (:func:`_leaving`).

    Parameters
    ----------
    policy : Policy
        Any policy (:mod:`fluxpilot.agents`), e.g. a trained run's.
    obs : Observations
        The flight so far (:func:`fluxpilot.survey.logs.group_readings`).
    rng : numpy.random.Generator
        For the belief's ensemble and for policies that act at random.
    rotation_deg : float
        Bearing of the grid's +y axis (degrees clockwise from north), for ``lon``/``lat``.
    drone : ((int, int), float), optional
        Under an inlet lag (``obs`` grouped with ``sensor.inlet_lag_s``): the cell of the
        log's last position fix and the seconds since the drone arrived there. Where it is
        the cell the answer would send the drone to, the drone has arrived and its readings
        there are still in the inlet: the answer is that cell's observation, all of its
        readings missing, its last one logged ``inlet_lag_s`` after the hover's last reading
        (the readings of the last visit before it, under half an observation's, a pass). On
        the way there, or elsewhere, the target from the readings stands, flown from the
        drone's cell.
    trace : tuple of ((int, int), float, float, float), optional
        With ``drone``: the drone's visits by its own position fixes, ``(cell, first s, last
        s, held s)`` in time order, the last the one it is on
        (:func:`~fluxpilot.survey.logs.drone_visits`). A lag longer than a hover and a
        transit leaves the readings more than a waypoint behind the drone: the visits it
        held at their hover point for half an observation's time after the newest reading's
        air was sampled count as observations, their readings in the inlet
        (:attr:`NextStep.unread`), and the visit that air is from, held for longer than the
        readings' full observations there and left, as one taken; the answer is then the
        observation where the drone is (also back in the readings' last cell, after such
        visits) and the waypoint after it.

    Examples
    --------
    >>> from fluxpilot.agents.qlearning import QTablePolicy, new_q_table
    >>> from fluxpilot.config.scenario import PAPER
    >>> from fluxpilot.model.footprint import build_footprint
    >>> from fluxpilot.survey.logs import group_readings
    >>> from fluxpilot.survey.simulate import simulate_log
    >>> k = build_footprint(PAPER)
    >>> policy = QTablePolicy(new_q_table(10, 10, 16))   # all zero: ties go to +x
    >>> obs = group_readings(simulate_log([(0, 9)], PAPER, k, flux=100.0, rng=0), PAPER)
    >>> st = next_step(policy, obs, PAPER, rng=np.random.default_rng(0))
    >>> st.observations, st.action, st.next_cell, st.transit_s, st.hover_s
    (1, '+x', (1, 9), 20.0, 120.0)
    """
    s = scenario
    g = s.grid
    n = len(obs)
    if n < 1:
        raise FluxpilotError("no observations yet: the flight starts at its first waypoint")
    off = off_grid(np.asarray(obs.cell).reshape(-1, 2), g.nx, g.ny)
    if off.any():       # grouped under another scenario's grid: a policy would index past it
        i = int(np.argmax(off))
        cx, cy = (int(v) for v in obs.cell[i])
        raise FluxpilotError(f"observation {i + 1} is at cell ({cx}, {cy}), outside the "
                             f"scenario's {g.nx} x {g.ny} grid: group the log under the "
                             "scenario next plans in")
    budget = s.flight.observations
    x, y = (int(v) for v in obs.cell[-1])
    per = _per_observation(obs, s)
    counted = obs.flight_observations(per)
    leaving, action = _leaving(policy, obs, s, per, rng)
    if leaving:
        counted[-1] = False
    passes = int(n - counted.sum())
    n = int(counted.sum())
    # a tail after the last full observation is not one being taken: nothing is missing;
    # nor is a rate read from time stamps good to a reading or two of a long observation
    # the hover's readings: those logged on the way in are not the hover's
    missing = max(0, per - int(obs.hover_readings[-1])) if counted[-1] else 0
    if missing <= 0.02 * per or n > budget:
        # nor is an observation past the budget one to finish: the log holds more than the
        # flight (a longer flight, or another scenario's log), which next says
        missing = 0
    wait = missing * s.sensor.sampling_time_s / per
    if n >= budget:
        return NextStep(n, budget, (x, y), missing, True, wait_s=wait, per_observation=per,
                        passes=passes)
    # a fixed path (PathPolicy) acts toward its next cell from wherever the log puts the drone
    mask = available_actions(np.array([x]), np.array([y]), g.nx, g.ny)
    if action is not None:       # the drone is leaving on the move the policy chose
        a = action
    else:
        view = flight_observation(obs, s, rng)
        a = int(policy.act(view, mask, rng)[0])
    st = _waypoint(policy, a, mask, (x, y), s, rotation_deg,
                   n=n, missing=missing, wait=wait, per=per, passes=passes)
    at = None if drone is None else tuple(int(v) for v in drone[0])
    back = at == (x, y) and trace is not None and _back(trace, (x, y), s)
    if at is not None and (at != (x, y) or back):
        left, unread = (False, ()) if trace is None else _unread_visits(trace, obs, per, s)
        if at == st.next_cell or unread or back:
            # the drone is already where the policy sends it, or further (a lag longer than
            # a hover and a transit: it had been sent back to a waypoint it had flown):
            # arrived, its readings there still in the inlet
            return _moved_on(policy, obs, s, per, rng, drone, rotation_deg, left=left,
                             unread=unread)
        # on the way there, or elsewhere: the same target, flown from where the drone is
        # (the move and its time had been the readings' cell's)
        ax, ay = at
        tx, ty = st.next_cell
        step = (tx - ax, ty - ay)
        name = next((ACTIONS[k] for k in range(len(ACTIONS))
                     if (int(DX[k]), int(DY[k])) == step), "transit")
        return replace(st, action=name, transit_s=float(
            math.hypot(tx - ax, ty - ay) * g.cell_size_m / s.flight.speed_m_s))
    return st


def _waypoint(policy: Policy, a: int, mask: np.ndarray, at: tuple[int, int], s: Scenario,
              rotation_deg: float, *, n: int, missing: int, wait: float, per: int,
              passes: int) -> NextStep:
    """The :class:`NextStep` of the policy's action ``a`` from cell ``at``."""
    g = s.grid
    x, y = at
    if is_transit(a):
        tx, ty = transit_target(a, g.ny)
        nx_, ny_, name = int(tx), int(ty), "transit"
    else:
        if not mask[0, a]:
            raise FluxpilotError(f"the policy {getattr(policy, 'name', 'given')!r} moves "
                                 f"{ACTIONS[a]} from cell ({x}, {y}), off the "
                                 f"{g.nx} x {g.ny} grid")
        nx_, ny_ = x + int(DX[a]), y + int(DY[a])
        name = ACTIONS[a]
    cx, cy = centre_of(nx_, ny_, cell_size_m=g.cell_size_m)
    lon = lat = None
    if s.site.has_origin:
        lo, la = local_to_lonlat(cx, cy, s.site, rotation_deg=rotation_deg)
        lon, lat = float(lo), float(la)
    transit = math.hypot(nx_ - x, ny_ - y) * g.cell_size_m / s.flight.speed_m_s
    return NextStep(n, s.flight.observations, (x, y), missing, False, name, (nx_, ny_),
                    float(cx), float(cy), g.altitude_m, lon, lat, float(transit),
                    s.sensor.sampling_time_s, wait, per, passes)


def _air_visit(trace, s: Scenario) -> tuple[float, tuple | None]:
    """When the newest reading's air was sampled (s; the last fix's time less the inlet
    lag), and the drone's visit then (:func:`next_step`'s ``trace``; None before the
    first), the one it is on left out."""
    air = trace[-1][2] - s.sensor.inlet_lag_s
    before = [v for v in trace[:-1] if v[1] <= air]
    return air, (before[-1] if before else None)


def _back(trace, last: tuple[int, int], s: Scenario) -> bool:
    """Whether the drone, in the readings' ``last`` cell, is back there: its visit began
    after the newest reading's air was sampled, which an earlier visit of that cell holds
    (it flew elsewhere meanwhile, and had been sent on to a waypoint flown). A reading the
    lag places in a cell it was crossing is no visit: its air is the visit before's."""
    air, then = _air_visit(trace, s)
    return trace[-1][1] > air and then is not None and tuple(then[0]) == tuple(last)


def _unread_visits(trace, obs: Observations, per: int, s: Scenario
                   ) -> tuple[bool, tuple[tuple[int, int], ...]]:
    """Under an inlet lag, from the drone's visits by its fixes (:func:`next_step`'s
    ``trace``): whether the readings' last observation, short of a full one, is one the
    drone took whole and left (the visit the newest reading's air is from held its hover
    point for half an observation's time beyond the readings' full observations of it:
    not a visit's tail), and the cells whose hover point it held for half an
    observation's time after that air (a transit crosses a cell's in seconds)."""
    T = s.sensor.sampling_time_s
    air, then = _air_visit(trace, s)
    last = tuple(int(v) for v in obs.cell[-1])
    full = obs.full(per)
    left = False
    if then is not None and tuple(then[0]) == last and not full[-1]:
        j, taken = len(obs) - 2, 0          # the readings' full observations of that visit
        while j >= 0 and tuple(int(v) for v in obs.cell[j]) == last:
            taken, j = taken + int(full[j]), j - 1
        left = then[3] - taken * T >= 0.5 * T
    g = s.grid
    unread = tuple((int(c[0]), int(c[1])) for c, t0, t1, held in trace[:-1]
                   if t0 > air and held >= 0.5 * T and 0 <= c[0] < g.nx and 0 <= c[1] < g.ny)
    return left, unread


def _moved_on(policy: Policy, obs: Observations, s: Scenario, per: int,
              rng: np.random.Generator, drone: tuple[tuple[int, int], float],
              rotation_deg: float, *, left: bool = False,
              unread: tuple[tuple[int, int], ...] = ()) -> NextStep:
    """:func:`next_step` where the drone's last fix is in another cell than the last
    observation's (the readings there still in the inlet): that cell's observation, begun,
    and the waypoint after it from the belief so far (provisional, as for an observation
    begun: its readings will change it). ``left``: the drone hovered at the last
    observation's cell, whose readings are partly logged (a pass by its readings alone);
    ``unread``: the cells it hovered at since, none of their readings logged."""
    (ax, ay), since = (int(drone[0][0]), int(drone[0][1])), float(drone[1])
    g = s.grid
    if off_grid(np.array([[ax, ay]]), g.nx, g.ny).any():
        raise FluxpilotError(f"the drone's last fix is at cell ({ax}, {ay}), outside the "
                             f"scenario's {g.nx} x {g.ny} grid")
    counted = obs.full(per)     # the last visit is no longer being taken
    counted[-1] |= left
    passes = int(len(obs) - counted.sum())
    n, budget = int(counted.sum()) + len(unread), s.flight.observations
    wait = inlet_wait(s, per, since)
    if n >= budget:
        return NextStep(n, budget, (ax, ay), 0, True, wait_s=0.0, per_observation=per,
                        passes=passes, unread=unread)
    if n + 1 == budget:
        # the drone's observation is the flight's last: finish it, then return (it had been
        # sent on to observation 17 of 16)
        return NextStep(n + 1, budget, (ax, ay), per, True, wait_s=wait, per_observation=per,
                        passes=passes, in_the_inlet=True, unread=unread)
    view = replace(flight_observation(obs, s, rng), x=np.array([ax]), y=np.array([ay]),
                   t=np.array([n]))
    mask = available_actions(np.array([ax]), np.array([ay]), g.nx, g.ny)
    a = int(policy.act(view, mask, rng)[0])
    return replace(_waypoint(policy, a, mask, (ax, ay), s, rotation_deg, n=n + 1, missing=per,
                             wait=wait, per=per, passes=passes), in_the_inlet=True,
                   unread=unread)


def inlet_wait(s: Scenario, per: int, since: float) -> float:
    """Seconds until the observation at a cell the drone reached ``since`` seconds ago has
    all ``per`` readings logged under the inlet lag ``sensor.inlet_lag_s``: its last
    reading, sampled one interval before the hover's end, is logged the lag later."""
    return max(0.0, s.sensor.inlet_lag_s + (per - 1) * s.sensor.sampling_time_s / per - since)


def _cells_text(text: str, name: str) -> list[tuple[int, int]]:
    cells = []
    parts = [p for p in text.replace("\n", ";").split(";") if p.strip()]
    for n, part in enumerate(parts, start=1):
        bits = part.split(",")
        try:
            if len(bits) != 2:
                raise ValueError
            cells.append((int(bits[0]), int(bits[1])))
        except ValueError:
            raise InputFileError(f"{name}: cell {n} of the path, {part.strip()[:40]!r}, is not "
                                 "'x,y' (two integers); write cells as x,y;x,y;...") from None
    if not cells:
        raise InputFileError(f"{name}: the path has no cells; write cells as x,y;x,y;...")
    return cells


def _whole(v) -> int:
    """A JSON number that is a whole number, as int; anything else a ValueError (1.7 is not
    truncated to 1, nor True taken for 1)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{v!r} is not a whole number")
    if isinstance(v, float) and not (math.isfinite(v) and v.is_integer()):
        raise ValueError(f"{v!r} is not a whole number")
    return int(v)


def _plan_csv(text: str, name: str) -> list[tuple[int, int]]:
    # the header is the first line that is not blank, and a row's line its file's: the
    # reader skips blank rows, which a count of rows read had taken for lines
    body = text.lstrip("\r\n")
    skipped = text[:len(text) - len(body)].count("\n")
    reader = csv.DictReader(io.StringIO(body))
    missing = [c for c in ("cell_x", "cell_y") if c not in (reader.fieldnames or [])]
    if missing:
        raise InputFileError(f"{name}, line {skipped + 1}: no column {', '.join(missing)}; a "
                             "plan written by `fluxpilot plan` has cell_x, cell_y and "
                             "observations")
    cells = []
    for row in reader:
        n = skipped + reader.line_num
        try:
            c = (int(row["cell_x"]), int(row["cell_y"]))
            k = int(row.get("observations") or 1)
        except (TypeError, ValueError):
            raise InputFileError(f"{name}, line {n}: cell_x, cell_y and observations must be "
                                 "integers (a plan written by `fluxpilot plan`)") from None
        if not 1 <= k <= 100_000:
            raise InputFileError(f"{name}, line {n}: observations = {k} is not allowed: must "
                                 "be 1 to 100000")
        cells += [c] * k
    if not cells:
        raise InputFileError(f"{name}: the plan has no waypoints")
    return cells


def _plan_geojson(data, name: str) -> list[tuple[int, int]]:
    try:
        points = [f["properties"] for f in data["features"]
                  if f["geometry"]["type"] == "Point"]
        points.sort(key=lambda p: _whole(p["index"]))
        cells = []
        for p in points:
            k = _whole(p.get("observations", 1))
            if not 1 <= k <= 100_000:
                raise ValueError(f"observations = {k}")
            if len(p["cell"]) != 2:
                raise ValueError(f"cell {p['cell']!r} is not [x, y]")
            cells += [(_whole(p["cell"][0]), _whole(p["cell"][1]))] * k
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputFileError(f"{name}: not a flight plan GeoJSON as `fluxpilot plan --format "
                             f"geojson` writes it (Point features with index, cell and "
                             f"observations; {str(exc)[:80]})") from None
    if not cells:
        raise InputFileError(f"{name}: the plan has no waypoints")
    return cells


_READ_BACK = ("give the same plan as CSV or GeoJSON (fluxpilot plan --format csv or "
              "--format geojson), or its cells x,y;x,y;...")


def read_path(spec: str | os.PathLike) -> list[tuple[int, int]]:
    """Observation cells of a path given as a file or as text.

    ``spec`` (text or a ``Path``) is a file written by ``fluxpilot plan`` (CSV with
    ``cell_x``, ``cell_y`` and
    ``observations``, or GeoJSON), a text file of cells, or the cells themselves as
    ``x,y;x,y;...``. A waypoint of ``k`` observations gives ``k`` cells.

    Raises
    ------
    InputFileError
        Unreadable file, or text that is no path; the message names the file and the line.

    Examples
    --------
    >>> read_path("0,9;1,9;1,9")
    [(0, 9), (1, 9), (1, 9)]
    """
    spec = os.fspath(spec)
    if not spec.strip():      # Path("") is the current folder: say what is missing instead
        raise InputFileError("path: is empty: give a path file (a plan's CSV or GeoJSON, a "
                             "text file of cells) or cells x,y;x,y;...")
    p = Path(spec)
    try:
        # any file but a folder: a pipe, a FIFO or /dev/stdin is read as a file too
        is_dir = p.is_dir()
        is_file = p.exists() and not is_dir
    except OSError as exc:
        if exc.errno != errno.ENAMETOOLONG:   # a folder on the way without permission, say
            raise os_error(spec, exc, "cannot be read") from None
        is_file = is_dir = False        # a name too long for a file: a long inline path
    if is_dir:
        raise InputFileError(f"{spec}: is a directory, not a path file (a plan's CSV or "
                             "GeoJSON, a text file of cells) or cells x,y;x,y;...")
    if not is_file:
        if any(ch in spec for ch in "/\\") or spec.endswith(
                (".csv", ".json", ".geojson", ".txt", ".plan", ".kml")):
            raise InputFileError(f"{spec}: path file not found")
        return _cells_text(spec, "path")
    try:
        with open(p, "rb") as fh:
            raw = read_at_most(fh, MAX_TOML_BYTES)
        if raw is None:
            raise InputFileError(f"{spec}: is larger than {MAX_TOML_BYTES // 2**20} MiB: not a "
                                 "path file (a plan's CSV or GeoJSON, a text file of cells)")
        text = raw.decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{spec}: cannot be read as UTF-8 text ({exc})") from None
    head = text.lstrip()[:1]
    if head == "{":
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise InputFileError(f"{spec}: invalid JSON ({str(exc)[:80]})") from None
        if isinstance(data, dict) and data.get("fileType") == "Plan":
            raise InputFileError(f"{spec}: is a QGroundControl mission, which is not read "
                                 f"back: {_READ_BACK}")
        return _plan_geojson(data, spec)
    if head == "<":
        raise InputFileError(f"{spec}: is XML (a KML mission?), which is not read back: "
                             f"{_READ_BACK}")
    first = text.lstrip().splitlines()[0] if text.strip() else ""
    if "cell_x" in first:
        return _plan_csv(text, spec)
    return _cells_text(text, spec)
