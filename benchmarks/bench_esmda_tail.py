"""Whole-flight ES-MDA far in the prior's tail: the coverage of ``infer``'s 90 % interval, with
and without the step restriction (``assimilation.step_limit``), beside the exact posterior's.

For each true flux, simulates ``--flights`` field logs of the paper scenario along 16
observations around the hotspot (cells (2, 7), (3, 7), (2, 8), (3, 8), (4, 7), (2, 6), (3, 6),
(4, 8), twice), each log seeded with its index, and infers the flux with ``infer_flux``
(ensemble seeded with index + 100) under ``step_limit = 0`` (the conventions' plain update)
and ``step_limit = 3``. Prints how many intervals cover the truth, how many plain runs
``infer`` reports as disagreeing with the exact posterior, and the median ratio of the ES-MDA
median to the exact one.

    python benchmarks/bench_esmda_tail.py [--flights 40] [--fluxes 5,20,...]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from fluxpilot.cli import argtypes
from fluxpilot.config.scenario import PAPER
from fluxpilot.model.footprint import build_footprint
from fluxpilot.survey.infer import infer_flux
from fluxpilot.survey.logs import group_readings
from fluxpilot.survey.simulate import simulate_log

PATH = [(2, 7), (3, 7), (2, 8), (3, 8), (4, 7), (2, 6), (3, 6), (4, 8)] * 2
FLUXES = "5,20,50,100,250,500,1000,2000,5000,20000"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=argtypes.positive_int, default=40)
    ap.add_argument("--fluxes", default=FLUXES, help="comma-separated true fluxes")
    args = ap.parse_args()
    fluxes = [float(v) for v in args.fluxes.split(",") if v.strip()]
    k = build_footprint(PAPER)
    held = PAPER.replace(assimilation=replace(PAPER.assimilation, step_limit=3.0))
    p = PAPER.prior
    print(f"paper scenario (prior median {p.median:g}, geometric sd {p.geometric_sd:g}), "
          f"{len(PATH)} observations around the hotspot, {args.flights} flights per flux")
    print(f"{'true flux':>10} {'prior sds':>9} | {'covered: exact':>14} {'plain':>6} "
          f"{'limit 3':>8} | {'plain reported':>14} | {'ES-MDA/exact median: plain':>27} "
          f"{'limit 3':>8}")
    t0 = time.perf_counter()
    for flux in fluxes:
        cover = np.zeros(3, int)
        reported = 0
        ratio = [[], []]
        for i in range(args.flights):
            obs = group_readings(simulate_log(PATH, PAPER, k, flux=flux, rng=i), PAPER)
            for j, s in enumerate((PAPER, held)):
                r = infer_flux(obs, s, rng=i + 100)
                cover[j + 1] += r.enkf.covers(flux)
                if j == 0:
                    reported += any("disagree" in w for w in r.warnings)
                ratio[j].append(r.enkf.median / r.exact.median)
            cover[0] += r.exact.covers(flux)
        sds = (np.log(flux) - p.log_mean) / p.log_sd
        print(f"{flux:>10g} {sds:>+9.2f} | {cover[0]:>14d} {cover[1]:>6d} {cover[2]:>8d} | "
              f"{reported:>14d} | {np.median(ratio[0]):>27.4g} {np.median(ratio[1]):>8.4g}")
    print(f"{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
