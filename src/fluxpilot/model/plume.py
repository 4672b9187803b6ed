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

Design note: the model is linear in ``Q`` and depends on source and receptor only through
their offset. :mod:`fluxpilot.model.footprint` evaluates it once per weather state (ppm above
background per unit surface flux, per grid cell), so predicting a whole ensemble is one
multiply and the plume is never evaluated inside the assimilation or training loops.
"""

from __future__ import annotations

import numpy as np

from fluxpilot.config.scenario import AIR_PRESSURE_PA, AIR_TEMPERATURE_K
from fluxpilot.model.dispersion import check_stability, sigmas

__all__ = ["GAS_CONSTANT", "concentration_ppm", "flux_to_emission", "gm3_to_ppm", "plume_g_m3"]

GAS_CONSTANT = 8.314510  # J mol^-1 K^-1, the value of the paper's implementation


def gm3_to_ppm(concentration_g_m3, *, temperature: float = 298.15, pressure: float = 101325.0,
               molar_mass: float = 44.01):
    """Convert a mass concentration (g m^-3) to a volume mixing ratio (ppm).

    ``ppm = C (R T / p) / M * 1e6`` with R = 8.314510 J mol^-1 K^-1.

    Examples
    --------
    >>> round(float(gm3_to_ppm(1.0, temperature=273.15, pressure=1e5)), 1)
    516.0
    """
    # each checked, text read as a float: "101325" had passed the range check and then
    # failed in the formula with "unsupported operand type(s) for /"
    m = _floats(molar_mass, "molar_mass", "g/mol")
    if not np.all(np.isfinite(m) & (m > 0)):
        raise ValueError(f"`molar_mass` must be finite and > 0 (g/mol), got {molar_mass!r}")
    # a temperature in degrees C or a pressure in hPa had passed (> 0), the ppm 12 times too
    # low or 100 times too high
    air = []
    for name, v, (lo, hi), unit, hint in (
            ("temperature", temperature, AIR_TEMPERATURE_K, "K", "degrees C? add 273.15"),
            ("pressure", pressure, AIR_PRESSURE_PA, "Pa", "hPa? multiply by 100")):
        a = _floats(v, name, unit)
        if not np.all(np.isfinite(a) & (a >= lo) & (a <= hi)):
            low = bool(np.any(a < lo))
            raise ValueError(f"`{name}` must be the air's {name} in {unit}, {lo:g} to {hi:g}, "
                             f"got {v!r}" + (f" (in {hint})" if low else ""))
        air.append(a)
    return np.asarray(concentration_g_m3, dtype=float) * (
        GAS_CONSTANT * air[0] / air[1] / m * 1e6)


def _floats(v, name: str, unit: str):
    """``v`` itself where it is a number or a numeric array (a Python float stays the weak
    scalar, a float32 float32: the formula's precision as before), else (text, a list) an
    array of floats; a ValueError naming ``name`` and its unit where it is none."""
    if (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            or isinstance(v, np.ndarray) and v.dtype.kind in "iuf"):
        return v
    try:
        return np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a number or an array of numbers ({unit}), got "
                         f"{v!r}"[:200]) from None


def plume_g_m3(q, x, y, z, xs, ys, zs, wind_speed, wind_direction, cls):
    """Mass concentration (g m^-3) of the plume; no checks (:func:`concentration_ppm` checks).

    ``q`` the source's emission (g s^-1); receptor ``x, y, z`` and source ``xs, ys, zs`` in
    metres (arrays broadcast together); ``wind_speed`` m s^-1; ``wind_direction`` the degrees
    the wind blows from, clockwise from +y; ``cls`` a
    :class:`~fluxpilot.model.dispersion.StabilityClass` (its ISC3 curves)."""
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
        sy, sz = sigmas(xd, cls)
        # Within nanometres of the source the ISC3 theta exceeds 90 degrees and tan() turns
        # negative; the curves are undefined there, so such receptors read background.
        ok = ahead & (sy > 0) & (sz > 0)
        sy = np.where(ok, sy, 1.0)
        sz = np.where(ok, sz, 1.0)
        c = (q / (2.0 * np.pi * wind_speed * sy * sz)
             * np.exp(-cross**2 / (2.0 * sy**2))
             * (np.exp(-(z - zs) ** 2 / (2.0 * sz**2)) + np.exp(-(z + zs) ** 2 / (2.0 * sz**2))))
    c = np.where(ok, c, 0.0)
    # nan is inf * 0: a sigma so small that 1/sigma overflows, far off the axis where the
    # exponential is 0, and 0 is the limit; an inf is a plume beyond floating point, kept so
    # (it used to read as background)
    return np.where(np.isnan(c), 0.0, c)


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
        (downwind distance <= 0) read the background; the result is never NaN, and inf only
        where the plume's g m^-3 exceed floating point (an emission near 1e300 g/s).
        Non-finite positions, a receptor or source below ground (``z`` or ``zs`` < 0), a
        temperature or pressure outside a scenario's range (150-350 K, 10,000-120,000 Pa)
        or a molar mass <= 0 raise ValueError.

    Examples
    --------
    Textbook case (Q = 10 g/s, U = 6 m/s, stack 50 m, ground receptor 500 m downwind, class D):

    >>> ppm = concentration_ppm(10.0, 500.0, 0.0, 0.0, source=(0.0, 0.0, 50.0), wind_speed=6.0,
    ...                         wind_direction=270.0, stability=4, background_ppm=0.0,
    ...                         temperature=273.15, pressure=1e5)
    >>> round(float(ppm) / 516.0, 7)   # back to g/m^3
    1.92e-05
    """
    cls = check_stability(stability)
    wind_speed, wind_direction = (_number(v, name) for v, name in (
        (wind_speed, "wind_speed"), (wind_direction, "wind_direction")))
    if not (np.isfinite(wind_speed) and wind_speed > 0):
        raise ValueError(f"`wind_speed` must be a finite number > 0, got {wind_speed!r}")
    if not np.isfinite(wind_direction):
        raise ValueError(f"`wind_direction` must be finite, got {wind_direction!r}")
    try:
        xs, ys, zs = (float(v) for v in source)
    except (TypeError, ValueError):
        raise ValueError(f"`source` must be a tuple (xs, ys, zs) in m, got {source!r}") from None
    if not np.isfinite([xs, ys, zs]).all():
        raise ValueError(f"`source` must be finite (m), got {source!r}")
    if zs < 0:
        raise ValueError(f"the release height `source[2]` must be >= 0 m (above ground), "
                         f"got {zs!r}")
    q = np.asarray(emission_g_s, dtype=float)
    if not (np.all(np.isfinite(q)) and np.all(q >= 0)):
        raise ValueError("`emission_g_s` must be finite and >= 0 (g/s)")
    x, y, z = (np.asarray(v, dtype=float) for v in (x, y, z))
    # a NaN position would otherwise fail every comparison and read as background
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(np.isfinite(z))):
        raise ValueError("the receptor position `x`, `y`, `z` must be finite (m)")
    # the reflection term mirrors a receptor below ground, which had read as one above it
    if np.any(z < 0):
        raise ValueError(f"the receptor height `z` must be >= 0 m (above ground), got "
                         f"{float(z.min()):g}")
    try:
        background = np.asarray(background_ppm, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"`background_ppm` must be a number (ppm), got {background_ppm!r}") \
            from None
    if not np.all(np.isfinite(background)):
        raise ValueError(f"`background_ppm` must be finite, got {background_ppm!r}")
    c = plume_g_m3(q, x, y, z, xs, ys, zs, wind_speed, wind_direction, cls)
    return background + gm3_to_ppm(c, temperature=temperature, pressure=pressure,
                                       molar_mass=molar_mass)


def _number(v, name: str) -> float:
    """``v`` as one float, or a ValueError naming ``name`` (an array of directions had
    failed with numpy's "truth value of an array is ambiguous")."""
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be one number, got {v!r}") from None


def flux_to_emission(flux_mg_m2_s, cell_size_m: float):
    """Emission rate (g/s) of a surface flux (mg m^-2 s^-1) over one square grid cell."""
    return np.asarray(flux_mg_m2_s, dtype=float) * cell_size_m**2 * 1e-3
