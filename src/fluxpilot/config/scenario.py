"""Scenario: everything an experiment depends on, with the paper's values as defaults.

A scenario is a tree of frozen dataclasses, one per TOML table. The built-in ``paper``
scenario (:data:`PAPER`) is the experiment of van Hove, Aalstad & Pirk (2023) with the numbers
of ``conventions.md``. A TOML file overrides any subset of keys of it::

    [weather]
    wind_speed_m_s = 6.0
    stability = "D"          # 1-6 or A-F

Every value is validated when the scenario is built; a bad one raises
:class:`~fluxpilot.errors.ScenarioError` naming the key, the value, what is allowed and, for a
file, the file and line.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping

from fluxpilot.errors import ScenarioError
from fluxpilot.model.plume import STABILITY_CLASSES

__all__ = [
    "PAPER",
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
    "load_scenario",
    "parse_stability",
    "resolve_start",
    "scenario_from_mapping",
    "scenario_to_toml",
]


def _fail(key: str, value: object, allowed: str):
    raise ScenarioError(key, value, allowed)


def _number(key: str, value, *, positive=False, nonneg=False, integer=False, lo=None, hi=None,
            hi_open=False):
    """Validate one scalar; return it as float (or int)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(key, value, "must be a number" if not integer else "must be an integer")
    if isinstance(value, int) and not -2**63 <= value < 2**63:  # float() would overflow
        _fail(key, value, "must be a 64-bit integer, as TOML allows")
    if integer and (not float(value).is_integer()):
        _fail(key, value, "must be an integer")
    if not math.isfinite(value):
        _fail(key, value, "must be finite")
    if positive and not value > 0:
        _fail(key, value, "must be > 0")
    if nonneg and not value >= 0:
        _fail(key, value, "must be >= 0")
    if lo is not None and value < lo:
        _fail(key, value, f"must be >= {lo}")
    if hi is not None and (value >= hi if hi_open else value > hi):
        _fail(key, value, f"must be {'<' if hi_open else '<='} {hi}")
    return int(value) if integer else float(value)


_STABILITY_NAMES = {}
for _n, _c in STABILITY_CLASSES.items():
    _STABILITY_NAMES[_c.letter.lower()] = _n
    _STABILITY_NAMES[_c.name.lower()] = _n
    _STABILITY_NAMES[str(_n)] = _n


def parse_stability(value, key: str = "weather.stability") -> int:
    """Stability class as an int 1-6 from 1-6, ``"A"``-``"F"`` or a class name.

    Examples
    --------
    >>> parse_stability("B"), parse_stability(4), parse_stability("very stable")
    (2, 4, 6)
    """
    allowed = ("must be 1-6 or A-F (" + ", ".join(
        f"{c.letter} = {n} {c.name}" for n, c in STABILITY_CLASSES.items()) + ")")
    if isinstance(value, bool):
        _fail(key, value, allowed)
    if isinstance(value, (int, float)) and float(value).is_integer() and int(value) in STABILITY_CLASSES:
        return int(value)
    if isinstance(value, str) and value.strip().lower() in _STABILITY_NAMES:
        return _STABILITY_NAMES[value.strip().lower()]
    _fail(key, value, allowed)


@dataclass(frozen=True)
class Grid:
    """Horizontal grid of square cells; cell (i, j) is centred at ((i+.5) cell, (j+.5) cell)."""

    nx: int = 10
    """Number of cells along x (east)."""
    ny: int = 10
    """Number of cells along y (north)."""
    cell_size_m: float = 100.0
    """Cell edge length (m); the source flux is spread over one such cell."""
    altitude_m: float = 10.0
    """Flight altitude of the observations above ground (m)."""

    def __post_init__(self):
        object.__setattr__(self, "nx", _number("grid.nx", self.nx, integer=True, lo=1, hi=1000))
        object.__setattr__(self, "ny", _number("grid.ny", self.ny, integer=True, lo=1, hi=1000))
        if self.nx * self.ny < 2:
            _fail("grid.nx", self.nx, "the grid needs at least 2 cells (nx * ny >= 2)")
        object.__setattr__(self, "cell_size_m", _number("grid.cell_size_m", self.cell_size_m,
                                                        positive=True))
        object.__setattr__(self, "altitude_m", _number("grid.altitude_m", self.altitude_m,
                                                       nonneg=True))

    def contains(self, x: float, y: float) -> bool:
        """Whether the point (x, y) in m lies inside the domain [0, nx*cell) x [0, ny*cell)."""
        return 0 <= x < self.nx * self.cell_size_m and 0 <= y < self.ny * self.cell_size_m

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """Index (i, j) of the cell containing the point (x, y) in m."""
        return int(x // self.cell_size_m), int(y // self.cell_size_m)


@dataclass(frozen=True)
class Source:
    """Position of the emission source (m); it emits the flux of the cell that contains it."""

    x_m: float = 150.0
    y_m: float = 850.0
    z_m: float = 0.0
    """Release height above ground (m)."""

    def __post_init__(self):
        for name in ("x_m", "y_m"):
            object.__setattr__(self, name, _number(f"source.{name}", getattr(self, name)))
        object.__setattr__(self, "z_m", _number("source.z_m", self.z_m, nonneg=True))


@dataclass(frozen=True)
class Weather:
    """Steady, known meteorology."""

    wind_speed_m_s: float = 4.0
    """Wind speed (m/s), > 0."""
    wind_direction_deg: float = 320.0
    """Direction the wind blows from, degrees clockwise from north (+y), in [0, 360)."""
    stability: int = 2
    """Pasquill-Gifford stability class 1-6 (A very unstable ... F very stable)."""
    background_ppm: float = 400.0
    """Background concentration (ppm)."""
    temperature_k: float = 298.15
    """Air temperature (K)."""
    pressure_pa: float = 101325.0
    """Air pressure (Pa)."""

    def __post_init__(self):
        object.__setattr__(self, "wind_speed_m_s", _number("weather.wind_speed_m_s",
                                                           self.wind_speed_m_s, positive=True))
        object.__setattr__(self, "wind_direction_deg", _number(
            "weather.wind_direction_deg", self.wind_direction_deg, lo=0, hi=360, hi_open=True))
        object.__setattr__(self, "stability", parse_stability(self.stability))
        object.__setattr__(self, "background_ppm", _number("weather.background_ppm",
                                                           self.background_ppm, nonneg=True))
        object.__setattr__(self, "temperature_k", _number("weather.temperature_k",
                                                          self.temperature_k, positive=True))
        object.__setattr__(self, "pressure_pa", _number("weather.pressure_pa", self.pressure_pa,
                                                        positive=True))


@dataclass(frozen=True)
class Gas:
    """The emitted gas."""

    name: str = "CO2"
    molar_mass_g_mol: float = 44.01
    """Molar mass (g/mol)."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            _fail("gas.name", self.name, "must be a non-empty string")
        object.__setattr__(self, "molar_mass_g_mol", _number("gas.molar_mass_g_mol",
                                                             self.molar_mass_g_mol, positive=True))


@dataclass(frozen=True)
class Sensor:
    """Concentration sensor; one observation is the mean of several readings at one place."""

    noise_sd_ppm: float = 30.0
    """Standard deviation of one reading's noise (ppm), > 0."""
    samples_per_observation: int = 12
    """Readings averaged into one observation."""
    sample_interval_s: float = 10.0
    """Time between readings (s); 10 s is 0.1 Hz."""

    def __post_init__(self):
        object.__setattr__(self, "noise_sd_ppm", _number("sensor.noise_sd_ppm",
                                                         self.noise_sd_ppm, positive=True))
        object.__setattr__(self, "samples_per_observation", _number(
            "sensor.samples_per_observation", self.samples_per_observation, integer=True, lo=1))
        object.__setattr__(self, "sample_interval_s", _number(
            "sensor.sample_interval_s", self.sample_interval_s, positive=True))

    @property
    def observation_sd_ppm(self) -> float:
        """Noise sd of one averaged observation (ppm): ``noise_sd / sqrt(samples)``."""
        return self.noise_sd_ppm / math.sqrt(self.samples_per_observation)

    @property
    def sampling_time_s(self) -> float:
        """Time spent at one observation location (s)."""
        return self.samples_per_observation * self.sample_interval_s


@dataclass(frozen=True)
class Prior:
    """Lognormal prior belief of the source flux (mg m^-2 s^-1).

    Give the geometric standard deviation, or in a file the ``mode`` instead of it
    (mode = median exp(-ln(gsd)^2)).
    """

    median: float = 100.0
    """Prior median flux (mg m^-2 s^-1), > 0."""
    geometric_sd: float = 3.0
    """Geometric standard deviation (> 1); the log-flux sd is ln(geometric_sd)."""

    def __post_init__(self):
        object.__setattr__(self, "median", _number("prior.median", self.median, positive=True))
        gsd = _number("prior.geometric_sd", self.geometric_sd, positive=True)
        if not gsd > 1:
            _fail("prior.geometric_sd", gsd, "must be > 1")
        object.__setattr__(self, "geometric_sd", gsd)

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
class Assimilation:
    """Iterative ensemble Kalman filter (ES-MDA) settings."""

    members: int = 100
    """Ensemble members, >= 2."""
    iterations: int = 4
    """ES-MDA iterations per observation, >= 1."""
    inflation: float | None = None
    """Observation-error inflation alpha of every iteration; default = iterations."""

    def __post_init__(self):
        object.__setattr__(self, "members", _number("assimilation.members", self.members,
                                                    integer=True, lo=2, hi=100000))
        object.__setattr__(self, "iterations", _number("assimilation.iterations",
                                                       self.iterations, integer=True, lo=1,
                                                       hi=1000))
        if self.inflation is not None:
            object.__setattr__(self, "inflation", _number("assimilation.inflation",
                                                          self.inflation, positive=True))

    @property
    def alpha(self) -> float:
        """Inflation used in every iteration."""
        return float(self.iterations) if self.inflation is None else self.inflation


@dataclass(frozen=True)
class Flight:
    """The drone's budget for one flight."""

    observations: int = 16
    """Observations per flight (battery budget): one at the start, then one after each move."""
    speed_m_s: float = 5.0
    """Transit speed between cells (m/s), used only for the arrival times of flight plans."""

    def __post_init__(self):
        object.__setattr__(self, "observations", _number("flight.observations",
                                                         self.observations, integer=True, lo=2,
                                                         hi=10000))
        object.__setattr__(self, "speed_m_s", _number("flight.speed_m_s", self.speed_m_s,
                                                      positive=True))

    @property
    def moves(self) -> int:
        """Moves per flight (observations - 1)."""
        return self.observations - 1


@dataclass(frozen=True)
class Training:
    """Synthetic training flights."""

    flux_min: float = 200.0
    """Lowest true flux drawn for a training flight (mg m^-2 s^-1)."""
    flux_max: float = 300.0
    """Highest true flux drawn for a training flight (mg m^-2 s^-1)."""

    def __post_init__(self):
        object.__setattr__(self, "flux_min", _number("training.flux_min", self.flux_min,
                                                     positive=True))
        object.__setattr__(self, "flux_max", _number("training.flux_max", self.flux_max,
                                                     positive=True))
        if self.flux_max < self.flux_min:
            _fail("training.flux_max", self.flux_max,
                  f"must be >= training.flux_min ({self.flux_min})")


@dataclass(frozen=True)
class Evaluation:
    """Defaults of evaluation and of ``fluxpilot field``."""

    flux: float = 250.0
    """True flux of evaluation flights (mg m^-2 s^-1)."""
    flights: int = 5000
    """Flights per evaluation."""

    def __post_init__(self):
        object.__setattr__(self, "flux", _number("evaluation.flux", self.flux, positive=True))
        object.__setattr__(self, "flights", _number("evaluation.flights", self.flights,
                                                    integer=True, lo=1))


@dataclass(frozen=True)
class Site:
    """Optional geographic origin: the lat/lon of the grid's (0, 0) m corner; x east, y north."""

    origin_lat_deg: float | None = None
    origin_lon_deg: float | None = None

    def __post_init__(self):
        if (self.origin_lat_deg is None) != (self.origin_lon_deg is None):
            key = "site.origin_lon_deg" if self.origin_lon_deg is None else "site.origin_lat_deg"
            _fail(key, None, "give both site.origin_lat_deg and site.origin_lon_deg, or neither")
        if self.origin_lat_deg is not None:
            object.__setattr__(self, "origin_lat_deg", _number(
                "site.origin_lat_deg", self.origin_lat_deg, lo=-89.9, hi=89.9))
            object.__setattr__(self, "origin_lon_deg", _number(
                "site.origin_lon_deg", self.origin_lon_deg, lo=-180, hi=180))

    @property
    def has_origin(self) -> bool:
        return self.origin_lat_deg is not None


def _default_starts() -> dict[str, tuple[int, int]]:
    return {"upwind": (0, 9), "crosswind": (0, 0), "downwind": (9, 0)}


_NAME_RE = re.compile(r"^[a-z][a-z0-9_-]*$")


@dataclass(frozen=True)
class Scenario:
    """Everything the experiment depends on. Build it with keywords or :func:`load_scenario`."""

    name: str = "paper"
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
        if not isinstance(self.name, str) or not self.name:
            _fail("name", self.name, "must be a non-empty string")
        g = self.grid
        if not g.contains(self.source.x_m, self.source.y_m):
            key = "source.x_m" if not 0 <= self.source.x_m < g.nx * g.cell_size_m else "source.y_m"
            _fail(key, getattr(self.source, key.split(".")[1]),
                  f"the source must lie inside the domain [0, {g.nx * g.cell_size_m:g}) x "
                  f"[0, {g.ny * g.cell_size_m:g}) m")
        starts = {}
        if not isinstance(self.starts, Mapping):
            _fail("starts", self.starts, "must be a table of name = [i, j]")
        for name, cell in self.starts.items():
            key = f"starts.{name}"
            if not isinstance(name, str) or not _NAME_RE.match(name):
                _fail(key, name, "a start name is lower-case letters, digits, '-' or '_'")
            if (not isinstance(cell, (list, tuple)) or len(cell) != 2
                    or any(isinstance(v, bool) or not isinstance(v, int) for v in cell)):
                _fail(key, cell, "must be a cell index [i, j] of two integers")
            i, j = cell
            if not (0 <= i < g.nx and 0 <= j < g.ny):
                _fail(key, list(cell), f"must be inside the grid: 0 <= i < {g.nx}, 0 <= j < {g.ny}")
            starts[name] = (int(i), int(j))
        object.__setattr__(self, "starts", starts)

    @property
    def source_cell(self) -> tuple[int, int]:
        """Index of the cell that contains the source."""
        return self.grid.cell_of(self.source.x_m, self.source.y_m)

    def replace(self, **changes) -> "Scenario":
        """A copy with whole sections replaced, e.g. ``s.replace(weather=Weather(...))``."""
        return replace(self, **changes)


PAPER = Scenario()
"""The built-in ``paper`` scenario (van Hove et al. 2023, conventions.md)."""

_SECTIONS = {f.name: f.type for f in fields(Scenario)}
_SECTION_TYPES = {
    "grid": Grid, "source": Source, "weather": Weather, "gas": Gas, "sensor": Sensor,
    "prior": Prior, "assimilation": Assimilation, "flight": Flight, "training": Training,
    "evaluation": Evaluation, "site": Site,
}


def _unknown(key: str, value, candidates) -> None:
    parts = key.rsplit(".", 1)
    near = difflib.get_close_matches(parts[-1], list(candidates), n=1, cutoff=0.6)
    hint = f"; did you mean '{(parts[0] + '.' if len(parts) > 1 else '') + near[0]}'?" if near else ""
    raise ScenarioError(key, value, "unknown key" + hint +
                        f" (allowed: {', '.join(sorted(candidates))})")


def scenario_from_mapping(data: Mapping[str, Any], base: Scenario = PAPER) -> Scenario:
    """Build a scenario from a nested mapping (as read from TOML) overriding ``base``.

    ``prior.mode`` may replace ``prior.geometric_sd``. Unknown keys are rejected with a
    did-you-mean suggestion.
    """
    if not isinstance(data, Mapping):
        raise ScenarioError("", data, "a scenario must be a table of tables")
    changes: dict[str, Any] = {}
    for section, value in data.items():
        if section not in _SECTIONS:
            _unknown(section, value, _SECTIONS)
        if section == "name":
            changes["name"] = value
            continue
        if section == "starts":
            if not isinstance(value, Mapping):
                _fail("starts", value, "must be a table of name = [i, j]")
            merged = dict(base.starts)
            merged.update({k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
            changes["starts"] = merged
            continue
        if not isinstance(value, Mapping):
            _fail(section, value, f"must be a table: write [{section}] and its keys below it")
        cls = _SECTION_TYPES[section]
        current = getattr(base, section)
        allowed = {f.name for f in fields(cls)}
        extra = {"mode"} if cls is Prior else set()
        kwargs = {f.name: getattr(current, f.name) for f in fields(cls)}
        for key, v in value.items():
            if key not in allowed | extra:
                _unknown(f"{section}.{key}", v, allowed | extra)
            kwargs[key] = v
        if cls is Prior and "mode" in value:
            if "geometric_sd" in value:
                _fail("prior.mode", value["mode"], "give prior.mode or prior.geometric_sd, not both")
            mode = _number("prior.mode", kwargs.pop("mode"), positive=True)
            median = _number("prior.median", kwargs["median"], positive=True)
            if not mode < median:
                _fail("prior.mode", mode, f"must be < prior.median ({median:g}) for a lognormal")
            kwargs["geometric_sd"] = math.exp(math.sqrt(math.log(median / mode)))
        changes[section] = cls(**kwargs)
    return replace(base, **changes)


def _locate(text: str, key: str) -> int | None:
    """Best-effort 1-based line of a dotted key in TOML text (None if not found)."""
    if not key:
        return None
    parts = key.split(".")
    table, name = (parts[0], parts[-1]) if len(parts) > 1 else ("", parts[0])
    current = ""
    header = re.compile(r"^\s*\[\s*([^\]\s]+)\s*\]")
    assign = re.compile(r"^\s*\"?([A-Za-z0-9_\-]+)\"?\s*=")
    for lineno, line in enumerate(text.splitlines(), start=1):
        m = header.match(line)
        if m:
            current = m.group(1)
            if not table and current == name:
                return lineno
            continue
        m = assign.match(line)
        if m and m.group(1) == name and current == table:
            return lineno
        if m and not table and current == "" and m.group(1) == name:
            return lineno
    if table:  # the whole table, e.g. a cross-field error
        for lineno, line in enumerate(text.splitlines(), start=1):
            m = header.match(line)
            if m and m.group(1) == table:
                return lineno
    return None


def load_scenario(path: str | os.PathLike | None) -> Scenario:
    """Load a scenario: ``None`` or ``"paper"`` gives :data:`PAPER`, otherwise a TOML file.

    Raises
    ------
    ScenarioError
        Unreadable file, bad TOML (with its line) or a bad key or value (with its line).
    """
    if path is None or str(path) == "paper":
        return PAPER
    p = Path(path)
    shown = str(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ScenarioError("", None, "scenario file not found", file=shown) from None
    except IsADirectoryError:
        raise ScenarioError("", None, "is a directory, not a scenario TOML file",
                            file=shown) from None
    except OSError as exc:
        raise ScenarioError("", None, f"cannot be read ({exc.strerror})", file=shown) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError("", None, f"is not UTF-8 text (byte {exc.start})",
                            file=shown) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"line (\d+)", msg)
        raise ScenarioError("", None, f"invalid TOML: {msg}", file=shown,
                            line=int(m.group(1)) if m else None) from None
    except RecursionError:  # tomllib recurses once per nested array or inline table
        raise ScenarioError("", None, "is nested too deeply", file=shown) from None
    try:
        return scenario_from_mapping(data)
    except ScenarioError as exc:
        raise exc.located(shown, _locate(text, exc.key)) from None
    except RecursionError:
        raise ScenarioError("", None, "is nested too deeply", file=shown) from None


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def scenario_to_toml(s: Scenario) -> str:
    """The fully resolved scenario as TOML text; :func:`load_scenario` reads it back equal.

    Examples
    --------
    >>> scenario_from_mapping(tomllib.loads(scenario_to_toml(PAPER))) == PAPER
    True
    """
    lines = ["# fluxpilot scenario (fully resolved)", f"name = {_toml_value(s.name)}", ""]
    for section in _SECTION_TYPES:
        obj = getattr(s, section)
        lines.append(f"[{section}]")
        for f in fields(obj):
            v = getattr(obj, f.name)
            if v is None:
                continue
            if section == "weather" and f.name == "stability":
                v = int(v)
            lines.append(f"{f.name} = {_toml_value(v)}")
        lines.append("")
    lines.append("[starts]")
    for name, cell in s.starts.items():
        lines.append(f"{name} = {_toml_value(list(cell))}")
    lines.append("")
    return "\n".join(lines)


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
    m = re.fullmatch(r"\s*(-?\d+)\s*,\s*(-?\d+)\s*", text)
    if m:
        i, j = int(m.group(1)), int(m.group(2))
        g = scenario.grid
        if not (0 <= i < g.nx and 0 <= j < g.ny):
            raise ScenarioError("--start", text, f"the cell must be inside the grid: "
                                f"0 <= X < {g.nx}, 0 <= Y < {g.ny}")
        return i, j
    names = ", ".join(scenario.starts)
    raise ScenarioError("--start", text, f"must be one of {names} or cell indices X,Y")
