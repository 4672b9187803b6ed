"""Geographic coordinates: a local equirectangular projection about the site origin.

The site origin ``(lat0, lon0)`` is the grid's (0, 0) corner. East ``e`` and north ``n`` of
it are, on the WGS84 ellipsoid (the datum of GPS positions)::

    e = N cos(lat0) (lon - lon0) pi / 180
    n = M (lat - lat0) pi / 180

with ``N`` and ``M`` its radii of curvature at ``lat0`` (prime vertical and meridian: 6,394
and 6,383 km at 60 degrees; one mean radius for both was 0.36-0.56 % off a geodesic). Against
WGS84 geodesics (geographiclib), distances and bearings from the origin are within 0.03 % and
0.05 degrees over 2 km, from the equator to 78 degrees (``tests/test_missions.py``); the
east-west scale drifts with the latitude across the site (1.9 km north of the origin at 78
degrees, a 100 m step east is 99.86 m on the ground, at 60 degrees 99.95 m).

The grid may be turned against north by ``rotation_deg`` (theta, chosen when a flight is
planned): its +y axis then points at the bearing theta (degrees clockwise from north) and its
+x axis at theta + 90, so that::

    x = e cos(theta) - n sin(theta)
    y = e sin(theta) + n cos(theta)

With theta = 0 (the default) x is east and y north. Directions given in the grid frame, such
as the scenario's wind direction, turn with it: a wind from ``d`` degrees in the grid frame
is a wind from ``d + theta`` degrees true.
"""

from __future__ import annotations

import math

import numpy as np

from fluxpilot.config.scenario import Site
from fluxpilot.errors import FluxpilotError

__all__ = ["PLANE_TOLERANCE_CELLS", "WGS84_A_M", "WGS84_F", "local_to_lonlat",
           "lonlat_to_local", "plane_error_m", "radii_m"]

WGS84_A_M = 6_378_137.0
"""WGS84 semi-major axis (m)."""
WGS84_F = 1.0 / 298.257223563
"""WGS84 flattening."""


def radii_m(lat0_deg: float) -> tuple[float, float]:
    """The metres per radian east (``N cos(lat0)``) and north (``M``) at latitude ``lat0``.

    Examples
    --------
    >>> [round(r) for r in radii_m(0.0)]     # the equator: a, and a (1 - e^2)
    [6378137, 6335439]
    """
    e2 = WGS84_F * (2.0 - WGS84_F)
    phi = math.radians(lat0_deg)
    w = 1.0 - e2 * math.sin(phi) ** 2
    return WGS84_A_M / math.sqrt(w) * math.cos(phi), WGS84_A_M * (1.0 - e2) / w ** 1.5

def lonlat_to_local(lat, lon, site: Site, *, rotation_deg: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Grid metres ``(x, y)`` of WGS84 points, about the site origin.

    Local equirectangular projection, then the grid's rotation (see the module notes);
    ``lon - lon0`` is wrapped into [-180, 180) so a site on the antimeridian works.

    Parameters
    ----------
    lat, lon : array_like
        WGS84 latitude and longitude (degrees).
    site : Site
        Its origin is the grid's (0, 0) corner.
    rotation_deg : float
        Bearing of the grid's +y axis (degrees clockwise from north); 0: x east, y north.

    Examples
    --------
    >>> site = Site(origin_lat_deg=60.0, origin_lon_deg=10.0)
    >>> x, y = lonlat_to_local(60.001, 10.002, site)   # 0.001 degrees of latitude: 111.4 m
    >>> round(float(x), 1), round(float(y), 1)
    (111.6, 111.4)
    >>> x, y = lonlat_to_local(60.001, 10.0, site, rotation_deg=90.0)  # north is the grid's -x
    >>> round(float(x), 1), round(float(y), 1)
    (-111.4, 0.0)
    """
    _need_origin(site)
    lat = np.asarray(lat, dtype=float)
    dlon = (np.asarray(lon, dtype=float) - site.origin_lon_deg + 180.0) % 360.0 - 180.0
    r_east, r_north = radii_m(site.origin_lat_deg)
    east = r_east * np.radians(dlon)
    north = r_north * np.radians(lat - site.origin_lat_deg)
    if rotation_deg == 0.0:
        return east, north
    c, s = _cos_sin(rotation_deg)
    return east * c - north * s, east * s + north * c


def local_to_lonlat(x_m, y_m, site: Site, *, rotation_deg: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 ``(lon, lat)`` in degrees of grid points (m); the inverse of :func:`lonlat_to_local`.

    Parameters
    ----------
    x_m, y_m : array_like
        Grid metres from the (0, 0) corner.
    site : Site
        Its origin is the grid's (0, 0) corner.
    rotation_deg : float
        Bearing of the grid's +y axis (degrees clockwise from north); 0: x east, y north.

    Examples
    --------
    >>> site = Site(origin_lat_deg=60.0, origin_lon_deg=10.0)
    >>> lon, lat = local_to_lonlat(*lonlat_to_local(60.001, 10.002, site), site)
    >>> round(float(lon), 9), round(float(lat), 9)
    (10.002, 60.001)
    >>> xy = lonlat_to_local(60.001, 10.002, site, rotation_deg=30.0)
    >>> lon, lat = local_to_lonlat(*xy, site, rotation_deg=30.0)
    >>> round(float(lon), 9), round(float(lat), 9)
    (10.002, 60.001)
    """
    _need_origin(site)
    east = np.asarray(x_m, dtype=float)
    north = np.asarray(y_m, dtype=float)
    if rotation_deg != 0.0:
        c, s = _cos_sin(rotation_deg)
        east, north = east * c + north * s, north * c - east * s
    r_east, r_north = radii_m(site.origin_lat_deg)
    lat = site.origin_lat_deg + np.degrees(north / r_north)
    if np.any(np.abs(lat) > 90.0):
        # a local plane this near the pole: the points have no latitude; a plan there
        # would send the drone to latitude 90.07
        far = float(lat.flat[np.argmax(np.abs(lat))])
        raise FluxpilotError(f"the grid reaches latitude {far:.4f}, past "
                             f"the pole, from the site origin ({site.origin_lat_deg:g}, "
                             f"{site.origin_lon_deg:g}): a grid this near the pole cannot be "
                             "laid out on the local plane; move the origin or shrink the grid")
    dlon = np.degrees(east / r_east)
    lon = (site.origin_lon_deg + dlon + 180.0) % 360.0 - 180.0
    return lon, lat


PLANE_TOLERANCE_CELLS = 0.1
"""The plane's misplacement (in cells) past which the commands warn: a tenth of a cell moves
only readings near a cell's edge into its neighbour."""


def plane_error_m(site: Site, extent_m: tuple[float, float], *, rotation_deg: float = 0.0
                  ) -> float:
    """How far (m) the local plane puts the grid's worst point from where distances and
    bearings from the origin along WGS84 put it (the measure of the module notes).

    Two terms of first order in the grid's size, at right angles (the others are second
    order). The plane takes the east-west scale at the origin's latitude: a point ``e``
    metres east at latitude ``lat`` lies ``e |1 - N cos(lat) / (N0 cos(lat0))|`` east or
    west of its place; and it draws a parallel as a straight line, where from the origin
    it bends ``e^2 tan(lat0) / (2 N0)`` north of the geodesic. Together: 0.30 m on a 1 km
    grid at 60 degrees, 759 m on a 50 km one (679 m and 340 m). The worst point lies on
    the grid's edge, which is searched.

    Parameters
    ----------
    site : Site
        Its origin is the grid's (0, 0) corner.
    extent_m : (float, float)
        The grid's size along x and y (m).
    rotation_deg : float
        Bearing of the grid's +y axis (degrees clockwise from north).

    Examples
    --------
    >>> site = Site(origin_lat_deg=60.0, origin_lon_deg=10.0)
    >>> round(plane_error_m(site, (1000.0, 1000.0)), 2)
    0.3
    >>> round(plane_error_m(site, (50000.0, 50000.0)))
    759
    """
    _need_origin(site)
    w, h = (float(v) for v in extent_m)
    t = np.linspace(0.0, 1.0, 33)
    x = np.concatenate([t * w, np.full_like(t, w), t * w, np.zeros_like(t)])
    y = np.concatenate([np.zeros_like(t), t * h, np.full_like(t, h), t * h])
    _, lat = local_to_lonlat(x, y, site, rotation_deg=rotation_deg)
    c, s = _cos_sin(rotation_deg)
    east = x * c + y * s
    r0 = radii_m(site.origin_lat_deg)[0]
    scale = np.array([radii_m(float(v))[0] for v in lat]) / r0
    n0 = r0 / math.cos(math.radians(site.origin_lat_deg))    # the prime vertical radius
    bend = east**2 * abs(math.tan(math.radians(site.origin_lat_deg))) / (2.0 * n0)
    return float(np.max(np.hypot(east * (1.0 - scale), bend)))


def _cos_sin(rotation_deg: float) -> tuple[float, float]:
    if not math.isfinite(rotation_deg):
        raise ValueError(f"rotation_deg must be finite, got {rotation_deg!r}")
    t = math.radians(rotation_deg % 360.0)
    return math.cos(t), math.sin(t)


def _need_origin(site: Site) -> None:
    if not site.has_origin:
        raise ValueError("the site has no origin (origin_lat_deg, origin_lon_deg)")
