"""Data assimilation of concentration observations into a lognormal flux belief.

Design note. The belief is an ensemble of log-fluxes ``u = ln(flux)`` shaped
(flights, members). The forward model is linear in the flux, so the prediction of member ``m``
at a cell with unit footprint ``k`` (ppm per mg m^-2 s^-1) is ``y_m = b + k exp(u_m)``.

Each observation is assimilated by an iterative ensemble Kalman filter of the ES-MDA kind
(Emerick & Reynolds 2013) with ``N_a`` iterations of inflation ``alpha``::

    y_m  = b + k exp(u_m)
    K    = cov(u, y) / (var(y) + alpha R)          # members' moments, ddof 0
    u_m <- u_m + K (c + sqrt(alpha R) z_m - y_m),   z_m ~ N(0, 1) fresh per iteration

The forward model is exponential in ``u``. When an observation lies far outside what the
ensemble predicts (a true flux deep in the prior's tail), the linear update extrapolates that
exponential from where the members are and overshoots by orders of magnitude; later
iterations, each a near-full step because the members' spread dwarfs ``alpha R``, cannot
bring it back (from above, a step moves ln(flux) by about -1). The batched update can
therefore restrict the step (Le, Emerick & Reynolds 2016, "An adaptive ensemble smoother
with multiple data assimilation for assisted history matching", SPE J. 21): an iteration
that would move the members' mean ln(flux) by more than ``step_limit`` (3, a factor e^3 =
20) gets a larger inflation, just large enough to move it by ``step_limit``, and
iterations continue until ``sum 1/alpha_i`` reaches its planned value ``iterations /
alpha`` (at most ``max_steps``). The whole-flight update (:func:`esmda_flight`) restricts
the same way with one inflation for all of a flight's observations.
Within the paper's regime (true fluxes 200-300 under its prior) no step is restricted, so the
update is the paper's 4 iterations of alpha = 4, bit for bit; ``step_limit=0`` turns the
restriction off. The functions here restrict by default (:data:`STEP_LIMIT`); a scenario
does not (``assimilation.step_limit = 0``, the paper's conventions, which have no such
rule) unless its file sets one.

For one scalar observation per flight the gain is a scalar, so there is no matrix inverse; the
batched kernel (:func:`esmda_update`) runs all flights in parallel, each with its own random
stream seeded from the caller's generator. :func:`esmda_update_reference` is the same update
written plainly in numpy, for tests and the benchmark. :func:`esmda_sequential` assimilates
a flight's observations one after the other, as the drone takes them (the paper's scheme);
:func:`esmda_flight` assimilates them all at once (a whole field log). The exact Bayesian
posterior (:mod:`fluxpilot.inference.exact`) is the yardstick for all three.

Notation: the public API says ``log_flux``, ``obs_ppm``, ``footprint``, ``obs_var``; the
kernels use the paper's ``u``, ``c``, ``k``, ``R``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from fluxpilot.errors import check_count
from fluxpilot.kernels import streams as fr
from fluxpilot.kernels.fastmath import exp_into

__all__ = [
    "TAIL_SDS",
    "Analysis",
    "check_data",
    "esmda_flight",
    "esmda_sequential",
    "esmda_update",
    "esmda_update_reference",
    "prior_log_ensemble",
]

# Flights per parallel work item: big enough to amortise the scratch allocation, small enough
# to balance two or more threads. Results never depend on it (one random stream per flight).
_CHUNK = 64
STEP_LIMIT = 3.0
"""Default largest move of the members' mean ln(flux) in one ES-MDA iteration (notes)."""
MAX_STEPS = 100
"""Default cap on the iterations of one observation's (restricted) update."""
TAIL_SDS = 2.5
"""Prior sds of ln flux between the prior median and a true flux beyond which an evaluation
without the exact posterior is not trusted: on 16 hotspot observations of the paper scenario
the plain update's 90 % interval covered a truth 2.7 sds out in 1 or 9 of 40 flights (below,
above) and one 2.1 sds above in 35 (``benchmarks/bench_esmda_tail.py``)."""


@dataclass(frozen=True)
class Analysis:
    """Result of one assimilation step.

    Attributes
    ----------
    log_flux : ndarray, shape (flights, members)
        Updated ensemble of ln(flux / (mg m^-2 s^-1)).
    mean, sd : ndarray, shape (flights,)
        Mean and ddof-0 standard deviation of ``log_flux`` over the members.
    steps : ndarray of int, shape (flights,) or None
        ES-MDA iterations each flight took for its last observation: the planned number,
        or more where steps were restricted (module notes); ``None`` where not counted.
    """

    log_flux: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    steps: np.ndarray | None = None


def prior_log_ensemble(median: float, geometric_sd: float, flights: int, members: int,
                       rng: np.random.Generator) -> np.ndarray:
    """Draw a lognormal prior ensemble of log-fluxes, shape (flights, members).

    ``u = ln(median) + ln(geometric_sd) z`` with ``z ~ N(0, 1)``; fluxes in mg m^-2 s^-1.
    """
    if not (math.isfinite(median) and median > 0):   # a nan had given a nan belief
        raise ValueError(f"`median` must be a finite number > 0, not {median!r}")
    if not (math.isfinite(geometric_sd) and geometric_sd > 1):   # as Prior's
        raise ValueError(f"`geometric_sd` must be a finite number > 1, not {geometric_sd!r}")
    z = fr.standard_normal(rng, (check_count(flights, "flights"),
                                 check_count(members, "members")))
    return math.log(median) + math.log(geometric_sd) * z


@njit(inline="always")
def _inflation(left, alpha, cov_uy, var_y, mean_innov, R, step_limit, last):
    """Inflation of the next iteration, given the budget ``left`` of sum 1/inflation.

    ``alpha`` while the budget allows a full step, then the remainder. A step that would
    move the members' mean ln(flux) by more than ``step_limit`` is restricted: its inflation
    is raised until the move is ``step_limit`` (the budget then lasts more iterations). The
    ``last`` step allowed spends whatever is left.
    """
    full = left > 1.0 / alpha - 1e-12
    a = alpha if full else 1.0 / left
    if last:
        return 1.0 / left if left > 1.0 / alpha + 1e-12 else a
    if step_limit > 0.0:
        need = (abs(cov_uy * mean_innov) / step_limit - var_y) / R
        if need > a:
            return need
    return a


@njit(parallel=True, cache=True)
def _esmda_kernel(u, d, k, R, alpha, iterations, step_limit, max_steps, seeds, mean_out,
                  sd_out, steps_out):
    # u: (F, M) updated in place; d = c - background: (F,); k: (F,); R: (F,).
    F, M = u.shape
    nchunks = (F + _CHUNK - 1) // _CHUNK
    budget = iterations / alpha            # sum of 1 / inflation over the iterations
    for ch in prange(nchunks):
        s = np.empty(4, dtype=np.uint64)
        e = np.empty(M)
        z = np.empty(M)
        bits = np.empty(M, dtype=np.int64)
        for f in range(ch * _CHUNK, min(F, (ch + 1) * _CHUNK)):
            fr.seed_state(seeds[f], s)
            uf = u[f]
            kf = k[f]
            df = d[f]
            aR = alpha * R[f]
            sq = math.sqrt(aR)
            used = 0.0
            steps = 0
            while budget - used > 1e-9:
                exp_into(uf, e, bits)  # e = exp(u): the members' fluxes
                # moments of (u, e), shifted by member 0 for round-off safety
                u0 = uf[0]
                e0 = e[0]
                su = 0.0
                se = 0.0
                sue = 0.0
                see = 0.0
                for m in range(M):
                    du = uf[m] - u0
                    de = e[m] - e0
                    su += du
                    se += de
                    sue += du * de
                    see += de * de
                mu = su / M
                me = se / M
                cov_uy = kf * (sue / M - mu * me)
                var_y = kf * kf * (see / M - me * me)
                a = _inflation(budget - used, alpha, cov_uy, var_y, df - kf * (e0 + me), R[f],
                               step_limit, steps == max_steps - 1)
                # the members' perturbations, drawn in member order before the update
                # (the same numbers as drawn inside it), which then vectorises
                fr.normals_into(s, z)
                if a == alpha:               # the paper's iteration, bit for bit
                    gain = cov_uy / (var_y + aR)
                    for m in range(M):
                        uf[m] += gain * (df + sq * z[m] - kf * e[m])
                else:
                    gain = cov_uy / (var_y + a * R[f])
                    sa = math.sqrt(a * R[f])
                    for m in range(M):
                        uf[m] += gain * (df + sa * z[m] - kf * e[m])
                used += 1.0 / a
                steps += 1
            steps_out[f] = steps
            u0 = uf[0]
            su = 0.0
            suu = 0.0
            for m in range(M):
                du = uf[m] - u0
                su += du
                suu += du * du
            mu = su / M
            mean_out[f] = u0 + mu
            sd_out[f] = math.sqrt(max(suu / M - mu * mu, 0.0))


def _as_flights(name: str, value, flights: int) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        return np.full(flights, float(a))
    if a.shape != (flights,):
        raise ValueError(f"`{name}` must be a scalar or shaped (flights,) = ({flights},), "
                         f"got shape {a.shape}")
    return np.ascontiguousarray(a)


def check_data(obs_ppm=(), obs_var=None, footprint=(), background_ppm: float = 0.0) -> None:
    """Observations, footprints and the background finite, footprints >= 0, error variances
    (where given) finite and > 0 (ValueError naming the argument otherwise): a NaN or an
    infinity would pass through an update into the ensemble. Shared by the scalar and the
    vector updates."""
    for name, a in (("obs_ppm", obs_ppm), ("footprint", footprint)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"`{name}` must be finite")
    # ppm per unit flux: a negative one is no plume (and had been assimilated as one)
    if not np.all(np.asarray(footprint, dtype=float) >= 0):
        raise ValueError("`footprint` must be >= 0 (ppm per mg m^-2 s^-1)")
    if not np.isfinite(background_ppm):
        raise ValueError(f"`background_ppm` must be finite, got {background_ppm}")
    if obs_var is not None and not np.all((np.asarray(obs_var) > 0) & np.isfinite(obs_var)):
        raise ValueError("`obs_var` must be finite and > 0")


def _check_ensemble(log_flux, finite: bool = True) -> np.ndarray:
    u = np.asarray(log_flux, dtype=float)
    if u.ndim != 2 or u.shape[1] < 2:
        raise ValueError("`log_flux` must be shaped (flights, members) with members >= 2, "
                         f"got shape {u.shape}")
    if finite and not np.all(np.isfinite(u)):   # one member's nan had made the moments nan
        raise ValueError("`log_flux` must be finite")
    return u


def iteration_settings(iterations, alpha, max_steps) -> tuple[int, float, int]:
    """ES-MDA's iteration settings, checked: iterations >= 1, the inflation > 0 (default:
    the iterations), a step budget of at least the iterations. ValueError otherwise."""
    iterations = check_count(iterations, "iterations")
    alpha = float(iterations if alpha is None else alpha)
    if not 0 < alpha < math.inf:
        raise ValueError(f"`alpha` must be finite and > 0, got {alpha}")
    max_steps = check_count(max_steps, "max_steps")
    if max_steps < iterations:
        raise ValueError(f"`max_steps` must be >= iterations ({iterations}), got {max_steps}")
    return iterations, alpha, max_steps


def _settings(iterations, alpha, step_limit, max_steps) -> tuple[int, float, float, int]:
    """:func:`iteration_settings` and a scalar step limit >= 0."""
    iterations, alpha, max_steps = iteration_settings(iterations, alpha, max_steps)
    step_limit = float(step_limit)
    if not step_limit >= 0:
        raise ValueError(f"`step_limit` must be >= 0, got {step_limit}")
    return iterations, alpha, step_limit, max_steps


def esmda_update(log_flux, obs_ppm, footprint, *, background_ppm: float, obs_var,
                 iterations: int = 4, alpha: float | None = None,
                 rng: np.random.Generator, out: np.ndarray | None = None,
                 step_limit: float = STEP_LIMIT, max_steps: int = MAX_STEPS) -> Analysis:
    """Assimilate one scalar observation per flight by ES-MDA, all flights at once.

    Parameters
    ----------
    log_flux : array_like, shape (flights, members)
        Prior ensemble of ln(flux), flux in mg m^-2 s^-1. Not modified unless passed as ``out``.
    obs_ppm : array_like, shape (flights,)
        Observed concentration of each flight (ppm, background included).
    footprint : array_like, shape (flights,) or scalar
        Unit footprint of each flight's cell: ppm above background per mg m^-2 s^-1.
    background_ppm : float
        Background concentration (ppm).
    obs_var : float or array_like, shape (flights,)
        Observation error variance R (ppm^2).
    iterations : int
        ES-MDA iterations N_a (>= 1).
    alpha : float, optional
        Inflation of every iteration; defaults to ``iterations`` (so that sum 1/alpha = 1).
    rng : numpy.random.Generator
        Source of the perturbations (one 64-bit seed per flight is drawn from it).
    out : ndarray, optional
        Float64 C-contiguous array of the ensemble's shape to write the result into (may be
        ``log_flux`` itself, for an in-place update).
    step_limit : float
        Largest move of the members' mean ln(flux) per iteration before the step is
        restricted (module notes); 0 turns the restriction off. The default,
        :data:`STEP_LIMIT` (3), is not the paper's update: its conventions have no such rule,
        so pass 0 for it (as every command does, from ``assimilation.step_limit = 0``). The
        two agree bit for bit unless an observation lies far in the prior's tail.
    max_steps : int
        Most iterations one observation may take (>= ``iterations``).

    Returns
    -------
    Analysis
        ``log_flux`` (flights, members), its mean and sd (flights,) and the iterations taken.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> u = prior_log_ensemble(100.0, 3.0, flights=2, members=100, rng=rng)
    >>> a = esmda_update(u, [600.0, 600.0], [0.8, 0.8], background_ppm=400.0, obs_var=75.0,
    ...                  rng=rng)
    >>> bool(np.all(np.abs(np.exp(a.mean) - 250.0) < 25.0))   # 400 + 0.8 * 250 = 600 ppm
    True
    """
    # the batched dynamics' own ensembles: an overflowing one is theirs to report (a flight's
    # non-finite belief), and a scan of every member would cost 2% of the update
    u = _check_ensemble(log_flux, finite=False)
    flights, _ = u.shape
    c = _as_flights("obs_ppm", obs_ppm, flights)
    k = _as_flights("footprint", footprint, flights)
    R = _as_flights("obs_var", obs_var, flights)
    iterations, alpha, step_limit, max_steps = _settings(iterations, alpha, step_limit,
                                                         max_steps)
    check_data(c, R, k, float(background_ppm))
    if out is None:
        out = np.array(u, dtype=float, order="C", copy=True)
    else:
        if out.shape != u.shape or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise ValueError("`out` must be a C-contiguous float64 array of shape "
                             f"{u.shape}")
        if out is not log_flux:
            out[...] = u
    mean = np.empty(flights)
    sd = np.empty(flights)
    steps = np.empty(flights, dtype=np.int64)
    _esmda_kernel(out, c - float(background_ppm), k, R, alpha, iterations, step_limit,
                  max_steps, fr.draw_seeds(rng, flights), mean, sd, steps)
    return Analysis(out, mean, sd, steps)


def esmda_update_reference(log_flux, obs_ppm, footprint, *, background_ppm: float, obs_var,
                           iterations: int = 4, alpha: float | None = None, normals,
                           step_limit: float = STEP_LIMIT, max_steps: int = MAX_STEPS
                           ) -> Analysis:
    """The update of :func:`esmda_update` in plain numpy, with given perturbations.

    Parameters
    ----------
    normals : array_like, shape (flights, steps, members)
        Standard normal perturbations ``z`` of each flight's successive iterations (its own
        stream, as the kernel draws them); ``steps`` must cover the iterations taken.

    Other parameters are those of :func:`esmda_update` (``obs_var`` scalar or (flights,)).
    """
    u = _check_ensemble(log_flux).copy()
    F, M = u.shape
    z = np.asarray(normals, dtype=float)
    c = np.broadcast_to(np.asarray(obs_ppm, dtype=float), (F,))
    k = np.broadcast_to(np.asarray(footprint, dtype=float), (F,))
    R = np.broadcast_to(np.asarray(obs_var, dtype=float), (F,))
    alpha = float(iterations if alpha is None else alpha)
    budget = iterations / alpha
    used = np.zeros(F)
    steps = np.zeros(F, dtype=np.int64)
    active = budget - used > 1e-9
    while active.any():
        y = background_ppm + k[:, None] * np.exp(u)
        du = u - u.mean(axis=1, keepdims=True)
        dy = y - y.mean(axis=1, keepdims=True)
        cov_uy = (du * dy).mean(axis=1)
        var_y = (dy * dy).mean(axis=1)
        left = np.where(active, budget - used, 1.0)
        a = np.where(left > 1.0 / alpha - 1e-12, alpha, 1.0 / left)
        if step_limit > 0:
            need = (np.abs(cov_uy * (c - y.mean(axis=1))) / step_limit - var_y) / R
            a = np.where(need > a, need, a)
        last = steps == max_steps - 1
        a = np.where(last & (left > 1.0 / alpha + 1e-12), 1.0 / left, np.where(
            last, np.where(left > 1.0 / alpha - 1e-12, alpha, 1.0 / left), a))
        gain = cov_uy / (var_y + a * R)
        zi = z[np.arange(F), np.minimum(steps, z.shape[1] - 1)]
        if np.any(active & (steps >= z.shape[1])):
            raise ValueError("`normals` has too few steps for the iterations taken")
        step = gain[:, None] * (c[:, None] + np.sqrt(a * R)[:, None] * zi - y)
        u = np.where(active[:, None], u + step, u)
        used = np.where(active, used + 1.0 / a, used)
        steps += active
        active = budget - used > 1e-9
    return Analysis(u, u.mean(axis=1), u.std(axis=1), steps)


def esmda_sequential(log_flux, obs_ppm, footprint, *, background_ppm: float, obs_var,
                     iterations: int = 4, alpha: float | None = None,
                     rng: np.random.Generator, step_limit: float = STEP_LIMIT) -> Analysis:
    """Assimilate each flight's observations one at a time, in order (the paper's scheme,
    with ``step_limit=0``).

    Each observation is one :func:`esmda_update`; its posterior is the next prior.

    Parameters
    ----------
    log_flux : array_like, shape (flights, members)
        Prior ensemble of ln(flux), flux in mg m^-2 s^-1. Not modified.
    obs_ppm, footprint : array_like, shape (flights, n_obs)
        Observations (ppm) in the order taken, and the unit footprints of their cells.
    obs_var : float or array_like, shape (flights, n_obs)
        Error variance of each observation (ppm^2).
    iterations, alpha, rng, step_limit
        As in :func:`esmda_update`.

    Returns
    -------
    Analysis
        With ``steps`` the most iterations any of its observations took, per flight.
    """
    u = np.array(_check_ensemble(log_flux), dtype=float, order="C", copy=True)
    c = np.atleast_2d(np.asarray(obs_ppm, dtype=float))
    if c.shape[0] != u.shape[0]:
        raise ValueError(f"`obs_ppm` must be shaped (flights, n_obs) with flights = "
                         f"{u.shape[0]}, got {c.shape}")
    k = np.broadcast_to(np.asarray(footprint, dtype=float), c.shape)
    R = np.broadcast_to(np.asarray(obs_var, dtype=float), c.shape)
    a = Analysis(u, u.mean(axis=1), u.std(axis=1), np.zeros(u.shape[0], dtype=np.int64))
    most = a.steps
    for t in range(c.shape[1]):
        a = esmda_update(u, c[:, t], np.ascontiguousarray(k[:, t]), background_ppm=background_ppm,
                         obs_var=np.ascontiguousarray(R[:, t]), iterations=iterations,
                         alpha=alpha, rng=rng, out=u, step_limit=step_limit)
        most = np.maximum(most, a.steps)
    return Analysis(a.log_flux, a.mean, a.sd, most)


def _flight_inflation(c_uy, c_yy, Sigma, d, a0, step_limit):
    """Smallest inflation ``a >= a0`` per flight at which the whole-flight update moves the
    members' mean ln(flux) by at most ``step_limit`` (module notes).

    The mean move is ``m(a) = c_uy^T (c_yy + a Sigma)^-1 d``, ``d`` the mean innovation. In
    the basis that whitens ``Sigma`` and diagonalises ``c_yy`` it is
    ``sum_j p_j q_j / (lam_j + a)``, cheap for any ``a``: bracket by doubling, then bisect
    in ln a (the move falls off like 1/a, so doubling ends).

    c_uy, d : (F, n); c_yy, Sigma : (F, n, n); a0 : (F,). Returns (F,).
    """
    L = np.linalg.cholesky(Sigma)
    Li = np.linalg.inv(L)
    lam, V = np.linalg.eigh(Li @ c_yy @ np.swapaxes(Li, 1, 2))
    pq = (np.einsum("fnj,fn->fj", V, np.einsum("fnp,fp->fn", Li, c_uy))
          * np.einsum("fnj,fn->fj", V, np.einsum("fnp,fp->fn", Li, d)))
    lam = np.maximum(lam, 0.0)   # c_yy is a Gram matrix: round-off below 0 only

    def move(a):
        return np.abs(np.sum(pq / (lam + a[:, None]), axis=1))

    lo = np.asarray(a0, dtype=float)
    need = move(lo) > step_limit
    if not need.any():
        return lo
    hi = lo.copy()
    for _ in range(2000):
        big = move(hi) > step_limit
        if not big.any():
            break
        hi = np.where(big, 2.0 * hi, hi)
    for _ in range(60):   # ln(hi/lo) <= 1400 halves to below 1e-15 relative
        mid = np.sqrt(lo * hi)
        over = move(mid) > step_limit
        lo = np.where(over, mid, lo)
        hi = np.where(over, hi, mid)
    return np.where(need, hi, a0)


def _solve(S: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``S^-1 b`` for the flights' ``S`` (F, n, n) and ``b`` (F, n, M), or a LinAlgError
    that says why ``S`` is singular and what to do instead (numpy's "Singular matrix" alone
    had reached the caller of :func:`esmda_flight`)."""
    try:
        return np.linalg.solve(S, b)
    except np.linalg.LinAlgError:
        raise np.linalg.LinAlgError(
            "ES-MDA's innovation covariance is singular in floating point: one flux makes the "
            "predicted readings' covariance rank one, and the observation noise (obs_var) is "
            "too small beside it (under 1e-16 of the readings' spread) to make it invertible; "
            "assimilate the flight as one observation carrying all its information "
            "(inference.exact.sufficient_statistics: the reading b + score / info with "
            "footprint 1 and variance 1 / info), as fluxpilot infer does") from None


def esmda_flight(log_flux, obs_ppm, footprint, *, background_ppm: float, obs_var,
                 iterations: int = 4, alpha: float | None = None,
                 rng: np.random.Generator, log_bounds: tuple[float, float] | None = None,
                 background_sd_ppm: float = 0.0, step_limit: float = STEP_LIMIT,
                 max_steps: int = MAX_STEPS) -> Analysis:
    """Assimilate all observations of each flight together by ES-MDA.

    Parameters
    ----------
    log_flux : array_like, shape (flights, members)
        Prior ensemble of ln(flux), flux in mg m^-2 s^-1.
    obs_ppm, footprint : array_like, shape (flights, n_obs)
        Observations (ppm) and the unit footprints of their cells (ppm per mg m^-2 s^-1).
    background_ppm : float
        The background concentration (ppm).
    obs_var : float or array_like, shape (flights, n_obs)
        Error variance of each observation (ppm^2); observations are independent.
    iterations, alpha, rng
        As in :func:`esmda_update`.
    log_bounds : (float, float), optional
        Clip the log-flux ensemble to this range after every iteration. Field data far
        outside what the prior expects can otherwise drive members to overflow.
    background_sd_ppm : float
        Prior sd of an unknown background (ppm): the observation errors then share it,
        ``Sigma = diag(R) + sb^2 1 1^T``, and every perturbation adds one common draw.
    step_limit, max_steps
        As in :func:`esmda_update`, with one inflation for all of a flight's observations:
        an iteration that would move the members' mean ln(flux) by more than
        ``step_limit`` gets the inflation that moves it by exactly that much; 0 is plain
        ES-MDA (the default, 3, is not).

    Returns
    -------
    Analysis
        With ``steps`` the iterations each flight took.

    Raises
    ------
    numpy.linalg.LinAlgError
        The noise is too small beside the readings' spread to invert (:func:`_solve` says
        what to assimilate instead).

    Examples
    --------
    Sixteen readings of a flux of 5,000 under a prior of median 100 and geometric sd 3 (3.6
    prior sds out): plain ES-MDA overshoots by orders of magnitude, the restricted update
    lands on the truth in more iterations.

    >>> rng = np.random.default_rng(0)
    >>> u = prior_log_ensemble(100.0, 3.0, flights=1, members=100, rng=rng)
    >>> c = 400.0 + 0.05 * 5000.0 + rng.normal(0.0, 1.0, (1, 16))
    >>> lo, hi = math.log(100.0) - 12 * math.log(3.0), math.log(100.0) + 12 * math.log(3.0)
    >>> kw = dict(background_ppm=400.0, obs_var=1.0, log_bounds=(lo, hi),
    ...           rng=np.random.default_rng(1))
    >>> plain = esmda_flight(u, c, np.full((1, 16), 0.05), step_limit=0.0, **kw)
    >>> bool(np.exp(plain.mean[0]) > 5e4)
    True
    >>> kw["rng"] = np.random.default_rng(1)
    >>> held = esmda_flight(u, c, np.full((1, 16), 0.05), **kw)   # step_limit 3
    >>> round(float(np.exp(held.mean[0])), -2), int(held.steps[0]) > 4
    (5000.0, True)
    """
    u = _check_ensemble(log_flux).copy()
    fr.check_generator(rng)
    if log_bounds is not None and not (len(log_bounds) == 2 and
                                       float(log_bounds[0]) <= float(log_bounds[1])):
        # np.clip with lo > hi had put every member at hi
        raise ValueError(f"`log_bounds` must be (lo, hi) with lo <= hi, got {log_bounds!r}")
    flights, members = u.shape
    c = np.asarray(obs_ppm, dtype=float)
    if c.ndim == 1:
        c = c[None, :]
    if c.shape[0] != flights:
        raise ValueError(f"`obs_ppm` must be shaped (flights, n_obs) with flights = {flights}, "
                         f"got {c.shape}")
    k = np.broadcast_to(np.asarray(footprint, dtype=float), c.shape)
    R = np.broadcast_to(np.asarray(obs_var, dtype=float), c.shape)
    check_data(c, R, k, float(background_ppm))
    if not 0 <= background_sd_ppm < math.inf:
        raise ValueError(f"`background_sd_ppm` must be finite and >= 0, got {background_sd_ppm}")
    iterations, alpha, step_limit, max_steps = _settings(iterations, alpha, step_limit,
                                                         max_steps)
    n = c.shape[1]
    Sigma = R[:, :, None] * np.eye(n) + background_sd_ppm**2          # (F, n, n)
    budget = iterations / alpha              # sum of 1 / inflation over the iterations
    used = np.zeros(flights)
    steps = np.zeros(flights, dtype=np.int64)
    active = np.ones(flights, dtype=bool)
    while active.any():
        y = background_ppm + k[:, :, None] * np.exp(u)[:, None, :]     # (F, n, M)
        A = u - u.mean(axis=1, keepdims=True)                          # (F, M)
        B = y - y.mean(axis=2, keepdims=True)                          # (F, n, M)
        c_uy = np.einsum("fnm,fm->fn", B, A) / members                 # (F, n)
        c_yy = np.einsum("fnm,fpm->fnp", B, B) / members               # (F, n, n)
        left = np.where(active, budget - used, 1.0)
        # the schedule of esmda_update: alpha while the budget allows, then the remainder
        a = np.where(left > 1.0 / alpha - 1e-12, alpha, 1.0 / left)
        last = steps == max_steps - 1
        if step_limit > 0:
            held = _flight_inflation(c_uy, c_yy, Sigma, c - y.mean(axis=2), a, step_limit)
            a = np.where(last, a, held)
        a = np.where(last & (left > 1.0 / alpha + 1e-12), 1.0 / left, a)
        S = c_yy + a[:, None, None] * Sigma
        z = rng.standard_normal(y.shape)
        innov = c[:, :, None] + np.sqrt(a[:, None] * R)[:, :, None] * z - y
        if background_sd_ppm > 0:     # the shared background error, one draw per member
            z0 = rng.standard_normal((flights, 1, members))
            innov = innov + np.sqrt(a)[:, None, None] * background_sd_ppm * z0
        step = np.einsum("fn,fnm->fm", c_uy, _solve(S, innov))
        u = np.where(active[:, None], u + step, u)
        if log_bounds is not None:
            u = np.clip(u, *log_bounds)
        used = np.where(active, used + 1.0 / a, used)
        steps += active
        active = budget - used > 1e-9
    return Analysis(u, u.mean(axis=1), u.std(axis=1), steps)
