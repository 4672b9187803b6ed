"""Synthetic observations: what the drone's sensor reports at a cell.

One *observation* is the mean of ``samples_per_observation`` sensor readings taken while the
drone hovers at one cell (12 readings at 0.1 Hz in the paper), so its noise sd is
``noise_sd / sqrt(samples)`` (30 / sqrt(12) ppm). Noise is fresh for every observation time,
also when the drone hovers in the same cell.
"""

from __future__ import annotations

import numpy as np

from fluxpilot.errors import check_count
from fluxpilot.kernels import streams as fr
from fluxpilot.kernels.streams import check_generator

__all__ = ["observe", "raw_readings"]


def observe(true_flux, footprint, *, background_ppm: float, sd_ppm: float,
            rng: np.random.Generator) -> np.ndarray:
    """Noisy observations ``c = b + k flux + e``, ``e ~ N(0, sd^2)``.

    Parameters
    ----------
    true_flux : array_like, shape (flights,)
        True source flux of each flight (mg m^-2 s^-1), >= 0; or one number for all.
    footprint : array_like, shape (flights,)
        Unit footprint of each flight's current cell (ppm per mg m^-2 s^-1), >= 0.
    background_ppm : float
        Background concentration (ppm).
    sd_ppm : float
        Observation noise sd (ppm), >= 0.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray, shape (flights,)
        Observed concentration (ppm).

    Raises
    ------
    ValueError
        Where the fluxes are shaped neither like the footprints nor as one number (a
        (flights, 1) footprint against (flights,) fluxes had broadcast to a (flights,
        flights) table of mismatched pairs), or a value is not finite or is negative.
    """
    k = np.asarray(footprint, dtype=float)
    flux = np.asarray(true_flux, dtype=float)
    if flux.ndim and flux.shape != k.shape:
        raise ValueError(f"`true_flux` must be shaped like `footprint` {k.shape} (one per "
                         f"flight) or be one number, got shape {flux.shape}")
    _check_inputs(flux, k, background_ppm, sd_ppm, "sd_ppm")
    mean = background_ppm + k * flux
    return mean + sd_ppm * fr.standard_normal(rng, mean.shape)


def raw_readings(true_flux: float, footprint, *, background_ppm: float, noise_sd_ppm: float,
                 samples: int, rng: np.random.Generator) -> np.ndarray:
    """Individual sensor readings at a sequence of locations, shape (locations, samples).

    Each reading is ``b + k flux + e`` with ``e ~ N(0, noise_sd^2)`` independent; the mean of
    one row is an observation with sd ``noise_sd / sqrt(samples)``. ``true_flux`` is one
    flux (mg m^-2 s^-1), ``footprint`` shaped (locations,) (ppm per mg m^-2 s^-1),
    ``samples`` an integer >= 1; a value outside these is a ValueError (TypeError for
    ``rng``), raised before any draw.
    """
    check_generator(rng)
    k = np.asarray(footprint, dtype=float)
    if k.ndim != 1:
        raise ValueError(f"`footprint` must be shaped (locations,), got shape {k.shape}")
    flux = np.asarray(true_flux, dtype=float)
    if flux.ndim:
        raise ValueError(f"`true_flux` must be one number (mg m^-2 s^-1), got shape "
                         f"{flux.shape}")
    samples = check_count(samples, "samples")
    _check_inputs(flux, k, background_ppm, noise_sd_ppm, "noise_sd_ppm")
    mean = background_ppm + k * float(flux)
    return mean[:, None] + noise_sd_ppm * rng.standard_normal((k.size, int(samples)))


def _check_inputs(flux: np.ndarray, k: np.ndarray, background_ppm, sd_ppm,
                  sd_name: str) -> None:
    """Finite, non-negative fluxes, footprints and noise sd, and a finite background: a NaN
    had come out as NaN readings and a negative footprint as readings below the background,
    without a word."""
    for name, a, lo in (("true_flux", flux, 0.0), ("footprint", k, 0.0),
                        (sd_name, np.asarray(sd_ppm, dtype=float), 0.0),
                        ("background_ppm", np.asarray(background_ppm, dtype=float), -np.inf)):
        if not np.all(np.isfinite(a) & (a >= lo)):
            what = "finite" if lo == -np.inf else "finite and >= 0"
            bad = a[~(np.isfinite(a) & (a >= lo))] if a.ndim else a
            raise ValueError(f"`{name}` must be {what}, got {float(bad.flat[0])!r}")
