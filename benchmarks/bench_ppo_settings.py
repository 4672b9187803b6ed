"""The survey study's PPO under other rewards, starts and budgets, against infotaxis.

Each variant is the study's PPO configuration (``fluxpilot reproduce --study survey``: the
``survey-info`` encoder, 128 x 128, 40,960 episodes cloned from infotaxis, a critic that
sees the truth) with some fields changed, trained with seed 0 (unless ``seed`` is one of
them: another training of the same variant) and flown with infotaxis from every named start
on the same held-out flights (one stream per start: paired differences)::

    python benchmarks/bench_ppo_settings.py [--variants location-named,crps-edges]
                                            [--flights 2000] [--seed 777]
    python benchmarks/bench_ppo_settings.py --set '{"reward": "kl-joint", "episodes": 250000}'
    python benchmarks/bench_ppo_settings.py --set '{"episodes": 1000000}' --streams study
    python benchmarks/bench_ppo_settings.py --set '{"seed": 1}' --streams seed,study

``--streams study`` flies the study's own flights (its held-out streams of seed 0, the
numbers of its table for the same policy) instead of one stream of ``--seed`` per start;
the study's rows are scored as summaries, so no paired difference is printed then.
``--streams seed,study`` flies both after one training. The study's streams are flown
``--study-flights`` times per start (default 5,000, the study's), the seed's ``--flights``.

Prints, per variant, the training time, final flux CRPS (mg m^-2 s^-1) and P(true cell) per
start, and the ratio of its CRPS to infotaxis's with the paired difference (mean +- sem).
One variant of 250,000 episodes takes about 6 minutes to train on the 2-core machine, one
of 400,000 about 9.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace

import numpy as np

from fluxpilot.agents import get_policy
from fluxpilot.agents.ppo import ppo_policy, train
from fluxpilot.cli import argtypes
from fluxpilot.config import SURVEY
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.errors import FluxpilotError
from fluxpilot.experiments.evaluation import evaluate
from fluxpilot.experiments.survey_study import START_ORDER, _evaluate_row, _ppo, _streams

_BLIND = {"critic_truth": False}
"""The variants measured before the study's critic saw the truth keep a blind critic."""

VARIANTS = {
    # an earlier study's PPO: the final flux CRPS, training flights from every edge cell
    "crps-edges": {**_BLIND, "reward": "crps-flux", "starts": "edges", "episodes": 250_000},
    "kl-joint-edges": {**_BLIND, "reward": "kl-joint", "starts": "edges", "episodes": 250_000},
    "location-edges": {**_BLIND, "reward": "location", "starts": "edges", "episodes": 250_000},
    "crps-named": {**_BLIND, "reward": "crps-flux", "episodes": 250_000},
    "location-named": {**_BLIND, "episodes": 250_000},
    "crps-named-400k": {**_BLIND, "reward": "crps-flux"},
    "location-named-400k": {**_BLIND},                           # the previous study's PPO
    "location-named-400k-e8": {**_BLIND, "epochs": 8, "minibatches": 8},
    "location-named-400k-ent01": {**_BLIND, "ent_coef": 0.01},
    # infotaxis-path (3 moves ahead) as the teacher; then also its criterion (2 moves ahead)
    # as the actor's input in place of infotaxis's
    "location-named-400k-path-teacher": {**_BLIND, "teacher": "infotaxis-path"},
    "location-named-250k-path": {**_BLIND, "teacher": "infotaxis-path",
                                 "encoder": "survey-path", "episodes": 250_000},
    # the critic also sees the flight's truth (an asymmetric actor-critic)
    "location-named-400k-critic-truth": {},                      # the study's PPO
    "location-named-400k-critic-truth-ent01": {"ent_coef": 0.01},
    "crps-named-400k-critic-truth": {"reward": "crps-flux"},
    # cloned from the clairvoyant teacher (it knows each flight's source and flux) instead
    # of infotaxis
    "location-named-400k-clairvoyant": {"teacher": "clairvoyant"},
}
"""Changes to the study's PPO configuration, by name."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default="location-named,crps-edges",
                    help="comma-separated names: " + ", ".join(VARIANTS))
    ap.add_argument("--set", default=None, metavar="JSON",
                    help="one variant given as PPOConfig fields, instead of --variants")
    ap.add_argument("--flights", type=argtypes.positive_int, default=2000,
                    help="flights per (policy, start) on the --seed streams")
    ap.add_argument("--study-flights", type=argtypes.positive_int, default=5000,
                    help="flights per (policy, start) on the study's streams")
    ap.add_argument("--seed", type=argtypes.seed, default=777, help="the evaluation's streams")
    ap.add_argument("--streams", default="seed",
                    help="seed: one stream of --seed per start (paired differences); study: "
                    "the survey study's own flights; seed,study: both, one training")
    args = ap.parse_args()
    kinds = args.streams.split(",")
    if any(k not in ("seed", "study") for k in kinds):
        ap.error(f"--streams must be seed, study or seed,study, got {args.streams!r}")
    if args.set is not None:
        try:
            custom = json.loads(args.set)
        except json.JSONDecodeError as exc:
            ap.error(f"--set {args.set!r} is not JSON: {exc}")
        if not isinstance(custom, dict):
            ap.error(f"--set must be a JSON object of PPO settings, got {args.set!r}")
        variants = {"custom": custom}
    else:
        unknown = [v for v in args.variants.split(",") if v not in VARIANTS]
        if unknown:
            ap.error(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
        variants = {v: VARIANTS[v] for v in args.variants.split(",")}
    configs = {}
    for vname, changes in variants.items():   # every config checked before any flight
        try:   # --set '{"seed": 1}': another training
            configs[vname] = replace(_ppo(), **{"seed": 0, **changes})
        except (TypeError, ValueError, FluxpilotError) as exc:
            ap.error(f"variant {vname}: {exc}")
    dyn = SamplingDynamics(SURVEY, None)

    def fly(policy, streams):
        out = {}
        for name in START_ORDER:
            start = SURVEY.starts[name]
            if streams == "study":
                # the study's (seed 0) streams of this start on its whole wind range
                row = _evaluate_row(policy, dyn, start, args.study_flights, 1,
                                    *_streams(0, name))
                out[name] = (np.array([row["final_crps"]["mean"]]), row["p_true_cell"]["mean"])
                continue
            r = evaluate(policy, dyn, start, flights=args.flights, flux="prior",
                         rng=np.random.default_rng(args.seed), start_name=name)
            out[name] = (r.final_crps, float(r.final["p_true_cell"].mean()))
        return out

    infotaxis = get_policy("infotaxis", SURVEY, None)
    info = {kind: fly(infotaxis, kind) for kind in kinds}
    for kind in kinds:
        which, n = (("the study's flights", args.study_flights) if kind == "study"
                    else (f"seed {args.seed}", args.flights))
        print(f"{n:,} flights per start ({which}), true fluxes from the prior; "
              "final flux CRPS, P(true cell)")
        print("infotaxis: " + "  ".join(f"{s} {c.mean():.2f}, {p:.3f}"
                                        for s, (c, p) in info[kind].items()), flush=True)
    for vname, cfg in configs.items():
        t = time.perf_counter()
        state = train(SURVEY, cfg)
        dt = time.perf_counter() - t
        policy = ppo_policy(SURVEY, cfg, state.arrays)
        print(f"{vname} ({cfg.reward}, starts {cfg.starts}, {cfg.episodes:,} episodes, "
              f"{cfg.network} {'x'.join(map(str, cfg.hidden))}, seed {cfg.seed}, "
              f"{cfg.epochs} epochs x {cfg.minibatches}, teacher {cfg.teacher}; trained in "
              f"{dt:.0f} s):")
        for kind in kinds:
            if len(kinds) > 1:
                print(f"  on {'the study' if kind == 'study' else 'seed'}'s flights:")
            for s, (c, p) in fly(policy, kind).items():
                ref = info[kind][s][0]
                line = f"  {s:>9}: {c.mean():6.2f}, {p:.3f}   ratio {c.mean() / ref.mean():.3f}"
                if c.size > 1:
                    d = c - ref
                    line += (f"   paired {d.mean():+.2f} +- "
                             f"{d.std(ddof=1) / math.sqrt(d.size):.2f}")
                print(line, flush=True)


if __name__ == "__main__":
    main()
