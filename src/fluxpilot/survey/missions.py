"""Missions: a flight plan as a QGroundControl ``.plan`` or as a KML for Google Earth.

Both need longitude and latitude, so the plan must come from a scenario with a site origin
(``[site]`` or ``plan --origin``), and both place the grid the way the plan did, turned by
``rotation_deg`` (:mod:`fluxpilot.survey.geo`).

QGroundControl plan
-------------------
The JSON of QGroundControl's Plan file format (docs.qgroundcontrol.com, "Plan File Format";
checked against the plans in QGroundControl's own test folder): ``fileType`` "Plan",
``version`` 1, ``groundStation``, a ``mission`` (version 2) with ``firmwareType`` 12 (PX4),
``vehicleType`` 2 (quadrotor), ``cruiseSpeed`` and ``hoverSpeed`` (the scenario's
``flight.speed_m_s``), ``globalPlanAltitudeMode`` 1 (relative to home),
``plannedHomePosition`` ``[lat, lon, AMSL m]`` at the first waypoint, and ``items``, each a
``SimpleItem`` MAVLink mission item:

======== ======================== =====================================================
command  MAV_CMD                  params (param1..4, lat, lon, alt)
======== ======================== =====================================================
22       NAV_TAKEOFF              0, 0, 0, yaw none; the first waypoint; flight altitude
178      DO_CHANGE_SPEED          1 (ground speed), speed m/s, -1 (throttle as is), 0...
16       NAV_WAYPOINT (one each)  hold time s (the waypoint's hover), 0 (acceptance
                                  radius: the autopilot's), 0, yaw none; lat, lon, alt
20       NAV_RETURN_TO_LAUNCH     all 0
======== ======================== =====================================================

Positions are in ``frame`` 3 (MAV_FRAME_GLOBAL_RELATIVE_ALT, ``AltitudeMode`` 1): the
altitude is the plan's height above ground, flown as height above the take-off point, which
assumes a flat site and a take-off from the ground. The ``geoFence`` holds one inclusion
polygon, the grid's outline (none for a grid across the 180th meridian, which PX4's fence
test cannot take), and ``rallyPoints`` none.

KML
---
KML 2.2 (OGC 07-147r2) for Google Earth: a ``LineString`` of the path, a closed
``LineString`` of the grid's outline, and one ``Placemark`` per waypoint named by its
number, with its cell, arrival and hover times in the description and as ``ExtendedData``.
Altitudes are ``relativeToGround``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

from fluxpilot.config.scenario import Scenario
from fluxpilot.errors import ScenarioError
from fluxpilot.model.grid import centre_of, off_grid
from fluxpilot.survey.geo import local_to_lonlat
from fluxpilot.survey.plans import FlightPlan, hold_s, seconds_text

__all__ = ["KML_NAMESPACE", "MAV_CMD", "crosses_antimeridian", "grid_outline", "plan_kml",
           "plan_qgc", "plan_words"]

KML_NAMESPACE = "http://www.opengis.net/kml/2.2"
"""The KML 2.2 namespace."""

MAV_CMD = {"NAV_WAYPOINT": 16, "NAV_RETURN_TO_LAUNCH": 20, "NAV_TAKEOFF": 22,
           "DO_CHANGE_SPEED": 178}
"""The MAVLink commands a mission uses, by name."""
_FRAME_MISSION = 2             # MAV_FRAME_MISSION: a command without a position
_FRAME_RELATIVE = 3            # MAV_FRAME_GLOBAL_RELATIVE_ALT: altitude above home
_ALTITUDE_RELATIVE = 1         # QGroundControl's AltitudeModeRelative
_MAV_AUTOPILOT_PX4 = 12
_MAV_TYPE_QUADROTOR = 2


def _need_lonlat(plan: FlightPlan) -> None:
    if plan.lon is None or plan.lat is None:
        raise ValueError("the plan has no lon/lat: its scenario has no site origin")


def grid_outline(scenario: Scenario, *, rotation_deg: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 ``(lon, lat)`` of the grid's corners, shape (5,) each, closed (first = last).

    Corners ``(0, 0), (nx, 0), (nx, ny), (0, ny)`` cells, counter-clockwise seen from above
    in the grid frame.

    Examples
    --------
    >>> from dataclasses import replace
    >>> from fluxpilot.config.scenario import PAPER, Site
    >>> s = replace(PAPER, site=Site(origin_lat_deg=60.0, origin_lon_deg=10.0))
    >>> lon, lat = grid_outline(s)
    >>> [round(float(v), 5) for v in lat]      # 1 km north is 0.00898 degrees
    [60.0, 60.0, 60.00898, 60.00898, 60.0]
    """
    g = scenario.grid
    w, h = g.nx * g.cell_size_m, g.ny * g.cell_size_m
    x = np.array([0.0, w, w, 0.0, 0.0])
    y = np.array([0.0, 0.0, h, h, 0.0])
    return local_to_lonlat(x, y, scenario.site, rotation_deg=rotation_deg)


def crosses_antimeridian(lon_deg) -> bool:
    """Whether a small shape's longitudes (degrees in [-180, 180)) straddle the 180th
    meridian: they then span more than half the circle.

    Examples
    --------
    >>> crosses_antimeridian([179.995, -179.9956]), crosses_antimeridian([10.0, 10.01])
    (True, False)
    """
    lon = np.asarray(lon_deg, dtype=float)
    return bool(lon.max() - lon.min() > 180.0)


def _item(jump_id: int, command: int, frame: int, params: list, altitude: float | None = None
          ) -> dict:
    item = {"autoContinue": True, "command": command, "doJumpId": jump_id, "frame": frame,
            "params": params, "type": "SimpleItem"}
    if altitude is not None:
        item.update(AMSLAltAboveTerrain=None, Altitude=altitude, AltitudeMode=_ALTITUDE_RELATIVE)
    return item


def _plan_frame(plan: FlightPlan, scenario: Scenario, rotation_deg: float | None) -> float:
    """The plan's rotation (degrees); a ValueError where ``rotation_deg`` is given and
    another (the outline would be turned away from the waypoints), or where ``scenario`` is
    not the plan's: another grid or site origin had drawn the geofence elsewhere, 111 km
    from every waypoint for a degree of latitude, in a file that looked valid."""
    own = float(getattr(plan, "rotation_deg", 0.0))
    if rotation_deg is not None and float(rotation_deg) != own:
        raise ValueError(f"`rotation_deg` = {rotation_deg:g} is not the plan's own "
                         f"{own:g} degrees (flight_plan's rotation_deg): its waypoints' lon/lat "
                         "were turned by that; leave rotation_deg out")
    g, site = scenario.grid, scenario.site
    c = np.asarray(plan.cell, dtype=np.int64).reshape(-1, 2)
    x, y = centre_of(c[:, 0], c[:, 1], cell_size_m=g.cell_size_m)
    if (off_grid(c, g.nx, g.ny).any() or not np.allclose(x, plan.x_m, rtol=0, atol=1e-6)
            or not np.allclose(y, plan.y_m, rtol=0, atol=1e-6)):
        raise ValueError(f"the plan's waypoints are not its cells' centres on the scenario's "
                         f"{g.nx} x {g.ny} grid of {g.cell_size_m:g} m cells: the plan was made "
                         "for another grid; give the scenario it was made for")
    lon, lat = local_to_lonlat(plan.x_m, plan.y_m, site, rotation_deg=own)
    if (not np.allclose(lat, plan.lat, rtol=0, atol=1e-9)
            or not np.allclose((np.asarray(lon) - plan.lon + 180.0) % 360.0 - 180.0, 0.0,
                               rtol=0, atol=1e-9)):
        raise ValueError(f"the plan's lon/lat are not its waypoints' about the scenario's site "
                         f"origin (lat {site.origin_lat_deg:g}, lon {site.origin_lon_deg:g}): "
                         "the plan was made for another site; give the scenario it was made "
                         "for")
    return own


def plan_qgc(plan: FlightPlan, scenario: Scenario, *, rotation_deg: float | None = None,
             home_amsl_m: float = 0.0, ground_station: str = "fluxpilot") -> dict:
    """A flight plan as a QGroundControl Plan file (JSON object; see the module notes).

    Take off at the first waypoint, set the ground speed to ``flight.speed_m_s`` (the speed
    the plan's arrival times assume), fly the waypoints holding ``hover_s`` at each, return
    to launch.

    Parameters
    ----------
    plan : FlightPlan
        With lon/lat (:func:`~fluxpilot.survey.plans.flight_plan` on a scenario with a site
        origin, turned by ``rotation_deg``).
    scenario : Scenario
        Gives the speed and the grid for the geofence.
    rotation_deg : float, optional
        Bearing of the grid's +y axis (degrees clockwise from north): the plan's own
        (:attr:`FlightPlan.rotation_deg`), which another is refused for (the geofence drawn
        turned otherwise had held none of the waypoints).
    home_amsl_m : float
        Altitude of the take-off point above mean sea level (m), for the planned home
        position shown by QGroundControl; the mission's altitudes are relative to home.
    ground_station : str
        The ``groundStation`` written.

    Raises
    ------
    ValueError
        The plan has no lon/lat, ``rotation_deg`` is not the plan's, or ``home_amsl_m`` is
        not finite.
    ScenarioError
        The plan flies at 0 m: PX4 rejects a mission whose take-off is not above home.

    Examples
    --------
    >>> from dataclasses import replace
    >>> from fluxpilot.config.scenario import PAPER, Site
    >>> from fluxpilot.survey.plans import flight_plan
    >>> s = replace(PAPER, site=Site(origin_lat_deg=60.0, origin_lon_deg=10.0))
    >>> doc = plan_qgc(flight_plan([(0, 9), (1, 9), (1, 9)], s), s)
    >>> [(i["command"], i["params"][0]) for i in doc["mission"]["items"]]
    [(22, 0), (178, 1), (16, 120.0), (16, 240.0), (20, 0)]
    """
    _need_lonlat(plan)
    rotation_deg = _plan_frame(plan, scenario, rotation_deg)
    if not math.isfinite(float(home_amsl_m)):        # strict JSON has no NaN
        raise ValueError(f"`home_amsl_m` must be a finite altitude (m), got {home_amsl_m!r}")
    lat = [round(float(v), 7) for v in plan.lat]
    lon = [round(float(v), 7) for v in plan.lon]
    z = [round(float(v), 3) for v in plan.z_m]
    if z[0] <= 0.0:
        # PX4's feasibility check ("Takeoff altitude below home altitude!") refuses the
        # upload: a file that no autopilot takes is refused here instead
        raise ScenarioError("grid.altitude_m", scenario.grid.altitude_m,
                            "a height above 0 m for a QGroundControl plan: its take-off "
                            "climbs to the flight height above home, and PX4 rejects a "
                            "take-off at 0 m")
    speed = float(scenario.flight.speed_m_s)
    items = [_item(1, MAV_CMD["NAV_TAKEOFF"], _FRAME_RELATIVE,
                   [0, 0, 0, None, lat[0], lon[0], z[0]], z[0]),
             _item(2, MAV_CMD["DO_CHANGE_SPEED"], _FRAME_MISSION, [1, speed, -1, 0, 0, 0, 0])]
    for w in range(len(plan)):
        items.append(_item(len(items) + 1, MAV_CMD["NAV_WAYPOINT"], _FRAME_RELATIVE,
                           [hold_s(plan.hover_s[w]), 0, 0, None, lat[w], lon[w], z[w]],
                           z[w]))
    items.append(_item(len(items) + 1, MAV_CMD["NAV_RETURN_TO_LAUNCH"], _FRAME_MISSION,
                       [0, 0, 0, 0, 0, 0, 0]))
    fence_lon, fence_lat = grid_outline(scenario, rotation_deg=rotation_deg)
    fence = [[round(float(a), 7), round(float(o), 7)]
             for a, o in zip(fence_lat[:-1], fence_lon[:-1])]
    # PX4 tests a fence polygon in plain longitude: an outline across the 180th meridian
    # would read as the rest of the world, and every waypoint as outside it
    polygons = ([] if crosses_antimeridian(fence_lon) else
                [{"inclusion": True, "polygon": fence, "version": 1}])
    return {
        "fileType": "Plan",
        "geoFence": {"circles": [],
                     "polygons": polygons,
                     "version": 2},
        "groundStation": ground_station,
        "mission": {"cruiseSpeed": speed, "firmwareType": _MAV_AUTOPILOT_PX4,
                    "globalPlanAltitudeMode": _ALTITUDE_RELATIVE, "hoverSpeed": speed,
                    "items": items,
                    "plannedHomePosition": [lat[0], lon[0], round(float(home_amsl_m), 3)],
                    "vehicleType": _MAV_TYPE_QUADROTOR, "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


def plan_words(plan: FlightPlan, scenario: Scenario) -> str:
    """A plan's totals in words: ``16 waypoints, 16 observations, 43.7 min at 5 m/s; 700 m
    back to the first waypoint (2.3 min more)`` (the way back left out where it is none)."""
    v = scenario.flight.speed_m_s
    n, k = len(plan), int(plan.observations.sum())
    words = (f"{n} waypoint{'' if n == 1 else 's'}, {k} observation{'' if k == 1 else 's'}, "
             f"{plan.duration_s / 60:.1f} min at {v:g} m/s")
    if plan.return_m >= 0.05:
        # a battery sized on the survey alone had come up short by the return to launch
        words += (f"; {plan.return_m:.0f} m back to the first waypoint "
                  f"({plan.return_m / v / 60:.1f} min more)")
    return words


def _kml(parent: ET.Element, tag: str, text: str | None = None, **attrib) -> ET.Element:
    el = ET.SubElement(parent, f"{{{KML_NAMESPACE}}}{tag}", attrib)
    if text is not None:
        el.text = text
    return el


def _coords(lon, lat, alt) -> str:
    return " ".join(f"{float(o):.7f},{float(a):.7f},{float(z):.3f}"
                    for o, a, z in zip(lon, lat, alt))


def plan_kml(plan: FlightPlan, scenario: Scenario, *, rotation_deg: float | None = None,
             name: str = "fluxpilot flight plan", description: str = "") -> str:
    """A flight plan as KML 2.2 text for Google Earth (see the module notes).

    Parameters
    ----------
    plan : FlightPlan
        With lon/lat.
    scenario : Scenario
        Gives the grid's outline.
    rotation_deg : float, optional
        Bearing of the grid's +y axis (degrees clockwise from north): the plan's own, which
        another is refused for (as :func:`plan_qgc`).
    name, description : str
        Of the KML document.

    Raises
    ------
    ValueError
        The plan has no lon/lat, or ``rotation_deg`` is not the plan's.

    Examples
    --------
    >>> from dataclasses import replace
    >>> from fluxpilot.config.scenario import PAPER, Site
    >>> from fluxpilot.survey.plans import flight_plan
    >>> s = replace(PAPER, site=Site(origin_lat_deg=60.0, origin_lon_deg=10.0))
    >>> text = plan_kml(flight_plan([(0, 9), (1, 9)], s), s)
    >>> root = ET.fromstring(text)
    >>> len(root.findall(".//{http://www.opengis.net/kml/2.2}Point"))
    2
    """
    _need_lonlat(plan)
    rotation_deg = _plan_frame(plan, scenario, rotation_deg)
    ET.register_namespace("", KML_NAMESPACE)
    root = ET.Element(f"{{{KML_NAMESPACE}}}kml")
    doc = _kml(root, "Document")
    _kml(doc, "name", name)
    if description:
        _kml(doc, "description", description)
    for sid, colour, width in (("path", "ff0000ff", "3"), ("grid", "ffffffff", "1")):
        line_style = _kml(_kml(doc, "Style", id=sid), "LineStyle")
        _kml(line_style, "color", colour)      # aabbggrr: opaque red, opaque white
        _kml(line_style, "width", width)

    path = _kml(doc, "Placemark")
    _kml(path, "name", "path")
    _kml(path, "description", plan_words(plan, scenario))
    _kml(path, "styleUrl", "#path")
    lon, lat, z = plan.lon, plan.lat, plan.z_m
    if len(plan) == 1:                       # a LineString needs two positions
        lon, lat, z = (np.repeat(a, 2) for a in (lon, lat, z))
    line = _kml(path, "LineString")
    _kml(line, "tessellate", "1")
    _kml(line, "altitudeMode", "relativeToGround")
    _kml(line, "coordinates", _coords(lon, lat, z))

    outline = _kml(doc, "Placemark")
    g = scenario.grid
    _kml(outline, "name", "survey grid")
    _kml(outline, "description", f"{g.nx} x {g.ny} cells of {g.cell_size_m:g} m, turned "
         f"{rotation_deg:g} degrees from north")
    _kml(outline, "styleUrl", "#grid")
    ring = _kml(outline, "LineString")
    _kml(ring, "tessellate", "1")
    _kml(ring, "altitudeMode", "clampToGround")
    olon, olat = grid_outline(scenario, rotation_deg=rotation_deg)
    _kml(ring, "coordinates", _coords(olon, olat, np.zeros(olon.size)))

    folder = _kml(doc, "Folder")
    _kml(folder, "name", "waypoints")
    for w in range(len(plan)):
        cell = (int(plan.cell[w, 0]), int(plan.cell[w, 1]))
        k = int(plan.observations[w])
        mark = _kml(folder, "Placemark")
        _kml(mark, "name", str(w))
        _kml(mark, "description", f"cell {cell}: arrive at {plan.arrival_s[w]:.0f} s, hover "
             f"{hold_s(plan.hover_s[w]):g} s ({k} observation{'s' if k != 1 else ''}) at "
             f"{plan.z_m[w]:g} m above ground")
        data = _kml(mark, "ExtendedData")
        for key, value in (("cell", f"{cell[0]},{cell[1]}"),
                           ("arrival_s", f"{plan.arrival_s[w]:.1f}"),
                           ("hover_s", seconds_text(plan.hover_s[w])),
                           ("observations", str(k))):
            _kml(_kml(data, "Data", name=key), "value", value)
        point = _kml(mark, "Point")
        _kml(point, "altitudeMode", "relativeToGround")
        _kml(point, "coordinates", _coords(plan.lon[w:w + 1], plan.lat[w:w + 1],
                                           plan.z_m[w:w + 1]))
    ET.indent(root, space=" ")
    return ET.tostring(root, encoding="unicode", xml_declaration=True) + "\n"
