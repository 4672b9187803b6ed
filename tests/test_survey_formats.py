"""Practitioners' log formats (fluxpilot.survey.formats): GasFlux CSV and PX4 ULog files made
here, read to the same readings as our own CSV; every bad input one line, exit 2."""

import contextlib
import dataclasses
import datetime as dt
import io
import json
import math
import re
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from fluxpilot.cli.main import main
from fluxpilot.config import PAPER
from fluxpilot.config.scenario import Site
from fluxpilot.errors import InputFileError
from fluxpilot.model.footprint import build_footprint
from fluxpilot.survey import formats
from fluxpilot.survey import logs as fieldlog
from fluxpilot.survey.geo import local_to_lonlat
from fluxpilot.survey.simulate import simulate_log

README = Path(__file__).resolve().parents[1] / "README.md"
SITE = PAPER.replace(name="demo", site=Site(origin_lat_deg=59.94, origin_lon_deg=10.72))
SITE_TOML = 'name = "demo"\n[site]\norigin_lat_deg = 59.94\norigin_lon_deg = 10.72\n'
PATH = [(0, 9), (1, 9), (1, 8), (1, 8), (2, 8), (2, 7)]
BOOT_S = 60.0          # the ULog's readings start a minute after boot
GROUND_AMSL_M = 120.0


def _run(argv) -> tuple[int, str, str]:
    """The CLI in-process: exit status (argparse's too), stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:
            code = exc.code
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def flight():
    """A simulated flight: 6 observations x 12 readings at 0.1 Hz over SITE's plume."""
    return simulate_log(PATH, SITE, build_footprint(SITE), flux=250.0, rng=7)


@pytest.fixture
def site_toml(tmp_path):
    p = tmp_path / "site.toml"
    p.write_text(SITE_TOML)
    return p


# -- GasFlux CSV -----------------------------------------------------------------------------

GASFLUX_HEADER = "timestamp,latitude,longitude,height_ato,windspeed,winddir,temperature,pressure,ch4,co2"


def gasflux_text(log, scenario=SITE, *, rotation_deg=0.0, height="height_ato",
                 wind=(4.0, 320.0), jitter=True, air=(25.0, 1013.25)) -> str:
    """``log`` in GasFlux's input layout (its README: timestamp, latitude, longitude,
    height_ato, windspeed, winddir, temperature, pressure, one column per gas in ppm); the
    air (degrees C, hPa) by default the scenario's, so that the plume's ppm are ours."""
    lon, lat = local_to_lonlat(log.x_m, log.y_m, scenario.site, rotation_deg=rotation_deg)
    t0 = dt.datetime(2022, 9, 26, 2, 3, 0)
    rows = [GASFLUX_HEADER.replace("height_ato", height)]
    for r in range(len(log)):
        t = t0 + dt.timedelta(seconds=float(log.time_s[r]))
        rows.append(f"{t.isoformat(sep=' ')},{float(lat[r])!r},{float(lon[r])!r},"
                    f"{log.z_m[r]:g},{wind[0] + 0.01 * r * jitter:.2f},"
                    f"{(wind[1] + r * jitter) % 360:.1f},"
                    f"{air[0]:g},{air[1]:g},1.95,{log.co2_ppm[r]:.4f}")
    return "\n".join(rows) + "\n"


def test_a_gasflux_csv_gives_the_readings_of_our_csv(tmp_path, flight):
    p = tmp_path / "gasflux.csv"
    p.write_text(gasflux_text(flight))
    log = formats.read_flight_log(p, SITE)
    np.testing.assert_allclose(log.x_m, flight.x_m, atol=1e-6)
    np.testing.assert_allclose(log.y_m, flight.y_m, atol=1e-6)
    np.testing.assert_array_equal(log.z_m, flight.z_m)
    np.testing.assert_allclose(log.co2_ppm, flight.co2_ppm, atol=1e-4)
    np.testing.assert_array_equal(log.time_s, flight.time_s)     # ISO times from the first
    # the wind of every reading is kept, in m/s and degrees from north
    assert log.wind_speed_m_s is not None and log.wind_direction_deg is not None
    np.testing.assert_allclose(log.wind_speed_m_s, 4.0 + 0.01 * np.arange(len(log)), atol=1e-9)
    np.testing.assert_allclose(log.wind_direction_deg, (320.0 + np.arange(len(log))) % 360, atol=1e-9)
    # and the same observations as our format
    k = build_footprint(SITE)
    a, b = fieldlog.group_readings(log, SITE), fieldlog.group_readings(flight, SITE)
    np.testing.assert_array_equal(a.cell, b.cell)
    np.testing.assert_allclose(a.obs_ppm, b.obs_ppm, atol=1e-4)


def test_the_plume_is_taken_at_the_logs_temperature_and_pressure(tmp_path, flight):
    # ppm per g m^-3 scales with T / p: at 12 C and 795 hPa (some 2,000 m up) every
    # footprint is (285.15 / 298.15) (1013.25 / 795) = 1.219 times the scenario's, a bias
    # the flux took whole when the columns were ignored; our CSV carries them too
    p = tmp_path / "high.csv"
    p.write_text(gasflux_text(flight, air=(12.0, 795.0)))
    high = formats.read_flight_log(p, SITE)
    np.testing.assert_array_equal(high.temperature_c, 12.0)
    np.testing.assert_array_equal(high.pressure_hpa, 795.0)
    p.write_text(gasflux_text(flight), encoding="utf-8")
    sea = formats.read_flight_log(p, SITE)
    ratio = (285.15 / 298.15) * (1013.25 / 795.0)
    a, b = fieldlog.group_readings(high, SITE), fieldlog.group_readings(sea, SITE)
    np.testing.assert_allclose(a.footprint, ratio * b.footprint, rtol=1e-12)
    again = fieldlog.parse_log(fieldlog.format_log(high), SITE)
    np.testing.assert_array_equal(again.pressure_hpa, 795.0)
    np.testing.assert_allclose(fieldlog.group_readings(again, SITE).footprint, a.footprint,
                               rtol=1e-6)
    # a reading at 2e5 Pa is refused on its line and column
    p.write_text(gasflux_text(flight, air=(12.0, 2000.0)))
    with pytest.raises(InputFileError, match=r"line 2: pressure = '2000' is not allowed: out of "
                                             r"range; expected the air pressure in hPa, 300 to 1100"):
        formats.read_flight_log(p, SITE)


def test_gasflux_header_variants_and_the_gas_column(tmp_path, flight):
    # GasFlux before 2024 called the height altitude_ato; any other gas column by name
    text = gasflux_text(flight, height="altitude_ato")
    log = fieldlog.parse_log(text, SITE, columns=formats.gasflux_columns(
        GASFLUX_HEADER.replace("height_ato", "altitude_ato").split(","),
        formats.LogOptions(), SITE))
    np.testing.assert_array_equal(log.z_m, flight.z_m)
    p = tmp_path / "g.csv"
    p.write_text(text)
    ch4 = formats.read_flight_log(p, SITE, formats.LogOptions(gas_column="ch4"))
    np.testing.assert_array_equal(ch4.co2_ppm, 1.95)
    # a scenario's gas named in English finds GasFlux's column by formula: "methane" had
    # looked for a column named methane
    from dataclasses import replace

    methane = SITE.replace(gas=replace(SITE.gas, name="methane", molar_mass_g_mol=None))
    assert methane.gas.formula == "CH4" and SITE.gas.formula == "CO2"
    np.testing.assert_array_equal(formats.read_flight_log(p, methane).co2_ppm, 1.95)


def test_a_gasflux_log_without_wind_has_none(tmp_path, flight):
    text = gasflux_text(flight)
    lines = [",".join(c for n, c in enumerate(row.split(",")) if n not in (4, 5))
             for row in text.splitlines()]                         # no windspeed, no winddir
    log = fieldlog.parse_log("\n".join(lines) + "\n", SITE, columns=formats.gasflux_columns(
        lines[0].split(","), formats.LogOptions(), SITE))
    assert log.wind_speed_m_s is None and log.wind_direction_deg is None


@pytest.mark.parametrize("drop, fragment", [
    (5, "g.csv: the header has windspeed but no winddir (name it with [log] wind_dir_column)"),
    (4, "g.csv: the header has winddir but no windspeed (name it with [log] "
        "wind_speed_column)"),
])
def test_half_a_gasflux_wind_is_refused_not_replaced_by_the_scenarios(tmp_path, flight, drop,
                                                                      fragment):
    # read without its direction, the log's speeds had been dropped and the plume had taken
    # the scenario's wind: a flux off by the ratio of the two speeds, silently
    lines = [",".join(c for n, c in enumerate(row.split(",")) if n != drop)
             for row in gasflux_text(flight).splitlines()]
    path = tmp_path / "g.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputFileError) as exc:
        formats.read_flight_log(path, SITE)
    assert fragment in str(exc.value).replace(str(tmp_path) + "/", "")
    # the way out it names: the log read without its wind
    key = "wind_dir_column" if drop == 5 else "wind_speed_column"
    assert f'with [log] {key} = ""' in str(exc.value)
    log = formats.read_flight_log(path, SITE, formats.LogOptions(**{key: ""}))
    assert log.wind_speed_m_s is None and log.wind_direction_deg is None


@pytest.mark.parametrize("key, named", [("wind_dir_column", "wind_direction"),
                                        ("wind_speed_column", "wind_speed"),
                                        ("temperature_column", "temp_c"),
                                        ("pressure_column", "p_hpa"),
                                        ("time_column", "utc")])
def test_a_gasflux_column_named_in_the_log_map_must_be_in_the_header(tmp_path, flight, key,
                                                                      named):
    path = tmp_path / "g.csv"
    path.write_text(gasflux_text(flight))
    with pytest.raises(InputFileError) as exc:
        formats.read_flight_log(path, SITE, formats.LogOptions(**{key: named}))
    assert f"the header has no column '{named}', which [log] {key} names" in str(exc.value)


def test_one_column_named_for_two_of_ours_is_said_so(tmp_path, flight):
    # latitude_column = "longitude" had been "missing column longitude (longitude)", a
    # column the header has
    path = tmp_path / "g.csv"
    path.write_text(gasflux_text(flight))
    with pytest.raises(InputFileError, match="the column longitude is named for both latitude "
                                             "and longitude: name each of them its own"):
        formats.read_flight_log(path, SITE, formats.LogOptions(latitude_column="longitude"))


@pytest.mark.parametrize("column, value, fragment", [
    (1, "59.9x", "latitude = '59.9x' is not allowed: not a number"),
    (2, "", "longitude = '' is not allowed: the cell is empty"),
    (3, "-10", "height_ato = '-10' is not allowed: out of range; expected a height above ground"),
    (4, "-1", "windspeed = '-1' is not allowed: out of range; expected a wind speed in m/s, 0 to 50"),
    (5, "400", "winddir = '400' is not allowed: out of range"),
    (9, "nan", "co2 = 'nan' is not allowed: must be finite"),
    (0, "yesterday", "timestamp = 'yesterday' is not allowed: not a time"),
])
def test_a_bad_gasflux_cell_is_one_line_naming_its_file_line_and_column(tmp_path, flight,
                                                                       column, value, fragment):
    rows = gasflux_text(flight).splitlines()
    cells = rows[5].split(",")
    cells[column] = value
    rows[5] = ",".join(cells)
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputFileError) as exc:
        formats.read_flight_log(p, SITE)
    msg = str(exc.value)
    assert msg.startswith(f"{p}, line 6: ") and fragment in msg and "\n" not in msg


def test_a_gasflux_log_outside_the_domain_or_missing_a_column(tmp_path, flight):
    p = tmp_path / "g.csv"
    p.write_text(gasflux_text(flight).replace("height_ato", "height_agl"))
    with pytest.raises(InputFileError, match=r"line 1: missing column height_ato \(height"):
        formats.read_flight_log(p, SITE)
    far = SITE.replace(site=Site(origin_lat_deg=50.0, origin_lon_deg=10.72))
    p.write_text(gasflux_text(flight))
    with pytest.raises(InputFileError, match=r"line 2: latitude, longitude = .*outside the domain"):
        formats.read_flight_log(p, far)
    with pytest.raises(InputFileError, match="no site origin.*--origin") as err:
        formats.read_flight_log(p, PAPER)
    assert "x_m" not in str(err.value)        # a GasFlux CSV has no such columns to give


def test_heights_below_the_take_off_point_with_its_height_above_the_ground(tmp_path, flight):
    # GasFlux allows height_ato down to -200 m (its example data starts at -10): a take-off
    # from above the ground. Refused on its line with the key that says how high; read with
    # [log] takeoff_height_m as that much higher above the ground
    p = tmp_path / "low.csv"
    low = flight.__class__(**{**flight.__dict__, "z_m": flight.z_m - 15.0})
    p.write_text(gasflux_text(low))
    with pytest.raises(InputFileError, match=r"line 2: height_ato = '-5' is not allowed: out of "
                                             r"range.*\[log\] takeoff_height_m"):
        formats.read_flight_log(p, SITE)
    log = formats.read_flight_log(p, SITE, formats.LogOptions(takeoff_height_m=15.0))
    np.testing.assert_allclose(log.z_m, flight.z_m, atol=1e-12)
    with pytest.raises(InputFileError, match=r"takeoff_height_m = -1.0 is not allowed"):
        formats.LogOptions(takeoff_height_m=-1.0)


def test_a_log_without_the_wind_a_varying_scenario_needs_is_told_what_its_format_adds(
        tmp_path, flight):
    # every format had been told to "add the columns wind_speed_m_s and wind_direction_deg":
    # a GasFlux reader ignores such columns (the same error again), and a ULog has none
    from fluxpilot.config.distributions import Distribution

    varying = SITE.replace(weather=dataclasses.replace(
        SITE.weather, wind_direction_deg=Distribution("uniform", (300.0, 340.0), True)))
    rows = [r.split(",") for r in gasflux_text(flight).splitlines()]
    p = tmp_path / "nowind.csv"
    p.write_text("\n".join(",".join(r[:4] + r[6:]) for r in rows) + "\n")
    u = write_ulog(tmp_path / "nowind.ulg", ulog_topics(flight, wind=None))
    ours = tmp_path / "ours.csv"
    fieldlog.write_log(ours, flight)
    for path, options, said in [
            (p, None, "add GasFlux's columns windspeed and winddir (or name the log's with "
                      "[log] wind_speed_column and wind_dir_column)"),
            (u, ULOG_OPTIONS, "log PX4's wind estimate (the topic wind, or the one [log] "
                              "wind_topic names)"),
            (ours, None, "add the columns wind_speed_m_s and wind_direction_deg")]:
        log = formats.read_flight_log(path, varying, options)
        with pytest.raises(InputFileError, match=re.escape(said)):
            fieldlog.group_readings(log, varying)
    # a drift within the flight needs the measured wind too: the steady wind had been taken
    # for every observation without a word (a median of 115-284 for a true 250)
    drifting = SITE.replace(weather=dataclasses.replace(SITE.weather, direction_drift_deg=5.0))
    for path, options, said in [(p, None, "add GasFlux's columns windspeed and winddir"),
                                (ours, None, "add the columns wind_speed_m_s")]:
        log = formats.read_flight_log(path, drifting, options)
        with pytest.raises(InputFileError, match=r"drifts within a flight \(weather\."
                           r"direction_drift_deg = 5\) and the log measured none: "
                           + re.escape(said)):
            fieldlog.group_readings(log, drifting)
    # a GasFlux log with the wind is read
    g = tmp_path / "wind.csv"
    g.write_text(gasflux_text(flight))
    assert len(fieldlog.group_readings(formats.read_flight_log(g, varying), varying)) == 6


def test_ulog_heights_below_the_take_off_point_name_the_ulog_key(tmp_path, flight):
    # the hint had been GasFlux's [log] takeoff_height_m, which a ULog then refused
    low = flight.__class__(**{**flight.__dict__, "z_m": flight.z_m - 15.0})
    p = write_ulog(tmp_path / "low.ulg", ulog_topics(low))
    with pytest.raises(InputFileError, match=r"unless \[log\] ground_alt_m gives the "
                                             r"ground's altitude") as err:
        formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    assert "takeoff_height_m" not in str(err.value)
    o = dataclasses.replace(ULOG_OPTIONS, ground_alt_m=GROUND_AMSL_M - 15.0)
    np.testing.assert_allclose(formats.read_flight_log(p, SITE, o).z_m, flight.z_m, atol=1e-4)


# -- format detection and options ------------------------------------------------------------

@pytest.mark.parametrize("name, head, expected", [
    ("f.csv", b"timestamp,latitude,longitude,height_ato,co2\n", "gasflux"),
    ("f.csv", b"\xef\xbb\xbf\n Latitude , LONGITUDE,co2\n", "gasflux"),
    ("f.csv", b"x_m,y_m,z_m,co2_ppm\n", "fluxpilot"),
    ("f.csv", b"lat,lon,alt_m,co2_ppm\n", "fluxpilot"),
    ("f.ULG", b"", "ulog"),
    ("f.bin", formats.ULOG_MAGIC + b"\x01" + bytes(8), "ulog"),
    ("f.csv", b"", "fluxpilot"),
])
def test_detect_format(name, head, expected):
    assert formats.detect_format(name, head) == expected


def test_log_options_from_a_toml_log_table(tmp_path):
    p = tmp_path / "log.toml"
    p.write_text('[log]\nformat = "gasflux"\ngas_column = "CO2_dry"\nheight_column = "agl"\n'
                 'ground_alt_m = 35\n')
    o = formats.load_log_options(p, gas_column=None, gas_field="gas.c")
    assert (o.format, o.gas_column, o.height_column, o.ground_alt_m, o.gas_field) == \
        ("gasflux", "CO2_dry", "agl", 35.0, "gas.c")
    assert formats.load_log_options(p, gas_column="ch4").gas_column == "ch4"   # options win


@pytest.mark.parametrize("text, fragment", [
    ("[log]\ngas_colum = 'x'\n", "[log] gas_colum is not a known key; did you mean 'gas_column'?"),
    ("[log]\nformat = 'csv'\n", "log format 'csv' is not known; expected one of fluxpilot, gasflux, ulog"),
    ("[log]\nground_alt_m = 'high'\n", "[log] ground_alt_m = 'high' is not allowed: expected a number"),
    ("[log]\nground_alt_m = nan\n", "ground_alt_m = nan is not allowed"),
    ("[log]\nmax_fix_gap_s = 0\n", "max_fix_gap_s = 0.0 is not allowed"),
    ("[log]\ngas_field = 'co2'\n", "write it as TOPIC.FIELD"),
    ("[log]\ngas_column = 3\n", "gas_column = 3 is not allowed: expected a string"),
    ("[log]\ngas_column = 'a,b'\n", "a column or topic name"),
    ("[site]\nx = 1\n", "needs a [log] table"),
    # another table had been ignored without a word
    ("[log]\ngas_column = 'co2'\n[other]\nx = 1\n",
     "other is not allowed: a log options file holds one [log] table and nothing else"),
    ("[log\n", "not valid TOML"),
])
def test_bad_log_options_are_one_line(tmp_path, text, fragment):
    p = tmp_path / "log.toml"
    p.write_text(text)
    with pytest.raises(InputFileError) as exc:
        formats.load_log_options(p)
    assert fragment in str(exc.value) and str(exc.value).startswith(str(p))


# -- PX4 ULog --------------------------------------------------------------------------------

_ULOG_CODES = {"uint64_t": "Q", "double": "d", "float": "f", "uint8_t": "B", "bool": "?"}


def write_ulog(path, topics: dict, *, start_us: int = 0) -> Path:
    """A minimal ULog file after the spec (docs.px4.io, "ULog File Format", version 1).

    ``topics`` maps a topic name to ``(fields, rows)``: fields ``[(type, name), ...]`` with
    ``("uint64_t", "timestamp")`` first, rows tuples of values. Written: the 16-byte header,
    a flag-bits message, one format message per topic, then per topic a subscription
    ('A', multi id 0) and its data messages ('D'), all in time order.
    """
    out = bytearray(formats.ULOG_MAGIC + b"\x01" + struct.pack("<Q", start_us))

    def message(kind: str, payload: bytes) -> None:
        out.extend(struct.pack("<HB", len(payload), ord(kind)) + payload)

    message("B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
    key = b"char[3] sys_name"
    message("I", bytes([len(key)]) + key + b"PX4")
    for name, (fields, _) in topics.items():
        message("F", (name + ":" + "".join(f"{t} {f};" for t, f in fields)).encode())
    for msg_id, name in enumerate(topics):
        message("A", struct.pack("<BH", 0, msg_id) + name.encode())
    data = []
    for msg_id, (fields, rows) in enumerate(topics.values()):
        code = "<" + "".join(_ULOG_CODES[t] for t, _ in fields)
        data += [(row[0], msg_id, struct.pack(code, *row)) for row in rows]
    for _, msg_id, payload in sorted(data, key=lambda d: d[:2]):
        message("D", struct.pack("<H", msg_id) + payload)
    Path(path).write_bytes(bytes(out))
    return Path(path)


POSITION = [("uint64_t", "timestamp"), ("double", "lat"), ("double", "lon"), ("float", "alt"),
            ("float", "terrain_alt"), ("bool", "terrain_alt_valid")]
GAS = [("uint64_t", "timestamp"), ("float", "co2_ppm"), ("float", "ch4_ppm")]
GROUND_READINGS = 3    # gas samples on the ground before take-off


def _us(t_s) -> int:
    return int(round((BOOT_S + t_s) * 1e6))


def ulog_topics(log, scenario=SITE, *, fix_s=0.5, gas=None, wind=(-3.0, -4.0), home=True,
                landed=True, rotation_deg=0.0) -> dict:
    """A PX4 log of ``log``'s flight: fixes every ``fix_s`` along the path through the
    readings, the gas at the readings (after GROUND_READINGS on the ground), PX4's wind."""
    t_end = float(log.time_s[-1])
    t_fix = np.arange(-10.0, t_end + 5.0 + fix_s / 2, fix_s)
    x = np.interp(t_fix, log.time_s, log.x_m)
    y = np.interp(t_fix, log.time_s, log.y_m)
    z = np.where(t_fix < 0, 0.0, np.interp(t_fix, log.time_s, log.z_m))
    lon, lat = local_to_lonlat(x, y, scenario.site, rotation_deg=rotation_deg)
    topics = {"vehicle_global_position": (POSITION, [
        (_us(t), float(a), float(o), GROUND_AMSL_M + float(h), 0.0, False)
        for t, a, o, h in zip(t_fix, lat, lon, z)])}
    values = log.co2_ppm if gas is None else gas
    ground = [(_us(-5.0 + k), 399.0, 1.9) for k in range(GROUND_READINGS)]
    topics["sensor_gas"] = (GAS, ground + [(_us(t), float(c), 1.95)
                                           for t, c in zip(log.time_s, values)])
    if home:
        topics["home_position"] = ([("uint64_t", "timestamp"), ("double", "lat"),
                                    ("double", "lon"), ("float", "alt")],
                                   [(_us(-8.0), float(lat[0]), float(lon[0]), GROUND_AMSL_M)])
    if landed:
        topics["vehicle_land_detected"] = ([("uint64_t", "timestamp"), ("bool", "landed")],
                                           [(_us(-9.0), True), (_us(-0.5), False)])
    if wind is not None:
        topics["wind"] = ([("uint64_t", "timestamp"), ("float", "windspeed_north"),
                           ("float", "windspeed_east")],
                          [(_us(t), wind[0], wind[1]) for t in np.arange(-10.0, t_end + 6, 1.0)])
    return topics


ULOG_OPTIONS = formats.LogOptions(gas_field="sensor_gas.co2_ppm")


def test_a_ulog_gives_the_readings_of_our_csv(tmp_path, flight):
    p = write_ulog(tmp_path / "flight.ulg", ulog_topics(flight))
    log = formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    assert len(log) == len(flight)          # the readings on the ground are left out
    np.testing.assert_allclose(log.x_m, flight.x_m, atol=1e-6)
    np.testing.assert_allclose(log.y_m, flight.y_m, atol=1e-6)
    np.testing.assert_allclose(log.z_m, flight.z_m, atol=1e-4)   # alt - home_position.alt
    np.testing.assert_allclose(log.co2_ppm, flight.co2_ppm.astype(np.float32), rtol=1e-7)
    np.testing.assert_allclose(log.time_s, BOOT_S + flight.time_s, atol=1e-6)
    # PX4's wind (-3 north, -4 east: air moving south-west) blows from 53.13 degrees at 5 m/s
    np.testing.assert_allclose(log.wind_speed_m_s, 5.0, rtol=1e-6)
    np.testing.assert_allclose(log.wind_direction_deg, np.degrees(np.arctan2(4, 3)), rtol=1e-6)
    np.testing.assert_array_equal(log.line, np.arange(len(flight)) + GROUND_READINGS + 1)
    k = build_footprint(SITE)
    a, b = fieldlog.group_readings(log, SITE), fieldlog.group_readings(flight, SITE)
    np.testing.assert_array_equal(a.cell, b.cell)
    np.testing.assert_allclose(a.obs_ppm, b.obs_ppm, rtol=1e-6)


def test_a_ulog_armed_off_the_grid_is_read_from_its_first_sample_on_it(tmp_path, flight):
    # the drone took off 30 m west of the grid: its first airborne samples lie off it, and
    # the whole log had been refused (a ULog cannot be trimmed by hand)
    n = 3
    off = fieldlog.FlightLog(
        np.concatenate([np.full(n, -30.0), flight.x_m]), np.concatenate([np.full(n, flight.y_m[0]),
                                                                        flight.y_m]),
        np.concatenate([np.full(n, 5.0), flight.z_m]),
        np.concatenate([np.full(n, 401.0), flight.co2_ppm]),
        time_s=np.concatenate([10.0 * np.arange(n), flight.time_s + 10.0 * n]))
    p = write_ulog(tmp_path / "off.ulg", ulog_topics(off))
    with pytest.raises(InputFileError, match=rf"sensor_gas sample {GROUND_READINGS + 1} .* "
                       rf"before sensor_gas sample {GROUND_READINGS + n + 1} \(t = .*\), the "
                       "first on it"):
        formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    log = formats.read_flight_log(p, SITE, ULOG_OPTIONS, trim_off_grid=True)
    assert log.left_out == (n, 0) and len(log) == len(flight)
    np.testing.assert_allclose(log.x_m, flight.x_m, atol=1e-6)
    # the gas samples' own numbers, past the ground's and the flight to the grid
    np.testing.assert_array_equal(log.line, np.arange(len(flight)) + GROUND_READINGS + n + 1)
    assert f"{n} readings off the grid are left out" in log.describe_left_out()
    assert f"before sensor_gas sample {GROUND_READINGS + n + 1} (the first" in \
        log.describe_left_out()


def test_ulog_heights_from_home_from_the_first_fix_or_as_given(tmp_path, flight):
    p = write_ulog(tmp_path / "f.ulg", ulog_topics(flight, home=False, wind=None))
    log = formats.read_flight_log(p, SITE, ULOG_OPTIONS)       # the first fix: on the ground
    np.testing.assert_allclose(log.z_m, flight.z_m, atol=1e-4)
    assert log.wind_speed_m_s is None and log.wind_direction_deg is None
    o = formats.LogOptions(gas_field="sensor_gas.co2_ppm", ground_alt_m=GROUND_AMSL_M - 2.5)
    np.testing.assert_allclose(formats.read_flight_log(p, SITE, o).z_m, flight.z_m + 2.5,
                               atol=1e-4)
    # a log that starts in the air, with no home position: its first fix is no ground, and
    # heights from it put the readings near the ground (a flux near 1e-20 before)
    topics = ulog_topics(flight, home=False, wind=None)
    fields, rows = topics["vehicle_global_position"]
    topics["vehicle_global_position"] = (fields, [r for r in rows if r[0] > _us(5.0)])
    p = write_ulog(tmp_path / "air.ulg", topics)
    with pytest.raises(InputFileError, match=r"first vehicle_global_position fix \(t = .*\) was "
                                             r"taken in the air .* give \[log\] ground_alt_m"):
        formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    o = formats.LogOptions(gas_field="sensor_gas.co2_ppm", ground_alt_m=GROUND_AMSL_M)
    assert formats.read_flight_log(p, SITE, o).z_m.min() > 5.0


def test_ulog_gas_before_the_first_fix_is_left_out(tmp_path, flight):
    topics = ulog_topics(flight, landed=False)
    fields, rows = topics["sensor_gas"]
    topics["sensor_gas"] = (fields, [(_us(-30.0), 400.0, 1.9)] + rows)   # before any fix
    log = formats.read_flight_log(write_ulog(tmp_path / "f.ulg", topics), SITE, ULOG_OPTIONS)
    # no land detector: the ground readings stay (heights 0), the one without a fix goes
    assert len(log) == len(flight) + GROUND_READINGS
    assert log.line[0] == 2
    # and is told of: the log has no land detector to put it on the ground
    assert log.unfixed == (1, 0) and log.describe_left_out() == (
        f"{tmp_path / 'f.ulg'}: 1 sensor_gas sample lies further than max_fix_gap_s outside "
        "the position fixes, not on the ground as far as the log tells, and is left out for "
        "want of a position (a GPS lost?): 1 before the first fix")
    assert dataclasses.replace(log, unfixed=(2, 3)).describe_left_out().endswith(
        "5 sensor_gas samples lie further than max_fix_gap_s outside the position fixes, not "
        "on the ground as far as the log tells, and are left out for want of a position (a "
        "GPS lost?): 2 before the first fix and 3 after the last")
    # one within max_fix_gap_s of the first fix is not told of (it is only just before it)
    topics = ulog_topics(flight, landed=False)
    fields, rows = topics["vehicle_global_position"]
    topics["vehicle_global_position"] = (fields, [r for r in rows if r[0] >= _us(-4.6)])
    log = formats.read_flight_log(write_ulog(tmp_path / "h.ulg", topics), SITE, ULOG_OPTIONS)
    assert len(log) == len(flight) + GROUND_READINGS - 1 and log.unfixed == (0, 0)
    # where the land detector's first say is "landed", one before it is on the ground too
    topics = ulog_topics(flight)
    fields, rows = topics["sensor_gas"]
    topics["sensor_gas"] = (fields, [(_us(-30.0), 400.0, 1.9)] + rows)
    log = formats.read_flight_log(write_ulog(tmp_path / "g.ulg", topics), SITE, ULOG_OPTIONS)
    assert log.unfixed == (0, 0) and log.describe_left_out() is None


def test_ulog_samples_in_flight_past_the_last_fix_are_left_out_with_a_warning(tmp_path,
                                                                              flight):
    # a GPS lost for the last third of a flight had cut the log short without a word:
    # `next` put the drone at its last fix's cell, `infer` averaged 9 observations of 16
    plain = formats.read_flight_log(write_ulog(tmp_path / "f.ulg", ulog_topics(flight)), SITE,
                                    ULOG_OPTIONS)
    assert plain.unfixed == (0, 0) and plain.describe_left_out() is None
    topics = ulog_topics(flight)
    fields, rows = topics["vehicle_global_position"]
    cut = float(flight.time_s[47])
    topics["vehicle_global_position"] = (fields, [r for r in rows if r[0] <= _us(cut)])
    p = write_ulog(tmp_path / "lost.ulg", topics)
    log = formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    assert len(log) == 48 and log.unfixed == (0, len(flight) - 48)
    assert log.describe_left_out() == (
        f"{p}: {len(flight) - 48} sensor_gas samples lie further than max_fix_gap_s outside "
        "the position fixes, not on the ground as far as the log tells, and are left out for "
        f"want of a position (a GPS lost?): {len(flight) - 48} after the last fix")
    # those the land detector puts on the ground are not counted: landed 100 s after the cut
    fields, rows = topics["vehicle_land_detected"]
    topics["vehicle_land_detected"] = (fields, rows + [(_us(cut + 100.0), True)])
    log = formats.read_flight_log(write_ulog(tmp_path / "landed.ulg", topics), SITE,
                                  ULOG_OPTIONS)
    flown = int(np.sum((flight.time_s > cut + 1.0) & (flight.time_s < cut + 100.0)))
    assert 0 < flown < len(flight) - 48 and log.unfixed == (0, flown)


def test_a_ulog_fix_without_finite_values_is_no_fix(tmp_path, flight):
    # a NaN longitude, unwrapped, had carried into every later sample's, and the error named
    # a sample whose own fixes were fine
    ref = formats.read_flight_log(write_ulog(tmp_path / "f.ulg", ulog_topics(flight)), SITE,
                                  ULOG_OPTIONS)
    topics = ulog_topics(flight, home=False)
    fields, rows = topics["vehicle_global_position"]
    rows = [list(r) for r in rows]
    rows[0][3] = np.nan                                  # the first fix's alt: no ground
    for k, i in enumerate((100, 400, 900)):              # a lat, a lon, an alt in flight
        rows[i][1 + k] = np.nan
    topics["vehicle_global_position"] = (fields, [tuple(r) for r in rows])
    log = formats.read_flight_log(write_ulog(tmp_path / "nan.ulg", topics), SITE, ULOG_OPTIONS)
    assert len(log) == len(ref) and log.unfixed == (0, 0)
    for f in ("x_m", "y_m", "z_m"):
        np.testing.assert_allclose(getattr(log, f), getattr(ref, f), atol=1e-4)
    # a gap of fixes without a position: the log has fixes there, so not "no fix"
    topics["vehicle_global_position"] = (fields, [
        (r[0], r[1], r[2], np.nan, *r[4:]) if _us(100.0) <= r[0] <= _us(103.0) else tuple(r)
        for r in rows[1:]])
    with pytest.raises(InputFileError, match=r"no position: vehicle_global_position has no fix "
                       r"with finite lat, lon and alt from 159\.500 s to 163\.500 s"):
        formats.read_flight_log(write_ulog(tmp_path / "alt.ulg", topics), SITE, ULOG_OPTIONS)
    # the first finite fix is the ground's only where it was taken on the ground
    topics["vehicle_global_position"] = (fields, [
        (r[0], np.nan, *r[2:]) if r[0] < _us(3.0) else tuple(r) for r in rows])
    with pytest.raises(InputFileError, match=r"its first vehicle_global_position fix \(t = "
                       r"63\.000 s\) was taken in the air"):
        formats.read_flight_log(write_ulog(tmp_path / "air.ulg", topics), SITE, ULOG_OPTIONS)
    # a repeated time stamp is named by its sample in the topic, the NaN fixes counted
    twice = [tuple(r) for r in rows]
    twice[50] = (twice[49][0], *twice[50][1:])
    topics["vehicle_global_position"] = (fields, twice)
    with pytest.raises(InputFileError, match=r"\(sample 51 is not after the one before it\)"):
        formats.read_flight_log(write_ulog(tmp_path / "twice.ulg", topics), SITE, ULOG_OPTIONS)
    topics["vehicle_global_position"] = (fields, [(r[0], np.nan, *r[2:]) for r in rows])
    with pytest.raises(InputFileError, match=r"vehicle_global_position needs at least two fixes "
                       r"with finite lat, lon and alt and increasing timestamps \(it has 0 of "
                       rf"{len(rows)}\)"):
        formats.read_flight_log(write_ulog(tmp_path / "none.ulg", topics), SITE, ULOG_OPTIONS)


FLAGS = [("bool", "lat_lon_valid"), ("bool", "alt_valid"), ("bool", "dead_reckoning")]


def _flagged(topics, flags) -> dict:
    """``topics`` with PX4's validity and dead-reckoning flags on each position fix:
    ``flags(t_s)`` gives a fix at flight time ``t_s`` its (lat_lon_valid, alt_valid,
    dead_reckoning)."""
    fields, rows = topics["vehicle_global_position"]
    return {**topics, "vehicle_global_position": (fields + FLAGS, [
        (*r, *flags(r[0] / 1e6 - BOOT_S)) for r in rows])}


def test_a_ulog_fix_its_estimator_marks_invalid_is_no_fix(tmp_path, flight):
    # newer PX4s go on publishing a drifting position, lat_lon_valid false, once a lost GPS
    # outlasts the estimator's dead reckoning; it had been taken without a word
    ref = formats.read_flight_log(write_ulog(tmp_path / "f.ulg", ulog_topics(flight)), SITE,
                                  ULOG_OPTIONS)
    topics = ulog_topics(flight)
    valid = formats.read_flight_log(write_ulog(tmp_path / "v.ulg", _flagged(
        topics, lambda t: (True, True, False))), SITE, ULOG_OPTIONS)
    for f in ("x_m", "y_m", "z_m"):
        np.testing.assert_array_equal(getattr(valid, f), getattr(ref, f))
    assert valid.describe_left_out() is None
    # a fix every 1.5 s marked invalid, its lat and lon or its alt off by far: read as if
    # the log had not got it
    fields, rows = topics["vehicle_global_position"]
    gone = {**topics, "vehicle_global_position": (fields, rows[::3] + rows[2::3])}
    gone["vehicle_global_position"][1].sort()
    without = formats.read_flight_log(write_ulog(tmp_path / "gone.ulg", gone), SITE,
                                      ULOG_OPTIONS)
    for which in (0, 1):
        off = [(r[0], r[1] + 0.01 * (which == 0), r[2] - 0.01 * (which == 0),
                r[3] + 80.0 * (which == 1), *r[4:]) if k % 3 == 1 else r
               for k, r in enumerate(rows)]
        bad = _flagged({**topics, "vehicle_global_position": (fields, off)}, lambda t: (
            which == 1 or round((t + 10.0) / 0.5) % 3 != 1,
            which == 0 or round((t + 10.0) / 0.5) % 3 != 1, False))
        log = formats.read_flight_log(write_ulog(tmp_path / f"bad{which}.ulg", bad), SITE,
                                      ULOG_OPTIONS)
        assert len(log) == len(ref)
        for f in ("x_m", "y_m", "z_m"):
            np.testing.assert_array_equal(getattr(log, f), getattr(without, f))
    # a stretch of invalid fixes is a gap, named as one of fixes the log has
    gap = _flagged(topics, lambda t: (not 100.0 <= t <= 103.0, True, False))
    with pytest.raises(InputFileError, match=r"no position: vehicle_global_position has no fix "
                       r"with finite, valid lat, lon and alt from 159\.500 s to 163\.500 s"):
        formats.read_flight_log(write_ulog(tmp_path / "gap.ulg", gap), SITE, ULOG_OPTIONS)
    none = _flagged(topics, lambda t: (False, True, False))
    with pytest.raises(InputFileError, match=r"needs at least two fixes with finite, valid lat, "
                       r"lon and alt and increasing timestamps \(it has 0 of"):
        formats.read_flight_log(write_ulog(tmp_path / "none.ulg", none), SITE, ULOG_OPTIONS)


def test_ulog_readings_placed_by_dead_reckoned_fixes_are_kept_with_a_warning(tmp_path, flight):
    topics = _flagged(ulog_topics(flight), lambda t: (True, True, 100.0 <= t <= 140.0))
    p = write_ulog(tmp_path / "dr.ulg", topics)
    log = formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    assert len(log) == len(flight)
    # the readings at 100, 110 and 140 s lie on such fixes; the one at 150 s does not, nor
    # the one at 90 s, whose fix after (90.5 s) is not dead-reckoned
    assert log.dead_reckoned == tuple(GROUND_READINGS + k + 1 for k in (10, 11, 12))
    assert log.describe_left_out() == (
        f"{p}: 3 readings (sensor_gas samples 14 to 16) are placed by positions the flight "
        "controller dead-reckoned (dead_reckoning: no GPS or other aid), which drift: check "
        "where they were taken")
    one = formats.read_flight_log(write_ulog(tmp_path / "one.ulg", _flagged(
        ulog_topics(flight), lambda t: (True, True, 109.6 < t < 110.4))), SITE, ULOG_OPTIONS)
    assert one.dead_reckoned == (15,) and one.describe_left_out().endswith(
        "1 reading (sensor_gas sample 15) is placed by positions the flight controller "
        "dead-reckoned (dead_reckoning: no GPS or other aid), which drift: check where they "
        "were taken")
    # a fix before a reading gives it its position with some weight (fixes at 109.7 and
    # 110.4 s); none where the reading lies on the fix after it (at 109.5 and 110 s)
    for fix_s, dead, expected in ((0.7, (109.6, 109.8), (15,)), (0.5, (109.4, 109.6), ())):
        near = formats.read_flight_log(write_ulog(tmp_path / "near.ulg", _flagged(
            ulog_topics(flight, fix_s=fix_s), lambda t: (True, True, dead[0] < t < dead[1]))),
            SITE, ULOG_OPTIONS)
        assert near.dead_reckoned == expected
    # under an inlet lag a reading sits where the drone was 5 s before: the one at 150 s
    # is placed between those at 140 (dead-reckoned) and 150 s; it had kept the numbers
    assert fieldlog.shift_for_lag(log, 5.0).dead_reckoned == (14, 15, 16, 17)
    assert fieldlog.shift_for_lag(log, 0.0).dead_reckoned == (14, 15, 16)
    # stretches apart are named apart (it had said "2 readings (samples 14 to 58)")
    for lines, words in (((14, 15, 16, 58), "sensor_gas samples 14 to 16 and 58"),
                         ((1, 3, 5, 7, 9, 10), "sensor_gas samples 1, 3, 5 and 2 more stretches")):
        assert f"({words}) are placed by" in dataclasses.replace(
            log, dead_reckoned=lines).describe_left_out()


def test_infer_names_the_readings_its_inlet_lag_places_at_dead_reckoned_positions(
        tmp_path, flight, site_toml):
    # the warning had named the readings as logged, not as the lag places them
    p = write_ulog(tmp_path / "dr.ulg", _flagged(ulog_topics(flight), lambda t: (
        True, True, 100.0 <= t <= 140.0)))
    for lag, said in ((None, "3 readings (sensor_gas samples 14 to 16)"),
                      (5.0, "4 readings (sensor_gas samples 14 to 17)")):
        code, _, err = _run(["infer", p, "--scenario", site_toml, "--gas-field",
                             "sensor_gas.co2_ppm", *(["--lag-s", lag] if lag else [])])
        assert code == 0, err
        assert f"{said} are placed by positions the flight controller" in err


def test_next_under_a_lag_warns_of_a_drone_placed_by_a_dead_reckoned_fix(
        tmp_path, flight, site_toml):
    # under a lag next puts the drone at its last reading's own fix, which no reading is
    # placed by yet: a dead-reckoned one had set the drone's cell without a word (the
    # warning names the readings the lag places at such fixes, here none)
    end = flight.time_s[-1]
    p = write_ulog(tmp_path / "dr.ulg", _flagged(ulog_topics(flight), lambda t: (
        True, True, t >= end - 2.0)))
    last = int(formats.read_flight_log(p, SITE, ULOG_OPTIONS).line[-1])
    args = ["next", "grid", "--log", p, "--scenario", site_toml, "--gas-field",
            "sensor_gas.co2_ppm", "--json"]
    code, out, err = _run(args + ["--lag-s", "20"])
    assert code == 0, err
    said = [w for w in json.loads(out)["warnings"] if "dead-reckoned" in w]
    assert said == [f"{p}: the drone's position, the fix of its last reading (sensor_gas sample "
                    f"{last}), is one the flight controller dead-reckoned (dead_reckoning: no "
                    "GPS or other aid), which drifts: check that the drone is at cell "
                    f"{tuple(json.loads(out)['drone_cell'])}, where the next waypoint is flown "
                    "from"]
    # without a lag the last reading is placed by that fix, and its warning says so
    code, out, err = _run(args)
    said = [w for w in json.loads(out)["warnings"] if "dead-reckoned" in w]
    assert code == 0 and len(said) == 1 and f"(sensor_gas sample {last}) is placed" in said[0]


def test_a_bad_ulog_value_names_the_sample_and_its_time(tmp_path, flight):
    gas = flight.co2_ppm.copy()
    gas[7] = np.nan
    p = write_ulog(tmp_path / "flight.ulg", ulog_topics(flight, gas=gas))
    with pytest.raises(InputFileError) as exc:
        formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    t = BOOT_S + flight.time_s[7]
    assert str(exc.value) == (
        f"{p}, sensor_gas sample {7 + GROUND_READINGS + 1} (t = {t:.3f} s): sensor_gas.co2_ppm "
        "= 'nan' is not allowed: must be finite; expected a concentration in ppm, 0 to 100000")


def test_a_ulog_flight_outside_the_domain(tmp_path, flight):
    p = write_ulog(tmp_path / "f.ulg", ulog_topics(flight))
    far = SITE.replace(site=Site(origin_lat_deg=59.95, origin_lon_deg=10.72))
    with pytest.raises(InputFileError, match=r"sensor_gas sample 4 \(t = 60\.000 s\): "
                       r"vehicle_global_position.lat, vehicle_global_position.lon = .* "
                       "outside the domain"):
        formats.read_flight_log(p, far, ULOG_OPTIONS)


def test_a_gap_in_the_position_fixes(tmp_path, flight):
    topics = ulog_topics(flight)
    fields, rows = topics["vehicle_global_position"]
    topics["vehicle_global_position"] = (fields, [r for r in rows
                                                  if not _us(30.0) < r[0] < _us(45.0)])
    p = write_ulog(tmp_path / "f.ulg", topics)
    with pytest.raises(InputFileError, match=r"sensor_gas sample 8 \(t = 100\.000 s\): no "
                       r"position: vehicle_global_position has no fix from 90\.000 s to "
                       r"105\.000 s, longer than max_fix_gap_s = 1 s"):
        formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    o = formats.LogOptions(gas_field="sensor_gas.co2_ppm", max_fix_gap_s=20.0)
    assert len(formats.read_flight_log(p, SITE, o)) == len(flight)


@pytest.mark.parametrize("options, fragment", [
    (formats.LogOptions(), "needs the topic and field of the gas reading: give --gas-field"),
    (formats.LogOptions(gas_field="sensor_gaz.co2_ppm"),
     "has no topic sensor_gaz; did you mean 'sensor_gas'? (topics: home_position, sensor_gas,"),
    (formats.LogOptions(gas_field="sensor_gas.co2"),
     "topic sensor_gas has no field co2 (fields: ch4_ppm, co2_ppm, timestamp)"),
    (formats.LogOptions(gas_field="sensor_gas.co2_ppm", position_topic="vehicle_gps_position"),
     "has no topic vehicle_gps_position"),
])
def test_ulog_topics_and_fields_that_are_not_there(tmp_path, flight, options, fragment):
    p = write_ulog(tmp_path / "f.ulg", ulog_topics(flight))
    with pytest.raises(InputFileError) as exc:
        formats.read_flight_log(p, SITE, options)
    assert fragment in str(exc.value)


def test_a_ulog_wind_estimate_that_cannot_give_every_readings_wind_is_an_error(tmp_path, flight):
    # left out silently, the plume would have taken the scenario's wind in its place
    t_end = float(flight.time_s[-1])
    fields = [("uint64_t", "timestamp"), ("float", "windspeed_north"), ("float", "windspeed_east")]
    cases = [
        ([(_us(t), -3.0, -4.0) for t in np.arange(20.0, t_end + 6, 1.0)],
         "do not cover the gas samples"),
        ([(_us(t), -3.0, -4.0) for t in np.arange(-10.0, t_end - 30.0, 1.0)],
         "do not cover the gas samples"),
        ([(_us(t), math.nan, -4.0) for t in np.arange(-10.0, t_end + 6, 1.0)],
         "has no finite estimate"),
        ([(_us(t), -3.0, -4.0) for t in np.arange(-10.0, t_end + 6, 1.0)
          if not 100.0 < t < 600.0], "has no finite wind estimate from"),
        ([(_us(t), -3.0 if not 100.0 < t < 600.0 else math.nan, -4.0)
          for t in np.arange(-10.0, t_end + 6, 1.0)], "has no finite wind estimate from"),
    ]
    for rows, fragment in cases:
        topics = ulog_topics(flight, wind=None)
        topics["wind"] = (fields, rows)
        p = write_ulog(tmp_path / "f.ulg", topics)
        with pytest.raises(InputFileError) as exc:
            formats.read_flight_log(p, SITE, ULOG_OPTIONS)
        assert fragment in str(exc.value) and 'wind_topic = ""' in str(exc.value)
        # the way out it names: the log without its wind
        log = formats.read_flight_log(p, SITE, dataclasses.replace(ULOG_OPTIONS, wind_topic=""))
        assert log.wind_speed_m_s is None and len(log) == len(flight)
    topics = ulog_topics(flight, wind=None)
    topics["wind"] = ([("uint64_t", "timestamp"), ("float", "windspeed_n")], [(_us(0.0), 1.0)])
    with pytest.raises(InputFileError, match="has no field windspeed_north, windspeed_east"):
        formats.read_flight_log(write_ulog(tmp_path / "g.ulg", topics), SITE, ULOG_OPTIONS)
    # estimates that start within 10 s of the first reading are held back to it, and gaps of
    # a few seconds (PX4 logs its wind at 1 Hz) are bridged
    topics = ulog_topics(flight, wind=None)
    topics["wind"] = (fields, [(_us(t), -3.0, -4.0) for t in
                               np.arange(float(flight.time_s[0]) + 8.0, t_end + 6, 1.0)
                               if not 300.0 < t < 306.0])
    log = formats.read_flight_log(write_ulog(tmp_path / "h.ulg", topics), SITE, ULOG_OPTIONS)
    np.testing.assert_allclose(log.wind_speed_m_s, 5.0, rtol=1e-6)


def test_a_ulog_wind_topic_named_but_absent_is_an_error_and_older_px4s_name_is_read(
        tmp_path, flight):
    fields = [("uint64_t", "timestamp"), ("float", "windspeed_north"), ("float", "windspeed_east")]
    rows = [(_us(t), -0.6, -0.8) for t in np.arange(-10.0, float(flight.time_s[-1]) + 6, 1.0)]
    topics = ulog_topics(flight, wind=None)
    topics["wind_estimate"] = (fields, rows)          # PX4 before 1.14 logged it by this name
    p = write_ulog(tmp_path / "old.ulg", topics)
    log = formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    np.testing.assert_allclose(log.wind_speed_m_s, 1.0, rtol=1e-6)
    # a topic named otherwise must be there: a typo had read the log with the scenario's wind
    typo = dataclasses.replace(ULOG_OPTIONS, wind_topic="wind_estimat")
    with pytest.raises(InputFileError, match="has no topic wind_estimat; did you mean "
                       "'wind_estimate'"):
        formats.read_flight_log(p, SITE, typo)
    # without any wind topic the default reads the log without its wind, as before
    p = write_ulog(tmp_path / "none.ulg", ulog_topics(flight, wind=None))
    assert formats.read_flight_log(p, SITE, ULOG_OPTIONS).wind_speed_m_s is None


def test_a_ulog_reading_in_the_near_field_is_named_by_its_sample_not_a_line(tmp_path, flight):
    from fluxpilot.survey.logs import group_readings

    p = write_ulog(tmp_path / "f.ulg", ulog_topics(flight))
    log = formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    assert log.line_name == "sensor_gas sample"
    x, y, z = log.x_m.copy(), log.y_m.copy(), log.z_m.copy()
    # 25 m downwind of the ground-level source (150, 850) and 1 m up, where the plume diverges
    # (the log's wind, 5 m/s, blows from 36.9 degrees toward the south-west)
    x[30], y[30], z[30] = 135.0, 830.0, 1.0
    nf = group_readings(dataclasses.replace(log, x_m=x, y_m=y, z_m=z), SITE).near_field
    assert nf is not None and nf.line == GROUND_READINGS + 31
    assert f"sensor_gas sample {GROUND_READINGS + 31}, at x = " in nf.describe()


def test_a_ulog_needs_pyulog_and_says_how_to_install_it(tmp_path, flight, monkeypatch):
    p = write_ulog(tmp_path / "f.ulg", ulog_topics(flight))
    monkeypatch.setitem(sys.modules, "pyulog", None)       # import pyulog -> ImportError
    with pytest.raises(InputFileError, match=r"needs the pyulog package: pip install "
                       r"'fluxpilot\[ulog\]'"):
        formats.read_flight_log(p, SITE, ULOG_OPTIONS)
    code, out, err = _run(["infer", p, "--gas-field", "sensor_gas.co2_ppm", "--origin",
                           "59.94,10.72"])
    assert code == 2 and out == "" and "pip install" in err and len(err.splitlines()) == 1


def test_truncated_or_corrupt_ulogs_end_in_readings_or_one_clean_error(tmp_path, flight):
    good = write_ulog(tmp_path / "good.ulg", ulog_topics(flight)).read_bytes()
    rng = np.random.default_rng(0)
    cuts = [0, 5, 16, 17, 40, 200, len(good) // 3, len(good) - 7]
    flips = [bytes(b ^ 0xFF if i in set(rng.integers(16, len(good), 5)) else b
                   for i, b in enumerate(good)) for _ in range(10)]
    for n, raw in enumerate([good[:c] for c in cuts] + flips):
        p = tmp_path / f"bad{n}.ulg"
        p.write_bytes(raw)
        try:
            log = formats.read_flight_log(p, SITE, ULOG_OPTIONS)
        except InputFileError as exc:
            assert "\n" not in str(exc) and str(exc).startswith(str(p))
        else:
            assert np.isfinite(log.co2_ppm).all() and len(log) > 0


def test_a_ulog_whose_definitions_end_in_a_message_cut_short_is_refused_not_hung(tmp_path):
    # pyulog's recovery seeks back 2 + size bytes from a message that claims more bytes than
    # are left, before the message began, and re-read them for ever: infer and next hung
    import struct

    header = formats.ULOG_MAGIC + b"\x01" + b"\0" * 8
    p = tmp_path / "cut.ulg"
    p.write_bytes(header + b"\0" * 30 + struct.pack("<HB", 50, ord("z")) + b"\0" * 20)
    with pytest.raises(InputFileError, match=r"cut\.ulg: not a readable PX4 ULog file "
                                             r"\(damaged: pyulog's recovery kept re-reading"):
        formats.read_flight_log(p, SITE, ULOG_OPTIONS)


def test_a_ulog_read_as_csv_says_what_it_is(tmp_path, flight):
    p = write_ulog(tmp_path / "f.log", ulog_topics(flight))
    with pytest.raises(InputFileError, match="is a PX4 ULog file, not a gasflux CSV"):
        formats.read_flight_log(p, SITE, formats.LogOptions(format="gasflux"))


# -- our own CSV carries the wind too --------------------------------------------------------

def test_our_csv_with_wind_round_trips(flight):
    windy = fieldlog.FlightLog(flight.x_m, flight.y_m, flight.z_m, flight.co2_ppm,
                               flight.time_s, wind_speed_m_s=np.full(len(flight), 3.25),
                               wind_direction_deg=np.linspace(0, 360, len(flight)))
    text = fieldlog.format_log(windy)
    assert text.splitlines()[0] == "x_m,y_m,z_m,time,wind_speed_m_s,wind_direction_deg,co2_ppm"
    back = fieldlog.parse_log(text, SITE)
    np.testing.assert_allclose(back.wind_speed_m_s, 3.25)
    np.testing.assert_allclose(back.wind_direction_deg, windy.wind_direction_deg, atol=1e-3)
    with pytest.raises(InputFileError, match="has wind_speed_m_s but no wind_direction_deg"):
        fieldlog.parse_log("x_m,y_m,z_m,co2_ppm,wind_speed_m_s\n1,1,10,400,3\n", SITE)


# -- the command line ------------------------------------------------------------------------

def test_infer_and_next_read_every_format_to_the_same_result(tmp_path, flight, site_toml):
    csv_path = tmp_path / "flight.csv"
    fieldlog.write_log(csv_path, flight)
    # the logs carry the wind the flight was simulated under: 4 m/s from 320 degrees, i.e.
    # a velocity of 4 (cos 140, sin 140) m/s north and east; inference uses the measured wind
    (tmp_path / "gasflux.csv").write_text(gasflux_text(flight, jitter=False))
    to = math.radians(140.0)
    ulg = write_ulog(tmp_path / "flight.ulg",
                     ulog_topics(flight, wind=(4.0 * math.cos(to), 4.0 * math.sin(to))))
    results = {}
    for path, extra in ((csv_path, []), (tmp_path / "gasflux.csv", []),
                        (ulg, ["--gas-field", "sensor_gas.co2_ppm"])):
        code, out, err = _run(["infer", path, "--scenario", site_toml, "--json", *extra])
        assert code == 0, err
        results[path.name] = json.loads(out)
        code, out, err = _run(["next", "optimal", "--log", path, "--scenario", site_toml,
                               "--json", *extra])
        assert code == 0, err
        results[path.name]["next"] = json.loads(out)["next_cell"]
    a, b, c = results.values()
    for r in (b, c):
        assert r["observations"] == a["observations"] == 6
        assert r["exact"]["median"] == pytest.approx(a["exact"]["median"], rel=1e-5)
        assert r["next"] == a["next"]


def test_the_log_map_names_a_gasflux_logs_columns(tmp_path, flight, site_toml):
    head, rest = gasflux_text(flight).split("\n", 1)
    text = head.replace("latitude", "Lat_WGS84").replace(",co2", ",CO2_dry") + "\n" + rest
    p = tmp_path / "custom.csv"
    p.write_text(text)
    m = tmp_path / "log.toml"
    m.write_text('[log]\nformat = "gasflux"\nlatitude_column = "Lat_WGS84"\n'
                 'gas_column = "CO2_dry"\n')
    code, out, err = _run(["infer", p, "--scenario", site_toml, "--log-map", m, "--json"])
    assert code == 0, err
    assert json.loads(out)["readings"] == len(flight)
    code, out, err = _run(["infer", p, "--scenario", site_toml, "--format", "gasflux"])
    assert code == 2 and "missing columns latitude (latitude), co2 (the gas reading" in err


@pytest.mark.parametrize("extra, fragment", [
    (["--format", "ulog", "--gas-field", "a.b"], "not a PX4 ULog file"),
    (["--format", "fluxpilot"], "column = 'timestamp' is not allowed: unknown column"),
    (["--gas-field", "nodot"], "write it as TOPIC.FIELD"),
    (["--origin", "95,10"], "expected a latitude from -89.9 to 89.9 degrees"),
    (["--rotation-deg", "nan"], "expected degrees from -360 to 360"),
    (["--log-map", "missing.toml"], "log options file not found"),
])
def test_bad_log_flags_are_one_line_exit_2(tmp_path, flight, site_toml, extra, fragment):
    p = tmp_path / "g.csv"
    p.write_text(gasflux_text(flight))
    code, out, err = _run(["infer", p, "--scenario", site_toml, *extra])
    assert code == 2 and out == "" and fragment in err
    assert len([x for x in err.splitlines() if not x.startswith(("usage:", " "))]) == 1


def test_an_option_of_another_format_than_the_logs_is_refused(tmp_path, flight, site_toml):
    # each would be ignored without a word: the reading would come from another column
    ours = tmp_path / "ours.csv"
    fieldlog.write_log(ours, flight)
    gas = tmp_path / "g.csv"
    gas.write_text(gasflux_text(flight))
    ulog_map = tmp_path / "ulog.toml"
    ulog_map.write_text('[log]\nwind_topic = ""\n')
    for path, extra, fragment in (
            (ours, ["--gas-column", "ch4"], "--gas-column (or [log] gas_column) applies to "
             "gasflux logs, and this log is read as fluxpilot"),
            (gas, ["--gas-field", "sensor_gas.co2_ppm"], "--gas-field (or [log] gas_field) "
             "applies to ulog logs, and this log is read as gasflux"),
            (gas, ["--log-map", ulog_map], "[log] wind_topic applies to ulog logs")):
        code, out, err = _run(["infer", path, "--scenario", site_toml, *extra])
        assert code == 2 and out == "" and fragment in err, err
    # the log's own format's options are read as before
    code, out, err = _run(["infer", gas, "--scenario", site_toml, "--gas-column", "co2"])
    assert code == 0, err


def test_a_log_of_a_turned_grid_needs_the_same_rotation(tmp_path, flight, site_toml):
    p = tmp_path / "turned.csv"
    p.write_text(gasflux_text(flight, rotation_deg=35.0))
    code, out, err = _run(["infer", p, "--scenario", site_toml, "--rotation-deg", "35",
                           "--json"])
    assert code == 0, err
    assert json.loads(out)["observations"] == 6
    # read without the rotation, the readings fall elsewhere: refused, not silently wrong
    log = formats.read_flight_log(p, SITE, rotation_deg=35.0)
    np.testing.assert_allclose(log.x_m, flight.x_m, atol=1e-6)
    try:
        other = formats.read_flight_log(p, SITE)
    except InputFileError as exc:
        assert "outside the domain" in str(exc)
    else:
        assert not np.allclose(other.x_m, flight.x_m, atol=1.0)


def test_the_wind_of_a_turned_grid_is_turned_with_it(flight):
    # the scenario's wind (320 degrees) is in the grid's frame; on a grid turned by theta the
    # same wind is one from 320 + theta degrees true, which is what the log measures
    def footprints(theta):
        text = gasflux_text(flight, rotation_deg=theta, wind=(4.0, (320.0 + theta) % 360),
                            jitter=False)
        log = fieldlog.parse_log(text, SITE, columns=formats.gasflux_columns(
            GASFLUX_HEADER.split(","), formats.LogOptions(), SITE), rotation_deg=theta)
        np.testing.assert_allclose(log.wind_direction_deg, 320.0, atol=1e-9)
        return fieldlog.group_readings(log, SITE).footprint

    straight = footprints(0.0)
    np.testing.assert_allclose(straight, build_footprint(SITE).at(*np.array(PATH).T),
                               rtol=1e-9)
    for theta in (-45.0, 35.0, 200.0):
        np.testing.assert_allclose(footprints(theta), straight, rtol=1e-6)


def test_origin_on_the_command_line_stands_in_for_the_site(tmp_path, flight):
    p = tmp_path / "g.csv"
    p.write_text(gasflux_text(flight))
    code, out, err = _run(["infer", p, "--json"])
    assert code == 2 and "no site origin" in err and "--origin LAT,LON" in err
    code, out, err = _run(["infer", p, "--origin", "59.94,10.72", "--json"])
    assert code == 0, err


@pytest.mark.parametrize("flags, named", [
    (["--origin", "59.94,10.72"], "--origin"),
    (["--rotation-deg", "30"], "--rotation-deg"),
    (["--origin", "59.94,10.72", "--rotation-deg", "30"], "--origin and --rotation-deg")])
def test_site_options_on_a_log_in_metres_are_refused_not_ignored(tmp_path, flags, named):
    # they had been taken and done nothing: the log's positions are grid metres already
    p = tmp_path / "m.csv"
    code, out, err = _run(["simulate", "tomax", "--start", "upwind", "--flux", "2",
                           "--out", p])
    assert code == 0, err
    assert "x_m" in p.read_text().splitlines()[0]
    code, out, err = _run(["infer", p, *flags, "--json"])
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert f"{named} place readings given in lat/lon" in err and "leave " + named in err
    assert _run(["infer", p, "--json"])[0] == 0


def test_next_refuses_a_rotation_that_would_turn_nothing(tmp_path):
    # a metre log and no site origin: the rotation turned no reading and no printed lon/lat,
    # and was taken without a word where infer refuses it
    p = tmp_path / "m.csv"
    assert _run(["simulate", "tomax", "--start", "upwind", "--flux", "250", "--out", p])[0] == 0
    p.write_text("".join(p.read_text().splitlines(keepends=True)[:37]))
    code, out, err = _run(["next", "tomax", "--log", p, "--rotation-deg", "10"])
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert "no site origin" in err and "--origin LAT,LON" in err
    # with an origin the rotation turns the waypoint's lon/lat: taken
    code, out, err = _run(["next", "tomax", "--log", p, "--rotation-deg", "10", "--origin",
                           "59.94,10.72"])
    assert code == 0 and "(lon 10." in out, err


# -- the README's examples of the formats ------------------------------------------------------

def _readme_block(after: str, lang: str) -> str:
    text = README.read_text()
    start = text.index(after)
    return re.search(rf"```{lang}\n(.*?)```", text[start:], flags=re.S).group(1)


def test_the_readmes_gasflux_and_log_map_examples_read(tmp_path):
    p = tmp_path / "gasflux.csv"
    p.write_text(_readme_block("#### GasFlux CSV", "csv"))
    log = formats.read_flight_log(p, SITE)
    assert len(log) == 3 and log.wind_speed_m_s is not None
    m = tmp_path / "log.toml"
    m.write_text(_readme_block("#### Column and topic names", "toml"))
    assert formats.load_log_options(m).gas_field == "sensor_gas.co2_ppm"


def test_a_bad_flag_value_is_blamed_on_the_flag_not_the_log_map_file(tmp_path):
    # --gas-field nodot with --log-map m.toml had been reported as m.toml's [log] gas_field,
    # a key the file does not have; and the name rule left out what it checks
    m = tmp_path / "m.toml"
    m.write_text("[log]\nmax_fix_gap_s = 2.0\n")
    with pytest.raises(InputFileError) as info:
        formats.load_log_options(m, format="ulog", gas_field="nodot")
    assert str(info.value).startswith("--gas-field (or [log] gas_field) = 'nodot'")
    m.write_text('[log]\ngas_column = "co2 "\n')
    with pytest.raises(InputFileError, match=r"m.toml: \[log\] gas_column = 'co2 ' is not "
                       r"allowed: .* without commas or spaces at its ends"):
        formats.load_log_options(m)


@pytest.mark.parametrize("spelt, default, key", [
    ("windspeed (m/s)", "windspeed", "wind_speed_column"),
    ("Wind_Dir [deg]", "winddir", "wind_dir_column"),
    ("temperature [C]", "temperature", "temperature_column"),
    ("pressure_hpa", "pressure", "pressure_column"),
    ("Timestamp (UTC)", "timestamp", "time_column")])
def test_a_gasflux_column_spelt_another_way_is_named_not_left_out(tmp_path, flight, spelt,
                                                                   default, key):
    # a header with units in its names had been read without its wind, air or times, the
    # plume under the scenario's: 249.0 for a log whose own wind gave 327.8, no warning
    text = gasflux_text(flight, wind=(6.0, 320.0))
    head, rest = text.split("\n", 1)
    p = tmp_path / "units.csv"
    p.write_text(head.replace(default, spelt, 1) + "\n" + rest)
    with pytest.raises(InputFileError, match=re.escape(
            f"the header has '{spelt.lower()}', not GasFlux's '{default}'") + ".*" + re.escape(
            f"name it with [log] {key} = '{spelt.lower()}'")):
        formats.read_flight_log(p, SITE)
    # named, it is read as the default was
    named = formats.read_flight_log(p, SITE, formats.LogOptions(**{key: spelt}))
    # another quantity of the same stem (a CPU's temperature, a gust) is not the column:
    # it is left out, as before, not refused with advice that would read it as the air's
    if default in ("temperature", "pressure"):
        other = tmp_path / "other.csv"
        other.write_text(head.replace(default, default + "_cpu", 1) + "\n" + rest)
        log = formats.read_flight_log(other, SITE)
        assert getattr(log, "temperature_c" if default == "temperature" else "pressure_hpa") \
            is None
    plain = tmp_path / "plain.csv"
    plain.write_text(text)
    ref = formats.read_flight_log(plain, SITE)
    for field in ("wind_speed_m_s", "wind_direction_deg", "temperature_c", "pressure_hpa",
                  "time_s"):
        np.testing.assert_array_equal(getattr(named, field), getattr(ref, field))
    # and the advice's other way, the column left out, is taken (time_column = "" had been
    # refused as no name)
    m = tmp_path / "m.toml"
    m.write_text(f'[log]\n{key} = ""\n')
    left = formats.read_flight_log(p, SITE, formats.load_log_options(m))
    ours = {"wind_speed_column": "wind_speed_m_s", "wind_dir_column": "wind_direction_deg",
            "temperature_column": "temperature_c", "pressure_column": "pressure_hpa",
            "time_column": "time_s"}[key]
    assert getattr(left, ours) is None and len(left) == len(ref)
