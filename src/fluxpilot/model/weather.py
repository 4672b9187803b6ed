"""Weather drawn per flight, and the plume's footprints under it, compiled.

Where the scenario's weather varies (:mod:`fluxpilot.config.distributions`), every flight
draws its wind speed, direction and stability class at reset (:func:`draw_weather`), and the
direction may random-walk between observations (:func:`drift_direction`). The weather of the
flight so far is known to the agent and to the inference (measured on site).

The plume depends on source and receptor only through their offset, so one kernel of the
``(2 nx - 1, 2 ny - 1)`` cell offsets per flight's weather serves every candidate source
(:func:`offset_kernels`, then :func:`footprints_at` slices it). The kernel is the plume of
:mod:`fluxpilot.model.plume` evaluated by a compiled loop with per-flight weather; a test holds
it to the numpy plume within 1e-12 relative.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from fluxpilot.config.distributions import Distribution, wrap_degrees
from fluxpilot.config.scenario import Grid, Scenario, Weather
from fluxpilot.kernels.streams import check_generator
from fluxpilot.model.dispersion import STABILITY_CLASSES
from fluxpilot.model.grid import grid_cells
from fluxpilot.model.plume import gm3_to_ppm

__all__ = ["WeatherDraw", "draw_weather", "drift_direction", "footprints_at",
           "footprints_at_points", "offset_kernels",
           "scenario_kernels"]


@dataclass
class WeatherDraw:
    """The weather of a batch of flights (flights axis first).

    Attributes
    ----------
    wind_speed_m_s, wind_direction_deg : ndarray (flights,)
        Wind speed (m/s) and the direction it blows from (degrees clockwise from north).
    stability : ndarray (flights,) int64
        Pasquill-Gifford class 1-6.
    """

    wind_speed_m_s: np.ndarray
    wind_direction_deg: np.ndarray
    stability: np.ndarray

    def __len__(self) -> int:
        return int(self.wind_speed_m_s.shape[0])

    def select(self, mask) -> "WeatherDraw":
        return WeatherDraw(self.wind_speed_m_s[mask], self.wind_direction_deg[mask],
                           self.stability[mask])

    def assign(self, mask, other: "WeatherDraw") -> None:
        self.wind_speed_m_s[mask] = other.wind_speed_m_s
        self.wind_direction_deg[mask] = other.wind_direction_deg
        self.stability[mask] = other.stability


def _draw(value, n: int, rng: np.random.Generator, lo: float, hi: float) -> np.ndarray:
    if not isinstance(value, Distribution):
        return np.full(n, float(value))
    if value.kind == "choice":
        return np.asarray(value.params, dtype=float)[rng.integers(0, len(value.params), n)]
    a, b = value.params
    if value.kind == "uniform":
        v = rng.uniform(a, b, n)
        return wrap_degrees(v) if value.circular else v
    v = rng.normal(a, b, n)
    if value.circular:
        return wrap_degrees(v)
    bad = (v < lo) | (v > hi)
    while bad.any():                 # truncated to the key's range: draw those again
        v[bad] = rng.normal(a, b, int(bad.sum()))
        bad = (v < lo) | (v > hi)
    return v


def draw_weather(weather: Weather, flights: int, rng: np.random.Generator) -> WeatherDraw:
    """Draw the weather of ``flights`` flights (a fixed key is the same for all).

    Examples
    --------
    >>> from fluxpilot.config import SURVEY
    >>> w = draw_weather(SURVEY.weather, 1000, np.random.default_rng(0))
    >>> bool(w.wind_direction_deg.min() >= 280 and w.wind_direction_deg.max() < 360)
    True
    >>> sorted(set(w.stability.tolist()))
    [2, 3, 4]
    """
    check_generator(rng)
    n = int(flights)
    return WeatherDraw(_draw(weather.wind_speed_m_s, n, rng, 0.1, 50.0),
                       _draw(weather.wind_direction_deg, n, rng, 0.0, 360.0),
                       _draw(weather.stability, n, rng, 1, 6).astype(np.int64))


def drift_direction(draw: WeatherDraw, sd_deg: float, rng: np.random.Generator) -> None:
    """One step of the direction's random walk, in place: ``D += N(0, sd^2)`` mod 360."""
    if sd_deg > 0:
        draw.wind_direction_deg[:] = wrap_degrees(draw.wind_direction_deg
                                                  + sd_deg * rng.standard_normal(len(draw)))


def _tables():
    """ISC3 coefficients as padded arrays for the compiled plume (class index 0-5)."""
    nb = max(len(c.sz_edges_m) for c in STABILITY_CLASSES.values())
    edges = np.full((6, nb), np.inf)
    a = np.zeros((6, nb))
    b = np.zeros((6, nb))
    cd = np.zeros((6, 3))
    for n, c in STABILITY_CLASSES.items():
        m = len(c.sz_edges_m)
        edges[n - 1, :m], a[n - 1, :m], b[n - 1, :m] = c.sz_edges_m, c.a, c.b
        cd[n - 1] = c.c, c.d, np.inf if c.sz_cap_m is None else c.sz_cap_m
    return edges, a, b, cd


_EDGES, _A, _B, _CD = _tables()


@njit(inline="always")
def _unit_g_m3(rx, ry, z, zs, speed, direction, cls, edges, a, b, cd):
    """The plume of 1 g/s at offset (rx, ry) m; the formula of model.plume.plume_g_m3."""
    to = (direction - 180.0) * (math.pi / 180.0)
    ex, ey = math.sin(to), math.cos(to)
    down = rx * ex + ry * ey
    if not down > 0:
        return 0.0
    cross = abs(rx * ey - ry * ex)
    # the last bin whose lower edge is strictly below the downwind distance
    k = 0
    for i in range(edges.shape[1]):
        if edges[cls, i] < down:
            k = i
    xkm = down / 1000.0
    sz = min(a[cls, k] * xkm ** b[cls, k], cd[cls, 2])
    sy = 465.11628 * xkm * math.tan(0.017453293 * (cd[cls, 0] - cd[cls, 1] * math.log(xkm)))
    if not (sy > 0 and sz > 0):
        return 0.0
    c = (1.0 / (2.0 * math.pi * speed * sy * sz) * math.exp(-cross * cross / (2.0 * sy * sy))
         * (math.exp(-(z - zs) ** 2 / (2.0 * sz * sz)) + math.exp(-(z + zs) ** 2 / (2.0 * sz * sz))))
    return c if math.isfinite(c) else 0.0


@njit(parallel=True, cache=True)
def _kernels(nx, ny, cell, ox, oy, z, zs, q, ppm_per_gm3, speed, direction, stability, edges,
             a, b, cd, out):
    F = speed.shape[0]
    for f in prange(F):
        cls = stability[f] - 1
        for i in range(2 * nx - 1):
            rx = (i - (nx - 1)) * cell - ox
            for j in range(2 * ny - 1):
                ry = (j - (ny - 1)) * cell - oy
                out[f, i, j] = q * ppm_per_gm3 * _unit_g_m3(rx, ry, z, zs, speed[f],
                                                            direction[f], cls, edges, a, b, cd)


def _draw_arrays(draw: WeatherDraw, n: int, what: str):
    """The draw's speed, direction and stability as the compiled kernels take them, checked:
    they index the ISC3 tables and the points without bounds checks (a short draw read out of
    bounds and crashed the interpreter; a class 9 read past the tables)."""
    speed = np.ascontiguousarray(draw.wind_speed_m_s, dtype=float).reshape(-1)
    direction = np.ascontiguousarray(draw.wind_direction_deg, dtype=float).reshape(-1)
    stability = np.asarray(draw.stability)
    if not all(v.size == n for v in (speed, direction, stability)):
        raise ValueError(f"the WeatherDraw must hold one weather per {what} ({n}): got "
                         f"{speed.size} speeds, {direction.size} directions and "
                         f"{stability.size} stability classes")
    if not (np.issubdtype(stability.dtype, np.integer)
            and np.all((stability >= 1) & (stability <= 6))):
        bad = stability if not np.issubdtype(stability.dtype, np.integer) else \
            stability[(stability < 1) | (stability > 6)]
        raise ValueError("the WeatherDraw's stability must be Pasquill-Gifford classes, "
                         f"integers 1-6, got {np.unique(bad)[:6].tolist()} ({stability.dtype})")
    if not (np.all(np.isfinite(speed)) and np.all(speed > 0) and np.all(np.isfinite(direction))):
        raise ValueError("the WeatherDraw's wind speeds must be finite and > 0 (m/s) and its "
                         "directions finite (degrees)")
    return speed, direction, np.ascontiguousarray(stability, dtype=np.int64).reshape(-1)


def offset_kernels(grid: Grid, draw: WeatherDraw, *, source_z_m: float, weather: Weather,
                   molar_mass: float, source_offset_m: tuple[float, float] = (0.0, 0.0)
                   ) -> np.ndarray:
    """Footprint of a unit flux at a cell centre, seen from every cell offset, per flight.

    Parameters
    ----------
    grid : Grid
    draw : WeatherDraw
        Each flight's wind speed, direction and stability.
    source_z_m : float
        Release height (m).
    weather : Weather
        Temperature and pressure (for ppm).
    molar_mass : float
        g/mol of the gas.
    source_offset_m : (float, float)
        The source's position relative to its cell's centre (m); 0 for sources at centres.

    Returns
    -------
    ndarray, shape (flights, 2 nx - 1, 2 ny - 1)
        ``K[f, di + nx - 1, dj + ny - 1]``: ppm above background per mg m^-2 s^-1 at the
        centre of the cell ``(di, dj)`` cells from the source's, at the flight altitude.

    Examples
    --------
    The paper's weather: the kernel slice of the paper's source cell is its footprint.

    >>> from fluxpilot.config import PAPER
    >>> from fluxpilot.model.footprint import build_footprint
    >>> w = draw_weather(PAPER.weather, 1, np.random.default_rng(0))
    >>> K = offset_kernels(PAPER.grid, w, source_z_m=0.0, weather=PAPER.weather,
    ...                    molar_mass=44.01)
    >>> k = footprints_at(K, np.array([2]), np.array([7]), np.array([[1, 8]]))
    >>> bool(np.isclose(k[0, 0], build_footprint(PAPER).of(0)[2, 7], rtol=1e-12))
    True
    """
    n = len(draw)
    speed, direction, stability = _draw_arrays(draw, n, "flight")
    out = np.empty((n, 2 * grid.nx - 1, 2 * grid.ny - 1))
    ppm_per_gm3 = float(gm3_to_ppm(1.0, temperature=weather.temperature_k,
                                   pressure=weather.pressure_pa, molar_mass=molar_mass))
    q = grid.cell_size_m ** 2 * 1e-3            # g/s of 1 mg m^-2 s^-1 over one cell
    ox, oy = (float(v) for v in source_offset_m)
    _kernels(grid.nx, grid.ny, grid.cell_size_m, ox, oy, grid.altitude_m, float(source_z_m), q,
             ppm_per_gm3, speed, direction, stability, _EDGES, _A, _B, _CD, out)
    return out


@njit(parallel=True, cache=True)
def _points(x, y, z, sx, sy, zs, q, ppm_per_gm3, speed, direction, stability, edges, a, b, cd,
            out):
    n, C = out.shape
    for r in prange(n):
        cls = stability[r] - 1
        for c in range(C):
            out[r, c] = q * ppm_per_gm3 * _unit_g_m3(x[r] - sx[c], y[r] - sy[c], z[r], zs,
                                                     speed[r], direction[r], cls, edges, a,
                                                     b, cd)


def footprints_at_points(x_m, y_m, z_m, sources_m, draw: WeatherDraw, *, cell_size_m: float,
                         source_z_m: float, weather: Weather, molar_mass: float) -> np.ndarray:
    """Footprints of sources at given positions, seen at receptor points, each point under its
    own weather (a reading and the wind measured with it).

    Parameters
    ----------
    x_m, y_m, z_m : array_like, shape (points,)
        Receptor positions (m; z above ground).
    sources_m : array_like, shape (sources, 2)
        Source positions (m).
    draw : WeatherDraw
        The weather at each point (``len(draw) == points``).
    cell_size_m : float
        The cell a source's flux is spread over (m).
    source_z_m : float
        The sources' release height (m above ground).
    weather : Weather
        Its air temperature (K) and pressure (Pa) turn g m^-3 into ppm.
    molar_mass : float
        Of the gas (g/mol).

    Returns
    -------
    ndarray, shape (points, sources)
        ppm above background per mg m^-2 s^-1 of each source's flux.
    """
    x, y, z = (np.ascontiguousarray(v, dtype=float).reshape(-1) for v in (x_m, y_m, z_m))
    if not x.size == y.size == z.size:
        raise ValueError(f"x_m, y_m and z_m must be shaped (points,) alike, got {x.size}, "
                         f"{y.size} and {z.size} values")
    speed, direction, stability = _draw_arrays(draw, x.size, "point")
    src = np.asarray(sources_m, dtype=float).reshape(-1, 2)
    out = np.empty((x.size, len(src)))
    ppm_per_gm3 = float(gm3_to_ppm(1.0, temperature=weather.temperature_k,
                                   pressure=weather.pressure_pa, molar_mass=molar_mass))
    _points(x, y, z, np.ascontiguousarray(src[:, 0]), np.ascontiguousarray(src[:, 1]),
            float(source_z_m), cell_size_m ** 2 * 1e-3, ppm_per_gm3, speed, direction,
            stability, _EDGES, _A, _B, _CD, out)
    return out


def footprints_at(kernels: np.ndarray, x, y, sources) -> np.ndarray:
    """Footprint of every candidate source at each flight's receptor cell.

    Parameters
    ----------
    kernels : ndarray, shape (flights, 2 nx - 1, 2 ny - 1)
        From :func:`offset_kernels`.
    x, y : ndarray (flights,) int
        Receptor cells.
    sources : ndarray (candidates, 2) int
        Source cells (a ValueError for one off the grid, or fractional, as for a receptor:
        the kernel's index would wrap round it).

    Returns
    -------
    ndarray, shape (flights, candidates)
        ``k[f, s]``: ppm above background per mg m^-2 s^-1 of source ``s`` at ``(x_f, y_f)``.
    """
    F, kx, ky = kernels.shape
    nx, ny = (kx + 1) // 2, (ky + 1) // 2
    s = grid_cells(sources, nx, ny, "sources")
    x, y = np.asarray(x), np.asarray(y)
    if x.size and (x.min() < 0 or x.max() >= nx or y.min() < 0 or y.max() >= ny):
        raise ValueError(f"receptor cells `x`, `y` must be on the {nx} x {ny} grid")
    di = x[:, None] - s[None, :, 0] + nx - 1
    dj = y[:, None] - s[None, :, 1] + ny - 1
    return kernels[np.arange(F)[:, None], di, dj]


def scenario_kernels(scenario: Scenario, draw: WeatherDraw) -> np.ndarray:
    """:func:`offset_kernels` with the scenario's grid, release height, air and gas; a known
    single source keeps its exact position within its cell."""
    src, c = scenario.source, scenario.grid.cell_size_m
    offset = (0.0, 0.0)
    if src.known and src.cells is None:
        offset = (src.x_m - (src.x_m // c + 0.5) * c, src.y_m - (src.y_m // c + 0.5) * c)
    return offset_kernels(scenario.grid, draw, source_z_m=src.z_m, weather=scenario.weather,
                          molar_mass=scenario.gas.molar_mass_g_mol, source_offset_m=offset)
