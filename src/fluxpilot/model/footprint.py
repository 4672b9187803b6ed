"""The plume as a linear operator on the grid: ppm above background per unit surface flux.

The Gaussian plume is linear in the emission rate, so one evaluation per cell gives what every
ensemble member, every flight and every flux needs: a flight observing cell ``(i, j)``
expects ``background + k[s, i, j] flux_s`` from source ``s``. :class:`Footprint` holds those
sensitivities for one weather state, shaped ``(sources, nx, ny)``; it is built once per
scenario (or per weather state) by the caller and passed to whatever needs it (dynamics,
planners, field inference, figures), never rebuilt per member or per step.

The plume depends on source and receptor only through their offset. For sources at cell
centres, :func:`offset_kernel` evaluates it once on the ``(2 nx - 1, 2 ny - 1)`` offsets and
:func:`candidate_footprints` slices that kernel for any set of candidate source cells, so a
prior over thousands of candidate locations costs one plume call per weather state.
"""

from __future__ import annotations

import math

from dataclasses import dataclass

import numpy as np

from fluxpilot.config.scenario import Grid, Scenario, Weather, check_scenario
from fluxpilot.errors import FluxpilotError
from fluxpilot.model.grid import cell_centres, grid_cells, off_grid
from fluxpilot.model.plume import concentration_ppm, flux_to_emission

__all__ = ["Footprint", "build_footprint", "candidate_footprints", "concentration_field",
           "scenario_footprint",
           "offset_kernel", "plume_parameters"]


@dataclass(frozen=True)
class Footprint:
    """Sensitivity of every cell to every source, for one weather state.

    Attributes
    ----------
    values : ndarray, shape (sources, nx, ny)
        ppm above background per mg m^-2 s^-1 of source ``s``'s flux, at the centre of cell
        ``(i, j)`` and the flight altitude. Non-negative and finite.
    background_ppm : float
        Background concentration (ppm) that observations add to it.
    """

    values: np.ndarray
    background_ppm: float

    def __post_init__(self):
        v = np.ascontiguousarray(self.values, dtype=float)
        if v.ndim == 2:
            v = v[None]
        if v.ndim != 3:
            raise ValueError(f"`values` must be shaped (sources, nx, ny), got {v.shape}")
        if not (np.all(np.isfinite(v)) and np.all(v >= 0)):
            raise ValueError("`values` must be finite and >= 0 (ppm per mg m^-2 s^-1)")
        v.setflags(write=False)
        object.__setattr__(self, "values", v)

    @property
    def sources(self) -> int:
        return int(self.values.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(nx, ny)``."""
        return int(self.values.shape[1]), int(self.values.shape[2])

    def _source(self, source) -> int:
        if isinstance(source, bool) or not isinstance(source, (int, np.integer)) or not (
                0 <= source < self.sources):
            raise ValueError(f"`source` must be an index 0 to {self.sources - 1} of the "
                             f"footprint's {self.sources} source(s), not {source!r}")
        return int(source)

    def of(self, source: int = 0) -> np.ndarray:
        """The (nx, ny) footprint of one source (an index 0 to sources - 1)."""
        return self.values[self._source(source)]

    def at(self, x, y, source: int = 0) -> np.ndarray:
        """Footprint at cells ``(x, y)`` (int arrays of any shape) of one source.

        Raises ValueError for cells that are not integers or are off the grid (numpy would
        wrap a negative index round to the far edge's value)."""
        k = self.values[self._source(source)]
        x, y = np.asarray(x), np.asarray(y)
        if not (np.issubdtype(x.dtype, np.integer) and np.issubdtype(y.dtype, np.integer)):
            raise ValueError(f"cells must be integer indices, not {x.dtype} and {y.dtype}")
        nx, ny = k.shape
        bx, by = np.broadcast_arrays(x, y)
        off = off_grid(np.column_stack((bx.ravel(), by.ravel())), nx, ny)
        if np.any(off):
            i = int(np.argmax(off))
            raise ValueError(f"cell ({int(bx.flat[i])}, {int(by.flat[i])}) is off the "
                             f"{nx} x {ny} grid")
        return k[x, y]

    def field(self, flux, source: int = 0) -> np.ndarray:
        """Noise-free concentration (ppm, background included) at every cell, shape (nx, ny),
        of a flux (mg m^-2 s^-1) finite and >= 0 (ValueError otherwise, as
        :func:`~fluxpilot.model.plume.concentration_ppm` refuses such an emission)."""
        f = float(flux)
        if not (math.isfinite(f) and f >= 0):
            raise ValueError(f"`flux` must be finite and >= 0 (mg m^-2 s^-1), got {flux!r}")
        # checked as of() checks: -1 had given the last source's field, True a (1, nx, ny)
        return self.background_ppm + self.values[self._source(source)] * f

    def hotspot(self, source: int = 0) -> tuple[int, int]:
        """Cell of highest sensitivity (the first such cell in row-major order)."""
        k = self.values[self._source(source)]
        i, j = np.unravel_index(int(np.argmax(k)), k.shape)
        return int(i), int(j)


def plume_parameters(scenario: Scenario) -> dict:
    """Keyword arguments of :func:`~fluxpilot.model.plume.concentration_ppm` (all but the
    background) for the scenario's source and weather."""
    w, s = scenario.weather, scenario.source
    return dict(source=(s.x_m, s.y_m, s.z_m), **_weather_parameters(w),
                molar_mass=scenario.gas.molar_mass_g_mol)


def _weather_parameters(w: Weather) -> dict:
    return dict(wind_speed=w.wind_speed_m_s, wind_direction=w.wind_direction_deg,
                stability=w.stability, temperature=w.temperature_k, pressure=w.pressure_pa)


def scenario_footprint(scenario: Scenario) -> Footprint | None:
    """The one footprint every flight shares in the paper's world; ``None`` in a survey
    (weather drawn per flight, a source at an unknown cell), where each flight carries its
    own kernel (:mod:`fluxpilot.model.weather`)."""
    return build_footprint(scenario) if scenario.paper_world else None


def build_footprint(scenario: Scenario) -> Footprint:
    """The footprint of the scenario's one source under its weather, shape (1, nx, ny).

    Raises
    ------
    FluxpilotError
        The scenario has no single footprint: its weather varies or its source is not one
        at a known position (use :func:`scenario_footprint`).

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> k = build_footprint(PAPER)
    >>> k.values.shape, k.hotspot()
    ((1, 10, 10), (2, 7))
    """
    check_scenario(scenario)
    if not scenario.paper_world:
        src = scenario.source
        if src.count > 1:
            why = (f"it has {src.count} sources ({src.count_written()}), and a field is one "
                   "source's (per unit flux); several are inferred from Python by "
                   "fluxpilot.inference")
        else:
            keys = scenario.weather.varying_keys()
            drawn = [k for k in keys if k != "weather.direction_drift_deg"]
            needs = ([f"one value of {' and '.join(drawn)}"] if drawn else []) + (
                ["weather.direction_drift_deg = 0"] if len(drawn) < len(keys) else []) + (
                [] if src.known else ['source.location = "known"'])
            why = (f"{' and '.join(keys)} {'vary' if len(keys) > 1 else 'varies'} between "
                   "flights or within one, and every flight has its own (a field needs "
                   f"{'; '.join(needs)})" if keys
                   else "its source is not one at a known position, and every flight has "
                   "its own")
        raise FluxpilotError(f"scenario {scenario.name!r} has no single concentration field: "
                             f"{why}")
    g = scenario.grid
    xc, yc = cell_centres(g.nx, g.ny, g.cell_size_m)
    q = flux_to_emission(1.0, g.cell_size_m)
    k = concentration_ppm(q, xc, yc, g.altitude_m, background_ppm=0.0,
                          **plume_parameters(scenario))
    return Footprint(k[None], scenario.weather.background_ppm)


def offset_kernel(grid: Grid, weather: Weather, *, source_z_m: float, molar_mass: float
                  ) -> np.ndarray:
    """Plume of a unit flux at a cell centre, seen from every offset of cells.

    Returns
    -------
    ndarray, shape (2 nx - 1, 2 ny - 1)
        ``K[di + nx - 1, dj + ny - 1]``: ppm above background per mg m^-2 s^-1, at the
        centre of the cell ``(di, dj)`` cells away from the source's cell, at the flight
        altitude.
    """
    c = grid.cell_size_m
    di = np.arange(-(grid.nx - 1), grid.nx) * c
    dj = np.arange(-(grid.ny - 1), grid.ny) * c
    X, Y = np.meshgrid(di, dj, indexing="ij")
    q = flux_to_emission(1.0, c)
    return concentration_ppm(q, X, Y, grid.altitude_m, background_ppm=0.0,
                             source=(0.0, 0.0, source_z_m), **_weather_parameters(weather),
                             molar_mass=molar_mass)


def candidate_footprints(kernel: np.ndarray, cells) -> np.ndarray:
    """Footprints of sources at the centres of ``cells``, sliced from an :func:`offset_kernel`.

    Parameters
    ----------
    kernel : ndarray, shape (2 nx - 1, 2 ny - 1)
    cells : array_like of int, shape (sources, 2)
        Cells of the kernel's grid (a ValueError for one off it, or fractional).

    Returns
    -------
    ndarray, shape (sources, nx, ny)
        ``out[s, i, j] = kernel[i - si + nx - 1, j - sj + ny - 1]``.
    """
    kx, ky = kernel.shape
    nx, ny = (kx + 1) // 2, (ky + 1) // 2
    cells = grid_cells(cells, nx, ny)
    ii = np.arange(nx)[None, :] - cells[:, :1] + nx - 1          # (sources, nx)
    jj = np.arange(ny)[None, :] - cells[:, 1:] + ny - 1          # (sources, ny)
    return kernel[ii[:, :, None], jj[:, None, :]]


def concentration_field(scenario: Scenario, flux_mg_m2_s: float,
                        footprint: Footprint | None = None) -> np.ndarray:
    """Noise-free concentration (ppm, background included) at every cell, shape (nx, ny).

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> round(float(concentration_field(PAPER, 250.0).max()))
    604
    """
    check_scenario(scenario)
    k = build_footprint(scenario) if footprint is None else footprint
    return k.field(flux_mg_m2_s)
