"""Benchmark: coverage of the 90 % credible interval in simulate-then-infer.

Every flight goes through the field pipeline exactly as ``fluxpilot simulate`` and
``fluxpilot infer`` do: :func:`fluxpilot.survey.simulate.simulate_log` (12 readings per location at
0.1 Hz), the CSV text (:func:`fluxpilot.survey.logs.format_log` / ``parse_log``), waypoint
averaging (``group_readings``) and :func:`fluxpilot.survey.infer.infer_flux` (whole-flight ES-MDA and
the exact posterior). Flights cycle over the baselines grid, tomax, optimal and random and
the three named starts, plus any trained run folders given.

Two settings:

* ``prior``: the true flux of every flight is drawn from the scenario's prior. Then a
  calibrated 90 % credible interval covers the truth in 90 % of flights, whatever the path.
* ``fixed``: the true flux is the scenario's evaluation flux (250 mg m^-2 s^-1), the
  ``simulate --flux 250`` use; a Bayesian interval need not cover a fixed truth at exactly its
  nominal rate (the prior, median 100, pulls the estimates).

Also reported: the coverage of a lognormal fit to the ES-MDA ensemble (mean +- 1.645 sd of
ln flux), the alternative to the ensemble quantiles that ``infer`` uses.

    python benchmarks/bench_coverage.py [--flights 1000] [--seed 0] [RUN ...]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from fluxpilot.cli import argtypes
from fluxpilot.config.scenario import PAPER
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.errors import FluxpilotError
from fluxpilot.experiments.evaluation import rollout
from fluxpilot.experiments.policies import resolve_policy
from fluxpilot.model.footprint import build_footprint
from fluxpilot.survey import logs as fieldlog
from fluxpilot.survey.infer import infer_flux
from fluxpilot.survey.simulate import simulate_log

Z95 = 1.6448536269514722


def coverage(policies, flights: int, *, truth: str, rng: np.random.Generator) -> dict:
    """Coverage counts by method and policy over ``flights`` simulated flights."""
    s = PAPER
    footprint = build_footprint(s)
    dyn = SamplingDynamics(s, reward=None, footprint=footprint)
    starts = list(s.starts.items())
    counts: dict = {}
    for f in range(flights):
        policy = policies[f % len(policies)]
        start_name, start = starts[(f // len(policies)) % len(starts)]
        cells = rollout(policy, dyn, start, flux=s.evaluation.flux, rng=rng)
        flux = (float(np.exp(rng.normal(s.prior.log_mean, s.prior.log_sd))) if truth == "prior"
                else s.evaluation.flux)
        log = simulate_log(cells, s, footprint, flux=flux, rng=rng)
        log = fieldlog.parse_log(fieldlog.format_log(log), s, name="simulated.csv")
        res = infer_flux(fieldlog.group_readings(log, s), s, rng=rng)
        u = res.ensemble_log_flux
        m, sd = float(u.mean()), float(u.std())
        fit = math.exp(m - Z95 * sd) <= flux <= math.exp(m + Z95 * sd)
        for key in ("all", policy.name):
            c = counts.setdefault(key, {"flights": 0, "enkf": 0, "exact": 0, "enkf_fit": 0,
                                        "unconstrained": 0})
            c["flights"] += 1
            c["enkf"] += res.enkf.covers(flux)
            c["exact"] += res.exact.covers(flux)
            c["enkf_fit"] += fit
            c["unconstrained"] += not res.constrained
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", metavar="RUN", help="trained run folders to include")
    ap.add_argument("--flights", type=argtypes.positive_int, default=1000,
                    help="flights per setting (1000 or more for the binomial band the README "
                    "quotes)")
    ap.add_argument("--seed", type=argtypes.seed, default=0)
    args = ap.parse_args()
    policies = [resolve_policy(n).policy for n in ("grid", "tomax", "optimal", "random")]
    try:
        policies += [resolve_policy(r).policy for r in args.runs]
    except FluxpilotError as exc:
        ap.error(str(exc))
    rng = np.random.default_rng(args.seed)
    n = args.flights
    tol = 1.96 * math.sqrt(0.9 * 0.1 / n)
    print(f"coverage of the nominal 90% credible interval, simulate then infer, scenario "
          f"{PAPER.name}, {n} flights per setting, seed {args.seed}")
    print(f"(95% binomial band around 0.900 for {n} flights: +-{tol:.3f})")
    for truth in ("prior", "fixed"):
        t0 = time.perf_counter()
        counts = coverage(policies, n, truth=truth, rng=rng)
        dt = time.perf_counter() - t0
        label = ("true flux drawn from the prior" if truth == "prior"
                 else f"true flux {PAPER.evaluation.flux:g} mg m^-2 s^-1")
        print(f"\n{label} ({dt:.1f} s, {1e3 * dt / n:.1f} ms per flight)")
        print(f"{'policy':>10} {'flights':>8} {'ES-MDA':>8} {'exact':>8} {'ES-MDA fit':>11} "
              f"{'unconstrained':>14}")
        for key, c in counts.items():
            k = c["flights"]
            print(f"{key:>10} {k:>8} {c['enkf'] / k:>8.3f} {c['exact'] / k:>8.3f} "
                  f"{c['enkf_fit'] / k:>11.3f} {c['unconstrained']:>14}")


if __name__ == "__main__":
    main()
