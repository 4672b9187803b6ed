"""The flux marginal of the exact (location, flux) posterior: its CDF, quantiles and CRPS.

The marginal is a mixture over the candidate cells, ``p(phi) = sum_c p_c p(phi | c)``, each
component the posterior of one cell's flux, ``p(u | c) ~ N(u; mu0, s0^2) exp(S_c e^u -
I_c e^{2u} / 2)`` in ``u = ln phi`` (:mod:`fluxpilot.inference.location`). Each component is
tabulated on its own grid of ``NODES`` points over its mean +- 10 sd of ``u`` (from the
location posterior's conditional moments), where it is smooth and its tails beyond hold
nothing measurable; its CDF follows by the trapezoidal rule. Then

* :func:`flux_cdf` at a value is ``sum_c p_c F_c(ln y)``, exact to the tables' accuracy;
* :func:`flux_quantiles` solve ``F(u) = q`` by bisection in ``u``;
* :func:`crps_flux` estimates the CRPS by ``samples`` draws from the marginal (a cell by
  ``p_c``, then ``u`` by inverse CDF on its table) with the unbiased ("fair") ensemble
  estimator ``mean|X - y| - sum_ij |X_i - X_j| / (2 S (S - 1))``: per flight it carries a
  Monte-Carlo error of a few per cent, which averages out over the flights of an
  evaluation, and it costs what one CRPS of an ensemble does.

These are the fast forms that evaluation calls after every observation of thousands of
flights; :mod:`fluxpilot.inference.location` integrates the same marginal exactly
(``flux_cdf``, ``flux_quantiles``, ``crps_location``, about ten times slower), the referee a
test holds these to.

Candidates with ``p_c`` below 1e-8 are left out (the CDF moves by less than 1e-6 for a
hundred of them). The tables' CDF carries an Euler-Maclaurin end correction at the nodes and
is the cubic through them (their densities as slopes) in between. For the prior alone the
0.001 and 0.999 quantiles are within 2.2e-4 relative of the closed form and the CDF within
5e-6; on random flights of 1-200 candidates and adversarial sums, quantiles from 0.001 to
0.999 were within 1e-3 relative of brute-force quadrature and the CDF within 2e-5 (2026-12-14;
the integral of the piecewise-linear density used before was 10 times further off). A
component's table spans its mean +- 10 sd: a far lower tail that follows the prior (a weak
footprint reading many noise sds) is cut, 5e-4 of CDF with the data's flux 3 prior sds above
the median at 5 noise sds, 4.7e-3 at 6 sds and 7 noise sds (:mod:`fluxpilot.inference.location`'s
exact forms span the same range). Known to fail (review of 2026-12-15, not fixed): a
component with both a prior-shaped bump and a data peak 5-8 prior sds above the median at
about as many noise sds has an sd of about 2.4 and a peak 1/z wide, which 129 nodes over
+-10 sd (a step of 0.37) do not resolve; its node CDF then goes non-monotone (the public CDF
by up to 8.4e-5), its quantiles off by up to 180% (the 0.75 quantile at 6 sds, 6 noise sds)
and the CRPS by draws biased by +4%. Tables built from the component's modes and widths
would resolve it. Such data fluxes are 250-6,500 times the prior median.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from fluxpilot.kernels import streams as fr

__all__ = ["NODES", "crps_flux", "flux_cdf", "flux_quantiles"]

NODES = 129
"""Nodes of each candidate's table."""
_SPAN = 10.0          # sds either side of a component's mean in u
_TINY = 1e-8


@njit(inline="always")
def _table(I, S, mu0, s0, m, sd, grid, dens, cdf):
    """Fill ``grid`` (ln flux), the normalised density ``dens`` per unit ln flux and its
    ``cdf`` (the integral of the piecewise-linear density) of one component."""
    n = grid.shape[0]
    lo = m - _SPAN * sd
    hi = m + _SPAN * sd
    step = (hi - lo) / (n - 1)
    lmax = -np.inf
    for i in range(n):
        u = lo + i * step
        grid[i] = u
        e = math.exp(min(u, 700.0))
        lg = -0.5 * ((u - mu0) / s0) ** 2 + S * e - 0.5 * I * e * e
        dens[i] = lg
        if lg > lmax:
            lmax = lg
    for i in range(n):
        dens[i] = math.exp(dens[i] - lmax)
    cdf[0] = 0.0
    for i in range(1, n):
        cdf[i] = cdf[i - 1] + 0.5 * step * (dens[i - 1] + dens[i])
    # Euler-Maclaurin: the cumulative trapezoid is off by step^2/12 (f'(u) - f'(u_0)); taking
    # it off leaves an O(step^4) error (1e-4 in a tail quantile becomes 1e-7)
    d0 = (dens[1] - dens[0]) / step
    for i in range(1, n):
        di = ((dens[min(i + 1, n - 1)] - dens[i - 1]) / (2.0 * step) if i < n - 1
              else (dens[n - 1] - dens[n - 2]) / step)
        cdf[i] -= step * step / 12.0 * (di - d0)
    total = cdf[n - 1]
    for i in range(n):
        cdf[i] /= total
        dens[i] /= total


@njit(inline="always")
def _hermite(j, h, step, dens, cdf):
    """The CDF a distance ``h`` into interval ``j``: the cubic through the end-corrected node
    values with the densities as slopes (continuous at the nodes and O(step^4), where the
    integral of the piecewise-linear density left the corrected nodes by O(step^2))."""
    t = h / step
    t2 = t * t
    t3 = t2 * t
    return ((2.0 * t3 - 3.0 * t2 + 1.0) * cdf[j] + (t3 - 2.0 * t2 + t) * step * dens[j]
            + (-2.0 * t3 + 3.0 * t2) * cdf[j + 1] + (t3 - t2) * step * dens[j + 1])


@njit(inline="always")
def _interp(v, grid, dens, cdf):
    """The CDF at ``v`` (:func:`_hermite` between the nodes)."""
    n = grid.shape[0]
    if v <= grid[0]:
        return 0.0
    if v >= grid[n - 1]:
        return 1.0
    step = grid[1] - grid[0]
    j = min(max(int((v - grid[0]) / step), 0), n - 2)
    return min(max(_hermite(j, v - grid[j], step, dens, cdf), 0.0), 1.0)


@njit(inline="always")
def _inverse(q, grid, dens, cdf):
    """``u`` with ``F_c(u) = q`` on a table: the node bracket by bisection, then Newton's
    method on the interval's cubic (:func:`_hermite`), kept inside the interval."""
    n = grid.shape[0]
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if cdf[mid] < q:
            lo = mid
        else:
            hi = mid
    step = grid[1] - grid[0]
    span = cdf[hi] - cdf[lo]
    h = step * (q - cdf[lo]) / span if span > 0 else 0.5 * step
    h = min(max(h, 0.0), step)
    for _ in range(4):
        t = h / step
        slope = ((6.0 * t * t - 6.0 * t) * (cdf[lo] - cdf[hi]) / step
                 + (3.0 * t * t - 4.0 * t + 1.0) * dens[lo] + (3.0 * t * t - 2.0 * t) * dens[hi])
        if not slope > 0.0:
            break
        h = min(max(h - (_hermite(lo, h, step, dens, cdf) - q) / slope, 0.0), step)
    return grid[lo] + h


@njit(parallel=True, cache=True)
def _marginal_kernel(info, score, p, mean_log, sd_log, mu0, s0, log_y, probs, seeds,
                     samples, cdf_out, q_out, draws_out):
    F, C = info.shape
    for f in prange(F):
        grid = np.empty((C, NODES))
        dens = np.empty((C, NODES))
        cdf = np.empty((C, NODES))
        active = np.zeros(C, dtype=np.bool_)
        for c in range(C):
            if p[f, c] > _TINY:
                active[c] = True
                _table(info[f, c], score[f, c], mu0, s0, mean_log[f, c],
                       max(sd_log[f, c], 1e-12), grid[c], dens[c], cdf[c])
        # the CDF at the truth
        if log_y.shape[0] > 0:
            acc = 0.0
            for c in range(C):
                if active[c]:
                    acc += p[f, c] * _interp(log_y[f], grid[c], dens[c], cdf[c])
            cdf_out[f] = acc
        # quantiles by bisection on the mixture's CDF
        for k in range(probs.shape[0]):
            lo = np.inf
            hi = -np.inf
            for c in range(C):
                if active[c]:
                    lo = min(lo, grid[c, 0])
                    hi = max(hi, grid[c, NODES - 1])
            for _ in range(80):
                mid = 0.5 * (lo + hi)
                acc = 0.0
                for c in range(C):
                    if active[c]:
                        acc += p[f, c] * _interp(mid, grid[c], dens[c], cdf[c])
                if acc < probs[k]:
                    lo = mid
                else:
                    hi = mid
            q_out[f, k] = 0.5 * (lo + hi)
        # draws: a cell by p, then ln flux by its inverse CDF
        if samples > 0:
            s = np.empty(4, dtype=np.uint64)
            fr.seed_state(seeds[f], s)
            cum = np.empty(C)
            acc = 0.0
            for c in range(C):
                acc += p[f, c] if active[c] else 0.0
                cum[c] = acc
            for j in range(samples):
                r = fr.next_uniform(s) * acc
                lo, hi = 0, C - 1            # the first cell whose cumulative mass exceeds r
                while lo < hi:
                    mid = (lo + hi) // 2
                    if cum[mid] <= r:
                        lo = mid + 1
                    else:
                        hi = mid
                draws_out[f, j] = _inverse(fr.next_uniform(s), grid[lo], dens[lo], cdf[lo])


def _run(post, info, score, prior_log_mean, prior_log_sd, log_y=None, probs=(), samples=0,
         rng=None):
    I = np.ascontiguousarray(info, dtype=float)
    S = np.ascontiguousarray(score, dtype=float)
    if I.ndim != 2 or I.shape != S.shape or I.shape != np.shape(post.p):
        raise ValueError(f"`info` {I.shape}, `score` {S.shape} and the posterior's "
                         f"{np.shape(post.p)} must be the same (flights, candidates)")
    F = I.shape[0]
    ly = np.empty(0) if log_y is None else np.ascontiguousarray(
        np.broadcast_to(np.asarray(log_y, dtype=float), (F,)))
    if not np.all(np.isfinite(ly)):
        raise ValueError("fluxes must be finite and > 0")
    pr = np.asarray(probs, dtype=float)
    if not np.all((pr > 0) & (pr < 1)):
        raise ValueError(f"probabilities must lie in (0, 1), got {pr.tolist()}"[:200])
    cdf = np.empty(F)
    q = np.empty((F, pr.size))
    draws = np.empty((F, samples))
    seeds = (fr.draw_seeds(rng, F) if samples else np.zeros(F, dtype=np.uint64))
    _marginal_kernel(I, S, np.ascontiguousarray(post.p), np.ascontiguousarray(post.mean_log),
                     np.ascontiguousarray(np.sqrt(np.maximum(post.var_log, 0.0))),
                     float(prior_log_mean), float(prior_log_sd), ly, pr, seeds, int(samples),
                     cdf, q, draws)
    return cdf, q, draws


def flux_cdf(post, info, score, flux, *, prior_log_mean: float, prior_log_sd: float
             ) -> np.ndarray:
    """``P(phi <= flux)`` under each flight's flux marginal, shape (flights,).

    Parameters
    ----------
    post : LocationPosterior
        Of the running sums ``info``, ``score`` (flights, C).
    flux : float or array_like, shape (flights,)
        mg m^-2 s^-1, > 0.
    """
    with np.errstate(divide="ignore", invalid="ignore"):   # <= 0 is refused by _run
        log_y = np.log(np.asarray(flux, dtype=float))
    return _run(post, info, score, prior_log_mean, prior_log_sd, log_y=log_y)[0]


def flux_quantiles(post, info, score, probs, *, prior_log_mean: float, prior_log_sd: float
                   ) -> np.ndarray:
    """Quantiles (mg m^-2 s^-1) of each flight's flux marginal, shape (flights, len(probs))."""
    return np.exp(_run(post, info, score, prior_log_mean, prior_log_sd, probs=probs)[1])


def crps_flux(post, info, score, truth, *, prior_log_mean: float, prior_log_sd: float,
              rng: np.random.Generator, samples: int = 256, with_cdf: bool = False):
    """CRPS (mg m^-2 s^-1) of each flight's flux marginal against the truth, by ``samples``
    draws and the fair ensemble estimator (module notes), shape (flights,).

    With ``with_cdf`` also the marginal's CDF at the truth (:func:`flux_cdf`, from the same
    tables): returns ``(crps, cdf)``.
    """
    from fluxpilot.inference.scores import crps_ensemble_from_log

    S = int(samples)
    if S < 2:
        raise ValueError(f"`samples` must be >= 2, got {samples}")
    cdf, _, draws = _run(post, info, score, prior_log_mean, prior_log_sd,
                         log_y=np.log(np.asarray(truth, dtype=float)) if with_cdf else None,
                         samples=S, rng=rng)
    y = np.broadcast_to(np.asarray(truth, dtype=float), (draws.shape[0],))
    # the empirical-CDF CRPS minus its bias: E|X-X'|/(2S) -> the fair form
    crps = crps_ensemble_from_log(draws, y)
    x = np.sort(np.exp(draws), axis=1)
    k = np.arange(1, S + 1)
    spread = 2.0 * np.sum((2 * k - S - 1) * x, axis=1) / (S * S)   # E|X - X'| (S^2 pairs)
    fair = crps - spread / (2.0 * (S - 1))
    return (fair, cdf) if with_cdf else fair
