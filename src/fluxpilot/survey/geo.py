"""Geographic coordinates: a local equirectangular projection about the site origin.

The site origin ``(lat0, lon0)`` is the grid's (0, 0) corner; x is east and y north::

    x = R cos(lat0) (lon - lon0) pi / 180
    y = R (lat - lat0) pi / 180,          R = 6,371,008.8 m

Over a survey of a few kilometres away from the poles its error is well under 0.1 %.
"""

from __future__ import annotations

import math

import numpy as np

from fluxpilot.config.scenario import Site

__all__ = ["EARTH_RADIUS_M", "local_to_lonlat", "lonlat_to_local"]

EARTH_RADIUS_M = 6_371_008.8
"""Mean Earth radius (m, IUGG) of the local equirectangular projection."""

def lonlat_to_local(lat, lon, site: Site) -> tuple[np.ndarray, np.ndarray]:
    """Grid metres ``(x east, y north)`` of WGS84 points, about the site origin.

    Local equirectangular projection (see the module notes); ``lon - lon0`` is wrapped into
    [-180, 180) so a site on the antimeridian works.

    Examples
    --------
    >>> site = Site(origin_lat_deg=60.0, origin_lon_deg=10.0)
    >>> x, y = lonlat_to_local(60.001, 10.002, site)   # 0.001 degrees of latitude: 111.2 m
    >>> round(float(x), 1), round(float(y), 1)
    (111.2, 111.2)
    """
    _need_origin(site)
    lat = np.asarray(lat, dtype=float)
    dlon = (np.asarray(lon, dtype=float) - site.origin_lon_deg + 180.0) % 360.0 - 180.0
    x = EARTH_RADIUS_M * math.cos(math.radians(site.origin_lat_deg)) * np.radians(dlon)
    y = EARTH_RADIUS_M * np.radians(lat - site.origin_lat_deg)
    return x, y


def local_to_lonlat(x_m, y_m, site: Site) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 ``(lon, lat)`` in degrees of grid points (m); the inverse of :func:`lonlat_to_local`.

    Examples
    --------
    >>> site = Site(origin_lat_deg=60.0, origin_lon_deg=10.0)
    >>> lon, lat = local_to_lonlat(*lonlat_to_local(60.001, 10.002, site), site)
    >>> round(float(lon), 9), round(float(lat), 9)
    (10.002, 60.001)
    """
    _need_origin(site)
    lat = site.origin_lat_deg + np.degrees(np.asarray(y_m, dtype=float) / EARTH_RADIUS_M)
    dlon = np.degrees(np.asarray(x_m, dtype=float)
                      / (EARTH_RADIUS_M * math.cos(math.radians(site.origin_lat_deg))))
    lon = (site.origin_lon_deg + dlon + 180.0) % 360.0 - 180.0
    return lon, lat


def _need_origin(site: Site) -> None:
    if not site.has_origin:
        raise ValueError("the site has no origin (origin_lat_deg, origin_lon_deg)")
