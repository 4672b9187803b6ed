"""Flight-log CSV: validation messages, waypoint averaging, projection, atomic writing."""

import math
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fluxpilot.config.scenario import PAPER, Site
from fluxpilot.errors import InputFileError
from fluxpilot.files import OutputExistsError
from fluxpilot.model.footprint import build_footprint
from fluxpilot.survey import geo, plans
from fluxpilot.survey import logs as fieldlog
from fluxpilot.survey.plans import flight_plan
from fluxpilot.survey.simulate import simulate_log

SITE = PAPER.replace(site=Site(origin_lat_deg=59.94, origin_lon_deg=10.72))
HEAD = "x_m,y_m,z_m,co2_ppm\n"


def _error(tmp_path, content, scenario=PAPER, name="log.csv") -> str:
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    with pytest.raises(InputFileError) as info:
        fieldlog.read_log(p, scenario)
    msg = str(info.value)
    assert msg.startswith(str(p)), msg          # every message names the file first
    assert "\n" not in msg
    return msg


# -- reading -----------------------------------------------------------------------------------

def test_reads_metres_with_time_and_sigma_in_any_column_order(tmp_path):
    p = tmp_path / "log.csv"
    p.write_text("\ufeff Time , CO2_ppm,x_m,y_m,z_m,sigma_ppm\n"
                 "2024-06-01T10:00:00Z,612.5,250,750,10,8\n"
                 "\n"
                 "2024-06-01T10:00:10+00:00,598,250.5,749,10.2,9\n")
    log = fieldlog.read_log(p, PAPER)
    assert len(log) == 2 and log.name == str(p)
    np.testing.assert_array_equal(log.co2_ppm, [612.5, 598.0])
    np.testing.assert_array_equal(log.time_s, [0.0, 10.0])
    np.testing.assert_array_equal(log.sigma_ppm, [8.0, 9.0])
    np.testing.assert_array_equal(log.line, [2, 4])   # the blank line is skipped, not renumbered


def test_lat_lon_become_grid_metres_about_the_site_origin():
    text = "lat,lon,alt_m,co2_ppm\n59.9467318,10.7244722,10,500\n"   # WGS84 (250, 750) m
    log = fieldlog.parse_log(text, SITE)
    assert log.x_m[0] == pytest.approx(250.0, abs=0.01)
    assert log.y_m[0] == pytest.approx(750.0, abs=0.01)
    assert log.z_m[0] == 10.0


@given(st.floats(0, 5000), st.floats(0, 5000), st.floats(-89, 89), st.floats(-180, 179.99))
def test_projection_round_trip(x, y, lat0, lon0):
    site = Site(origin_lat_deg=lat0, origin_lon_deg=lon0)
    lon, lat = geo.local_to_lonlat(x, y, site)
    x2, y2 = geo.lonlat_to_local(lat, lon, site)
    assert float(x2) == pytest.approx(x, abs=1e-6) and float(y2) == pytest.approx(y, abs=1e-6)


def test_projection_matches_the_wgs84_geodesic_over_a_kilometre():
    from geographiclib.geodesic import Geodesic

    site = SITE.site
    lon, lat = geo.local_to_lonlat(700.0, 700.0, site)
    d = Geodesic.WGS84.Inverse(site.origin_lat_deg, site.origin_lon_deg, float(lat),
                               float(lon))["s12"]
    assert d == pytest.approx(math.hypot(700.0, 700.0), rel=3e-4)


# -- every bad input names file, line, column, value and what is allowed ----------------------

BAD = [
    ("x_m,y_m,z_m\n250,750,10\n", ["line 1", "missing column co2_ppm", "x_m, y_m, z_m"]),
    ("x_m,y_m,co2_ppm\n250,750,500\n", ["line 1", "missing column z_m"]),
    ("x_m,y_m,z_m,co2\n250,750,10,500\n", ["line 1", "'co2'", "unknown column",
                                          "did you mean 'co2_ppm'", "allowed: x_m"]),
    ("x_m,y_m,z_m,co2_ppm,co2_ppm\n1,1,1,1,1\n", ["line 1", "'co2_ppm'", "twice"]),
    ("x_m,y_m,z_m,lat,lon,alt_m,co2_ppm\n", ["line 1", "both", "lat, lon, alt_m"]),
    (HEAD + "250,750,10,500\n250,750,10,abc\n", ["line 3", "co2_ppm = 'abc'", "not a number",
                                                 "ppm, 0 to 100000"]),
    # Python's float reads these as 611.8 and 400: a garbled cell, not a number
    (HEAD + "250,750,10,6_1_1.8\n", ["line 2", "co2_ppm = '6_1_1.8'", "not a number"]),
    (HEAD + "250,750,10,\u0664\u0660\u0660\n", ["line 2", "co2_ppm =", "not a number"]),
    (HEAD + "\uff12\uff15\uff10,750,10,400\n", ["line 2", "x_m =", "not a number"]),
    ("x_m,y_m,z_m,co2_ppm,time\n1,1,1,500,1_0\n", ["line 2", "time = '1_0'", "not a time"]),
    (HEAD + "250,750,10,nan\n", ["line 2", "co2_ppm = 'nan'", "must be finite"]),
    (HEAD + "250,inf,10,500\n", ["line 2", "y_m = 'inf'", "must be finite"]),
    (HEAD + "250,750,10,-3\n", ["line 2", "co2_ppm = '-3'", "0 to 100000"]),
    (HEAD + "250,750,10,250000\n", ["line 2", "co2_ppm = '250000'", "0 to 100000"]),
    (HEAD + "250,750,10,\n", ["line 2", "co2_ppm = ''", "empty"]),
    (HEAD + "1000,750,10,500\n", ["line 2", "x_m = '1000'", "outside the domain",
                                  "0 <= x_m < 1000"]),
    (HEAD + "250,-0.5,10,500\n", ["line 2", "y_m = '-0.5'", "outside the domain"]),
    (HEAD + "250,750,-1,500\n", ["line 2", "z_m = '-1'", "0 to 1000"]),
    (HEAD + "250,750,10\n", ["line 2", "3 cells", "has 4"]),
    (HEAD + '250,750,10,"5\n', ["not valid CSV"]),
    ("", ["the file is empty", "header"]),
    ("\n\n  \n", ["the file is empty"]),
    (HEAD, ["no readings"]),
    ("x_m,y_m,z_m,co2_ppm,time\n1,1,1,500,10\n1,1,1,500,5\n",
     ["line 3", "time = '5'", "earlier than the reading before it (line 2)"]),
    ("x_m,y_m,z_m,co2_ppm,time\n1,1,1,500,10\n1,1,1,500,2024-06-01T10:00:00\n",
     ["line 3", "time = '2024-06-01T10:00:00'", "one form"]),
    # a local clock set back an hour (the end of daylight saving) in times without a zone
    ("x_m,y_m,z_m,co2_ppm,time\n1,1,1,500,2024-11-03T01:59:50\n1,1,1,500,2024-11-03T01:00:00\n",
     ["line 3", "earlier than the reading before it", "read as one clock",
      "log UTC times or times with their offset"]),
    ("x_m,y_m,z_m,co2_ppm,time\n1,1,1,500,yesterday\n", ["line 2", "time = 'yesterday'",
                                                         "ISO 8601"]),
    ("x_m,y_m,z_m,co2_ppm,time\n1,1,1,500,2024-06-01T10:00:00\n1,1,1,500,2024-06-01T10:00:10Z\n",
     ["line 3", "time zone"]),
    ("x_m,y_m,z_m,co2_ppm,sigma_ppm\n1,1,1,500,0\n", ["line 2", "sigma_ppm = '0'",
                                                       "1e-06 to 100000"]),
    (",x_m,y_m,z_m,co2_ppm\n", ["line 1", "column 1 of the header has no name"]),
    ("x_m;y_m;z_m;co2_ppm\n250;750;10;600\n", ["line 1", "separated by semicolons",
                                               "comma-separated"]),
    ("x_m\ty_m\tz_m\tco2_ppm\n250\t750\t10\t600\n", ["line 1", "separated by tabs"]),
    (HEAD + "250,750,10,611,8\n", ["line 2", "5 cells", "has 4", "decimal commas (611,8"]),
    ("x_m,y_m,z_m,co2_ppm,temperature_c\n250,750,10,600,95\n",
     ["line 2", "temperature_c = '95'", "air temperature in degrees C, -80 to 60"]),
]


@pytest.mark.parametrize("content, fragments", BAD)
def test_bad_log_is_named_precisely(tmp_path, content, fragments):
    msg = _error(tmp_path, content)
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"


def test_decimal_comma_hint_only_where_no_decimal_point_is_written(tmp_path):
    assert "decimal commas" not in _error(tmp_path, HEAD + "250,750,10,611.8,3\n")
    assert "decimal commas" not in _error(tmp_path, HEAD + "250,750,10\n")


def test_lat_lon_without_a_site_origin(tmp_path):
    msg = _error(tmp_path, "lat,lon,alt_m,co2_ppm\n59.9,10.7,10,500\n")
    assert "line 1" in msg and "no site origin" in msg and "origin_lat_deg" in msg
    assert msg.endswith("or give x_m, y_m, z_m")          # our own CSV can


def test_lat_lon_outside_the_domain(tmp_path):
    on = "59.9467,10.7244,10,500\n"
    msg = _error(tmp_path, "lat,lon,alt_m,co2_ppm\n" + on + "59.95,10.80,10,500\n" + on,
                 scenario=SITE)
    assert "line 3" in msg and "lat, lon = (59.95, 10.8)" in msg and "outside the domain" in msg
    assert "0 <= x < 1000" in msg and "comes after line 2, on the grid" in msg
    msg = _error(tmp_path, "lat,lon,alt_m,co2_ppm\n59.95,10.80,10,500\n", scenario=SITE)
    assert "line 2" in msg and "outside the domain" in msg and "comes after" not in msg
    # no reading on the grid at all: said, as is what --trim-off-grid can do with it
    assert msg.endswith("; no reading of the log lies on the grid (a drone still on its way in "
                        "has none yet): check the site's origin and rotation and the "
                        "scenario's grid")
    text = "lat,lon,alt_m,co2_ppm\n59.95,10.80,10,500\n"
    with pytest.raises(InputFileError, match="lies on the grid, so --trim-off-grid leaves none "):
        fieldlog.parse_log(text, SITE, trim_off_grid=True)


def test_the_flight_to_and_from_the_launch_point_is_left_out(tmp_path):
    # a PX4 log is armed wherever the launch point is: readings off the grid before the
    # first on it and after the last had the whole log refused
    on = [f"59.94{k:02d},10.72{k:02d},10,{500 + k}\n" for k in range(10, 14)]
    p = tmp_path / "l.csv"
    p.write_text("lat,lon,alt_m,co2_ppm\n" + "59.9395,10.7195,2,400\n" * 2 + "".join(on)
                 + "59.9395,10.7195,3,401\n")
    # refused unless told: a wrong origin or rotation puts a flight's ends off the grid too
    with pytest.raises(InputFileError, match=r"line 2: .* all come before line 4, the first "
                       r"on it and after line 7, the last, .*check the site's origin and "
                       r"rotation .*--trim-off-grid"):
        fieldlog.read_log(p, SITE)
    # a log in grid metres has no origin or rotation to blame
    m = tmp_path / "m.csv"
    m.write_text(HEAD + "-50,150,10,400\n" + "150,150,10,400\n" * 3)
    with pytest.raises(InputFileError, match=r"check the log's x_m and y_m and the scenario's "
                       r"grid") as info:
        fieldlog.read_log(m, PAPER)
    assert "origin" not in str(info.value)
    log = fieldlog.read_log(p, SITE, trim_off_grid=True)
    assert len(log) == 4 and log.left_out == (2, 1)
    assert log.line.tolist() == [4, 5, 6, 7] and log.co2_ppm.tolist() == [510, 511, 512, 513]
    assert log.describe_left_out() == (f"{p}: 3 readings off the grid are left out as the "
                                       "flight to and from the launch point: 2 before line 4 "
                                       "(the first on the grid) and 1 after line 7 (the last)")
    p.write_text("lat,lon,alt_m,co2_ppm\n" + "".join(on))
    assert fieldlog.read_log(p, SITE, trim_off_grid=True).describe_left_out() is None
    msg = _error(tmp_path, "lat,lon,alt_m,co2_ppm\n91,10.7,10,500\n", scenario=SITE)
    assert "lat = '91'" in msg and "-90 to 90" in msg


def test_undecodable_bytes_and_nul(tmp_path):
    msg = _error(tmp_path, HEAD.encode() + b"250,750,10,5\xff0\n")
    assert "line 2" in msg and "0xff" in msg and "not UTF-8" in msg
    msg = _error(tmp_path, HEAD.encode() + b"250,750,10\x00,500\n")
    assert "line 2" in msg and "NUL" in msg


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        fieldlog.read_log(tmp_path / "nope.csv", PAPER)
    with pytest.raises(InputFileError, match="is a directory"):
        fieldlog.read_log(tmp_path, PAPER)


# -- property: random bytes and random rows end in a log or a clean error ---------------------

@settings(max_examples=150, deadline=None)
@given(st.one_of(st.binary(max_size=400),
                 st.binary(max_size=300).map(lambda b: HEAD.encode() + b),
                 st.binary(max_size=300).map(lambda b: HEAD.encode() + b"250,750,10,500\n" + b)))
def test_random_bytes_give_a_log_or_a_clean_error(data):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "random.csv"
        p.write_bytes(data)
        try:
            log = fieldlog.read_log(p, PAPER)
        except InputFileError as exc:
            assert str(exc).startswith(str(p)) and "\n" not in str(exc)
            return
    assert len(log) >= 1 and np.all(np.isfinite(log.co2_ppm))


_cell_text = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(-10, 2000).map(lambda v: f"{v:.3f}"),
    st.integers(-5, 200000).map(str),
    st.text(alphabet="0123456789.eE+-naif x,\"", max_size=8),
    st.just(""),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.permutations(["x_m", "y_m", "z_m", "co2_ppm", "time", "sigma_ppm"]),
       st.lists(st.lists(_cell_text, min_size=5, max_size=7), min_size=0, max_size=12))
def test_random_rows_give_a_valid_log_or_a_clean_error(columns, rows):
    text = ",".join(columns) + "\n" + "\n".join(",".join(r) for r in rows) + "\n"
    try:
        log = fieldlog.parse_log(text, PAPER, name="random.csv")
    except InputFileError as exc:
        assert str(exc).startswith("random.csv")
        return
    # whatever is accepted obeys the documented bounds
    assert len(log) == len(rows)
    assert np.all((log.x_m >= 0) & (log.x_m < 1000) & (log.y_m >= 0) & (log.y_m < 1000))
    assert np.all((log.co2_ppm >= 0) & (log.co2_ppm <= fieldlog.MAX_PPM))
    assert np.all(log.sigma_ppm >= fieldlog.MIN_SIGMA_PPM) and np.all(np.diff(log.time_s) >= 0)
    obs = fieldlog.group_readings(log, PAPER)
    assert obs.readings.sum() == len(log) and np.all(np.isfinite(obs.obs_ppm))


_valid_row = st.fixed_dictionaries({
    "x_m": st.floats(0, 999.99), "y_m": st.floats(0, 999.99), "z_m": st.floats(0.5, 120),
    "co2_ppm": st.floats(0, 5000), "sigma_ppm": st.floats(0.5, 100),
    # steps of 0 (one stamp) or of 0.01 s and more: faster is refused as no analyser's
    # (documented); 0.012, for the stamps are written to the millisecond
    "dt": st.one_of(st.just(0.0), st.floats(0.012, 60))})


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.permutations(["x_m", "y_m", "z_m", "co2_ppm", "time", "sigma_ppm"]),
       st.lists(_valid_row, min_size=1, max_size=40))
def test_rows_inside_the_documented_bounds_are_always_accepted_as_written(columns, rows):
    # the accepting side of the property above, which random rows seldom reach: any order
    # of the columns, values anywhere in their ranges, times that never go back
    t = np.cumsum([r["dt"] for r in rows])
    values = [{**r, "time": f"{ti:.3f}"} for r, ti in zip(rows, t)]
    text = ",".join(columns) + "\n" + "\n".join(
        ",".join(v[c] if c == "time" else f"{v[c]:.4f}" for c in columns) for v in values)
    log = fieldlog.parse_log(text + "\n", PAPER, name="valid.csv")
    assert len(log) == len(rows)
    np.testing.assert_allclose(log.x_m, [round(r["x_m"], 4) for r in rows])
    np.testing.assert_allclose(log.co2_ppm, [round(r["co2_ppm"], 4) for r in rows])
    np.testing.assert_allclose(log.sigma_ppm, [round(r["sigma_ppm"], 4) for r in rows])
    obs = fieldlog.group_readings(log, PAPER)
    assert obs.readings.sum() == len(log) and np.all(np.isfinite(obs.obs_ppm))


# -- waypoints: readings averaged into observations ------------------------------------------

def test_twelve_readings_at_a_waypoint_are_one_observation_with_sd_over_sqrt_12():
    log = simulate_log([(2, 7), (3, 7)], PAPER, build_footprint(PAPER), flux=250.0, rng=0)
    obs = fieldlog.group_readings(log, PAPER)
    assert obs.cell.tolist() == [[2, 7], [3, 7]] and obs.readings.tolist() == [12, 12]
    np.testing.assert_allclose(obs.sd_ppm, 30.0 / math.sqrt(12))
    np.testing.assert_allclose(obs.obs_ppm, log.co2_ppm.reshape(2, 12).mean(axis=1))
    k = build_footprint(PAPER).of(0)
    # the plume at the readings (here the cell centres at the flight altitude): the cells'
    np.testing.assert_allclose(obs.footprint, [k[2, 7], k[3, 7]], rtol=1e-13)


def test_hovering_is_cut_into_observations_and_a_revisit_is_a_new_one():
    log = simulate_log([(2, 7), (2, 7), (2, 8), (2, 7)], PAPER, build_footprint(PAPER), flux=250.0, rng=0)
    short = replace(log, **{f: getattr(log, f)[:-5] for f in ("x_m", "y_m", "z_m", "co2_ppm",
                                                               "time_s")})
    obs = fieldlog.group_readings(short, PAPER)
    assert obs.cell.tolist() == [[2, 7], [2, 7], [2, 8], [2, 7]]
    assert obs.readings.tolist() == [12, 12, 12, 7]
    assert obs.sd_ppm[-1] == pytest.approx(30.0 / math.sqrt(7))


def test_sigma_weights_the_mean_by_inverse_variance():
    text = "x_m,y_m,z_m,co2_ppm,sigma_ppm\n250,750,10,600,10\n250,750,10,500,20\n"
    obs = fieldlog.group_readings(fieldlog.parse_log(text, PAPER), PAPER)
    w = np.array([1 / 100, 1 / 400])
    assert obs.obs_ppm[0] == pytest.approx((600 * w[0] + 500 * w[1]) / w.sum())
    assert obs.sd_ppm[0] == pytest.approx(1 / math.sqrt(w.sum()))


def test_readme_example_log_is_valid():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("## Field use"):]
    text = section[section.index("```csv\n") + 7:]
    text = text[:text.index("```")]
    log = fieldlog.parse_log(text, PAPER, name="README example")
    obs = fieldlog.group_readings(log, PAPER)
    assert len(log) >= 3 and len(obs) >= 2


# -- writing -------------------------------------------------------------------------------

def test_write_read_round_trip_and_no_overwrite_without_force(tmp_path):
    log = simulate_log([(2, 7), (5, 5)], PAPER, build_footprint(PAPER), flux=250.0, rng=3)
    p = tmp_path / "flight.csv"
    fieldlog.write_log(p, log)
    back = fieldlog.read_log(p, PAPER)
    np.testing.assert_allclose(back.co2_ppm, log.co2_ppm, atol=5e-5)
    np.testing.assert_allclose(back.time_s, log.time_s, atol=5e-4)
    before = p.read_bytes()
    with pytest.raises(OutputExistsError, match="--force"):
        fieldlog.write_log(p, simulate_log([(0, 0)], PAPER, build_footprint(PAPER), flux=1.0, rng=1))
    assert p.read_bytes() == before
    fieldlog.write_log(p, simulate_log([(0, 0)], PAPER, build_footprint(PAPER), flux=1.0, rng=1), force=True)
    assert len(fieldlog.read_log(p, PAPER)) == 12


def test_a_failed_write_leaves_no_half_written_file(tmp_path, monkeypatch):
    p = tmp_path / "flight.csv"

    def write_half_then_fail(self, data):
        with open(self, "wb") as fh:
            fh.write(data[: len(data) // 2])
        raise OSError("disk full")

    monkeypatch.setattr(Path, "write_bytes", write_half_then_fail)
    with pytest.raises(InputFileError, match="cannot be written .disk full"):
        fieldlog.write_log(p, simulate_log([(2, 7)], PAPER, build_footprint(PAPER), flux=250.0, rng=0))
    assert list(tmp_path.iterdir()) == []


# -- flight plan formats --------------------------------------------------------------------

def test_plan_csv_and_geojson():
    plan = flight_plan([(0, 9), (1, 9), (1, 9), (2, 9)], SITE)
    lines = plans.format_plan_csv(plan).splitlines()
    assert lines[0] == "waypoint,cell_x,cell_y,x_m,y_m,z_m,lon,lat,arrival_s,hover_s,observations"
    assert lines[2].startswith("1,1,9,150.000,950.000,10.000,") and lines[2].endswith(
        ",140.0,240.0,2")
    gj = plans.plan_geojson(plan, {"run": "r"})
    assert gj["type"] == "FeatureCollection"
    line, *points = gj["features"]
    assert line["geometry"]["type"] == "LineString" and len(line["geometry"]["coordinates"]) == 3
    assert line["properties"]["run"] == "r" and line["properties"]["observations"] == 4
    assert [p["properties"]["index"] for p in points] == [0, 1, 2]
    assert [p["properties"]["hover_s"] for p in points] == [120.0, 240.0, 120.0]
    lon, lat = points[1]["geometry"]["coordinates"]
    x, y = geo.lonlat_to_local(lat, lon, SITE.site)
    assert (float(x), float(y)) == pytest.approx((150.0, 950.0), abs=0.01)
    assert "lon" not in plans.format_plan_csv(flight_plan([(0, 9)], PAPER))
    with pytest.raises(ValueError, match="site origin"):
        plans.plan_geojson(flight_plan([(0, 9)], PAPER))


def test_an_inlet_lag_puts_each_reading_where_its_air_was_sampled():
    # the drone flies east at 10 m/s and logs 400 + x / 10; a 3 s lag means the reading
    # logged at t came from x(t - 3)
    t = np.arange(0.0, 60.0, 1.0)
    x = 5.0 + 10.0 * t
    text = "time,x_m,y_m,z_m,co2_ppm\n" + "".join(
        f"{ti:g},{xi:g},50,10,{400 + (xi - 30.0) / 10:.6f}\n" for ti, xi in zip(t, x))
    log = fieldlog.parse_log(text, PAPER)
    shifted = fieldlog.shift_for_lag(log, 3.0)
    assert len(shifted) == len(log) - 3
    np.testing.assert_allclose(shifted.co2_ppm, 400 + shifted.x_m / 10.0)
    lagged = replace(PAPER, sensor=replace(PAPER.sensor, inlet_lag_s=3.0))
    assert fieldlog.group_readings(log, lagged).readings.sum() == len(log) - 3
    with pytest.raises(InputFileError, match="needs the readings' times"):
        fieldlog.group_readings(fieldlog.parse_log("x_m,y_m,z_m,co2_ppm\n1,1,10,400\n", PAPER),
                                lagged)
    # times stored too coarsely for the lag: at 1e300 s, t - 3 == t, and every reading had
    # been put at the last position (an estimate that "never crossed the plume")
    far = replace(log, time_s=log.time_s + 1e300)
    with pytest.raises(InputFileError, match=r"resolved only to .* too coarse for an inlet "
                                             r"lag of 3 s: write the times as seconds since"):
        fieldlog.shift_for_lag(far, 3.0)
    epoch = replace(log, time_s=log.time_s + 1.7e9)     # Unix seconds resolve it
    np.testing.assert_allclose(fieldlog.shift_for_lag(epoch, 3.0).x_m, shifted.x_m, atol=1e-5)


def test_footprints_are_taken_where_the_readings_were():
    # two readings of one observation, one at the cell centre and one 30 m east and 5 m up:
    # the observation's footprint is the weighted mean of the two readings' plumes
    from fluxpilot.model.plume import concentration_ppm, flux_to_emission
    from fluxpilot.model.footprint import plume_parameters

    log = fieldlog.parse_log("x_m,y_m,z_m,co2_ppm,sigma_ppm\n250,750,10,600,10\n"
                             "280,750,15,610,20\n", PAPER)
    obs = fieldlog.group_readings(log, PAPER)
    k = [float(concentration_ppm(flux_to_emission(1.0, 100.0), x, 750.0, z, background_ppm=0.0,
                                 **plume_parameters(PAPER))) for x, z in ((250, 10), (280, 15))]
    w = np.array([1 / 100.0, 1 / 400.0])
    assert obs.footprint[0] == pytest.approx(float(np.dot(w, k) / w.sum()), rel=1e-12)


def test_the_plume_takes_the_readings_mean_wind_and_warns_in_near_calm_air():
    # the plume's spread already describes a wind averaged over minutes: footprints are
    # under the readings' mean wind, so one calm reading among twelve moves it by the
    # mean's change (4 -> 3.67 m/s), not 40-fold through its own 0.1 m/s plume
    from fluxpilot.survey.infer import infer_flux

    def obs_with(speeds, dirs=None):
        dirs = [320.0] * len(speeds) if dirs is None else dirs
        rows = "".join(f"250,750,10,600,{v},{d}\n" for v, d in zip(speeds, dirs))
        return fieldlog.group_readings(fieldlog.parse_log(
            "x_m,y_m,z_m,co2_ppm,wind_speed_m_s,wind_direction_deg\n" + rows, PAPER), PAPER)

    steady = obs_with([4.0] * 12)
    one_calm = obs_with([4.0] * 11 + [0.0])
    mean_wind = obs_with([4.0 * 11 / 12] * 12)
    assert one_calm.footprint[0] == pytest.approx(mean_wind.footprint[0], rel=1e-12)
    assert 1.0 < one_calm.footprint[0] / steady.footprint[0] < 1.15
    # the direction is the readings' circular mean: 310 and 330 make 320
    split = obs_with([4.0] * 12, [310.0, 330.0] * 6)
    assert split.footprint[0] == pytest.approx(steady.footprint[0], rel=1e-9)
    light = infer_flux(obs_with([0.6] * 12), PAPER, rng=0)
    assert any("mean wind below 1 m/s" in w for w in light.warnings)
    assert not any("mean wind" in w for w in infer_flux(steady, PAPER, rng=0).warnings)
    # a scenario whose wind is steady within a flight gives every observation the flight's
    # mean wind (gusts of 0.8 m/s and 10 degrees a reading had left 16 of 40 intervals
    # covering the truth, 31 now); one that lets the direction drift, each its own
    two = obs_with([4.0] * 12 + [6.0] * 12)
    assert two.footprint[0] == pytest.approx(two.footprint[1], rel=1e-12)
    assert two.footprint[0] == pytest.approx(obs_with([5.0] * 24).footprint[0], rel=1e-12)
    drift = PAPER.replace(weather=replace(PAPER.weather, direction_drift_deg=5.0))
    rows = "".join(f"250,750,10,600,{v},320\n" for v in [4.0] * 12 + [6.0] * 12)
    own = fieldlog.group_readings(fieldlog.parse_log(
        "x_m,y_m,z_m,co2_ppm,wind_speed_m_s,wind_direction_deg\n" + rows, drift), drift)
    assert own.footprint[0] == pytest.approx(steady.footprint[0], rel=1e-12)
    assert own.footprint[1] < own.footprint[0]
    # a log without wind: the scenario's steady wind drives the plume and is judged the same
    calm = PAPER.replace(weather=replace(PAPER.weather, wind_speed_m_s=0.6))
    bare = fieldlog.group_readings(fieldlog.parse_log(
        "x_m,y_m,z_m,co2_ppm\n" + "250,750,10,600\n" * 12, calm), calm)
    assert any("mean wind below 1 m/s" in w for w in infer_flux(bare, calm, rng=0).warnings)


def test_a_wind_that_turned_over_a_steady_wind_log_is_warned_of_with_the_remedy():
    # two flights of one day under 300 and 330 deg, logged as one: the plume at their mean
    # 315 put the source at (1, 7) with p 1.000 and a flux 4 times the truth, and the only
    # word was a chi-square misfit (a review's field day, 2026-12-16)
    from fluxpilot.survey.infer import infer_flux

    def obs_with(dirs, scenario=PAPER, per=12):
        rows = "".join(f"250,750,10,600,4,{d}\n" for d in dirs for _ in range(per))
        return fieldlog.group_readings(fieldlog.parse_log(
            "x_m,y_m,z_m,co2_ppm,wind_speed_m_s,wind_direction_deg\n" + rows, scenario),
            scenario)

    turned = [w for w in infer_flux(obs_with([300] * 8 + [330] * 10), PAPER, rng=0).warnings
              if "wind turned" in w]
    assert len(turned) == 1 and ("averaged over 4 observations at a time, its direction lies "
                                 "-17 to +13 deg from the one mean wind (317 deg)") in turned[0]
    # several flights: each on its own (a drift would tie one stability class across them)
    assert "18 observations, more than one flight's 16: if it is several flights, infer " \
        "each flight's log on its own" in turned[0]
    assert "direction_drift_deg > 0 in the scenario" not in turned[0]
    # a turn within one flight: each observation its own wind
    one = [w for w in infer_flux(obs_with([300] * 8 + [340] * 8), PAPER, rng=0).warnings
           if "wind turned" in w]
    assert len(one) == 1 and "Set weather.direction_drift_deg > 0 in the scenario" in one[0]
    # gusts scatter where a turn persists: observation means 9 deg either way of a steady
    # wind (12 readings of 30-degree gusts) had been a "turn" in 2 of 3 flights
    gusty = 320 + np.resize([-18.0, 12.0, 3.0, -9.0, 16.0, -2.0, 7.0, -14.0], 16)
    assert not any("wind turned" in w for w in
                   infer_flux(obs_with(gusty), PAPER, rng=0).warnings)
    # across north it is the circular difference; a gusty 10 deg either way is not a turn
    assert any("wind turned" in w for w in
               infer_flux(obs_with([350, 30]), PAPER, rng=0).warnings)
    assert not any("wind turned" in w for w in
                   infer_flux(obs_with([355, 5, 10, 350]), PAPER, rng=0).warnings)
    # a pass's few readings are gusts, not a turn; a drifting scenario has each its own
    passes = fieldlog.group_readings(fieldlog.parse_log(
        "x_m,y_m,z_m,co2_ppm,wind_speed_m_s,wind_direction_deg\n"
        + "250,750,10,600,4,320\n" * 24 + "350,750,10,600,4,200\n" * 2, PAPER), PAPER)
    assert passes.readings.tolist() == [12, 12, 2]
    assert not any("wind turned" in w for w in infer_flux(passes, PAPER, rng=0).warnings)
    drift = PAPER.replace(weather=replace(PAPER.weather, direction_drift_deg=5.0))
    assert not any("wind turned" in w for w in
                   infer_flux(obs_with([300, 330], drift), drift, rng=0).warnings)


def test_observations_carry_the_plume_wind_that_the_figure_warnings_and_next_read():
    # the wind the footprints were computed under is kept with the observations, and the
    # field figure, the light-wind warning and next's flight weather all read that one
    from fluxpilot.survey.infer import infer_flux
    from fluxpilot.survey.plans import _flight_weather
    from fluxpilot.viz.survey import field_scenario

    def obs_with(speeds, scenario=PAPER):
        rows = "".join(f"250,750,10,600,{v},320\n" for v in speeds)
        return fieldlog.group_readings(fieldlog.parse_log(
            "x_m,y_m,z_m,co2_ppm,wind_speed_m_s,wind_direction_deg\n" + rows, scenario),
            scenario)

    # steady within a flight: every observation has the flight's mean, weighted by readings
    # (48 + 36) / 18 m/s; the measured means stay 4 and 6
    uneven = obs_with([4.0] * 12 + [6.0] * 6)
    np.testing.assert_allclose(uneven.wind_speed_m_s, [4.0, 6.0])
    np.testing.assert_allclose(uneven.plume_speed_m_s, [84.0 / 18] * 2)
    np.testing.assert_allclose(uneven.plume_direction_deg, [320.0] * 2)
    drawn, words = field_scenario(PAPER, uneven)
    assert drawn.weather.wind_speed_m_s == pytest.approx(84.0 / 18) and "4.67 m/s" in words
    # next sees that wind too, not the last observation's 6 m/s
    assert _flight_weather(uneven, PAPER, None).wind_speed_m_s[0] == pytest.approx(84.0 / 18)
    # where the direction drifts, each observation's own, and the last one's for next
    drift = PAPER.replace(weather=replace(PAPER.weather, direction_drift_deg=5.0))
    own = obs_with([4.0] * 12 + [6.0] * 6, drift)
    np.testing.assert_allclose(own.plume_speed_m_s, [4.0, 6.0])
    assert _flight_weather(own, drift, None).wind_speed_m_s[0] == pytest.approx(6.0)
    # the warning judges the plume's wind: light in one of two drifting observations, not
    # over a steady flight whose mean is 1.8 m/s; a calm one is named as calm
    assert not any("mean wind" in w for w in
                   infer_flux(obs_with([0.6] * 12 + [3.0] * 12), PAPER, rng=0).warnings)
    light = infer_flux(obs_with([0.6] * 12 + [3.0] * 12, drift), drift, rng=0).warnings
    assert any(w.startswith("1 of 2 observations had a mean wind below 1 m/s (the lightest "
                            "0.6 m/s)") for w in light)
    calm = infer_flux(obs_with([0.0] * 12), PAPER, rng=0).warnings
    assert any("(the lightest calm, at most 0.1 m/s)" in w for w in calm)


def test_a_reading_in_the_near_field_of_the_source_is_named():
    # one stray fix 25 m downwind of the ground-level source and 1 m up, where the point-source
    # plume diverges: its footprint is many times any cell centre's, and the estimate follows it
    from fluxpilot.survey.infer import infer_flux

    flight = simulate_log([(0, 9), (1, 9), (2, 9), (2, 8), (2, 7), (3, 7)], PAPER,
                          build_footprint(PAPER), flux=250.0, rng=3)
    clean = fieldlog.group_readings(flight, PAPER)
    assert clean.near_field is None
    assert not any("near" in w or "diverges" in w
                   for w in infer_flux(clean, PAPER, rng=0).warnings)
    x, z = flight.x_m.copy(), flight.z_m.copy()
    x[30], z[30] = 175.0, 1.0                      # reading 31 (1-based), the third waypoint's
    stray = replace(flight, x_m=x, z_m=z, y_m=np.where(np.arange(x.size) == 30, 825.0,
                                                       flight.y_m),
                    line=np.arange(2, x.size + 2))
    obs = fieldlog.group_readings(stray, PAPER)
    nf = obs.near_field
    assert nf is not None and nf.readings == 1 and nf.line == 32
    assert (nf.x_m, nf.y_m, nf.z_m) == (175.0, 825.0, 1.0)
    assert nf.ratio > fieldlog.NEAR_FIELD_RATIO
    # against the plume's peak over the whole-cell offsets from the source (a waypoint's best)
    from fluxpilot.model.footprint import plume_parameters
    from fluxpilot.model.plume import concentration_ppm, flux_to_emission

    k = fieldlog._footprints(stray.x_m, stray.y_m, stray.z_m,
                             *fieldlog._reading_wind(stray, PAPER), PAPER)[:, 0]
    d = np.arange(-9, 10) * 100.0
    peak = concentration_ppm(flux_to_emission(1.0, 100.0), 150.0 + d[:, None], 850.0 + d,
                             10.0, background_ppm=0.0, **plume_parameters(PAPER)).max()
    assert peak == pytest.approx(build_footprint(PAPER).values[0].max())   # at (2, 7)
    assert nf.ratio == pytest.approx(k[30] / peak, rel=1e-9)
    warning = [w for w in infer_flux(obs, PAPER, rng=0).warnings if "diverges" in w]
    assert len(warning) == 1 and "line 32" in warning[0] and "1 reading sees" in warning[0]


def test_a_repeated_mapped_column_is_named_the_same_whatever_the_hash_seed():
    # a set's order had picked which repeated column the message named (PYTHONHASHSEED)
    import os
    import subprocess
    import sys

    code = ("from fluxpilot.errors import FluxpilotError\n"
            "from fluxpilot.survey.logs import _mapped_header\n"
            "cols = ['t', 'lat', 'lon', 'lat', 'lon', 'z', 'c']\n"
            "try:\n"
            "    _mapped_header(cols, 'f.csv', 1, {'time': 't', 'latitude_deg': 'lat',\n"
            "                   'longitude_deg': 'lon', 'altitude_m': 'z', 'co2_ppm': 'c'})\n"
            "except FluxpilotError as exc:\n"
            "    print(exc)\n")
    said = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env={**os.environ, "PYTHONHASHSEED": str(h)}).stdout
            for h in range(4)}
    assert len(said) == 1 and "'lat'" in said.pop()


def test_the_first_observations_carry_their_own_readings_diagnostics():
    # head(n) kept the whole log's zero readings and near-field reading: infer warned of
    # "12 of 24 readings exactly 0 ppm" and of a line it never used
    text = (HEAD + "250,750,10,600\n" * 12 + "350,750,10,450\n" * 12 + "450,750,10,0\n" * 12
            + "160,840,1,900\n")
    obs = fieldlog.group_readings(fieldlog.parse_log(text, PAPER), PAPER)
    assert obs.zero_readings == 12 and obs.near_field is not None
    first = obs.head(2)
    assert first.zero_readings == 0 and first.near_field is None
    assert obs.head(3).zero_readings == 12 and obs.head(3).near_field is None
    assert obs.head(4).near_field == obs.near_field


def test_a_column_mapping_says_a_column_of_our_name_needs_mapping_too():
    site = PAPER.replace(site=Site(origin_lat_deg=59.94, origin_lon_deg=10.72))
    with pytest.raises(InputFileError, match=r"\(header: Latitude, longitude, alt_m, co2\); "
                       r"with a column mapping only the columns it names are read: map "
                       r'alt_m = "alt_m" too; .*\(columns= in Python\)'):
        fieldlog.parse_log("Latitude,longitude,alt_m,co2\n59.9467,10.7245,10,600\n", site,
                           columns={"lat": "latitude", "lon": "longitude", "co2_ppm": "co2"})


def test_read_path_takes_a_path_object(tmp_path):
    p = tmp_path / "cells.txt"
    p.write_text("0,9;1,9\n")
    assert plans.read_path(p) == plans.read_path(str(p)) == [(0, 9), (1, 9)]


def test_a_plan_csv_with_blank_lines_names_the_right_line(tmp_path):
    # the reader skips blank rows, which a count of rows had taken for lines (line 3 for
    # line 4), and a blank first line had been read as an empty header ("no column cell_x")
    p = tmp_path / "p.csv"
    p.write_text("waypoint,cell_x,cell_y,observations\n0,1,1,1\n\n1,2,x,1\n")
    with pytest.raises(InputFileError, match=r"p.csv, line 4: cell_x, cell_y and observations"):
        plans.read_path(p)
    p.write_text("\nwaypoint,cell_x,cell_y,observations\n0,1,1,2\n")
    assert plans.read_path(p) == [(1, 1), (1, 1)]
    p.write_text("\n\nwaypoint,cell_x\n0,1\n")
    with pytest.raises(InputFileError, match=r"p.csv, line 3: no column cell_y"):
        plans.read_path(p)


@pytest.mark.parametrize("text, said", [
    # a second header line where two logs were joined: "'x_m' is not a number" alone
    ("x_m,y_m,z_m,co2_ppm\n250,750,10,600\nx_m,y_m,z_m,co2_ppm\n250,750,10,600\n",
     "line 3: x_m = 'x_m' is not allowed: not a number; expected metres along the grid's x "
     "axis"),
    ("time,x_m,y_m,z_m,co2_ppm\n0,250,750,10,600\ntime,250,750,10,600\n",
     "the line repeats the header (logs joined end to end?): remove it"),
    # two logs joined, each beginning with a byte-order mark: "'\ufeffx_m' is not a number"
    ("\ufeffx_m,y_m,z_m,co2_ppm\n250,750,10,600\n\ufeffx_m,y_m,z_m,co2_ppm\n",
     "the line repeats the header (logs joined end to end?): remove it"),
    ("x_m,y_m,z_m,co2_ppm\n250,750,10,600\n\ufeff250,750,10,600\n",
     "< 1000; the cell begins with a byte-order mark (U+FEFF), as a file's first line does "
     "(logs joined end to end?): remove it"),
    # a note written into the log ("the row has 1 cells")
    ("x_m,y_m,z_m,co2_ppm\n250,750,10,600\n# battery swap\n250,750,10,600\n",
     "line 3: the row has 1 cell, the header (line 1) has 4: x_m, y_m, z_m, co2_ppm; a "
     "comment line is not part of a flight log: remove it"),
    # a CO2 log in ppb: the range alone had not said which unit
    ("x_m,y_m,z_m,co2_ppm\n250,750,10,405158.2\n",
     "; a reading in ppb is 1000 times its ppm: divide the column by 1000"),
    # a time of day without its date
    ("time,x_m,y_m,z_m,co2_ppm\n23:50:00,250,750,10,600\n",
     "not a time; expected seconds (a finite number) or an ISO 8601 time such as "
     "2024-06-01T10:15:00Z; a time of day needs its date (2024-06-01T23:50:00)"),
    # seconds of the day passing midnight: "rows must be in the order" of rows that were
    ("time,x_m,y_m,z_m,co2_ppm\n86390,250,750,10,600\n0,250,750,10,600\n",
     "seconds of the day start again at midnight: add 86400 to the readings after it"),
    # a comma ending the header line
    ("x_m,y_m,z_m,co2_ppm,\n250,750,10,600,\n",
     "column 5 of the header has no name (allowed columns: x_m, y_m, z_m, lat, lon, alt_m, "
     "co2_ppm, time, sigma_ppm, wind_speed_m_s, wind_direction_deg, temperature_c, "
     "pressure_hpa); a comma at the end of the header line makes an empty last column"),
])
def test_field_equipment_mistakes_are_named(text, said):
    with pytest.raises(InputFileError) as err:
        fieldlog.parse_log(text, PAPER, name="f.csv")
    assert said in str(err.value), str(err.value)


def test_a_log_saved_as_utf16_is_told_to_be_saved_as_utf8(tmp_path):
    # Windows' "Unicode text": only "byte 0xff ... is not UTF-8 text", or "a NUL byte"
    text = "x_m,y_m,z_m,co2_ppm\n250,750,10,600\n"
    for encoding, said in (("utf-16", "byte 0xff at offset 0 is not UTF-8 text"),
                           ("utf-16-le", "contains a NUL byte"),
                           ("utf-16-be", "contains a NUL byte")):
        p = tmp_path / f"{encoding}.csv"
        p.write_bytes(text.encode(encoding))
        with pytest.raises(InputFileError) as err:
            fieldlog.read_log(p, PAPER)
        assert said in str(err.value) and str(err.value).endswith(
            "; it looks like UTF-16 text: save it as UTF-8"), str(err.value)
    for raw in (b"x_m,y_m,z_m,co2_ppm\n250,750,10,\xb5\n",      # Latin-1, not UTF-16
                bytes(4096)):                                     # a zeroed file
        p.write_bytes(raw)
        with pytest.raises(InputFileError) as err:
            fieldlog.read_log(p, PAPER)
        assert "UTF-16" not in str(err.value), str(err.value)


def test_a_compressed_or_archived_log_is_named_for_what_it_is(tmp_path, monkeypatch):
    # a log sent as log.csv.gz had been told "byte 0x8b at offset 1 is not UTF-8 text"
    import bz2
    import gzip
    import io
    import lzma
    import zipfile
    text = b"x_m,y_m,z_m,co2_ppm\n250,750,10,600\n"
    packed = io.BytesIO()
    with zipfile.ZipFile(packed, "w") as z:
        z.writestr("log.csv", text)
    for raw, said in ((gzip.compress(text), "is a gzip-compressed file"),
                      (bz2.compress(text), "is a bzip2-compressed file"),
                      (lzma.compress(text), "is an xz-compressed file"),
                      (b"\x28\xb5\x2f\xfd" + bytes(12), "is a zstd-compressed file"),
                      (packed.getvalue(), "is a zip archive")):
        p = tmp_path / "log.csv"
        p.write_bytes(raw)
        with pytest.raises(InputFileError) as err:
            fieldlog.read_log(p, PAPER)
        assert str(err.value) == (f"{p}: {said}, not the CSV text of a flight log: unpack it "
                                  "first and give the file inside"), str(err.value)
    # a header that begins as bzip2's magic does is a header
    p.write_bytes(b"BZh_note,x_m,y_m,z_m,co2_ppm\na,250,750,10,600\n")
    with pytest.raises(InputFileError) as err:
        fieldlog.read_log(p, PAPER)
    assert "unpack it" not in str(err.value) and "'BZh_note'" in str(err.value), str(err.value)
    # nothing on standard input is named as that, not as an empty file
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"")))
    with pytest.raises(InputFileError) as err:
        fieldlog.read_log("-", PAPER)
    assert str(err.value).startswith("-: standard input is empty; a flight log needs a header"
                                     ), str(err.value)


def test_a_log_named_with_a_trailing_slash_is_not_read_as_the_file(tmp_path):
    # pathlib drops the slash: "log.csv/" had been read as log.csv
    p = tmp_path / "log.csv"
    p.write_text("x_m,y_m,z_m,co2_ppm\n250,750,10,600\n")
    with pytest.raises(InputFileError) as err:
        fieldlog.read_log(f"{p}/", PAPER)
    assert str(err.value) == (f"{p}/: ends with a slash, as a folder's name does, but {p} is "
                              "a file: give it without the slash")
    with pytest.raises(InputFileError) as err:
        fieldlog.read_log(p / "inner.csv", PAPER)          # a file where a folder goes
    assert str(err.value) == f"{p / 'inner.csv'}: cannot be read (Not a directory)"
    assert fieldlog.read_log(p, PAPER).co2_ppm.tolist() == [600.0]


def test_a_repeated_header_in_capitals_is_named_as_a_repeated_header():
    # the header's names are read whatever their case (X_m is x_m): a repeated header of a
    # logger that writes capitals had been told only "'X_m' is not a number"
    text = ("Time,X_m,Y_m,Z_m,CO2_ppm\n0,250,750,10,600\n"
            "Time,X_m,Y_m,Z_m,CO2_ppm\n5,250,750,10,600\n")
    with pytest.raises(InputFileError) as err:
        fieldlog.parse_log(text, PAPER, name="f.csv")
    assert "line 3: x_m = 'X_m' is not allowed" in str(err.value), str(err.value)
    assert "the line repeats the header (logs joined end to end?): remove it" in \
        str(err.value), str(err.value)


def test_seconds_of_the_day_passing_midnight_minutes_apart_are_named():
    # 86000 s then 100 s is 500 s later over midnight, not only the last seconds of the day:
    # the hint covers a step back of about a day (within an hour)
    text = "time,x_m,y_m,z_m,co2_ppm\n86000,250,750,10,600\n100,250,750,10,600\n"
    with pytest.raises(InputFileError) as err:
        fieldlog.parse_log(text, PAPER, name="f.csv")
    assert "seconds of the day start again at midnight: add 86400 to the readings after it" \
        in str(err.value), str(err.value)


def test_a_time_of_day_without_seconds_is_told_it_needs_its_date():
    # loggers write hh:mm as often as hh:mm:ss: "23:50" had been told only "not a time"
    text = "time,x_m,y_m,z_m,co2_ppm\n23:50,250,750,10,600\n"
    with pytest.raises(InputFileError) as err:
        fieldlog.parse_log(text, PAPER, name="f.csv")
    assert "a time of day needs its date (2024-06-01T23:50)" in str(err.value), str(err.value)


def test_a_log_built_in_code_gets_the_readers_air_ranges_and_its_wind_in_pairs():
    # a pressure in Pa given as hPa had made the flux 100 times too high, a temperature in K
    # as degrees C 1.9 times too low; a wind speed without its direction failed deep in
    # group_readings, a direction alone was dropped
    n = 3
    base = dict(x_m=np.full(n, 250.0), y_m=np.full(n, 750.0), z_m=np.full(n, 10.0),
                co2_ppm=np.full(n, 600.0))
    with pytest.raises(ValueError, match="pressure_hpa must be the air pressure in hPa, 300 "
                       "to 1100: reading 1 is 101325"):
        fieldlog.FlightLog(**base, pressure_hpa=np.full(n, 101325.0))
    with pytest.raises(ValueError, match="temperature_c must be the air temperature in "
                       "degrees C, -80 to 60: reading 1 is 298.15"):
        fieldlog.FlightLog(**base, temperature_c=np.full(n, 298.15))
    for wind in ("wind_speed_m_s", "wind_direction_deg"):
        with pytest.raises(ValueError, match="wind_speed_m_s and wind_direction_deg go "
                           "together"):
            fieldlog.FlightLog(**base, **{wind: np.full(n, 3.0)})
    with pytest.raises(ValueError, match=r"co2_ppm must be shaped \(readings,\), got shape"):
        fieldlog.FlightLog(250.0, 750.0, 10.0, 600.0)
    assert len(fieldlog.FlightLog(**base, temperature_c=np.full(n, 20.0),
                         pressure_hpa=np.full(n, 1000.0))) == n


def test_parse_log_names_bytes_and_a_scenarios_name_passed_for_its_arguments():
    text = "x_m,y_m,z_m,co2_ppm\n250,750,10,600\n"
    with pytest.raises(TypeError, match="decode bytes first"):
        fieldlog.parse_log(text.encode(), PAPER)
    with pytest.raises(TypeError, match="load a named one with fluxpilot.config.load_scenario"):
        fieldlog.parse_log(text, "paper")


def _simulated_text(seed: int = 3) -> str:
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.survey.simulate import simulate_log

    cells = [(0, 9), (1, 9), (1, 8), (2, 8), (2, 7), (2, 7)] + [(3, 7)] * 10
    log = simulate_log(cells, PAPER, build_footprint(PAPER), flux=250.0, rng=seed)
    return fieldlog.format_log(log, decimals=fieldlog.ppm_decimals(PAPER.sensor.noise_sd_ppm))


def test_readings_repeated_by_a_stuck_sensor_or_a_doubled_logger_are_warned_of():
    # 30 identical readings over the plume had given a flux of 24 for a true 250, warned
    # only that the log never crossed the plume; rows written twice halve the interval
    from fluxpilot.survey.infer import infer_flux

    text = _simulated_text()
    lines = text.splitlines(keepends=True)
    assert fieldlog.group_readings(fieldlog.parse_log(text, PAPER), PAPER).repeats is None
    c = lines[0].strip().split(",").index("co2_ppm")
    stuck = lines[:1] + [lines[i] if not 61 <= i < 91 else ",".join(
        lines[i].rstrip("\n").split(",")[:c] + [lines[60].rstrip("\n").split(",")[c]]
        + lines[i].rstrip("\n").split(",")[c + 1:]) + "\n" for i in range(1, len(lines))]
    obs = fieldlog.group_readings(fieldlog.parse_log("".join(stuck), PAPER, name="s.csv"),
                                  PAPER)
    rep = obs.repeats
    assert (rep.readings, rep.run, rep.first_line, rep.last_line) == (30, 31, 61, 91)
    said = [w for w in infer_flux(obs, PAPER, rng=0).warnings if "repeat the reading" in w]
    assert len(said) == 1 and "the longest run 31 readings of" in said[0] \
        and "lines 61 to 91" in said[0]
    # the flight as it was after five observations (lines 2 to 61) holds only the run's first
    # reading, after six (to line 73) twelve of its repeats
    assert obs.head(5).repeats is None
    assert (obs.head(6).repeats.readings, obs.head(6).repeats.last_line) == (12, 73)
    doubled = lines[:1] + [row for row in lines[1:] for _ in (0, 1)]
    rep = fieldlog.group_readings(fieldlog.parse_log("".join(doubled), PAPER), PAPER).repeats
    assert rep.readings == len(lines) - 1 and rep.run == 2


def test_repeats_a_coarse_sensor_writes_are_not_taken_for_a_stuck_one():
    # a sensor of sd 0.5 ppm written to whole ppm repeats its readings often, by chance
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.survey.simulate import simulate_log

    s = replace(PAPER, sensor=replace(PAPER.sensor, noise_sd_ppm=0.5))
    log = simulate_log([(3, 7)] * 16, s, build_footprint(s), flux=250.0, rng=1)
    text = fieldlog.format_log(log, decimals=0)
    obs = fieldlog.group_readings(fieldlog.parse_log(text, s), s)
    assert obs.repeats is None and np.any(np.diff(fieldlog.parse_log(text, s).co2_ppm) == 0)


def test_repeats_of_a_sensor_quieter_than_its_stated_noise_are_not_taken_for_a_stuck_one():
    # a stated sd of 1 ppm for a sensor of 0.3 written to 0.1 ppm (a tenth of its readings
    # repeat by chance) had been warned of in 10 of 10 logs at 1 Hz as a stuck sensor
    s = replace(PAPER, sensor=replace(PAPER.sensor, noise_sd_ppm=1.0))
    rng = np.random.default_rng(0)
    rows, t = ["x_m,y_m,z_m,time,co2_ppm"], 0.0
    for i in range(10):
        for _ in range(120):
            rows.append(f"{i * 100 + 50},950,10,{t:.1f},{420 + rng.normal(0, 0.3):.1f}")
            t += 1.0
        t += 20.0
    obs = fieldlog.group_readings(fieldlog.parse_log("\n".join(rows) + "\n", s), s)
    assert obs.repeats is None
    stuck = rows[:200] + [",".join(r.split(",")[:4] + ["421.7"]) for r in rows[200:260]] \
        + rows[260:]                       # 60 readings frozen at one value
    obs = fieldlog.group_readings(fieldlog.parse_log("\n".join(stuck) + "\n", s), s)
    assert obs.repeats is not None and obs.repeats.run == 60


def _rows(text: str) -> tuple[str, list[list[str]]]:
    lines = text.splitlines()
    return lines[0] + "\n", [row.split(",") for row in lines[1:]]


def _text(head: str, rows: list[list[str]]) -> str:
    return head + "".join(",".join(r) + "\n" for r in rows)


def test_a_position_fix_that_jumps_away_and_back_is_named_and_a_clean_one_is_not():
    # each reading's footprint is taken at its logged position: 6 readings of 192 logged
    # 500 m off their hover for one reading each had moved a flux of 250 to 261 (interval
    # 256 to 266) with no word; a dropout written as (0, 0), once a hover, to 273
    from fluxpilot.survey.infer import infer_flux

    head, rows = _rows(_simulated_text())
    clean = fieldlog.group_readings(fieldlog.parse_log(_text(head, rows), PAPER), PAPER)
    assert clean.jumps is None
    rows[78][1] = "250.000"                          # line 80, hovering at y = 750 m
    rows[98][:2] = rows[99][:2] = ["0", "0"]         # lines 100 and 101, hovering at (350, 750)
    obs = fieldlog.group_readings(fieldlog.parse_log(_text(head, rows), PAPER, name="j.csv"),
                                  PAPER)
    assert (obs.jumps.kind, obs.jumps.readings, obs.jumps.lines) == \
        ("jump", 3, ((80, 80), (100, 101)))
    assert obs.jumps.size == pytest.approx(float(np.hypot(350.0, 750.0)))
    said = [w for w in infer_flux(obs, PAPER, rng=0).warnings if "a GPS glitch" in w]
    assert len(said) == 1 and said[0].startswith("3 readings (lines 80, 100 to 101) lie up "
                                                 "to 828 m from the readings either side")
    assert "faster than 10 m/s (2 times flight.speed_m_s)" in said[0]
    # the flight as it was: after the 7th observation (lines 2 to 85) the first alone
    assert obs.head(6).jumps is None and obs.head(7).jumps.lines == ((80, 80),)
    # a fix wandering 1.5 m (sd) at 10 Hz, and a transit logged every 10 s at 5 m/s, are
    # neither: their neighbours do not lie together, or lie within 10 m
    rng = np.random.default_rng(0)
    t = np.arange(3000) / 10.0
    x, y = 250.0 + rng.normal(0.0, 1.5, t.size), 750.0 + rng.normal(0.0, 1.5, t.size)
    x[1500:] += 5.0 * (t[1500:] - t[1500])           # then the way to the next cells
    wander = fieldlog.FlightLog(x.clip(0, 999), y, np.full(t.size, 10.0),
                                np.full(t.size, 420.0), time_s=t)
    assert fieldlog.group_readings(wander, PAPER).jumps is None
    # nor are observations of 3 readings on a diagonal path, logged without times (taken
    # 10 s apart: 141 m in 10 s), which had been told they were glitches
    three = PAPER.replace(sensor=replace(PAPER.sensor, samples_per_observation=3))
    text = HEAD + "".join(f"{p},10,420\n" * 3 for p in ("150,150", "250,250") * 2)
    obs = fieldlog.group_readings(fieldlog.parse_log(text, three), three)
    assert obs.cell.tolist() == [[1, 1], [2, 2], [1, 1], [2, 2]] and obs.jumps is None


def _made(points, t=None, z=None) -> "fieldlog.FlightLog":
    """A log made in code at ``points`` (x, y) m, 400 ppm, at 10 m unless ``z``."""
    p = np.asarray(points, dtype=float)
    return fieldlog.FlightLog(p[:, 0], p[:, 1], np.full(len(p), 10.0) if z is None else
                              np.asarray(z, dtype=float), np.full(len(p), 400.0),
                              time_s=None if t is None else np.asarray(t, dtype=float))


_HOVER = [(350.0, 750.0)]
# an L-shaped transit at 12 m/s logged every 10 s: straight, then round a corner
_L_TRANSIT = ([(50.0, 950.0)] * 12 + [(50.0 + 120 * k, 950.0) for k in range(1, 7)]
              + [(770.0, 950.0 - 120 * k) for k in range(1, 5)] + [(770.0, 470.0)] * 12)


@pytest.mark.parametrize("points, t, expected", [
    # a dropout to (0, 0) of 3 readings (the longest run taken), without times
    (_HOVER * 12 + [(0.0, 0.0)] * 3 + _HOVER * 12, None, (3, 827.6)),
    # at 1 Hz, one fix 40 m and one 28 m off: over a quarter of a cell, and over 10 m
    (_HOVER * 30 + [(390.0, 750.0)] + _HOVER * 30, np.arange(61.0), (1, 40.0)),
    (_HOVER * 30 + [(378.0, 750.0)] + _HOVER * 30, np.arange(61.0), (1, 28.0)),
    # a fast drone's corner: its neighbours do not lie together
    (_L_TRANSIT, 10.0 * np.arange(len(_L_TRANSIT)), None),
    # 150 m off, reached after a 60 s gap in the log (or left after one): a drone could
    (_HOVER * 12 + [(500.0, 750.0)] + _HOVER * 12,
     np.r_[10.0 * np.arange(12), 170.0, 180.0 + 10.0 * np.arange(12)], None),
    (_HOVER * 12 + [(500.0, 750.0)] + _HOVER * 12,
     np.r_[10.0 * np.arange(12), 120.0, 180.0 + 10.0 * np.arange(12)], None),
    # (0, 0) written with the reading before's time stamp: a step of 0 s is as fast as any
    (_HOVER * 12 + [(0.0, 0.0)] + _HOVER * 12,
     np.r_[10.0 * np.arange(12), 110.0, 120.0 + 10.0 * np.arange(12)], (1, 827.6)),
    # two glitches of different sizes: the warning's "up to" is the larger
    (_HOVER * 12 + [(350.0, 250.0)] + _HOVER * 12 + [(0.0, 0.0)] + _HOVER * 12, None,
     (2, 827.6)),
])
def test_jumps_of_the_fix_pinned_on_small_cases(points, t, expected):
    # found unpinned by mutation testing: the run length, the least distance, the
    # neighbours lying together, both steps fast, a 0 s step, the largest size
    j = fieldlog.group_readings(_made(points, t), PAPER).jumps
    assert (None if j is None else (j.readings, round(j.size, 1))) == expected
    if j is not None:
        assert j.lines == ()                     # a log made in code has no lines to name
        assert j.describe().startswith(f"{j.readings} reading{'s' if j.readings > 1 else ''} "
                                       "lie")


def test_jumps_pinned_against_the_lag_the_hover_half_and_milliseconds():
    # observations of 6 readings, without times, hopping diagonally half an observation
    # (3 readings): a hover, whatever its speed, not a glitch
    six = PAPER.replace(sensor=replace(PAPER.sensor, samples_per_observation=6))
    hops = ([(150.0, 150.0)] * 6 + [(250.0, 250.0)] * 3) * 2 + [(150.0, 150.0)] * 6
    assert fieldlog.group_readings(_made(hops), six).jumps is None
    # under a 20 s inlet lag the jump is named on its own line (22), not where the lag moves
    lag = PAPER.replace(sensor=replace(PAPER.sensor, inlet_lag_s=20.0))
    rows = [f"{10 * k},350,750,10,400" for k in range(40)]
    rows[20] = "200,0,0,10,400"
    text = "time,x_m,y_m,z_m,co2_ppm\n" + "\n".join(rows) + "\n"
    obs = fieldlog.group_readings(fieldlog.parse_log(text, lag, name="g.csv"), lag)
    assert obs.jumps.lines == ((22, 22),)
    # a 20 Hz analyser's milliseconds (steps of 50) are refused, as 10 Hz's (100) are
    rows = "".join(f"{50 * k},50,950,10,400\n" for k in range(600))
    with pytest.raises(InputFileError, match="readings 50 s apart"):
        fieldlog.readings_per_observation(
            fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + rows, PAPER), PAPER)
    # a log all on the ground so far (before take-off) is taking its first observation
    warm = fieldlog.group_readings(_made([(50.0, 950.0)] * 30, z=np.zeros(30)), PAPER)
    assert warm.flight_observations().tolist() == [True]
    # a hover whose fix sits in four clusters of 3 readings, 25 m apart: a quarter of its
    # readings about the reading nearest its median make it a hover
    clusters = ([(150.0, 750.0)] * 12 + [(x, 750.0) for x in (225.0, 250.0, 275.0, 290.0)
                                          for _ in range(3)] + [(350.0, 750.0)] * 12)
    assert fieldlog.group_readings(_made(clusters), PAPER).held.tolist() == [12, 3, 12]
    # "under 1 m": readings at 1.0 m are flown; the flight's height is that of its readings
    # at 1 m or more (30 m here, against the scenario's 10), not of all above 0
    assert fieldlog.group_readings(_made(_HOVER * 48, z=[10.0] * 24 + [1.0] * 12 + [10.0] * 12),
                                   PAPER).grounded is None
    g = fieldlog.group_readings(_made([(50.0, 950.0)] * 100 + _HOVER * 24,
                                      z=[0.3] * 100 + [30.0] * 24), PAPER).grounded
    assert (g.readings, g.size) == (100, 30.0)


def test_a_sentinel_value_far_from_its_observations_others_is_named():
    # a logger's 9999 ppm for a missing reading is averaged into its observation's mean;
    # only the misfit could tell, and in a survey one observation's mean fits some cell
    from fluxpilot.survey.infer import log_warnings

    head, rows = _rows(_simulated_text())
    clean = fieldlog.group_readings(fieldlog.parse_log(_text(head, rows), PAPER), PAPER)
    assert clean.sentinels is None
    rows[40][4] = "9999"                             # line 42, in the 4th observation
    rows[44][4] = "65535"                            # line 46, in the same
    obs = fieldlog.group_readings(fieldlog.parse_log(_text(head, rows), PAPER, name="s.csv"),
                                  PAPER)
    sp = obs.sentinels
    assert (sp.kind, sp.readings, sp.lines) == ("sentinel", 2, ((42, 42), (46, 46)))
    values = np.array([float(r[4]) for r in rows[36:48] if r[4] not in ("9999", "65535")])
    median = float(np.median(values))                # its other readings': lines 38 to 49
    spread = max(PAPER.sensor.noise_sd_ppm, 1.4826 * float(np.median(np.abs(values - median))))
    assert sp.size == pytest.approx((65535.0 - median) / spread)
    said = [w for w in log_warnings(obs, PAPER) if "missing reading" in w]
    assert len(said) == 1 and said[0].startswith(
        "2 readings (lines 42, 46) hold values that loggers write for a missing reading "
        f"(65535 ppm, {sp.size:.3g} sds from the median of the farthest one's observation's "
        f"other readings, {median:.5g} ppm;")
    assert "The observation averages them in" in said[0]
    assert said[0].endswith("leave them out where the logger wrote them for a missing reading")
    rows[44][4], rows[100][4] = rows[43][4], "9999.00"     # lines 46 and 102: two observations
    two = fieldlog.group_readings(fieldlog.parse_log(_text(head, rows), PAPER), PAPER).sentinels
    assert two.lines == ((42, 42), (102, 102))
    assert "Their observations average them in" in two.describe()
    assert obs.head(3).sentinels is None and obs.head(4).sentinels.readings == 2
    # the median needs 2 other readings
    two = PAPER.replace(sensor=replace(PAPER.sensor, samples_per_observation=2))
    text = HEAD + "150,950,10,420\n150,950,10,9999\n" + "250,950,10,420\n" * 2
    assert fieldlog.group_readings(fieldlog.parse_log(text, two), two).sentinels is None
    three = PAPER.replace(sensor=replace(PAPER.sensor, samples_per_observation=3))
    text = HEAD + "150,950,10,420\n150,950,10,999.9\n150,950,10,421\n"
    assert fieldlog.group_readings(fieldlog.parse_log(text, three), three).sentinels.lines == \
        ((3, 3),)
    # 999 ppm is a reading (an integer-ppm logger reads it in a plume now and then), even
    # far from a hover's others
    text = HEAD + "".join(f"150,950,10,{v}\n" for v in [400] * 12 + [999])
    assert fieldlog.group_readings(fieldlog.parse_log(text, PAPER), PAPER).sentinels is None


def test_only_nines_just_under_a_power_of_ten_are_sentinels():
    # 99990 and 999990 ppm are CH4 readings near a leak, and 9999.02 one of a two-decimal
    # logger: telling the user to leave them out would lose honest readings
    values = [99990.0, 999990.0, 9999.02, 9999.5, 99.9, 9998.0, 99999.0, 999.99, 32767.0]
    assert fieldlog.sentinel_values(values).tolist() == [False] * 6 + [True] * 3
    # the median of an odd count of other readings is the middle one
    four = PAPER.replace(sensor=replace(PAPER.sensor, samples_per_observation=4))
    text = HEAD + "".join(f"150,950,10,{v}\n" for v in (420, 9999, 430, 421))
    sp = fieldlog.group_readings(fieldlog.parse_log(text, four), four).sentinels
    assert sp.lines == ((3, 3),) and sp.flagged["median_ppm"].tolist() == [421.0]


@pytest.mark.parametrize("kind", ["lognormal", "puffs"])
def test_a_turbulent_plume_is_no_sentinel(kind):
    # a plume's puffs lie hundreds of sds from a mostly-clean hover's median, and lognormal
    # fluctuations tens: a test of every reading's distance had warned of 205 honest readings
    # of a CH4 log and told the user to leave them out (the flux then 1,300 times too low)
    from fluxpilot.survey.infer import log_warnings

    log = fieldlog.parse_log(_simulated_text(), PAPER)
    rng = np.random.default_rng(0)
    excess = log.co2_ppm - PAPER.weather.background_ppm
    factor = (rng.lognormal(-0.5, 1.0, excess.size) if kind == "lognormal"
              else np.where(rng.random(excess.size) < 0.3, 1 / 0.3, 0.0))
    rough = replace(log, co2_ppm=np.maximum(PAPER.weather.background_ppm + excess * factor, 0.0))
    obs = fieldlog.group_readings(rough, PAPER)
    assert obs.sentinels is None
    assert not any("missing reading" in w for w in log_warnings(obs, PAPER))


def test_readings_on_the_ground_count_toward_no_observation_and_are_named():
    # a battery swap on the ground (5 minutes at 0 m, the clock running) in a CSV log had
    # made `next` count 3 observations more than were flown (8 of 16, not 5)
    from fluxpilot.survey.infer import log_warnings

    head, rows = _rows(_simulated_text())
    flown = rows[:60]
    swap = [[*rows[35][:2], "0", f"{float(rows[35][3]) + 10.0 * (k + 1):.3f}", "400.5"]
            for k in range(30)]
    later = [[*r[:3], f"{float(r[3]) + 300.0:.3f}", r[4]] for r in rows[36:60]]
    text = _text(head, rows[:36] + swap + later)
    obs = fieldlog.group_readings(fieldlog.parse_log(text, PAPER, name="s.csv"), PAPER)
    before = fieldlog.group_readings(fieldlog.parse_log(_text(head, flown), PAPER), PAPER)
    assert int(obs.flight_observations().sum()) == int(before.flight_observations().sum()) == 5
    assert before.grounded is None
    g = obs.grounded
    assert (g.kind, g.readings, g.lines, g.size) == ("ground", 30, ((38, 67),), 10.0)
    said = [w for w in log_warnings(obs, PAPER) if "above the ground" in w]
    assert len(said) == 1 and said[0].startswith(
        "30 readings (lines 38 to 67) were logged under 1 m above the ground, where the "
        "flight flies at about 10 m")
    # a flight at 2 m has no ground readings to tell from its own; one all on the ground so
    # far (before take-off), or with one reading of its climb at 2 m (which had switched the
    # test off), is told by the scenario's altitude, 10 m
    low = PAPER.replace(grid=replace(PAPER.grid, altitude_m=2.0))
    low_rows = [[*r[:2], "0.5" if i % 12 == 5 else "2", *r[3:]] for i, r in enumerate(flown)]
    assert fieldlog.group_readings(fieldlog.parse_log(_text(head, low_rows), low),
                                   low).grounded is None
    climb = [*swap[-1][:2], "2", f"{float(swap[-1][3]) + 10:.3f}", "400"]
    for rows_ in (swap, swap + [climb]):
        warm = fieldlog.group_readings(fieldlog.parse_log(_text(head, rows_), PAPER), PAPER)
        assert warm.grounded.readings == 30 and not warm.flight_observations()[:-1].any()
    # a landing at home after the first observations is not an observation being taken
    home = [[*rows[0][:2], "0", f"{float(rows[35][3]) + 40.0 + 10.0 * k:.3f}", "400.5"]
            for k in range(20)]
    obs = fieldlog.group_readings(fieldlog.parse_log(_text(head, rows[:36] + home), PAPER),
                                  PAPER)
    assert obs.flight_observations().tolist() == [True, True, True, False]


def test_a_clock_a_little_slow_under_a_long_warm_up_is_read_in_seconds():
    # 400 readings on the ground at the launch cell (67 minutes, over two flights' time),
    # 10.01 s apart against the sensor's 10 s, had been refused as milliseconds
    rows = "".join(f"{10.01 * k:.2f},50,950,10,400\n" for k in range(400))
    log = fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + rows, PAPER)
    assert fieldlog.readings_per_observation(log, PAPER) == 12
    # the milliseconds of a 10 Hz analyser are still refused
    rows = "".join(f"{100 * k},50,950,10,400\n" for k in range(600))
    with pytest.raises(InputFileError, match="milliseconds must be divided by 1000"):
        fieldlog.readings_per_observation(
            fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + rows, PAPER), PAPER)
