"""What ignoring the weather costs (issue 9): a known source, the wind direction drawn per
flight from 280-360 degrees. The tabular agent's (x, y, t) state cannot see the wind; the
plume follower ``tomax`` acts on each flight's measured wind.

Trains the Q-table on the varying-weather world (and, for comparison, on the paper's steady
wind), then evaluates both tables and ``tomax`` in the varying world from the three named
starts::

    python benchmarks/bench_weather_blind.py [--episodes 300000] [--flights 5000] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fluxpilot.agents import get_policy
from fluxpilot.agents.qlearning import QLearningConfig, QTablePolicy, train
from fluxpilot.cli import argtypes
from fluxpilot.config.scenario import PAPER, Weather
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import evaluate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=argtypes.positive_int, default=300_000)
    ap.add_argument("--flights", type=argtypes.positive_int, default=5000)
    ap.add_argument("--seed", type=argtypes.seed, default=0)
    args = ap.parse_args()
    varying = PAPER.replace(name="paper-varying-wind",
                            weather=Weather(wind_direction_deg={"uniform": [280.0, 360.0]}))
    cfg = QLearningConfig(reward="kl", episodes=args.episodes, batch=4096, seed=args.seed)
    tables = {}
    for name, s in (("table trained on the varying wind", varying),
                    ("table trained on the steady 320 degrees", PAPER)):
        t0 = time.perf_counter()
        tables[name] = QTablePolicy(train(s, cfg).q, name=name)
        print(f"trained {name}: {args.episodes:,} episodes in {time.perf_counter() - t0:.0f} s")
    dyn = SamplingDynamics(varying, reward=None)
    policies = dict(tables, **{"tomax (sees the wind)": get_policy("tomax", varying, None)})
    rng = np.random.default_rng(args.seed)
    print(f"{args.flights} flights per start, true flux 250 mg m^-2 s^-1, wind from U(280, 360) "
          "degrees; final CRPS in mg m^-2 s^-1")
    print(f"{'policy':>42} " + " ".join(f"{s:>15}" for s in varying.starts))
    for name, pol in policies.items():
        cells = []
        for start in varying.starts.values():
            r = evaluate(pol, dyn, start, flights=args.flights, flux=250.0, rng=rng.spawn(1)[0])
            c = r.crps_summary
            cells.append(f"{c['mean']:7.2f} +- {c['sem']:4.2f}")
        print(f"{name:>42} " + " ".join(f"{c:>15}" for c in cells))


if __name__ == "__main__":
    main()
