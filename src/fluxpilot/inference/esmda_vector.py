"""ES-MDA on a parameter vector: the log fluxes of several sources, and their positions.

Design note. The state of each flight is an ensemble of parameter vectors shaped
(flights, members, P); the forward model stays outside the method: a callable the caller
passes maps the ensemble to each member's predicted observation (ppm, background included),
shaped (flights, members). One scalar observation per flight is assimilated by ES-MDA
(Emerick & Reynolds 2013) with ``N_a`` iterations of inflation ``alpha``::

    y_m  = h(theta_m)                                    # the caller's forward model
    K    = cov(theta, y) / (var(y) + a R)                # (P,): members' moments, ddof 0
    theta_m <- theta_m + K (c + sqrt(a R) z_m - y_m),    z_m ~ N(0, 1) fresh per iteration

with the restricted steps of :mod:`fluxpilot.inference.esmda` generalised to a vector: an
iteration that would move some component ``p`` of the members' mean by more than
``step_limit[p]`` gets the inflation that moves the largest of them, relative to its limit, by
exactly its limit, ``a = (max_p |cov(theta_p, y) (c - mean y)| / step_limit[p] - var y) / R``,
and iterations go on until ``sum 1/a`` reaches ``iterations / alpha``. With one component
and ``h = b + k exp(theta)`` this is :func:`~fluxpilot.inference.esmda.esmda_update` itself,
drawn from the same per-flight streams (tested to 1e-10).

Two forward models are provided as thin wrappers: :func:`esmda_known_cells` (the log fluxes of
``K`` sources at known cells, ``y = b + sum_k k_k exp(u_k)``) and :func:`esmda_sources`
(log flux and position ``(x, y)`` in metres per source, through a footprint callable the caller
passes: positions -> footprint at this observation's receptor).

Notation: the public API says ``params``, ``obs_ppm``, ``obs_var``; inside, ``theta``, ``c``,
``R`` as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from fluxpilot.inference.esmda import (MAX_STEPS, STEP_LIMIT,  # the scalar update's defaults
                                       check_data, iteration_settings)
from fluxpilot.kernels import streams as fr

__all__ = ["VectorAnalysis", "esmda_known_cells", "esmda_sources", "esmda_vector_update"]


@dataclass(frozen=True)
class VectorAnalysis:
    """Result of one assimilation step of a parameter-vector ensemble.

    Attributes
    ----------
    params : ndarray, shape (flights, members, P)
        The updated ensemble.
    mean, sd : ndarray, shape (flights, P)
        Members' mean and ddof-0 standard deviation of each component.
    steps : ndarray of int, shape (flights,)
        Iterations each flight took: the planned number, or more where steps were restricted.
    """

    params: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    steps: np.ndarray


def _flights(name, value, flights):
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        return np.full(flights, float(a))
    if a.shape != (flights,):
        raise ValueError(f"`{name}` must be a scalar or shaped (flights,) = ({flights},), got "
                         f"shape {a.shape}")
    return a


class _Normals:
    """Each flight's stream of standard normals, M per iteration, as the compiled
    :func:`~fluxpilot.inference.esmda.esmda_update` draws them (one seed per flight)."""

    def __init__(self, rng, flights, members, iterations):
        self.seeds = fr.draw_seeds(rng, flights)
        self.members = members
        self.table = fr.normals_for_seeds(self.seeds, iterations * members)

    def at(self, steps):
        """Normals of each flight's iteration ``steps[f]``, shape (flights, members)."""
        M = self.members
        need = (int(steps.max()) + 1) * M
        if need > self.table.shape[1]:                 # a stream's first draws never change
            self.table = fr.normals_for_seeds(self.seeds, max(need, 2 * self.table.shape[1]))
        cols = steps[:, None] * M + np.arange(M)[None, :]
        return np.take_along_axis(self.table, cols, axis=1)


def esmda_vector_update(params, predict: Callable[[np.ndarray], np.ndarray], obs_ppm, *,
                        obs_var, iterations: int = 4, alpha: float | None = None,
                        rng: np.random.Generator, step_limit=STEP_LIMIT,
                        max_steps: int = MAX_STEPS, bounds=None) -> VectorAnalysis:
    """Assimilate one scalar observation per flight into a parameter-vector ensemble.

    Parameters
    ----------
    params : array_like, shape (flights, members, P)
        Prior ensemble. Not modified.
    predict : callable
        ``predict(theta)`` with ``theta`` shaped (flights, members, P) returns the predicted
        observation (ppm, background included) of every member, shape (flights, members).
    obs_ppm : array_like, shape (flights,)
        The observation (ppm).
    obs_var : float or array_like, shape (flights,)
        Its error variance R (ppm^2), > 0.
    iterations : int
        Planned ES-MDA iterations N_a (>= 1).
    alpha : float, optional
        Inflation of a full iteration; defaults to ``iterations``.
    rng : numpy.random.Generator
        One 64-bit stream seed per flight is drawn from it.
    step_limit : float or array_like, shape (P,)
        Largest move of each component of the members' mean per iteration (module notes);
        ``np.inf`` leaves a component unrestricted, 0 (scalar) turns the restriction off.
    max_steps : int
        Most iterations one observation may take (>= ``iterations``).
    bounds : array_like, shape (P, 2), optional
        Clip each component to ``[lo, hi]`` after every iteration (e.g. positions to the site).

    Returns
    -------
    VectorAnalysis

    Examples
    --------
    One source at a known cell (footprint 0.8), as :func:`~fluxpilot.inference.esmda.esmda_update`:

    >>> rng = np.random.default_rng(1)
    >>> u = np.log(100.0) + np.log(3.0) * rng.standard_normal((2, 100, 1))
    >>> a = esmda_vector_update(u, lambda t: 400.0 + 0.8 * np.exp(t[..., 0]), [600.0, 600.0],
    ...                         obs_var=75.0, rng=rng)
    >>> bool(np.all(np.abs(np.exp(a.mean[:, 0]) - 250.0) < 25.0))
    True
    """
    theta = np.array(params, dtype=float, copy=True)  # paper notation from here on
    if theta.ndim != 3 or theta.shape[1] < 2:
        raise ValueError("`params` must be shaped (flights, members, P) with members >= 2, got "
                         f"shape {theta.shape}")
    F, M, P = theta.shape
    c = _flights("obs_ppm", obs_ppm, F)
    R = _flights("obs_var", obs_var, F)
    check_data(c, R)
    iterations, alpha, max_steps = iteration_settings(iterations, alpha, max_steps)
    lim = np.asarray(step_limit, dtype=float)
    if lim.ndim > 1 or lim.size not in (1, P):
        raise ValueError(f"`step_limit` must be a number or shaped (P,) = ({P},), got shape "
                         f"{lim.shape}")
    lim = np.broadcast_to(lim.reshape(-1), (P,))
    if np.any(~(lim >= 0)):
        raise ValueError(f"`step_limit` must be >= 0, got {step_limit!r}")
    restrict = bool(np.any(lim > 0))
    lim = np.where(lim > 0, lim, np.inf)
    if bounds is not None:
        bounds = np.asarray(bounds, dtype=float)
        if bounds.shape != (P, 2) or np.any(~(bounds[:, 0] <= bounds[:, 1])):
            raise ValueError(f"`bounds` must be shaped (P, 2) = ({P}, 2) with lo <= hi, got "
                             f"{bounds.tolist()!r}")
    z = _Normals(rng, F, M, iterations)
    budget = iterations / alpha
    used = np.zeros(F)
    steps = np.zeros(F, dtype=np.int64)
    active = budget - used > 1e-9
    while active.any():
        y = np.asarray(predict(theta), dtype=float)
        if y.shape != (F, M):
            raise ValueError(f"`predict` must return shape (flights, members) = {(F, M)}, got "
                             f"{y.shape}")
        if not np.all(np.isfinite(y)):   # a NaN footprint or background would pass into theta
            raise ValueError("`predict` returned values that are not finite (a footprint or "
                             "background that is not finite, or an overflowing flux)")
        dt = theta - theta.mean(axis=1, keepdims=True)
        dy = y - y.mean(axis=1, keepdims=True)
        cov = np.einsum("fmp,fm->fp", dt, dy) / M            # cov(theta, y): (F, P)
        var_y = (dy * dy).mean(axis=1)
        left = np.where(active, budget - used, 1.0)
        full = left > 1.0 / alpha - 1e-12
        a = np.where(full, alpha, 1.0 / left)
        if restrict:
            move = np.max(np.abs(cov * (c - y.mean(axis=1))[:, None]) / lim, axis=1)
            need = (move - var_y) / R
            a = np.where(need > a, need, a)
        last = steps == max_steps - 1
        a = np.where(last, np.where(left > 1.0 / alpha + 1e-12, 1.0 / left,
                                    np.where(full, alpha, 1.0 / left)), a)
        gain = cov / (var_y + a * R)[:, None]                # (F, P)
        innov = c[:, None] + np.sqrt(a * R)[:, None] * z.at(steps) - y
        step = gain[:, None, :] * innov[:, :, None]
        theta = np.where(active[:, None, None], theta + step, theta)
        if bounds is not None:
            theta = np.clip(theta, bounds[:, 0], bounds[:, 1])
        used = np.where(active, used + 1.0 / a, used)
        steps += active
        active = budget - used > 1e-9
    return VectorAnalysis(theta, theta.mean(axis=1), theta.std(axis=1), steps)


def esmda_known_cells(log_flux, obs_ppm, footprint, *, background_ppm: float, obs_var,
                      iterations: int = 4, alpha: float | None = None,
                      rng: np.random.Generator, step_limit: float = STEP_LIMIT,
                      max_steps: int = MAX_STEPS) -> VectorAnalysis:
    """ES-MDA update of the log fluxes of ``K`` sources at known cells.

    The forward model is ``y = b + sum_k k_k exp(u_k)``.

    Parameters
    ----------
    log_flux : array_like, shape (flights, members, K)
        Ensemble of ln(flux / (mg m^-2 s^-1)) per source.
    footprint : array_like, shape (flights, K)
        Each source's footprint at this observation's receptor (ppm per mg m^-2 s^-1).
    obs_ppm, background_ppm, obs_var, iterations, alpha, rng, step_limit, max_steps
        As in :func:`esmda_vector_update` (``step_limit`` applies to every log flux).

    Returns
    -------
    VectorAnalysis
    """
    u = np.asarray(log_flux, dtype=float)
    k = np.asarray(footprint, dtype=float)
    if u.ndim != 3 or k.shape != (u.shape[0], u.shape[2]):
        raise ValueError(f"`footprint` must be shaped (flights, K) = {(u.shape[0], u.shape[-1])} "
                         f"for `log_flux` {u.shape}, got {k.shape}")
    b = float(background_ppm)
    check_data(footprint=k, background_ppm=b)   # the observations: in the update
    return esmda_vector_update(u, lambda t: b + np.einsum("fk,fmk->fm", k, np.exp(t)), obs_ppm,
                               obs_var=obs_var, iterations=iterations, alpha=alpha, rng=rng,
                               step_limit=step_limit, max_steps=max_steps)


def esmda_sources(params, obs_ppm, footprint_at: Callable[[np.ndarray], np.ndarray], *,
                  background_ppm: float, obs_var, iterations: int = 4,
                  alpha: float | None = None, rng: np.random.Generator,
                  step_limit: float = STEP_LIMIT, position_step_m: float = np.inf,
                  max_steps: int = MAX_STEPS, bounds_m=None) -> VectorAnalysis:
    """ES-MDA update of ``K`` sources' log fluxes and positions (continuous parameters).

    Parameters
    ----------
    params : array_like, shape (flights, members, K, 3)
        Per source ``(ln flux, x_m, y_m)``: log flux (mg m^-2 s^-1) and position (m).
    footprint_at : callable
        ``footprint_at(xy)`` with ``xy`` shaped (flights, members, K, 2) (metres) returns each
        member's sources' footprints at this observation's receptor, shape
        (flights, members, K), ppm per mg m^-2 s^-1 (the plume, kept outside the method).
    step_limit, position_step_m : float
        Largest move per iteration of a log-flux component and of a position component (m)
        of the members' mean (module notes).
    bounds_m : array_like, shape (2, 2), optional
        ``[[x_lo, x_hi], [y_lo, y_hi]]``: positions are clipped to the site after every
        iteration.
    obs_ppm, background_ppm, obs_var, iterations, alpha, rng, max_steps
        As in :func:`esmda_vector_update`.

    Returns
    -------
    VectorAnalysis
        ``params`` shaped (flights, members, 3K) (source-major: ln flux, x, y of source 0,
        then source 1, ...); reshape to (flights, members, K, 3).
    """
    th = np.asarray(params, dtype=float)
    if th.ndim != 4 or th.shape[-1] != 3:
        raise ValueError(f"`params` must be shaped (flights, members, K, 3), got {th.shape}")
    F, M, K, _ = th.shape
    b = float(background_ppm)

    def predict(t):
        t = t.reshape(F, M, K, 3)
        k = np.asarray(footprint_at(t[..., 1:]), dtype=float)
        if k.shape != (F, M, K):
            raise ValueError(f"`footprint_at` must return shape (flights, members, K) = "
                             f"{(F, M, K)}, got {k.shape}")
        return b + np.sum(k * np.exp(t[..., 0]), axis=-1)

    lim = np.tile([float(step_limit), float(position_step_m), float(position_step_m)], K)
    bounds = None
    if bounds_m is not None:
        bm = np.asarray(bounds_m, dtype=float)
        if bm.shape != (2, 2):
            raise ValueError(f"`bounds_m` must be [[x_lo, x_hi], [y_lo, y_hi]], got {bm.tolist()}")
        bounds = np.tile(np.vstack([[-np.inf, np.inf], bm]), (K, 1))
    return esmda_vector_update(th.reshape(F, M, 3 * K), predict, obs_ppm, obs_var=obs_var,
                               iterations=iterations, alpha=alpha, rng=rng, step_limit=lim,
                               max_steps=max_steps, bounds=bounds)
