"""Practitioners' flight logs: fluxpilot's CSV, GasFlux's CSV and PX4 ULog, read by one function.

Design. Every format is checked by the one validator, :func:`~fluxpilot.survey.logs.parse_log`:
a GasFlux CSV is handed to it with its own column names, and the samples of a ULog are laid
out as the rows of a table in our columns first. So a bad value gets the same one-line
message (file, where, column, value, what is allowed) whatever the format; for a ULog the
place is the gas topic's sample and time, not a line.

Formats (:data:`FORMATS`)
-------------------------
``fluxpilot``
    Our CSV (:mod:`fluxpilot.survey.logs`).
``gasflux``
    The input CSV of GasFlux, the drone mass-balance package (github.com/gasflux/gasflux,
    README "The data file" and ``gasflux_config.yaml``): ``timestamp`` (datetime),
    ``latitude``, ``longitude`` (degrees), ``height_ato`` (m above take-off; older versions
    ``altitude_ato``), ``windspeed`` (m/s at each reading), ``winddir`` (degrees, 0-360,
    the direction the wind blows from), ``temperature`` (degrees C), ``pressure`` (hPa) and
    one column per gas in ppm named after it (``co2``, ``ch4``, ...). We read the time,
    position, wind, temperature, pressure and one gas (the scenario's, lower-cased, unless
    named otherwise); the other columns are ignored. The time, wind, temperature and
    pressure are left out when the header lacks their default columns; a column named
    otherwise must be there, and the wind needs both its columns or neither. The plume's ppm
    are taken at each
    reading's temperature and pressure (:mod:`fluxpilot.survey.logs`). Height above
    take-off is taken as height above ground (a flat site), plus ``takeoff_height_m`` when
    the drone took off that far above it.
``ulog``
    A PX4 flight log (docs.px4.io, "ULog File Format"), read with the ``pyulog`` package
    (``pip install 'fluxpilot[ulog]'``). Position from the ``vehicle_global_position``
    topic (``lat``, ``lon`` in degrees, ``alt`` in m above mean sea level, timestamps in
    microseconds since boot), interpolated linearly to the time of each gas sample; the gas
    from a topic and field the user names (``TOPIC.FIELD``, in ppm). Height above ground is
    ``alt`` minus the ground's altitude: ``ground_alt_m`` when given, else the log's
    ``home_position.alt`` (the take-off point), else the first position fix's (an error
    when PX4's land detector says that fix was taken in the air). Gas samples
    before the first or after the last position fix are left out (they have no position),
    with a warning for those more than ``max_fix_gap_s`` from the fixes and not on the ground
    (:attr:`~fluxpilot.survey.logs.FlightLog.unfixed`: a GPS lost for the end of a flight);
    so are those taken on the ground (PX4's ``vehicle_land_detected.landed``, when logged);
    one between two fixes further apart than ``max_fix_gap_s`` (1 s) is an error. A fix
    without a finite ``lat``, ``lon`` and ``alt`` is no fix, nor is one its estimator marks
    invalid (:data:`VALIDITY_FIELDS`, where the topic has them); readings placed by a fix
    marked ``dead_reckoning`` are kept, and counted
    (:attr:`~fluxpilot.survey.logs.FlightLog.dead_reckoned`). When the
    log has PX4's ``wind`` estimate (``wind_estimate`` before PX4 1.14; ``windspeed_north``,
    ``windspeed_east``, m/s), or the topic ``wind_topic`` names, which must be there, its speed
    and direction are kept with the readings (interpolated across gaps of up to
    :data:`WIND_GAP_S`, 10 s, or ``max_fix_gap_s`` where longer, and held that long past its
    first and last estimate); a wind topic that cannot give every reading's wind that way,
    lacks those fields or has no finite value is an error, since the plume would silently
    take the scenario's wind instead (``wind_topic = ""`` reads a log without it).

Which format a file is in is detected when not given: ``.ulg`` or the ULog magic bytes mean
``ulog``; a CSV header with ``latitude`` and ``longitude`` means ``gasflux``; anything else
is read as ``fluxpilot``. Column and topic names come from :class:`LogOptions`, built from a
small TOML file's ``[log]`` table (:func:`load_log_options`) and the command's options.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import difflib
import io
import math
import os
import re
import struct
import tomllib
from dataclasses import dataclass, fields

import numpy as np

from fluxpilot.config.distributions import wrap_degrees
from fluxpilot.config.scenario import Scenario
from fluxpilot.config.toml import MAX_TOML_BYTES
from fluxpilot.errors import InputFileError, is_number, printable, quote
from fluxpilot.files import read_at_most
from fluxpilot.survey.logs import FlightLog, _decode, _read_bytes, parse_log

__all__ = ["FORMATS", "ULOG_MAGIC", "LogOptions", "detect_format", "gasflux_columns",
           "load_log_options", "parse_ulog", "read_flight_log"]

FORMATS = ("fluxpilot", "gasflux", "ulog")
"""Names of the flight-log formats, for ``--format`` and ``[log] format``."""

ULOG_MAGIC = b"ULog\x01\x12\x35"
"""First seven bytes of every ULog file (the ULog spec's file header)."""
ULOG_READ_FACTOR = 64
"""How many times over pyulog may read a ULog's bytes (at least 64 MiB in all) before the
log is refused as damaged (:class:`_BoundedReader`)."""

_GASFLUX_HEIGHTS = ("height_ato", "altitude_ato", "height")
"""GasFlux's name of the height column, newest first (``altitude_ato`` before 2024)."""
# the LogOptions fields each format reads; the other formats would ignore them
_FORMAT_KEYS = {
    "gasflux": ("gas_column", "time_column", "latitude_column", "longitude_column",
                "height_column", "wind_speed_column", "wind_dir_column", "temperature_column",
                "pressure_column", "takeoff_height_m"),
    "ulog": ("gas_field", "position_topic", "wind_topic", "ground_alt_m", "max_fix_gap_s"),
}
_FLAGS = {"gas_column": "--gas-column", "gas_field": "--gas-field"}
# GasFlux's optional columns: our name -> the LogOptions field naming the file's column
_GASFLUX_OPTIONAL = {"time": "time_column", "wind_speed_m_s": "wind_speed_column",
                     "wind_direction_deg": "wind_dir_column",
                     "temperature_c": "temperature_column", "pressure_hpa": "pressure_column"}
_GASFLUX_WHAT = {"time": "readings' times", "wind_speed_m_s": "wind speed",
                 "wind_direction_deg": "wind direction", "temperature_c": "air temperature",
                 "pressure_hpa": "air pressure"}
_UNIT_TAILS = {"time": ("", "utc", "gmt", "z", "local"), "wind_speed_m_s": ("", "ms", "mps"),
               "wind_direction_deg": ("", "deg", "degree", "degrees"),
               "temperature_c": ("", "c", "degc", "celsius"),
               "pressure_hpa": ("", "hpa", "mbar", "mb")}
"""What may follow an optional column's default name (separators and bracketed units
dropped) in a header cell taken for it: ``windspeed (m/s)``, ``pressure_hpa``, ``Timestamp
UTC``; a CPU's ``temperature_cpu`` or a gust's ``windspeed_max`` is another quantity."""
_WIND_TOPICS = ("wind", "wind_estimate")
"""PX4's wind estimate topic, newest name first (``wind_estimate`` before PX4 1.14), both
with ``windspeed_north`` and ``windspeed_east``: tried in turn when ``wind_topic`` is
left at its default."""


@dataclass(frozen=True)
class LogOptions:
    """How to read a flight log: its format and the names of its columns or topics.

    Every field has a default; a TOML file's ``[log]`` table sets any of them by name
    (:func:`load_log_options`).
    """

    format: str | None = None
    """One of :data:`FORMATS`; ``None``: detect from the extension or the header."""
    gas_column: str | None = None
    """GasFlux: the column of the gas reading (ppm); ``None``: the scenario's gas, lower-case."""
    time_column: str = "timestamp"
    """GasFlux: the column of the reading's time (ISO 8601 date and time, or seconds)."""
    latitude_column: str = "latitude"
    """GasFlux: the column of the WGS84 latitude (degrees)."""
    longitude_column: str = "longitude"
    """GasFlux: the column of the WGS84 longitude (degrees)."""
    height_column: str | None = None
    """GasFlux: the column of the height above ground (m); ``None``: ``height_ato``,
    ``altitude_ato`` or ``height``, whichever the header has."""
    wind_speed_column: str = "windspeed"
    """GasFlux: the column of the wind speed (m/s); left out when the header lacks it (a
    name other than the default must be there); ``""``: read the log without its wind."""
    wind_dir_column: str = "winddir"
    """GasFlux: the column of the wind direction (degrees the wind blows from)."""
    temperature_column: str = "temperature"
    """GasFlux: the column of the air temperature (degrees C); left out when the header lacks
    it."""
    pressure_column: str = "pressure"
    """GasFlux: the column of the air pressure (hPa); left out when the header lacks it."""
    takeoff_height_m: float = 0.0
    """GasFlux: the take-off point's height above the site's ground (m), added to the heights
    above take-off (GasFlux allows them below 0: a take-off from a roof or a rise)."""
    gas_field: str | None = None
    """ULog: the gas reading as ``TOPIC.FIELD`` (ppm), e.g. ``"sensor_gas.co2_ppm"``."""
    position_topic: str = "vehicle_global_position"
    """ULog: the topic with ``lat``, ``lon`` (degrees) and ``alt`` (m above sea level)."""
    wind_topic: str = "wind"
    """ULog: the topic of PX4's wind estimate (``windspeed_north``, ``windspeed_east``);
    the default also takes ``wind_estimate`` (PX4 before 1.14) where the log has no
    ``wind``; a topic named otherwise must be there; ``""``: keep no wind."""
    ground_alt_m: float | None = None
    """ULog: the ground's altitude above sea level (m); ``None``: ``home_position.alt``, else
    the first position fix's ``alt``."""
    max_fix_gap_s: float = 1.0
    """ULog: the longest gap between position fixes (s) a gas sample may fall in."""

    def __post_init__(self):
        if self.format is not None and self.format not in FORMATS:
            raise InputFileError(f"log format {quote(self.format)} is not known; expected one "
                                 f"of {', '.join(FORMATS)}")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, str) and f.name != "format" and not _name_ok(v, f.name):
                raise InputFileError(f"[log] {f.name} = {quote(v)} is not allowed: a column or "
                                     "topic name is printable text of 1 to 200 characters, "
                                     "without commas or spaces at its ends")
        if self.ground_alt_m is not None and not (math.isfinite(self.ground_alt_m)
                                                  and -500.0 <= self.ground_alt_m <= 9000.0):
            raise InputFileError(f"[log] ground_alt_m = {quote(self.ground_alt_m)} is not "
                                 "allowed: expected metres above sea level, -500 to 9000")
        if not (math.isfinite(self.takeoff_height_m) and 0.0 <= self.takeoff_height_m <= 500.0):
            raise InputFileError(f"[log] takeoff_height_m = {quote(self.takeoff_height_m)} is "
                                 "not allowed: expected metres above the ground, 0 to 500")
        if not (math.isfinite(self.max_fix_gap_s) and 0.0 < self.max_fix_gap_s <= 3600.0):
            raise InputFileError(f"[log] max_fix_gap_s = {quote(self.max_fix_gap_s)} is not "
                                 "allowed: expected seconds, > 0 and <= 3600")
        if self.gas_field is not None and not _split_field(self.gas_field):
            raise InputFileError(f"[log] gas_field = {quote(self.gas_field)} is not allowed: "
                                 "write it as TOPIC.FIELD, e.g. sensor_gas.co2_ppm")


# the names that may be "": the log is read without that column or topic
_MAY_BE_EMPTY = ("wind_topic", "time_column", "wind_speed_column", "wind_dir_column",
                 "temperature_column", "pressure_column")


def _name_ok(v: str, key: str) -> bool:
    if key in _MAY_BE_EMPTY and v == "":
        return True
    return 0 < len(v) <= 200 and v.isprintable() and "," not in v and v.strip() == v


class _RereadLoop(Exception):
    """pyulog read far more than the file holds (not one of the errors pyulog catches)."""


class _BoundedReader(io.BytesIO):
    """The log's bytes, refusing to be read more than :data:`ULOG_READ_FACTOR` times over.

    pyulog 1.3's corruption recovery seeks back ``2 + size`` bytes from a message that
    claims more bytes than the file has left, which lands before the message began: it then
    re-reads the same bytes for ever (a 69-byte file hung ``infer``). Recovering from a real
    damaged region costs it up to one message size of reads per byte, so the budget is
    generous; a log that exhausts it is refused as unreadable."""

    def __init__(self, raw: bytes):
        super().__init__(raw)
        self._left = max(ULOG_READ_FACTOR * len(raw), 64 << 20)

    def read(self, size=-1):
        data = super().read(size)
        self._left -= len(data) + 1
        if self._left < 0:
            raise _RereadLoop()
        return data


def _split_field(spec: str) -> tuple[str, str] | None:
    topic, dot, field = spec.partition(".")
    return (topic, field) if dot and topic and field else None


def load_log_options(path: str | os.PathLike, **overrides) -> LogOptions:
    """Log options from the ``[log]`` table of a TOML file, then ``overrides`` (not ``None``).

    Parameters
    ----------
    path : path-like or None
        A TOML file with a ``[log]`` table whose keys are :class:`LogOptions` fields;
        ``None``: the defaults.
    **overrides
        Fields set by the command's options; ``None`` values are skipped.

    Raises
    ------
    InputFileError
        An unreadable file, bad TOML, no ``[log]`` table, an unknown key (with a
        did-you-mean) or a value of the wrong type or range.

    Examples
    --------
    >>> load_log_options(None, gas_column="ch4").gas_column
    'ch4'
    """
    table: dict = {}
    if path is not None:
        shown = printable(str(path))
        try:
            with open(path, "rb") as fh:      # at most MAX_TOML_BYTES (a /dev/zero link)
                raw = read_at_most(fh, MAX_TOML_BYTES)
            data = None if raw is None else tomllib.loads(raw.decode("utf-8-sig"))
        except FileNotFoundError:
            raise InputFileError(f"{shown}: log options file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputFileError(f"{shown}: cannot be read as UTF-8 text ({exc})") from None
        except (tomllib.TOMLDecodeError, RecursionError, ValueError) as exc:
            raise InputFileError(f"{shown}: not valid TOML ({str(exc)[:120]})") from None
        if data is None:
            raise InputFileError(f"{shown}: is larger than {MAX_TOML_BYTES // 2**20} MiB: not "
                                 "a log options TOML file")
        if not isinstance(data.get("log"), dict):
            raise InputFileError(f"{shown}: needs a [log] table (keys: "
                                 f"{', '.join(f.name for f in fields(LogOptions))})")
        other = [k for k in data if k != "log"]
        if other:      # a table of another file, or a [log] key written above [log]
            raise InputFileError(f"{shown}: {printable(other[0])[:80]} is not allowed: a log "
                                 "options file holds one [log] table and nothing else")
        table = dict(data["log"])
        types = {f.name: f.type for f in fields(LogOptions)}
        for key, v in table.items():
            if key not in types:
                near = difflib.get_close_matches(key, list(types), n=1, cutoff=0.6)
                hint = f"; did you mean '{near[0]}'?" if near else ""
                raise InputFileError(f"{shown}: [log] {printable(key)[:80]} is not a known key"
                                     f"{hint} (allowed: {', '.join(types)})")
            numeric = key in ("ground_alt_m", "max_fix_gap_s", "takeoff_height_m")
            if numeric and not is_number(v):
                raise InputFileError(f"{shown}: [log] {key} = {quote(v)} is not allowed: "
                                     "expected a number")
            if not numeric and not isinstance(v, str):
                raise InputFileError(f"{shown}: [log] {key} = {quote(v)} is not allowed: "
                                     "expected a string")
            if numeric:
                try:
                    table[key] = float(v)
                except OverflowError:
                    raise InputFileError(f"{shown}: [log] {key} = {quote(v)} is not allowed: "
                                         "too large") from None
    given = {k: v for k, v in overrides.items() if v is not None}
    try:
        LogOptions(**given)
    except InputFileError as exc:
        # the command line's value, not the file's: name its flag, and not the file
        text = str(exc)
        for key in given:
            text = text.replace(f"[log] {key} =", f"--{key.replace('_', '-')} (or [log] {key}) =",
                                1)
        raise InputFileError(text) from None
    table.update(given)
    try:
        return LogOptions(**table)
    except InputFileError as exc:
        raise InputFileError(f"{printable(str(path))}: {exc}" if path is not None
                             else str(exc)) from None


def detect_format(path: str | os.PathLike, raw: bytes) -> str:
    """The format of a log file: ``ulog`` by extension or magic bytes, ``gasflux`` by header.

    Examples
    --------
    >>> detect_format("f.csv", b"timestamp,latitude,longitude,height_ato,co2\\n")
    'gasflux'
    >>> detect_format("f.csv", b"x_m,y_m,z_m,co2_ppm\\n")
    'fluxpilot'
    """
    if str(path).lower().endswith(".ulg") or raw.startswith(ULOG_MAGIC):
        return "ulog"
    head = _header_cells(raw.decode("utf-8", errors="replace"))
    return "gasflux" if {"latitude", "longitude"} <= set(head) else "fluxpilot"


def _header_cells(text: str) -> list[str]:
    text = text.removeprefix("\ufeff")
    for line in text.splitlines()[:1000]:
        if line.strip():
            try:
                return [c.strip().lower() for c in next(csv.reader([line]))]
            except (csv.Error, StopIteration):
                return []
    return []


def gasflux_columns(header: list[str], options: LogOptions, scenario: Scenario,
                    name: str = "<flight log>") -> dict[str, str]:
    """Our column names -> a GasFlux CSV's, for :func:`~fluxpilot.survey.logs.parse_log`.

    The time, wind, temperature and pressure are mapped when the header has their columns;
    a column that ``options`` names other than by its default must be there, one it names
    ``""`` is left out (an empty wind column leaves out the wind), and the wind needs both
    its columns or neither (else the plume would silently take the scenario's value in its
    place). The height column is the one named in ``options`` or the first of
    ``height_ato``, ``altitude_ato``, ``height`` the header has.

    Raises
    ------
    InputFileError
        A named optional column the header lacks, or half the wind (``name``: the file).

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> head = "timestamp,latitude,longitude,height_ato,windspeed,winddir,co2".split(",")
    >>> gasflux_columns(head, LogOptions(), PAPER)["alt_m"]
    'height_ato'
    """
    o, default = options, LogOptions()
    height = o.height_column or next((h for h in _GASFLUX_HEIGHTS if h in header),
                                     _GASFLUX_HEIGHTS[0])
    columns = {"lat": o.latitude_column, "lon": o.longitude_column, "alt_m": height,
               # GasFlux names its gas columns by formula: ch4, also for "methane"
               "co2_ppm": o.gas_column or scenario.gas.formula.lower()}
    no_wind = "" in (o.wind_speed_column, o.wind_dir_column)   # the wind left out
    for ours, key in _GASFLUX_OPTIONAL.items():
        col = getattr(o, key)
        if col == "" or (no_wind and ours in ("wind_speed_m_s", "wind_direction_deg")):
            continue
        if col.lower() in header:
            columns[ours] = col
        elif col == getattr(default, key):
            _refuse_near_name(header, col, ours, key, name)
        else:
            near = difflib.get_close_matches(col.lower(), header, n=1, cutoff=0.6)
            hint = f"; did you mean '{near[0]}'?" if near else ""
            raise InputFileError(f"{name}: the header has no column {quote(col)}, which [log] "
                                 f"{key} names{hint} (header: {', '.join(header)[:300]})")
    wind = [ours for ours in ("wind_speed_m_s", "wind_direction_deg") if ours in columns]
    if len(wind) == 1:
        lacks = ("wind_direction_deg" if wind[0] == "wind_speed_m_s" else "wind_speed_m_s")
        key = _GASFLUX_OPTIONAL[lacks]
        raise InputFileError(f"{name}: the header has {columns[wind[0]]} but no "
                             f"{getattr(o, key)} (name it with [log] {key}): give the wind as "
                             "both its speed and direction, or read the log without it (the "
                             f"plume then takes the scenario's) with [log] {key} = \"\"")
    return columns


def _refuse_near_name(header: list[str], default: str, ours: str, key: str, name: str) -> None:
    """Refuse a GasFlux header whose cell spells an optional column's ``default`` name
    another way (``wind speed (m/s)``, ``temperature [C]``, ``pressure_hpa``): a reader
    taking only the default name would leave the log's wind, air or times out without a
    word, and the plume would take the scenario's in their place.

    Raises
    ------
    InputFileError
        Naming the cell and the ``[log]`` key that takes it, or leaves the column out.
    """
    want = re.sub(r"[^a-z0-9]", "", default.lower())
    for cell in header:
        bare = re.sub(r"[^a-z0-9]", "", re.sub(r"[(\[].*?[)\]]", "", cell))
        if bare.startswith(want) and bare[len(want):] in _UNIT_TAILS[ours]:
            what = _GASFLUX_WHAT[ours]
            raise InputFileError(
                f"{name}: the header has {quote(cell)}, not GasFlux's {default!r}, the "
                f"{what} this reader takes: name it with [log] {key} = {quote(cell)}, or "
                f"leave the {what} out with [log] {key} = \"\"" + (
                    " (the plume then takes the scenario's)" if ours != "time" else ""))


def read_flight_log(path: str | os.PathLike, scenario: Scenario,
                    options: LogOptions | None = None, *, rotation_deg: float = 0.0,
                    trim_off_grid: bool = False) -> FlightLog:
    """Read and validate a flight log in any of :data:`FORMATS` (see the module notes).

    Parameters
    ----------
    path : path-like
        The log file.
    scenario : Scenario
        Gives the domain, the gas and the site origin (for positions in degrees).
    options : LogOptions, optional
        Format and column or topic names; default: detect the format, GasFlux's names.
    rotation_deg : float
        Bearing of the grid's +y axis (degrees clockwise from north) chosen when the flight
        was planned (:mod:`fluxpilot.survey.geo`).
    trim_off_grid : bool
        Leave out the readings off the grid at the log's two ends (the flight to and from
        a launch point off the grid; :func:`~fluxpilot.survey.logs.parse_log`); refused
        without it.

    Returns
    -------
    FlightLog
        With ``wind_speed_m_s`` and ``wind_direction_deg`` when the log has the wind.

    Raises
    ------
    InputFileError
        One line naming the file, the line (or ULog sample), the column, the value and
        what is allowed; or what to install to read a ULog.
    """
    options = options or LogOptions()
    shown = printable(str(path))
    raw = _read_bytes(path)
    fmt = options.format or detect_format(path, raw)
    _check_applies(options, fmt, shown)
    if fmt == "ulog":
        return parse_ulog(raw, scenario, options, name=shown, rotation_deg=rotation_deg,
                          trim_off_grid=trim_off_grid)
    if raw.startswith(ULOG_MAGIC):
        raise InputFileError(f"{shown}: is a PX4 ULog file, not a {fmt} CSV; read it with "
                             "--format ulog (or leave --format out)")
    text = _decode(raw, shown)
    columns, offset = None, 0.0
    if fmt == "gasflux":
        columns = gasflux_columns(_header_cells(text), options, scenario, shown)
        offset = options.takeoff_height_m
    return parse_log(text, scenario, name=shown, columns=columns, rotation_deg=rotation_deg,
                     height_offset_m=offset, log_format=fmt, trim_off_grid=trim_off_grid)


def _check_applies(options: LogOptions, fmt: str, shown: str) -> None:
    """Refuse an option set for another format than the log's: it would be ignored."""
    default = LogOptions()
    for owner, keys in _FORMAT_KEYS.items():
        for key in keys if owner != fmt else ():
            if getattr(options, key) != getattr(default, key):
                given = (f"{_FLAGS[key]} (or [log] {key})" if key in _FLAGS
                         else f"[log] {key}")
                raise InputFileError(f"{shown}: {given} applies to {owner} logs, and this log "
                                     f"is read as {fmt}, which has no use for it: leave it "
                                     f"out, or give --format {owner} if the log is one")


# -- ULog ------------------------------------------------------------------------------------

def parse_ulog(raw: bytes, scenario: Scenario, options: LogOptions, *, name: str,
               rotation_deg: float = 0.0, trim_off_grid: bool = False) -> FlightLog:
    """The gas readings of a PX4 ULog file with their positions (see the module notes).

    Parameters
    ----------
    raw : bytes
        The whole ``.ulg`` file.
    options : LogOptions
        ``gas_field`` (required), ``position_topic``, ``wind_topic``, ``ground_alt_m``,
        ``max_fix_gap_s``.
    name : str
        The file, for messages.
    rotation_deg, trim_off_grid
        As for :func:`read_flight_log`.

    Returns
    -------
    FlightLog
        One reading per gas sample that has a position; ``time_s`` in seconds since boot;
        ``line`` the 1-based sample number in the gas topic.

    Raises
    ------
    InputFileError
        pyulog missing (with how to install it), not a ULog, a topic or field missing
        (listing those the log has), or any value :func:`~fluxpilot.survey.logs.parse_log`
        refuses.
    """
    try:
        from pyulog import ULog
    except ImportError:
        raise InputFileError(f"{name}: reading PX4 ULog files needs the pyulog package: "
                             "pip install 'fluxpilot[ulog]' (or pip install pyulog)") from None
    try:
        from pyulog.exceptions import ULogException
    except ImportError:       # pyulog < 1.3 has no such module: its errors are the others
        ULogException = struct.error
    o = options
    if not raw.startswith(ULOG_MAGIC):     # before asking for the flags a ULog needs
        raise InputFileError(f"{name}: not a PX4 ULog file (it does not start with the ULog "
                             "header bytes)")
    if o.gas_field is None:
        raise InputFileError(f"{name}: a ULog needs the topic and field of the gas reading: "
                             "give --gas-field TOPIC.FIELD (or [log] gas_field)")
    if not scenario.site.has_origin:
        raise InputFileError(f"{name}: a ULog gives positions as latitude and longitude, but "
                             f"the scenario {scenario.name!r} has no site origin: add [site] "
                             "origin_lat_deg and origin_lon_deg, or give --origin LAT,LON")
    try:
        # pyulog reports skipped corrupt messages on stdout; keep them out of our output
        with contextlib.redirect_stdout(io.StringIO()):
            ulog = ULog(_BoundedReader(raw))
    except _RereadLoop:
        raise InputFileError(f"{name}: not a readable PX4 ULog file (damaged: pyulog's "
                             "recovery kept re-reading it, as it does for a message cut "
                             "short; the file may be truncated)") from None
    except (ULogException, struct.error, ValueError, IndexError, KeyError, OverflowError,
            UnicodeDecodeError, MemoryError) as exc:
        raise InputFileError(f"{name}: not a readable PX4 ULog file "
                             f"({type(exc).__name__}: {str(exc)[:120]})") from None
    topic, field = _split_field(o.gas_field)
    gas = _dataset(ulog, topic, name)
    if field not in gas.data:
        raise InputFileError(f"{name}: topic {topic} has no field {printable(field)[:80]} "
                             f"(fields: {', '.join(sorted(gas.data)[:40])})")
    pos = _dataset(ulog, o.position_topic, name)
    for f in ("lat", "lon", "alt"):
        if f not in pos.data:
            raise InputFileError(f"{name}: topic {o.position_topic} has no field {f}; a "
                                 "position topic needs lat, lon (degrees) and alt (m)")
    # a fix without a finite lat, lon and alt is no fix: the samples around it are placed
    # by the fixes either side, as across any gap (a NaN lon had carried, unwrapped, into
    # every later sample's longitude, and the error named a sample whose fixes were fine)
    fixed = np.isfinite(pos.data["lat"]) & np.isfinite(pos.data["lon"]) & np.isfinite(
        pos.data["alt"])
    # nor is one its estimator marks invalid: PX4's EKF2 (where its message has the flags)
    # goes on publishing positions, lat_lon_valid false, once a lost GPS outlasts its dead
    # reckoning; they drift, and had been taken without a word
    flags = [f for f in VALIDITY_FIELDS if f in pos.data]
    for f in flags:
        fixed &= pos.data[f] != 0
    good = f"finite{', valid' if flags else ''} lat, lon and alt"
    fix = {k: pos.data[k][fixed].astype(np.float64) for k in ("timestamp", "lat", "lon", "alt")}
    t_pos = fix["timestamp"] / 1e6
    t_gas = gas.data["timestamp"].astype(np.float64) / 1e6
    if t_pos.size < 2 or np.any(np.diff(t_pos) <= 0):
        bad = (int(np.flatnonzero(fixed)[np.argmax(np.diff(t_pos) <= 0) + 1]) + 1
               if t_pos.size >= 2 else None)
        raise InputFileError(f"{name}: {o.position_topic} needs at least two fixes with "
                             f"{good} and increasing timestamps "
                             + (f"(sample {bad} is not after the one before it)" if bad else
                                f"(it has {t_pos.size} of {fixed.size})"))

    # gas samples with a position: inside the fixes' time span, not in a long gap
    kept = np.flatnonzero((t_gas >= t_pos[0]) & (t_gas <= t_pos[-1]))
    if kept.size == 0:
        raise InputFileError(f"{name}: no {topic} sample falls within the {o.position_topic} "
                             f"fixes ({t_pos[0]:.3f} s to {t_pos[-1]:.3f} s since boot); the "
                             f"gas samples run from {t_gas.min():.3f} s to {t_gas.max():.3f} s")
    airborne = _airborne(ulog, t_gas)        # the land detector read once, for every sample
    # those taken in flight well beyond the fixes: told, not dropped without a word
    away = airborne & ((t_gas < t_pos[0] - o.max_fix_gap_s)
                       | (t_gas > t_pos[-1] + o.max_fix_gap_s))
    unfixed = (int(np.sum(away & (t_gas < t_pos[0]))), int(np.sum(away & (t_gas > t_pos[-1]))))
    flying = airborne[kept]
    if not flying.any():
        raise InputFileError(f"{name}: every {topic} sample with a position was taken on the "
                             "ground (vehicle_land_detected.landed); a survey log needs "
                             "readings in flight")
    kept = kept[flying]
    t = t_gas[kept]
    after = np.clip(np.searchsorted(t_pos, t, side="left"), 1, t_pos.size - 1)
    gap = t_pos[after] - t_pos[after - 1]
    long_gap = (gap > o.max_fix_gap_s) & (t != t_pos[after]) & (t != t_pos[after - 1])
    if long_gap.any():
        r = int(np.argmax(long_gap))
        a, b = t_pos[after[r] - 1], t_pos[after[r]]
        t_all = pos.data["timestamp"].astype(np.float64) / 1e6
        # the log has messages there, but without a position: said, not "no fix"
        finite = f" with {good}" if np.any(~fixed & (t_all > a) & (t_all < b)) else ""
        raise InputFileError(f"{name}, {topic} sample {int(kept[r]) + 1} (t = {t[r]:.3f} s): "
                             f"no position: {o.position_topic} has no fix{finite} from "
                             f"{a:.3f} s to {b:.3f} s, longer than max_fix_gap_s = "
                             f"{o.max_fix_gap_s:g} s")
    # placed (with any weight, as the positions are interpolated) by a fix the estimator
    # dead-reckoned: it drifts, so told of
    reckoned = np.zeros(t.size, dtype=bool)
    if "dead_reckoning" in pos.data:
        dr = (pos.data["dead_reckoning"][fixed] != 0).astype(np.float64)
        reckoned = np.interp(t, t_pos, dr) > 0
    lat = np.interp(t, t_pos, fix["lat"])
    lon_unwrapped = np.unwrap(fix["lon"], period=360.0)
    lon = (np.interp(t, t_pos, lon_unwrapped) + 180.0) % 360.0 - 180.0
    ground = _ground_alt_m(ulog, t_pos[0], fix["alt"][0], o, name)
    height = np.interp(t, t_pos, fix["alt"]) - ground

    columns = {"time": f"{topic}.timestamp", "lat": f"{o.position_topic}.lat",
               "lon": f"{o.position_topic}.lon",
               "alt_m": f"{o.position_topic}.alt - {ground:g} m", "co2_ppm": o.gas_field}
    table = {"time": t, "lat": lat, "lon": lon, "alt_m": height, "co2_ppm": gas.data[field][kept]}
    wind = _wind(ulog, o.wind_topic, t, name, max(o.max_fix_gap_s, WIND_GAP_S))
    if wind is not None:
        speed, direction, wind_topic = wind
        columns.update(wind_speed_m_s=f"{wind_topic}.windspeed_north/east (speed)",
                       wind_direction_deg=f"{wind_topic}.windspeed_north/east (direction)")
        table.update(wind_speed_m_s=speed, wind_direction_deg=direction)
    text = _table_text(table, columns)
    try:
        log = parse_log(text, scenario, name=name, columns=columns, rotation_deg=rotation_deg,
                        log_format="ulog", trim_off_grid=trim_off_grid)
    except InputFileError as exc:
        raise InputFileError(_samples_not_lines(str(exc), name, topic, kept, t)) from None
    # the table's line L (its header is line 1) is the gas sample kept[L - 2]; the reader
    # may have left out the flight to and from the grid at either end
    line = kept.astype(np.int64)[log.line - 2] + 1
    return dataclasses.replace(log, line=line, line_name=f"{topic} sample", unfixed=unfixed,
                               dead_reckoned=tuple(line[reckoned[log.line - 2]].tolist()))


VALIDITY_FIELDS = ("lat_lon_valid", "alt_valid")
"""A ULog position topic's flags (newer PX4s log them) whose false leaves a fix no fix."""


def _dataset(ulog, topic: str, name: str):
    try:
        return ulog.get_dataset(topic)
    except (KeyError, IndexError, ValueError):
        have = sorted({d.name for d in ulog.data_list})
        near = difflib.get_close_matches(topic, have, n=1, cutoff=0.6)
        hint = f"; did you mean '{near[0]}'?" if near else ""
        raise InputFileError(f"{name}: has no topic {printable(topic)[:80]}{hint} (topics: "
                             f"{', '.join(have[:40]) or 'none'})") from None


def _land_detector(ulog) -> tuple[np.ndarray, np.ndarray] | None:
    """PX4's ``vehicle_land_detected``: its times (s since boot) and ``landed`` flags, or
    None when the log has none."""
    try:
        d = ulog.get_dataset("vehicle_land_detected")
        tl = d.data["timestamp"].astype(np.float64) / 1e6
        landed = d.data["landed"]
    except (KeyError, IndexError, ValueError):
        return None
    return (tl, landed) if tl.size else None


def _airborne(ulog, t: np.ndarray) -> np.ndarray:
    """Whether the vehicle was flying at times ``t`` (s): PX4's last ``landed`` flag before
    each, its first before the first (as for the ground's altitude: a sample logged before
    it had been taken for one in flight, and warned of as without a position fix); True
    where the log has no ``vehicle_land_detected``."""
    detector = _land_detector(ulog)
    if detector is None:
        return np.ones(t.size, dtype=bool)
    tl, landed = detector
    last = np.searchsorted(tl, t, side="right") - 1
    return landed[np.maximum(last, 0)] == 0


def _ground_alt_m(ulog, t0: float, alt0: float, options: LogOptions, name: str) -> float:
    """The ground's altitude (m above mean sea level): ``ground_alt_m``, else the take-off
    point (``home_position.alt``), else the first fix's (``alt0`` m at ``t0`` s since
    boot), unless PX4's land detector says that fix was taken in the air (then the heights
    cannot be told: an error)."""
    if options.ground_alt_m is not None:
        return options.ground_alt_m
    with contextlib.suppress(KeyError, IndexError, ValueError):
        home = ulog.get_dataset("home_position").data["alt"]
        if home.size and math.isfinite(float(home[0])):
            return float(home[0])
    t0 = float(t0)
    detector = _land_detector(ulog)
    if detector is not None:
        tl, landed = detector
        last = int(np.searchsorted(tl, t0, side="right")) - 1
        # before the detector's first message, its first say stands for the take-off
        if not landed[max(last, 0)]:
            raise InputFileError(
                f"{name}: has no home_position and its first {options.position_topic} fix "
                f"(t = {t0:.3f} s) was taken in the air (vehicle_land_detected), so the "
                "ground's altitude is unknown and with it every reading's height: give "
                "[log] ground_alt_m, the take-off point's altitude above sea level in m")
    return float(alt0)


WIND_GAP_S = 10.0
"""Longest stretch (s) without a PX4 wind estimate that a reading may fall in, bridged by
interpolation (or ``max_fix_gap_s`` where longer): PX4 logs its wind at 1 Hz, and the
estimate varies slowly."""


def _wind(ulog, topic: str, t: np.ndarray, name: str, max_gap_s: float
          ) -> tuple[np.ndarray, np.ndarray, str] | None:
    """Speed (m/s) and from-direction (degrees) of PX4's wind estimate at times ``t`` (s),
    interpolated linearly between estimates at most ``max_gap_s`` apart and held for up to
    ``max_gap_s`` beyond the first and the last, and the topic they came from. The default
    ``topic`` is any of :data:`_WIND_TOPICS`, and None is returned when the log has none; a
    topic named otherwise must be there. A topic that is missing when named, or there but
    cannot give the wind at every sample, is an :class:`InputFileError`: left out
    silently, the plume would take the scenario's wind in its place."""
    if not topic:
        return None
    if topic == LogOptions.wind_topic:
        have = {d.name for d in ulog.data_list}
        topic = next((w for w in _WIND_TOPICS if w in have), None)
        if topic is None:
            return None
    w = _dataset(ulog, topic, name)
    off = ('; give [log] wind_topic = "" to read the log without its wind (the plume then '
           "takes the scenario's)")
    missing = [f for f in ("timestamp", "windspeed_north", "windspeed_east") if f not in w.data]
    if missing:
        raise InputFileError(f"{name}: topic {printable(topic)[:80]} has no field "
                             f"{', '.join(missing)} (it has {', '.join(sorted(w.data))[:200]}); "
                             f"PX4's wind estimate has windspeed_north and windspeed_east{off}")
    tw = w.data["timestamp"].astype(np.float64) / 1e6
    north = w.data["windspeed_north"].astype(np.float64)
    east = w.data["windspeed_east"].astype(np.float64)
    good = np.isfinite(north) & np.isfinite(east)
    tw, north, east = tw[good], north[good], east[good]
    if tw.size == 0 or np.any(np.diff(tw) <= 0):
        why = ("has no finite estimate" if tw.size == 0 else
               "has timestamps out of order")
        raise InputFileError(f"{name}: topic {printable(topic)[:80]} {why}{off}")
    if t[0] < tw[0] - max_gap_s or t[-1] > tw[-1] + max_gap_s:
        raise InputFileError(
            f"{name}: topic {printable(topic)[:80]}'s wind estimates run from {tw[0]:.3f} s to "
            f"{tw[-1]:.3f} s since boot and do not cover the gas samples' {t[0]:.3f} s to "
            f"{t[-1]:.3f} s (within {max_gap_s:g} s){off}")
    # a reading between two estimates further apart than max_fix_gap_s, as for the fixes
    after = np.clip(np.searchsorted(tw, t, side="left"), 1, max(tw.size - 1, 1))
    if tw.size > 1:
        gap = tw[after] - tw[after - 1]
        inside = (t > tw[0]) & (t < tw[-1]) & (t != tw[after]) & (t != tw[after - 1])
        long_gap = inside & (gap > max_gap_s)
        if long_gap.any():
            r = int(np.argmax(long_gap))
            raise InputFileError(
                f"{name}: topic {printable(topic)[:80]} has no finite wind estimate from "
                f"{tw[after[r] - 1]:.3f} s to {tw[after[r]]:.3f} s, longer than "
                f"{max_gap_s:g} s, and a gas sample at {t[r]:.3f} s falls in it{off}")
    n, e = np.interp(t, tw, north), np.interp(t, tw, east)
    # the estimate is the air's velocity (north, east); a wind "from" points the other way
    return np.hypot(n, e), wrap_degrees(np.degrees(np.arctan2(-e, -n))), topic


def _table_text(table: dict[str, np.ndarray], columns: dict[str, str]) -> str:
    """The samples as CSV text headed by the file's names: doubles written exactly (repr),
    float32 fields as their shortest decimal."""
    keys = list(table)
    cells = [[repr(float(v)) if a.dtype == np.float64 else str(v) for v in a]
             for a in (np.asarray(table[k]) for k in keys)]
    lines = [",".join(columns[k] for k in keys)]
    lines += [",".join(row) for row in zip(*cells)]
    return "\n".join(lines) + "\n"


def _samples_not_lines(message: str, name: str, topic: str, kept: np.ndarray,
                       t: np.ndarray) -> str:
    """A message of :func:`parse_log` about the laid-out table, with each ``line L`` (row
    ``L - 1`` of the table) told as the gas topic's sample and its time."""
    def where(m: re.Match) -> str:
        row = int(m.group(1)) - 2
        if not 0 <= row < kept.size:
            return "the table"
        return f"{topic} sample {int(kept[row]) + 1} (t = {t[row]:.3f} s)"
    if message.startswith(name):
        head, rest = name, message[len(name):]
        return head + re.sub(r"\bline (\d+)\b", where, rest)
    return message
