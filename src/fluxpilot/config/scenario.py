"""Scenario: everything an experiment depends on, with the paper's values as defaults.

A scenario is a tree of frozen dataclasses, one per TOML table. The built-in ``paper``
scenario (:data:`PAPER`) is the experiment of van Hove, Aalstad & Pirk (2023) with the numbers
of the authors' implementation (README, Conventions and choices). A TOML file
(:mod:`fluxpilot.config.toml`) overrides any subset of its keys::

    [weather]
    wind_speed_m_s = 6.0
    stability = "D"          # 1-6 or A-F

Every value is validated when the scenario is built, against the physical range declared
beside its field (:func:`~fluxpilot.config.validation.number`); a bad one raises
:class:`~fluxpilot.errors.ScenarioError` naming the key, the value and what is allowed.
"""

from __future__ import annotations

import math
import numbers
import os
import re
import warnings
from dataclasses import dataclass, field, fields, replace
from typing import Mapping

import numpy as np

from fluxpilot.config.stability import parse_stability
from fluxpilot.config.validation import Range, Section, fail, field_range, number
from fluxpilot.errors import FluxpilotWarning, ScenarioError

__all__ = [
    "AIR_PRESSURE_PA",
    "AIR_TEMPERATURE_K",
    "BUILTIN",
    "PAPER",
    "SURVEY",
    "GAS_NAMES",
    "MOLAR_MASSES_G_MOL",
    "SECTIONS",
    "Assimilation",
    "Evaluation",
    "Flight",
    "Gas",
    "Grid",
    "Prior",
    "Scenario",
    "Sensor",
    "Site",
    "Source",
    "Training",
    "Weather",
    "central_direction",
    "PAPER_STARTS",
    "direction_concentration",
    "moved_starts",
    "resolve_start",
    "site_starts",
    "Starts",
    "start_reference",
    "tenth_decimals",
    "CALM_SHARE",
    "MAX_SOURCES",
    "LIGHT_WIND_M_S",
    "calm_share",
    "check_scenario",
    "WIND_STARTS",
    "wind_start_caveat",
    "wind_starts",
]


MAX_DOMAIN_M = 1_000_000.0
"""Longest side of a grid's domain (m): its diagonal, 1,414 km, stays short of where the ISC3
sigma_y of class A stops growing (5,100 km; class B 9,200 km, the others 37,000 km)."""


@dataclass(frozen=True)
class Grid(Section):
    """Horizontal grid of square cells; cell (i, j) is centred at ((i+.5) cell, (j+.5) cell)."""

    _table = "grid"
    nx: int = number(10, lo=1, hi=1000, integer=True)
    """Number of cells along x (east)."""
    ny: int = number(10, lo=1, hi=1000, integer=True)
    """Number of cells along y (north)."""
    cell_size_m: float = number(100.0, lo=1.0, hi=10_000.0, unit="m")
    """Cell edge length (m); the source flux is spread over one such cell."""
    altitude_m: float = number(10.0, lo=0.0, hi=1000.0, unit="m")
    """Flight altitude of the observations above ground (m)."""

    def _check(self):
        if self.nx * self.ny < 2:
            fail("grid.nx", self.nx, "the grid needs at least 2 cells (nx * ny >= 2)")
        side = max(self.nx, self.ny) * self.cell_size_m
        if side > MAX_DOMAIN_M:
            # the ISC3 curves stop widening the plume thousands of km out (class A's
            # sigma_y shrinks from 5,100 km): a domain's diagonal stays short of that
            fail("grid.cell_size_m", self.cell_size_m,
                 f"the domain must be at most {MAX_DOMAIN_M / 1e3:,.0f} km a side (it is "
                 f"{max(self.nx, self.ny)} cells x {self.cell_size_m:g} m = {side / 1e3:,.0f} "
                 "km): the dispersion curves do not describe a plume that far out")

    @property
    def extent_m(self) -> tuple[float, float]:
        """Size of the domain (m) along x and y."""
        return self.nx * self.cell_size_m, self.ny * self.cell_size_m


LOCATIONS = ("known", "unknown")
MAX_SOURCES = 16
"""The most sources a scenario holds: ``source.count``, or known ``cells``."""
AIR_TEMPERATURE_K = (150.0, 350.0)
"""The air temperatures (K) a scenario and the plume accept: a temperature in degrees C lies
below."""
AIR_PRESSURE_PA = (10_000.0, 120_000.0)
"""The air pressures (Pa) a scenario and the plume accept: a pressure in hPa lies below."""


@dataclass(frozen=True)
class Source(Section):
    """The emission source(s); each emits the flux of the cell that contains it.

    ``location = "known"`` (the paper): one source at ``(x_m, y_m, z_m)``, or several at the
    centres of ``cells``. ``location = "unknown"``: ``count`` sources at the centres of cells
    drawn uniformly from the candidates (the whole grid, or ``candidates`` as a list of cells
    ``[[i, j], ...]``, or ``candidate_mask`` indexed ``[i][j]`` like ``fluxpilot field
    --json``), each with an independent lognormal flux prior (``[prior]``).
    """

    _table = "source"
    location: str = "known"
    """``"known"`` or ``"unknown"``."""
    x_m: float = number(150.0, unit="m")
    """East of the grid's (0, 0) corner (m), a known single source."""
    y_m: float = number(850.0, unit="m")
    """North of the grid's (0, 0) corner (m), a known single source."""
    z_m: float = number(0.0, lo=0.0, hi=1000.0, unit="m")
    """Release height above ground (m)."""
    count: int = number(1, lo=1, hi=MAX_SOURCES, integer=True)
    """Number of sources K (unknown location); known sources count their ``cells``."""
    cells: tuple | None = None
    """Known sources at these cell centres ``[[i, j], ...]`` (instead of x_m, y_m)."""
    candidates: tuple | str | None = None
    """Unknown location: the candidate cells ``[[i, j], ...]`` or ``"grid"`` (default)."""
    candidate_mask: tuple | None = None
    """Unknown location: candidates as a 0/1 mask indexed ``[i][j]`` (instead of a list)."""

    def count_written(self) -> str:
        """How the file gave the number of sources, for messages: ``source.count = K``, or
        the known ``source.cells`` that count them."""
        if self.known and self.cells is not None:
            return (f"source.cells = {[list(c) for c in self.cells]} ({self.count} known "
                    f"source{'s' if self.count != 1 else ''})")
        return f"source.count = {self.count}"

    def _check(self):
        if self.location not in LOCATIONS:
            fail("source.location", self.location, "must be \"known\" or \"unknown\"")
        object.__setattr__(self, "cells", _cell_list("source.cells", self.cells))
        if self.location == "known":
            for key in ("candidates", "candidate_mask"):
                if getattr(self, key) is not None:
                    fail(f"source.{key}", getattr(self, key), "candidates belong to "
                         'location = "unknown"; a known source is x_m, y_m or cells')
            if self.cells is not None:
                if len(self.cells) > MAX_SOURCES:
                    # 17 cells had loaded, and their scenario --json (count = 17) had not
                    fail("source.cells", [list(c) for c in self.cells], f"lists "
                         f"{len(self.cells)} known sources: at most {MAX_SOURCES}, as "
                         "source.count")
                # (a count written beside the cells that contradicts them is refused where
                # the file is read: here it may be a copy's, left from other cells)
                object.__setattr__(self, "count", len(self.cells))
            elif self.count != 1:
                fail("source.count", self.count, "known sources are given by position: one "
                     "at x_m, y_m, or several as cells = [[i, j], ...]")
            return
        if self.cells is not None:
            fail("source.cells", list(map(list, self.cells)), 'known cells belong to location '
                 '= "known"; for an unknown location give candidates')
        for key in ("x_m", "y_m"):     # no meaning here: refused, so nothing is dropped unseen
            if getattr(self, key) != next(f.default for f in fields(self) if f.name == key):
                fail(f"source.{key}", getattr(self, key), 'a position belongs to location = '
                     '"known"; an unknown location\'s sources sit at candidate cells: leave '
                     'x_m and y_m out')
        if self.candidates is not None and self.candidate_mask is not None:
            fail("source.candidate_mask", self.candidate_mask,
                 "give candidates or candidate_mask, not both")
        if isinstance(self.candidates, str):
            if self.candidates != "grid":
                fail("source.candidates", self.candidates,
                     'must be "grid" or a list of cells [[i, j], ...]')
        elif self.candidates is not None:
            object.__setattr__(self, "candidates",
                               _cell_list("source.candidates", self.candidates))
        if self.candidate_mask is not None:
            m = self.candidate_mask
            if (not isinstance(m, (list, tuple)) or not m
                    or any(not isinstance(r, (list, tuple)) or len(r) != len(m[0]) for r in m)
                    or any(v not in (0, 1) or isinstance(v, float) for r in m for v in r)):
                fail("source.candidate_mask", m, "must be a rectangular list of lists of "
                     "0 and 1, indexed [i][j]")
            object.__setattr__(self, "candidate_mask", tuple(tuple(int(v) for v in r) for r in m))

    @property
    def known(self) -> bool:
        return self.location == "known"


_SOURCE_DEFAULTS = {f.name: f.default for f in fields(Source) if f.name in ("x_m", "y_m")}


def source_position(source: Source, grid: Grid) -> tuple[float, float]:
    """``(x_m, y_m)`` a known source's ``cells`` imply (m): one cell's centre, the defaults
    for several; the source's own position without cells."""
    if source.cells is None:
        return source.x_m, source.y_m
    if len(source.cells) == 1:
        c = grid.cell_size_m
        return (source.cells[0][0] + 0.5) * c, (source.cells[0][1] + 0.5) * c
    return _SOURCE_DEFAULTS["x_m"], _SOURCE_DEFAULTS["y_m"]


def _cell_list(key: str, cells):
    if cells is None:
        return None
    if (not isinstance(cells, (list, tuple)) or not cells
            or any(not isinstance(c, (list, tuple)) or len(c) != 2
                   or any(isinstance(v, bool) or not isinstance(v, numbers.Integral)
                          for v in c)
                   for c in cells)):
        fail(key, cells, "must be a non-empty list of cells [[i, j], ...] of integers")
    out = tuple((int(c[0]), int(c[1])) for c in cells)
    if len(set(out)) != len(out):
        fail(key, [list(c) for c in cells], "lists a cell twice")
    return out


@dataclass(frozen=True)
class Weather(Section):
    """The meteorology: known and steady within a flight (measured on site).

    The wind speed, its direction and the stability class each take a fixed value (the
    paper's) or a distribution drawn afresh for every flight
    (:mod:`fluxpilot.config.distributions`); ``direction_drift_deg`` lets the direction
    random-walk between the observations of a flight.
    """

    _table = "weather"
    wind_speed_m_s: float = number(4.0, lo=0.1, hi=50.0, unit="m/s", varies=True)
    """Wind speed (m/s); the Gaussian plume needs a wind."""
    wind_direction_deg: float = number(320.0, lo=0.0, hi=360.0, hi_open=True,
                                       unit="degrees clockwise from north", varies=True,
                                       circular=True,
                                       note="a north wind, which weather reports write as "
                                       "360, is 0")
    """Direction the wind blows from, degrees clockwise from north (+y), in [0, 360)."""
    stability: int = 2
    """Pasquill-Gifford stability class 1-6 (A very unstable ... F very stable), or a list."""
    background_ppm: float = number(400.0, lo=0.0, hi=100_000.0, unit="ppm")
    """Background concentration (ppm); with ``background_sd_ppm`` the mean of its prior."""
    background_sd_ppm: float = number(0.0, lo=0.0, hi=10_000.0, unit="ppm")
    """Prior sd of the background in field inference (``infer``): 0 takes it as known (the
    paper); above 0 it is a parameter inferred with the flux, integrated out exactly."""
    temperature_k: float = number(298.15, lo=AIR_TEMPERATURE_K[0], hi=AIR_TEMPERATURE_K[1],
                                  unit="K")
    """Air temperature (K)."""
    pressure_pa: float = number(101325.0, lo=AIR_PRESSURE_PA[0], hi=AIR_PRESSURE_PA[1],
                                unit="Pa")
    """Air pressure (Pa)."""
    direction_drift_deg: float = number(0.0, lo=0.0, hi=90.0, unit="degrees per observation")
    """Standard deviation of the change of the wind direction between consecutive
    observations (a random walk; 0: steady within a flight)."""

    def _check(self):
        from fluxpilot.config.distributions import Distribution, parse_distribution

        s = self.stability
        if isinstance(s, Distribution):   # built in Python: checked as the TOML form is
            s = s.to_toml()
        given = s
        if isinstance(s, (list, tuple, Mapping)) and not isinstance(s, str):
            s = parse_distribution("weather.stability", s, Range(1, 6, integer=True),
                                   parse_value=lambda v, k: parse_stability(v, k))
            if s.kind != "choice":
                fail("weather.stability", given, "a stability varies as a list of "
                     'classes, e.g. ["B", "C", "D"] or { choice = [2, 3] }')
        else:
            s = parse_stability(s)
        object.__setattr__(self, "stability", s)
        calm = calm_share(self.wind_speed_m_s)
        if calm >= CALM_SHARE:
            # evaluate had scored a 0.1 m/s wind 40 times better than the paper's without a
            # word; only infer said the plume does not hold there
            v = self.wind_speed_m_s
            given = (f"= {v:g} m/s is" if not hasattr(v, "kind") else
                     f"= {{{v.kind} = {list(v.params)}}} draws "
                     + (f"{calm:.0%} of the flights' winds" if calm < 1.0 else
                        "every flight's wind"))
            # stacklevel 4: _check, __post_init__, the dataclass's __init__, its caller
            warnings.warn(
                f"weather.wind_speed_m_s {given} below {LIGHT_WIND_M_S:g} m/s, where a "
                "Gaussian plume does not describe the air (no regulatory model applies one): "
                "flights simulated or scored there, and fluxes inferred with it, hold for the "
                "model, not for such near-calm air", FluxpilotWarning, stacklevel=4)

    @property
    def varies(self) -> bool:
        """Whether the weather differs between flights or within one."""
        return bool(self.varying_keys())

    def varying_keys(self) -> list[str]:
        """The keys that make the weather vary, e.g. ``["weather.wind_speed_m_s"]``: those
        drawn for every flight, and ``weather.direction_drift_deg`` where it is above 0."""
        from fluxpilot.config.distributions import Distribution

        keys = [f"weather.{k}" for k in ("wind_speed_m_s", "wind_direction_deg", "stability")
                if isinstance(getattr(self, k), Distribution)]
        return keys + (["weather.direction_drift_deg"] if self.direction_drift_deg > 0 else [])


MOLAR_MASSES_G_MOL = {"CO2": 44.01, "CH4": 16.04, "N2O": 44.01, "CO": 28.01, "NH3": 17.03,
                      "H2S": 34.08, "SF6": 146.06, "H2O": 18.02}
"""Molar masses (g/mol) of the gases :class:`Gas` knows by name (case aside; also by the
English names of :data:`GAS_NAMES`); another gas needs its ``molar_mass_g_mol``."""
GAS_NAMES = {"CARBON DIOXIDE": "CO2", "METHANE": "CH4", "NITROUS OXIDE": "N2O",
             "CARBON MONOXIDE": "CO", "AMMONIA": "NH3", "HYDROGEN SULFIDE": "H2S",
             "HYDROGEN SULPHIDE": "H2S", "SULFUR HEXAFLUORIDE": "SF6",
             "SULPHUR HEXAFLUORIDE": "SF6", "WATER VAPOUR": "H2O", "WATER VAPOR": "H2O"}
"""English names of the gases of :data:`MOLAR_MASSES_G_MOL`, upper case."""


LIGHT_WIND_M_S = 1.0
"""Mean wind (m/s) below which a Gaussian plume does not hold (regulatory practice, the
EPA's calms policy that ISC3 and AERMOD follow, models no plume below 1 m/s): a scenario
whose winds fall there is warned of, and so is a log's observation
(:mod:`fluxpilot.survey.infer`)."""
CALM_SHARE = 0.01
"""Least share of a scenario's flights with a wind below :data:`LIGHT_WIND_M_S` that it is
warned of."""


def calm_share(speed) -> float:
    """The share of flights whose wind speed (a value or a
    :class:`~fluxpilot.config.distributions.Distribution`, m/s) is below
    :data:`LIGHT_WIND_M_S`: a normal's as drawn, truncated to the key's range.

    Examples
    --------
    >>> from fluxpilot.config.distributions import Distribution
    >>> calm_share(0.5), calm_share(4.0), calm_share(Distribution("uniform", (0.5, 3.0)))
    (1.0, 0.0, 0.2)
    """
    kind = getattr(speed, "kind", None)
    if kind is None:
        return float(float(speed) < LIGHT_WIND_M_S)
    p = speed.params
    if kind == "uniform":
        lo, hi = float(p[0]), float(p[1])
        return float(min(max((LIGHT_WIND_M_S - lo) / (hi - lo), 0.0), 1.0)) if hi > lo else \
            float(lo < LIGHT_WIND_M_S)
    if kind == "choice":
        return float(np.mean([float(v) < LIGHT_WIND_M_S for v in p]))
    from fluxpilot.config.distributions import normal_mass

    rule = field_range(Weather, "wind_speed_m_s")
    m, sd = float(p[0]), float(p[1])
    inside = normal_mass(m, sd, rule.lo, rule.hi)      # the draws kept
    return normal_mass(m, sd, rule.lo, LIGHT_WIND_M_S) / inside if inside > 0 else 0.0


@dataclass(frozen=True)
class Gas(Section):
    """The emitted gas."""

    _table = "gas"
    name: str = "CO2"
    """Name shown in outputs; a name of :data:`MOLAR_MASSES_G_MOL` or :data:`GAS_NAMES` sets
    the molar mass."""
    molar_mass_g_mol: float = number(None, lo=1.0, hi=1000.0, unit="g/mol", optional=True)
    """Molar mass (g/mol); default: the named gas's (44.01 for CO2, the paper's)."""

    def _check(self):
        if not isinstance(self.name, str) or not self.name or not self.name.isprintable():
            fail("gas.name", self.name, "must be a non-empty printable string")
        key = _gas_key(self.name)
        known = MOLAR_MASSES_G_MOL.get(GAS_NAMES.get(key, key))
        given = self.molar_mass_g_mol
        # the name had been a label only: `name = "CH4"` kept CO2's 44.01 and put every flux
        # 2.74 times too high
        if given is None:
            if known is None:
                fail("gas.molar_mass_g_mol", None, f"give the molar mass of {self.name!r} "
                     f"(g/mol); it is known by name for "
                     f"{', '.join(MOLAR_MASSES_G_MOL)} only (or their English names, such "
                     "as methane)")
            object.__setattr__(self, "molar_mass_g_mol", known)
        elif known is not None and abs(given / known - 1.0) > 0.01:
            fail("gas.molar_mass_g_mol", given, f"{self.name}'s molar mass is {known:g} g/mol: "
                 "correct it, or leave it out (a gas of another name needs its own)")

    @property
    def formula(self) -> str:
        """The gas's formula where :attr:`name` is one of :data:`GAS_NAMES` (``"methane"``
        -> ``"CH4"``), else the name as given: what other programs name its column (a
        GasFlux CSV's ``ch4``)."""
        return GAS_NAMES.get(_gas_key(self.name), self.name)


def _gas_key(name: str) -> str:
    """A gas name as :data:`MOLAR_MASSES_G_MOL` and :data:`GAS_NAMES` spell their keys: upper
    case, single spaces."""
    return " ".join(name.upper().split())


def tenth_decimals(sd_ppm: float, *, at_least: int = 1) -> int:
    """Decimals that show a concentration (ppm) to a tenth of ``sd_ppm`` or finer, at least
    ``at_least`` and at most 9.

    >>> tenth_decimals(8.66), tenth_decimals(0.0014), tenth_decimals(8.66, at_least=2)
    (1, 4, 2)
    """
    return int(min(max(at_least, math.ceil(-math.log10(sd_ppm)) + 1), 9))


@dataclass(frozen=True)
class Sensor(Section):
    """Concentration sensor; one observation is the mean of several readings at one place."""

    _table = "sensor"
    noise_sd_ppm: float = number(30.0, lo=1e-6, hi=100_000.0, unit="ppm")
    """Standard deviation of one reading's noise (ppm)."""
    samples_per_observation: int = number(12, lo=1, hi=100_000, integer=True)
    """Readings averaged into one observation."""
    sample_interval_s: float = number(10.0, lo=0.001, hi=3600.0, unit="s")
    """Time between readings (s); 10 s is 0.1 Hz."""
    inlet_lag_s: float = number(0.0, lo=0.0, hi=600.0, unit="s")
    """Time the air takes from the inlet to the analyser (s): a reading logged at time t was
    sampled where the drone was at t - lag (field logs with times; 0: none)."""

    @property
    def observation_sd_ppm(self) -> float:
        """Noise sd of one averaged observation (ppm): ``noise_sd / sqrt(samples)``."""
        return self.noise_sd_ppm / math.sqrt(self.samples_per_observation)

    @property
    def sampling_time_s(self) -> float:
        """Time spent at one observation location (s)."""
        return self.samples_per_observation * self.sample_interval_s

    @property
    def display_decimals(self) -> int:
        """Decimals that show a concentration (ppm) to a tenth of one observation's noise sd
        or finer, at least 1: 1 for the paper's 8.66 ppm, 4 for a methane analyser's
        0.0014 ppm, which 0.1 ppm had shown as its background everywhere."""
        return tenth_decimals(self.observation_sd_ppm)


@dataclass(frozen=True)
class Prior(Section):
    """Lognormal prior belief of the source flux (mg m^-2 s^-1).

    Give the geometric standard deviation, or in a file the ``mode`` instead of it
    (mode = median exp(-ln(gsd)^2)).
    """

    _table = "prior"
    median: float = number(100.0, lo=1e-6, hi=1e10, unit="mg m^-2 s^-1")
    """Prior median flux (mg m^-2 s^-1)."""
    geometric_sd: float = number(3.0, lo=1.0, lo_open=True, hi=1000.0)
    """Geometric standard deviation (> 1); the log-flux sd is ln(geometric_sd)."""

    @property
    def log_mean(self) -> float:
        """Mean of ln(flux)."""
        return math.log(self.median)

    @property
    def log_sd(self) -> float:
        """Standard deviation of ln(flux)."""
        return math.log(self.geometric_sd)

    @property
    def mode(self) -> float:
        """Prior mode (mg m^-2 s^-1)."""
        return self.median * math.exp(-self.log_sd**2)

    def sds(self, flux):
        """How many prior sds of ln flux ``flux`` (mg m^-2 s^-1, > 0; a number or an array)
        lies above the prior median (below: negative): ``(ln flux - log_mean) / log_sd``."""
        return (np.log(flux) - self.log_mean) / self.log_sd


@dataclass(frozen=True)
class Assimilation(Section):
    """Iterative ensemble Kalman filter (ES-MDA) settings."""

    _table = "assimilation"
    members: int = number(100, lo=2, hi=100_000, integer=True)
    """Ensemble members. More than the paper's 100 do not bring ES-MDA nearer the exact
    posterior: a large ensemble samples the lognormal prior's heavy tail of flux, which
    dominates the linear update's covariances (on 16 hotspot observations at a true 250, the
    sequential 90 % interval is 0.99 times the exact one's width at 100 members, 1.83 times
    at 100,000)."""
    iterations: int = number(4, lo=1, hi=100, integer=True)
    """ES-MDA iterations per observation (at most 100: the step budget of one observation's
    update, :data:`fluxpilot.inference.esmda.MAX_STEPS`)."""
    inflation: float | None = number(None, lo=0.01, hi=1e6, optional=True)
    """Observation-error inflation alpha of every iteration; default = iterations."""
    step_limit: float = number(0.0, lo=0.0, hi=100.0)
    """Largest move of the members' mean ln(flux) in one iteration; a larger one is restricted
    and the iterations continue until sum 1/alpha is spent. 0 (the default, the paper's
    update) never restricts; 3 keeps the ensemble sane for true fluxes far in the prior's
    tail, where the plain update overshoots by orders of magnitude, and is never reached in
    the paper's training regime (see :mod:`fluxpilot.inference.esmda`)."""

    @property
    def alpha(self) -> float:
        """Inflation used in every iteration."""
        return float(self.iterations) if self.inflation is None else self.inflation

    def _check(self) -> None:
        if self.inflation is not None and float(self.inflation) == float(self.iterations):
            # the default itself: one scenario, one cell of a sweep (an inflation axis's 4.0
            # had been computed twice, beside its base point's default)
            object.__setattr__(self, "inflation", None)
        # ES-MDA is the Bayesian update only where sum 1/alpha over the iterations is 1:
        # inflation 100 with 4 iterations had given an interval 7 times the exact one's
        # width (inflation 1, one too narrow) without a word: the two overlapped
        spent = self.iterations / self.alpha
        if abs(spent - 1.0) > 1e-9:
            # stacklevel 4: _check, __post_init__, the dataclass's __init__, its caller
            warnings.warn(
                f"assimilation.inflation = {self.alpha:g} with assimilation.iterations = "
                f"{self.iterations}: the iterations' 1/inflation sum to {spent:.3g}, not 1, "
                f"so ES-MDA assimilates each observation {spent:.3g} times over (its "
                f"ensemble {'wider' if spent < 1 else 'narrower'} than the posterior); set "
                "inflation = iterations, or leave it out, for the ES-MDA posterior (the exact "
                "posterior is unaffected)", FluxpilotWarning, stacklevel=4)


@dataclass(frozen=True)
class Flight(Section):
    """The drone's budget for one flight."""

    _table = "flight"
    observations: int = number(16, lo=2, hi=10_000, integer=True)
    """Observations per flight (battery budget): one at the start, then one after each move."""
    speed_m_s: float = number(5.0, lo=0.1, hi=100.0, unit="m/s")
    """Transit speed between cells (m/s), used only for the arrival times of flight plans."""

    @property
    def moves(self) -> int:
        """Moves per flight (observations - 1)."""
        return self.observations - 1


FLUX_DRAWS = ("uniform", "prior")


@dataclass(frozen=True)
class Training(Section):
    """Synthetic training flights."""

    _table = "training"
    flux_min: float = number(200.0, lo=1e-6, hi=1e9, unit="mg m^-2 s^-1")
    """Lowest true flux drawn for a training flight (mg m^-2 s^-1)."""
    flux_max: float = number(300.0, lo=1e-6, hi=1e9, unit="mg m^-2 s^-1")
    """Highest true flux drawn for a training flight (mg m^-2 s^-1)."""
    source_flux: str = "uniform"
    """How training flights draw their true fluxes: ``"uniform"`` on [flux_min, flux_max]
    (the paper), or ``"prior"`` from the scenario's lognormal prior."""

    def _check(self):
        if self.flux_max < self.flux_min:
            # Blame the bound that was moved: flux_min = 500 written alone must not be told
            # about a flux_max it never wrote (the default 300).
            default_max = next(f.default for f in fields(self) if f.name == "flux_max")
            if self.flux_max == default_max:
                fail("training.flux_min", self.flux_min,
                     f"must be <= training.flux_max ({self.flux_max:g}, its default unless "
                     "set): raise training.flux_max too")
            fail("training.flux_max", self.flux_max,
                 f"must be >= training.flux_min ({self.flux_min:g})")
        if self.source_flux not in FLUX_DRAWS:
            fail("training.source_flux", self.source_flux,
                 'must be "uniform" (flux_min to flux_max) or "prior"')


TRUE_FLUX = Range(1e-6, 1e9, unit="mg m^-2 s^-1")
"""The range of a true flux to simulate (``evaluation.flux`` and every ``--flux``)."""


@dataclass(frozen=True)
class Evaluation(Section):
    """Defaults of evaluation and of ``fluxpilot field``."""

    _table = "evaluation"
    flux: float | str = 250.0
    """True flux of evaluation flights (mg m^-2 s^-1), or ``"prior"``: drawn from the prior
    for every flight (then a calibrated posterior's 90 % interval covers it 90 % of the
    time); ``fluxpilot field`` then shows the prior median."""
    flights: int = number(5000, lo=1, hi=10_000_000, integer=True)
    """Flights per evaluation."""
    source_cells: tuple | None = None
    """An unknown-location scenario's true source cells in evaluation, ``[[i, j], ...]``
    (default: drawn from the candidates for every flight)."""

    def _check(self):
        if self.flux != "prior":
            from fluxpilot.config.validation import check_number

            if isinstance(self.flux, str):     # a misspelt "prior": say it is allowed
                fail("evaluation.flux", self.flux, TRUE_FLUX.describe() + ', or "prior" (a '
                     "flux drawn from the prior for every flight)")

            object.__setattr__(self, "flux", check_number("evaluation.flux", self.flux,
                                                          TRUE_FLUX))
        object.__setattr__(self, "source_cells",
                           _cell_list("evaluation.source_cells", self.source_cells))


@dataclass(frozen=True)
class Site(Section):
    """Optional geographic origin: the lat/lon of the grid's (0, 0) m corner; x east, y north."""

    _table = "site"
    origin_lat_deg: float | None = number(None, lo=-89.9, hi=89.9, optional=True, unit="degrees")
    """WGS84 latitude of the grid's (0, 0) corner."""
    origin_lon_deg: float | None = number(None, lo=-180.0, hi=180.0, optional=True, unit="degrees")
    """WGS84 longitude of the grid's (0, 0) corner."""

    def _check(self):
        if (self.origin_lat_deg is None) != (self.origin_lon_deg is None):
            key = "site.origin_lon_deg" if self.origin_lon_deg is None else "site.origin_lat_deg"
            fail(key, None, "give both site.origin_lat_deg and site.origin_lon_deg, or neither")

    @property
    def has_origin(self) -> bool:
        return self.origin_lat_deg is not None


PAPER_STARTS = {"upwind": (0, 9), "crosswind": (0, 0), "downwind": (9, 0)}
"""The paper's named starts (conventions.md), kept on the paper's site and wind."""


_NAME_RE = re.compile(r"^[a-z][a-z0-9_-]{0,63}$")


@dataclass(frozen=True)
class Scenario:
    """Everything the experiment depends on. Build it with keywords or from TOML."""

    name: str = "paper"
    """Short name, shown in outputs."""
    grid: Grid = field(default_factory=Grid)
    source: Source = field(default_factory=Source)
    weather: Weather = field(default_factory=Weather)
    gas: Gas = field(default_factory=Gas)
    sensor: Sensor = field(default_factory=Sensor)
    prior: Prior = field(default_factory=Prior)
    assimilation: Assimilation = field(default_factory=Assimilation)
    flight: Flight = field(default_factory=Flight)
    training: Training = field(default_factory=Training)
    evaluation: Evaluation = field(default_factory=Evaluation)
    site: Site = field(default_factory=Site)
    starts: Mapping[str, tuple[int, int]] | None = None
    """Named start cells, e.g. ``upwind = [0, 9]``; by default (None) those the site and
    wind place (:func:`site_starts`): the paper's on the paper's site."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or not self.name.isprintable():
            fail("name", self.name, "must be a non-empty printable string")
        for key, cls in SECTIONS.items():     # Scenario(gas=PAPER.sensor) had been built
            v = getattr(self, key)
            if not isinstance(v, cls):
                fail(key, v if not isinstance(v, Section) else type(v).__name__,
                     f"must be a {cls.__name__} (fluxpilot.config.scenario.{cls.__name__}"
                     f"(...)); a table of keys is read by scenario_from_mapping")
        g = self.grid
        xmax, ymax = g.extent_m
        src = self.source
        if src.known and src.cells is not None:
            # known cells decide x_m, y_m: one cell is one source at its centre, where all
            # that reads x_m, y_m (the paper's world) looks for it; several leave them at the
            # defaults. Derived here, so that a change of cells or grid moves them too (a
            # file's own x_m, y_m beside cells is refused where the file is read)
            xy = source_position(src, g)
            if (src.x_m, src.y_m) != xy:
                src = replace(src, x_m=xy[0], y_m=xy[1])
                object.__setattr__(self, "source", src)
        if src.known and src.cells is None:
            for key, v, hi in (("source.x_m", src.x_m, xmax), ("source.y_m", src.y_m, ymax)):
                if not 0 <= v < hi:
                    fail(key, v, f"the source must lie inside the domain [0, {xmax:g}) x "
                         f"[0, {ymax:g}) m")
        inside = f"inside the grid: 0 <= i < {g.nx}, 0 <= j < {g.ny}"
        for key, cells in (("source.cells", src.cells), ("source.candidates",
                           src.candidates if not isinstance(src.candidates, str) else None),
                           ("evaluation.source_cells", self.evaluation.source_cells)):
            for c in cells or ():
                if not (0 <= c[0] < g.nx and 0 <= c[1] < g.ny):
                    fail(key, list(c), f"the cell must be {inside}")
        if src.candidate_mask is not None:
            m = src.candidate_mask
            if (len(m), len(m[0])) != (g.nx, g.ny):
                fail("source.candidate_mask", [list(r) for r in m],
                     f"must be shaped like the grid, {g.nx} x {g.ny}, indexed [i][j] (this one "
                     f"is {len(m)} x {len(m[0])})")
            if not any(v for r in m for v in r):
                fail("source.candidate_mask", [list(r) for r in m], "selects no cell: mark "
                     "each cell the source may be in with 1")
        if not src.known:
            n = len(self.candidate_cells)
            if n < src.count:
                fail("source.count", src.count, f"there are only {n} candidate cells for "
                     f"{src.count} sources")
            fixed = self.evaluation.source_cells
            if fixed is not None:
                if len(fixed) != src.count:
                    fail("evaluation.source_cells", [list(c) for c in fixed],
                         f"give one cell per source (source.count = {src.count})")
                cand = set(self.candidate_cells)
                for c in fixed:
                    if c not in cand:
                        fail("evaluation.source_cells", list(c), "must be a candidate cell")
        elif self.evaluation.source_cells is not None:
            fail("evaluation.source_cells", [list(c) for c in self.evaluation.source_cells],
                 'belongs to location = "unknown": a known source\'s cell is its position')
        if self.starts is None:
            object.__setattr__(self, "starts", site_starts(g, src, self.weather))
        starts = {}
        if not isinstance(self.starts, Mapping):
            fail("starts", self.starts, "must be a table of name = [i, j]")
        for name, cell in self.starts.items():
            key = f"starts.{name}"
            if not isinstance(name, str) or not _NAME_RE.match(name):
                fail(key, name, "a start name is up to 64 lower-case letters, digits, '-' or '_'")
            if (not isinstance(cell, (list, tuple)) or len(cell) != 2
                    or any(isinstance(v, bool) or not isinstance(v, numbers.Integral)
                           for v in cell)):
                fail(key, cell, "must be a cell index [i, j] of two integers")
            i, j = cell
            if not (0 <= i < g.nx and 0 <= j < g.ny):
                fail(key, list(cell), f"must be inside the grid: 0 <= i < {g.nx}, 0 <= j < {g.ny}")
            starts[name] = (int(i), int(j))
        object.__setattr__(self, "starts", Starts(starts))

    @property
    def candidate_cells(self) -> tuple[tuple[int, int], ...]:
        """Cells a source may sit in: an unknown location's candidates (row-major for the
        whole grid or a mask), or the known sources' cells."""
        src, g = self.source, self.grid
        if src.known:
            if src.cells is not None:
                return src.cells
            c = g.cell_size_m
            return ((int(src.x_m // c), int(src.y_m // c)),)
        if src.candidate_mask is not None:
            return tuple((i, j) for i in range(g.nx) for j in range(g.ny)
                         if src.candidate_mask[i][j])
        if src.candidates is None or src.candidates == "grid":
            return tuple((i, j) for i in range(g.nx) for j in range(g.ny))
        return src.candidates

    @property
    def paper_world(self) -> bool:
        """One source at a known position under steady, known weather: the paper's world,
        where the ensemble (ES-MDA) belief and the paper's rewards apply."""
        return self.source.known and self.source.count == 1 and not self.weather.varies

    @property
    def drawn_per_flight(self) -> str | None:
        """What the scenario draws anew for each flight, in words: ``"weather"``, ``"source"``
        or ``"weather and source"``; None where every flight's world is the same (the paper's,
        or known sources under steady weather)."""
        return self.drawn_words()

    def drawn_words(self, *, evaluation: bool = False) -> str | None:
        """:attr:`drawn_per_flight`; with ``evaluation``, for an evaluation flight, whose
        source ``evaluation.source_cells`` fixes where it is set."""
        drawn_source = not self.source.known and not (
            evaluation and self.evaluation.source_cells is not None)
        parts = (["weather"] if self.weather.varying_keys() else []) + (
            ["source"] if drawn_source else [])
        return " and ".join(parts) or None

    def replace(self, **changes) -> "Scenario":
        """A copy with whole sections replaced, e.g. ``s.replace(weather=Weather(...))``.
        Unless ``starts`` is given, the starts the old site and wind placed move with the
        new ones (:func:`moved_starts`), as in a scenario file that changes them."""
        for key in changes.keys() & SECTIONS.keys():   # before moved_starts reads them
            if not isinstance(changes[key], SECTIONS[key]):
                fail(key, changes[key], f"must be a {SECTIONS[key].__name__} "
                     f"(fluxpilot.config.scenario.{SECTIONS[key].__name__}(...))")
        if "starts" not in changes and changes.keys() & {"grid", "source", "weather"}:
            changes["starts"] = moved_starts(
                self.starts, (self.grid, self.source, self.weather),
                tuple(changes.get(k, getattr(self, k)) for k in ("grid", "source", "weather")))
        return replace(self, **changes)


SECTIONS = {"grid": Grid, "source": Source, "weather": Weather, "gas": Gas, "sensor": Sensor,
            "prior": Prior, "assimilation": Assimilation, "flight": Flight,
            "training": Training, "evaluation": Evaluation, "site": Site}
"""The scenario's tables, by TOML name, in the order they are written."""


def central_direction(weather: Weather) -> float:
    """The wind direction a varying wind centres on (degrees from north, blowing from): a
    uniform's midpoint, a normal's mean, a choice's circular mean; a fixed one as it is."""
    from fluxpilot.config.distributions import Distribution, wrap_degrees

    d = weather.wind_direction_deg
    if not isinstance(d, Distribution):
        return float(d)
    if d.kind == "uniform":
        return wrap_degrees((d.params[0] + d.params[1]) / 2.0)
    if d.kind == "normal":
        return wrap_degrees(d.params[0])
    s = sum(math.sin(math.radians(v)) for v in d.params)
    c = sum(math.cos(math.radians(v)) for v in d.params)
    return wrap_degrees(math.degrees(math.atan2(s, c)))


def direction_concentration(weather: Weather) -> float:
    """How well :func:`central_direction` describes the flights' winds: the mean resultant
    length of the wind direction's distribution, 1 for a fixed wind, 0 where the directions
    cancel (uniform over the whole circle, a choice of opposite winds). For a uniform of
    width w (radians) sin(w/2) / (w/2), a wrapped normal of sd s exp(-s^2/2), a choice the
    length of its directions' mean unit vector.

    Examples
    --------
    >>> from fluxpilot.config.distributions import Distribution
    >>> round(direction_concentration(Weather(wind_direction_deg=Distribution(
    ...     "choice", (0.0, 180.0), True))), 12)
    0.0
    """
    from fluxpilot.config.distributions import Distribution

    d = weather.wind_direction_deg
    if not isinstance(d, Distribution):
        return 1.0
    if d.kind == "uniform":
        half = math.radians(d.params[1] - d.params[0]) / 2.0
        return abs(math.sin(half)) / half if half > 0 else 1.0
    if d.kind == "normal":
        return math.exp(-math.radians(d.params[1]) ** 2 / 2.0)
    s = sum(math.sin(math.radians(v)) for v in d.params)
    c = sum(math.cos(math.radians(v)) for v in d.params)
    return math.hypot(s, c) / len(d.params)


def start_reference(grid: Grid, source: Source) -> tuple[float, float]:
    """The point (m) the named starts are placed around (:func:`wind_starts`): a known
    source's position (one known cell's centre, however it is written), else the grid's
    centre (an unknown source, or several)."""
    c = grid.cell_size_m
    if source.known and source.cells is None:
        return source.x_m, source.y_m
    if source.known and len(source.cells) == 1:
        (i, j), = source.cells
        return (i + 0.5) * c, (j + 0.5) * c
    return grid.nx * c / 2.0, grid.ny * c / 2.0


class Starts(dict):
    """A scenario's named starts, ``name -> (i, j)``: a dict that refuses changes, as the
    frozen scenario that holds it does (the built-in scenarios are shared by every caller
    in the process: a start added to one had reached every later ``load_scenario("paper")``).

    Examples
    --------
    >>> s = Starts({"upwind": (0, 9)})
    >>> s == {"upwind": (0, 9)}, dict(s, corner=(9, 9))["corner"]
    (True, (9, 9))
    >>> s["corner"] = (9, 9)
    Traceback (most recent call last):
    ...
    TypeError: a scenario's starts cannot change: use scenario.replace(starts={...})
    """

    def _refuse(self, *args, **kwargs):
        raise TypeError("a scenario's starts cannot change: use scenario.replace(starts={...})")

    __setitem__ = __delitem__ = __ior__ = _refuse
    clear = pop = popitem = setdefault = update = _refuse

    def __reduce__(self):                  # pickle (worker processes) without __setitem__
        return (Starts, (dict(self),))


WIND_STARTS = ("upwind", "crosswind", "downwind")
"""The starts a scenario places from its wind (:func:`wind_starts`)."""


def wind_start_caveat(scenario: "Scenario", name: str, start) -> str | None:
    """Why the start ``name`` at ``start`` (a cell) misleads, in words for a warning: a start
    named after the wind, placed by :func:`wind_starts` for a central direction that the
    flights' winds do not have (mean resultant length under 0.1: opposite winds, directions
    all round the circle); None where it is not so, or the scenario's own ``[starts]`` put
    the name elsewhere."""
    w = scenario.weather
    name, start = str(name).strip(), (int(start[0]), int(start[1]))   # as resolve_start
    if name not in WIND_STARTS or direction_concentration(w) >= 0.1 or \
            wind_starts(scenario.grid, scenario.source, w).get(name) != start:
        return None
    return (f"the scenario's wind directions have no central direction (mean resultant "
            f"length {direction_concentration(w):.2f}), so {name} {start} is placed for a "
            f"wind from {central_direction(w):.0f} degrees, which few flights draw")


def wind_starts(grid: Grid, source: Source, weather: Weather) -> dict[str, tuple[int, int]]:
    """Named starts on the grid's edge from the wind: ``upwind`` (the edge cell furthest
    upwind of the source, along the wind; among those within a tenth of a cell of it, the
    nearest the wind's line), ``downwind`` (furthest downwind, likewise) and ``crosswind``
    (furthest from the source across the wind among the edge cells at most one cell up or
    down the wind from it; within a tenth of a cell of that, the nearest level with the
    source). Ties go to the first cell in row-major order. The reference point
    is the known source, else the grid's centre; a varying wind counts by its
    :func:`central_direction`.

    Examples
    --------
    >>> wind_starts(Grid(), Source(), Weather(wind_direction_deg=270.0))   # from the west
    {'upwind': (0, 8), 'downwind': (9, 8), 'crosswind': (1, 0)}
    >>> wind_starts(Grid(), Source(x_m=450.0, y_m=450.0),
    ...             Weather(wind_direction_deg=0.1))["upwind"]          # from the north
    (4, 9)
    """
    c = grid.cell_size_m
    sx, sy = start_reference(grid, source)
    to = math.radians(central_direction(weather) - 180.0)
    ex, ey = math.sin(to), math.cos(to)
    edge = [(i, j) for i in range(grid.nx) for j in range(grid.ny)
            if i in (0, grid.nx - 1) or j in (0, grid.ny - 1)]

    def along_cross(cell):
        rx, ry = (cell[0] + 0.5) * c - sx, (cell[1] + 0.5) * c - sy
        return rx * ex + ry * ey, abs(rx * ey - ry * ex)

    ac = {cell: along_cross(cell) for cell in edge}
    # within a tenth of a cell of the furthest along the wind, the cell nearest the wind's
    # line through the source: a wind 0.1 degrees off north had put the upwind start at the
    # far corner, 450 m across the wind, for 1.6 m further upwind
    lo = min(a for a, _ in ac.values())
    hi = max(a for a, _ in ac.values())
    up = min((k for k in edge if ac[k][0] <= lo + 0.1 * c),
             key=lambda k: (round(ac[k][1], 9), round(ac[k][0], 9)))
    down = min((k for k in edge if ac[k][0] >= hi - 0.1 * c),
               key=lambda k: (round(ac[k][1], 9), -round(ac[k][0], 9)))
    near = [k for k in edge if abs(ac[k][0]) <= c] or edge
    far = max(ac[k][1] for k in near)
    cross = min((k for k in near if ac[k][1] >= far - 0.1 * c),
                key=lambda k: (round(abs(ac[k][0]), 9), -round(ac[k][1], 9)))
    return {"upwind": up, "downwind": down, "crosswind": cross}


def site_starts(grid: Grid, source: Source, weather: Weather) -> dict[str, tuple[int, int]]:
    """The named starts a scenario that names none gets: the paper's (:data:`PAPER_STARTS`)
    on the paper's site and wind, elsewhere the wind's (:func:`wind_starts`). The site is
    what places the starts, the grid's cells and the source's reference point: another
    flight altitude or release height keeps the paper's.

    Examples
    --------
    >>> site_starts(Grid(), Source(), Weather())
    {'upwind': (0, 9), 'crosswind': (0, 0), 'downwind': (9, 0)}
    >>> site_starts(Grid(), Source(), Weather(wind_direction_deg=140.0))["upwind"]
    (9, 0)
    """
    def site(g, s, w):
        return g.nx, g.ny, g.cell_size_m, start_reference(g, s), central_direction(w)
    if site(grid, source, weather) == site(Grid(), Source(), Weather()):
        return dict(PAPER_STARTS)
    placed = wind_starts(grid, source, weather)
    return {name: placed[name] for name in PAPER_STARTS}      # listed in the paper's order


def moved_starts(starts: Mapping[str, tuple[int, int]], before: tuple, after: tuple
                 ) -> dict[str, tuple[int, int]]:
    """``starts`` once the site and wind change from ``before`` to ``after`` (each ``(grid,
    source, weather)``): a start where the old site placed it (:func:`site_starts`) moves to
    where the new one places it; a start put elsewhere stays (the paper's cells named under
    another wind too). A scenario cannot tell a start named on the very cell its wind gives
    from one the wind placed: both move."""
    starts = dict(starts)
    old = site_starts(*before)
    derived = {k for k, v in old.items() if starts.get(k) == v}
    if derived:
        new = site_starts(*after)
        starts.update({k: new[k] for k in derived if k in new})
    return starts


def check_scenario(scenario, name: str = "scenario") -> Scenario:
    """``scenario`` itself if it is a :class:`Scenario`; anything else (a built-in name, a
    file's path) is a TypeError that says how to get one: the numerics take the object, and
    a name had failed deep inside with "'str' object has no attribute 'grid'"."""
    if isinstance(scenario, Scenario):
        return scenario
    hint = (f"fluxpilot.load_scenario({scenario!r}) gives it"
            if isinstance(scenario, (str, os.PathLike)) else
            "fluxpilot.load_scenario(NAME or FILE.toml) gives one")
    raise TypeError(f"`{name}` must be a fluxpilot Scenario ({hint}), got "
                    f"{type(scenario).__name__}")


def resolve_start(scenario: Scenario, start: str) -> tuple[int, int]:
    """Cell of a named start (``"upwind"``) or of ``"X,Y"`` cell indices.

    Raises
    ------
    ScenarioError
        Unknown name or a cell outside the grid, keyed ``start``; the message lists the
        valid names.
    """
    text = str(start).strip()
    if text in scenario.starts:
        return scenario.starts[text]
    m = re.fullmatch(r"\s*(-?\d{1,9})\s*,\s*(-?\d{1,9})\s*", text)
    if m:
        i, j = int(m.group(1)), int(m.group(2))
        g = scenario.grid
        if not (0 <= i < g.nx and 0 <= j < g.ny):
            raise ScenarioError("start", text, f"the cell must be inside the grid: "
                                f"0 <= X < {g.nx}, 0 <= Y < {g.ny}")
        return i, j
    names = ", ".join(scenario.starts)
    raise ScenarioError("start", text, f"must be one of {names} or cell indices X,Y")


# the built-ins last: building one places its starts (site_starts, above)
PAPER = Scenario()
"""The built-in ``paper`` scenario (van Hove et al. 2023, with the numbers of the authors'
implementation: README, Conventions and choices)."""

SURVEY = Scenario(
    name="survey",
    source=Source(location="unknown", candidates="grid"),
    weather=Weather(wind_direction_deg={"uniform": [280.0, 360.0]}, stability=["B", "C", "D"]),
    training=Training(source_flux="prior"),
    evaluation=Evaluation(flux="prior"),
)
"""The built-in ``survey`` scenario: the paper's site and sensor, but a hotspot at an unknown
cell of the grid (uniform prior), the wind from 280-360 degrees and stability B-D, drawn
afresh for every flight, and true fluxes drawn from the prior."""

BUILTIN = {"paper": PAPER, "survey": SURVEY}
"""Scenarios by name, usable wherever a scenario file is."""
