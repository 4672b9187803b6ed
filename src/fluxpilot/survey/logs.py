"""Flight logs: the CSV of a drone's raw CO2 readings, read with full validation.

Format
------
UTF-8 text (a byte-order mark is allowed), comma-separated, one header row naming the
columns in any order, then one row per sensor reading in the order they were taken. Blank
lines are skipped. Column names are matched after stripping spaces and lower-casing.

============= ======== =======================================================================
column        unit     meaning
============= ======== =======================================================================
``x_m``       m        east of the grid's (0, 0) corner, ``0 <= x_m < nx * cell_size_m``
``y_m``       m        north of the grid's (0, 0) corner, ``0 <= y_m < ny * cell_size_m``
``z_m``       m        height above ground, ``0 <= z_m <= 1000``
``lat``       degrees  WGS84 latitude, instead of ``y_m``: needs the scenario's ``[site]`` origin
``lon``       degrees  WGS84 longitude, instead of ``x_m``
``alt_m``     m        height above ground, instead of ``z_m``
``co2_ppm``   ppm      the reading (background included), ``0 <= co2_ppm <= 100000``
``time``      s or ISO optional: seconds (any origin) or ISO 8601 (``2024-06-01T10:15:00Z``);
                       never decreasing; all rows in the same form
``sigma_ppm`` ppm      optional: noise sd of this reading, ``1e-6 <= sigma_ppm <= 100000``
============= ======== =======================================================================

Optional wind measured at each reading, both or neither: ``wind_speed_m_s`` (m/s, 0 to 50)
and ``wind_direction_deg`` (degrees clockwise that the wind blows from, 0 to 360): from the
grid's +y axis in a log in grid metres, from true north in one in ``lat``/``lon`` (turned
into the grid's frame when the grid is turned, ``rotation_deg``). The inference computes the
plume under it (below).

Optional air state at each reading, either or both: ``temperature_c`` (degrees C, -80 to 60)
and ``pressure_hpa`` (hPa, 300 to 1100). A plume's g m^-3 is a mole fraction in ppm that
scales with ``T / p`` (the ideal gas), so each reading's footprint is the scenario's (at
``weather.temperature_k`` and ``weather.pressure_pa``) times ``(T / T_s) (p_s / p)``: at
2,000 m (795 hPa, 12 C) it is 22% larger than at sea level, a bias the flux would otherwise
take whole.

Positions are given either as ``x_m, y_m, z_m`` or as ``lat, lon, alt_m``, not both. Every
cell must hold a finite number (no ``nan``, ``inf`` or empty cell). The concentration bound
of 100,000 ppm (10 % CO2, :data:`MAX_PPM`) is far above what a plume a few metres off the
ground can give and catches CO2 logged in the wrong unit (ppb for ppm, say); ppb of a gas
of a small background (CH4's 1.9 ppm) pass it, and ``infer`` warns of them instead.

Projection. Latitude and longitude are turned into grid metres by a local equirectangular
projection about the site origin ``(lat0, lon0)``, the grid's (0, 0) corner::

    x = N cos(lat0) (lon - lon0) pi / 180      # east
    y = M (lat - lat0) pi / 180                # north

with ``N`` and ``M`` the WGS84 radii of curvature at ``lat0``; over 2 km from the origin its
distances are within 0.03 % of the ellipsoid's geodesics (:mod:`fluxpilot.survey.geo`). A grid
turned against north when the flight was planned (``rotation_deg``) is turned the same way
(:mod:`fluxpilot.survey.geo`).

Waypoints. Consecutive readings in the same grid cell are one visit of a waypoint; a visit
is cut into observations of at most ``sensor.samples_per_observation`` readings (12 in the
paper), so a drone that hovers for three observations gives three. A log with times that
reads at another rate than ``sensor.sample_interval_s`` is cut by the sensor's sampling time
instead: an observation holds the readings that time takes at the log's rate
(:func:`readings_per_observation`; 120 at 1 Hz for the paper's 120 s). A visit of under half
an observation's readings at its hover point (:attr:`Observations.held`) that the drone
left (readings logged in transit between waypoints), or the tail of a visit after its full
observations (the readings a drone logs before it leaves), stays an observation for the
inference, but the flight does not count it among its observations
(:meth:`Observations.flight_observations`). An observation is the inverse-variance
weighted mean of its readings, with sd ``sensor_sd / sqrt(n)`` when the log has no
``sigma_ppm`` (``1 / sqrt(sum 1 / sigma_i^2)`` when it has). Its footprint is the
same weighted mean of its readings' footprints, each the plume at the reading's own position
and height under the mean of the winds the log measured with the flight's readings (speed,
and the circular mean of direction; the scenario's wind when it measured none), floored at
:data:`CALM_WIND_M_S`: one wind for the whole flight where the scenario holds the wind
steady within a flight (``weather.direction_drift_deg = 0``, the default), each
observation's own mean where it lets the direction drift. The spread curves describe a plume averaged over
minutes, so an anemometer's gusts taken reading by reading would count the wind's
fluctuations twice, and one calm reading would decide the flux. A log read at the cell
centres and the flight altitude under the scenario's wind gets the cells' footprints of the
paper. Close to a ground-level source the point-source plume
diverges, so a reading there (a stray GPS or altitude fix, say) can decide the estimate:
:func:`group_readings` counts the readings that see a candidate source's plume over
:data:`NEAR_FIELD_RATIO` times more strongly than a waypoint (a cell centre at the flight
altitude) ever does, and the inference warns of them.

Every problem raises :class:`~fluxpilot.errors.InputFileError` naming the file, the line,
the column, the value and what is allowed. Logs are written atomically
(:func:`write_log`).

Other programs' logs (:mod:`fluxpilot.survey.formats`: GasFlux CSV, PX4 ULog) are checked
by the same code: :func:`parse_log` takes their column names (``columns``), ignores the
columns they do not name and quotes the file's own names in its messages.

"""

import csv
import difflib
import io
import math
import os
import re
import sys
from dataclasses import dataclass, field, fields, replace
from datetime import datetime
from pathlib import Path

import numpy as np

from fluxpilot.config.distributions import wrap_degrees
from fluxpilot.config.scenario import Scenario, check_scenario
from fluxpilot.config.stability import STABILITY_LETTERS
from fluxpilot.errors import InputFileError, printable
from fluxpilot.files import read_at_most, write_text
from fluxpilot.model.grid import cell_of, cell_runs
from fluxpilot.survey.geo import lonlat_to_local

__all__ = ["COLUMNS", "LOG_HINTS", "MAX_ALTITUDE_M", "MAX_LOG_BYTES", "MAX_LOG_SPAN_S",
           "MAX_PPM", "MAX_STEP_OBSERVATIONS", "MAX_VISIT_FLIGHTS", "HOVER_RADIUS_CELLS",
           "HOVER_RADIUS_MIN_M", "MAX_WIND_M_S", "MIN_READING_STEP_S",
           "MIN_SIGMA_PPM",
           "PAUSE_STEPS", "NEAR_FIELD_RATIO", "REPEAT_CHANCE", "GROUND_M", "JUMP_SPEED_RATIO",
           "FlightLog", "NearField", "Observations", "Repeats", "Strays",
           "drone_visits", "format_log", "group_readings", "no_stability_class", "parse_log",
           "ppm_decimals", "read_log", "readings_per_observation", "write_log"]

MAX_LOG_BYTES = 2**30
"""Largest flight log read, 1 GiB (a 10 Hz CSV of a day's flying is about 100 MiB; a ULog
of every topic a few hundred): ``/dev/zero`` or a sparse file had been read until the
memory ran out."""

MAX_PPM = 100_000.0
"""Highest concentration (ppm) a log may hold; 10 % by volume."""
MIN_SIGMA_PPM = 1e-6
"""Smallest noise sd (ppm) a reading may claim, 1 ppt: laser analysers of N2O and CH4 are
rated below 1 ppb (0.001 ppm, the CO2 sensors' floor, had refused them)."""
LOG_HINTS = {
    "fluxpilot": {"wind": "add the columns wind_speed_m_s and wind_direction_deg",
                  "height": ""},
    "gasflux": {"wind": "add GasFlux's columns windspeed and winddir (or name the log's with "
                        "[log] wind_speed_column and wind_dir_column)",
                "height": "a take-off point above the ground: [log] takeoff_height_m"},
    "ulog": {"wind": "log PX4's wind estimate (the topic wind, or the one [log] wind_topic "
                     "names)",
             "height": "heights are above the take-off point (home_position) unless "
                       "[log] ground_alt_m gives the ground's altitude"},
}
"""What a log of each format can add or change, for messages: its wind, its heights."""
MAX_ALTITUDE_M = 1000.0
"""Highest reading height above ground (m) a log may hold."""

MAX_WIND_M_S = 50.0
"""Highest wind speed (m/s) a log may hold; no survey drone flies in more."""

COLUMNS = ("x_m", "y_m", "z_m", "lat", "lon", "alt_m", "co2_ppm", "time", "sigma_ppm",
           "wind_speed_m_s", "wind_direction_deg", "temperature_c", "pressure_hpa")
"""Every column name a log may have."""
_METRES = ("x_m", "y_m", "z_m")
_DEGREES = ("lat", "lon", "alt_m")
_WIND = ("wind_speed_m_s", "wind_direction_deg")
_AIR = {"temperature_c": (-80.0, 60.0, "degrees C"), "pressure_hpa": (300.0, 1100.0, "hPa")}


CALM_WIND_M_S = 0.1
"""The wind a calm observation is given for its plume (m/s): the scenario's lowest wind speed."""
WIND_TURN_DEG = 15.0
"""How far (degrees) a full observation's measured mean wind direction may lie from the one
mean wind a steady-wind scenario computes the whole log's plume under before the inference
(:mod:`fluxpilot.survey.infer`) warns: a few plume widths at class D (its sigma_y / x is
0.08 rad, 4.6 degrees), where the plume falls on other cells; in the paper's class B (0.19
rad, 11 degrees) about 1.4."""


@dataclass(frozen=True)
class FlightLog:
    """Raw readings of one flight, in the order they were taken; all arrays shape (readings,).

    Attributes
    ----------
    x_m, y_m, z_m : ndarray
        Position of each reading in grid metres (x east, y north of the grid's (0, 0)
        corner; z above ground).
    co2_ppm : ndarray
        Readings (ppm, background included).
    time_s : ndarray or None
        Time of each reading (s, from any origin; ISO times are counted from the first).
    sigma_ppm : ndarray or None
        Noise sd of each reading (ppm); ``None``: the scenario's sensor noise.
    line : ndarray of int or None
        1-based line of each reading in its file (for messages).
    name : str
        The file the log came from, for messages.
    wind_speed_m_s, wind_direction_deg : ndarray or None
        Wind measured at each reading, when the log has it: speed (m/s) and the direction
        it blows from (degrees clockwise from the grid's +y axis, north when the grid is not
        turned); the footprints are computed under it.
    temperature_c, pressure_hpa : ndarray or None
        Air temperature (degrees C) and pressure (hPa) at each reading, when the log has
        them: the plume's g m^-3 become ppm at them, not at the scenario's.
    line_name : str
        What ``line`` counts, for messages: ``"line"`` (of a CSV file), or a ULog's gas
        topic and ``"sample"`` (``"sensor_gas sample"``).
    log_format : str
        The file's format (``"fluxpilot"``, ``"gasflux"``, ``"ulog"``: :data:`LOG_HINTS`), for
        messages that say what to add to it.
    geographic : bool
        Whether the file gave the positions as ``lat``/``lon`` (turned into grid metres by
        the site origin and rotation), not as ``x_m``/``y_m``.
    left_out : (int, int)
        Readings the file holds off the grid before its first reading on it and after its
        last (the flight to and from the launch point), which the reader left out where
        told to (``trim_off_grid``).
    cut_line : int or None
        The file's last line, left out for having no line end: a log still being written
        (``next`` reads one in flight) or copied part-way ends in a line cut short, whose
        last number may be cut (608.8192 read as 60).
    unfixed : (int, int)
        A ULog's gas samples more than ``max_fix_gap_s`` before its first position fix and
        after its last, and not on the ground as far as its land detector tells, which the
        reader left out for having no position (a GPS lost for the end of a flight).
    dead_reckoned : tuple of int
        The :attr:`line` of each reading a ULog placed by a position its estimator marked
        dead-reckoned (``dead_reckoning``: no GPS or other aid, so drifting), in order.
    """

    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray
    co2_ppm: np.ndarray
    time_s: np.ndarray | None = None
    sigma_ppm: np.ndarray | None = None
    line: np.ndarray | None = None
    name: str = "<flight log>"
    wind_speed_m_s: np.ndarray | None = None
    wind_direction_deg: np.ndarray | None = None
    temperature_c: np.ndarray | None = None
    pressure_hpa: np.ndarray | None = None
    line_name: str = "line"
    log_format: str = "fluxpilot"
    geographic: bool = False
    left_out: tuple[int, int] = (0, 0)
    cut_line: int | None = None
    unfixed: tuple[int, int] = (0, 0)
    dead_reckoned: tuple[int, ...] = ()

    def __post_init__(self):
        # the readers check every cell with its line; a log built in code gets the same
        # rules here (a nan position had become cell -9223372036854775808 and the prior)
        n = None
        for name in ("co2_ppm", "x_m", "y_m", "z_m", "time_s", "sigma_ppm", "wind_speed_m_s",
                     "wind_direction_deg", "temperature_c", "pressure_hpa"):
            v = getattr(self, name)
            if v is None:
                continue
            a = np.asarray(v, dtype=float)
            if n is None and a.ndim != 1:
                raise ValueError(f"FlightLog.{name} must be shaped (readings,), got shape "
                                 f"{a.shape}")
            n = a.size if n is None else n
            if a.ndim != 1 or a.size != n:
                raise ValueError(f"FlightLog.{name} must be shaped (readings,) like co2_ppm "
                                 f"({n}), got shape {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"FlightLog.{name} must be finite (reading "
                                 f"{int(np.flatnonzero(~np.isfinite(a))[0]) + 1} is not)")
            object.__setattr__(self, name, a)
        for name, ok, what in (("co2_ppm", lambda a: a >= 0, ">= 0 (ppm)"),
                               ("sigma_ppm", lambda a: a > 0, "> 0 (ppm)"),
                               ("wind_speed_m_s", lambda a: a >= 0, ">= 0 (m/s)")):
            a = getattr(self, name)
            if a is not None and not np.all(ok(a)):
                raise ValueError(f"FlightLog.{name} must be {what}: reading "
                                 f"{int(np.flatnonzero(~ok(a))[0]) + 1} is {float(a[~ok(a)][0]):g}")
        # the readers' ranges of the air: a pressure in Pa given as hPa had made the flux
        # 100 times too high, a temperature in K as degrees C 1.9 times too low
        for name, (lo, hi, unit) in _AIR.items():
            a = getattr(self, name)
            bad = None if a is None else np.flatnonzero((a < lo) | (a > hi))
            if bad is not None and bad.size:
                raise ValueError(f"FlightLog.{name} must be the {_MEANING[name]} in {unit}, "
                                 f"{lo:g} to {hi:g}: reading {int(bad[0]) + 1} is "
                                 f"{float(a[bad[0]]):g}")
        if (self.wind_speed_m_s is None) != (self.wind_direction_deg is None):
            # a speed alone had failed deep in group_readings, a direction alone been dropped
            raise ValueError("FlightLog.wind_speed_m_s and wind_direction_deg go together: "
                             "give both (the measured wind) or neither (the scenario's)")

    def __len__(self) -> int:
        return int(self.co2_ppm.size)

    def describe_left_out(self) -> str | None:
        """The readings left out at the log's ends, in words for a warning: those off the
        grid (:attr:`left_out`), a last line without a line end (:attr:`cut_line`) and
        samples without a position fix (:attr:`unfixed`); and those kept at a dead-reckoned
        position (:attr:`dead_reckoned`); ``None`` where there were none."""
        said = []
        if self.cut_line is not None:
            said.append(f"{self.name}, line {self.cut_line}: has no line end, as a line still "
                        "being written has, so its reading is left out (its last number may "
                        "be cut short); if the line is whole, end the file with a line break")
        before, after = self.left_out
        if before or after:
            on = ((f"{self.line_name} {int(self.line[0])}",
                   f"{self.line_name} {int(self.line[-1])}")
                  if self.line is not None else ("the first reading kept", "the last"))
            parts = ([f"{before} before {on[0]} (the first on the grid)"] if before else []) \
                + ([f"{after} after {on[1]} (the last)"] if after else [])
            n = before + after
            said.append(f"{self.name}: {n} reading{'s' if n > 1 else ''} off the grid "
                        f"{'are' if n > 1 else 'is'} left out as the "
                        f"flight to and from the launch point: {' and '.join(parts)}")
        before, after = self.unfixed
        if before or after:
            # a GPS lost for the flight's end had cut it short without a word: `next` put
            # the drone at its last fix's cell, and `infer` averaged 9 observations of 16.
            # Counted from the fixes, not the readings kept, which may be trimmed off the grid
            parts = ([f"{before} before the first fix"] if before else []) + \
                ([f"{after} after the last" if before else f"{after} after the last fix"]
                 if after else [])
            n = before + after
            said.append(f"{self.name}: {n} {self.line_name}{'s' if n > 1 else ''} "
                        f"{'lie' if n > 1 else 'lies'} further than max_fix_gap_s outside the "
                        f"position fixes, not on the ground as far as the log tells, and "
                        f"{'are' if n > 1 else 'is'} left out for want of a position (a GPS "
                        f"lost?): {' and '.join(parts)}")
        if self.dead_reckoned:
            # a GPS lost mid-flight: the estimator dead-reckons for seconds before it marks
            # its positions invalid, and they drift meanwhile
            n = len(self.dead_reckoned)
            said.append(f"{self.name}: {n} reading{'s' if n > 1 else ''} "
                        f"({_stretches(self.dead_reckoned, self.line_name)}) "
                        f"{'are' if n > 1 else 'is'} placed by positions the flight "
                        "controller dead-reckoned (dead_reckoning: no GPS or other aid), "
                        "which drift: check where they were taken")
        return "; ".join(said) or None


def _stretches(lines, line_name: str) -> str:
    """Line numbers in words, consecutive ones as stretches: ``sensor_gas samples 14 to 16
    and 58`` (the first three stretches and a count of the rest where there are more)."""
    lines = [int(v) for v in lines]
    runs = [[lines[0], lines[0]]]
    for v in lines[1:]:
        if v == runs[-1][1] + 1:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    words = [f"{a} to {b}" if b > a else f"{a}" for a, b in runs]
    if len(words) > 4:
        words = words[:3] + [f"{len(words) - 3} more stretches"]
    said = words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]
    return f"{line_name}{'s' if len(lines) > 1 else ''} {said}"


PAUSE_STEPS = 3.0
"""Consecutive readings in one cell further apart than this many times their median step
are a pause or a dropout, left out of the log's rate (:func:`readings_per_observation`)."""

MAX_STEP_OBSERVATIONS = 2.0
"""A log whose readings in a cell are (median) over this many observations' time
(``sensor.sampling_time_s``) apart is refused: most likely its times are in milliseconds."""

MAX_VISIT_FLIGHTS = 2.0
"""A log whose readings in a cell are (median) over twice the sensor's
``sample_interval_s`` apart and whose longest visit of a cell (its pauses left out) lasts over
this many times the whole flight's observations (``flight.observations x
sensor.sampling_time_s``) is refused: most likely its times are a fast analyser's
milliseconds."""

HOVER_RADIUS_CELLS = 0.1
"""A visit's hover runs from its first reading within this many cell sizes (and
:data:`HOVER_RADIUS_MIN_M`) of its hover point (the median of the visit's positions) to its
last; the readings before and after were logged on the way into and out of the cell
(:attr:`Observations.held`): 10 m of the paper's 100 m cells, where a hovering drone's
position fix wanders a metre or two, and a drone at 5 m/s crosses in 2 s."""
HOVER_RADIUS_MIN_M = 5.0
"""The least hover radius (m): a satellite fix without correction wanders about 1.5 m (sd,
each axis) about a hover, which a tenth of a small cell would cut into transit readings (1
in 250 of such readings is further than 5 m)."""

MIN_READING_STEP_S = 0.01
"""A log whose readings in a cell are (median) under this many seconds apart (or under the
scenario's ``sensor.sample_interval_s`` where that is shorter), faster than any gas
analyser, is refused: most likely its times are in hours (or minutes, of an analyser faster
than 1.7 Hz)."""

MAX_LOG_SPAN_S = 2 * 86400.0
"""Longest span (s) of a log's times given in seconds: one flight spans hours, and times
in milliseconds (or microseconds) since any origin span weeks; such a log is refused."""

NEAR_FIELD_RATIO = 10.0
"""A reading whose footprint is over this many times the largest a waypoint (a cell centre
at the flight altitude, any whole-cell offset from the source) sees under the same wind is
in the plume's near field."""


@dataclass(frozen=True)
class NearField:
    """Readings in the near field of a candidate source (:func:`group_readings`).

    Close to a ground-level source the point-source plume diverges; a reading there, where
    no waypoint of the grid ever is, gets a footprint many times any cell's, and the few
    such readings then decide the estimate. Often it is a stray GPS or altitude fix.

    Attributes
    ----------
    readings : int
        How many readings are over :data:`NEAR_FIELD_RATIO`.
    ratio : float
        The largest footprint's multiple of the grid's largest.
    x_m, y_m, z_m : float
        Where that reading was (grid metres).
    line : int or None
        Its line in the log's file (None for a log made in code).
    line_name : str
        What ``line`` counts (:attr:`FlightLog.line_name`): ``"line"``, or a ULog's
        ``"TOPIC sample"``.
    flagged : dict of ndarray or None
        Every such reading's ``observation`` index, ``ratio``, ``x_m``, ``y_m``, ``z_m`` and
        ``line`` (-1 for none), shape (readings,): what :meth:`head` cuts.
    """

    readings: int
    ratio: float
    x_m: float
    y_m: float
    z_m: float
    line: int | None
    line_name: str = "line"
    flagged: dict | None = field(default=None, compare=False, repr=False)

    @classmethod
    def of(cls, flagged: dict, line_name: str = "line") -> "NearField | None":
        """The near field of the readings ``flagged`` (as the attribute); None if none."""
        if not flagged["ratio"].size:
            return None
        r = int(np.argmax(flagged["ratio"]))
        line = int(flagged["line"][r])
        return cls(readings=int(flagged["ratio"].size), ratio=float(flagged["ratio"][r]),
                   x_m=float(flagged["x_m"][r]), y_m=float(flagged["y_m"][r]),
                   z_m=float(flagged["z_m"][r]), line=None if line < 0 else line,
                   line_name=line_name, flagged=flagged)

    def head(self, n: int) -> "NearField | None":
        """The near field of the readings in the first ``n`` observations (None if none)."""
        if self.flagged is None:
            return self
        keep = self.flagged["observation"] < n
        return NearField.of({k: v[keep] for k, v in self.flagged.items()}, self.line_name)

    def describe(self) -> str:
        """The warning, in words."""
        where = f"{self.line_name} {self.line}, " if self.line is not None else ""
        one = self.readings == 1
        return (f"{self.readings} reading{'' if one else 's'} {'sees' if one else 'see'} a "
                f"candidate source's plume over {NEAR_FIELD_RATIO:g} times more strongly than "
                f"a waypoint at the flight altitude ever does ({'' if one else 'up to '}"
                f"{self.ratio:.3g} times, {where}at x = {self.x_m:.1f}, y = {self.y_m:.1f}, "
                f"z = {self.z_m:.1f} m): close to a ground-level source the point-source plume "
                f"diverges, so {'it decides' if one else 'they decide'} the estimate; check "
                f"{'its position' if one else 'their positions'} (a stray GPS or altitude "
                f"fix?) or leave {'it' if one else 'them'} out")


GROUND_M = 1.0
"""A reading logged under this height (m) above the ground, in a log whose readings above it
fly (median, or the scenario's ``grid.altitude_m`` where that is higher) at least 4 times as
high, was taken on the ground (before take-off, a landing, a battery swap) or has an
altitude fix that dropped out to 0 (:class:`Strays`)."""

JUMP_SPEED_RATIO = 2.0
"""A run of up to :data:`JUMP_RUN` readings whose positions lie away from the readings either
side of it, which lie together, and reached and left at over this many times the scenario's
``flight.speed_m_s`` (and over :data:`JUMP_MIN_CELLS` of a cell, at least
:data:`JUMP_MIN_M`), is a position fix that jumped: a GPS glitch, or a dropout written as a
position such as (0, 0) (:class:`Strays`)."""
JUMP_RUN = 3
"""The longest run of readings (consecutive) taken for one jump of the position fix."""
JUMP_MIN_CELLS = 0.25
"""A jump's least distance from the readings either side, in cells (:data:`JUMP_SPEED_RATIO`)."""
JUMP_MIN_M = 10.0
"""A jump's least distance (m): a fix without correction wanders about 1.5 m (sd, each axis),
which at 10 Hz moves faster than any drone."""
SENTINEL_SDS = 10.0
"""A reading of a value loggers write for a missing one (:func:`sentinel_values`) this many
sds (its noise sd, or its observation's spread where wider: 1.4826 times the median absolute
deviation) from the median of its observation's other readings is a sentinel
(:class:`Strays`). Only such values are tested: a plume's puffs and lognormal fluctuations
lie tens of sds from a hover's median too, and belong in its mean."""
SENTINEL_MIN_READINGS = 2
"""Other readings an observation needs for the median a sentinel is tested against."""
SENTINEL_INTEGERS = (32767.0, 65535.0)
"""The largest 16-bit integers, which loggers write for a missing value as they do nines."""


@dataclass(frozen=True)
class Strays:
    """Readings the flight's observations should not take as they are logged
    (:func:`group_readings`), of one of three kinds:

    ``"ground"``
        Readings under :data:`GROUND_M` above the ground in a log that flies at least 4
        times as high (its readings above it, median, or the scenario's
        ``grid.altitude_m`` where that is higher): a drone on the ground (before take-off,
        after a landing, during a battery swap) logs readings that would count as
        observations of the cell it stands in, so ``next`` counted a 5-minute swap as 3
        waypoints flown. They are kept in the inference (their footprints are computed at
        the heights they give) but are not hover readings (:attr:`Observations.held`): they
        count toward no observation of the flight's.
    ``"jump"``
        Runs of up to :data:`JUMP_RUN` readings that lie away from the readings either side
        of them, which lie together, at a speed no drone of the scenario flies
        (:data:`JUMP_SPEED_RATIO`): a GPS glitch, or a dropout written as (0, 0). Each
        reading's footprint is taken where the log says it was, so 6 such readings of 192,
        500 m off for one reading each, had moved a flux of 250 to 261 (90 % interval 256 to
        266) without a word. They are kept as logged; the warning names them.
    ``"sentinel"``
        Readings of a value loggers write for a missing one (four nines or more, 32767, 65535:
        :func:`sentinel_values`) over :data:`SENTINEL_SDS` sds from the median of their
        observation's other readings (at least :data:`SENTINEL_MIN_READINGS`). One 9999 ppm
        reading in a survey's only plume observation had put the source at the wrong cell
        with probability 0.999 and a flux of 619 for 250, the model fitting (one
        observation's mean can fit some cell). They are kept as logged; the warning names
        them.

    Attributes
    ----------
    kind : str
        ``"ground"``, ``"jump"`` or ``"sentinel"``.
    readings : int
        How many readings.
    lines : tuple of (int, int)
        The first and last line of each of the first few runs of consecutive lines they
        are on in the log's file (empty for a log made in code).
    size : float
        The flight's height (``"ground"``: the median of its readings above
        :data:`GROUND_M`, or the scenario's ``grid.altitude_m`` where that is higher), or
        the largest jump's distance from the readings either side (``"jump"``), m; the
        farthest sentinel's distance from its median in sds (``"sentinel"``).
    line_name : str
        What the lines count (:attr:`FlightLog.line_name`).
    flagged : dict of ndarray or None
        Each reading's ``observation`` index, ``line`` (-1 for none) and ``size`` (as the
        attribute, per reading), and for sentinels its ``ppm`` and the ``median_ppm`` of its
        observation's other readings: what :meth:`head` cuts.
    """

    kind: str
    readings: int
    lines: tuple
    size: float
    line_name: str = "line"
    flagged: dict | None = field(default=None, compare=False, repr=False)
    fastest_m_s: float = math.nan
    """The speed a jump is reached and left faster than (``"jump"``), m/s."""

    SHOWN = 4
    """Runs of lines a warning names."""

    @classmethod
    def of(cls, kind: str, flagged: dict, line_name: str = "line",
           fastest_m_s: float = math.nan) -> "Strays | None":
        """The strays ``flagged`` (as the attribute); None if none."""
        if not flagged["line"].size:
            return None
        at = flagged["line"][flagged["line"] >= 0]
        cut = np.flatnonzero(np.diff(at) != 1) + 1
        lines = tuple((int(r[0]), int(r[-1])) for r in np.split(at, cut)[:cls.SHOWN]
                      if r.size)
        size = (float(np.median(flagged["size"])) if kind == "ground"
                else float(np.max(flagged["size"])))
        return cls(kind=kind, readings=int(flagged["line"].size), lines=lines, size=size,
                   line_name=line_name, flagged=flagged, fastest_m_s=fastest_m_s)

    def head(self, n: int) -> "Strays | None":
        """The strays in the first ``n`` observations (None if none)."""
        if self.flagged is None:
            return self
        keep = self.flagged["observation"] < n
        return Strays.of(self.kind, {k: v[keep] for k, v in self.flagged.items()},
                         self.line_name, self.fastest_m_s)

    def describe(self) -> str:
        """The warning, in words."""
        one = self.readings == 1
        n = f"{self.readings} reading{'' if one else 's'}"
        where = ""
        if self.lines:
            shown = ", ".join(str(a) if a == b else f"{a} to {b}" for a, b in self.lines)
            more = self.readings - sum(b - a + 1 for a, b in self.lines)
            many = len(self.lines) > 1 or self.lines[0][0] != self.lines[0][1]
            where = (f" ({self.line_name}{'s' if many else ''} {shown}"
                     + (f" and {more} more" if more else "") + ")")
        if self.kind == "ground":
            return (f"{n}{where} {'was' if one else 'were'} logged under {GROUND_M:g} m above "
                    f"the ground, where the flight flies at about {self.size:.3g} m: a drone "
                    "on the ground (before take-off, a landing, a battery swap) or an altitude "
                    f"fix that dropped out to 0. {'It counts' if one else 'They count'} toward "
                    "none of the flight's observations, and the footprints are computed at the "
                    f"height{'' if one else 's'} given; leave {'it' if one else 'them'} out if "
                    "the drone was flying")
        if self.kind == "sentinel":
            top = int(np.argmax(self.flagged["size"]))
            ppm, median = self.flagged["ppm"][top], self.flagged["median_ppm"][top]
            whose = "its" if one else "the farthest one's"
            averages = ("The observation averages"
                        if np.unique(self.flagged["observation"]).size == 1
                        else "Their observations average")
            return (f"{n}{where} {'holds a value' if one else 'hold values'} that loggers "
                    f"write for a missing reading ({ppm:.6g} ppm, {self.size:.3g} sds from "
                    f"the median of {whose} observation's "
                    f"other readings, {median:.5g} ppm; an sd is the noise sd, or the "
                    f"observation's spread where wider). {averages} "
                    f"{'it' if one else 'them'} in, so {'it moves' if one else 'they move'} "
                    "the flux (and a survey's source cell): leave "
                    f"{'it' if one else 'them'} out where the logger wrote "
                    f"{'it' if one else 'them'} for a missing reading")
        return (f"{n}{where} {'lies' if one else 'lie'} up to {self.size:.3g} m from the "
                f"readings either side, which lie together, reached and left faster than "
                f"{self.fastest_m_s:.3g} m/s ({JUMP_SPEED_RATIO:g} times flight.speed_m_s): a GPS "
                "glitch, or a dropout written as a position such as (0, 0)? The footprints are "
                f"computed where the log says, so {'it moves' if one else 'they move'} the "
                f"flux: correct {'its position' if one else 'their positions'} or leave "
                f"{'it' if one else 'them'} out")


def _lines(log: "FlightLog") -> np.ndarray:
    """Each reading's line in its file (readings,) int64, -1 for a log made in code."""
    return (np.full(len(log), -1, dtype=np.int64) if log.line is None
            else np.asarray(log.line, dtype=np.int64))


def _strays(kind: str, flagged: np.ndarray, size, log: "FlightLog", obs: np.ndarray,
            fastest_m_s: float = math.nan, **more: np.ndarray) -> Strays | None:
    """:class:`Strays` of ``kind`` of the readings ``flagged`` (readings,) bool, in
    observations ``obs`` (readings,); ``size`` a float or (readings,); ``more`` further
    (readings,) arrays to keep of them (:attr:`Strays.flagged`)."""
    lines = _lines(log)
    size = np.broadcast_to(np.asarray(size, dtype=float), flagged.shape)
    return Strays.of(kind, {"observation": obs[flagged], "line": lines[flagged],
                            "size": size[flagged], **{k: v[flagged] for k, v in more.items()}},
                     log.line_name, fastest_m_s)


def _run_medians(v: np.ndarray, run: np.ndarray, start: np.ndarray,
                 count: np.ndarray) -> np.ndarray:
    """The median of ``v`` (readings,) over each run of ``run`` (nondecreasing: the
    readings' visits or observations), from the run's first reading ``start``: of its
    ``count`` smallest values, nan where ``count`` is 0 (values to pass over are given as
    nan, which sort after the others)."""
    s = v[np.lexsort((v, run))]
    lo, hi = start + np.maximum(count - 1, 0) // 2, start + count // 2
    return np.where(count > 0, 0.5 * (s[lo] + s[hi]), np.nan)


def sentinel_values(c) -> np.ndarray:
    """Whether each value (ppm) is one loggers write for a missing reading: four nines or
    more, at least two before the point (9999, 99999, 999.9, 99.99), or one of
    :data:`SENTINEL_INTEGERS`. Bool, the shape of ``c``. Not 999: an integer-ppm logger
    reads it in a plume now and then.

    Examples
    --------
    >>> sentinel_values([9999.0, 999.9, 99.99, 65535.0, 999.0, 9990.0, 1e4, 412.3]).tolist()
    [True, True, True, True, False, False, False, False]
    """
    c = np.asarray(c, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        # all nines: 10^a - 10^b with b <= 0 (9999 = 10^4 - 1, 999.9 = 10^3 - 0.1), a - b of
        # them
        a = np.ceil(np.log10(np.where(c > 0, c, 1.0)))
        gap = 10.0 ** a - c
        b = np.log10(gap)
        nines = ((c >= 99.0) & (gap > 0) & (gap <= 1.0 + 1e-9)
                 & (np.abs(b - np.round(b)) < 1e-6) & (a - np.round(b) >= 4))
    return nines | np.isin(c, SENTINEL_INTEGERS)


def _sentinels(c: np.ndarray, sd: np.ndarray, obs: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which readings (readings,) are sentinels (:class:`Strays`, ``"sentinel"``), each
    one's distance in sds from the median of its observation's other readings, and that
    median (ppm); 0 and nan for the others.

    ``c``: (readings,) ppm; ``sd``: their noise sds; ``obs``: each one's observation. Only
    the observations that hold a sentinel value are sorted."""
    n = c.size
    flagged, size, median = np.zeros(n, dtype=bool), np.zeros(n), np.full(n, np.nan)
    value = sentinel_values(c)
    if not value.any():
        return flagged, size, median
    rows = np.flatnonzero(np.isin(obs, obs[value]))       # those observations' readings
    _, g = np.unique(obs[rows], return_inverse=True)
    other = ~value[rows]
    count = np.bincount(g, weights=other).astype(np.int64)
    readings = np.bincount(g)
    start = np.cumsum(readings) - readings

    def medians(v):
        """Each observation's median of ``v`` over its other readings."""
        return _run_medians(np.where(other, v, np.nan), g, start, count)

    m = medians(c[rows])[g]
    dev = np.abs(c[rows] - m)
    spread = np.maximum(1.4826 * medians(dev)[g], sd[rows])
    with np.errstate(invalid="ignore"):
        far = dev / spread
    hit = value[rows] & (count[g] >= SENTINEL_MIN_READINGS) & (far > SENTINEL_SDS)
    flagged[rows], size[rows], median[rows] = hit, np.where(hit, far, 0.0), m
    return flagged, size, median


def _grounded(z: np.ndarray, altitude_m: float) -> tuple[np.ndarray, float]:
    """Which readings (readings,) of heights ``z`` (m) were logged on the ground
    (:class:`Strays`, ``"ground"``), and the flight's height (m): the median of those above
    :data:`GROUND_M`, or the scenario's ``altitude_m`` where that is higher (a log so far
    all before take-off, or the first readings of the climb: one at 2 m had switched the
    test off)."""
    up = z >= GROUND_M
    height = max(float(np.median(z[up])) if up.any() else 0.0, float(altitude_m))
    return (z < GROUND_M) & (height >= 4.0 * GROUND_M), height


def _jumps(log: "FlightLog", scenario: Scenario, per: int) -> tuple[np.ndarray, np.ndarray]:
    """Which readings (readings,) of ``log`` are a jump of the position fix (:class:`Strays`,
    ``"jump"``), and each one's least distance (m) from the readings either side of its run.

    Without times, readings are taken ``sensor.sample_interval_s`` apart. A run of half an
    observation's ``per`` readings or more is a hover, whatever its speed (a log without
    times of 3-reading observations on a diagonal path had been told its waypoints were
    GPS glitches)."""
    p = np.stack([log.x_m, log.y_m, log.z_m], axis=1)
    n = p.shape[0]
    t = (np.arange(n) * scenario.sensor.sample_interval_s if log.time_s is None
         else np.asarray(log.time_s, dtype=float))
    least = max(JUMP_MIN_CELLS * scenario.grid.cell_size_m, JUMP_MIN_M)
    fastest = JUMP_SPEED_RATIO * scenario.flight.speed_m_s
    jump = np.zeros(n, dtype=bool)
    size = np.zeros(n)
    for run in range(1, JUMP_RUN + 1):
        if n < run + 2 or 2 * run >= per:
            break
        m = n - run - 1                      # runs starting at readings 1 .. m
        a, b = p[:m], p[run + 1:]            # the readings before and after each run
        dist = np.full(m, np.inf)
        for k in range(run):
            r = p[1 + k:1 + k + m]
            dist = np.minimum(dist, np.minimum(np.linalg.norm(r - a, axis=1),
                                               np.linalg.norm(r - b, axis=1)))
        # reached and left: the step into the run, and out of it; a step of 0 s (one time
        # stamp) or less is as fast as any
        dt_in, dt_out = t[1:1 + m] - t[:m], t[run + 1:] - t[run:run + m]
        with np.errstate(divide="ignore", invalid="ignore"):
            v_in = np.where(dt_in > 0, np.linalg.norm(p[1:1 + m] - a, axis=1) / dt_in, np.inf)
            v_out = np.where(dt_out > 0, np.linalg.norm(b - p[run:run + m], axis=1) / dt_out,
                             np.inf)
        hit = ((dist > least) & (np.linalg.norm(a - b, axis=1) < 0.5 * dist)
               & (v_in > fastest) & (v_out > fastest))
        for k in range(run):
            jump[1 + k:1 + k + m] |= hit
            size[1 + k:1 + k + m] = np.maximum(size[1 + k:1 + k + m], np.where(hit, dist, 0.0))
    return jump, size


REPEAT_CHANCE = 1e-6
"""Readings that repeat the one before them exactly are warned of (:class:`Repeats`) where
the chance of so many repeats in a run, for new readings of the log's noise at its
resolution, times the log's readings, is below this."""


@dataclass(frozen=True)
class Repeats:
    """Readings that repeat the reading before them exactly, in runs too long for a sensor's
    new readings (:func:`group_readings`).

    A reading of noise sd ``sd`` written at a resolution of ``q`` ppm equals the one before
    it with a chance of at most ``q / (sd sqrt(2 pi))`` (the largest probability of a bin of
    a normal density; a plume only spreads the readings further), so ``r`` readings in a row
    at most that to the power ``r - 1``. A run whose chance, times the log's readings, is
    below :data:`REPEAT_CHANCE` is a sensor that stopped updating; so are more repeats in all
    than that chance allows (binomially, at the largest chance of a repeat): a logger faster
    than its sensor, or rows written twice: the noise model counts each as a new reading, so
    the interval comes out too narrow (and a stuck value biases the flux). The noise is the
    stated one, or the readings' own scatter within their observations where that is less (a
    stated sd above the sensor's would make its chance repeats look stuck). The resolution
    is the smallest gap between the log's distinct readings (at least the true one, which
    keeps the test conservative); a log of fewer than two distinct readings is not tested.
    Readings of exactly 0 ppm are a floor, warned of on their own.

    Attributes
    ----------
    readings : int
        How many readings repeat the one before them within such runs.
    run : int
        Readings in the longest such run (its first included).
    value : float
        Their reading (ppm).
    first_line, last_line : int or None
        The longest run's lines in the log's file (None for a log made in code).
    resolution_ppm, sd_ppm : float
        The log's resolution and the run's noise sd, for the warning.
    line_name : str
        What the lines count (:attr:`FlightLog.line_name`).
    flagged : dict of ndarray or None
        Each repeat's ``observation`` index, ``run`` (the index of its run's first reading),
        ``line`` (-1 for none), ``first_line`` (its run's) and ``value``: what :meth:`head`
        cuts.
    """

    readings: int
    run: int
    value: float
    first_line: int | None
    last_line: int | None
    resolution_ppm: float
    sd_ppm: float
    line_name: str = "line"
    flagged: dict | None = field(default=None, compare=False, repr=False)

    @classmethod
    def of(cls, flagged: dict, resolution_ppm: float, sd_ppm: float,
           line_name: str = "line") -> "Repeats | None":
        """The repeats ``flagged`` (as the attribute); None if none."""
        if not flagged["run"].size:
            return None
        runs, counts = np.unique(flagged["run"], return_counts=True)
        longest = runs[int(np.argmax(counts))]
        at = np.flatnonzero(flagged["run"] == longest)
        first, last = int(flagged["first_line"][at[0]]), int(flagged["line"][at[-1]])
        return cls(readings=int(flagged["run"].size), run=int(at.size) + 1,
                   value=float(flagged["value"][at[0]]),
                   first_line=None if first < 0 else first, last_line=None if last < 0 else last,
                   resolution_ppm=resolution_ppm, sd_ppm=sd_ppm, line_name=line_name,
                   flagged=flagged)

    def head(self, n: int) -> "Repeats | None":
        """The repeats in the first ``n`` observations (None if none)."""
        if self.flagged is None:
            return self
        keep = self.flagged["observation"] < n
        return Repeats.of({k: v[keep] for k, v in self.flagged.items()}, self.resolution_ppm,
                          self.sd_ppm, self.line_name)

    def describe(self) -> str:
        """The warning, in words."""
        where = (f", {self.line_name}s {self.first_line} to {self.last_line}"
                 if self.first_line is not None else "")
        return (f"{self.readings} readings repeat the reading before them exactly (the longest "
                f"run {self.run} readings of {self.value:.6g} ppm{where}): new readings of a "
                f"noise sd of {self.sd_ppm:.3g} ppm, written to {self.resolution_ppm:.3g} ppm "
                "or finer, all but never do. A sensor that stopped updating, a logger faster "
                "than its sensor or rows written twice repeat them, and the noise model counts "
                "each as a new reading: the interval comes out too narrow (a stuck value also "
                "biases the flux). Leave the repeats out, or log at the sensor's own rate")


def _repeats(log: "FlightLog", sd: np.ndarray, obs: np.ndarray) -> Repeats | None:
    """:class:`Repeats` of a log's readings (in the order logged), each of noise sd ``sd``
    (readings,) and in observation ``obs`` (readings,)."""
    from scipy import stats

    c = np.asarray(log.co2_ppm, dtype=float)
    distinct = np.unique(c)
    if distinct.size < 2:
        return None
    q = float(np.min(np.diff(distinct)))
    same = np.zeros(c.size, dtype=bool)
    same[1:] = (c[1:] == c[:-1]) & (c[1:] != 0.0)
    if not same.any():
        return None
    # each run's first reading: where a repeat follows a reading that is none
    start = np.flatnonzero(same & ~np.concatenate(([False], same[:-1]))) - 1
    run_of = np.maximum.accumulate(np.where(~same, np.arange(c.size), 0))
    # the readings' own scatter where it is below the stated noise: a noise sd set above a
    # sensor's (1 ppm for one of 0.3 written to 0.1 ppm, which repeats a tenth of its
    # readings) had called its repeats a stuck sensor. Successive readings of one
    # observation differ by sqrt(2) sd; the repeats themselves are left out of it
    step = np.diff(c)[obs[1:] == obs[:-1]]
    step = step[step != 0.0]
    if step.size >= 10:
        sd = np.minimum(sd, math.sqrt(float(np.mean(step * step)) / 2.0))
    # ln of the chance of each repeat under the noise model, summed over its run
    ln_p = np.log(np.minimum(1.0, q / (sd * math.sqrt(2.0 * math.pi))))
    ln_run = np.bincount(run_of[same], weights=ln_p[same], minlength=c.size)
    bad = ln_run[start] + math.log(c.size) < math.log(REPEAT_CHANCE)
    flagged = same & np.isin(run_of, start[bad])
    # short runs, too many of them: every row written twice is 1 repeat in 2 readings
    if stats.binom.sf(int(same.sum()) - 1, c.size - 1,
                      math.exp(float(ln_p.max()))) < REPEAT_CHANCE:
        flagged = same
    if not flagged.any():
        return None
    lines = _lines(log)
    runs = run_of[flagged]
    sd_run = float(np.median(sd[flagged]))
    return Repeats.of({"observation": obs[flagged], "run": runs, "line": lines[flagged],
                       "first_line": lines[runs], "value": c[flagged]}, q, sd_run,
                      log.line_name)


@dataclass(frozen=True)
class Observations:
    """Readings averaged per waypoint visit; all arrays shape (observations,).

    Attributes
    ----------
    cell : ndarray of int, shape (observations, 2)
        Grid cell ``(i, j)`` of each observation.
    obs_ppm : ndarray
        Observed concentration (ppm, background included): weighted mean of its readings.
    sd_ppm : ndarray
        Noise sd of each observation (ppm).
    footprint : ndarray
        Unit footprint of each observation (the weighted mean of its readings'): ppm above
        background per mg m^-2 s^-1 of the source, or of the first candidate cell.
    readings : ndarray of int
        Readings averaged into each observation.
    x_m, y_m, z_m : ndarray
        Mean position of each observation's readings (m).
    per_observation : int or None
        Readings of a full observation in this log (:func:`readings_per_observation`); None
        where not built by :func:`group_readings` (then the scenario's).
    """

    cell: np.ndarray
    obs_ppm: np.ndarray
    sd_ppm: np.ndarray
    footprint: np.ndarray
    readings: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray
    footprints: np.ndarray | None = None
    """(observations, classes x candidates): the footprint of every candidate source cell at
    each observation, for a source at an unknown cell, one block of columns per stability
    class the scenario allows (:func:`stability_classes`); ``footprint`` is its first column."""
    wind_speed_m_s: np.ndarray | None = None
    """Mean measured wind speed of each observation's readings (m/s), when the log has it."""
    wind_direction_deg: np.ndarray | None = None
    """Circular mean of the measured wind direction of each observation's readings."""
    near_field: NearField | None = None
    """The readings close enough to a candidate source to decide the estimate, if any."""
    plume_speed_m_s: np.ndarray | None = None
    """The wind speed the footprints were computed under (m/s, floored at
    :data:`CALM_WIND_M_S`), shape (observations,): the flight's mean measured wind, each
    observation's own where the scenario's direction drifts, the scenario's steady wind
    where the log has none (:func:`group_readings`). None where not built by it."""
    plume_direction_deg: np.ndarray | None = None
    """The from-direction (degrees) the footprints were computed under, as ``plume_speed_m_s``."""
    air_factor: np.ndarray | None = None
    """(observations,) the mean over each observation's readings of ppm per g m^-3 at their
    air over the scenario's, ``(T / T_s)(p_s / p)`` (:func:`_air_factor`; 1 where the log
    has neither column); None where not built by :func:`group_readings`."""
    per_observation: int | None = None
    held: np.ndarray | None = None
    """(observations,) int: the readings of each that were logged during its visit's hover
    (from the visit's first reading within :data:`HOVER_RADIUS_CELLS`, at least
    :data:`HOVER_RADIUS_MIN_M`, of its median position to its last: :func:`_at_hover`; and
    those that drifted across a cell edge and back, :func:`_drift_returned`), not on the
    way in or out: what makes an observation one of the flight's (:meth:`full`). None where
    not built by :func:`group_readings` (then ``readings``)."""
    zero_readings: int = 0
    """Readings of exactly 0 ppm: a sensor's (or ``simulate``'s) floor for negative ones,
    which raises the means the noise model takes as unclipped (:func:`group_readings`)."""
    zero_counts: np.ndarray | None = None
    """(observations,) how many of each observation's readings are exactly 0 ppm (they sum
    to ``zero_readings``). None where not built by :func:`group_readings`."""
    repeats: Repeats | None = None
    """Readings that repeat the one before them in runs too long for new readings."""
    grounded: Strays | None = None
    """Readings logged on the ground, which no observation counts among its hover readings
    (:class:`Strays`, ``"ground"``), if any."""
    jumps: Strays | None = None
    """Readings whose position fix jumped away and back (:class:`Strays`, ``"jump"``), if any."""
    sentinels: Strays | None = None
    """Readings of a value loggers write for a missing one, far from their observation's
    others (:class:`Strays`, ``"sentinel"``), if any."""
    scatter_chi2: np.ndarray | None = None
    """(observations,) the sum over each observation's readings of ((reading - the
    observation's mean) / the reading's sd)^2: where the noise model holds, a chi-square of
    ``readings - 1`` degrees of freedom, whatever the plume model (in clean air it measures
    the sensor's noise). None where not built by :func:`group_readings`."""
    lines: np.ndarray | None = None
    """(observations, 2) int: the first and last line of each observation's readings in the
    log's file (:attr:`line_name`; -1 for a log made in code). None where not built by
    :func:`group_readings`."""
    line_name: str = "line"
    """What the lines count (:attr:`FlightLog.line_name`)."""

    def __len__(self) -> int:
        return int(self.obs_ppm.size)

    @property
    def hover_readings(self) -> np.ndarray:
        """(observations,) int: :attr:`held`, or ``readings`` where the observations were
        not built by :func:`group_readings`."""
        return np.asarray(self.readings if self.held is None else self.held)

    def full(self, per: int | None = None) -> np.ndarray:
        """Which observations hold at least half a full one's hover readings, bool shape
        (observations,): ``2 held >= per`` (``per`` default ``per_observation``).

        A sensor that logs through the transits logs on the way into and out of a cell:
        those readings join the visit's first and last observations
        (:func:`group_readings` cuts a visit by its hover readings), but only readings at
        the hover point count (:attr:`held`). Cut and counted by all its readings, the way in
        had completed the first early, and the hover's end with the way out had made a
        second whenever the transit took half the hover's time (1 Hz, 30 s hovers, 20 s
        transits): ``next`` counted every waypoint twice and sent the drone home halfway.
        """
        per = per if per is not None else self.per_observation
        if per is None:
            raise ValueError("full needs per (readings of a full observation)")
        return 2 * self.hover_readings >= per

    def flight_observations(self, per: int | None = None) -> np.ndarray:
        """Which observations the flight counts among its own, bool shape (observations,).

        A visit's observations are cut from its first reading by its hover readings, so a
        short one (under half a full observation's hover readings, ``per``, default
        ``per_observation``: :meth:`full`) is a whole visit or a visit's tail. Before the
        last observation neither counts: a short visit is a pass between waypoints
        (readings logged in transit), a tail the readings a drone logs after its
        observation before it leaves. The last observation counts: it is the
        one being taken (whether a short tail there is the next observation begun or the
        drone leaving, only the policy can say: :func:`~fluxpilot.survey.plans.next_step`
        asks it), unless all its readings were logged on the ground after the flight's
        first observations (:attr:`grounded`: a landing, a battery swap). The inference
        keeps them all.

        Examples
        --------
        >>> from fluxpilot.config.scenario import PAPER
        >>> log = parse_log("x_m,y_m,z_m,co2_ppm\\n" + "150,950,10,400\\n" * 12 +
        ...                 "250,950,10,400\\n" + "350,950,10,400\\n" * 14, PAPER)
        >>> obs = group_readings(log, PAPER)
        >>> obs.readings.tolist(), obs.flight_observations().tolist()
        ([12, 1, 12, 2], [True, False, True, True])
        """
        if per is None and self.per_observation is None:
            raise ValueError("flight_observations needs per (readings of a full observation)")
        counted = self.full(per)
        if counted.size:
            # unless it was logged on the ground after the flight's first observations (a
            # landing away from the waypoints, a battery swap at home), which had been
            # counted as one more waypoint flown
            g = self.grounded
            on_ground = (g is not None and g.flagged is not None and counted[:-1].any()
                         and int(np.sum(g.flagged["observation"] == counted.size - 1))
                         == int(self.readings[-1]))
            counted[-1] = not on_ground
        return counted

    def head(self, n: int) -> "Observations":
        """The first ``n`` observations (the flight as it was after them)."""
        def cut(v):
            return v[:n] if isinstance(v, np.ndarray) else v
        out = {f.name: cut(getattr(self, f.name)) for f in fields(self)}
        # the readings' diagnostics of the observations kept, not the whole log's
        out["near_field"] = None if self.near_field is None else self.near_field.head(n)
        out["repeats"] = None if self.repeats is None else self.repeats.head(n)
        for name in ("grounded", "jumps", "sentinels"):
            v = getattr(self, name)
            out[name] = None if v is None else v.head(n)
        if self.zero_counts is not None:
            out["zero_readings"] = int(self.zero_counts[:n].sum())
        return replace(self, **out)

    def plume_wind(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Speed (m/s) and from-direction (degrees) per observation of the plume the
        footprints describe: ``plume_speed_m_s``, ``plume_direction_deg``; for observations
        built without them, the measured means (speed floored at :data:`CALM_WIND_M_S`);
        None when neither is known (then it was the scenario's steady wind)."""
        if self.plume_speed_m_s is not None and self.plume_direction_deg is not None:
            return (np.asarray(self.plume_speed_m_s, dtype=float),
                    np.asarray(self.plume_direction_deg, dtype=float))
        if self.wind_speed_m_s is not None and self.wind_direction_deg is not None:
            return (np.maximum(np.asarray(self.wind_speed_m_s, dtype=float), CALM_WIND_M_S),
                    wrap_degrees(np.asarray(self.wind_direction_deg, dtype=float)))
        return None


def _fail(name: str, line: int | None, column: str | None, value, allowed: str):
    where = name + (f", line {line}" if line is not None else "")
    what = f"{column} = {value!r} is not allowed: " if column is not None else ""
    raise InputFileError(f"{where}: {what}{allowed}")


_MEANING = {"x_m": "metres east", "y_m": "metres north", "z_m": "height above ground",
            "lat": "latitude", "lon": "longitude", "alt_m": "height above ground",
            "co2_ppm": "the gas reading in ppm", "time": "time", "sigma_ppm": "noise sd",
            "wind_speed_m_s": "wind speed", "wind_direction_deg": "wind direction",
            "temperature_c": "air temperature", "pressure_hpa": "air pressure"}


def _header(row: list[str], name: str, line: int,
            columns: dict[str, str] | None = None) -> list[str | None]:
    """Our name of each column of the header (``None``: a column of another program's log
    that ``columns`` does not name, ignored)."""
    cols = [c.strip().lower() for c in row]
    if columns is not None:
        return _mapped_header(cols, name, line, columns, shown=[c.strip() for c in row])
    allowed = ", ".join(COLUMNS)
    for n, col in enumerate(cols, start=1):
        if not col:
            _fail(name, line, None, None, f"column {n} of the header has no name "
                  f"(allowed columns: {allowed})" + (
                      "; a comma at the end of the header line makes an empty last column: "
                      "remove it" if n == len(cols) else ""))
        if col not in COLUMNS:
            near = difflib.get_close_matches(col, COLUMNS, n=1, cutoff=0.6)
            hint = _separator_hint(cols) or (f"; did you mean '{near[0]}'?" if near else "")
            _fail(name, line, "column", row[n - 1].strip(),
                  f"unknown column{hint} (allowed: {allowed})")
        if cols.count(col) > 1:
            _fail(name, line, "column", col, "appears twice in the header")
    has_m = [c for c in _METRES if c in cols]
    has_d = [c for c in _DEGREES if c in cols]
    if has_m and has_d:
        _fail(name, line, None, None, f"the header has both {', '.join(has_m)} and "
              f"{', '.join(has_d)}: give positions as x_m, y_m, z_m or as lat, lon, alt_m")
    needed = list(_DEGREES if has_d else _METRES) + ["co2_ppm"]
    missing = [c for c in needed if c not in cols]
    if missing:
        _fail(name, line, None, None, f"missing column{'s' if len(missing) > 1 else ''} "
              f"{', '.join(missing)}; a log needs co2_ppm and x_m, y_m, z_m (or lat, lon, "
              f"alt_m), and may have time, sigma_ppm, wind_speed_m_s and wind_direction_deg, "
              f"temperature_c and pressure_hpa "
              f"(header: {', '.join(cols)})")
    _wind_pair(cols, name, line, {})
    return cols


def _separator_hint(cols: list[str]) -> str:
    """A hint for a header that is one cell holding semicolons or tabs ("" otherwise)."""
    if len(cols) == 1:
        for sep, what in ((";", "semicolons"), ("\t", "tabs")):
            if sep in cols[0]:
                return (f"; the header looks separated by {what}: a log is comma-separated "
                        "(CSV), so save it with commas")
    return ""


def _mapped_header(cols: list[str], name: str, line: int, columns: dict[str, str],
                   shown: list[str] | None = None) -> list[str | None]:
    """As :func:`_header` where ``columns`` maps our names to the log's (lower-cased
    ``cols``; ``shown``: the header as the file writes it, for the messages)."""
    theirs = {ours: col.strip().lower() for ours, col in columns.items()}
    ours_of = {col: ours for ours, col in theirs.items()}
    if len(ours_of) < len(theirs):     # two of ours in one column: the other read as missing
        col = next(c for c in theirs.values() if list(theirs.values()).count(c) > 1)
        both = [ours for ours, c in theirs.items() if c == col]
        _fail(name, line, None, None, f"the column {col} is named for both "
              f"{_MEANING.get(both[0], both[0])} and {_MEANING.get(both[1], both[1])}: name "
              "each of them its own column with the [log] table or the command's options")
    mapped = [ours_of.get(c) for c in cols]
    for col in cols:                   # the first repeated column, in the header's order
        if col in ours_of and cols.count(col) > 1:
            _fail(name, line, "column", col, "appears twice in the header")
    degrees = any(c in mapped for c in _DEGREES) or not any(c in mapped for c in _METRES)
    needed = list(_DEGREES if degrees else _METRES) + ["co2_ppm"]
    missing = [c for c in needed if c not in mapped]
    if missing:
        what = ", ".join(f"{columns.get(c, c)} ({_MEANING[c]})" for c in missing)
        # a column of our own name is read only where the mapping names it too
        own = [c for c in missing if c not in columns and c in cols]
        hint = ("; with a column mapping only the columns it names are read: map "
                + ", ".join(f"{c} = \"{c}\"" for c in own) + " too") if own else ""
        _fail(name, line, None, None, f"missing column{'s' if len(missing) > 1 else ''} "
              f"{what} (header: {', '.join(shown or cols)}){hint}; "
              + (_separator_hint(cols)[2:] or "name the columns with the [log] table or the "
                 "command's options (columns= in Python)"))
    _wind_pair(mapped, name, line, columns)
    return mapped


def _wind_pair(cols, name: str, line: int, columns: dict[str, str]) -> None:
    has = [c for c in _WIND if c in cols]
    if len(has) == 1:
        other = next(c for c in _WIND if c not in has)
        _fail(name, line, None, None, f"the header has {columns.get(has[0], has[0])} but no "
              f"{columns.get(other, other)}: give the wind as both its speed and direction, "
              "or neither")


def _float(t: str) -> float:
    """``float(t)`` for a number as a CSV writes one: Python's float also reads ``1_5_0`` as
    150 and full-width or Arabic-Indic digits as ASCII ones, which a log's cell holding them
    is garbled, not a number (a ValueError)."""
    if "_" in t or not t.isascii():
        raise ValueError(t)
    return float(t)


def _number(text: str, name: str, line: int, column: str, lo: float, hi: float,
            allowed: str, above: str = "") -> float:
    """The number in one cell, within [lo, hi]; ``above`` is said after a value over ``hi``
    (a likely unit)."""
    t = text.strip()
    if not t:
        _fail(name, line, column, text, f"the cell is empty; expected {allowed}")
    try:
        v = _float(t)
    except ValueError:
        _fail(name, line, column, t, f"not a number; expected {allowed}"
              + _repeated_header(t, column))
    if not math.isfinite(v):
        _fail(name, line, column, t, f"must be finite; expected {allowed}")
    if v < lo or v > hi:
        _fail(name, line, column, t, f"out of range; expected {allowed}"
              + (above if v > hi else ""))
    return v


def _repeated_header(text: str, column: str) -> str:
    """The hint for a cell that holds its column's own name: a header line again, as where
    logs were joined end to end; or a cell that begins with a byte-order mark, as the first
    line of each joined file does (the header's hint had been missed for it)."""
    t = text.strip()
    if t.lstrip("\ufeff").lower() == column.strip().lower():
        return "; the line repeats the header (logs joined end to end?): remove it"
    return ("; the cell begins with a byte-order mark (U+FEFF), as a file's first line does "
            "(logs joined end to end?): remove it" if t.startswith("\ufeff") else "")


def _time(text: str, name: str, line: int, column: str = "time"
          ) -> tuple[str, float | datetime]:
    t = text.strip()
    allowed = "seconds (a finite number) or an ISO 8601 time such as 2024-06-01T10:15:00Z"
    if not t:
        _fail(name, line, column, text, f"the cell is empty; expected {allowed}")
    try:
        v = _float(t)
    except ValueError:
        pass
    else:
        if not math.isfinite(v):
            _fail(name, line, column, t, f"must be finite; expected {allowed}")
        return "seconds", v
    try:
        return "iso", datetime.fromisoformat(t)
    except ValueError:
        clock = re.fullmatch(r"\d{1,2}:\d{2}(:\d{2}(\.\d+)?)?", t)
        _fail(name, line, column, t, f"not a time; expected {allowed}"
              + ("; a time of day needs its date (2024-06-01T" + t + ")" if clock else "")
              + _repeated_header(t, column))


def parse_log(text: str, scenario: Scenario, *, name: str = "<flight log>",
              columns: dict[str, str] | None = None, rotation_deg: float = 0.0,
              height_offset_m: float = 0.0, log_format: str = "fluxpilot",
              trim_off_grid: bool = False) -> FlightLog:
    """Parse and validate the text of a flight log (see the module notes for the format).

    Parameters
    ----------
    text : str
        The whole log.
    scenario : Scenario
        Gives the domain and, for ``lat``/``lon`` columns, the site origin.
    name : str
        Shown in error messages (the file name).
    columns : dict of str to str, optional
        For another program's log: the file's name of each of our columns, e.g.
        ``{"lat": "latitude", "co2_ppm": "co2"}``. Columns it does not name are ignored,
        and messages quote the file's names. ``None``: our own format (every column known).
    rotation_deg : float
        Bearing of the grid's +y axis (degrees clockwise from north), for ``lat``/``lon``
        (:func:`~fluxpilot.survey.geo.lonlat_to_local`). The wind directions of such a log,
        from true north, are turned into the grid's frame with the positions.
    height_offset_m : float
        Added to every height the log gives (m): for heights above a take-off point that
        far above the ground. The sum must lie within 0 to :data:`MAX_ALTITUDE_M`.
    log_format : str
        The format ``text`` was read from, a key of :data:`LOG_HINTS`: messages say what
        that format's file can change (GasFlux's take-off height, a ULog's ground altitude).
    trim_off_grid : bool
        Leave out the readings off the grid before the first reading on it and after the
        last (the flight to and from a launch point off the grid; :attr:`FlightLog.left_out`
        counts them). Without it they are refused, as a reading off the grid between
        readings on it always is: a wrong rotation, origin or scenario grid puts readings
        off the grid too, and is better stopped than half used.

    Raises
    ------
    InputFileError
        Naming ``name``, the 1-based line, the column, the value and what is allowed.
    TypeError
        ``text`` is not a str (bytes: decode them) or ``scenario`` not a Scenario (a
        name: :func:`~fluxpilot.config.load_scenario`).

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> log = parse_log("x_m,y_m,z_m,co2_ppm\\n250,750,10,612.5\\n250,750,10,598.0\\n", PAPER)
    >>> len(log), float(log.co2_ppm.mean())
    (2, 605.25)
    """
    if not isinstance(text, str):
        raise TypeError(f"`text` must be the log's text (str), got {type(text).__name__}"
                        + ("; decode bytes first, e.g. data.decode('utf-8-sig')"
                           if isinstance(text, (bytes, bytearray)) else ""))
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}"
                        + ("; load a named one with fluxpilot.config.load_scenario"
                           if isinstance(scenario, str) else ""))
    if text.startswith("\ufeff"):
        text = text[1:]
    text, cut_line = _without_cut_line(text)
    g = scenario.grid
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    cols: list[str] | None = None
    header_line = 0
    rows: list[tuple[int, list[str]]] = []
    try:
        for row in reader:
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if cols is None:
                cols, header_line = _header(row, name, line, columns), line
                names = [c.strip() for c in row]
                continue
            if len(row) != len(cols):
                # A spreadsheet in a decimal-comma locale writes 611,8 for 611.8, which
                # splits each number in two: more cells than the header names, and no
                # decimal point anywhere.
                decimal = (not any("." in c for c in row)
                           and any(a.strip().lstrip("+-").isdigit() and b.strip().isdigit()
                                   for a, b in zip(row, row[1:])))
                _fail(name, line, None, None, f"the row has {len(row)} "
                      f"cell{'s' if len(row) != 1 else ''}, the header "
                      f"(line {header_line}) has {len(cols)}: {', '.join(names)}"
                      + ("; if the log writes decimal commas (611,8 for 611.8), save it "
                         "with decimal points" if len(row) > len(cols) and decimal else "")
                      + ("; a comment line is not part of a flight log: remove it"
                         if row[0].lstrip().startswith("#") else ""))
            rows.append((line, row))
    except csv.Error as exc:
        _fail(name, reader.line_num or None, None, None, f"not valid CSV ({exc})")
    if cols is None:
        _fail(name, None, None, None, ("standard input is empty" if name == "-" else
                                       "the file is empty")
              + "; a flight log needs a header row (e.g. x_m,y_m,z_m,co2_ppm) and one row "
              "per reading")
    if not rows:
        _fail(name, None, None, None, f"the log has a header (line {header_line}) but no "
              "readings" + (f": its one reading, line {cut_line}, has no line end, as a "
                            "line still being written has (end the file with a line break "
                            "if the line is whole)" if cut_line is not None else ""))
    degrees = "lat" in cols
    if degrees and not scenario.site.has_origin:
        lat_lon = ", ".join((columns or {}).get(c, c) for c in ("lat", "lon"))
        _fail(name, header_line, None, None, f"positions are given as {lat_lon} but the "
              f"scenario {scenario.name!r} has no site origin: add [site] origin_lat_deg and "
              "origin_lon_deg to the scenario file (or give --origin LAT,LON)"
              # only our own CSV can carry grid metres instead
              + (", or give x_m, y_m, z_m" if log_format == "fluxpilot" else ""))
    idx = {c: n for n, c in enumerate(cols) if c is not None}
    label = {c: (columns or {}).get(c, c) for c in COLUMNS}   # the file's names, for messages
    n = len(rows)
    a, b, z, c = (np.empty(n) for _ in range(4))
    sigma = np.empty(n) if "sigma_ppm" in idx else None
    wind = np.empty((2, n)) if "wind_speed_m_s" in idx else None
    air = {col: np.empty(n) for col in _AIR if col in idx}
    times: list = []
    kind = None
    lines = np.empty(n, dtype=np.int64)
    xmax, ymax = g.nx * g.cell_size_m, g.ny * g.cell_size_m
    heights = (f"a height above ground in m, 0 to {MAX_ALTITUDE_M:g}" if not height_offset_m else
               f"a height above the take-off point, which is {height_offset_m:g} m above the "
               f"ground, in m, {-height_offset_m:g} to {MAX_ALTITUDE_M - height_offset_m:g}")
    hints = LOG_HINTS.get(log_format, LOG_HINTS["fluxpilot"])
    if not height_offset_m and hints["height"]:
        heights += f" ({hints['height']})"
    for r, (line, row) in enumerate(rows):
        lines[r] = line
        if degrees:
            a[r] = _number(row[idx["lat"]], name, line, label["lat"], -90, 90,
                           "a latitude in degrees, -90 to 90")
            b[r] = _number(row[idx["lon"]], name, line, label["lon"], -180, 180,
                           "a longitude in degrees, -180 to 180")
            z[r] = height_offset_m + _number(row[idx["alt_m"]], name, line, label["alt_m"],
                                             -height_offset_m, MAX_ALTITUDE_M - height_offset_m,
                                             heights)
        else:
            a[r] = _number(row[idx["x_m"]], name, line, label["x_m"], -math.inf, math.inf,
                           f"metres along the grid's x axis from its (0, 0) corner (east "
                           f"on a grid not turned), 0 <= x_m < {xmax:g}")
            b[r] = _number(row[idx["y_m"]], name, line, label["y_m"], -math.inf, math.inf,
                           f"metres along the grid's y axis from its (0, 0) corner (north "
                           f"on a grid not turned), 0 <= y_m < {ymax:g}")
            z[r] = height_offset_m + _number(row[idx["z_m"]], name, line, label["z_m"],
                                             -height_offset_m, MAX_ALTITUDE_M - height_offset_m,
                                             heights)
        c[r] = _number(row[idx["co2_ppm"]], name, line, label["co2_ppm"], 0, MAX_PPM,
                       f"a concentration in ppm, 0 to {MAX_PPM:g}",
                       "; a reading in ppb is 1000 times its ppm: divide the column by 1000")
        if sigma is not None:
            sigma[r] = _number(row[idx["sigma_ppm"]], name, line, label["sigma_ppm"],
                               MIN_SIGMA_PPM, MAX_PPM,
                               f"a noise sd in ppm, {MIN_SIGMA_PPM:g} to {MAX_PPM:g}")
        if wind is not None:
            wind[0, r] = _number(row[idx["wind_speed_m_s"]], name, line,
                                 label["wind_speed_m_s"], 0, MAX_WIND_M_S,
                                 f"a wind speed in m/s, 0 to {MAX_WIND_M_S:g}")
            wind[1, r] = _number(row[idx["wind_direction_deg"]], name, line, label["wind_direction_deg"],
                                 0, 360, "the direction the wind blows from in degrees "
                                 "clockwise from north, 0 to 360")
        for col, v in air.items():
            lo, hi, unit = _AIR[col]
            v[r] = _number(row[idx[col]], name, line, label[col], lo, hi,
                           f"the {_MEANING[col]} in {unit}, {lo:g} to {hi:g}")
        if "time" in idx:
            k, t = _time(row[idx["time"]], name, line, label["time"])
            if kind is None:
                kind = k
            elif k != kind:
                _fail(name, line, label["time"], row[idx["time"]].strip(), f"the times before are "
                      f"{'ISO 8601' if kind == 'iso' else 'seconds'}: use one form for all rows")
            times.append(t)
    if degrees:
        x, y = lonlat_to_local(a, b, scenario.site, rotation_deg=rotation_deg)
        if wind is not None and rotation_deg:
            # a measured wind's direction is from true north; the plume model's is from the
            # grid's +y axis, which points at the bearing rotation_deg
            wind[1] = wrap_degrees(wind[1] - rotation_deg)
    else:
        x, y = a, b
    inside = (x >= 0) & (x < xmax) & (y >= 0) & (y < ymax)
    # the flight from the launch point to the grid and back: readings off the grid before
    # the first on it and after the last (a PX4 log has them wherever the drone was armed)
    first = int(np.argmax(inside))
    last = n - 1 - int(np.argmax(inside[::-1]))
    off = np.flatnonzero(~inside[first:last + 1]) + first if inside.any() else np.array([0])
    ends = inside.any() and not off.size and (first > 0 or last < n - 1)
    if ends and not trim_off_grid:
        off = np.array([0 if first > 0 else last + 1])
    if off.size:
        r = int(off[0])
        # a log in grid metres has no origin or rotation to get wrong
        check = ("the site's origin and rotation" if degrees else "the log's x_m and y_m")
        if not inside.any():
            why = ("; no reading of the log lies on the grid"
                   + (", so --trim-off-grid leaves none" if trim_off_grid else "")
                   + f" (a drone still on its way in has none yet): check {check} and the "
                   "scenario's grid")
        elif ends:
            sides = ([f"before line {int(lines[first])}, the first on it"] if first else []) + \
                    ([f"after line {int(lines[last])}, the last"] if last < n - 1 else [])
            why = (f"; the readings off the grid all come {' and '.join(sides)}, as the flight "
                   f"to and from a launch point off the grid would: check {check} and the "
                   "scenario's grid, and if that is what they are, leave them out with "
                   "--trim-off-grid")
        else:
            why = ("; readings off the grid are left out (--trim-off-grid) only before the "
                   "first reading on it and after the last (the flight to and from a launch "
                   f"point), and this one comes after line {int(lines[first])}, on the grid")
        if degrees:
            turned = f" (grid turned {rotation_deg:g} degrees)" if rotation_deg else ""
            _fail(name, int(lines[r]), f"{label['lat']}, {label['lon']}",
                  (float(a[r]), float(b[r])),
                  f"outside the domain: x = {x[r]:.1f} m and y = {y[r]:.1f} m from the site "
                  f"origin ({scenario.site.origin_lat_deg:g}, {scenario.site.origin_lon_deg:g})"
                  f"{turned}; expected 0 <= x < {xmax:g} and 0 <= y < {ymax:g} m" + why)
        col, hi = ("x_m", xmax) if not 0 <= x[r] < xmax else ("y_m", ymax)
        _fail(name, int(lines[r]), label[col], rows[r][1][idx[col]].strip(), f"outside the "
              f"domain; expected 0 <= {col} < {hi:g} (the grid is {g.nx} x {g.ny} cells of "
              f"{g.cell_size_m:g} m)" + why)
    keep = slice(first, last + 1)
    left_out = (first, n - 1 - last)
    x, y, z, c, lines = x[keep], y[keep], z[keep], c[keep], lines[keep]
    sigma = None if sigma is None else sigma[keep]
    wind = None if wind is None else wind[:, keep]
    air = {col: v[keep] for col, v in air.items()}
    rows, times = rows[keep], times[keep]
    time_s = None
    if times:
        if kind == "iso":
            aware = [t.tzinfo is not None and t.utcoffset() is not None for t in times]
            if any(aware) and not all(aware):
                r = aware.index(not aware[0])
                _fail(name, int(lines[r]), label["time"], rows[r][1][idx["time"]].strip(),
                      "some ISO times have a time zone and some do not: use one form")
            time_s = np.array([(t - times[0]).total_seconds() for t in times])
        else:
            time_s = np.array(times, dtype=float)
        back = np.flatnonzero(np.diff(time_s) < 0)
        if back.size:
            r = int(back[0]) + 1
            # times without a zone are one wall clock (no daylight saving): a clock set back
            # an hour in the flight reads as an hour back
            dst = (kind == "iso" and not any(aware)
                   and abs(time_s[r] - time_s[r - 1] + 3600.0) < 600.0)
            # seconds of the day start again at midnight
            midnight = (kind == "seconds" and time_s[r - 1] < 86400.0
                        and abs(time_s[r] - time_s[r - 1] + 86400.0) < 3600.0)
            _fail(name, int(lines[r]), label["time"], rows[r][1][idx["time"]].strip(),
                  f"earlier than the reading before it (line {int(lines[r - 1])}); rows must "
                  "be in the order the readings were taken"
                  + ("; ISO times without a time zone are read as one clock, so a local "
                     "clock set back an hour (the end of daylight saving) reads so: log UTC "
                     "times or times with their offset" if dst else "")
                  + ("; seconds of the day start again at midnight: add 86400 to the "
                     "readings after it, or log ISO times with their date" if midnight else ""))
        if kind == "seconds" and time_s[-1] - time_s[0] > MAX_LOG_SPAN_S:
            _fail(name, int(lines[-1]), label["time"], rows[-1][1][idx["time"]].strip(),
                  f"{(time_s[-1] - time_s[0]) / 86400:.3g} days after the first reading's "
                  f"time (line {int(lines[0])}), more than one flight spans: times are "
                  "read in seconds, so times in milliseconds must be divided by 1000 (and "
                  "microseconds by 1e6)")
    return FlightLog(x, y, z, c, time_s, sigma, lines, name,
                     None if wind is None else wind[0], None if wind is None else wind[1],
                     air.get("temperature_c"), air.get("pressure_hpa"), log_format=log_format,
                     geographic=degrees, left_out=left_out, cut_line=cut_line)


def _without_cut_line(text: str) -> tuple[str, int | None]:
    """``text`` without a last line that has no line end (after at least one that has),
    and that line's 1-based number (None when every line ends): a log read while it is
    written ends in a line cut short.

    >>> _without_cut_line("a,b\\n1,2\\n1,6"), _without_cut_line("a,b\\r\\n1,2\\r\\n")
    (('a,b\\n1,2\\n', 3), ('a,b\\r\\n1,2\\r\\n', None))
    """
    if not text or text[-1] in "\r\n":
        return text, None
    start = max(text.rfind("\n"), text.rfind("\r")) + 1
    if start == 0 or not text[start:].strip():
        return text, None
    head = text[:start]
    if head.count('"') % 2:
        return text, None       # that break is inside a quoted field: the record spans it
    # line breaks as csv counts them: \r\n, \n or \r
    breaks = head.count("\n") + head.count("\r") - head.count("\r\n")
    return head, breaks + 1


def read_log(path: str | os.PathLike, scenario: Scenario, *, trim_off_grid: bool = False
             ) -> FlightLog:
    """Read and validate a flight log file; see :func:`parse_log`.

    Raises
    ------
    InputFileError
        Missing, unreadable or not UTF-8, or any problem :func:`parse_log` finds.
    """
    return parse_log(_decode(_read_bytes(path), str(path)), scenario, name=str(path),
                     trim_off_grid=trim_off_grid)


def _read_bytes(path: str | os.PathLike) -> bytes:
    """The bytes of a log file (``-``: standard input); a missing or unreadable file is an
    :class:`InputFileError`."""
    p = Path(path)
    shown = printable(str(path))          # an ESC or a newline in a name reaches no terminal
    shown = shown if len(shown) <= 200 else shown[:180] + "..."
    if str(path) == "-":
        try:
            raw = read_at_most(sys.stdin.buffer, MAX_LOG_BYTES)
        except (OSError, AttributeError, ValueError) as exc:
            raise InputFileError(f"-: standard input cannot be read ({exc})") from None
        return _within_cap(raw, "standard input")
    try:
        # the name as given: Path drops a trailing slash, and "log.csv/" had been read
        with open(os.fspath(path), "rb") as fh:
            raw = read_at_most(fh, MAX_LOG_BYTES)
    except FileNotFoundError:
        raise InputFileError(f"{shown}: flight log not found") from None
    except IsADirectoryError:
        raise InputFileError(f"{shown}: is a directory, not a flight log CSV") from None
    except NotADirectoryError as exc:
        if str(path).endswith(os.sep):
            raise InputFileError(f"{shown}: ends with a slash, as a folder's name does, but "
                                 f"{printable(str(p))} is a file: give it without the slash"
                                 ) from None
        raise InputFileError(f"{shown}: cannot be read ({exc.strerror})") from None
    except OSError as exc:
        raise InputFileError(f"{shown}: cannot be read ({exc.strerror})") from None
    return _within_cap(raw, shown)


def _within_cap(raw: bytes | None, shown: str) -> bytes:
    """``raw``, unless :func:`~fluxpilot.files.read_at_most` found more than the cap."""
    if raw is None:
        cap = (f"{MAX_LOG_BYTES / 2**30:g} GiB" if MAX_LOG_BYTES >= 2**30
               else f"{MAX_LOG_BYTES:,} bytes")
        raise InputFileError(f"{shown}: is larger than {cap}, more than a flight log holds: "
                             "give one flight's log (split a longer one by time)")
    return raw


# the leading bytes of the archives and compressed files a log is often sent as: each has
# bytes that are not text (bzip2's "BZh" is followed by a level and its block magic), so none
# is a CSV log's own start
_PACKED = tuple((re.compile(magic, re.DOTALL), kind) for magic, kind in (
    (rb"\x1f\x8b", "a gzip-compressed file"), (rb"BZh[1-9]1AY&SY", "a bzip2-compressed file"),
    (rb"\xfd7zXZ\x00", "an xz-compressed file"), (rb"\x28\xb5\x2f\xfd", "a zstd-compressed file"),
    (rb"PK\x03\x04", "a zip archive"), (rb"7z\xbc\xaf\x27\x1c", "a 7-Zip archive")))


def _decode(raw: bytes, shown: str) -> str:
    """The UTF-8 text of a CSV log; other bytes or a NUL are an :class:`InputFileError`."""
    packed = next((kind for magic, kind in _PACKED if magic.match(raw)), None)
    if packed is not None:
        raise InputFileError(f"{shown}: is {packed}, not the CSV text of a flight log: "
                             "unpack it first and give the file inside")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise InputFileError(f"{shown}, line {line}: byte {raw[exc.start]:#04x} at offset "
                             f"{exc.start} is not UTF-8 text; a flight log is a UTF-8 CSV "
                             "file" + _utf16(raw)) from None
    if "\x00" in text:
        line = text[:text.index("\x00")].count("\n") + 1
        raise InputFileError(f"{shown}, line {line}: contains a NUL byte; a flight log is a "
                             "UTF-8 CSV text file" + _utf16(raw))
    return text


def _utf16(raw: bytes) -> str:
    """The hint for a file in UTF-16 (as Windows tools save "Unicode text"): its byte-order
    mark, or a NUL in every other byte of ASCII text."""
    head = raw[:200]
    text, odd = (head[0::2], head[1::2]) if head[:1] != b"\x00" else (head[1::2], head[0::2])
    # (a file of NUL bytes alone, zeroed or corrupt, is none)
    utf16 = (head[:2] in (b"\xff\xfe", b"\xfe\xff")
             or (len(head) >= 8 and odd.count(0) == len(odd) and text.count(0) == 0))
    return "; it looks like UTF-16 text: save it as UTF-8" if utf16 else ""


def group_readings(log: FlightLog, scenario: Scenario) -> Observations:
    """Average the readings of each waypoint visit into observations (module notes).

    Consecutive readings in the same grid cell form a visit, cut into observations of at
    most ``scenario.sensor.samples_per_observation`` readings at its hover point (the
    sensor's sampling time's worth where the log's times read at another rate:
    :func:`readings_per_observation`); those logged on the way in join the first, those on
    the way out the last (:attr:`Observations.held`).
    Weights are ``1 / sigma^2`` (equal without ``sigma_ppm``).

    Footprints are taken where the readings were: each reading's unit footprint is the plume
    at its own position and height, under the flight's mean measured wind (each
    observation's own where the scenario's direction drifts; the scenario's steady wind
    without one) with the scenario's stability class, and an observation's
    footprint is the same weighted mean of its readings' as its concentration is of theirs
    (so ``c = b + k phi + e`` holds for the mean exactly). For a known source that is one
    column; for an unknown one every candidate cell's (``footprints``). A simulated log,
    read at cell centres and the flight altitude, gets the cells' footprints.

    Returns
    -------
    Observations
        ``obs_ppm = sum w c / sum w`` and ``sd_ppm = 1 / sqrt(sum w)`` (``sensor_sd /
        sqrt(n)`` for equal sds); ``footprint`` their footprints' same mean;
        ``near_field`` the readings in a candidate source's near field (:class:`NearField`).

    Raises
    ------
    InputFileError
        The scenario's weather varies between flights, or its direction drifts within one,
        and the log measured no wind, or its stability varies (a log carries no stability
        class), or it has several sources.

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> log = parse_log("x_m,y_m,z_m,co2_ppm\\n" + "250,750,10,600\\n" * 12 +
    ...                 "350,750,10,410\\n", PAPER)
    >>> obs = group_readings(log, PAPER)
    >>> obs.cell.tolist(), obs.readings.tolist(), [round(float(s), 3) for s in obs.sd_ppm]
    ([[2, 7], [3, 7]], [12, 1], [8.66, 30.0])
    """
    check_scenario(scenario)
    if not isinstance(log, FlightLog):
        raise TypeError(f"`log` must be a FlightLog (read_log(PATH, scenario) reads one), got "
                        f"{type(log).__name__}")
    if scenario.source.count != 1:
        # the footprints below are one source's (or one candidate's); a second source's
        # plume would be credited to the first
        raise InputFileError(f"scenario {scenario.name!r} has "
                             f"{scenario.source.count_written()}: field logs are inferred for "
                             "one source "
                             "(known, or at one of the candidate cells); several sources are "
                             "inferred in Python by fluxpilot.inference (esmda_vector, the "
                             "exact posterior over cell pairs)")
    if len(log) == 0:      # the readers refuse an empty log; one built in code here
        raise InputFileError(f"{log.name}: no readings: a flight log needs at least one")
    g = scenario.grid
    W, H = g.extent_m
    off = np.flatnonzero((log.x_m < 0) | (log.x_m >= W) | (log.y_m < 0) | (log.y_m >= H)
                         | (log.z_m < 0))
    if off.size:    # the readers refuse these with their line; a log built in code here
        i = int(off[0])
        where = f"{log.line_name} {int(log.line[i])}" if log.line is not None else \
            f"reading {i + 1}"
        raise InputFileError(f"{log.name}, {where}: x = {log.x_m[i]:g}, y = {log.y_m[i]:g}, "
                             f"z = {log.z_m[i]:g} m is outside the domain (0 <= x < {W:g}, "
                             f"0 <= y < {H:g} m, z >= 0 above the ground)")
    # the log's rate from where it was logged: shifted by a lag, a transit's first readings
    # fall back into the cell before, whose visit then spans the transit's gap (12 readings
    # of 120 s had been read as 10)
    lagged = bool(scenario.sensor.inlet_lag_s)
    per = readings_per_observation(log, scenario) if lagged else None
    raw = log
    log = shift_for_lag(log, scenario.sensor.inlet_lag_s)
    n = len(log)
    ground, height = _grounded(log.z_m, g.altitude_m)
    ci, cj = cell_of(log.x_m, log.y_m, cell_size_m=g.cell_size_m, nx=g.nx, ny=g.ny)
    sd = (np.full(n, scenario.sensor.noise_sd_ppm) if log.sigma_ppm is None
          else np.asarray(log.sigma_ppm, dtype=float))
    w = 1.0 / sd**2
    # observation index of every reading: a new one at each change of cell, and every
    # full observation's readings within a visit
    per = per if lagged else readings_per_observation(log, scenario, (ci, cj))
    # jumps of the fix where the log has them, on its own lines (the lag interpolates them
    # into the readings after); the readings the lag drops at the start are its first
    jump, jump_m = _jumps(raw, scenario, per)
    jump, jump_m = jump[len(raw) - n:], jump_m[len(raw) - n:]
    drifted = (ci, cj)
    ci, cj = _drift_returned(ci, cj, per)
    drifted = (drifted[0] != ci) | (drifted[1] != cj)    # hover readings, given back
    new_visit, visit, visit_start = cell_runs(ci, cj)
    # a visit's observations are cut by the readings at its hover point: those logged on
    # the way in join the first, those on the way out the last. Cut by all its readings, the
    # way in had filled the first early and left the hover's end, with the way out, for a
    # second (`next` counted every waypoint twice once a transit took half a hover's time)
    at_hover = drifted | _at_hover(log.x_m, log.y_m, visit, visit_start, _hover_radius_m(g))
    at_hover &= ~ground         # a drone on the ground observes nothing of the flight's
    before = np.cumsum(at_hover) - at_hover                  # hover readings before each
    within = before - before[visit_start][visit]
    new_obs = new_visit | (at_hover & (within > 0) & (within % per == 0))
    obs = np.cumsum(new_obs) - 1
    m = int(obs[-1]) + 1
    sw = np.bincount(obs, weights=w, minlength=m)
    first = np.flatnonzero(new_obs)
    count = np.bincount(obs, minlength=m)
    cell = np.stack([ci[first], cj[first]], axis=1)
    speed = direction = None
    if log.wind_speed_m_s is not None:
        speed, direction = _observation_wind(log.wind_speed_m_s, log.wind_direction_deg, obs,
                                             count)
    # the plume's wind: its readings' mean, over the whole flight where the scenario holds
    # the wind steady within one (no direction drift), else over each observation. The
    # spread curves describe a plume averaged over minutes, so an anemometer's gusts,
    # reading by reading, would count the wind's fluctuations twice (and one calm reading
    # would decide the flux)
    group = obs if scenario.weather.direction_drift_deg > 0 else np.zeros(n, dtype=np.int64)
    plume_speed, plume_dir = _observation_wind(*_reading_wind(log, scenario), group,
                                               np.bincount(group))
    plume_speed = np.maximum(plume_speed, CALM_WIND_M_S)
    if group is not obs:
        plume_speed, plume_dir = np.full(m, plume_speed[0]), np.full(m, plume_dir[0])
    wind = plume_speed[obs], plume_dir[obs]
    kr = _footprints(log.x_m, log.y_m, log.z_m, *wind, scenario)   # (readings, sources)
    air = _air_factor(log, scenario)
    kr *= air[:, None]
    near = _near_field(log, scenario, kr, obs, sd, plume_speed, plume_dir)
    kk = np.stack([np.bincount(obs, weights=w * kr[:, j], minlength=m)
                   for j in range(kr.shape[1])], axis=1) / sw[:, None]
    k = kk[:, 0]
    footprints = None if scenario.source.known else kk
    mean = np.bincount(obs, weights=w * log.co2_ppm, minlength=m) / sw
    zeros = np.bincount(obs, weights=log.co2_ppm == 0.0, minlength=m).astype(np.int64)
    held = np.bincount(obs, weights=at_hover, minlength=m).astype(np.int64)
    lines = _lines(log)
    sentinel, sentinel_sds, sentinel_median = _sentinels(log.co2_ppm, sd, obs)
    return Observations(
        cell=cell,
        obs_ppm=mean,
        sd_ppm=1.0 / np.sqrt(sw),
        footprint=k,
        readings=count.astype(np.int64),
        x_m=np.bincount(obs, weights=log.x_m, minlength=m) / count,
        y_m=np.bincount(obs, weights=log.y_m, minlength=m) / count,
        z_m=np.bincount(obs, weights=log.z_m, minlength=m) / count,
        footprints=footprints, wind_speed_m_s=speed, wind_direction_deg=direction,
        near_field=near, plume_speed_m_s=plume_speed, plume_direction_deg=plume_dir,
        air_factor=np.bincount(obs, weights=air, minlength=m) / count, per_observation=per,
        held=held, zero_readings=int(zeros.sum()), zero_counts=zeros,
        repeats=_repeats(log, sd, obs),
        grounded=_strays("ground", ground, height, log, obs),
        jumps=_strays("jump", jump, jump_m, log, obs,
                      JUMP_SPEED_RATIO * scenario.flight.speed_m_s),
        sentinels=_strays("sentinel", sentinel, sentinel_sds, log, obs, ppm=log.co2_ppm,
                          median_ppm=sentinel_median),
        scatter_chi2=np.bincount(obs, weights=w * (log.co2_ppm - mean[obs]) ** 2, minlength=m),
        lines=np.stack([lines[first], lines[first + count - 1]], axis=1),
        line_name=log.line_name,
    )


def _hover_radius_m(grid) -> float:
    """The hover radius (m) on ``grid``: :data:`HOVER_RADIUS_CELLS` of its cell, at least
    :data:`HOVER_RADIUS_MIN_M`."""
    return max(HOVER_RADIUS_CELLS * grid.cell_size_m, HOVER_RADIUS_MIN_M)


def _at_hover(x: np.ndarray, y: np.ndarray, visit: np.ndarray, visit_start: np.ndarray,
              radius_m: float) -> np.ndarray:
    """Whether each reading (readings,) was logged during its visit's hover: from the
    visit's first reading within ``radius_m`` of its hover point (the median of the visit's
    positions, x and y apart) to its last; those before are the way in, those after the way
    out (a pass's middle stretch counts, under half an observation's at a drone's speed).
    Within the hover every reading counts, however far its fix wanders (a radius test of
    each had left out 1 reading in 11 of a fix wandering 5 m, sd, and asked for more
    hovering, observation after observation). A visit with no reading that near its median
    (a hover whose fix jumped halfway, 6 readings at x = 230 m and 6 at 262 m, about a
    median of 246 m) takes the reading nearest the median for its hover point where that
    many of its readings lie about it (at least 2, and a quarter of the visit's, so that a
    fast pass's readings, tens of metres apart, stay a pass): it had been counted as a
    pass, and ``next`` sent the drone back to the waypoint it had flown.

    ``visit`` (readings,) is each reading's visit, nondecreasing; ``visit_start`` the index
    of each visit's first reading.

    >>> v = np.array([0, 0, 0, 0, 0, 0, 1, 1])
    >>> _at_hover(np.array([10., 45, 50, 70, 51, 90, 0, 9]), np.zeros(8), v,
    ...           np.array([0, 6]), 10.0).tolist()
    [False, True, True, True, True, False, True, True]
    """
    n = x.size
    count = np.diff(np.append(visit_start, n))
    d = np.hypot(x - _run_medians(x, visit, visit_start, count)[visit],
                 y - _run_medians(y, visit, visit_start, count)[visit])
    near = d <= radius_m
    i = np.arange(n)
    lost = ~np.logical_or.reduceat(near, visit_start)
    if lost.any():
        # the first of each visit's readings nearest its median
        nearest = np.minimum.reduceat(np.where(d == np.minimum.reduceat(d, visit_start)[visit],
                                               i, n), visit_start)
        about = np.hypot(x - x[nearest][visit], y - y[nearest][visit]) <= radius_m
        held = np.add.reduceat(about.astype(np.int64), visit_start)
        lost &= (held >= 2) & (4 * held >= count)
        near = np.where(lost[visit], about, near)
    first = np.minimum.reduceat(np.where(near, i, n), visit_start)
    last = np.maximum.reduceat(np.where(near, i, -1), visit_start)
    return (i >= first[visit]) & (i <= last[visit])


def _drift_returned(ci: np.ndarray, cj: np.ndarray, per: int) -> tuple[np.ndarray, np.ndarray]:
    """The readings' cells (readings,) with a brief drift out of a visit given back to it:
    readings in other cells, fewer than half an observation's ``per`` in all, between two
    stretches in the same cell. A hover whose position crossed the cell's edge for a few
    readings had been cut into three short visits, none counted as an observation, so
    ``next`` stepped the policy one observation behind. Each reading keeps its own position
    for its footprint; only the visit it belongs to changes.

    >>> c, _ = _drift_returned(np.array([1, 1, 1, 2, 2, 1, 1, 1, 3]), np.zeros(9, int), 12)
    >>> c.tolist()
    [1, 1, 1, 1, 1, 1, 1, 1, 3]
    """
    _, _, start = cell_runs(ci, cj)
    end = np.append(start[1:], ci.size)
    if start.size < 3:
        return ci, cj
    ci, cj = ci.copy(), cj.copy()
    i = 0
    while i < start.size - 2:
        home = (ci[start[i]], cj[start[i]])
        away, j = 0, i + 1
        while j < start.size and 2 * away < per and (ci[start[j]], cj[start[j]]) != home:
            away += end[j] - start[j]
            j += 1
        if j < start.size and j > i + 1 and 2 * away < per:
            ci[start[i + 1]:start[j]], cj[start[i + 1]:start[j]] = home
            i = j
        else:
            i += 1
    return ci, cj


def readings_per_observation(log: FlightLog, scenario: Scenario, cells=None) -> int:
    """Readings of one full observation in ``log``.

    ``sensor.samples_per_observation``, unless the log has times and reads at another rate
    than ``sensor.sample_interval_s`` (by more than 10 %): then the readings that the
    sensor's sampling time (``samples_per_observation * sample_interval_s``) takes at the
    log's rate, so that an analyser logging at 1 Hz hovers 120 readings for the paper's
    120 s observation, not 12. The rate is the log's readings per second within its visits
    of a cell (transit gaps between them left out, and pauses within one, steps over
    :data:`PAUSE_STEPS` times the median step; readings logged at one time stamp, as a
    fast analyser's whole-second stamps give, counted): a log needs two readings in a cell
    for it. ``cells``: the readings' cells ``(i, j)`` where the caller has them.

    Raises
    ------
    InputFileError
        Times that cannot be seconds: readings in a cell over
        :data:`MAX_STEP_OBSERVATIONS` observations' time apart, or over twice the sensor's
        interval apart in a visit longer than :data:`MAX_VISIT_FLIGHTS` whole flights
        (milliseconds); readings under :data:`MIN_READING_STEP_S` apart (hours, or minutes
        of a fast analyser).

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> rows = "".join(f"{t},250,750,10,600\\n" for t in range(240))
    >>> readings_per_observation(parse_log("time,x_m,y_m,z_m,co2_ppm\\n" + rows, PAPER),
    ...                          PAPER)
    120
    """
    sensor, g = scenario.sensor, scenario.grid
    if log.time_s is None or len(log) < 2:
        return sensor.samples_per_observation
    t = np.asarray(log.time_s, dtype=float)
    ci, cj = (cell_of(log.x_m, log.y_m, cell_size_m=g.cell_size_m, nx=g.nx, ny=g.ny)
              if cells is None else cells)
    same = (ci[1:] == ci[:-1]) & (cj[1:] == cj[:-1])     # consecutive readings in one visit
    if not same.any():
        return sensor.samples_per_observation
    dt, visit = np.diff(t)[same], np.cumsum(~same)[same]      # each step's visit
    step = dt[dt > 0]
    if step.size == 0:
        return sensor.samples_per_observation
    typical = float(np.median(step))
    # a pause or a dropout in one cell (a landing, a battery swap, a lost link) is not the
    # sensor's rate; steps of 0 (readings logged at one stamp) are
    kept = dt <= PAUSE_STEPS * typical
    dt, visit = dt[kept], visit[kept]
    longest = float(np.bincount(visit, weights=dt).max())
    flight_s = scenario.flight.observations * sensor.sampling_time_s
    # milliseconds: steps longer than two observations' time, or over twice the sensor's
    # interval in a visit longer than two whole flights (a fast analyser's); a long hover of
    # readings a second or so apart is seconds, however long. Twice: a clock 0.1 % slow
    # (10.01 s steps) under an hour's warm-up on the ground had been told to divide its
    # times by 1000
    apart = typical > MAX_STEP_OBSERVATIONS * sensor.sampling_time_s
    slow = apart or (typical > 2.0 * sensor.sample_interval_s
                     and longest > MAX_VISIT_FLIGHTS * flight_s)
    # the least step a sensor logs: MIN_READING_STEP_S, or the scenario's faster interval;
    # with a margin, so that 0.01 s written as 0.009999999999990905 passes
    fastest = min(MIN_READING_STEP_S, sensor.sample_interval_s)
    if apart:
        why = (f"consecutive readings in one cell are {typical:g} s apart (median), over "
               f"{MAX_STEP_OBSERVATIONS:g} times the sensor's sampling time of "
               f"{sensor.sampling_time_s:g} s")
    elif slow:
        why = (f"one visit of a cell lasts {longest:g} s by the log's times (readings "
               f"{typical:g} s apart, the sensor's every {sensor.sample_interval_s:g} s), over "
               f"{MAX_VISIT_FLIGHTS:g} times the whole flight's {flight_s:g} s of observations")
    elif typical < fastest * (1.0 - 1e-3):
        why = (f"consecutive readings in one cell are {typical:g} s apart (median), under "
               f"{fastest:g} s: faster than any gas analyser" + (
                   "" if fastest == MIN_READING_STEP_S else
                   " and the scenario's sensor.sample_interval_s"))
    else:
        why = None
    if why is not None:
        fix = ("times in milliseconds must be divided by 1000" if slow else
               "times in minutes or hours must be multiplied by 60 or 3600")
        raise InputFileError(f"{log.name}: {why}: the time column is read in seconds ({fix}), "
                             "or the scenario's [sensor] sample_interval_s and "
                             "samples_per_observation are not this sensor's")
    span = float(np.sum(dt))
    per = sensor.sampling_time_s * dt.size / span
    if abs(per / sensor.samples_per_observation - 1.0) <= 0.1:
        return sensor.samples_per_observation      # the sensor's own rate, give or take
    return max(1, int(round(per)))


def drone_visits(log: FlightLog, scenario: Scenario
                 ) -> tuple[tuple[tuple[int, int], float, float, float], ...]:
    """The drone's visits by its own position fixes, the readings' positions as logged
    (under an inlet lag, where the drone was, not where their air was sampled):
    ``(cell, first s, last s, held s)`` in time order, ``held`` the time between its first
    and last reading at the visit's hover point (as :func:`group_readings` finds a hover:
    within the hover radius of the visit's median position), so that a cell crossed in
    transit, however slowly, holds for seconds where a hover holds for its observation.

    Raises
    ------
    ValueError
        The log has no times.

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> rows = [f"150,150,10,{10 * k},400" for k in range(12)]
    >>> rows += ["175,150,10,120,400", "225,150,10,130,400", "250,150,10,140,400"]
    >>> drone_visits(parse_log("x_m,y_m,z_m,time,co2_ppm\\n" + "\\n".join(rows) + "\\n", PAPER),
    ...              PAPER)
    (((1, 1), 0.0, 120.0, 110.0), ((2, 1), 130.0, 140.0, 0.0))
    """
    if log.time_s is None:
        raise ValueError("drone_visits needs the log's times")
    g = scenario.grid
    ci, cj = cell_of(log.x_m, log.y_m, cell_size_m=g.cell_size_m, nx=g.nx, ny=g.ny)
    ci, cj = _drift_returned(ci, cj, readings_per_observation(log, scenario, (ci, cj)))
    n = ci.size
    _, visit, start = cell_runs(ci, cj)
    at = _at_hover(log.x_m, log.y_m, visit, start, _hover_radius_m(g))
    i = np.arange(n)
    first = np.minimum.reduceat(np.where(at, i, n - 1), start)
    last = np.maximum.reduceat(np.where(at, i, 0), start)
    t = np.asarray(log.time_s, dtype=float)
    held = np.where(np.logical_or.reduceat(at, start), t[last] - t[first], 0.0)
    end = np.r_[start[1:] - 1, n - 1]
    return tuple(((int(ci[a]), int(cj[a])), float(t[a]), float(t[b]), float(h))
                 for a, b, h in zip(start, end, held))


def shift_for_lag(log: FlightLog, lag_s: float) -> FlightLog:
    """The log with each reading placed where the drone was ``lag_s`` seconds before it was
    logged (the inlet's delay): positions (and wind) interpolated linearly in time at
    ``t - lag``; readings whose ``t - lag`` falls before the first position are dropped.

    Raises
    ------
    InputFileError
        A lag for a log without times, or one longer than the whole log.

    Examples
    --------
    >>> log = FlightLog(np.array([0.0, 10.0, 20.0]), np.zeros(3), np.full(3, 10.0),
    ...                 np.array([400.0, 410.0, 420.0]), time_s=np.array([0.0, 10.0, 20.0]))
    >>> shift_for_lag(log, 5.0).x_m.tolist()     # the readings at 10 and 20 s, sampled at 5, 15
    [5.0, 15.0]
    """
    if not (isinstance(lag_s, (int, float, np.integer, np.floating))
            and math.isfinite(lag_s) and lag_s >= 0):
        raise InputFileError(f"{log.name}: the inlet lag must be a finite number of seconds "
                             f">= 0, got {lag_s!r}")
    if not lag_s:
        return log
    if log.time_s is None:
        raise InputFileError(f"{log.name}: an inlet lag of {lag_s:g} s needs the readings' "
                             "times: the log has no time column (the lag is "
                             "sensor.inlet_lag_s, or --lag-s: 0 for none)")
    t = np.asarray(log.time_s, dtype=float)
    # times far from 0 are stored coarsely: at 1e300 s, t - 5 == t, every reading was kept
    # at its own time and the interpolation put them all at the last position
    step = float(np.spacing(np.max(np.abs(t))))
    if step > abs(lag_s) / 100:
        raise InputFileError(f"{log.name}: times up to {np.max(np.abs(t)):g} s are resolved "
                             f"only to {step:.3g} s, too coarse for an inlet lag of {lag_s:g} "
                             "s: write the times as seconds since the flight's start")
    keep = t - lag_s >= t[0]
    if not keep.any():
        raise InputFileError(f"{log.name}: the inlet lag of {lag_s:g} s is longer than the "
                             f"whole log ({t[-1] - t[0]:g} s)")
    ts = t[keep] - lag_s

    def at(v):
        return None if v is None else np.interp(ts, t, np.asarray(v, dtype=float))

    sel = {name: (None if getattr(log, name) is None else np.asarray(getattr(log, name))[keep])
           for name in ("co2_ppm", "time_s", "sigma_ppm", "line")}
    reckoned = log.dead_reckoned
    if reckoned and log.line is not None:
        # each reading now sits where the drone was lag_s before: dead-reckoned where a
        # reading it is placed between (with any weight) was
        dr = at(np.isin(np.asarray(log.line), reckoned).astype(float))
        reckoned = tuple(int(v) for v in sel["line"][dr > 0])
    direction = None
    if log.wind_direction_deg is not None:   # interpolate the direction on the circle
        rad = np.radians(log.wind_direction_deg)
        direction = wrap_degrees(np.degrees(np.arctan2(at(np.sin(rad)), at(np.cos(rad)))))
    return FlightLog(at(log.x_m), at(log.y_m), at(log.z_m), sel["co2_ppm"], sel["time_s"],
                     sel["sigma_ppm"], sel["line"], log.name, at(log.wind_speed_m_s), direction,
                     at(log.temperature_c), at(log.pressure_hpa), log.line_name,
                     log.log_format, log.geographic, log.left_out, log.cut_line, log.unfixed,
                     reckoned)


def no_stability_class(weather) -> str:
    """The refusal of a log under weather whose stability class varies between flights: a
    log measures none, so the flight's is unknown."""
    classes = ", ".join(STABILITY_LETTERS[c] for c in weather.stability.params)
    return (f"the scenario's stability varies between flights ({classes}) and a log carries "
            "no stability class: give this flight's with --stability (e.g. the class "
            "`fluxpilot simulate` reports it drew), or weather.stability one class")


def _reading_wind(log: FlightLog, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Wind speed (m/s) and from-direction (degrees, grid frame) at each reading, shape
    (readings,): the log's, or the scenario's steady wind when the log measured none."""
    from fluxpilot.config.distributions import Distribution

    w, name, n = scenario.weather, log.name, len(log)
    if len(stability_classes(scenario)) > 1 and scenario.source.known:
        raise InputFileError(f"{name}: {no_stability_class(w)}")
    if log.wind_speed_m_s is None:
        hint = LOG_HINTS.get(log.log_format, LOG_HINTS["fluxpilot"])["wind"]
        if isinstance(w.wind_speed_m_s, Distribution) or isinstance(w.wind_direction_deg,
                                                                    Distribution):
            raise InputFileError(f"{name}: the scenario's wind varies between flights and the "
                                 f"log measured none: {hint}, "
                                 "or give the scenario the flight's wind")
        if w.direction_drift_deg > 0:
            # the steady wind in every observation would be a drift of 0: a silent misfit
            raise InputFileError(f"{name}: the scenario's wind direction drifts within a "
                                 f"flight (weather.direction_drift_deg = "
                                 f"{w.direction_drift_deg:g}) and the log measured none: "
                                 f"{hint}, or set weather.direction_drift_deg = 0 to take "
                                 "the scenario's steady wind for the whole flight")
        speed = np.full(n, float(w.wind_speed_m_s))
        direction = np.full(n, float(w.wind_direction_deg))
    else:
        speed = np.asarray(log.wind_speed_m_s, dtype=float)
        direction = wrap_degrees(np.asarray(log.wind_direction_deg, dtype=float))
    return speed, direction


def _footprints(x_m, y_m, z_m, speed, direction, scenario: Scenario) -> np.ndarray:
    """(points, classes x sources) unit footprints (ppm per mg m^-2 s^-1) of the scenario's
    source, or of each candidate cell, at points (m, shape (points,)) each under its own
    wind (speed m/s, from-direction degrees)."""
    from fluxpilot.model.weather import WeatherDraw, footprints_at_points

    src, c, n = scenario.source, scenario.grid.cell_size_m, np.size(x_m)
    if src.known and src.cells is None:
        sources = np.array([[src.x_m, src.y_m]])
    else:
        sources = (np.array(scenario.candidate_cells, dtype=float).reshape(-1, 2) + 0.5) * c
    # a stability the log cannot tell is one more unknown: every class's footprints, as
    # columns of (class, candidate) pairs, class-major (infer_location sums the classes out)
    return np.concatenate([footprints_at_points(
        x_m, y_m, z_m, sources, WeatherDraw(speed, direction, np.full(n, cls, dtype=np.int64)),
        cell_size_m=c, source_z_m=src.z_m, weather=scenario.weather,
        molar_mass=scenario.gas.molar_mass_g_mol) for cls in stability_classes(scenario)],
        axis=1)


def _air_factor(log: FlightLog, scenario: Scenario) -> np.ndarray:
    """(readings,) ppm per g m^-3 at each reading's air over the scenario's: ``(T / T_s)
    (p_s / p)`` (the ideal gas; 1 where the log has neither column)."""
    w = scenario.weather
    f = np.ones(len(log))
    if log.temperature_c is not None:
        f *= (np.asarray(log.temperature_c, dtype=float) + 273.15) / w.temperature_k
    if log.pressure_hpa is not None:
        f *= w.pressure_pa / (100.0 * np.asarray(log.pressure_hpa, dtype=float))
    return f


def _observation_wind(speed, direction, obs: np.ndarray, count: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Mean speed (m/s) and circular-mean direction (degrees, [0, 360)) of each observation's
    readings' winds, shape (observations,); ``obs`` the observation of each reading,
    ``count`` the readings of each observation."""
    m = count.size
    rad = np.radians(direction)
    mean_dir = np.degrees(np.arctan2(np.bincount(obs, weights=np.sin(rad), minlength=m),
                                     np.bincount(obs, weights=np.cos(rad), minlength=m)))
    return np.bincount(obs, weights=speed, minlength=m) / count, wrap_degrees(mean_dir)


def _near_field(log: FlightLog, scenario: Scenario, kr: np.ndarray, obs: np.ndarray,
                sd: np.ndarray, speed: np.ndarray, direction: np.ndarray) -> NearField | None:
    """The readings that see a candidate source's plume over :data:`NEAR_FIELD_RATIO` times
    more strongly than a waypoint ever does, and strongly enough to matter (the signal at the
    prior median flux reaches the reading's noise sd); None if there are none.

    A waypoint's strongest view of a source's plume is the largest of its offset kernel
    (:func:`~fluxpilot.model.weather.scenario_kernels`: the footprint at the flight altitude
    at every whole-cell offset from the source), under the wind of the reading's
    observation (one plume per observation, not per reading) and each stability class the
    scenario allows.

    ``kr``: (readings, classes x sources) their footprints, class-major; ``obs``:
    (readings,) the observation of each; ``sd``: (readings,) their noise sds (ppm);
    ``speed``, ``direction``: (observations,) the plume's wind of each observation.
    """
    from fluxpilot.model.weather import WeatherDraw, scenario_kernels

    classes = np.array(stability_classes(scenario), dtype=np.int64)
    m = speed.size
    # one kernel per (class, observation), class-major like the columns of kr
    draw = WeatherDraw(np.tile(speed, classes.size), np.tile(direction, classes.size),
                       np.repeat(classes, m))
    peak = scenario_kernels(scenario, draw).max(axis=(1, 2)).reshape(classes.size, m).T
    per_class = kr.shape[1] // classes.size
    ratio = kr / np.maximum(np.repeat(peak, per_class, axis=1)[obs], 1e-300)
    seen = kr * scenario.prior.median >= sd[:, None]
    ratio = np.where(seen, ratio, 0.0).max(axis=1)            # (readings,)
    flagged = ratio > NEAR_FIELD_RATIO
    lines = _lines(log)
    return NearField.of({"observation": obs[flagged], "ratio": ratio[flagged],
                         "x_m": log.x_m[flagged], "y_m": log.y_m[flagged],
                         "z_m": log.z_m[flagged], "line": lines[flagged]}, log.line_name)


def stability_classes(scenario: Scenario) -> tuple[int, ...]:
    """The stability classes a flight of the scenario may have: one, or a choice's."""
    from fluxpilot.config.distributions import Distribution

    s = scenario.weather.stability
    return tuple(int(v) for v in s.params) if isinstance(s, Distribution) else (int(s),)


def ppm_decimals(noise_sd_ppm: float) -> int:
    """Decimals that write readings of a sensor of this noise sd (ppm) to a hundredth of it
    or finer, and never fewer than 4 (a 1e-6 ppm analyser's readings had been rounded to
    1e-4 ppm, a misfit of chi-square 24,000).

    >>> ppm_decimals(30.0), ppm_decimals(0.0003), ppm_decimals(1e-6)
    (4, 6, 8)
    """
    return int(max(4, math.ceil(2.0 - math.log10(noise_sd_ppm))))


def format_log(log: FlightLog, decimals: int = 4) -> str:
    """The log as CSV text in metres: ``x_m,y_m,z_m[,time][,sigma_ppm][,wind_speed_m_s,
    wind_direction_deg][,temperature_c][,pressure_hpa],co2_ppm``.

    Positions to the millimetre, times to the millisecond, concentrations and noise sds to
    ``decimals`` decimals of a ppm (:func:`ppm_decimals` for the sensor's), and what scales
    the plume (wind speed and direction, temperature, pressure) to three decimals more of a
    m/s, a degree, a C and a hPa. The plume's error from their rounding is relative (it
    scales as 1 / U), the readings' noise absolute: at one decimal fewer than the readings
    (3 at 0.01 ppm) a 2.51389 m/s wind written 2.514 moved the flux by 1e-4 of itself, many
    posterior sds of a precise analyser (the exact 90% interval missed the truth in 9 of 10
    simulated flights); at three more it is below a hundredth of one.
    """
    wd = int(decimals) + 3
    wind = log.wind_speed_m_s is not None and log.wind_direction_deg is not None
    air = {c: getattr(log, c) for c in _AIR if getattr(log, c) is not None}
    cols = ["x_m", "y_m", "z_m"] + (["time"] if log.time_s is not None else []) + \
        (["sigma_ppm"] if log.sigma_ppm is not None else []) + \
        (list(_WIND) if wind else []) + list(air) + ["co2_ppm"]
    out = [",".join(cols)]
    for r in range(len(log)):
        cells = [f"{log.x_m[r]:.3f}", f"{log.y_m[r]:.3f}", f"{log.z_m[r]:.3f}"]
        if log.time_s is not None:
            cells.append(f"{log.time_s[r]:.3f}")
        if log.sigma_ppm is not None:
            cells.append(f"{log.sigma_ppm[r]:.{decimals}f}")
        if wind:
            cells += [f"{log.wind_speed_m_s[r]:.{wd}f}", f"{log.wind_direction_deg[r]:.{wd}f}"]
        cells += [f"{v[r]:.{wd}f}" for v in air.values()]
        cells.append(f"{log.co2_ppm[r]:.{decimals}f}")
        out.append(",".join(cells))
    return "\n".join(out) + "\n"


def write_log(path: str | os.PathLike, log: FlightLog, *, force: bool = False,
              decimals: int = 4) -> Path:
    """Write ``log`` as CSV (:func:`format_log`, concentrations to ``decimals`` decimals)
    atomically; never overwrite without ``force``.

    Raises
    ------
    OutputExistsError
        ``path`` exists and ``force`` is false.
    """
    return write_text(path, format_log(log, decimals), force=force)
