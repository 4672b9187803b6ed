"""The exact posterior of two sources at unknown cells and their fluxes, over cell pairs.

Design note. With two sources of fluxes ``phi_1, phi_2`` at distinct candidate cells
``a < b`` (unordered: the sources are exchangeable), the log-likelihood is a bivariate
quadratic in the fluxes whose coefficients are running sums over the flight's observations::

    log L_ab = S_a phi_1 + S_b phi_2 - (I_aa phi_1^2 + 2 I_ab phi_1 phi_2 + I_bb phi_2^2) / 2
    I_ab = sum_i k_i(a) k_i(b) / R_i      (the information matrix, (C, C) per flight)
    S_a  = sum_i k_i(a) (c_i - b) / R_i

With independent priors ``u_j = ln phi_j ~ N(mu0, s0^2)``, the integral over ``u_2`` given
``u_1`` is the one-source integral of :mod:`fluxpilot.inference.location` with information
``I_bb`` and score ``S_b - I_ab phi_1``, so each pair's evidence is one outer integral::

    Z_ab = int N(u_1) exp(S_a phi_1 - I_aa phi_1^2 / 2) Z_1(I_bb, S_b - I_ab phi_1) du_1

computed with the compiled one-source kernel at every outer node (its moments give those of
``u_2`` and ``phi_2`` given ``u_1``). The outer rule is the trapezoid on ``outer`` points over
the range where the outer integrand is within 40 nats of its maximum, found on two coarser
grids of 64 points (from the prior's +-12 sd, widened to the data's ln(S_a / I_aa) + 5), and
more while that range holds fewer than 3 of a grid's points (precise data: each narrows it
about 30 times): robust to a bimodal outer integrand (one source takes the flux or the other).
Data whose chi-square against a zero flux passes 1e13 at a cell are refused
(``PrecisionError``): rounding then takes the evidences' and moments' digits. The integrand is also
evaluated at the features below, which can be a hundredth wide, narrower than a coarse step:
such a feature stays in the range unless its mass is below e^-12 of the rest. The points are
even in u_1, or, where the configurations with source 1 alone explaining the data make a
feature in that range (sharpest early in a flight, when the information is nearly rank-1), even in
t with ``u_1 = c + W sinh(t)`` about it (``_pair``). Cost: about ``(128 + outer)``
one-source integrals per pair and flight, so ``C (C - 1) / 2`` pairs grow quadratically
(``benchmarks/bench_location_gap.py --pairs`` measures it).

The posterior over pairs is ``p_ab = pi_ab Z_ab / sum pi Z`` with ``pi_ab`` uniform over the
``C (C - 1) / 2`` unordered pairs (or ``pi_a pi_b`` normalised from per-cell weights), and
``KL = sum_ab p_ab (E[log L_ab] - ln Z_ab) + sum_ab p_ab ln(p_ab / pi_ab)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from fluxpilot.inference.exact import usable_footprint
from fluxpilot.errors import PrecisionError
from fluxpilot.inference.location import (NODES, SIGNAL_LIMIT, _add_score, _check_prior,
                                          _check_ratio, _check_running_sums, _cells_row,
                                          _limits, _rules)

__all__ = ["PairPosterior", "add_observation_pairs", "pair_posterior", "pair_cells"]

_LEVEL = 64                      # points of each coarse outer grid
_TAIL = 40.0                     # nats: the outer range
_PASSES = 12                     # coarse outer grids at most (two unless the peak is narrow)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class PairPosterior:
    """Exact posterior of two sources at distinct unknown cells, for a batch of flights.

    Attributes
    ----------
    pairs : ndarray of int, shape (P, 2)
        The unordered cell pairs ``(a, b)``, ``a < b``, ``P = C (C - 1) / 2``; source 1 sits
        at ``a``, source 2 at ``b``.
    p : ndarray, shape (flights, P)
        Posterior probability of each pair.
    log_evidence : ndarray, shape (flights, P)
        ``ln Z_ab`` (relative to zero fluxes).
    mean_log, sd_log : ndarray, shape (flights, P, 2)
        Mean and sd of ``ln phi_1``, ``ln phi_2`` given the pair.
    mean_flux, sd_flux : ndarray, shape (flights, P, 2)
        Mean and sd of the fluxes given the pair (mg m^-2 s^-1).
    inclusion : ndarray, shape (flights, C)
        ``P(a source at c)``: the sum of ``p`` over the pairs holding ``c`` (sums to 2).
    kl : ndarray, shape (flights,)
        ``KL(posterior || prior)`` over (pair, u_1, u_2), nats.
    """

    pairs: np.ndarray
    p: np.ndarray
    log_evidence: np.ndarray
    mean_log: np.ndarray
    sd_log: np.ndarray
    mean_flux: np.ndarray
    sd_flux: np.ndarray
    inclusion: np.ndarray
    kl: np.ndarray


@njit(cache=True, error_model="numpy")
def _outer(Iaa, Iab, Ibb, Sa, Sb, mu0, s0, ghx, ghlw, glx, glw, us, n, Iin, Sin, rows, out):
    """The outer integrand at the n points ``us[:n]``: fills Iin, Sin, rows; returns its values
    in ``out`` (h(u_1) = ln prior_1 (unnormalised) + ln L_1 + ln int e^{g_2} du_2)."""
    q = 1.0 / (s0 * s0)
    for j in range(n):
        x = math.exp(min(us[j], 709.0))
        Iin[j] = Ibb
        Sin[j] = Sb - Iab * x
    _cells_row(Iin[:n], Sin[:n], mu0, s0, ghx, ghlw, glx, glw, False, np.zeros(1, np.bool_),
               rows)
    for j in range(n):
        u = us[j]
        x = math.exp(min(u, 709.0))
        out[j] = -0.5 * q * (u - mu0) ** 2 + x * (Sa - 0.5 * Iaa * x) + rows[j, 0]


@njit(inline="always")
def _uniform(us, lo, hi, n):
    for j in range(n):
        us[j] = lo + (hi - lo) * j / (n - 1)


@njit(inline="always")
def _span(vals, n, lo, hi):
    """The range of the points within _TAIL of the maximum, widened by one step each side,
    and how many points are in it."""
    top = -np.inf
    for j in range(n):
        if vals[j] > top:
            top = vals[j]
    first = n - 1
    last = 0
    for j in range(n):
        if vals[j] >= top - _TAIL:
            first = min(first, j)
            last = max(last, j)
    step = (hi - lo) / (n - 1)
    return lo + (first - 1) * step, lo + (last + 1) * step, last - first + 1


@njit(cache=True, error_model="numpy")
def _pair(Iaa, Iab, Ibb, Sa, Sb, mu0, s0, ghx, ghlw, glx, glw, nout, us, wts, Iin, Sin, rows,
          vals, res):
    """One pair's ln Z (with both priors' normalisation) and moments into ``res``:
    [lnZ, Eu1, Eu2, Vu1, Vu2, Ephi1, Ephi2, Vphi1, Vphi2, Ephi1phi2]."""
    lo = mu0 - 12.0 * s0
    hi = mu0 + 12.0 * s0
    if Sa > 0.0 and Iaa > 0.0:
        r = math.log(Sa / Iaa)
        lo = min(lo, r - 5.0)
        hi = max(hi, r + 5.0)
    if Sa < 0.0:
        A = s0 * s0 * (-Sa * math.exp(mu0) + Iaa * math.exp(min(2.0 * mu0, 709.0)))
        lo = min(lo, mu0 - math.log1p(A) - 5.0)
    # the features (below): where source 1 alone explains the data, phi_1 = S_a / I_aa, and
    # where phi_2's conditional mean reaches 0, phi_1 = S_b / I_ab; each ln phi_1 and width
    fc = np.full(2, np.nan)
    fw = np.full(2, np.inf)
    if Iaa > 0.0 and Sa > 0.0:
        fc[0] = math.log(Sa / Iaa)
        fw[0] = math.sqrt(Iaa) / Sa
    if Ibb > 0.0 and Iab > 0.0 and Sb > 0.0:
        fc[1] = math.log(Sb / Iab)
        fw[1] = math.sqrt(Ibb) / Sb
    # Two coarse grids, then more while the integrand's top 40 nats fall within fewer than 3
    # of a grid's points: precise data (a 0.01 ppm sensor) make the outer peak 4e-5 wide in
    # u_1, where two grids had left a range of 3e-2 and the final rule put one or two points
    # on it (sd 1e3 times too small, the mean a GLS sd off, ln Z up to 44 nats low). Each
    # grid narrows the range about 30 times, to the peak's width.
    for it in range(_PASSES):
        _uniform(us, lo, hi, _LEVEL)
        _outer(Iaa, Iab, Ibb, Sa, Sb, mu0, s0, ghx, ghlw, glx, glw, us, _LEVEL, Iin, Sin, rows,
               vals)
        top = -np.inf
        for j in range(_LEVEL):
            top = max(top, vals[j])
        coarse = (hi - lo) / (_LEVEL - 1)
        lo, hi, kept = _span(vals, _LEVEL, lo, hi)
        if it >= 1 and kept >= 3:
            break
    # The coarse grids step about 0.5 in u_1 and can step over a feature a hundredth wide,
    # then narrow the range to the broad part without it (ln Z 7-15 nats low, the flux on
    # the wrong source, the answer changing with the cells' order). The integrand is known
    # at the features themselves: one narrower than the last coarse step and not
    # negligible against the rest stays in the range. (A wider one the coarse grids see;
    # widening the range by its width, hundreds of units where a reading carries little
    # signal, would leave the outer rule too coarse for the posterior.)
    sharp = np.zeros(2, np.bool_)
    for k in range(2):
        sharp[k] = np.isfinite(fc[k]) and fw[k] < coarse
    n_f = 0
    for k in range(2):
        if sharp[k]:
            us[n_f] = fc[k]
            n_f += 1
    if n_f > 0:
        _outer(Iaa, Iab, Ibb, Sa, Sb, mu0, s0, ghx, ghlw, glx, glw, us, n_f, Iin, Sin, rows,
               vals)
        for j in range(n_f):
            top = max(top, vals[j])
        j = 0
        for k in range(2):
            if sharp[k]:
                # its mass against the broad part's, about exp(value - top) fw / coarse:
                # one too light to matter would only pull the range (and the rule's points)
                # away from the posterior
                if vals[j] - top + math.log(fw[k] / coarse) >= -12.0:
                    lo = min(lo, fc[k] - 10.0 * fw[k])
                    hi = max(hi, fc[k] + 10.0 * fw[k])
                j += 1
    # Where source 1 alone explains the data (phi_2 ~ 0, so the whole prior of u_2 is allowed)
    # the outer integrand can peak within a hundredth of a unit of u_1, next to the broad part
    # where source 2 explains it: with one observation (rank-1 information) a third of the
    # posterior sat there, and 96 even points missed it. The feature is at phi_1 = S_a / I_aa,
    # as wide as phi_1's likelihood (sqrt(I_aa) / S_a in u_1), or where phi_2's conditional
    # mean reaches 0, phi_1 = S_b / I_ab (sqrt(I_bb) / S_b wide). Wherever it lies in the
    # range, the points are even in t with u = c + W sinh(t), W three widths: dense at the
    # feature, coarse far from it (nearly even where W spans the range), and still the
    # trapezoid on a smooth integrand. Used only when the feature was narrower than the even
    # step, a feature one to three steps wide was left to the even rule (ln Z 6e-3 off with
    # one observation, 6.5% of random pairs above 1e-4); now, against a brute force, ln Z is
    # within 4e-6 on 100 random pairs and the rank-1 cases (within 1e-11 on the narrowest),
    # and, with the sharp features kept in the range (above), within 2.1e-5 of an
    # independent nested quadrature on the 400 random rank-1 pairs of a review (footprints
    # 1e-6 to 1, readings 1 to 1e4 ppm, R 1 to 1000) where the range without them had been
    # up to 23 nats low. Fluxes many prior sds above the median (1e5-1e6) are still off.
    c = fc[0]
    width = fw[0]
    if fw[1] < width:
        c = fc[1]
        width = fw[1]
    step = (hi - lo) / (nout - 1)
    if lo < c < hi:
        W = 3.0 * width
        t0 = math.asinh((lo - c) / W)
        dt = (math.asinh((hi - c) / W) - t0) / (nout - 1)
        for j in range(nout):
            t = t0 + dt * j
            us[j] = c + W * math.sinh(t)
            wts[j] = W * math.cosh(t) * dt
    else:
        _uniform(us, lo, hi, nout)
        for j in range(nout):
            wts[j] = step
    wts[0] *= 0.5
    wts[nout - 1] *= 0.5
    _outer(Iaa, Iab, Ibb, Sa, Sb, mu0, s0, ghx, ghlw, glx, glw, us, nout, Iin, Sin, rows, vals)
    top = -np.inf
    for j in range(nout):
        top = max(top, vals[j])
    z = 0.0
    acc = np.zeros(9)
    for j in range(nout):
        u = us[j]
        x = math.exp(min(u, 709.0))
        w = math.exp(vals[j] - top) * wts[j]
        e2 = rows[j, 3]
        v2 = rows[j, 4]
        z += w
        acc[0] += w * u
        acc[1] += w * rows[j, 1]
        acc[2] += w * u * u
        acc[3] += w * (rows[j, 2] + rows[j, 1] ** 2)
        acc[4] += w * x
        acc[5] += w * e2
        acc[6] += w * x * x
        acc[7] += w * (v2 + e2 * e2)
        acc[8] += w * x * e2
    res[0] = top + math.log(z) - 2.0 * (_HALF_LOG_2PI + math.log(s0))
    for k in range(9):
        acc[k] /= z
    res[1] = acc[0]
    res[2] = acc[1]
    res[3] = max(acc[2] - acc[0] ** 2, 0.0)
    res[4] = max(acc[3] - acc[1] ** 2, 0.0)
    res[5] = acc[4]
    res[6] = acc[5]
    res[7] = max(acc[6] - acc[4] ** 2, 0.0)
    res[8] = max(acc[7] - acc[5] ** 2, 0.0)
    res[9] = acc[8]


@njit(parallel=True, cache=True, error_model="numpy")
def _pairs_kernel(info, score, pairs, mu0, s0, ghx, ghlw, glx, glw, nout, out):
    F = info.shape[0]
    P = pairs.shape[0]
    n = max(nout, _LEVEL)
    for f in prange(F):
        us = np.empty(n)
        wts = np.empty(n)
        Iin = np.empty(n)
        Sin = np.empty(n)
        rows = np.empty((n, 12))
        vals = np.empty(n)
        res = np.empty(10)
        for k in range(P):
            a = pairs[k, 0]
            b = pairs[k, 1]
            _pair(info[f, a, a], info[f, a, b], info[f, b, b], score[f, a], score[f, b], mu0,
                  s0, ghx, ghlw, glx, glw, nout, us, wts, Iin, Sin, rows, vals, res)
            for j in range(10):
                out[f, k, j] = res[j]


def _check_precision(Icc: np.ndarray, S: np.ndarray) -> None:
    """Refuse sums that double precision cannot integrate: a cell whose data alone reach a
    chi-square ``S^2 / I`` past :data:`~fluxpilot.inference.location.SIGNAL_LIMIT` against a
    zero flux (a pair's log evidence then carries over 1e13 nats, and its moments and KL
    lose to rounding what they hold: at 1e18 the sds came out 0 and the KL -123), or whose
    flux ``S / I`` passes :data:`~fluxpilot.inference.location.RATIO_LIMIT`. ``Icc``: the
    information matrices' diagonals, (flights, C).

    Raises
    ------
    PrecisionError
        Naming the flight and the cell.
    """
    past = _limits(Icc, S)
    _check_ratio(Icc, S, past)
    if past[:, 0].any():
        f = int(np.argmax(past[:, 0]))
        chi2 = np.where(Icc[f] > 0, S[f] ** 2 / np.where(Icc[f] > 0, Icc[f], 1.0), 0.0)
        c = int(np.argmax(chi2))
        raise PrecisionError(
            f"the data's signal reaches a chi-square of {chi2[c]:.3g} against a zero flux at "
            f"cell {c} (flight {f}): beyond {SIGNAL_LIMIT:g} a pair's evidence, moments and KL "
            "lose their digits to rounding in double precision. The noise variance is too "
            "small against the observations' excess over the background: give the sensor's "
            "realistic noise, model error included")


def pair_cells(C: int) -> np.ndarray:
    """The ``C (C - 1) / 2`` unordered pairs ``(a, b)``, ``a < b``, shape (P, 2) int.

    Examples
    --------
    >>> pair_cells(3).tolist()
    [[0, 1], [0, 2], [1, 2]]
    """
    a, b = np.triu_indices(int(C), k=1)
    return np.stack([a, b], axis=1).astype(np.int64)


def add_observation_pairs(info, score, footprint, excess_ppm, obs_var) -> None:
    """Add one observation per flight to the pair sums, in place.

    ``info += k k^T / R`` (the (C, C) information matrix) and ``score += k (c - b) / R``,
    footprints below :data:`~fluxpilot.inference.exact.FOOTPRINT_FLOOR` counting as 0.

    Parameters
    ----------
    info : ndarray, shape (flights, C, C)
    score : ndarray, shape (flights, C)
    footprint : array_like, shape (flights, C)
    excess_ppm : array_like, shape (flights,)
    obs_var : float or array_like, shape (flights,)

    Examples
    --------
    >>> I, S = np.zeros((1, 2, 2)), np.zeros((1, 2))
    >>> add_observation_pairs(I, S, [[0.5, 0.2]], [10.0], 25.0)
    >>> I[0].tolist(), S[0].tolist()
    ([[0.01, 0.004], [0.004, 0.0016]], [0.2, 0.08])
    """
    _check_running_sums(info, score)
    k = usable_footprint(footprint)
    F, C = score.shape
    if k.shape != (F, C) or info.shape != (F, C, C):
        raise ValueError(f"`footprint` {k.shape}, `score` {score.shape} and `info` {info.shape} "
                         "must be (flights, C), (flights, C) and (flights, C, C)")
    w = _add_score(score, k, excess_ppm, obs_var)
    info += w[:, :, None] * k[:, None, :]


def pair_posterior(info, score, *, prior_log_mean: float, prior_log_sd: float,
                   log_prior=None, outer: int = 96, nodes: int = NODES,
                   segment_nodes: int = 24) -> PairPosterior:
    """Exact posterior of two sources at distinct unknown cells (module notes).

    Parameters
    ----------
    info : array_like, shape (flights, C, C)
        The information matrices ``I_ab = sum_i k_i(a) k_i(b) / R_i`` (symmetric, PSD).
    score : array_like, shape (flights, C)
        ``S_a = sum_i k_i(a) (c_i - b) / R_i``.
    prior_log_mean, prior_log_sd : float
        Each source's lognormal flux prior.
    log_prior : array_like, shape (C,), optional
        Per-cell log weights; a pair's prior is ``pi_a pi_b`` normalised over the pairs.
        Uniform by default.
    outer : int
        Trapezoid points of the outer integral (>= 16).
    nodes, segment_nodes : int
        Of the inner one-source integrals (:func:`~fluxpilot.inference.location.location_posterior`).

    Returns
    -------
    PairPosterior

    Raises
    ------
    PrecisionError
        Data so precise against their signal that double precision cannot integrate them
        (:func:`_check_precision`).
    ValueError
        Sums of the wrong shape, not finite, not symmetric positive semi-definite.

    Examples
    --------
    Two cells seen by one observation each, each explaining 200 ppm with footprint 0.8:

    >>> I = np.zeros((1, 3, 3)); S = np.zeros((1, 3))
    >>> for k in ([0.8, 0.0, 0.0], [0.0, 0.8, 0.0]):
    ...     add_observation_pairs(I, S, [k], [200.0], 75.0)
    >>> post = pair_posterior(I, S, prior_log_mean=np.log(100.0), prior_log_sd=np.log(3.0))
    >>> post.pairs[np.argmax(post.p[0])].tolist(), round(float(post.p[0].max()), 6)
    ([0, 1], 1.0)
    """
    I = np.ascontiguousarray(info, dtype=float)
    S = np.ascontiguousarray(score, dtype=float)
    if I.ndim != 3 or S.ndim != 2 or I.shape != S.shape + (S.shape[1],):
        raise ValueError(f"`info` must be (flights, C, C) and `score` (flights, C), got {I.shape} "
                         f"and {S.shape}")
    F, C = S.shape
    if C < 2:
        raise ValueError(f"two sources need at least 2 candidate cells, got {C}")
    if not (np.all(np.isfinite(I)) and np.all(np.isfinite(S))):
        raise ValueError("`info` and `score` must be finite")
    if np.any(np.diagonal(I, axis1=1, axis2=2) < 0) or not np.allclose(I, I.transpose(0, 2, 1)):
        raise ValueError("`info` must be symmetric with a non-negative diagonal")
    outer = int(outer)
    if outer < 16:
        raise ValueError(f"`outer` must be >= 16, got {outer}")
    mu0, s0, logpi_c = _check_prior(prior_log_mean, prior_log_sd, log_prior, C)
    possible = int(np.count_nonzero(np.isfinite(logpi_c)))
    if possible < 2:            # no pair of distinct cells is left (none is refused above)
        raise ValueError(f"`log_prior` leaves {possible} possible cell: two sources need at "
                         "least 2 finite entries")
    pairs = pair_cells(C)
    Iaa = I[:, pairs[:, 0], pairs[:, 0]]
    Iab = I[:, pairs[:, 0], pairs[:, 1]]
    Ibb = I[:, pairs[:, 1], pairs[:, 1]]
    # each pair's likelihood is a Gaussian in its two fluxes only where its 2 x 2 block is
    # positive semi-definite (sums of k k^T / R are, up to rounding); otherwise the exact
    # integral diverges and the quadrature's finite answer (a pair of I_ab = 2 I_aa = 2 I_bb
    # had come out 0.1 % probable) is its truncation's. The tolerance lets sums rounded to
    # six digits through (near-collinear ones exceed the bound by 2e-6 relatively)
    outside = Iab * Iab > Iaa * Ibb * (1.0 + 1e-5) + 1e-300
    if np.any(outside):
        f, q = np.argwhere(outside)[0]
        raise ValueError(f"`info` must be positive semi-definite (a sum of k k^T / R): flight "
                         f"{f}, cells {pairs[q, 0]} and {pairs[q, 1]} have I_ab^2 > I_aa I_bb")
    _check_precision(np.diagonal(I, axis1=1, axis2=2), S)
    lp = logpi_c[pairs[:, 0]] + logpi_c[pairs[:, 1]]
    fin = np.isfinite(lp)
    lp = lp - (lp[fin].max() + math.log(np.sum(np.exp(lp[fin] - lp[fin].max()))))
    out = np.empty((F, len(pairs), 10))
    _pairs_kernel(I, S, pairs, mu0, s0, *_rules(nodes, segment_nodes), outer, out)
    lev = out[..., 0]
    a = lp + lev
    top = a.max(axis=1, keepdims=True)
    logz = top + np.log(np.exp(a - top).sum(axis=1, keepdims=True))
    logp = a - logz
    p = np.exp(logp)
    Sa, Sb = S[:, pairs[:, 0]], S[:, pairs[:, 1]]
    e1, e2, v1, v2, e12 = out[..., 5], out[..., 6], out[..., 7], out[..., 8], out[..., 9]
    ell = Sa * e1 + Sb * e2 - 0.5 * (Iaa * (v1 + e1 * e1) + 2.0 * Iab * e12 + Ibb * (v2 + e2 * e2))
    with np.errstate(invalid="ignore"):
        kl = np.where(p > 0, p * (ell - lev + logp - lp), 0.0).sum(axis=1)
    inclusion = np.zeros((F, C))
    np.add.at(inclusion, (slice(None), pairs[:, 0]), p)
    np.add.at(inclusion, (slice(None), pairs[:, 1]), p)
    return PairPosterior(pairs, p, lev, out[..., 1:3], np.sqrt(out[..., 3:5]), out[..., 5:7],
                         np.sqrt(out[..., 7:9]), inclusion, kl)
