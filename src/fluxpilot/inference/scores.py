"""Scores of an ensemble belief: CRPS, KL divergence and entropy of lognormal fits.

All functions are batched: the members are the last axis, every other axis (flights first)
broadcasts. Fluxes are in mg m^-2 s^-1 unless a docstring says otherwise.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from fluxpilot.kernels.fastmath import exp_into

__all__ = ["crps_ensemble", "crps_ensemble_from_log", "crps_lognormal", "entropy_lognormal",
           "kl_normal", "lognormal_fit"]


_LOG_MAX = float(np.log(np.finfo(float).max))   # 709.78: exp overflows to inf above it


@njit(parallel=True, cache=True)
def _crps_sorted_rows(xs, y, take_exp, out):
    # xs: (F, M) sorted along members (of log-values when take_exp); y: (F,)
    F, M = xs.shape
    inv_m2 = 1.0 / (M * M)
    for f in prange(F):
        x = np.empty(M)
        if take_exp and xs[f, M - 1] > _LOG_MAX:
            # exp_into saturates at exp(709): the member's own exp is inf, and the score
            # is numpy's nan (inf - inf), not a finite -9e306 a reward would pass on
            out[f] = np.nan
            continue
        if take_exp:
            exp_into(xs[f], x, np.empty(M, dtype=np.int64))
        else:
            x[:] = xs[f]
        absdev = 0.0
        spread = 0.0
        for m in range(M):
            absdev += abs(x[m] - y[f])
            # weight (2k - M - 1) for 1-based rank k = m + 1; shifted by the smallest member so
            # that a degenerate ensemble's spread is exactly 0
            spread += (2 * m + 1 - M) * (x[m] - x[0])
        out[f] = max(absdev / M - spread * inv_m2, 0.0)


def _crps(values, observation, take_exp: bool):
    x = np.asarray(values, dtype=float)
    y = np.asarray(observation, dtype=float)
    if x.ndim == 0 or x.shape[-1] == 0:
        raise ValueError(f"`ensemble` needs a members axis with >= 1 member, got shape {x.shape}")
    try:
        lead = np.broadcast_shapes(x.shape[:-1], y.shape)
    except ValueError:
        raise ValueError(f"ensemble shape {x.shape} and observation shape {y.shape} are not "
                         "compatible: the observation broadcasts against ensemble[..., 0]") from None
    x = np.broadcast_to(x, lead + x.shape[-1:]).reshape(-1, x.shape[-1])
    xs = np.sort(x, axis=-1)  # numpy's vectorised sort beats a compiled one on short rows
    yy = np.ascontiguousarray(np.broadcast_to(y, lead).ravel())
    out = np.empty(xs.shape[0])
    _crps_sorted_rows(xs, yy, take_exp, out)
    return out.reshape(lead)


def crps_ensemble(ensemble, observation):
    """Continuous ranked probability score of an ensemble against an observed value.

    The empirical-CDF form (what ``properscoring.crps_ensemble`` computes, not the "fair" one):

    .. math:: \\mathrm{CRPS} = \\frac{1}{N}\\sum_i |X_i - y| - \\frac{1}{2N^2}\\sum_{i,j}|X_i - X_j|

    computed in O(N log N) by sorting: with :math:`X_{(1)} \\le \\dots \\le X_{(N)}`,
    :math:`\\sum_{i,j}|X_i - X_j| = 2\\sum_k (2k - N - 1) X_{(k)}`.

    Parameters
    ----------
    ensemble : array_like, shape (..., members)
        Ensemble values (e.g. flux, mg m^-2 s^-1).
    observation : array_like, shape (...)
        Verifying value(s), broadcast against ``ensemble[..., 0]``.

    Returns
    -------
    ndarray, shape (...)
        CRPS in the unit of the ensemble; >= 0, and 0 only for a degenerate ensemble at the
        observation.

    References
    ----------
    Hersbach (2000), Weather and Forecasting 15, 559-570.

    Examples
    --------
    >>> float(crps_ensemble([250.0, 250.0, 250.0], 250.0))
    0.0
    >>> round(float(crps_ensemble([1.0, 2.0, 3.0], 2.0)), 6)   # 2/3 - 8/18
    0.222222
    """
    return _crps(ensemble, observation, take_exp=False)


def crps_ensemble_from_log(log_ensemble, observation):
    """CRPS of the ensemble ``exp(log_ensemble)`` against ``observation``.

    Equal to ``crps_ensemble(np.exp(log_ensemble), observation)``, but sorts the logs (exp is
    monotone) and exponentiates inside the compiled pass: the form the ``crps`` reward uses on
    (flights, members) log-flux ensembles. A member past exp's range (a log above 709.78)
    gives nan, as the exp's inf does there.

    Examples
    --------
    >>> u = np.log([[200.0, 250.0, 300.0]])
    >>> bool(np.isclose(crps_ensemble_from_log(u, 250.0), crps_ensemble(np.exp(u), 250.0)))
    True
    """
    return _crps(log_ensemble, observation, take_exp=True)


def lognormal_fit(ensemble):
    """Mean and standard deviation (ddof 0) of ln(ensemble) over the members axis.

    Parameters
    ----------
    ensemble : array_like, shape (..., members), > 0

    Returns
    -------
    mean, sd : ndarray, shape (...)
    """
    u = np.log(np.asarray(ensemble, dtype=float))
    return u.mean(axis=-1), u.std(axis=-1)


def kl_normal(mean_q, sd_q, mean_p, sd_p):
    """KL divergence KL(q || p) between two normal distributions (nats); the arrays
    broadcast together.

    Applied to the normal fits of ln(flux) it is the KL between the two lognormal fits:

    .. math:: \\ln\\frac{s_p}{s_q} + \\frac{s_q^2 + (m_q - m_p)^2}{2 s_p^2} - \\frac{1}{2}

    Examples
    --------
    >>> float(kl_normal(0.0, 1.0, 0.0, 1.0))
    0.0
    >>> round(float(kl_normal(1.0, 1.0, 0.0, 1.0)), 3)
    0.5
    """
    mq, sq, mp, sp = (np.asarray(a, dtype=float) for a in (mean_q, sd_q, mean_p, sd_p))
    if np.any(sq < 0) or np.any(sp < 0):     # nan with a warning, or a wrong number
        raise ValueError("`sd_q` and `sd_p` must be >= 0")
    return np.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2.0 * sp**2) - 0.5


def crps_lognormal(mean_log, sd_log, y):
    """CRPS of a lognormal with log-mean ``m`` and log-sd ``s`` at ``y >= 0`` (units of ``y``).

    The closed form of Baran & Lerch (2015, QJRMS 141, 2289), with ``w = (ln y - m) / s``:
    :math:`y (2 \\Phi(w) - 1) - 2 e^{m + s^2/2} (\\Phi(w - s) + \\Phi(s / \\sqrt 2) - 1)`.
    Arrays broadcast. With ``s = 0`` the distribution is a point mass at ``e^m``: ``|y - e^m|``.

    Examples
    --------
    >>> round(float(crps_lognormal(np.log(100.0), np.log(3.0), 250.0)), 3)
    84.193
    """
    from scipy.special import ndtr

    m = np.asarray(mean_log, dtype=float)
    s = np.asarray(sd_log, dtype=float)
    y = np.asarray(y, dtype=float)
    if np.any(s < 0):     # a negative sd went through the closed form: -ln 3 scored -84.19
        raise ValueError("`sd_log` must be >= 0")
    if np.any(y < 0):     # a flux below 0 is none a lognormal scores (it gave nan)
        raise ValueError("`y` must be >= 0")
    with np.errstate(divide="ignore", invalid="ignore"):
        w = (np.log(y) - m) / s
        crps = (y * (2.0 * ndtr(w) - 1.0)
                - 2.0 * np.exp(m + 0.5 * s * s) * (ndtr(w - s) + ndtr(s / np.sqrt(2.0)) - 1.0))
    # a point mass: w is +-inf (the form's limit) or, at y = e^m, 0/0
    return np.where(s == 0, np.abs(y - np.exp(m)), crps)[()]


def entropy_lognormal(mean_log, sd_log):
    """Differential entropy (nats) of a lognormal with log-mean ``m`` and log-sd ``s`` (arrays
    broadcast together).

    :math:`H = m + \\tfrac12 \\ln(2 \\pi e s^2)`, for the flux in mg m^-2 s^-1. H falls when the
    median falls as well as when the spread does.

    Examples
    --------
    >>> from scipy import stats
    >>> h = entropy_lognormal(np.log(100.0), np.log(3.0))
    >>> bool(np.isclose(h, stats.lognorm(s=np.log(3.0), scale=100.0).entropy()))
    True
    """
    m = np.asarray(mean_log, dtype=float)
    s = np.asarray(sd_log, dtype=float)
    if np.any(s < 0):     # s**2 had scored -0.5 as +0.5
        raise ValueError("`sd_log` must be >= 0")
    return m + 0.5 * np.log(2.0 * np.pi * np.e * s**2)
