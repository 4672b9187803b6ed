"""Steady Gaussian plume forward model with ground reflection.

A point source of strength ``Q`` (g/s) at ``(xs, ys, zs)`` in a uniform wind of speed ``U`` gives
the mass concentration

.. math::

    C = \\frac{Q}{2 \\pi U \\sigma_y \\sigma_z}
        \\exp\\left(-\\frac{c^2}{2 \\sigma_y^2}\\right)
        \\left[\\exp\\left(-\\frac{(z - z_s)^2}{2 \\sigma_z^2}\\right)
             + \\exp\\left(-\\frac{(z + z_s)^2}{2 \\sigma_z^2}\\right)\\right]

at a receptor ``d`` metres downwind and ``c`` metres crosswind of the source (zero for
``d <= 0``), with the EPA ISC3 (Pasquill-Gifford) dispersion curves ``sigma_y(d)`` and
``sigma_z(d)`` of the six stability classes. The mass concentration is converted to ppm by the
ideal-gas molar volume and the background is added.

Design note: the model is linear in ``Q``. :func:`unit_footprint` evaluates it once per scenario
(ppm above background per unit surface flux, per grid cell), so predicting a whole ensemble is
one multiply and the plume is never evaluated inside the assimilation or training loops.
This module imports nothing else from fluxpilot at run time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - imported for type hints only
    from fluxpilot.config.scenario import Scenario

__all__ = [
    "GAS_CONSTANT",
    "STABILITY_CLASSES",
    "StabilityClass",
    "cell_centres",
    "concentration_field",
    "concentration_ppm",
    "dispersion_sigmas",
    "flux_to_emission",
    "gm3_to_ppm",
    "plume_parameters",
    "unit_footprint",
]

GAS_CONSTANT = 8.314510  # J mol^-1 K^-1, the value of the paper's implementation


@dataclass(frozen=True)
class StabilityClass:
    """ISC3 dispersion parameters of one Pasquill-Gifford stability class.

    ``sigma_z = a * (x/1000)**b`` with ``(a, b)`` from the last bin whose lower edge is strictly
    below the downwind distance ``x`` (m); ``sigma_y = 465.11628 (x/1000) tan(theta)`` with
    ``theta = 0.017453293 (c - d ln(x/1000))`` radians.
    """

    number: int
    letter: str
    name: str
    sz_edges_m: tuple[float, ...]
    a: tuple[float, ...]
    b: tuple[float, ...]
    c: float
    d: float
    sz_cap_m: float | None  # classes A-C cap sigma_z at 5000 m


STABILITY_CLASSES: dict[int, StabilityClass] = {
    1: StabilityClass(
        1, "A", "very unstable",
        (0, 100, 150, 200, 250, 300, 400, 500),
        (122.800, 158.080, 170.220, 179.520, 217.410, 258.89, 346.75, 453.85),
        (0.94470, 1.05420, 1.09320, 1.12620, 1.26440, 1.40940, 1.7283, 2.1166),
        24.1670, 2.5334, 5000.0),
    2: StabilityClass(
        2, "B", "moderately unstable",
        (0, 200, 400),
        (90.673, 98.483, 109.3),
        (0.93198, 0.98332, 1.09710),
        18.3330, 1.8096, 5000.0),
    3: StabilityClass(
        3, "C", "slightly unstable",
        (0,), (61.141,), (0.91465,),
        12.5, 1.0857, 5000.0),
    4: StabilityClass(
        4, "D", "neutral",
        (0, 300, 1000, 3000, 10000, 30000),
        (34.459, 32.093, 32.093, 33.504, 36.650, 44.053),
        (0.86974, 0.81066, 0.64403, 0.60486, 0.56589, 0.51179),
        8.3330, 0.72382, None),
    5: StabilityClass(
        5, "E", "moderately stable",
        (0, 100, 300, 1000, 2000, 4000, 10000, 20000, 40000),
        (24.26, 23.331, 21.628, 21.628, 22.534, 24.703, 26.970, 35.420, 47.618),
        (0.83660, 0.81956, 0.75660, 0.63077, 0.57154, 0.50527, 0.46713, 0.37615, 0.29592),
        6.25, 0.54287, None),
    6: StabilityClass(
        6, "F", "very stable",
        (0, 200, 700, 1000, 2000, 3000, 7000, 15000, 30000, 60000),
        (15.209, 14.457, 13.953, 13.953, 14.823, 16.187, 17.836, 22.651, 27.074, 34.219),
        (0.81558, 0.78407, 0.68465, 0.63227, 0.54503, 0.46490, 0.41507, 0.32681, 0.27436,
         0.21716),
        4.1667, 0.36191, None),
}


def _check_stability(stability) -> StabilityClass:
    if isinstance(stability, (bool, np.bool_)) or not isinstance(stability, (int, np.integer)):
        raise ValueError(f"`stability` must be an int 1-6, got {stability!r}")
    if int(stability) not in STABILITY_CLASSES:
        raise ValueError(f"`stability` must be an int 1-6, got {stability!r}")
    return STABILITY_CLASSES[int(stability)]


def _sigmas(x: np.ndarray, cls: StabilityClass) -> tuple[np.ndarray, np.ndarray]:
    # x > 0 everywhere here; the caller masks the rest.
    edges = np.asarray(cls.sz_edges_m, dtype=float)
    # number of lower edges strictly below x, minus one: the "last bin whose edge is < x"
    idx = np.searchsorted(edges, x, side="left") - 1
    idx = np.clip(idx, 0, len(edges) - 1)
    a = np.asarray(cls.a)[idx]
    b = np.asarray(cls.b)[idx]
    xkm = x / 1000.0
    sz = a * xkm**b
    if cls.sz_cap_m is not None:
        sz = np.minimum(sz, cls.sz_cap_m)
    theta = 0.017453293 * (cls.c - cls.d * np.log(xkm))
    sy = 465.11628 * xkm * np.tan(theta)
    return sy, sz


def dispersion_sigmas(downwind_m, stability: int) -> tuple[np.ndarray, np.ndarray]:
    """ISC3 dispersion coefficients ``(sigma_y, sigma_z)`` in m.

    Parameters
    ----------
    downwind_m : array_like
        Downwind distance from the source (m), > 0.
    stability : int
        Pasquill-Gifford class 1 (A, very unstable) to 6 (F, very stable).

    Returns
    -------
    sigma_y, sigma_z : ndarray
        Crosswind and vertical standard deviations of the plume (m), shaped like ``downwind_m``.

    Examples
    --------
    >>> sy, sz = dispersion_sigmas(500.0, 4)   # textbook neutral case
    >>> round(float(sy), 1), round(float(sz), 1)
    (36.1, 18.3)
    """
    cls = _check_stability(stability)
    x = np.asarray(downwind_m, dtype=float)
    if np.any(~(x > 0)):
        raise ValueError("`downwind_m` must be > 0 everywhere")
    sy, sz = _sigmas(x, cls)
    return sy, sz


def gm3_to_ppm(concentration_g_m3, *, temperature: float = 298.15, pressure: float = 101325.0,
               molar_mass: float = 44.01):
    """Convert a mass concentration (g m^-3) to a volume mixing ratio (ppm).

    ``ppm = C (R T / p) / M * 1e6`` with R = 8.314510 J mol^-1 K^-1.

    Examples
    --------
    >>> round(float(gm3_to_ppm(1.0, temperature=273.15, pressure=1e5)), 1)
    516.0
    """
    return np.asarray(concentration_g_m3, dtype=float) * (
        GAS_CONSTANT * temperature / pressure / molar_mass * 1e6)


def _plume_g_m3(q, x, y, z, xs, ys, zs, wind_speed, wind_direction, cls):
    # Unit vector the wind blows toward; D is where it blows from, clockwise from +y.
    to = np.deg2rad(wind_direction - 180.0)
    ex, ey = np.sin(to), np.cos(to)
    rx = x - xs
    ry = y - ys
    down = rx * ex + ry * ey
    cross = np.abs(rx * ey - ry * ex)
    ahead = down > 0
    xd = np.where(ahead, down, 1.0)  # placeholder distance where the result is masked anyway
    with np.errstate(over="ignore", under="ignore", divide="ignore", invalid="ignore"):
        sy, sz = _sigmas(xd, cls)
        # Within nanometres of the source the ISC3 theta exceeds 90 degrees and tan() turns
        # negative; the curves are undefined there, so such receptors read background.
        ok = ahead & (sy > 0) & (sz > 0)
        sy = np.where(ok, sy, 1.0)
        sz = np.where(ok, sz, 1.0)
        c = (q / (2.0 * np.pi * wind_speed * sy * sz)
             * np.exp(-cross**2 / (2.0 * sy**2))
             * (np.exp(-(z - zs) ** 2 / (2.0 * sz**2)) + np.exp(-(z + zs) ** 2 / (2.0 * sz**2))))
    c = np.where(ok, c, 0.0)
    return np.where(np.isfinite(c), c, 0.0)


def concentration_ppm(emission_g_s, x, y, z, *, source, wind_speed, wind_direction, stability,
                      background_ppm=400.0, temperature=298.15, pressure=101325.0,
                      molar_mass=44.01):
    """Concentration (ppm, background included) downwind of a steady point source.

    All of ``emission_g_s``, ``x``, ``y``, ``z`` broadcast against each other (numpy rules), so
    one call evaluates many receptors, many emission rates, or both.

    Parameters
    ----------
    emission_g_s : array_like
        Emission rate Q (g/s), >= 0. A flux of 1 mg m^-2 s^-1 over a 100 m x 100 m cell is 10 g/s.
    x, y, z : array_like
        Receptor position (m). ``z`` is height above ground.
    source : tuple of float
        Source position ``(xs, ys, zs)`` (m); ``zs`` is the release height.
    wind_speed : float
        Wind speed U (m/s), > 0.
    wind_direction : float
        Meteorological direction the wind blows **from** (degrees clockwise from +y, north).
        320 (north-westerly) blows toward the south-east.
    stability : int
        Pasquill-Gifford class 1-6 (A-F).
    background_ppm, temperature, pressure, molar_mass : float
        Background (ppm), air temperature (K), pressure (Pa) and the gas's molar mass (g/mol).

    Returns
    -------
    ndarray
        ppm, shaped like the broadcast of the inputs. Receptors at, or upwind of, the source
        (downwind distance <= 0) read the background; the result is never NaN.

    Examples
    --------
    Textbook case (Q = 10 g/s, U = 6 m/s, stack 50 m, ground receptor 500 m downwind, class D):

    >>> ppm = concentration_ppm(10.0, 500.0, 0.0, 0.0, source=(0.0, 0.0, 50.0), wind_speed=6.0,
    ...                         wind_direction=270.0, stability=4, background_ppm=0.0,
    ...                         temperature=273.15, pressure=1e5)
    >>> round(float(ppm) / 516.0, 7)   # back to g/m^3
    1.92e-05
    """
    cls = _check_stability(stability)
    wind_speed = float(wind_speed)
    if not (np.isfinite(wind_speed) and wind_speed > 0):
        raise ValueError(f"`wind_speed` must be a finite number > 0, got {wind_speed!r}")
    if not np.isfinite(wind_direction):
        raise ValueError(f"`wind_direction` must be finite, got {wind_direction!r}")
    try:
        xs, ys, zs = (float(v) for v in source)
    except (TypeError, ValueError):
        raise ValueError(f"`source` must be a tuple (xs, ys, zs) in m, got {source!r}") from None
    q = np.asarray(emission_g_s, dtype=float)
    c = _plume_g_m3(q, np.asarray(x, dtype=float), np.asarray(y, dtype=float),
                    np.asarray(z, dtype=float), xs, ys, zs, wind_speed, float(wind_direction),
                    cls)
    return background_ppm + gm3_to_ppm(c, temperature=temperature, pressure=pressure,
                                       molar_mass=molar_mass)


def flux_to_emission(flux_mg_m2_s, cell_size_m: float):
    """Emission rate (g/s) of a surface flux (mg m^-2 s^-1) over one square grid cell."""
    return np.asarray(flux_mg_m2_s, dtype=float) * cell_size_m**2 * 1e-3


def cell_centres(nx: int, ny: int, cell_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centre coordinates (m), each shaped (nx, ny) and indexed ``[i, j]``.

    Cell ``(i, j)`` has its centre at ``((i + 0.5) cell, (j + 0.5) cell)``.
    """
    xc = (np.arange(nx) + 0.5) * cell_size_m
    yc = (np.arange(ny) + 0.5) * cell_size_m
    return np.meshgrid(xc, yc, indexing="ij")


def plume_parameters(scenario: "Scenario") -> dict:
    """Keyword arguments of :func:`concentration_ppm` (all but the background) for a scenario."""
    w = scenario.weather
    s = scenario.source
    return dict(source=(s.x_m, s.y_m, s.z_m), wind_speed=w.wind_speed_m_s,
                wind_direction=w.wind_direction_deg, stability=w.stability,
                temperature=w.temperature_k, pressure=w.pressure_pa,
                molar_mass=scenario.gas.molar_mass_g_mol)


def unit_footprint(scenario: "Scenario") -> np.ndarray:
    """Sensitivity of every grid cell to the source flux.

    Returns
    -------
    ndarray, shape (nx, ny)
        ppm above background per mg m^-2 s^-1 of source flux, at each cell centre and the
        flight altitude. A flight at cell ``(i, j)`` expects ``background + k[i, j] * flux``.

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> k = unit_footprint(PAPER)
    >>> k.shape, tuple(int(v) for v in np.unravel_index(k.argmax(), k.shape))
    ((10, 10), (2, 7))
    """
    g = scenario.grid
    xc, yc = cell_centres(g.nx, g.ny, g.cell_size_m)
    q = flux_to_emission(1.0, g.cell_size_m)
    return concentration_ppm(q, xc, yc, g.altitude_m, background_ppm=0.0,
                             **plume_parameters(scenario))


def concentration_field(scenario: "Scenario", flux_mg_m2_s: float) -> np.ndarray:
    """Noise-free concentration (ppm, background included) at every cell, shape (nx, ny).

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> round(float(concentration_field(PAPER, 250.0).max()))
    604
    """
    return scenario.weather.background_ppm + unit_footprint(scenario) * float(flux_mg_m2_s)
