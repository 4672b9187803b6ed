"""How much lower could a one-cell flight's flux CRPS be if the drone knew the truth?

The clairvoyant (:class:`fluxpilot.agents.clairvoyant.ClairvoyantTeacher`) is told each
survey flight's source cell and true flux, which no policy is: before every move it scores
each path of H one-cell moves by ln P(true cell) after the path's expected observations in
the true world, and flies the first move of the best. It is a heuristic, not the optimal
clairvoyant policy, so it bounds nothing; it shows how much knowing where the source is can
buy a flight that moves one cell per observation, beside what the one-cell planners and a
trained policy reach. (At H = 2 it is PPO's ``--teacher clairvoyant``; the study's PPO is
taught by infotaxis.)

Every policy is flown on the same flights from every named start of the ``survey``
scenario (one stream of ``--seed`` per start, true fluxes from the prior; the same streams
as ``bench_ppo_settings.py``), so differences are paired::

    python benchmarks/bench_oracle.py [--flights 1000] [--horizons 1,2,3]
                                      [--starts upwind,downwind] [--run RUN_DIR] [--no-path]

``--run`` adds a trained run's policy, e.g. the survey study's PPO (``STUDY_DIR/runs/ppo``).
Prints per start the final flux CRPS (mg m^-2 s^-1, mean +- sem), its ratio to infotaxis's
with the paired difference's sem, and P(true cell). Cost per 1,000 flights and start on the
2-core machine: horizon 1 about 3 s, 2 about 10 s, 3 about a minute (5^H paths).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from fluxpilot.agents import get_policy
from fluxpilot.agents.base import BasePolicy
from fluxpilot.agents.clairvoyant import ClairvoyantTeacher
from fluxpilot.cli import argtypes
from fluxpilot.config import SURVEY
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import evaluate
from fluxpilot.experiments.survey_study import START_ORDER


class _Revealing(SamplingDynamics):
    """The survey dynamics, keeping the state of the flights it last observed: what the
    clairvoyant reads the truth from (``evaluate`` observes the state before every act)."""

    state = None

    def observation(self, state):
        self.state = state
        return super().observation(state)


class Clairvoyant(BasePolicy):
    """The clairvoyant as a policy of ``evaluate``: it reads the flights' state, truth
    included, from ``world``, the dynamics ``evaluate`` flies. It draws nothing, so the
    evaluation's streams stay those of every other policy."""

    def __init__(self, world: _Revealing, horizon: int):
        self.name = f"clairvoyant (H {horizon})"
        self.world = world
        self.teacher = ClairvoyantTeacher(world.scenario, horizon)

    def act(self, observation, action_mask, rng):
        return self.teacher.moves(self.world.state)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=argtypes.positive_int, default=1000,
                    help="flights per (policy, start)")
    ap.add_argument("--horizons", default="1,2,3", help="comma-separated clairvoyant horizons")
    ap.add_argument("--starts", default=",".join(START_ORDER), help="named starts")
    ap.add_argument("--seed", type=argtypes.seed, default=777, help="the evaluation's streams")
    ap.add_argument("--run", default=None, help="also fly this run folder's policy")
    ap.add_argument("--no-path", action="store_true", help="leave infotaxis-path out")
    args = ap.parse_args()
    starts = args.starts.split(",")
    unknown = [s for s in starts if s not in SURVEY.starts]
    if unknown:
        ap.error(f"unknown start(s) {', '.join(unknown)}; known: {', '.join(SURVEY.starts)}")
    world = _Revealing(SURVEY, None)
    policies = [get_policy("infotaxis", SURVEY, None)]
    if not args.no_path:
        policies.append(get_policy("infotaxis-path", SURVEY, None))
    if args.run is not None:
        from fluxpilot.experiments.runs import load_run
        policies.append(load_run(args.run).policy())
    policies += [Clairvoyant(world, int(h)) for h in args.horizons.split(",")]
    print(f"{args.flights:,} flights per start (seed {args.seed}), true fluxes from the prior; "
          "final flux CRPS (mg m^-2 s^-1), its ratio to infotaxis's, P(true cell)", flush=True)
    for start in starts:
        base = None
        for policy in policies:
            t = time.perf_counter()
            r = evaluate(policy, world, SURVEY.starts[start], flights=args.flights,
                         flux="prior", rng=np.random.default_rng(args.seed), start_name=start)
            c = r.final_crps
            base = c if base is None else base
            d = c - base
            print(f"{start:>9} {policy.name:<20} {c.mean():6.2f} +- "
                  f"{c.std(ddof=1) / math.sqrt(c.size):.2f}   ratio {c.mean() / base.mean():.3f}"
                  f" (paired sem {d.std(ddof=1) / math.sqrt(d.size):.2f})   P(true cell) "
                  f"{r.final['p_true_cell'].mean():.3f}   {time.perf_counter() - t:.0f} s",
                  flush=True)


if __name__ == "__main__":
    main()
