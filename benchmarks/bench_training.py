"""Benchmark: full Q-learning trainings of the paper scenario, one fresh process per run.

For each reward, runs ``fluxpilot train`` for N episodes and for N/10 episodes, each in its own
process, and prints the episodes/s measured by the training loop (from run.json), the
process's wall time and its peak resident memory, and the ratio of the two training times
(10 means the cost is linear in the number of episodes). A short training of each reward
first, not timed, compiles the kernels (numba caches them on disk): otherwise a fresh
checkout's N/10 run would mostly time compilation.

    python benchmarks/bench_training.py [--episodes 1500000] [--rewards crps kl entropy]

Target (issue 3): 1.5 million episodes in <= 90 s (>= 16,700 episodes/s) with peak memory
<= 1 GB on the 2-core reference machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fluxpilot.cli import argtypes


def _run(reward: str, episodes: int, batch: int, folder: Path) -> dict:
    cmd = [sys.executable, "-c",
           "import resource, sys; from fluxpilot.cli.main import main; rc = main(sys.argv[1:]); "
           "print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); "
           "sys.exit(rc)",
           "train", "--reward", reward, "--episodes", str(episodes), "--batch", str(batch),
           "--out", str(folder), "--quiet"]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"training failed:\n{r.stderr}")
    peak_kb = int(next(l.split()[1] for l in r.stdout.splitlines() if l.startswith("PEAK_RSS_KB")))
    info = json.loads((folder / "run.json").read_text())
    return {"wall": wall, "train_s": info["wall_time_s"], "eps": info["episodes_per_s"],
            "rss_mb": peak_kb / 1024.0, "paths": info["greedy_paths"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=argtypes.positive_int, default=1_500_000)
    ap.add_argument("--batch", type=argtypes.positive_int, default=4096)
    ap.add_argument("--rewards", nargs="+", default=["crps", "kl", "entropy"])
    args = ap.parse_args()
    print(f"{os.cpu_count()} CPUs; batch {args.batch}; episodes {args.episodes:,} and "
          f"{args.episodes // 10:,}")
    with tempfile.TemporaryDirectory() as tmp:
        for reward in args.rewards:
            _run(reward, 2 * args.batch, args.batch, Path(tmp) / f"{reward}-warm-up")
            small = _run(reward, args.episodes // 10, args.batch, Path(tmp) / f"{reward}-small")
            full = _run(reward, args.episodes, args.batch, Path(tmp) / f"{reward}-full")
            # the target is for 1.5 M episodes: a shorter training, its start-up a larger
            # share of its time, is not judged by it (a scaled target had said "NOT met")
            verdict = ("not judged (it is for 1,500,000)" if args.episodes != 1_500_000 else
                       "met" if full["train_s"] <= 90.0 and full["rss_mb"] <= 1024 else
                       "NOT met")
            print(f"{reward:>8}: {args.episodes:,} episodes in {full['train_s']:.1f} s "
                  f"({full['eps']:,.0f} episodes/s; process {full['wall']:.1f} s, peak "
                  f"{full['rss_mb']:.0f} MiB) | {args.episodes // 10:,} in "
                  f"{small['train_s']:.1f} s ({small['eps']:,.0f} episodes/s) | ratio "
                  f"{full['train_s'] / small['train_s']:.1f} (10 = linear) | target "
                  f"{verdict}")
            for name, cells in full["paths"].items():
                print(f"          {name:>9}: " + " ".join(f"({x},{y})" for x, y in cells))


if __name__ == "__main__":
    main()
