"""Greedy planners that aim at the flux itself, against infotaxis, on the survey scenario.

The survey's score is the final flux CRPS; infotaxis maximises the expected information about
(location, flux). Two one-step criteria aimed at the flux alone, each the move whose next
observation leaves the least expected posterior uncertainty of the flux:

* ``flux-variance``: the expected posterior variance of the flux, ``E_y Var[phi | y]``;
* ``flux-crps``: the expected CRPS of the flux posterior against a truth drawn from it,
  ``E_y E_{phi ~ p(.|y)} CRPS(p(.|y), phi) = E_y E|X - X'| / 2`` (X, X' independent draws
  of the posterior after y): the expected final score, were the belief right.

Both on the one-step predictive of infotaxis (:mod:`fluxpilot.agents.infotaxis`): given the
cell c the flux is Gaussian with the posterior's ``E[phi|c]``, ``Var[phi|c]``, and an
observation ``y = k_c phi + e`` updates it as a linear-Gaussian model; the location weights
follow ``y`` through ``N(y; k_c E[phi|c], k_c^2 Var[phi|c] + R)``. Cells whose predictive is
the background alone are merged into one component (moment-matched flux), the 32 most
probable kept; the expectation over y is Gauss-Hermite (20 nodes) on each component (within
0.4% of a fine grid on a test mixture of four components, ``--check``; 0.5-2% with 10
nodes). By the law of total variance ``E_y Var[phi|y] = Var[phi] - Var_y E[phi|y]``, so
the first ranks the moves by ``E_y (E[phi|y])^2``; the second needs the mixture's pairwise
``E|X - X'|``.

Prints each criterion's final flux CRPS and P(true cell) beside infotaxis's on the same
flights (``evaluate``'s streams, those of ``bench_ppo_settings.py``)::

    python benchmarks/bench_flux_criteria.py [--flights 2000] [--seed 777] [--check]

``--check`` only compares both criteria on a mixture of four components with the same
integrals on a fine grid of y (400,001 points).

Measured (2,000 flights per start, seed 777, 2026-12-14, 9 min; CRPS / infotaxis's, P(true
cell)): flux-variance 1.008 / 1.102 / 1.145, P 0.160 / 0.306 / 0.329; flux-crps 0.971 / 1.220
/ 1.187, P 0.178 / 0.307 / 0.334 (infotaxis 82.29 / 47.46 / 43.28, P 0.173 / 0.386 / 0.424).
Both are behind infotaxis from the crosswind and downwind corners and localise worse from
there. The flux CRPS is a localisation score (README, "Why one cell per observation stays near
infotaxis"): a move that sharpens the flux under today's mixture does not pay at the end.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from numba import njit, prange

from fluxpilot.agents import get_policy
from fluxpilot.agents.base import BasePolicy
from fluxpilot.cli import argtypes
from fluxpilot.config import SURVEY
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import evaluate
from fluxpilot.model.grid import DX, DY, HOVER

KEEP = 32
_X, _W = np.polynomial.hermite.hermgauss(20)
_W = _W / math.sqrt(math.pi)               # weights of E f(Z), Z ~ N(0, 1), at sqrt(2) x
_MOVES = np.stack([DX, DY], axis=1)
_SQRT2PI = math.sqrt(2.0 * math.pi)


@njit(inline="always")
def _components(kernels, f, rx, ry, cand, p, mphi, vphi, R, nx, ny, w, mu, s2, m, g, vv):
    """Fill the predictive mixture at receptor (rx, ry): weight ``w``, mean ``mu`` and
    variance ``s2`` of y; flux mean ``m``, gain ``g`` (dE[phi]/dy) and posterior flux
    variance ``vv`` per component. Returns the number of components (at most ``KEEP``)."""
    n = 1
    w[0], mu[0], s2[0], m[0], g[0], vv[0] = 0.0, 0.0, R, 0.0, 0.0, 0.0
    for c in range(cand.shape[0]):
        if p[f, c] <= 0.0:
            continue
        k = kernels[f, rx - cand[c, 0] + nx - 1, ry - cand[c, 1] + ny - 1]
        if k * mphi[f, c] < 1e-3 * math.sqrt(R):            # sees the background only
            w[0] += p[f, c]
            m[0] += p[f, c] * mphi[f, c]
            vv[0] += p[f, c] * (vphi[f, c] + mphi[f, c] ** 2)
            continue
        w[n], mu[n], s2[n] = p[f, c], k * mphi[f, c], k * k * vphi[f, c] + R
        m[n], g[n] = mphi[f, c], vphi[f, c] * k / s2[n]
        vv[n] = vphi[f, c] - g[n] * k * vphi[f, c]
        n += 1
    if w[0] > 0.0:
        m[0] /= w[0]
        vv[0] = max(vv[0] / w[0] - m[0] ** 2, 0.0)
    if n > KEEP:
        order = np.argsort(-w[:n])[:KEEP]
        w[:KEEP], mu[:KEEP], s2[:KEEP] = w[order].copy(), mu[order].copy(), s2[order].copy()
        m[:KEEP], g[:KEEP], vv[:KEEP] = m[order].copy(), g[order].copy(), vv[order].copy()
        n = KEEP
    return n


@njit(inline="always")
def _score(n, w, mu, s2, m, g, vv, lw, crps):
    """Expected ``(E[phi|y])^2`` (``crps`` False; larger is better) or minus the expected
    posterior ``E|X - X'| / 2`` (``crps`` True) over y; ``lw`` (n,) is scratch."""
    total = 0.0
    for i in range(n):
        total += w[i]
    out = 0.0
    for i in range(n):
        if w[i] <= 0.0:
            continue
        for j in range(_X.shape[0]):
            y = mu[i] + math.sqrt(2.0 * s2[i]) * _X[j]
            top = -1e300
            for c in range(n):
                lw[c] = -1e300
                if w[c] > 0.0:
                    lw[c] = math.log(w[c]) - 0.5 * ((y - mu[c]) ** 2 / s2[c] + math.log(s2[c]))
                    top = max(top, lw[c])
            den = 0.0
            for c in range(n):
                lw[c] = math.exp(lw[c] - top) if w[c] > 0.0 else 0.0
                den += lw[c]
            if not crps:
                e = 0.0
                for c in range(n):
                    e += lw[c] * (m[c] + g[c] * (y - mu[c]))
                e /= den
                out += w[i] / total * _W[j] * e * e
                continue
            half = 0.0                # E|X - X'| / 2 of the mixture after y
            for a in range(n):
                if lw[a] <= 0.0:
                    continue
                ma = m[a] + g[a] * (y - mu[a])
                half += lw[a] * lw[a] * math.sqrt(vv[a] / math.pi)     # a with itself
                for b in range(a + 1, n):
                    if lw[b] <= 0.0:
                        continue
                    d = ma - (m[b] + g[b] * (y - mu[b]))
                    s = math.sqrt(vv[a] + vv[b]) + 1e-300
                    z = d / s
                    # E|Z|, Z ~ N(d, s^2), counted for (a, b) and (b, a), halved
                    half += lw[a] * lw[b] * (d * math.erf(z / math.sqrt(2.0))
                                             + 2.0 * s * math.exp(-0.5 * z * z) / _SQRT2PI)
            out -= w[i] / total * _W[j] * half / (den * den)
    return out


@njit(parallel=True)
def _kernel(kernels, x, y, mask, cand, p, mphi, vphi, R, nx, ny, crps, out):
    C = cand.shape[0]
    for f in prange(x.shape[0]):
        w, mu, s2 = np.empty(C + 1), np.empty(C + 1), np.empty(C + 1)
        m, g, vv, lw = np.empty(C + 1), np.empty(C + 1), np.empty(C + 1), np.empty(C + 1)
        for a in range(5):
            out[f, a] = -np.inf
            if mask[f, a]:
                n = _components(kernels, f, x[f] + _MOVES[a, 0], y[f] + _MOVES[a, 1], cand, p,
                                mphi, vphi, R, nx, ny, w, mu, s2, m, g, vv)
                out[f, a] = _score(n, w, mu, s2, m, g, vv, lw, crps)


class FluxCriterion(BasePolicy):
    """The available move of the best one-step flux criterion (module notes)."""

    def __init__(self, obs_var: float, crps: bool):
        self.obs_var, self.crps = float(obs_var), bool(crps)
        self.name = "flux-crps" if crps else "flux-variance"

    def act(self, observation, action_mask, rng):
        post, K = observation.posterior, observation.kernels
        nx, ny = (K.shape[1] + 1) // 2, (K.shape[2] + 1) // 2
        out = np.empty((observation.size, 5))
        _kernel(K, observation.x, observation.y, np.ascontiguousarray(action_mask),
                observation.candidates, np.ascontiguousarray(post.p),
                np.ascontiguousarray(post.mean_flux), np.ascontiguousarray(post.var_flux),
                self.obs_var, nx, ny, self.crps, out)
        a = np.argmax(out, axis=1).astype(np.int64)       # first maximum: lowest index
        return np.where(np.isfinite(out.max(axis=1)), a, HOVER)


@njit
def _score_of(w, mu, s2, m, g, vv, crps):
    return _score(w.shape[0], w, mu, s2, m, g, vv, np.empty(w.shape[0]), crps)


def check() -> None:
    """Both criteria on a four-component mixture against a fine grid of y."""
    from scipy.stats import norm

    w, R = np.array([0.4, 0.3, 0.2, 0.1]), 4.0
    k, mphi, vphi = np.array([0.0, 0.5, 1.0, 2.0]), np.array([10., 20., 5., 8.]), \
        np.array([9., 25., 4., 16.])
    mu, s2 = k * mphi, k * k * vphi + R
    g = vphi * k / s2
    vv = vphi - g * k * vphi
    y = np.linspace(-60.0, 120.0, 400_001)[:, None]
    dens = w * norm.pdf(y, mu, np.sqrt(s2))
    py = dens.sum(axis=1)
    pw, pm = dens / py[:, None], mphi + g * (y - mu)
    second = np.trapezoid(py * np.sum(pw * pm, axis=1) ** 2, y[:, 0])
    d, s = pm[:, :, None] - pm[:, None, :], np.sqrt(vv[:, None] + vv[None, :])
    e_abs = d * (2 * norm.cdf(d / s) - 1) + 2 * s * norm.pdf(d / s)
    half = np.trapezoid(py * 0.5 * np.einsum("ya,yb,yab->y", pw, pw, e_abs), y[:, 0])
    for name, quad, grid in (("E_y (E[phi|y])^2", _score_of(w, mu, s2, mphi, g, vv, False),
                              second),
                             ("E_y E|X - X'| / 2", -_score_of(w, mu, s2, mphi, g, vv, True),
                              half)):
        print(f"{name}: Gauss-Hermite {quad:.6g}, fine grid {grid:.6g} "
              f"({quad / grid - 1:+.2%})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=argtypes.positive_int, default=2000,
                    help="flights per (policy, start)")
    ap.add_argument("--seed", type=argtypes.seed, default=777, help="the evaluation's streams")
    ap.add_argument("--check", action="store_true", help="only check the quadrature")
    args = ap.parse_args()
    if args.check:
        check()
        return
    dyn = SamplingDynamics(SURVEY, None)
    R = SURVEY.sensor.observation_sd_ppm ** 2
    policies = [get_policy("infotaxis", SURVEY, None), FluxCriterion(R, False),
                FluxCriterion(R, True)]
    print(f"{args.flights} flights per start, seed {args.seed}; final flux CRPS (mg m^-2 s^-1)"
          " and its ratio to infotaxis's, P(true cell)")
    for name, start in SURVEY.starts.items():
        base = None
        for pol in policies:
            t = time.perf_counter()
            r = evaluate(pol, dyn, start, flights=args.flights, flux="prior",
                         rng=np.random.default_rng(args.seed), start_name=name)
            crps = r.final_crps.mean()
            base = crps if base is None else base
            print(f"  {name:9s} {pol.name:13s} {crps:7.2f} ({crps / base:.3f})  P "
                  f"{r.final['p_true_cell'].mean():.3f}  ({time.perf_counter() - t:.0f} s)",
                  flush=True)


if __name__ == "__main__":
    main()
