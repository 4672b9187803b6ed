"""The survey study's generalisation rows without the difference in budget.

``fluxpilot reproduce --study survey`` trains PPO on wind from 280-320 degrees only (150,000
episodes, to keep the study within 20 minutes) and compares it, on flights with wind from
320-360 degrees, with the study's PPO trained on all directions (400,000 episodes): that
loss mixes the unseen wind with the smaller budget. This benchmark trains a PPO on all
directions with the generalisation run's own settings and budget (seed 0) and flies it, the
study's two PPO policies and infotaxis on the study's unseen-range flights (the same streams
as the study's rows)::

    python benchmarks/bench_generalisation.py STUDY_DIR [--flights 2000]

Prints final flux CRPS (mg m^-2 s^-1) and P(true cell) per policy and start, and the loss of
the 280-320 policy against the all-directions PPO of the same budget.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from fluxpilot.agents import get_policy
from fluxpilot.agents.ppo import PPOConfig, ppo_policy, train
from fluxpilot.cli import argtypes
from fluxpilot.config import SURVEY
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.runs import load_run
from fluxpilot.experiments.survey_study import START_ORDER, _evaluate_row, _streams, wind_range


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path, help="a finished `fluxpilot reproduce --study survey` "
                    "folder")
    ap.add_argument("--flights", type=argtypes.positive_int, default=2000,
                    help="flights per (policy, start)")
    args = ap.parse_args()
    if not (args.study / "results.json").is_file():
        ap.error(f"{args.study}: not a finished `fluxpilot reproduce --study survey` folder "
                 "(no results.json)")
    settings = json.loads((args.study / "results.json").read_text())["settings"]
    lo, hi = settings["train_range"]
    test = settings["test_range"]
    gen_name = f"ppo-{lo:g}-{hi:g}"
    cfg = PPOConfig(**{k: tuple(v) if isinstance(v, list) else v
                       for k, v in settings["generalisation"].items()})
    t = time.perf_counter()
    state = train(SURVEY, cfg)
    print(f"PPO on all directions, the {gen_name} run's settings: {cfg.episodes:,} episodes "
          f"in {time.perf_counter() - t:.0f} s", flush=True)
    policies = {"ppo (all, same budget)": ppo_policy(SURVEY, cfg, state.arrays),
                gen_name: load_run(args.study / "runs" / gen_name).policy(),
                f"ppo (all, {settings['ppo']['episodes']:,})":
                load_run(args.study / "runs" / "ppo").policy(),
                "infotaxis": get_policy("infotaxis", SURVEY, None)}
    unseen = wind_range(SURVEY, *test)
    dyn = SamplingDynamics(unseen, reward=None)
    print(f"wind {test[0]:g}-{test[1]:g} degrees (unseen by {gen_name}), {args.flights:,} "
          "flights per start, the study's streams; final flux CRPS, P(true cell)")
    crps = {}
    for name, policy in policies.items():
        cells = []
        for start in START_ORDER:
            rng, scoring = _streams(settings["seed"], start, "unseen")
            # the study's curve flights too: their scoring draws come first from the same
            # stream, so the rows it shares with the study are the study's to the bit
            curves = min(settings["curve_flights"], args.flights)
            row = _evaluate_row(policy, dyn, unseen.starts[start], args.flights, curves, rng,
                                scoring)
            crps[name, start] = row["final_crps"]["mean"]
            cells.append(f"{start} {row['final_crps']['mean']:6.2f} +- "
                         f"{row['final_crps']['sem']:.2f}, {row['p_true_cell']['mean']:.3f}")
        print(f"{name:>24}: " + "  ".join(cells))
    same = "ppo (all, same budget)"
    print(f"loss of {gen_name} against the same budget on all directions: " + ", ".join(
        f"{s} {crps[gen_name, s] / crps[same, s] - 1:+.1%}" for s in START_ORDER))


if __name__ == "__main__":
    main()
