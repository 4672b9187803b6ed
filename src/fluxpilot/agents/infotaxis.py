"""Planners on the belief of a survey: infotaxis and the plume follower on the posterior.

A source at an unknown cell makes the next observation's value uncertain twice over: which
cell emits, and how much. Both planners look one step ahead from each flight's current exact
posterior over (location, flux) (:mod:`fluxpilot.inference.location`), under the flight's
own weather (its plume offset kernel, :mod:`fluxpilot.model.weather`).

**Infotaxis** (Vergassola, Villermaux & Shraiman 2007; in source-term estimation, Ristic et
al. 2016) takes the available move whose observation carries the most expected information
about (location, flux). For a receptor ``r`` the observation is ``y = b + k_r(c) phi + e``;
given the cell ``c`` its predictive is approximated by a Gaussian of mean
``b + k_r(c) E[phi|c]`` and variance ``v_c = k_r(c)^2 Var[phi|c] + R``. The expected gain
splits exactly as ``I(c, phi; y) = I(phi; y | c) + I(c; y)``:

* ``I(phi; y | c) = sum_c p_c ln(v_c / R) / 2``, exact for the Gaussian predictive, not for
  the lognormal-based one it stands for: against the exact posterior it is an upper bound
  (3.48 nats against a true 2.57 for one candidate under the prior with k = 1);
* ``I(c; y)``, the information about the location, is the mutual information of a Gaussian
  mixture, estimated by the pairwise Bhattacharyya estimator of Kolchinsky & Tracey (2017,
  Entropy 19, 361): ``-sum_i p_i ln sum_j p_j exp(-D_B(i, j))``, a lower bound. On survey
  states it ran 30-60 % below a Monte-Carlo estimate (0.208 against 0.329 nats, say): the
  ranking of moves, not the value, is what the planners use.

So the sum bounds the true ``I(c, phi; y)`` neither way (1.36 against 0.92 nats in one
state, 0.036 against 0.065 in another; a review's Monte-Carlo checks, 2026-12-14), and the
ranking is approximate too: against the exact one-step information (quadrature of the
predictive, 2026-12-16) 8 of 134 informative moves on the survey scenario were not the best
one, losing 0.0003 nats a move on average and at most 17% of the best move's information
(39% in one state of a 6 x 4 grid: 0.117 against hovering's 0.191 nats).

Candidates whose predictive is the background alone (``k_r(c) E[phi|c]`` below 1e-3 noise
sd) are merged into one component; of the rest the 64 most probable are kept (the pairwise
sum is quadratic in their number). Ties go to the lowest action index.

**infotaxis-hop** takes the same greedy choice over every cell within the grid survey's hop
(3 cells, Manhattan, on the survey grid), flown to by transit: the battery counts
observations, not distance, and the lawnmower it is compared with hops that far. From the
upwind corner one-cell moves see no candidate's plume for the first observations; hops do.

**infotaxis-path** looks further ahead on one-cell moves: it takes the first move of the path
of ``horizon`` moves (3; fewer near the battery's end) whose observations together carry the
most expected information, ``I(c, phi; y_1..y_H)``, the paths planned open-loop from the
current posterior. Given the cell the H observations' predictive is Gaussian with mean
``k_c E[phi|c]`` and covariance ``Var[phi|c] k_c k_c^T + R I`` (``k_c`` the footprints of
cell c at the H receptors), so both terms keep their one-step forms: the flux term is
``sum_c p_c ln(1 + Var[phi|c] |k_c|^2 / R) / 2``, and the pairwise Bhattacharyya distance
between two components, covariances of rank one above ``R I``, needs only the dot products of
their footprint vectors (the matrix determinant lemma and Woodbury's identity on the 2 x 2
matrix of the pair). One step ahead (``horizon = 1``) it is infotaxis. Each path costs one
one-step evaluation of the mixture, and there are up to 5^H of them; of the components the
``_PATH_KEEP`` most probable are kept. Greedy one-step infotaxis cannot see that a move
which tells little now leads where the next two tell much (a crossing of the plume); the
path's information can.

**tomax** on the posterior flies toward the cell of highest expected concentration,
``E[k_r(c) phi] = sum_c p_c E[phi|c] k_r(c)``, by the rule of the paper world's
:class:`~fluxpilot.agents.baselines.PlumeFollower`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from fluxpilot.agents.base import BasePolicy
from fluxpilot.env.dynamics import Observation
from fluxpilot.model.grid import (DX, DY, HOVER, N_MOVES, is_transit, transit_action,
                                  transit_target)

__all__ = ["GlobalInfotaxis", "HopInfotaxis", "Infotaxis", "PathInfotaxis",
           "expected_concentration", "expected_information_gain", "expected_information_hops",
           "expected_information_paths", "path_moves",
           "expected_information_map", "hop_actions", "hop_index",
           "hop_mask", "reach_offsets"]

_KEEP = 64          # components of the mixture kept for the pairwise estimator
_PATH_KEEP = 32     # the same for a path's (one estimate per path, up to 5^H paths a step)
_NEGLIGIBLE = 1e-12  # a path's candidate below this probability joins the unseen component


@njit(inline="always")
def _mixture_information(w, e, n):
    """The pairwise estimate ``-sum_i p_i ln sum_j p_j exp(-D_B(i, j))`` (nats) over the first
    ``n`` components, weights ``p = w / sum(w)``, ``e[i, j] = exp(-D_B(i, j))``."""
    total = 0.0
    for i in range(n):
        total += w[i]
    mi = 0.0
    for i in range(n):
        if w[i] <= 0.0:
            continue
        s = 0.0
        for j in range(n):
            if w[j] <= 0.0:
                continue
            s += w[j] / total * e[i, j]
        mi -= w[i] / total * math.log(s)
    return mi


@njit(inline="always")
def _eig_at(kernels, f, rx, ry, cand, p, mean_phi, var_phi, R, nx, ny, mu, v, w, e):
    """Expected information (nats) of an observation at (rx, ry) for flight f; ``mu``, ``v``,
    ``w`` (C + 1,) and ``e`` (``_KEEP``, ``_KEEP``) are scratch."""
    C = cand.shape[0]
    # components: one merged background-only component, then the rest
    n = 1
    mu[0] = 0.0
    v[0] = R
    w[0] = 0.0
    within = 0.0
    for c in range(C):
        if p[f, c] <= 0.0:
            continue
        k = kernels[f, rx - cand[c, 0] + nx - 1, ry - cand[c, 1] + ny - 1]
        m = k * mean_phi[f, c]
        if m < 1e-3 * math.sqrt(R):
            w[0] += p[f, c]
            continue
        mu[n] = m
        v[n] = k * k * var_phi[f, c] + R
        w[n] = p[f, c]
        within += p[f, c] * 0.5 * math.log(v[n] / R)
        n += 1
    # keep the _KEEP most probable components
    if n > _KEEP:
        order = np.argsort(-w[:n])[:_KEEP]
        mu2, v2, w2 = mu[order].copy(), v[order].copy(), w[order].copy()
        n = _KEEP
        mu[:n], v[:n], w[:n] = mu2, v2, w2
    # exp(-D_B(i, j)) once per pair: D_B is symmetric, and each order computes the same bits
    for i in range(n):
        if w[i] <= 0.0:
            continue
        for j in range(i, n):
            if w[j] <= 0.0:
                continue
            vs = v[i] + v[j]
            d = (mu[i] - mu[j]) ** 2 / (4.0 * vs) + 0.5 * math.log(
                vs / (2.0 * math.sqrt(v[i] * v[j])))
            e[i, j] = math.exp(-d)
            e[j, i] = e[i, j]
    return within + _mixture_information(w, e, n)


@njit(inline="always")
def _path_info_at(kernels, f, rx, ry, L, cand, p, mean_phi, var_phi, R, nx, ny, k, kk, m, lg,
                  r, w, e):
    """Expected information (nats) of the L observations at (rx[h], ry[h]), h < L, for flight
    f (module notes); ``k`` (C + 1, >= L), ``kk``, ``m``, ``lg``, ``r``, ``w`` (C + 1,) and
    ``e`` (``_PATH_KEEP``, ``_PATH_KEEP``) are scratch."""
    C = cand.shape[0]
    # component 0: every candidate whose plume none of the receptors sees (merged)
    n = 1
    w[0] = 0.0
    kk[0] = 0.0
    m[0] = 0.0
    lg[0] = 0.0
    r[0] = 0.0
    for h in range(L):
        k[0, h] = 0.0
    within = 0.0
    floor = 1e-3 * math.sqrt(R)
    for c in range(C):
        if p[f, c] <= 0.0:
            continue
        seen = False
        q = 0.0
        for h in range(L):
            kh = kernels[f, rx[h] - cand[c, 0] + nx - 1, ry[h] - cand[c, 1] + ny - 1]
            k[n, h] = kh
            q += kh * kh
            if kh * mean_phi[f, c] >= floor:
                seen = True
        # a candidate of negligible probability joins the unseen component: the posterior
        # gives such a cell a flux variance of up to 1e300, whose pair terms overflowed or
        # cancelled to a zero determinant (the path's information then -inf), and its
        # weight bounds what it could add
        if not seen or p[f, c] < _NEGLIGIBLE:
            w[0] += p[f, c]
            continue
        kk[n] = q                                   # |k_c|^2
        m[n] = mean_phi[f, c]
        lg[n] = math.log(1.0 + var_phi[f, c] * q / R)
        r[n] = math.sqrt(0.5 * var_phi[f, c])       # the pair's covariance is R I + U U^T,
        w[n] = p[f, c]                              # U = [r_i k_i, r_j k_j]
        within += p[f, c] * 0.5 * lg[n]
        n += 1
    if n > _PATH_KEEP:
        order = np.argsort(-w[:n])[:_PATH_KEEP]
        k2, kk2, m2, lg2, r2, w2 = (k[order].copy(), kk[order].copy(), m[order].copy(),
                                    lg[order].copy(), r[order].copy(), w[order].copy())
        n = _PATH_KEEP
        k[:n], kk[:n], m[:n], lg[:n], r[:n], w[:n] = k2, kk2, m2, lg2, r2, w2
    for i in range(n):
        if w[i] <= 0.0:
            continue
        for j in range(i, n):
            if w[j] <= 0.0:
                continue
            if i == j:                  # a distribution's Bhattacharyya coefficient with itself
                e[i, i] = 1.0
                continue
            kij = 0.0
            gram = 0.0                  # |k_i|^2 |k_j|^2 - (k_i . k_j)^2, by Lagrange's identity
            for h in range(L):
                kij += k[i, h] * k[j, h]
                for g in range(h):
                    t = k[i, h] * k[j, g] - k[i, g] * k[j, h]
                    gram += t * t
            # the pair's mean covariance is R I + U U^T, U = [r_i k_i, r_j k_j], and the means
            # differ by m_i k_i - m_j k_j: all in the plane of k_i and k_j. In an orthonormal
            # basis of it (from the first non-zero kernel, a = i or j), k_a = (n_a, 0) and
            # k_b = (proj, res), so both the quadratic form and the determinant are sums of
            # terms >= 0 over the 2 x 2 W W^T's eigenvectors: Woodbury's a d - b^2 and its
            # quadratic form had cancelled for a large flux variance, a division by r for none
            a, b = (i, j) if kk[i] > 0.0 else (j, i)
            quad = 0.0
            logdet = 0.0                         # ln det(R I + U U^T) - L ln R
            if kk[a] > 0.0:
                na = math.sqrt(kk[a])
                proj = kij / na
                res = math.sqrt(gram) / na
                d1 = m[a] * na - m[b] * proj
                d2 = -m[b] * res
                ra2, rb2 = r[a] * r[a], r[b] * r[b]
                g11 = ra2 * na * na + rb2 * proj * proj
                g12 = rb2 * proj * res
                g22 = rb2 * res * res
                sc = max(g11, g22, abs(g12))
                mu1 = mu2 = 0.0
                v1, v2 = 1.0, 0.0
                if sc > 0.0:                     # scaled: squares of 1e300 overflow
                    h11, h12, h22 = g11 / sc, g12 / sc, g22 / sc
                    disc = math.sqrt((h11 - h22) * (h11 - h22) + 4.0 * h12 * h12)
                    mu1 = 0.5 * (h11 + h22 + disc) * sc
                    # det W W^T = (r_a r_b n_a res)^2, each factor kept below overflow
                    t = r[a] * r[b] * na * res / math.sqrt(mu1)
                    mu2 = t * t
                    if h11 >= h22:
                        v1, v2 = 0.5 * (h11 - h22 + disc), h12
                    else:
                        v1, v2 = h12, 0.5 * (h22 - h11 + disc)
                    norm = math.sqrt(v1 * v1 + v2 * v2)
                    if norm > 0.0:
                        v1, v2 = v1 / norm, v2 / norm
                    else:                        # W W^T a multiple of I: any basis
                        v1, v2 = 1.0, 0.0
                z1 = v1 * d1 + v2 * d2
                z2 = -v2 * d1 + v1 * d2
                quad = z1 * z1 / (R + mu1) + z2 * z2 / (R + mu2)
                logdet = math.log1p(mu1 / R) + math.log1p(mu2 / R)
            # exp(-D_B), D_B = quad / 8 + ln(det Sigma / sqrt(det Sigma_i det Sigma_j)) / 2
            e[i, j] = math.exp(-quad / 8.0 + 0.25 * (lg[i] + lg[j]) - 0.5 * logdet)
            e[j, i] = e[i, j]
    return within + _mixture_information(w, e, n)


def path_moves(horizon: int) -> np.ndarray:
    """Every sequence of ``horizon`` moves, shape (5^horizon, horizon) int64, in
    lexicographic order of the action indices (the first move slowest)."""
    if int(horizon) < 1:
        raise ValueError(f"`horizon` must be >= 1 move, got {horizon}")
    grids = np.meshgrid(*[np.arange(N_MOVES)] * int(horizon), indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=1).astype(np.int64)


@njit(parallel=True, cache=True)
def _path_kernel(kernels, x, y, left, mask, moves, paths, cand, p, mean_phi, var_phi, R, nx,
                 ny, gain):
    """Per flight and first move, the most information of a path starting with it
    (``gain[f, a]``, -inf where the move is masked); paths are cut to the moves left."""
    F = x.shape[0]
    C = cand.shape[0]
    H = paths.shape[1]
    for f in prange(F):
        k = np.empty((C + 1, H))
        kk = np.empty(C + 1)
        m = np.empty(C + 1)
        lg = np.empty(C + 1)
        r = np.empty(C + 1)
        w = np.empty(C + 1)
        e = np.empty((_PATH_KEEP, _PATH_KEEP))
        rx = np.empty(H, np.int64)
        ry = np.empty(H, np.int64)
        L = min(H, max(left[f], 1))
        for a in range(N_MOVES):
            gain[f, a] = -np.inf
        for q in range(paths.shape[0]):
            if not mask[f, paths[q, 0]]:
                continue
            cut = False                 # a path cut to L moves: once, as the one that hovers
            for h in range(L, H):
                if paths[q, h] != HOVER:
                    cut = True
            if cut:
                continue
            cx, cy = x[f], y[f]
            on = True
            for h in range(L):
                cx += moves[paths[q, h], 0]
                cy += moves[paths[q, h], 1]
                if cx < 0 or cx >= nx or cy < 0 or cy >= ny:
                    on = False
                    break
                rx[h] = cx
                ry[h] = cy
            if not on:
                continue
            g = _path_info_at(kernels, f, rx, ry, L, cand, p, mean_phi, var_phi, R, nx, ny, k,
                              kk, m, lg, r, w, e)
            if g > gain[f, paths[q, 0]]:
                gain[f, paths[q, 0]] = g


def reach_offsets(reach: int) -> np.ndarray:
    """The cell offsets within Manhattan distance ``reach``, shape (n, 2) int64: the five
    moves' first (in action order: +x, -x, +y, -y, hover), then by distance, x, y."""
    first = [(int(dx), int(dy)) for dx, dy in zip(DX, DY)]
    rest = sorted(((dx, dy) for dx in range(-reach, reach + 1) for dy in range(-reach, reach + 1)
                   if 1 < abs(dx) + abs(dy) <= reach), key=lambda d: (abs(d[0]) + abs(d[1]), d))
    return np.array(first + rest, dtype=np.int64)


_MOVES = reach_offsets(1)   # the five moves, in action order


def hop_mask(x, y, offsets: np.ndarray, nx: int, ny: int) -> np.ndarray:
    """Which cells ``(x, y) + offsets`` lie on the grid, shape (flights, n) bool (for
    ``reach_offsets(1)`` the five moves' action mask)."""
    tx = np.asarray(x)[:, None] + offsets[None, :, 0]
    ty = np.asarray(y)[:, None] + offsets[None, :, 1]
    return (tx >= 0) & (tx < nx) & (ty >= 0) & (ty < ny)


def hop_actions(x, y, index, offsets: np.ndarray, ny: int) -> np.ndarray:
    """The dynamics' actions that fly to ``(x, y) + offsets[index]``: the move where it is
    one (the first five offsets are the moves, in action order), else the transit there;
    shape (flights,) int64."""
    index = np.asarray(index, dtype=np.int64)
    tx = np.asarray(x) + offsets[index, 0]
    ty = np.asarray(y) + offsets[index, 1]
    return np.where(index < N_MOVES, index, transit_action(tx, ty, ny)).astype(np.int64)


def hop_index(x, y, actions, offsets: np.ndarray, ny: int) -> np.ndarray:
    """The inverse of :func:`hop_actions`: each action's index into ``offsets``, or -1 where
    it flies further than they reach; shape (flights,) int64."""
    a = np.asarray(actions, dtype=np.int64)
    far = is_transit(a)
    tx, ty = transit_target(np.where(far, a, N_MOVES), ny)
    dx, dy = tx - np.asarray(x), ty - np.asarray(y)
    r = int(np.abs(offsets).max())
    table = np.full((2 * r + 1, 2 * r + 1), -1, np.int64)     # offset -> its index
    table[offsets[:, 0] + r, offsets[:, 1] + r] = np.arange(len(offsets))
    inside = (np.abs(dx) <= r) & (np.abs(dy) <= r)
    hit = table[np.clip(dx + r, 0, 2 * r), np.clip(dy + r, 0, 2 * r)]
    return np.where(far, np.where(inside, hit, -1), a)


@njit(parallel=True, cache=True)
def _eig_reach_kernel(kernels, x, y, offsets, cand, p, mean_phi, var_phi, R, nx, ny, gain,
                      best):
    """Per flight, the expected information at every cell ``(x, y) + offsets[o]`` on the grid
    (``gain[f, o]``, -inf off it) and the first best offset (``best[f]``)."""
    F = x.shape[0]
    C = cand.shape[0]
    for f in prange(F):
        mu = np.empty(C + 1)
        v = np.empty(C + 1)
        w = np.empty(C + 1)
        e = np.empty((_KEEP, _KEEP))
        top = -np.inf
        best[f] = 0
        for o in range(offsets.shape[0]):
            rx = x[f] + offsets[o, 0]
            ry = y[f] + offsets[o, 1]
            if rx < 0 or rx >= nx or ry < 0 or ry >= ny:
                gain[f, o] = -np.inf
                continue
            g = _eig_at(kernels, f, rx, ry, cand, p, mean_phi, var_phi, R, nx, ny, mu, v, w, e)
            gain[f, o] = g
            if g > top:
                top = g
                best[f] = o


@njit(parallel=True, cache=True)
def _eig_map_kernel(kernels, cand, p, mean_phi, var_phi, R, nx, ny, out):
    F = p.shape[0]
    C = cand.shape[0]
    for f in prange(F):
        mu = np.empty(C + 1)
        v = np.empty(C + 1)
        w = np.empty(C + 1)
        e = np.empty((_KEEP, _KEEP))
        for i in range(nx):
            for j in range(ny):
                out[f, i, j] = _eig_at(kernels, f, i, j, cand, p, mean_phi, var_phi, R, nx,
                                       ny, mu, v, w, e)


def expected_information_map(observation: Observation, obs_var: float) -> np.ndarray:
    """Expected information (nats) of an observation at every cell, shape (flights, nx, ny)."""
    K, cand, p, mean_phi, var_phi, nx, ny = _belief(observation)
    out = np.empty((observation.size, nx, ny))
    _eig_map_kernel(K, cand, p, mean_phi, var_phi, _noise_variance(obs_var), nx, ny, out)
    return out


def expected_information_hops(observation: Observation, obs_var: float,
                              offsets: np.ndarray) -> np.ndarray:
    """Expected information (nats) of an observation at each flight's cell + ``offsets``,
    shape (flights, len(offsets)); ``-inf`` off the grid."""
    return _gains(observation, obs_var, offsets)[0]


def expected_information_gain(observation: Observation, obs_var: float) -> np.ndarray:
    """Expected information (nats) about (location, flux) of each move's next observation.

    Parameters
    ----------
    observation : Observation
        With ``kernels``, ``candidates`` and ``posterior`` (a survey with an unknown source).
    obs_var : float
        Observation noise variance R (ppm^2).

    Returns
    -------
    ndarray, shape (flights, 5)
        ``-inf`` for moves that leave the grid.
    """
    return expected_information_hops(observation, obs_var, _MOVES)


def _gains(observation: Observation, obs_var: float, offsets: np.ndarray):
    """Expected information at each flight's cell + ``offsets`` ((flights, n), -inf off the
    grid) and the first best offset of each flight ((flights,) int64)."""
    K, cand, p, mean_phi, var_phi, nx, ny = _belief(observation)
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    if offsets.ndim != 2 or offsets.shape[1] != 2:
        raise ValueError(f"`offsets` must be shaped (n, 2), got {offsets.shape}")
    gain = np.empty((observation.size, len(offsets)))
    best = np.empty(observation.size, np.int64)
    _eig_reach_kernel(K, observation.x, observation.y, offsets, cand, p, mean_phi, var_phi,
                      _noise_variance(obs_var), nx, ny, gain, best)
    return gain, best


def _noise_variance(obs_var) -> float:
    """The observation noise variance R (ppm^2) as a float; > 0 and finite, or a ValueError
    (with 0 or NaN every gain is NaN and every policy would hover)."""
    v = float(obs_var)
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"`obs_var` must be a finite noise variance > 0 (ppm^2), got {obs_var!r}")
    return v


def _belief(observation: Observation):
    """The arrays the compiled kernels index unchecked, checked to fit one another: the
    kernels ``(flights, 2 nx - 1, 2 ny - 1)``, the candidate cells on that grid, the
    posterior's ``p``, ``mean_flux``, ``var_flux`` ``(flights, candidates)`` and the flights'
    cells on the grid; a ValueError naming the array otherwise (a mis-sized one had read out
    of bounds). Returns ``(kernels, candidates, p, mean_flux, var_flux, nx, ny)``."""
    K, cand, post = observation.kernels, observation.candidates, observation.posterior
    F = observation.size
    if K is None or cand is None or post is None:
        raise ValueError("the observation needs `kernels`, `candidates` and `posterior` (a "
                         "survey with a source at an unknown cell)")
    K = np.asarray(K)
    if K.ndim != 3 or K.shape[0] != F or K.shape[1] % 2 == 0 or K.shape[2] % 2 == 0:
        raise ValueError(f"`kernels` must be shaped (flights, 2 nx - 1, 2 ny - 1) with "
                         f"{F} flights, got {K.shape}")
    nx, ny = (K.shape[1] + 1) // 2, (K.shape[2] + 1) // 2
    cand = np.asarray(cand)
    if cand.ndim != 2 or cand.shape[1] != 2 or cand.shape[0] < 1:
        raise ValueError(f"`candidates` must be shaped (candidates, 2), got {cand.shape}")
    if np.any((cand[:, 0] < 0) | (cand[:, 0] >= nx) | (cand[:, 1] < 0) | (cand[:, 1] >= ny)):
        raise ValueError(f"`candidates` must be cells of the kernels' {nx} x {ny} grid")
    arrays = [np.ascontiguousarray(getattr(post, name), dtype=float)
              for name in ("p", "mean_flux", "var_flux")]
    for name, a in zip(("p", "mean_flux", "var_flux"), arrays):
        if a.shape != (F, cand.shape[0]):
            raise ValueError(f"the posterior's `{name}` must be shaped (flights, candidates) "
                             f"= {(F, cand.shape[0])}, got {a.shape}")
    x, y = np.asarray(observation.x), np.asarray(observation.y)
    if x.shape != (F,) or y.shape != (F,) or np.any((x < 0) | (x >= nx) | (y < 0) | (y >= ny)):
        raise ValueError(f"the observation's cells `x`, `y` must be {F} cells of the kernels' "
                         f"{nx} x {ny} grid")
    if np.shape(observation.t) != (F,):
        raise ValueError(f"the observation's `t` must be shaped ({F},), got "
                         f"{np.shape(observation.t)}")
    return (K, np.ascontiguousarray(cand, dtype=np.int64), *arrays, nx, ny)


def expected_information_paths(observation: Observation, obs_var: float, horizon: int,
                               action_mask: np.ndarray) -> np.ndarray:
    """The most expected information (nats) about (location, flux) of the observations along
    any path of ``horizon`` one-cell moves that starts with each move (module notes).

    Parameters
    ----------
    observation : Observation
        With ``kernels``, ``candidates`` and ``posterior`` (a survey with an unknown source).
    obs_var : float
        Observation noise variance R (ppm^2).
    horizon : int
        Moves per path (>= 1); a flight with fewer moves left plans that many.
    action_mask : ndarray (flights, 5) bool
        The moves available now; later moves of a path need only stay on the grid.

    Returns
    -------
    ndarray, shape (flights, 5)
        ``-inf`` for masked moves; with ``horizon = 1`` infotaxis's criterion (up to the
        components kept: ``_PATH_KEEP`` here, ``_KEEP`` there).
    """
    K, cand, p, mean_phi, var_phi, nx, ny = _belief(observation)
    left = (observation.horizon - 1 - np.asarray(observation.t)).astype(np.int64)
    mask = np.asarray(action_mask)
    if mask.shape != (observation.size, N_MOVES):   # the kernel indexes it unchecked
        raise ValueError(f"`action_mask` must be shaped (flights, {N_MOVES}) = "
                         f"({observation.size}, {N_MOVES}), got {mask.shape}")
    if int(horizon) < 1:
        raise ValueError(f"`horizon` must be >= 1 move, got {horizon}")
    gain = np.empty((observation.size, N_MOVES))
    _path_kernel(K, observation.x, observation.y, left,
                 np.ascontiguousarray(mask, dtype=np.bool_), _MOVES, path_moves(horizon),
                 cand, p, mean_phi, var_phi, _noise_variance(obs_var), nx, ny, gain)
    return gain


@njit(parallel=True, cache=True)
def _expected_map(kernels, cand, weight, nx, ny, out):
    F = weight.shape[0]
    for f in prange(F):
        for i in range(nx):
            for j in range(ny):
                out[f, i, j] = 0.0
        for c in range(cand.shape[0]):
            wc = weight[f, c]
            if wc <= 0.0:
                continue
            ci, cj = cand[c, 0], cand[c, 1]
            for i in range(nx):
                for j in range(ny):
                    out[f, i, j] += wc * kernels[f, i - ci + nx - 1, j - cj + ny - 1]


def expected_concentration(observation: Observation) -> np.ndarray:
    """Expected concentration above background (ppm) at every cell, shape (flights, nx, ny).

    ``E[k_r(c) phi] = sum_c p_c E[phi | c] k_r(c)`` under the flight's posterior and kernel.
    A known source has no posterior over cells: a ValueError (``tomax`` takes its footprint
    instead).
    """
    if observation.posterior is None:     # a known source under the flight's weather
        raise ValueError("expected_concentration needs a posterior over candidate cells")
    K, cand, p, mean_phi, _, nx, ny = _belief(observation)
    out = np.empty((observation.size, nx, ny))
    _expected_map(K, cand, p * mean_phi, nx, ny, out)
    return out


def _first_best(gain: np.ndarray) -> np.ndarray:
    """Each flight's move of most ``gain`` ((flights, 5), -inf where unavailable; the first
    maximum, the lowest index, on ties), or hover where no move has a finite gain."""
    a = np.argmax(gain, axis=1).astype(np.int64)
    return np.where(np.isfinite(gain.max(axis=1)), a, HOVER)


class Infotaxis(BasePolicy):
    """Greedy one-step expected information gain about (location, flux) (module notes).

    Parameters
    ----------
    obs_var : float
        The scenario's observation noise variance (ppm^2).
    """

    name = "infotaxis"

    def __init__(self, obs_var: float):
        self.obs_var = _noise_variance(obs_var)

    def act(self, observation: Observation, action_mask, rng):
        if observation.posterior is None:
            raise ValueError("infotaxis needs a source at an unknown cell (a posterior over "
                             "candidate cells); in the paper's world use optimal")
        gain = expected_information_gain(observation, self.obs_var)
        return _first_best(np.where(action_mask, gain, -np.inf))


class PathInfotaxis(BasePolicy):
    """``infotaxis-path``: the first move of the most informative path of ``horizon`` one-cell
    moves (module notes); ties go to the lowest action index.

    Parameters
    ----------
    obs_var : float
        The scenario's observation noise variance (ppm^2).
    horizon : int
        Moves looked ahead (>= 1; 1 is :class:`Infotaxis`, up to the kept components).
    """

    name = "infotaxis-path"

    def __init__(self, obs_var: float, horizon: int):
        if int(horizon) < 1:
            raise ValueError(f"`horizon` must be >= 1 move, got {horizon}")
        self.obs_var = _noise_variance(obs_var)
        self.horizon = int(horizon)

    def act(self, observation: Observation, action_mask, rng):
        if observation.posterior is None:
            raise ValueError("infotaxis-path needs a source at an unknown cell")
        return _first_best(expected_information_paths(observation, self.obs_var, self.horizon,
                                                      action_mask))


class HopInfotaxis(BasePolicy):
    """``infotaxis-hop``: the greedy one-step choice of infotaxis over every cell within
    ``reach`` cells (Manhattan) of the drone, flown to by transit where it is not a neighbour.

    The battery counts observations, not distance (conventions: 16 observations), and the
    grid survey hops up to ``reach`` cells between its observation points (3 on the 10 x 10
    grid with 16 observations; it also flies to its first point before observing). One-cell
    infotaxis against it compares two mobilities as well as two rules; this planner has the
    grid survey's reach. Ties go to the first offset of :func:`reach_offsets`.

    Parameters
    ----------
    obs_var : float
        The scenario's observation noise variance (ppm^2).
    reach : int
        Largest Manhattan distance of a hop (>= 1; 1 is :class:`Infotaxis`).
    ny : int
        The grid's cells along y (transit actions encode the target cell).
    """

    name = "infotaxis-hop"

    def __init__(self, obs_var: float, reach: int, ny: int):
        if int(reach) < 1:
            raise ValueError(f"`reach` must be >= 1 cell, got {reach}")
        self.obs_var = _noise_variance(obs_var)
        self.reach = int(reach)
        self.ny = int(ny)
        self.offsets = reach_offsets(self.reach)

    def act(self, observation: Observation, action_mask, rng):
        if observation.posterior is None:
            raise ValueError("infotaxis-hop needs a source at an unknown cell")
        best = _gains(observation, self.obs_var, self.offsets)[1]
        return hop_actions(observation.x, observation.y, best, self.offsets, self.ny)


class GlobalInfotaxis(BasePolicy):
    """``infotaxis-global``: toward the cell whose observation would carry the most expected
    information, wherever it is, by the shortening-move rule of ``tomax`` (the brighter of
    the moves that shorten the distance, brightness the information here); it hovers there.

    One-step infotaxis sees only the five cells a move reaches; where none of them can see
    any candidate's plume (an upwind corner) its choice is blind. This variant looks at the
    whole grid each step and pays for it: 20 times the information evaluations.
    """

    name = "infotaxis-global"

    def __init__(self, obs_var: float):
        self.obs_var = _noise_variance(obs_var)

    def act(self, observation: Observation, action_mask, rng):
        if observation.posterior is None:
            raise ValueError("infotaxis-global needs a source at an unknown cell")
        from fluxpilot.agents.baselines import toward

        gain = expected_information_map(observation, self.obs_var)
        return toward(gain, observation.x, observation.y)
