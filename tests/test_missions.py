"""Mission export (fluxpilot.survey.missions): QGroundControl .plan JSON and KML, checked for
structure, for the plan's positions and times, and for a grid turned at plan time."""

import contextlib
import dataclasses
import io
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from geographiclib.geodesic import Geodesic

from fluxpilot.cli.main import main
from fluxpilot.config import PAPER
from fluxpilot.config.scenario import Site
from fluxpilot.survey.geo import local_to_lonlat, lonlat_to_local
from fluxpilot.survey.missions import MAV_CMD, grid_outline, plan_kml, plan_qgc
from fluxpilot.survey.plans import flight_plan

SITE = PAPER.replace(name="demo", site=Site(origin_lat_deg=59.94, origin_lon_deg=10.72))
PATH = [(0, 9), (1, 9), (1, 9), (1, 8), (2, 8), (2, 8), (2, 8), (3, 8)]
KML = "{http://www.opengis.net/kml/2.2}"


def _run(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:
            code = exc.code
    return code, out.getvalue(), err.getvalue()


def _metres(lat_a, lon_a, lat_b, lon_b) -> float:
    """WGS84 geodesic distance (m), independent of the projection under test."""
    return Geodesic.WGS84.Inverse(lat_a, lon_a, lat_b, lon_b)["s12"]


def _bearing(lat_a, lon_a, lat_b, lon_b) -> float:
    """WGS84 geodesic bearing (degrees clockwise from north) from a to b."""
    return Geodesic.WGS84.Inverse(lat_a, lon_a, lat_b, lon_b)["azi1"] % 360


@pytest.mark.parametrize("lat0", [0.0, 30.0, 59.94, 78.0])
def test_the_projection_matches_wgs84_geodesics_over_two_kilometres(lat0):
    # one mean Earth radius for both axes was 0.36-0.56 % off (a 1 km grid 3.6 m too wide)
    site = Site(origin_lat_deg=lat0, origin_lon_deg=10.72)
    for bearing in range(0, 360, 15):
        for r in (100.0, 1000.0, 2000.0):
            b = math.radians(bearing)
            lon, lat = local_to_lonlat(r * math.sin(b), r * math.cos(b), site)
            g = Geodesic.WGS84.Inverse(lat0, 10.72, float(lat), float(lon))
            assert g["s12"] == pytest.approx(r, rel=3e-4), (bearing, r)
            assert abs((g["azi1"] - bearing + 180) % 360 - 180) < 0.05, (bearing, r)


def _inside(lat, lon, polygon) -> bool:
    """Ray casting in (lon, lat): is the point inside the polygon of [lat, lon] vertices?"""
    inside = False
    for (a_lat, a_lon), (b_lat, b_lon) in zip(polygon, polygon[1:] + polygon[:1]):
        if (a_lat > lat) != (b_lat > lat):
            cross = a_lon + (lat - a_lat) * (b_lon - a_lon) / (b_lat - a_lat)
            inside ^= lon < cross
    return inside


def check_qgc_plan(doc: dict) -> None:
    """The parts of QGroundControl's Plan file format a mission needs (its docs' "Plan File
    Format" and the plans in its test folder): required keys and their types."""
    assert doc["fileType"] == "Plan" and doc["version"] == 1
    assert isinstance(doc["groundStation"], str)
    m = doc["mission"]
    for key, kind in (("version", int), ("firmwareType", int), ("vehicleType", int),
                      ("globalPlanAltitudeMode", int), ("cruiseSpeed", float),
                      ("hoverSpeed", float), ("items", list), ("plannedHomePosition", list)):
        assert isinstance(m[key], kind), key
    assert m["version"] == 2 and len(m["plannedHomePosition"]) == 3 and m["items"]
    for n, item in enumerate(m["items"], start=1):
        assert item["type"] == "SimpleItem" and item["doJumpId"] == n
        assert item["autoContinue"] is True and isinstance(item["command"], int)
        assert isinstance(item["frame"], int) and len(item["params"]) == 7
        assert all(p is None or isinstance(p, (int, float)) for p in item["params"])
        if item["frame"] == 3:              # positions: relative altitude, as QGC writes them
            assert item["AltitudeMode"] == 1 and item["AMSLAltAboveTerrain"] is None
            assert item["Altitude"] == item["params"][6]
    fence = doc["geoFence"]
    assert fence["version"] == 2 and fence["circles"] == []
    for poly in fence["polygons"]:
        assert poly["version"] == 1 and isinstance(poly["inclusion"], bool)
        assert len(poly["polygon"]) >= 3 and all(len(v) == 2 for v in poly["polygon"])
    assert doc["rallyPoints"] == {"points": [], "version": 2}


def test_the_qgc_plan_flies_the_plans_waypoints_and_hovers(tmp_path):
    plan = flight_plan(PATH, SITE)
    doc = plan_qgc(plan, SITE, home_amsl_m=123.4)
    check_qgc_plan(doc)
    json.loads(json.dumps(doc, allow_nan=False))           # valid strict JSON
    items = doc["mission"]["items"]
    assert [i["command"] for i in items] == ([MAV_CMD["NAV_TAKEOFF"], MAV_CMD["DO_CHANGE_SPEED"]]
                                             + [MAV_CMD["NAV_WAYPOINT"]] * len(plan)
                                             + [MAV_CMD["NAV_RETURN_TO_LAUNCH"]])
    assert items[1]["params"][:3] == [1, SITE.flight.speed_m_s, -1]     # ground speed, m/s
    way = items[2:-1]
    np.testing.assert_allclose([w["params"][4] for w in way], plan.lat, atol=1e-7)
    np.testing.assert_allclose([w["params"][5] for w in way], plan.lon, atol=1e-7)
    assert [w["params"][6] for w in way] == [SITE.grid.altitude_m] * len(plan)
    # the hold time is the waypoint's hover: 120 s per observation in the paper
    assert [w["params"][0] for w in way] == [120.0, 240.0, 120.0, 360.0, 120.0]
    assert doc["mission"]["plannedHomePosition"] == [way[0]["params"][4], way[0]["params"][5],
                                                     123.4]
    assert doc["mission"]["hoverSpeed"] == SITE.flight.speed_m_s
    fence = doc["geoFence"]["polygons"][0]["polygon"]
    assert all(_inside(w["params"][4], w["params"][5], fence) for w in way)
    # neighbouring cells are 100 m apart on the ground
    for a, b in zip(way, way[1:]):
        d = _metres(a["params"][4], a["params"][5], b["params"][4], b["params"][5])
        assert d == pytest.approx(100.0, rel=1e-3)


@pytest.mark.parametrize("rotation", [0.0, 30.0, -75.0, 180.0])
def test_a_grid_turned_at_plan_time_points_its_y_axis_at_the_bearing(rotation):
    plan = flight_plan([(2, 2), (2, 3), (3, 3)], SITE, rotation_deg=rotation)
    # within 0.01 degrees (2 cm in 100 m): the local projection's error, not the rotation's
    assert _bearing(plan.lat[0], plan.lon[0], plan.lat[1], plan.lon[1]) == \
        pytest.approx(rotation % 360, abs=1e-2)            # +y
    assert _bearing(plan.lat[1], plan.lon[1], plan.lat[2], plan.lon[2]) == \
        pytest.approx((rotation + 90) % 360, abs=1e-2)     # +x
    assert _metres(plan.lat[0], plan.lon[0], plan.lat[1], plan.lon[1]) == \
        pytest.approx(100.0, rel=1e-3)
    # the origin stays where it is and the grid turns about it
    lon, lat = grid_outline(SITE, rotation_deg=rotation)
    assert (lat[0], lon[0]) == pytest.approx((59.94, 10.72))
    doc = plan_qgc(plan, SITE, rotation_deg=rotation)
    fence = doc["geoFence"]["polygons"][0]["polygon"]
    assert all(_inside(a, o, fence) for a, o in zip(plan.lat, plan.lon))


def test_projection_round_trip_with_a_rotation():
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0, 1000, 50), rng.uniform(0, 1000, 50)
    for rotation in (0.0, 12.5, 90.0, 271.0):
        lon, lat = local_to_lonlat(x, y, SITE.site, rotation_deg=rotation)
        bx, by = lonlat_to_local(lat, lon, SITE.site, rotation_deg=rotation)
        np.testing.assert_allclose(bx, x, atol=1e-6)
        np.testing.assert_allclose(by, y, atol=1e-6)
    # rotating by 360 changes nothing; no rotation is x east, y north
    a = local_to_lonlat(x, y, SITE.site, rotation_deg=360.0)
    b = local_to_lonlat(x, y, SITE.site)
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_the_kml_has_the_path_the_grid_and_a_placemark_per_waypoint():
    plan = flight_plan(PATH, SITE, rotation_deg=20.0)
    root = ET.fromstring(plan_kml(plan, SITE, rotation_deg=20.0, name="test"))
    assert root.tag == f"{KML}kml"
    doc = root.find(f"{KML}Document")
    assert doc.find(f"{KML}name").text == "test"
    lines = doc.findall(f"{KML}Placemark/{KML}LineString")
    assert len(lines) == 2                          # the path and the grid's outline
    path = [tuple(map(float, c.split(","))) for c in
            lines[0].find(f"{KML}coordinates").text.split()]
    assert len(path) == len(plan)
    np.testing.assert_allclose([p[0] for p in path], plan.lon, atol=1e-7)   # lon, lat, alt
    np.testing.assert_allclose([p[1] for p in path], plan.lat, atol=1e-7)
    assert lines[0].find(f"{KML}altitudeMode").text == "relativeToGround"
    outline = lines[1].find(f"{KML}coordinates").text.split()
    assert len(outline) == 5 and outline[0] == outline[-1]
    marks = doc.findall(f"{KML}Folder/{KML}Placemark")
    assert [m.find(f"{KML}name").text for m in marks] == [str(w) for w in range(len(plan))]
    for w, m in enumerate(marks):
        data = {d.get("name"): d.find(f"{KML}value").text
                for d in m.findall(f"{KML}ExtendedData/{KML}Data")}
        assert float(data["hover_s"]) == plan.hover_s[w]
        assert int(data["observations"]) == plan.observations[w]
        assert f"hover {plan.hover_s[w]:.0f} s" in m.find(f"{KML}description").text
        lon, lat, alt = map(float, m.find(f"{KML}Point/{KML}coordinates").text.split(","))
        assert (lon, lat, alt) == pytest.approx((plan.lon[w], plan.lat[w], plan.z_m[w]),
                                                abs=1e-7)


def test_a_one_waypoint_plan_still_has_a_path():
    plan = flight_plan([(4, 4), (4, 4)], SITE)
    root = ET.fromstring(plan_kml(plan, SITE))
    coords = root.find(f".//{KML}Placemark/{KML}LineString/{KML}coordinates").text.split()
    assert len(coords) == 2 and coords[0] == coords[1]
    check_qgc_plan(plan_qgc(plan, SITE))


def test_missions_need_longitude_and_latitude():
    plan = flight_plan(PATH, PAPER)                 # no site origin
    for export in (plan_qgc, plan_kml):
        with pytest.raises(ValueError, match="no lon/lat"):
            export(plan, PAPER)


def test_missions_refuse_a_scenario_that_is_not_the_plans():
    # another site origin had drawn the geofence 111 km from every waypoint (a degree of
    # latitude), another grid the outline elsewhere, in a file that looked valid
    here = dataclasses.replace(PAPER, site=Site(origin_lat_deg=59.94, origin_lon_deg=10.72))
    north = dataclasses.replace(here, site=Site(origin_lat_deg=60.94, origin_lon_deg=10.72))
    coarse = dataclasses.replace(here, grid=dataclasses.replace(here.grid, cell_size_m=200.0))
    plan = flight_plan(PATH, here)
    for export in (plan_qgc, plan_kml):
        export(plan, here)
        with pytest.raises(ValueError, match=r"made for another site; give the scenario"):
            export(plan, north)
        with pytest.raises(ValueError, match=r"10 x 10 grid of 200 m cells: the plan was made "
                                             "for another grid"):
            export(plan, coarse)
    # across the 180th meridian the longitudes wrap: the plan's own site is still its own
    east = dataclasses.replace(PAPER, site=Site(origin_lat_deg=45.0, origin_lon_deg=179.9995))
    assert plan_qgc(flight_plan([(0, 9), (9, 9)], east), east)["mission"]["items"]


# -- the command line ------------------------------------------------------------------------

def test_plan_qgc_and_kml_from_the_command_line(tmp_path):
    out = tmp_path / "mission.plan"
    code, text, err = _run(["plan", "grid", "--start", "upwind", "--format", "qgc", "--origin",
                            "59.94,10.72", "--rotation-deg", "30", "--out", out])
    assert code == 0, err
    assert "wind from 320 degrees (grid frame) is a wind from 350 degrees true" in text
    doc = json.loads(out.read_text())
    check_qgc_plan(doc)
    assert sum(i["command"] == 16 for i in doc["mission"]["items"]) >= 10
    code, text, err = _run(["plan", "grid", "--start", "upwind", "--format", "kml", "--origin",
                            "59.94,10.72", "--rotation-deg", "30"])
    assert code == 0, err
    assert "350 degrees true" in err                # stdout holds only the KML
    root = ET.fromstring(text)
    first = root.find(f".//{KML}Folder/{KML}Placemark/{KML}Point/{KML}coordinates").text
    first_qgc = next(i for i in doc["mission"]["items"] if i["command"] == 16)["params"]
    lon, lat, _ = map(float, first.split(","))
    assert (lat, lon) == pytest.approx((first_qgc[4], first_qgc[5]), abs=1e-7)
    # the CSV of the same plan has the same positions
    code, text, err = _run(["plan", "grid", "--start", "upwind", "--origin", "59.94,10.72",
                            "--rotation-deg", "30"])
    row = text.splitlines()[1].split(",")
    assert (float(row[6]), float(row[7])) == pytest.approx((lon, lat), abs=1e-7)
    # a scenario whose wind direction is a range of directions turns it as a whole
    code, text, err = _run(["plan", "grid", "--start", "upwind", "--scenario", "survey",
                            "--origin", "59.94,10.72", "--rotation-deg", "-10"])
    assert code == 0, err
    assert "wind from d degrees in the grid frame (uniform [280.0, 360.0]) is a wind from " \
        "d - 10 degrees true" in err
    # a southern, western origin after a space (argparse took "-33.45,-70.66" for an option)
    spaced = _run(["plan", "grid", "--start", "upwind", "--origin", "-33.45,-70.66"])
    assert spaced[0] == 0, spaced[2]
    assert spaced[1] == _run(["plan", "grid", "--start", "upwind", "--origin=-33.45,-70.66"])[1]
    assert float(spaced[1].splitlines()[1].split(",")[7]) == pytest.approx(-33.45, abs=0.01)
    assert _run(["plan", "grid", "--start", "upwind", "--orig", "-33.45,-70.66"])[1] == spaced[1]
    # a start cell with a minus is refused for being off the grid, not as a missing argument
    for cmd in (["plan", "grid"], ["policy", "grid"], ["evaluate", "grid", "--flights", "2"]):
        code, _, err = _run([*cmd, "--start", "-1,2"])
        assert code == 2 and "inside the grid: 0 <= X < 10" in err, err


def test_a_grid_past_the_pole_is_refused_before_any_file(tmp_path):
    # a 20 km grid from 89.9 N put waypoints at latitude 90.07 into the plan and the mission
    scen = tmp_path / "pole.toml"
    scen.write_text("[grid]\ncell_size_m = 2000\n")
    for fmt in ("csv", "qgc"):
        out = tmp_path / f"pole.{fmt}"
        code, _, err = _run(["plan", "grid", "--start", "upwind", "--scenario", scen,
                             "--origin", "89.9,10", "--format", fmt, "--out", out])
        assert code == 2 and not out.exists(), err
        assert "past the pole" in err and "Traceback" not in err
    # the South Pole's side is said with its sign (it had read "latitude 90.2610")
    code, _, err = _run(["plan", "grid", "--start", "upwind", "--scenario", scen,
                         "--origin", "-89.9,10", "--rotation-deg", "180"])
    assert code == 2 and "reaches latitude -90." in err, err


def test_a_qgc_plan_across_the_antimeridian_has_no_fence_and_says_so(tmp_path):
    # PX4's point-in-polygon test in plain longitude read the outline across 180 degrees as
    # the rest of the world: 0 of 16 waypoints inside, and the mission refused
    out = tmp_path / "fiji.plan"
    code, _, err = _run(["plan", "grid", "--start", "0,0", "--origin", "-16.5,179.995",
                         "--out", out])
    assert code == 0, err
    doc = json.loads(out.read_text())
    assert doc["geoFence"]["polygons"] == []
    assert "crosses the 180th meridian: the plan has no geofence" in err
    lons = [i["params"][5] for i in doc["mission"]["items"] if i["command"] == 16]
    assert min(lons) < -179.99 and max(lons) > 179.99       # the waypoints are on both sides
    # a grid beside the meridian keeps its fence, and no word is said
    code, _, err = _run(["plan", "grid", "--start", "0,0", "--origin", "-16.5,179.9",
                         "--out", tmp_path / "near.plan"])
    assert code == 0 and "180th" not in err
    assert len(json.loads((tmp_path / "near.plan").read_text())["geoFence"]["polygons"]) == 1


def test_a_qgc_plan_at_zero_metres_is_refused_before_any_file(tmp_path):
    # PX4 rejects a take-off that is not above home ("Takeoff altitude below home altitude!")
    scen = tmp_path / "z0.toml"
    scen.write_text("[grid]\naltitude_m = 0.0\n")
    out = tmp_path / "z0.plan"
    code, _, err = _run(["plan", "grid", "--start", "0,0", "--scenario", scen,
                         "--origin", "59.94,10.72", "--out", out])
    assert code == 2 and not out.exists(), err
    assert "grid.altitude_m" in err and "PX4 rejects a take-off at 0 m" in err
    assert len(err.strip().splitlines()) == 1
    # the formats with no take-off still write a ground-level plan
    code, _, err = _run(["plan", "grid", "--start", "0,0", "--scenario", scen,
                         "--origin", "59.94,10.72", "--out", tmp_path / "z0.kml"])
    assert code == 0, err


@pytest.mark.parametrize("fmt", ["qgc", "kml", "geojson"])
def test_plan_formats_that_need_lonlat_refuse_without_an_origin(tmp_path, fmt):
    code, out, err = _run(["plan", "grid", "--start", "upwind", "--format", fmt,
                           "--out", tmp_path / "x"])
    assert code == 2 and out == "" and not (tmp_path / "x").exists()
    assert f"--format {fmt} needs longitude and latitude" in err and "--origin LAT,LON" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("extra, fragment", [
    (["--origin", "59.94"], "expected LAT,LON in degrees"),
    (["--origin", "59.94,200"], "expected a longitude from -180 to 180 degrees"),
    (["--rotation-deg", "400"], "expected degrees from -360 to 360"),
    (["--home-amsl-m", "inf"], "expected metres above sea level"),
    (["--format", "kmz"], "invalid choice: 'kmz'"),
])
def test_bad_plan_flags_exit_2(extra, fragment):
    code, out, err = _run(["plan", "grid", "--start", "upwind", "--format", "qgc", "--origin",
                           "59.94,10.72", *extra])
    assert code == 2 and out == "" and fragment in err


@pytest.mark.parametrize("fmt", ["csv", "kml", "geojson"])
def test_the_home_altitude_of_a_plan_without_a_home_is_refused(fmt):
    # it had been taken and the plan written byte for byte as without it
    code, out, err = _run(["plan", "grid", "--start", "upwind", "--format", fmt, "--origin",
                           "59.94,10.72", "--home-amsl-m", "300"])
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert f"--home-amsl-m sets a QGroundControl plan's home altitude; a {fmt} plan" in err


def test_plan_never_overwrites_a_mission_without_force(tmp_path):
    out = tmp_path / "m.plan"
    argv = ["plan", "grid", "--start", "upwind", "--format", "qgc", "--origin", "59.94,10.72",
            "--out", out]
    assert _run(argv)[0] == 0
    code, _, err = _run(argv)
    assert code == 2 and "--force" in err
    assert _run([*argv, "--force"])[0] == 0


def test_plan_json_says_the_grid_is_turned_and_missions_are_not_read_back(tmp_path,
                                                                        monkeypatch):
    # --json had returned before the note: the world's wind read as a true bearing
    out = tmp_path / "m.plan"
    code, text, err = _run(["plan", "grid", "--start", "upwind", "--format", "qgc", "--origin",
                            "59.94,10.72", "--rotation-deg", "30", "--out", out, "--json"])
    assert code == 0, err
    assert json.loads(text)["rotation_deg"] == 30.0
    assert "is a wind from 350 degrees true" in err
    kml = tmp_path / "m.kml"
    assert _run(["plan", "grid", "--start", "upwind", "--origin", "59.94,10.72", "--out",
                 kml])[0] == 0
    # the QGroundControl mission had been called "not a flight plan GeoJSON", and the KML
    # read as a list of cells
    for mission, what in ((out, "QGroundControl mission"), (kml, "XML")):
        code, _, err = _run(["policy", f"path:{mission}", "--start", "upwind"])
        assert code == 2 and what in err and "not read back" in err, err
    monkeypatch.chdir(tmp_path)           # a bare name: it had been read as cells
    code, _, err = _run(["policy", "path:gone.kml", "--start", "upwind"])
    assert code == 2 and "path file not found" in err, err


@pytest.mark.parametrize("lat0, rotation, size", [(60.0, 0.0, 50_000.0), (60.0, 45.0, 10_000.0),
                                                (-45.0, 30.0, 20_000.0), (70.0, 90.0, 5_000.0)])
def test_the_planes_error_estimate_against_geodesics(lat0, rotation, size):
    # where distance and bearing from the origin along WGS84 put the grid's points, against
    # the plane's: the worst is what plane_error_m says (it had left out the parallels'
    # bend, and a grid turned 45 degrees had half its error)
    from fluxpilot.survey.geo import local_to_lonlat, plane_error_m

    site = Site(origin_lat_deg=lat0, origin_lon_deg=10.0)
    t = np.linspace(0.0, size, 21)
    x, y = (v.ravel() for v in np.meshgrid(t, t))
    lon, lat = local_to_lonlat(x, y, site, rotation_deg=rotation)
    c, s = np.cos(np.radians(rotation)), np.sin(np.radians(rotation))
    worst = 0.0
    for xi, yi, lo, la in zip(x, y, lon, lat):
        g = Geodesic.WGS84.Inverse(lat0, 10.0, la, lo)
        e, n = g["s12"] * np.sin(np.radians(g["azi1"])), g["s12"] * np.cos(np.radians(g["azi1"]))
        worst = max(worst, float(np.hypot(e * c - n * s - xi, e * s + n * c - yi)))
    assert plane_error_m(site, (size, size), rotation_deg=rotation) == pytest.approx(worst,
                                                                                     rel=0.02)


def test_grids_too_large_for_the_local_plane_are_warned_of(tmp_path):
    # a 50 km grid of 1 km cells at 60 degrees: waypoints 759 m off with no word
    big = tmp_path / "big.toml"
    big.write_text('name = "big"\n[grid]\nnx = 50\nny = 50\ncell_size_m = 1000.0\n'
                   "[source]\nx_m = 1500.0\ny_m = 48500.0\n[flight]\nobservations = 2\n")
    code, _, err = _run(["plan", "path:0,49;49,49", "--scenario", big, "--start", "0,49",
                         "--origin", "60,10", "--out", tmp_path / "big.csv"])
    assert code == 0 and "the grid spans 50 x 50 km" in err and "759 m (0.76 cells)" in err, err
    # the paper's 1 km grid, even at 78 degrees: 0.78 m, under a tenth of its 100 m cells
    code, _, err = _run(["plan", "grid", "--start", "upwind", "--origin", "78,10",
                         "--rotation-deg", "30", "--out", tmp_path / "paper.csv"])
    assert code == 0 and "grid spans" not in err, err
    # one cell is "1 cell", not "1 cells"
    code, _, err = _run(["plan", "grid", "--start", "upwind", "--origin", "89.9,10",
                         "--out", tmp_path / "pole.csv"])
    assert code == 0 and "(1 cell) from their WGS84 positions" in err, err


def test_a_geojson_plan_names_its_start_as_the_other_outputs_do(tmp_path):
    # "start" had been the command line's text (" 0, 9" or "upwind"); elsewhere it is a cell
    for start, name in (("upwind", "upwind"), (" 0, 9", None)):
        out = tmp_path / f"p{name}.geojson"
        code, _, err = _run(["plan", "grid", "--start", start, "--format", "geojson",
                             "--origin", "59.94,10.72", "--out", out])
        assert code == 0, err
        props = json.loads(out.read_text())["features"][0]["properties"]
        assert props["start"] == [0, 9] and props["start_name"] == name
        assert props["start_cell"] == [1, 1]       # the grid path's own first cell


def test_a_mission_draws_its_fence_with_its_plans_own_rotation():
    # plan_qgc's rotation_deg defaulted to 0 whatever the plan was turned by: a plan turned
    # 90 degrees had none of its waypoints inside its geofence; a NaN home altitude wrote NaN
    from dataclasses import replace

    from matplotlib.path import Path as Polygon

    s = replace(PAPER, site=Site(origin_lat_deg=60.0, origin_lon_deg=10.0))
    plan = flight_plan([(0, 9), (1, 9), (2, 8), (2, 7)], s, rotation_deg=90.0)
    assert plan.rotation_deg == 90.0
    fence = plan_qgc(plan, s)["geoFence"]["polygons"][0]["polygon"]
    assert all(Polygon(fence).contains_point((la, lo)) for la, lo in zip(plan.lat, plan.lon))
    assert plan_qgc(plan, s, rotation_deg=90.0) == plan_qgc(plan, s)
    for write in (plan_qgc, plan_kml):
        with pytest.raises(ValueError, match=r"`rotation_deg` = 0 is not the plan's own 90"):
            write(plan, s, rotation_deg=0.0)
    with pytest.raises(ValueError, match="`home_amsl_m` must be a finite altitude"):
        plan_qgc(plan, s, home_amsl_m=float("nan"))


def test_plan_json_says_the_origin_and_the_home_altitude_the_mission_holds(tmp_path):
    # --json had left out the origin, and said null for the home altitude 0 the file holds
    out = tmp_path / "p.plan"
    code, text, err = _run(["plan", "grid", "--start", "upwind", "--out", out,
                            "--origin", "59.94,10.72", "--json"])
    said = json.loads(text)
    assert code == 0 and said["home_amsl_m"] == 0.0, err
    assert said["origin"] == {"lat_deg": 59.94, "lon_deg": 10.72}
    assert json.loads(out.read_text())["mission"]["plannedHomePosition"][2] == 0.0
    code, text, _ = _run(["plan", "grid", "--start", "upwind", "--out", tmp_path / "p.kml",
                          "--origin", "59.94,10.72", "--json"])
    assert code == 0 and json.loads(text)["home_amsl_m"] is None       # a KML has none


@pytest.mark.parametrize("per, interval, hold", [(5, 0.05, 0.25), (1, 0.04, 0.04),
                                                 (12, 10.0, 120.0)])
def test_a_missions_hold_is_never_shorter_than_its_observations(tmp_path, per, interval, hold):
    # rounded to 0.1 s, a 0.25 s hover had been 0.2 s (the drone left before its last
    # reading) and 0.04 s none at all
    s = SITE.replace(sensor=dataclasses.replace(SITE.sensor, samples_per_observation=per,
                                                sample_interval_s=interval))
    plan = flight_plan([(0, 9), (1, 9)], s)
    doc = plan_qgc(plan, s)
    holds = [i["params"][0] for i in doc["mission"]["items"]
             if i["command"] == MAV_CMD["NAV_WAYPOINT"]]
    assert holds == [hold, hold]
    from fluxpilot.survey.plans import format_plan_csv, plan_geojson
    text = f"{hold:.1f}" if hold == 120.0 else f"{hold:.3f}"
    assert [r.split(",")[-2] for r in format_plan_csv(plan).splitlines()[1:]] == [text, text]
    assert [f["properties"]["hover_s"] for f in plan_geojson(plan)["features"][1:]] == [hold] * 2
    root = ET.fromstring(plan_kml(plan, s))
    marks = root.findall(f".//{KML}Folder/{KML}Placemark")
    assert f"hover {hold:g} s" in marks[0].find(f"{KML}description").text
    assert [d.text for d in root.iter(f"{KML}value")][2] == text


def test_a_plans_totals_count_the_way_back_to_the_first_waypoint(tmp_path):
    # the summary, the KML and --json gave the survey's time alone: a battery sized on it
    # came up short by the return to launch the .plan flies
    out = tmp_path / "g.kml"
    code, text, err = _run(["plan", "grid", "--start", "upwind", "--origin", "59.94,10.72",
                            "--out", out])
    assert code == 0, err
    words = ("16 waypoints, 16 observations, 43.7 min at 5 m/s; 700 m back to the first "
             "waypoint (2.3 min more)")
    assert f": {words} -> {out}" in text
    assert root_description(out) == words
    code, text, _ = _run(["plan", "grid", "--start", "upwind", "--origin", "59.94,10.72",
                          "--out", tmp_path / "g.geojson", "--json"])
    assert json.loads(text)["return_m"] == pytest.approx(700.0)
    line = json.loads((tmp_path / "g.geojson").read_text())["features"][0]["properties"]
    assert line["return_m"] == 700.0 and line["duration_s"] == pytest.approx(43.7 * 60, abs=3)
    from fluxpilot.survey.missions import plan_words
    assert plan_words(flight_plan([(2, 7)], SITE), SITE) == (
        "1 waypoint, 1 observation, 2.0 min at 5 m/s")


def root_description(kml_path) -> str:
    root = ET.fromstring(kml_path.read_text())
    return root.find(f".//{KML}Document/{KML}Placemark/{KML}description").text


def test_a_geojson_path_across_the_antimeridian_is_cut_there(tmp_path):
    # RFC 7946 3.1.9: a line across 180 degrees is drawn the long way round the globe
    out = tmp_path / "fiji.geojson"
    code, _, err = _run(["plan", "grid", "--start", "0,0", "--origin", "-16.5,179.995",
                         "--out", out])
    assert code == 0, err
    doc = json.loads(out.read_text())
    geometry = doc["features"][0]["geometry"]
    assert geometry["type"] == "MultiLineString" and len(geometry["coordinates"]) > 2
    for part in geometry["coordinates"]:
        lons = [p[0] for p in part]
        assert max(abs(b - a) for a, b in zip(lons[:-1], lons[1:])) < 1.0
    for a, b in zip(geometry["coordinates"][:-1], geometry["coordinates"][1:]):
        assert abs(a[-1][0]) == 180.0 and b[0][0] == -a[-1][0] and a[-1][1] == b[0][1]
    # the waypoints, read back by their cells, are the plan's still
    points = [f["geometry"]["coordinates"] for f in doc["features"][1:]]
    assert [p for part in geometry["coordinates"] for p in part
            if abs(p[0]) != 180.0] == points
    code, _, err = _run(["plan", "grid", "--start", "0,0", "--origin", "-16.5,179.9",
                         "--out", tmp_path / "near.geojson"])
    near = json.loads((tmp_path / "near.geojson").read_text())["features"][0]["geometry"]
    assert code == 0 and near["type"] == "LineString"
    # a waypoint on the meridian itself (rounded to 180) cuts no part of one point repeated
    from fluxpilot.survey.plans import antimeridian_parts
    parts = antimeridian_parts([[-179.5, 0.0], [180.0, 1.0], [-179.5, 2.0]])
    assert parts == [[[-179.5, 0.0], [-180.0, 1.0]], [[-180.0, 1.0], [-179.5, 2.0]]]
    assert antimeridian_parts([[180.0, 0.0], [-180.0, 0.001]]) == [[[-180.0, 0.0],
                                                                    [-180.0, 0.001]]]
