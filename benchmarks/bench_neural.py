"""Benchmark: PPO (and DQN) training on the paper scenario beside the tabular agent, same run.

Each training is ``fluxpilot train`` in a fresh process; the episodes/s are the training
loop's own measurement (run.json), so start-up and imports are not counted. A short
training of each agent first, not timed, compiles the kernels (numba caches them on disk), so
a fresh checkout's first timed run does not pay for compilation. With
``--evaluate`` the trained PPO policy and the optimal planner are then flown from every named
start (5,000 flights each, the same seed for both) and their final CRPS compared.

    python benchmarks/bench_neural.py [--ppo-episodes 300000] [--q-episodes 1500000]
                                      [--dqn-episodes 0] [--repeats 1] [--evaluate]
                                      [--keep DIR [--force]]

Targets (issue 10): PPO training >= 5,000 episodes/s on the 2-core reference machine; the PPO
policy's final CRPS within 5% of the optimal planner's from each named start.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fluxpilot.cli import argtypes


def _train(args: list[str], folder: Path, force: bool = False) -> dict:
    cmd = [sys.executable, "-m", "fluxpilot", "train", *args, "--out", str(folder),
           "--quiet", *(["--force"] if force else [])]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"training failed ({' '.join(args)}):\n{r.stderr}")
    info = json.loads((folder / "run.json").read_text())
    return {"process_s": time.perf_counter() - t, "train_s": info["wall_time_s"],
            "eps": info["episodes_per_s"], "rss_mb": info["peak_rss_mb"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ppo-episodes", type=argtypes.positive_int, default=300_000)
    ap.add_argument("--q-episodes", type=argtypes.non_negative_int, default=1_500_000,
                    help="0: no Q-learning beside PPO")
    ap.add_argument("--dqn-episodes", type=argtypes.non_negative_int, default=0)
    ap.add_argument("--repeats", type=argtypes.positive_int, default=1)
    ap.add_argument("--reward", default="crps")
    ap.add_argument("--evaluate", action="store_true")
    ap.add_argument("--flights", type=argtypes.positive_int, default=5000)
    ap.add_argument("--keep", metavar="DIR", help="keep the run folders here (DIR/ppo, "
                    "DIR/qlearning, DIR/dqn; the repeats DIR/ppo-2 ...)")
    ap.add_argument("--force", action="store_true",
                    help="replace run folders that exist in --keep's DIR")
    args = ap.parse_args()
    print(f"{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.1f} at the start")
    jobs = [("ppo", ["--agent", "ppo", "--episodes", str(args.ppo_episodes)])]
    if args.q_episodes:
        jobs.append(("qlearning", ["--episodes", str(args.q_episodes)]))
    if args.dqn_episodes:
        jobs.append(("dqn", ["--agent", "dqn", "--episodes", str(args.dqn_episodes)]))
    tmp = tempfile.TemporaryDirectory()
    root = Path(args.keep) if args.keep else Path(tmp.name)
    for name, flags in jobs:      # compiles (or loads) the kernels; not timed
        warm = [*flags[:-1], "16384" if name == "dqn" else "4096"]   # flags end with episodes
        _train(["--reward", args.reward, *warm], Path(tmp.name) / f"warm-{name}")
    results: dict[str, list[dict]] = {name: [] for name, _ in jobs}
    for rep in range(args.repeats):
        for name, flags in jobs:
            folder = root / (name if rep == 0 else f"{name}-{rep + 1}")
            results[name].append(_train(["--reward", args.reward, *flags], folder, args.force))
    for name, runs in results.items():
        eps = statistics.median(r["eps"] for r in runs)
        each = ", ".join(f"{r['eps']:,.0f}" for r in runs)
        line = (f"{name:>9}: {statistics.median(r['train_s'] for r in runs):7.1f} s training, "
                f"{eps:8,.0f} episodes/s (median of {len(runs)}; {each}), peak "
                f"{max(r['rss_mb'] for r in runs):.0f} MiB")
        if name == "ppo":
            line += f" | target >= 5,000 episodes/s {'met' if eps >= 5000 else 'NOT met'}"
        print(line)
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    if args.evaluate:
        _evaluate(root / "ppo", args.flights)
    tmp.cleanup()


def _evaluate(run_dir: Path, flights: int) -> None:
    import numpy as np

    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.evaluation import evaluate
    from fluxpilot.experiments.policies import resolve_policy

    ppo = resolve_policy(str(run_dir))
    opt = resolve_policy("optimal", ppo.scenario)
    dyn = SamplingDynamics(ppo.scenario, reward=None, footprint=ppo.footprint)
    worst = 0.0
    for name, start in ppo.scenario.starts.items():
        a, b = (evaluate(p.policy, dyn, start, flights=flights, flux=ppo.scenario.evaluation.flux,
                         rng=np.random.default_rng(2026)) for p in (ppo, opt))
        ratio = a.crps_summary["mean"] / b.crps_summary["mean"]
        worst = max(worst, ratio)
        print(f"  {name:>9}: ppo {a.crps_summary['mean']:.3f} +- {a.crps_summary['sem']:.3f}, "
              f"optimal {b.crps_summary['mean']:.3f} +- {b.crps_summary['sem']:.3f}, ratio "
              f"{ratio:.3f}")
    print(f"  worst ratio {worst:.3f} | target <= 1.05 {'met' if worst <= 1.05 else 'NOT met'}")


if __name__ == "__main__":
    main()
