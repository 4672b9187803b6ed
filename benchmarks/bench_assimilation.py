"""Benchmark: one ES-MDA assimilation (4 iterations, random numbers included) for a batch.

Compares the compiled batched kernel (:func:`fluxpilot.inference.esmda.esmda_update`) with a
straightforward numpy version of the same update (perturbations drawn with
``Generator.standard_normal``) in the same run, and prints medians over repeats.

    python benchmarks/bench_assimilation.py [--flights 4096] [--members 100] [--repeats 50]

Target (issue 2): <= 15 ms for 4096 flights x 100 members on the 2-core reference machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numba
import numpy as np

from fluxpilot.cli import argtypes
from fluxpilot.config.scenario import PAPER
from fluxpilot.inference import esmda as A
from fluxpilot.model.footprint import build_footprint


def _numpy_version(u, c, k, rng, iterations, alpha, R):
    # (flights, steps, members): each flight's own stream; a restricted update takes more
    # steps than planned, which the kernel draws on demand and this version redraws for
    steps = iterations
    while True:
        z = rng.standard_normal((u.shape[0], steps, u.shape[1]))
        try:
            return A.esmda_update_reference(u, c, k, background_ppm=400.0, obs_var=R,
                                            alpha=alpha, normals=z)
        except ValueError:
            steps *= 2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=argtypes.positive_int, default=4096)
    ap.add_argument("--members", type=argtypes.positive_int, default=100)
    ap.add_argument("--repeats", type=argtypes.positive_int, default=50)
    ap.add_argument("--seed", type=argtypes.seed, default=0)
    args = ap.parse_args()
    if args.members < 2:
        ap.error(f"--members must be at least 2 (an ensemble's spread needs two), got "
                 f"{args.members}")

    rng = np.random.default_rng(args.seed)
    F, M = args.flights, args.members
    s = PAPER
    R = s.sensor.observation_sd_ppm ** 2
    K = build_footprint(s).of(0)
    cells = rng.integers(0, 10, size=(F, 2))
    k = K[cells[:, 0], cells[:, 1]]
    c = 400.0 + k * rng.uniform(200, 300, F) + rng.normal(0, np.sqrt(R), F)
    u0 = A.prior_log_ensemble(100.0, 3.0, F, M, rng)

    u = u0.copy()
    A.esmda_update(u, c, k, background_ppm=400.0, obs_var=R, rng=rng, out=u)  # compile / warm
    kernel, numpy_t = [], []
    for _ in range(args.repeats):
        u[...] = u0
        t = time.perf_counter()
        A.esmda_update(u, c, k, background_ppm=400.0, obs_var=R, iterations=4, rng=rng, out=u)
        kernel.append(time.perf_counter() - t)
    for _ in range(max(5, args.repeats // 5)):
        t = time.perf_counter()
        _numpy_version(u0, c, k, rng, 4, 4.0, R)
        numpy_t.append(time.perf_counter() - t)
    tk, tn = np.median(kernel), np.median(numpy_t)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"numba threads {numba.get_num_threads()}, numpy {np.__version__}, numba {numba.__version__}")
    print(f"ES-MDA, {F} flights x {M} members, 4 iterations, random numbers included")
    print(f"  fluxpilot kernel : median {tk * 1e3:7.2f} ms  ({F / tk:12,.0f} flights/s)  "
          f"[min {min(kernel) * 1e3:.2f} ms over {len(kernel)} runs]")
    print(f"  plain numpy      : median {tn * 1e3:7.2f} ms  ({F / tn:12,.0f} flights/s)  "
          f"[over {len(numpy_t)} runs]")
    # the target is for 4096 flights x 100 members: other sizes are not judged by it
    target = ("met" if tk <= 0.015 else "NOT met") if (F, M) == (4096, 100) else \
        "not judged (it is for 4096 x 100)"
    print(f"  speed-up         : {tn / tk:.2f}x    target <= 15 ms: {target}")


if __name__ == "__main__":
    main()
