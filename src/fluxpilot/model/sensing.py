"""Synthetic observations: what the drone's sensor reports at a cell.

One *observation* is the mean of ``samples_per_observation`` sensor readings taken while the
drone hovers at one cell (12 readings at 0.1 Hz in the paper), so its noise sd is
``noise_sd / sqrt(samples)`` (30 / sqrt(12) ppm). Noise is fresh for every observation time,
also when the drone hovers in the same cell.
"""

from __future__ import annotations

import numpy as np

from fluxpilot.kernels import streams as fr

__all__ = ["observe", "raw_readings"]


def observe(true_flux, footprint, *, background_ppm: float, sd_ppm: float,
            rng: np.random.Generator) -> np.ndarray:
    """Noisy observations ``c = b + k flux + e``, ``e ~ N(0, sd^2)``.

    Parameters
    ----------
    true_flux : array_like, shape (flights,)
        True source flux of each flight (mg m^-2 s^-1).
    footprint : array_like, shape (flights,)
        Unit footprint of each flight's current cell (ppm per mg m^-2 s^-1).
    background_ppm : float
        Background concentration (ppm).
    sd_ppm : float
        Observation noise sd (ppm).
    rng : numpy.random.Generator

    Returns
    -------
    ndarray, shape (flights,)
        Observed concentration (ppm).
    """
    mean = background_ppm + np.asarray(footprint, dtype=float) * np.asarray(true_flux, dtype=float)
    return mean + sd_ppm * fr.standard_normal(rng, mean.shape)


def raw_readings(true_flux: float, footprint, *, background_ppm: float, noise_sd_ppm: float,
                 samples: int, rng: np.random.Generator) -> np.ndarray:
    """Individual sensor readings at a sequence of locations, shape (locations, samples).

    Each reading is ``b + k flux + e`` with ``e ~ N(0, noise_sd^2)`` independent; the mean of
    one row is an observation with sd ``noise_sd / sqrt(samples)``.
    """
    k = np.asarray(footprint, dtype=float)
    mean = background_ppm + k * float(true_flux)
    return mean[:, None] + noise_sd_ppm * rng.standard_normal((k.size, int(samples)))
