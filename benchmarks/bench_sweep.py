"""Benchmark: the overhead of running a sweep's cells on 2 local workers, and on Dask.

Runs a sweep of 8 quick cells (Q-learning on 4 wind speeds x 2 seeds, each a training and an
evaluation of 3 starts) with ``run_sweep`` on 2 local worker processes, each time into a
fresh folder, and compares its wall time (worker start-up, kernel warm-up, scheduling and
every file included) with the sum of the cells' own times (measured inside the workers)
divided by 2: the ideal for 2 workers.

    python benchmarks/bench_sweep.py [--episodes 20000] [--flights 200] [--repeats 3] [--no-dask]

Target (issue 11): wall <= 1.2 x (sum of the cells' own times / 2).

With dask[distributed] installed it also runs the same sweep on a local Dask cluster of 2
one-thread worker processes (one numba thread each; started beforehand, as an existing
cluster would be) and states the Dask overhead per task: the extra wall time per cell of the
sweep, and the round trip of an empty task (submit -> result, one at a time) and its cost in
a batch of 200.
"""

from __future__ import annotations

import os

# one numba thread per worker process, in this process and every worker it starts (set before
# numba is imported: numba refuses a different count once its threads run)
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from fluxpilot.cli import argtypes  # noqa: E402
from fluxpilot.experiments.engines import LocalEngine  # noqa: E402
from fluxpilot.experiments.sweep import run_sweep, sweep_from_mapping  # noqa: E402


def _sweep(episodes: int, flights: int):
    return sweep_from_mapping({
        "sweep": {"name": "bench"},
        "axes": {"weather": {"wind_speed_m_s": [2.0, 3.0, 4.0, 6.0]}, "agent": ["qlearning"],
                 "seed": [0, 1]},
        "evaluation": {"starts": ["upwind", "crosswind", "downwind"], "flights": flights},
        "agents": {"qlearning": {"episodes": episodes, "batch": 512}}})


def _measure(sweep, out: Path, **engine) -> dict:
    t = time.perf_counter()
    report = run_sweep(sweep, out, show_progress=False, **engine)
    wall = time.perf_counter() - t
    if report.failed or len(report.computed) != len(sweep):
        raise SystemExit(f"the sweep did not complete: {report.failed}")
    own = [r["timings_s"]["cell"] for r in report.records.values()]
    ideal = sum(own) / 2
    busy: dict[str, float] = {}            # each worker's cells, back to back
    for cid, t in json.loads((out / "sweep.json").read_text())["timings_s"].items():
        busy[t["worker"]] = busy.get(t["worker"], 0.0) + t["cell"]
    longest = max(busy.values())
    return {"wall": wall, "sum": sum(own), "ideal": ideal, "ratio": wall / ideal,
            "per_cell": statistics.mean(own), "engine": report.engine,
            "imbalance": longest - ideal, "rest": wall - longest}


def _noop(x):
    return x


def _local_noop(n: int) -> float:
    """Seconds per empty task on 2 local workers (after their start)."""
    engine = LocalEngine(2)
    list(engine.run(_noop, range(4)))                 # start both worker processes
    t = time.perf_counter()
    got = [ev for ev in engine.run(_noop, range(n)) if ev is not None]
    dt = time.perf_counter() - t
    engine.close()
    assert len(got) == n
    return dt / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=argtypes.positive_int, default=20_000,
                    help="training episodes per cell")
    ap.add_argument("--flights", type=argtypes.positive_int, default=200, help="flights per start")
    ap.add_argument("--repeats", type=argtypes.positive_int, default=3)
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args()
    sweep = _sweep(args.episodes, args.flights)
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}; 8 cells of "
          f"{args.episodes:,} episodes (batch 512) + 3 x {args.flights} flights")
    with tempfile.TemporaryDirectory() as tmp:
        runs = [_measure(sweep, Path(tmp) / f"local{i}", jobs=2) for i in range(args.repeats)]
        for i, r in enumerate(runs):
            print(f"  local, 2 workers, run {i + 1}: wall {r['wall']:.2f} s, cells' own "
                  f"times {r['sum']:.2f} s (mean {r['per_cell']:.2f} s), ideal {r['ideal']:.2f} "
                  f"s, ratio {r['ratio']:.3f}; over the ideal: {r['imbalance']:.2f} s uneven "
                  f"split of the cells, {r['rest']:.2f} s start-up (processes, imports, "
                  "kernels), scheduling and files")
        best = min(runs, key=lambda r: r["ratio"])
        med = statistics.median(r["ratio"] for r in runs)
        print(f"local: ratio median {med:.3f}, best {best['ratio']:.3f}; target <= 1.2 "
              f"{'met' if med <= 1.2 else 'NOT met'}; overhead "
              f"{(statistics.median(r['wall'] - r['ideal'] for r in runs)):.2f} s per sweep")
        print(f"local: empty-task cost {1000 * _local_noop(200):.2f} ms per task")
        if args.no_dask:
            return
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            print("dask: not installed (pip install 'fluxpilot[dask]'); skipped")
            return
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address="127.0.0.1:0") as cluster:
            runs = [_measure(sweep, Path(tmp) / f"dask{i}", dask=cluster.scheduler_address)
                    for i in range(args.repeats)]
            for i, r in enumerate(runs):
                print(f"  dask, 2 workers, run {i + 1}: wall {r['wall']:.2f} s, cells' own "
                      f"times {r['sum']:.2f} s, ideal {r['ideal']:.2f} s, ratio "
                      f"{r['ratio']:.3f}; {r['imbalance']:.2f} s uneven split, "
                      f"{r['rest']:.2f} s the rest")
            extra = statistics.median((r["wall"] - r["ideal"]) / 4 for r in runs)
            print(f"dask: ratio median {statistics.median(r['ratio'] for r in runs):.3f}; "
                  f"extra wall {extra:.3f} s per cell (connect, check, warm-up, scheduling, "
                  "files)")
            with Client(cluster.scheduler_address) as client:
                client.submit(_noop, -1, pure=False).result()
                lat = []
                for i in range(50):
                    t = time.perf_counter()
                    client.submit(_noop, i, pure=False).result()
                    lat.append(time.perf_counter() - t)
                t = time.perf_counter()
                client.gather([client.submit(_noop, i, pure=False) for i in range(200)])
                batch = (time.perf_counter() - t) / 200
            print(f"dask: empty task round trip {1000 * statistics.median(lat):.2f} ms "
                  f"(median of 50, one at a time); {1000 * batch:.2f} ms per task in a batch "
                  "of 200")


if __name__ == "__main__":
    sys.exit(main())
