"""The flux marginal of the exact (location, flux) posterior: its CDF, quantiles and CRPS.

The marginal is a mixture over the candidate cells, ``p(phi) = sum_c p_c p(phi | c)``, each
component the posterior of one cell's flux, ``p(u | c) ~ N(u; mu0, s0^2) exp(S_c e^u -
I_c e^{2u} / 2)`` in ``u = ln phi`` (:mod:`fluxpilot.inference.location`). Each component is
tabulated on nodes placed from its own shape: its log density ``g`` has one or two modes,
found in closed form up to a bracketed Newton root (:func:`_modes`); :data:`NODES` nodes run
evenly over the range where ``g`` is within :data:`_DROP` nats of its top, and
:data:`MODE_NODES` more over +- 10 widths ``1 / sqrt(-g'')`` of a mode where the even step is
coarser, which resolves a data peak far narrower than the whole range beside a prior-shaped
bump or tail. The CDF at the nodes integrates the cubic through the densities and their exact
slopes; between nodes it is the cubic through the node CDFs with the densities as slopes. Then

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
test holds these to on survey flights; brute-force quadrature is the referee in the tails,
where those exact forms cut a prior-shaped lower tail that these tables keep.

Candidates with ``p_c`` below 1e-8 are left out (the CDF moves by less than 1e-6 for a
hundred of them). Against brute-force quadrature (2026-12-15): for the prior alone the 0.001
to 0.999 quantiles are within 4.5e-5 relative of the closed form and the CDF within 1.2e-6; on
random flights of 2-40 candidates, quantiles from 0.001 to 0.999 are within 2.1e-4 relative
and the CDF within 7e-6; on 76 single candidates at prior geometric sds 3-30, within 4.4e-4;
a component with a prior-shaped bump and a data peak 5-8 prior sds above the median at as
many noise sds (sd 2.4-2.8 in ``u``, its peak 1/6 wide) within 1.1e-4 in its quantiles and
1.1e-5 in its CDF, and a prior-shaped lower tail of 7e-3 beside a sharp data peak is kept;
a flat maximum (``g'' = 0`` at the mode) within 5e-5 at geometric sd 3 (1.1e-3 at 100). The
range ends where ``g`` has fallen :data:`_DROP` nats, found by bisection (:func:`_reach`):
growing it from 10 widths only left the data term's side, which falls as ``e^{2u}``,
millions of nats down and the even nodes 0.18 apart (1.8e-3 at the 0.999 quantile). The
even tables over the component mean +- 10 sd used before were up to 180% off in bimodal
quantiles and cut such tails; the CRPS by draws costs 7-10% more CPU than with them. Between
nodes the cubic can overshoot: over 224 one-cell cases the CDF fell by at most 7e-10.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from fluxpilot.kernels import streams as fr

__all__ = ["NODES", "crps_flux", "flux_cdf", "flux_quantiles"]

NODES = 129
"""Nodes of each candidate's table over its whole range (more are added at its modes)."""
MODE_NODES = 65
"""Nodes added over +- ``_MODE_SPAN`` widths of each of a component's (at most two) modes."""
_CAP = NODES + 2 * MODE_NODES
TABLE_BYTES = 3 * _CAP * 8
"""Bytes of one candidate's table (nodes, densities, CDF): the scoring holds one per candidate
in each thread."""
_MODE_SPAN = 10.0     # a mode's widths (1 / sqrt(-g'')) its fine nodes cover either side
_DROP = 46.0          # nats below the top where a component's table ends (e^-46 = 1e-20)
_TINY = 1e-8


@njit(inline="always")
def _x(u):
    return math.exp(min(u, 700.0))


@njit(inline="always")
def _g(u, I, S, mu0, s0):
    """The component's log density in ``u = ln phi``, up to a constant (its own: every use
    is relative to the component's top). About the likelihood's peak ``S / I``: ``x (S - I
    x / 2)`` loses nats to round-off once ``I x^2`` passes 1e15 (16 readings of a true 1e8),
    where the density is far narrower than that."""
    x = _x(u)
    if I > 0.0:
        d = x - S / I
        return -0.5 * ((u - mu0) / s0) ** 2 - 0.5 * I * d * d
    return -0.5 * ((u - mu0) / s0) ** 2 + x * S


@njit(inline="always")
def _g1(u, I, S, mu0, s0):
    x = _x(u)
    return -(u - mu0) / (s0 * s0) + x * (S - I * x)


@njit(inline="always")
def _g2(u, I, S, mu0, s0):
    x = _x(u)
    return -1.0 / (s0 * s0) + x * (S - 2.0 * I * x)


@njit(inline="always")
def _root(a, b, guess, I, S, mu0, s0):
    """The root of ``g'`` in ``[a, b]``, where ``g'`` falls from >= 0 to <= 0: Newton's
    method from ``guess`` (the midpoint if it is outside), kept inside the shrinking bracket,
    bisection where it would leave it."""
    u = guess if a < guess < b else 0.5 * (a + b)
    q = 1.0 / (s0 * s0)
    for _ in range(200):
        x = _x(u)
        d = -(u - mu0) * q + x * (S - I * x)
        if d > 0.0:
            a = u
        else:
            b = u
        if b - a <= 1e-13 * (1.0 + abs(u)) or d == 0.0:
            break
        d2 = -q + x * (S - 2.0 * I * x)
        nu = u - d / d2 if d2 < 0.0 else 0.5 * (a + b)
        if abs(nu - u) <= 1e-14 * (1.0 + abs(u)):
            break
        u = nu if a < nu < b else 0.5 * (a + b)
    return u


@njit(inline="always")
def _modes(I, S, mu0, s0, guess, out):
    """The local maxima of one component's log density (one or two), into ``out``; returns
    their number. ``g'' = h' - 1 / s0^2`` with ``h' = S x - 2 I x^2`` at most ``S^2 / (8 I)``,
    so ``g`` is concave (one mode) unless ``S^2 > 8 I / s0^2``; then ``g'`` falls, rises
    between the inflections ``u1 < u2`` (closed form) and falls again, and each falling branch
    holds a mode where ``g'`` crosses zero on it. Every mode lies between ``mu0`` and the
    data's ``ln(S / I)`` (``g' > 0`` below both, ``< 0`` above both)."""
    if S <= 0.0:
        # g is concave (h' <= 0): one mode, at or below mu0, where g' = h(mu0) <= 0; g' >= 0
        # at a, since |h| grows with x
        x0 = _x(mu0)
        a = mu0 - s0 * s0 * (-S * x0 + I * x0 * x0) - 1e-12
        out[0] = _root(a, mu0 + 1e-12, guess, I, S, mu0, s0)
        return 1
    ud = math.log(S / I)
    a = min(mu0, ud)
    b = max(mu0, ud)
    disc = S * S - 8.0 * I / (s0 * s0)
    if disc <= 0.0:
        out[0] = _root(a, b, guess, I, S, mu0, s0)
        return 1
    r = math.sqrt(disc)
    u1 = math.log((S - r) / (4.0 * I))
    u2 = math.log((S + r) / (4.0 * I))
    n = 0
    if _g1(u1, I, S, mu0, s0) < 0.0:
        out[n] = _root(a, u1, guess, I, S, mu0, s0)
        n += 1
    if _g1(u2, I, S, mu0, s0) > 0.0:
        out[n] = _root(u2, b, guess, I, S, mu0, s0)
        n += 1
    if n == 0:                      # g' = 0 at both inflections: a flat top
        out[0] = u1
        n = 1
    return n


@njit(inline="always")
def _merge(a, na, b, nb, out, eps):
    """Merge the sorted ``a[:na]`` and ``b[:nb]`` into ``out``, dropping a value within
    ``eps`` of the one before it; returns the count."""
    i = j = n = 0
    while i < na or j < nb:
        if j >= nb or (i < na and a[i] <= b[j]):
            v = a[i]
            i += 1
        else:
            v = b[j]
            j += 1
        if n == 0 or v - out[n - 1] > eps:
            out[n] = v
            n += 1
    return n


@njit(inline="always")
def _reach(m, side, d, w, level, I, S, mu0, s0):
    """How far from the outer mode ``m`` towards ``side`` (-1 or +1) ``g`` falls to
    ``level``, to within a quarter of the mode's width ``w``: from ``d`` the bracket is
    widened (by 1.5) or narrowed until it holds the crossing, then halved. Beyond the
    outer modes ``g`` is monotone, so the crossing is unique; a range cut where ``g`` is
    far below ``level`` (the data term falls as ``e^{2u}``) spreads the even nodes too thin."""
    inner = 0.0
    for _ in range(200):
        if _g(m + side * d, I, S, mu0, s0) < level:
            break
        inner = d
        d *= 1.5
    for _ in range(60):
        if d - inner <= 0.25 * w:
            break
        mid = 0.5 * (inner + d)
        if _g(m + side * mid, I, S, mu0, s0) < level:
            d = mid
        else:
            inner = mid
    return d


@njit(inline="always")
def _table(I, S, mu0, s0, guess, grid, dens, cdf, work):
    """One component's table: fill ``grid[:n]`` (ln flux), its normalised density ``dens``
    per unit ln flux and ``cdf``; returns ``n``. ``work`` is scratch, shape (3, _CAP).

    The nodes are :data:`NODES` evenly over the whole range, from where the log density has
    fallen :data:`_DROP` nats below its top on one side of the modes to the same on the
    other, and :data:`MODE_NODES` evenly over +- :data:`_MODE_SPAN` widths of each mode,
    where a peak narrower than the even step lies. Between nodes the density is taken as the
    cubic through its values and exact slopes ``f g'``, whose integral is the trapezoid less
    ``h^2 (f'_{i+1} - f'_i) / 12`` (O(h^5) an interval on any spacing)."""
    if I <= 0.0:
        S = min(S, 0.0)            # no footprint ever read: S is 0 (an improper S > 0 is cut)
    modes = work[2]
    k = _modes(I, S, mu0, s0, guess, modes)
    top = -np.inf
    for j in range(k):
        top = max(top, _g(modes[j], I, S, mu0, s0))
    lo_m = modes[0]
    hi_m = modes[k - 1]
    w_lo = min(1.0 / math.sqrt(max(-_g2(lo_m, I, S, mu0, s0), 1e-300)), s0)
    w_hi = min(1.0 / math.sqrt(max(-_g2(hi_m, I, S, mu0, s0), 1e-300)), s0)
    # g rises below the lowest mode and falls above the highest (g' changes sign there only)
    lo = lo_m - _reach(lo_m, -1.0, _MODE_SPAN * w_lo, w_lo, top - _DROP, I, S, mu0, s0)
    hi = hi_m + _reach(hi_m, 1.0, _MODE_SPAN * w_hi, w_hi, top - _DROP, I, S, mu0, s0)
    eps = 1e-12 * (hi - lo)
    a = work[0]
    b = work[1]
    for i in range(NODES):
        a[i] = lo + (hi - lo) * i / (NODES - 1)
    n = NODES
    for j in range(k):
        w = w_lo if j == 0 else w_hi
        f0 = max(modes[j] - _MODE_SPAN * w, lo)
        f1 = min(modes[j] + _MODE_SPAN * w, hi)
        if (hi - lo) / (NODES - 1) <= (f1 - f0) / (MODE_NODES - 1):
            continue               # the even nodes are already as fine there
        for i in range(MODE_NODES):
            b[i] = f0 + (f1 - f0) * i / (MODE_NODES - 1)
        n = _merge(a, n, b, MODE_NODES, grid, eps)
        for i in range(n):
            a[i] = grid[i]
    for i in range(n):
        grid[i] = a[i]
    # densities and their slopes (kept in work[1]) relative to the top
    sl = work[1]
    for i in range(n):
        u = grid[i]
        dens[i] = math.exp(_g(u, I, S, mu0, s0) - top)
        sl[i] = dens[i] * _g1(u, I, S, mu0, s0)
    cdf[0] = 0.0
    for i in range(1, n):
        h = grid[i] - grid[i - 1]
        cdf[i] = cdf[i - 1] + max(0.5 * h * (dens[i - 1] + dens[i])
                                  + h * h / 12.0 * (sl[i - 1] - sl[i]), 0.0)
    total = cdf[n - 1]
    for i in range(n):
        cdf[i] /= total
        dens[i] /= total
    return n


@njit(inline="always")
def _hermite(j, h, grid, dens, cdf):
    """The CDF a distance ``h`` into interval ``j``: the cubic through the node values with
    the densities as slopes (continuous at the nodes)."""
    step = grid[j + 1] - grid[j]
    t = h / step
    t2 = t * t
    t3 = t2 * t
    return ((2.0 * t3 - 3.0 * t2 + 1.0) * cdf[j] + (t3 - 2.0 * t2 + t) * step * dens[j]
            + (-2.0 * t3 + 3.0 * t2) * cdf[j + 1] + (t3 - t2) * step * dens[j + 1])


@njit(inline="always")
def _interp(v, grid, dens, cdf, n):
    """The CDF at ``v`` (:func:`_hermite` between the nodes) on a table of ``n`` nodes."""
    if v <= grid[0]:
        return 0.0
    if v >= grid[n - 1]:
        return 1.0
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if grid[mid] <= v:
            lo = mid
        else:
            hi = mid
    return min(max(_hermite(lo, v - grid[lo], grid, dens, cdf), 0.0), 1.0)


@njit(inline="always")
def _inverse(q, grid, dens, cdf, n):
    """``u`` with ``F_c(u) = q`` on a table of ``n`` nodes: the node bracket by bisection,
    then Newton's method on the interval's cubic (:func:`_hermite`), kept inside it."""
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if cdf[mid] < q:
            lo = mid
        else:
            hi = mid
    step = grid[hi] - grid[lo]
    span = cdf[hi] - cdf[lo]
    h = step * (q - cdf[lo]) / span if span > 0 else 0.5 * step
    h = min(max(h, 0.0), step)
    for _ in range(4):
        t = h / step
        slope = ((6.0 * t * t - 6.0 * t) * (cdf[lo] - cdf[hi]) / step
                 + (3.0 * t * t - 4.0 * t + 1.0) * dens[lo] + (3.0 * t * t - 2.0 * t) * dens[hi])
        if not slope > 0.0:
            break
        h = min(max(h - (_hermite(lo, h, grid, dens, cdf) - q) / slope, 0.0), step)
    return grid[lo] + h


@njit(parallel=True, cache=True)
def _marginal_kernel(info, score, p, mean_log, mu0, s0, log_y, probs, seeds, samples, cdf_out,
                     q_out, draws_out):
    F, C = info.shape
    for f in prange(F):
        grid = np.empty((C, _CAP))
        dens = np.empty((C, _CAP))
        cdf = np.empty((C, _CAP))
        size = np.zeros(C, dtype=np.int64)      # 0: a cell left out
        work = np.empty((3, _CAP))
        # a cell the flight has not yet seen (I = S = 0) has the prior's table, the same for
        # every such cell: built once, the others read it through row[] (from the upwind
        # corner most cells are unseen; their tables had been 60% of the scoring's time)
        row = np.empty(C, dtype=np.int64)
        pc = -1                                 # the first unseen cell with a table
        for c in range(C):
            row[c] = c
            if p[f, c] > _TINY:
                unseen = info[f, c] == 0.0 and score[f, c] == 0.0
                if unseen and pc >= 0 and mean_log[f, c] == mean_log[f, pc]:
                    row[c] = pc
                    size[c] = size[pc]
                    continue
                size[c] = _table(info[f, c], score[f, c], mu0, s0, mean_log[f, c], grid[c],
                                 dens[c], cdf[c], work)
                if unseen and pc < 0:
                    pc = c
        # the CDF at the truth
        if log_y.shape[0] > 0:
            acc = 0.0
            for c in range(C):
                if size[c]:
                    rc = row[c]
                    acc += p[f, c] * _interp(log_y[f], grid[rc], dens[rc], cdf[rc], size[c])
            cdf_out[f] = acc
        # quantiles by bisection on the mixture's CDF
        for k in range(probs.shape[0]):
            lo = np.inf
            hi = -np.inf
            for c in range(C):
                if size[c]:
                    lo = min(lo, grid[row[c], 0])
                    hi = max(hi, grid[row[c], size[c] - 1])
            for _ in range(80):
                mid = 0.5 * (lo + hi)
                acc = 0.0
                for c in range(C):
                    if size[c]:
                        rc = row[c]
                        acc += p[f, c] * _interp(mid, grid[rc], dens[rc], cdf[rc], size[c])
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
                acc += p[f, c] if size[c] else 0.0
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
                rc = row[lo]
                draws_out[f, j] = _inverse(fr.next_uniform(s), grid[rc], dens[rc], cdf[rc],
                                           size[lo])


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
                     float(prior_log_mean),
                     float(prior_log_sd), ly, pr, seeds, int(samples), cdf, q, draws)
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
