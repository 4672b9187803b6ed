"""PPO over hops against infotaxis-hop and one-cell infotaxis on the survey scenario.

The survey study's PPO (``fluxpilot reproduce --study survey``) acts on the five one-cell
moves, as one-cell infotaxis does. ``infotaxis-hop`` may hop 3 cells by transit, as the grid
survey does, and is far ahead of every one-cell policy. This benchmark asks whether a PPO
with the same reach learns to beat it: the study's PPO settings with ``reach = 3``, the
``survey-hops`` encoder and ``infotaxis-hop`` as the teacher (its first 40,960 episodes
cloned), trained with seed 0 on the final flux CRPS from the grid's edge cells (the study's
reward, starts and blind critic when the README's figures were measured; ``--reward
location --starts named --critic-truth`` gives today's), then flown with the two planners
from every named start on the same flights (one held-out stream per start: paired
differences).

    python benchmarks/bench_hops.py [--episodes 150000] [--flights 2000] [--seed 777]
                                    [--reward crps-flux] [--starts edges] [--critic-truth]

Prints final flux CRPS (mg m^-2 s^-1) and P(true cell) per policy and start, and PPO's paired
difference to each planner (mean +- sem over flights).
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace

import numpy as np

from fluxpilot.agents import get_policy
from fluxpilot.agents.ppo import ppo_policy, train
from fluxpilot.cli import argtypes
from fluxpilot.config import SURVEY
from fluxpilot.errors import FluxpilotError
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import evaluate
from fluxpilot.experiments.survey_study import _ppo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=argtypes.positive_int, default=150_000)
    ap.add_argument("--flights", type=argtypes.positive_int, default=2000)
    ap.add_argument("--seed", type=argtypes.seed, default=777, help="the evaluation's streams")
    ap.add_argument("--reward", default="crps-flux", help="the training's final reward")
    ap.add_argument("--starts", choices=("edges", "named"), default="edges",
                    help="where the training flights start")
    ap.add_argument("--critic-truth", action="store_true",
                    help="the critic also sees the flight's truth (the study's PPO today)")
    args = ap.parse_args()
    if args.episodes <= 40_960:
        ap.error(f"--episodes must exceed the 40,960 episodes cloned from infotaxis-hop (about "
                 f"5 minutes alone), got {args.episodes:,}")
    try:
        cfg = replace(_ppo(args.episodes), encoder="survey-hops", teacher="infotaxis-hop",
                      reach=3, reward=args.reward, starts=args.starts,
                      critic_truth=args.critic_truth, seed=0)
    except (ValueError, FluxpilotError) as exc:
        ap.error(str(exc))
    t = time.perf_counter()
    state = train(SURVEY, cfg)
    dt = time.perf_counter() - t
    print(f"PPO over hops: {args.episodes:,} episodes ({cfg.teacher_episodes:,} cloned from "
          f"infotaxis-hop; reward {cfg.reward}, starts {cfg.starts}) in {dt:.0f} s "
          f"({args.episodes / dt:.0f} episodes/s)", flush=True)
    policies = {"ppo-hops": ppo_policy(SURVEY, cfg, state.arrays),
                "infotaxis-hop": get_policy("infotaxis-hop", SURVEY, None),
                "infotaxis": get_policy("infotaxis", SURVEY, None)}
    dyn = SamplingDynamics(SURVEY, None)
    print(f"{args.flights} flights per start, true fluxes from the prior, the same flights for "
          f"every policy (seed {args.seed}); final flux CRPS, P(true cell)")
    for start_name, start in SURVEY.starts.items():
        crps, p = {}, {}
        for name, policy in policies.items():
            r = evaluate(policy, dyn, start, flights=args.flights, flux="prior",
                         rng=np.random.default_rng(args.seed), start_name=start_name)
            crps[name], p[name] = r.final_crps, float(r.final["p_true_cell"].mean())
        line = "  ".join(f"{n} {crps[n].mean():6.2f}, {p[n]:.3f}" for n in policies)
        print(f"{start_name:>9}: {line}")
        for other in ("infotaxis-hop", "infotaxis"):
            d = crps["ppo-hops"] - crps[other]
            print(f"{'':>11}ppo-hops - {other}: {d.mean():+.2f} +- "
                  f"{d.std(ddof=1) / math.sqrt(d.size):.2f} (ratio "
                  f"{crps['ppo-hops'].mean() / crps[other].mean():.3f})")


if __name__ == "__main__":
    main()
