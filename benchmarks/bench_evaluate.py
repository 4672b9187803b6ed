"""Closed-loop evaluation against fluxpilot 0.1's open-loop evaluation, in the same run.

Every baseline from every named start, 5,000 flights; each version's 12 timings in a fresh
process per repeat, the two versions alternating (a shared machine: medians). The 0.1
release is imported from a checkout given by ``--baseline-src``::

    git worktree add /tmp/fluxpilot-0.1 9b65c06
    python benchmarks/bench_evaluate.py --baseline-src /tmp/fluxpilot-0.1/src [--repeats 3]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from fluxpilot.cli import argtypes

OLD = r'''
import time, numpy as np, json
from fluxpilot.evaluation import evaluate
from fluxpilot.policies import get_policy
from fluxpilot.scenario import PAPER
out = {}
for name in ("grid", "tomax", "random", "optimal"):
    pol = get_policy(name, PAPER)
    for s in ("upwind", "downwind", "crosswind"):
        evaluate(pol, PAPER.starts[s], flights=100, rng=np.random.default_rng(0))
        t0 = time.perf_counter(); evaluate(pol, PAPER.starts[s], flights=5000, rng=np.random.default_rng(1))
        out[f"{name}/{s}"] = time.perf_counter() - t0
print(json.dumps(out))
'''
NEW = r'''
import time, numpy as np, json
from fluxpilot.agents import get_policy
from fluxpilot.config import PAPER
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import evaluate
from fluxpilot.model.footprint import build_footprint
k = build_footprint(PAPER); dyn = SamplingDynamics(PAPER, None, footprint=k)
out = {}
for name in ("grid", "tomax", "random", "optimal"):
    pol = get_policy(name, PAPER, k)
    for s in ("upwind", "downwind", "crosswind"):
        evaluate(pol, dyn, PAPER.starts[s], flights=100, rng=np.random.default_rng(0))
        t0 = time.perf_counter(); evaluate(pol, dyn, PAPER.starts[s], flights=5000, rng=np.random.default_rng(1))
        out[f"{name}/{s}"] = time.perf_counter() - t0
print(json.dumps(out))
'''
ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--baseline-src", required=True, help="src folder of a fluxpilot 0.1 checkout")
ap.add_argument("--repeats", type=argtypes.positive_int, default=3)
args = ap.parse_args()
# without a 0.1 tree at --baseline-src the child would import the installed (new) fluxpilot
if not (Path(args.baseline_src) / "fluxpilot" / "policies.py").is_file():
    ap.error(f"--baseline-src {args.baseline_src}: no fluxpilot 0.1 there (expected "
             f"fluxpilot/policies.py in it; see this script's docstring)")
runs = {"old": [], "new": []}
for rep in range(args.repeats):
    for kind, code in (("old", OLD), ("new", NEW)):
        env = dict(os.environ)
        if kind == "old":
            env["PYTHONPATH"] = args.baseline_src
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
        if r.returncode != 0:
            what = f"fluxpilot 0.1 from {args.baseline_src}" if kind == "old" else "this fluxpilot"
            last = (r.stderr.strip().splitlines() or ["(no output)"])[-1]
            print(f"error: the timing run of {what} failed (exit {r.returncode}): {last}",
                  file=sys.stderr)
            sys.exit(2)
        runs[kind].append(json.loads(r.stdout.strip().splitlines()[-1]))
keys = list(runs["old"][0])
print(f"{'policy/start':20s} {'0.1 open loop':>14s} {'closed loop':>12s} {'ratio':>6s}  (median of {len(runs['old'])} runs, ms per 5000 flights)")
tot = {"old": 0, "new": 0}
for key in keys:
    o = statistics.median(r[key] for r in runs["old"]); n = statistics.median(r[key] for r in runs["new"])
    tot["old"] += o; tot["new"] += n
    print(f"{key:20s} {o*1e3:14.0f} {n*1e3:12.0f} {n/o:6.2f}")
print(f"{'all 12':20s} {tot['old']*1e3:14.0f} {tot['new']*1e3:12.0f} {tot['new']/tot['old']:6.2f}")
