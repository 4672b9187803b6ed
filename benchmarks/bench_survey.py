"""The survey world (issue 9): every planner from every named start on the built-in ``survey``
scenario (a source at an unknown cell of the grid, the wind from 280-360 degrees and
stability B-D drawn per flight, true fluxes from the prior).

Prints the table of final scores (mean +- sem over flights) and the calibration of the 90 %
flux interval against its binomial band, and writes the figures (the location posterior
after observations 1, 4, 8 and 16 of one infotaxis flight; the metric curves by step) to
``--out``::

    python benchmarks/bench_survey.py [--flights 5000] [--seed 0] [--out survey-figures]
                                      [--policies infotaxis,grid]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from fluxpilot.agents import get_policy
from fluxpilot.cli import argtypes
from fluxpilot.config import SURVEY
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import METRICS, evaluate, step_scores
from fluxpilot.viz.figures import save_figure
from fluxpilot.viz.location import location_maps_figure, metric_curves_figure

POLICIES = ("infotaxis", "infotaxis-global", "tomax", "grid", "random", "infotaxis-hop",
            "infotaxis-path")
# (appended last: each policy keeps the random streams of its index)


def one_flight_maps(policy, dyn, start, rng, steps=(1, 4, 8, 16)):
    """Location maps of one flight after the given observations, its cells and its source."""
    maps, cells = {}, []
    first = policy.reset(np.array([start]))
    st = dyn.reset(1, rng, start=first)
    nx, ny = dyn.nx, dyn.ny

    def grab():
        cells.append((int(st.x[0]), int(st.y[0])))
        n = len(cells)
        if n in steps:
            m = np.zeros((nx, ny))
            m[dyn.candidates[:, 0], dyn.candidates[:, 1]] = st.posterior.p[0]
            maps[n] = m

    grab()
    for _ in range(dyn.horizon - 1):
        dyn.step(st, policy.act(dyn.observation(st), dyn.action_mask(st), rng), rng)
        grab()
    return maps, cells, tuple(int(v) for v in dyn.candidates[st.source[0]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=argtypes.positive_int, default=5000)
    ap.add_argument("--seed", type=argtypes.seed, default=0)
    ap.add_argument("--out", default="survey-figures",
                    help="folder for the two figures (default: survey-figures)")
    ap.add_argument("--force", action="store_true", help="replace figures already in --out")
    ap.add_argument("--policies", default=",".join(POLICIES),
                    help="comma-separated policies (default: all); each keeps its random "
                    "streams whichever others run")
    args = ap.parse_args()
    names = [n.strip() for n in args.policies.split(",") if n.strip()]
    unknown = sorted(set(names) - set(POLICIES))
    if unknown:
        ap.error(f"unknown policies {unknown}; choose from {', '.join(POLICIES)}")
    out = Path(args.out)
    figures = (out / "location_maps.png", out / "metric_curves.png")
    there = [str(f) for f in figures if f.exists()]
    if there and not args.force:
        ap.error(f"{', '.join(there)} already there; pass --force to replace, or choose "
                 f"another --out")
    s = SURVEY
    dyn = SamplingDynamics(s, reward=None)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    children = rng.spawn(len(POLICIES) * len(s.starts))
    rows, curves = [], {}
    print(f"survey scenario, {args.flights} flights per (policy, start), true fluxes from the "
          "prior, seed {args.seed}".replace("{args.seed}", str(args.seed)))
    print("flux CRPS in mg m^-2 s^-1, location error in m, s: each row's wall time")
    head = (f"{'policy':>16} {'start':>9} {'flux CRPS':>16} {'P(true cell)':>15} "
            f"{'MAP right':>11} {'loc. error m':>14} {'cover 90%':>10} {'s':>6}")
    print(head)
    for name in names:
        policy = get_policy(name, s, None)
        acc = {m: np.zeros(dyn.horizon) for m in METRICS}
        i = POLICIES.index(name) * len(s.starts)
        for start_name, start in s.starts.items():
            t0 = time.perf_counter()
            r = evaluate(policy, dyn, start, flights=args.flights, flux="prior",
                         rng=children[i], start_name=start_name)
            i += 1
            dt = time.perf_counter() - t0
            c = r.crps_summary
            f = {m: (v.mean(), v.std(ddof=1) / math.sqrt(v.size)) for m, v in r.final.items()}
            rows.append((name, start_name, c, f))
            acc["crps"] += r.crps_by_step / len(s.starts)
            for m in METRICS[1:]:
                acc[m] += r.by_step[m] / len(s.starts)
            print(f"{name:>16} {start_name:>9} {c['mean']:8.2f} +- {c['sem']:5.2f} "
                  f"{f['p_true_cell'][0]:7.3f} +- {f['p_true_cell'][1]:.3f} "
                  f"{f['map_correct'][0]:11.3f} {f['location_error_m'][0]:8.0f} +- "
                  f"{f['location_error_m'][1]:3.0f} {f['coverage_90'][0]:10.3f} {dt:6.1f}",
                  flush=True)
        curves[name] = acc
    band = 1.96 * math.sqrt(0.9 * 0.1 / args.flights)
    print(f"90% interval coverage: the 95% binomial band for {args.flights} flights is "
          f"0.900 +- {band:.3f}")
    for name, start_name, c, f in rows:
        ok = abs(f["coverage_90"][0] - 0.9) <= band
        print(f"  {name:>16} {start_name:>9} {f['coverage_90'][0]:.3f} "
              f"{'inside' if ok else 'OUTSIDE'}")
    # the example: the first of 20 seeded infotaxis flights from downwind that ends with the
    # source's cell above 50 % (an illustration of a flight that finds it, not a typical one)
    for k in range(20):
        maps, cells, src = one_flight_maps(get_policy("infotaxis", s, None), dyn,
                                           s.starts["downwind"],
                                           np.random.default_rng(args.seed + 1 + k))
        if maps[16][src] > 0.5:
            break
    save_figure(location_maps_figure(s, cells, maps, true_cell=src,
                                     title="infotaxis from downwind: the location posterior of "
                                     "a flight that finds its source"),
                figures[0], force=args.force)
    save_figure(metric_curves_figure(curves, title="survey scenario, mean over the three "
                                     "starts"), figures[1], force=args.force)
    print(f"figures: {figures[0]}, {figures[1]}")


if __name__ == "__main__":
    main()
