"""How close is the sequential ES-MDA belief to the exact Bayesian posterior?

For flights of the paper scenario along three paths (the information-optimal path from the
upwind start, the grid survey, and the first three cells of the upwind path, where the data are
weak), assimilates each flight's 16 noisy observations one at a time with the batched ES-MDA
kernel (100 members, 4 iterations) and compares the final ensemble with the exact posterior
(quadrature) of the same observations: the relative error of the median and the ratio of the
widths (log-flux sd and the 90 % interval).

    python benchmarks/bench_posterior_gap.py [--flights 1000] [--seed 0]
"""

from __future__ import annotations

import argparse

import numpy as np

from fluxpilot.agents import get_policy
from fluxpilot.cli import argtypes
from fluxpilot.config.scenario import PAPER
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import rollout
from fluxpilot.inference import esmda as A
from fluxpilot.inference.exact import exact_posterior
from fluxpilot.model import sensing
from fluxpilot.model.footprint import build_footprint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=argtypes.positive_int, default=1000)
    ap.add_argument("--seed", type=argtypes.seed, default=0)
    args = ap.parse_args()
    s = PAPER
    footprint = build_footprint(s)
    K = footprint.of(0)
    dyn = SamplingDynamics(s, reward=None, footprint=footprint)

    def path(name):
        return rollout(get_policy(name, s, footprint), dyn, s.starts["upwind"], flux=250.0,
                       rng=np.random.default_rng(0))

    sd = s.sensor.observation_sd_ppm
    bg = s.weather.background_ppm
    paths = {
        "optimal from upwind": path("optimal"),
        "grid survey": path("grid"),
        "upwind, first 3 cells": path("optimal")[:3],
    }
    rng = np.random.default_rng(args.seed)
    F, truth = args.flights, s.evaluation.flux
    print(f"{F} flights per path, true flux {truth:g} mg m^-2 s^-1, "
          f"{s.assimilation.members} members, {s.assimilation.iterations} iterations")
    for name, path in paths.items():
        kk = np.array([K[c] for c in path])
        obs = np.stack([sensing.observe(np.full(F, truth), np.full(F, kc), background_ppm=bg,
                                        sd_ppm=sd, rng=rng) for kc in kk], axis=1)
        u = A.prior_log_ensemble(s.prior.median, s.prior.geometric_sd, F,
                                 s.assimilation.members, rng)
        for t in range(len(path)):
            A.esmda_update(u, obs[:, t], np.full(F, kk[t]), background_ppm=bg, obs_var=sd**2,
                           iterations=s.assimilation.iterations, rng=rng, out=u)
        rel, sd_ratio, w_ratio = np.empty(F), np.empty(F), np.empty(F)
        for f in range(F):
            ex = exact_posterior(obs[f], kk, background_ppm=bg, obs_var=sd**2,
                                   prior_median=s.prior.median,
                                   prior_geometric_sd=s.prior.geometric_sd)
            q = ex.quantile([0.05, 0.95])
            x = np.exp(u[f])
            rel[f] = np.median(x) / ex.median - 1.0
            sd_ratio[f] = u[f].std() / ex.sd_log
            w_ratio[f] = (np.quantile(x, 0.95) - np.quantile(x, 0.05)) / (q[1] - q[0])
        print(f"  {name:>22}: median error mean {rel.mean():+.2%}, mean |.| "
              f"{np.abs(rel).mean():.2%}, 95th pct |.| {np.quantile(np.abs(rel), 0.95):.2%}; "
              f"log-sd ratio (EnKF/exact) median {np.median(sd_ratio):.3f}; "
              f"90% width ratio median {np.median(w_ratio):.3f}")


if __name__ == "__main__":
    main()
