"""The exact Bayesian posterior of a flight's flux, by quadrature: the referee of ES-MDA.

The prior is lognormal, ln(flux) ~ N(mu0, s0^2); the observations are independent Gaussians
``c_i ~ N(b + k_i flux, R_i)``, linear in the flux. The log-likelihood is therefore a quadratic
in the flux with two sufficient statistics, ``info = sum k_i^2 / R_i`` and ``score = sum k_i
(c_i - b) / R_i``, and the posterior of ln(flux) is a one-dimensional density evaluated on a
fine grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fluxpilot.errors import check_count

__all__ = ["FOOTPRINT_FLOOR", "ExactPosterior", "background_posterior", "crps_exact",
           "exact_posterior", "posterior_grids", "sufficient_statistics", "usable_footprint"]

# numpy >= 2.0 names it trapezoid; numpy 1.26, which the requirements allow, trapz
_trapezoid = getattr(np, "trapezoid", None) or np.trapz


FOOTPRINT_FLOOR = 1e-150
"""Footprints below this (ppm per mg m^-2 s^-1) enter the running sums as 0
(:func:`usable_footprint`): their square falls out of double precision's normal range (below
1e-308), so the score ``S`` would keep what the information ``I`` lost and ``ln(S / I)`` would
put a false data mode far beyond any flux (it made the whole posterior of a survey flight
NaN: 1 flight in 2,000 of an evaluation). What such a footprint says about any flux below
1e140 is below double precision."""


def usable_footprint(footprint) -> np.ndarray:
    """The footprints with those smaller than :data:`FOOTPRINT_FLOOR` in magnitude set to 0:
    what enters the running sums (a new array; ppm per mg m^-2 s^-1, any shape).

    Examples
    --------
    >>> usable_footprint([0.5, 1e-120, 1e-160]).tolist()
    [0.5, 1e-120, 0.0]
    """
    k = np.array(footprint, dtype=float)
    k[np.abs(k) < FOOTPRINT_FLOOR] = 0.0
    return k


def sufficient_statistics(obs_ppm, footprint, *, background_ppm: float, obs_var,
                          background_sd_ppm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The two numbers through which a flight's data enter the flux's posterior.

    With independent noise, ``info = sum k_i^2 / R_i`` and ``score = sum k_i (c_i - b) / R_i``
    (footprints below :data:`FOOTPRINT_FLOOR` count as 0).
    An unknown background ``b ~ N(b0, sb^2)``, integrated out, adds ``sb^2`` to every
    covariance between observations, ``Sigma = diag(R) + sb^2 1 1^T``; by Sherman-Morrison
    ``info = k^T Sigma^-1 k`` and ``score = k^T Sigma^-1 (c - b0)`` stay closed-form, so the
    exact posterior of the flux is as cheap as with a known background.

    Parameters
    ----------
    obs_ppm : array_like, shape (n_obs,)
        Observations (ppm).
    footprint : array_like, shape (n_obs,) or (n_obs, candidates)
        Unit footprints (ppm per mg m^-2 s^-1), of one source or of every candidate cell.
    background_ppm : float
        The background, or its prior mean ``b0`` (ppm).
    obs_var : float or array_like, shape (n_obs,)
        Noise variance of each observation (ppm^2).
    background_sd_ppm : float
        Prior sd of the background (ppm); 0: known.

    Returns
    -------
    info, score : float or ndarray, shape (candidates,)

    Examples
    --------
    A background uncertain by 20 ppm removes most of what two equally placed observations
    tell: their common level could be the background (known: info 0.00667):

    >>> info, score = sufficient_statistics([420.0, 420.0], [0.5, 0.5], background_ppm=400.0,
    ...                                     obs_var=75.0, background_sd_ppm=20.0)
    >>> round(float(info), 5), round(float(score), 3)
    (0.00057, 0.023)
    """
    if not math.isfinite(float(background_ppm)):
        raise ValueError(f"`background_ppm` must be a finite number, not {background_ppm!r}")
    if not (math.isfinite(float(background_sd_ppm)) and float(background_sd_ppm) >= 0):
        # a negative or nan sd had been taken silently for a known background
        raise ValueError("`background_sd_ppm` must be a finite number >= 0 (0: known), not "
                         f"{background_sd_ppm!r}")
    c = np.atleast_1d(np.asarray(obs_ppm, dtype=float))
    k = usable_footprint(footprint)
    if c.ndim != 1 or k.ndim > 2 or (k.ndim and k.shape[0] != c.size):
        # a reshape had taken 4 footprints of 2 observations as 2 candidates', and a
        # (candidates, observations) matrix scrambled
        raise ValueError(f"`footprint` must be shaped (n_obs,) or (n_obs, candidates) for "
                         f"`obs_ppm` of shape (n_obs,), got {k.shape} and {c.shape}")
    k = k.reshape(c.size, -1) if k.ndim else np.full((c.size, 1), float(k))
    R = np.broadcast_to(np.asarray(obs_var, dtype=float), c.shape)
    if not np.all((R > 0) & np.isfinite(R)):
        raise ValueError("`obs_var` must be finite and > 0 (ppm^2)")
    d = 1.0 / R[:, None]
    e = (c - float(background_ppm))[:, None]
    info = np.sum(d * k * k, axis=0)
    score = np.sum(d * k * e, axis=0)
    sb = float(background_sd_ppm)
    if sb > 0:
        # info - a^2 / (1/sb^2 + D) written as the weighted spread of k about its mean plus a
        # positive rest: the plain difference cancels, and came out below 0 (a flat footprint
        # under a background sd of 1e4 ppm) where it is >= 0 exactly
        a = np.sum(d * k, axis=0)
        total, p = float(np.sum(d)), 1.0 / sb**2
        de = float(np.sum(d * e))
        rest = p / (total * (p + total))
        dk = k - a / total
        info = np.sum(d * dk * dk, axis=0) + a * a * rest
        score = np.sum(d * dk * (e - de / total), axis=0) + a * de * rest
    if np.ndim(footprint) <= 1:
        return float(info[0]), float(score[0])
    return info, score


def background_posterior(obs_ppm, footprint, *, background_ppm: float, obs_var,
                         background_sd_ppm: float, flux_mean, flux_var):
    """Posterior mean and sd of an unknown background (ppm) given the flux's posterior moments.

    Given the flux ``phi``, ``b`` is Gaussian with precision ``1/sb^2 + sum 1/R_i`` and mean
    ``(b0/sb^2 + sum (c_i - k_i phi)/R_i) / precision``; its mean and variance over the
    flux's posterior follow from the flux's mean and variance.

    ``footprint`` (n_obs,) with ``flux_mean``, ``flux_var`` numbers gives two floats; one
    footprint per candidate source, shape (n_obs, candidates), with ``flux_mean``,
    ``flux_var`` shaped (candidates,) (each candidate's flux moments), gives two arrays
    shaped (candidates,): the background were the source at each.
    """
    c = np.atleast_1d(np.asarray(obs_ppm, dtype=float))
    k = np.asarray(footprint, dtype=float)
    k = np.broadcast_to(k, c.shape) if k.ndim <= 1 else k
    d = 1.0 / np.broadcast_to(np.asarray(obs_var, dtype=float), c.shape)
    sb = float(background_sd_ppm)
    prec = 1.0 / sb**2 + float(np.sum(d))
    a = (float(np.sum(d * k)) if k.ndim <= 1 else np.sum(d[:, None] * k, axis=0)) / prec
    mean = (background_ppm / sb**2 + float(np.sum(d * c))) / prec - a * flux_mean
    sd = np.sqrt(1.0 / prec + a * a * flux_var)
    if k.ndim <= 1:
        return float(mean), float(sd)
    return mean, sd


@dataclass(frozen=True)
class ExactPosterior:
    """Posterior of the flux on a fine grid of log-fluxes.

    Attributes
    ----------
    log_flux : ndarray, shape (n,)
        Grid of ln(flux), uniformly spaced.
    density : ndarray, shape (n,)
        Posterior density of ln(flux) on the grid (integrates to 1 over ``log_flux``).
    """

    log_flux: np.ndarray
    density: np.ndarray

    @property
    def flux(self) -> np.ndarray:
        """Grid of fluxes (mg m^-2 s^-1)."""
        return np.exp(self.log_flux)

    @property
    def flux_density(self) -> np.ndarray:
        """Posterior density of the flux itself (per mg m^-2 s^-1) on :attr:`flux`."""
        return self.density / self.flux

    def cdf(self) -> np.ndarray:
        """Cumulative distribution on the grid (trapezoidal), from 0 to 1."""
        h = np.diff(self.log_flux)
        c = np.concatenate([[0.0], np.cumsum(0.5 * h * (self.density[1:] + self.density[:-1]))])
        return c / c[-1]

    def quantile(self, q) -> np.ndarray:
        """Flux quantile(s) (mg m^-2 s^-1) for probabilities ``q``."""
        return np.exp(np.interp(q, self.cdf(), self.log_flux))

    @property
    def median(self) -> float:
        return float(self.quantile(0.5))

    def _expect(self, g) -> float:
        return float(_trapezoid(g * self.density, self.log_flux))

    @property
    def mean(self) -> float:
        """Posterior mean flux (mg m^-2 s^-1)."""
        return self._expect(np.exp(self.log_flux))

    @property
    def mean_log(self) -> float:
        return self._expect(self.log_flux)

    @property
    def sd_log(self) -> float:
        m = self.mean_log
        return math.sqrt(max(self._expect((self.log_flux - m) ** 2), 0.0))


def _log_likelihood(phi, info, score):
    # The likelihood is Gaussian in the flux, so it needs only two sufficient statistics:
    # -1/2 sum (c_i - b - k_i phi)^2 / R_i = -1/2 info (phi - score/info)^2 + const. Written
    # about its peak: -1/2 info phi^2 + score phi loses a nat to round-off once info phi^2
    # passes 1e15 (16 readings of a true 1e8), where the posterior is far narrower than that.
    # A peak at or below 0 (readings below the background) is off the flux's support: there
    # its constant 1/2 score^2 / info (5e15 nats for score -1e11, info 1e6) would round the
    # flux's own few nats away, so such a likelihood is written as -1/2 info phi^2 + score
    # phi, two terms <= 0 that cannot cancel (the constant differs, per flight, and cancels
    # in the normalised posterior).
    # info = 0 (no footprint) means score = 0: a flat likelihood, peak 0.
    info = np.asarray(info, dtype=float)
    score = np.asarray(score, dtype=float)
    peak = np.divide(score, info, out=np.zeros(np.broadcast(info, score).shape),
                     where=info > 0)
    with np.errstate(over="ignore", invalid="ignore"):   # the branch not taken may overflow
        return np.where(peak > 0, -0.5 * info * (phi - peak) ** 2,
                        -0.5 * info * phi**2 + score * phi)


def _log_posterior(u, info, score, mu0, s0):
    return -0.5 * ((u - mu0) / s0) ** 2 + _log_likelihood(np.exp(u), info, score)


def exact_posterior(obs_ppm, footprint, *, background_ppm: float, obs_var, prior_median: float,
                    prior_geometric_sd: float, points: int = 4001,
                    background_sd_ppm: float = 0.0) -> ExactPosterior:
    """Exact Bayesian posterior of one flight's flux by quadrature.

    Prior ln(flux) ~ N(ln median, ln(gsd)^2); likelihood of independent Gaussian observations
    ``c_i ~ N(b + k_i flux, R_i)``. The log-posterior is evaluated on a coarse grid over the
    prior's +-12 sd (widened to reach the likelihood's peak, ln(flux) +- 3 around the maximum
    likelihood flux, when the data lie beyond it), then on ``points`` nodes over the region
    within 50 nats of its maximum.

    Parameters
    ----------
    obs_ppm, footprint : array_like, shape (n_obs,)
        Observations (ppm) and unit footprints of their cells (ppm per mg m^-2 s^-1).
    background_ppm : float
        The background (ppm), or its prior mean where ``background_sd_ppm > 0``.
    obs_var : float or array_like, shape (n_obs,)
        Error variance of each observation (ppm^2).
    prior_median, prior_geometric_sd : float
        Lognormal prior (mg m^-2 s^-1).
    points : int
        Nodes of the final grid of ln(flux).
    background_sd_ppm : float
        Prior sd of an uncertain background (ppm), integrated out in closed form
        (:func:`sufficient_statistics`); 0: known.

    Examples
    --------
    With no informative observation (zero footprint) the posterior is the prior:

    >>> p = exact_posterior([400.0], [0.0], background_ppm=400.0, obs_var=75.0,
    ...                     prior_median=100.0, prior_geometric_sd=3.0)
    >>> round(p.median, 3), round(p.sd_log, 4)
    (100.0, 1.0986)
    """
    c = np.atleast_1d(np.asarray(obs_ppm, dtype=float))
    if c.ndim != 1:
        raise ValueError(f"`obs_ppm` must be one flight's observations, shape (n,), not "
                         f"{c.shape}")
    try:
        k = np.broadcast_to(np.asarray(footprint, dtype=float), c.shape)
        R = np.broadcast_to(np.asarray(obs_var, dtype=float), c.shape)
    except ValueError:
        raise ValueError(f"`footprint` and `obs_var` must be numbers or of the shape of "
                         f"`obs_ppm`, {c.shape}") from None
    # the checks Prior and the ES-MDA make: a geometric sd of 1 or less is no prior (nan, or
    # a wrong posterior at 0.5), a negative footprint no plume
    if not (math.isfinite(prior_median) and prior_median > 0):
        raise ValueError(f"`prior_median` must be a finite number > 0, not {prior_median!r}")
    if not (math.isfinite(prior_geometric_sd) and prior_geometric_sd > 1):
        raise ValueError(f"`prior_geometric_sd` must be a finite number > 1, not "
                         f"{prior_geometric_sd!r}")
    points = check_count(points, "points", 2)
    mu0 = math.log(prior_median)
    s0 = math.log(prior_geometric_sd)
    if c.size == 0:
        raise ValueError("no observations: `obs_ppm` is empty")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(k))):
        raise ValueError("`obs_ppm` and `footprint` must be finite")
    if np.any(k < 0):
        raise ValueError("`footprint` must be >= 0 (ppm per mg m^-2 s^-1): a negative one is "
                         "no plume")
    if not (np.all(np.isfinite(R)) and np.all(R > 0)):
        raise ValueError("`obs_var` must be finite and > 0")
    info, score = sufficient_statistics(c, k, background_ppm=background_ppm, obs_var=R,
                                        background_sd_ppm=background_sd_ppm)
    lo, hi = mu0 - 12 * s0, mu0 + 12 * s0
    if info > 0 and score > 0:  # data far from the prior: cover the likelihood's peak too
        u_mle = math.log(score / info)
        lo, hi = min(lo, u_mle - 3.0), max(hi, u_mle + 3.0)
    lo = min(lo, float(_low_end(info, score, mu0, s0)))
    grid = np.linspace(lo, hi, 40001)
    for passes in range(_MAX_PASSES):
        lp = _log_posterior(grid, info, score, mu0, s0)
        # >= keeps the maximum itself even when lp.max() - 50 rounds to lp.max() (|lp| ~ 1e192)
        keep = np.flatnonzero(lp >= lp.max() - 50.0)
        step = grid[1] - grid[0]
        # done once the region holds an eighth of the nodes: a posterior far sharper than
        # the first grid's step (sd of ln flux below 1e-5) needs more than one refinement
        if passes > 0 and (keep.size >= grid.size // 8
                           or step <= 64 * np.spacing(np.abs(grid).max())):
            break
        lo = grid[max(keep[0] - 1, 0)] - step
        hi = grid[min(keep[-1] + 1, grid.size - 1)] + step
        grid = np.linspace(lo, hi, int(points))
    dens = np.exp(lp - lp.max())
    dens /= _trapezoid(dens, grid)
    return ExactPosterior(grid, dens)


_MAX_PASSES = 12   # refinements of a grid; each narrows it at least 8-fold (or stops)


def _low_end(info, score, mu0: float, s0: float):
    """A low end for the grid of ln flux when the data pull the posterior below the prior
    (a negative score, or much information): the mode solves ``mu0 - u = s0^2 (-S e^u + I
    e^{2u})``, which lies above ``mu0 - ln(1 + A) - 5`` with A that right side at ``u = mu0``
    (the rule of the pair posterior's outer integral). Elementwise over arrays of sums."""
    A = s0 * s0 * (-np.asarray(score) * math.exp(mu0)
                   + np.asarray(info) * math.exp(min(2.0 * mu0, 709.0)))
    return mu0 - np.log1p(np.maximum(A, 0.0)) - 5.0


def _log_post_batch(u, info, score, mu0, s0):
    # u: (F, n); info, score: (F, 1)
    with np.errstate(over="ignore", invalid="ignore"):
        phi = np.exp(np.minimum(u, 700.0))
        lp = -0.5 * ((u - mu0) / s0) ** 2 + _log_likelihood(phi, info, score)
    return np.where(np.isfinite(lp), lp, -np.inf)


def posterior_grids(info, score, *, prior_log_mean: float, prior_log_sd: float,
                    points: int = 801, coarse: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Exact posteriors of many flights at once, each on its own grid of ln(flux).

    The data of a flight enter only through its two sufficient statistics (module notes), so
    a batch of flights is two arrays. Each flight's log-posterior is evaluated on a coarse
    grid over the prior's +-12 sd, widened to reach the likelihood's peak, then on a second
    coarse grid over the region within 40 nats of its maximum that the first found, then on
    ``points`` nodes over that region as the second places it (which also covers both modes
    of a bimodal posterior, where a prior far below and data far above compete).

    Parameters
    ----------
    info, score : array_like, shape (flights,)
        ``sum k_i^2 / R_i`` ((ppm per mg m^-2 s^-1)^2 / ppm^2) and ``sum k_i (c_i - b) / R_i``.
    prior_log_mean, prior_log_sd : float
        The lognormal prior of the flux, in ln(mg m^-2 s^-1).
    points : int
        Nodes of each flight's final grid.
    coarse : int
        Nodes of each coarse pass.

    Returns
    -------
    log_flux, density : ndarray, shape (flights, points)
        The grids and the posterior density per unit ln(flux) on them (each integrates to 1).
    """
    info = np.asarray(info, dtype=float).reshape(-1, 1)
    score = np.asarray(score, dtype=float).reshape(-1, 1)
    if not (np.all(np.isfinite(info)) and np.all(np.isfinite(score)) and np.all(info >= 0)):
        raise ValueError("`info` must be finite and >= 0, `score` finite")
    if np.any((info == 0) & (score != 0)):
        raise ValueError("a `score` without `info`: both are sums over the same footprints "
                         "(k (c - b) / R and k^2 / R), so info = 0 means score = 0")
    points, coarse = check_count(points, "points", 2), check_count(coarse, "coarse", 2)
    mu0, s0 = float(prior_log_mean), float(prior_log_sd)
    lo = np.full(info.shape, mu0 - 12 * s0)
    hi = np.full(info.shape, mu0 + 12 * s0)
    with np.errstate(divide="ignore", invalid="ignore"):
        u_mle = np.where((info > 0) & (score > 0), np.log(score / info), np.nan)
    far = np.isfinite(u_mle)
    lo = np.minimum(lo, _low_end(info, score, mu0, s0))     # no loop over flights
    lo = np.where(far, np.minimum(lo, u_mle - 3.0), lo)
    hi = np.where(far, np.maximum(hi, u_mle + 3.0), hi)
    t = np.linspace(0.0, 1.0, coarse)[None, :]
    # coarse passes: the first over the prior's range finds the 40-nat region to within a
    # step (0.05 in ln flux), the second within a step of that; one pass alone left a sharp
    # posterior (sd below a thousandth) a few nodes on 801 and its CRPS biased upward. A
    # flight whose region still held fewer than an eighth of the second's nodes (sd of ln
    # flux below about 1e-4) gets more passes, until it does
    need = np.ones(info.shape, dtype=bool)
    for passes in range(_MAX_PASSES):
        grid = lo + (hi - lo) * t
        lp = _log_post_batch(grid, info, score, mu0, s0)
        keep = lp >= lp.max(axis=1, keepdims=True) - 40.0
        step = (hi - lo) / (coarse - 1)
        first = np.argmax(keep, axis=1)[:, None]
        last = coarse - 1 - np.argmax(keep[:, ::-1], axis=1)[:, None]
        lo = np.where(need, np.take_along_axis(grid, first, axis=1) - step, lo)
        hi = np.where(need, np.take_along_axis(grid, last, axis=1) + step, hi)
        if passes >= 1:
            need &= ((keep.sum(axis=1, keepdims=True) < coarse // 8)
                     & (step > 64 * np.spacing(np.abs(grid).max(axis=1, keepdims=True))))
            if not need.any():
                break
    a, b = lo, hi
    u = a + (b - a) * np.linspace(0.0, 1.0, int(points))[None, :]
    lp = _log_post_batch(u, info, score, mu0, s0)
    dens = np.exp(lp - lp.max(axis=1, keepdims=True))
    dens /= _trapezoid(dens, u, axis=1)[:, None]
    return u, dens


def crps_exact(info, score, truth, *, prior_log_mean: float, prior_log_sd: float,
               points: int = 3201, chunk: int = 512) -> np.ndarray:
    """CRPS (mg m^-2 s^-1) of each flight's exact posterior of the flux against the truth.

    ``CRPS = int (F(x) - 1{x >= y})^2 dx`` over the flux ``x``, by the trapezoidal rule on the
    grids of :func:`posterior_grids`, split at the truth ``y`` (the integrand jumps there;
    across the jump the rule would be first order), the grid's edges 40 nats below the
    maximum where the tails contribute nothing measurable. The rule is second order and
    biased high: against the lognormal closed form of an uninformed flight, at truths from 1
    to 1e5, relative errors are at most 2e-5 (prior geometric sd 3), 4e-5 (10) and 3e-4
    (1000) at the default 3,201 points, a sixteenth of those at 801, which had scored
    flights under wide priors 0.5 % high; about 1e-5 on an informed flight. Done in chunks
    of ``chunk`` flights.

    Parameters
    ----------
    info, score : array_like, shape (flights,)
        Each flight's sufficient statistics (:func:`posterior_grids`).
    truth : float or array_like, shape (flights,)
        True flux (mg m^-2 s^-1).
    prior_log_mean, prior_log_sd : float
        The lognormal prior of the flux, in ln(mg m^-2 s^-1).
    points : int
        Nodes of each flight's grid (above).
    chunk : int
        Flights evaluated together (memory: about 10 arrays of ``chunk x points`` floats).

    Returns
    -------
    ndarray, shape (flights,)
    """
    info = np.asarray(info, dtype=float).ravel()
    score = np.asarray(score, dtype=float).ravel()
    y = np.broadcast_to(np.asarray(truth, dtype=float), info.shape)
    out = np.empty(info.size)
    for s in range(0, info.size, chunk):
        sl = slice(s, s + chunk)
        u, dens = posterior_grids(info[sl], score[sl], prior_log_mean=prior_log_mean,
                                  prior_log_sd=prior_log_sd, points=points)
        h = np.diff(u, axis=1)
        cdf = np.concatenate([np.zeros((u.shape[0], 1)),
                              np.cumsum(0.5 * h * (dens[:, 1:] + dens[:, :-1]), axis=1)], axis=1)
        cdf /= cdf[:, -1:]
        x = np.exp(u)
        out[sl] = _split_crps(x, cdf, y[sl])
    return out


def _split_crps(x: np.ndarray, cdf: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``int F^2 dx`` below ``y`` plus ``int (1 - F)^2 dx`` above, each by the trapezoidal rule
    with ``y`` itself a node; rows are flights, ``x`` increasing."""
    F, n = x.shape
    j = np.clip(np.array([np.searchsorted(x[f], y[f]) for f in range(F)]), 1, n - 1)
    r = np.arange(F)
    x0, x1, c0, c1 = x[r, j - 1], x[r, j], cdf[r, j - 1], cdf[r, j]
    yy = np.clip(y, x[:, 0], x[:, -1])
    cy = c0 + (c1 - c0) * (yy - x0) / np.where(x1 > x0, x1 - x0, 1.0)
    h = np.diff(x, axis=1)
    low = np.concatenate([np.zeros((F, 1)), np.cumsum(0.5 * h * (cdf[:, 1:] ** 2
                                                                  + cdf[:, :-1] ** 2), axis=1)],
                         axis=1)
    up = 1.0 - cdf
    high = np.concatenate([np.zeros((F, 1)), np.cumsum(0.5 * h * (up[:, 1:] ** 2
                                                                   + up[:, :-1] ** 2), axis=1)],
                          axis=1)
    below = low[r, j - 1] + 0.5 * (yy - x0) * (c0 ** 2 + cy ** 2)
    above = 0.5 * (x1 - yy) * ((1 - cy) ** 2 + (1 - c1) ** 2) + (high[:, -1] - high[r, j])
    # the truth outside the grid: all the mass on one side of it
    return below + above + np.maximum(x[:, 0] - y, 0.0) + np.maximum(y - x[:, -1], 0.0)
