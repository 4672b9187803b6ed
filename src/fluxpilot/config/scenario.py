"""Scenario: everything an experiment depends on, with the paper's values as defaults.

A scenario is a tree of frozen dataclasses, one per TOML table. The built-in ``paper``
scenario (:data:`PAPER`) is the experiment of van Hove, Aalstad & Pirk (2023) with the numbers
of ``conventions.md``. A TOML file (:mod:`fluxpilot.config.toml`) overrides any subset of its
keys::

    [weather]
    wind_speed_m_s = 6.0
    stability = "D"          # 1-6 or A-F

Every value is validated when the scenario is built, against the physical range declared
beside its field (:func:`~fluxpilot.config.validation.number`); a bad one raises
:class:`~fluxpilot.errors.ScenarioError` naming the key, the value and what is allowed.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from typing import Mapping

from fluxpilot.config.stability import parse_stability
from fluxpilot.config.validation import Section, fail, number
from fluxpilot.errors import ScenarioError

__all__ = [
    "PAPER",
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
    "resolve_start",
]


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

    @property
    def extent_m(self) -> tuple[float, float]:
        """Size of the domain (m) along x and y."""
        return self.nx * self.cell_size_m, self.ny * self.cell_size_m


@dataclass(frozen=True)
class Source(Section):
    """Position of the emission source (m); it emits the flux of the cell that contains it."""

    _table = "source"
    x_m: float = number(150.0, unit="m")
    """East of the grid's (0, 0) corner (m)."""
    y_m: float = number(850.0, unit="m")
    """North of the grid's (0, 0) corner (m)."""
    z_m: float = number(0.0, lo=0.0, hi=1000.0, unit="m")
    """Release height above ground (m)."""


@dataclass(frozen=True)
class Weather(Section):
    """Steady, known meteorology."""

    _table = "weather"
    wind_speed_m_s: float = number(4.0, lo=0.1, hi=50.0, unit="m/s")
    """Wind speed (m/s); the Gaussian plume needs a wind."""
    wind_direction_deg: float = number(320.0, lo=0.0, hi=360.0, hi_open=True,
                                       unit="degrees clockwise from north")
    """Direction the wind blows from, degrees clockwise from north (+y), in [0, 360)."""
    stability: int = 2
    """Pasquill-Gifford stability class 1-6 (A very unstable ... F very stable)."""
    background_ppm: float = number(400.0, lo=0.0, hi=100_000.0, unit="ppm")
    """Background concentration (ppm)."""
    temperature_k: float = number(298.15, lo=150.0, hi=350.0, unit="K")
    """Air temperature (K)."""
    pressure_pa: float = number(101325.0, lo=10_000.0, hi=120_000.0, unit="Pa")
    """Air pressure (Pa)."""

    def _check(self):
        object.__setattr__(self, "stability", parse_stability(self.stability))


@dataclass(frozen=True)
class Gas(Section):
    """The emitted gas."""

    _table = "gas"
    name: str = "CO2"
    """Name shown in outputs."""
    molar_mass_g_mol: float = number(44.01, lo=1.0, hi=1000.0, unit="g/mol")
    """Molar mass (g/mol)."""

    def _check(self):
        if not isinstance(self.name, str) or not self.name or not self.name.isprintable():
            fail("gas.name", self.name, "must be a non-empty printable string")


@dataclass(frozen=True)
class Sensor(Section):
    """Concentration sensor; one observation is the mean of several readings at one place."""

    _table = "sensor"
    noise_sd_ppm: float = number(30.0, lo=0.001, hi=100_000.0, unit="ppm")
    """Standard deviation of one reading's noise (ppm)."""
    samples_per_observation: int = number(12, lo=1, hi=100_000, integer=True)
    """Readings averaged into one observation."""
    sample_interval_s: float = number(10.0, lo=0.001, hi=3600.0, unit="s")
    """Time between readings (s); 10 s is 0.1 Hz."""

    @property
    def observation_sd_ppm(self) -> float:
        """Noise sd of one averaged observation (ppm): ``noise_sd / sqrt(samples)``."""
        return self.noise_sd_ppm / math.sqrt(self.samples_per_observation)

    @property
    def sampling_time_s(self) -> float:
        """Time spent at one observation location (s)."""
        return self.samples_per_observation * self.sample_interval_s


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


@dataclass(frozen=True)
class Assimilation(Section):
    """Iterative ensemble Kalman filter (ES-MDA) settings."""

    _table = "assimilation"
    members: int = number(100, lo=2, hi=100_000, integer=True)
    """Ensemble members."""
    iterations: int = number(4, lo=1, hi=1000, integer=True)
    """ES-MDA iterations per observation."""
    inflation: float | None = number(None, lo=0.01, hi=1e6, optional=True)
    """Observation-error inflation alpha of every iteration; default = iterations."""
    step_limit: float = number(3.0, lo=0.0, hi=100.0)
    """Largest move of the members' mean ln(flux) in one iteration; a larger one is restricted
    and the iterations continue until sum 1/alpha is spent (0: never restrict). Never
    reached in the paper's regime (see :mod:`fluxpilot.inference.esmda`)."""

    @property
    def alpha(self) -> float:
        """Inflation used in every iteration."""
        return float(self.iterations) if self.inflation is None else self.inflation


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


@dataclass(frozen=True)
class Training(Section):
    """Synthetic training flights."""

    _table = "training"
    flux_min: float = number(200.0, lo=1e-6, hi=1e9, unit="mg m^-2 s^-1")
    """Lowest true flux drawn for a training flight (mg m^-2 s^-1)."""
    flux_max: float = number(300.0, lo=1e-6, hi=1e9, unit="mg m^-2 s^-1")
    """Highest true flux drawn for a training flight (mg m^-2 s^-1)."""

    def _check(self):
        if self.flux_max < self.flux_min:
            fail("training.flux_max", self.flux_max,
                 f"must be >= training.flux_min ({self.flux_min})")


@dataclass(frozen=True)
class Evaluation(Section):
    """Defaults of evaluation and of ``fluxpilot field``."""

    _table = "evaluation"
    flux: float = number(250.0, lo=1e-6, hi=1e9, unit="mg m^-2 s^-1")
    """True flux of evaluation flights (mg m^-2 s^-1)."""
    flights: int = number(5000, lo=1, hi=10_000_000, integer=True)
    """Flights per evaluation."""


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


def _default_starts() -> dict[str, tuple[int, int]]:
    return {"upwind": (0, 9), "crosswind": (0, 0), "downwind": (9, 0)}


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
    starts: Mapping[str, tuple[int, int]] = field(default_factory=_default_starts)
    """Named start cells, e.g. ``upwind = [0, 9]``."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or not self.name.isprintable():
            fail("name", self.name, "must be a non-empty printable string")
        g = self.grid
        xmax, ymax = g.extent_m
        for key, v, hi in (("source.x_m", self.source.x_m, xmax),
                           ("source.y_m", self.source.y_m, ymax)):
            if not 0 <= v < hi:
                fail(key, v, f"the source must lie inside the domain [0, {xmax:g}) x "
                     f"[0, {ymax:g}) m")
        starts = {}
        if not isinstance(self.starts, Mapping):
            fail("starts", self.starts, "must be a table of name = [i, j]")
        for name, cell in self.starts.items():
            key = f"starts.{name}"
            if not isinstance(name, str) or not _NAME_RE.match(name):
                fail(key, name, "a start name is up to 64 lower-case letters, digits, '-' or '_'")
            if (not isinstance(cell, (list, tuple)) or len(cell) != 2
                    or any(isinstance(v, bool) or not isinstance(v, int) for v in cell)):
                fail(key, cell, "must be a cell index [i, j] of two integers")
            i, j = cell
            if not (0 <= i < g.nx and 0 <= j < g.ny):
                fail(key, list(cell), f"must be inside the grid: 0 <= i < {g.nx}, 0 <= j < {g.ny}")
            starts[name] = (int(i), int(j))
        object.__setattr__(self, "starts", starts)

    def replace(self, **changes) -> "Scenario":
        """A copy with whole sections replaced, e.g. ``s.replace(weather=Weather(...))``."""
        return replace(self, **changes)


PAPER = Scenario()
"""The built-in ``paper`` scenario (van Hove et al. 2023, conventions.md)."""

SECTIONS = {"grid": Grid, "source": Source, "weather": Weather, "gas": Gas, "sensor": Sensor,
            "prior": Prior, "assimilation": Assimilation, "flight": Flight,
            "training": Training, "evaluation": Evaluation, "site": Site}
"""The scenario's tables, by TOML name, in the order they are written."""


def resolve_start(scenario: Scenario, start: str) -> tuple[int, int]:
    """Cell of a named start (``"upwind"``) or of ``"X,Y"`` cell indices.

    Raises
    ------
    ScenarioError
        Unknown name or a cell outside the grid; the message lists the valid names.
    """
    text = str(start).strip()
    if text in scenario.starts:
        return scenario.starts[text]
    m = re.fullmatch(r"\s*(-?\d{1,9})\s*,\s*(-?\d{1,9})\s*", text)
    if m:
        i, j = int(m.group(1)), int(m.group(2))
        g = scenario.grid
        if not (0 <= i < g.nx and 0 <= j < g.ny):
            raise ScenarioError("--start", text, f"the cell must be inside the grid: "
                                f"0 <= X < {g.nx}, 0 <= Y < {g.ny}")
        return i, j
    names = ", ".join(scenario.starts)
    raise ScenarioError("--start", text, f"must be one of {names} or cell indices X,Y")
