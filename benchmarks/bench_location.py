"""Speed and accuracy of the exact (cell, flux) posterior of one source at an unknown cell.

Speed: 4096 survey flights (the ``survey`` scenario's weather drawn per flight, random-walk
receptor paths, a true cell and flux drawn from the prior) x 100 candidate cells, after
``--steps`` observations. Timed: one more observation, i.e. the running sums' update
(:func:`~fluxpilot.inference.location.add_observation`), the posterior and a reward from it
(the information gain ``KL_t - KL_{t-1}`` of the joint posterior from the prior), five ways in
the same run: the compiled kernel recomputing every candidate, the compiled kernel recomputing
only the candidates the observation's footprint touches (``previous=``, ``changed=k > 0``:
the same numbers; what the survey dynamics do every step), the same with :func:`~fluxpilot.inference.location.changed_cells` at
``rtol=1e-14`` (candidates the footprint only grazes keep their results), once more with
choosing those candidates timed too (``+ choosing``), and the plain numpy reference. Peak
memory is what ``tracemalloc`` sees beyond the inputs (numpy's
allocations; the kernel's own scratch is a few kB per thread).

Accuracy (``--accuracy``): every per-candidate quantity against brute-force quadrature (a
dense trapezoid resolving every mode) on candidates of survey flights and on an adversarial set
(information 1e-10..1e2, data fluxes 1e-2..1e6, negative scores), per rule, for a range of
node counts: the measurement behind the defaults.

    python benchmarks/bench_location.py [--flights 4096] [--steps 8] [--repeats 7] [--seed 0]
    python benchmarks/bench_location.py --accuracy [--cells 1500]
"""

from __future__ import annotations

import argparse
import math
import os
import time
import tracemalloc

import numpy as np

from fluxpilot.cli import argtypes
from fluxpilot.config import SURVEY
from fluxpilot.inference import location as L
from fluxpilot.model.weather import draw_weather, footprints_at, scenario_kernels

MU0 = math.log(SURVEY.prior.median)
S0 = math.log(SURVEY.prior.geometric_sd)
PRIOR = dict(prior_log_mean=MU0, prior_log_sd=S0)


def survey_flights(flights: int, steps: int, rng: np.random.Generator):
    """Sums after ``steps`` observations and a generator of the next observation's
    (footprint (F, C), excess ppm (F,)), for flights of the survey scenario."""
    s = SURVEY
    nx, ny = s.grid.nx, s.grid.ny
    cells = np.array([(i, j) for i in range(nx) for j in range(ny)])
    K = scenario_kernels(s, draw_weather(s.weather, flights, rng))
    true = rng.integers(0, len(cells), flights)
    phi = np.exp(rng.normal(MU0, S0, flights))
    x = rng.integers(0, nx, flights)
    y = rng.integers(0, ny, flights)
    R = s.sensor.noise_sd_ppm ** 2 / s.sensor.samples_per_observation
    rows = np.arange(flights)

    def observe():
        nonlocal x, y
        k = footprints_at(K, x, y, cells)
        excess = k[rows, true] * phi + rng.normal(0.0, math.sqrt(R), flights)
        x = np.clip(x + rng.integers(-1, 2, flights), 0, nx - 1)
        y = np.clip(y + rng.integers(-1, 2, flights), 0, ny - 1)
        return k, excess

    I = np.zeros((flights, len(cells)))
    S = np.zeros_like(I)
    for _ in range(steps):
        k, e = observe()
        L.add_observation(I, S, k, e, R)
    return I, S, observe, R


def _timed(fn, repeats):
    """Wall and process CPU seconds of each repeat (CPU time counts every thread: on a shared
    machine the wall time also counts the others' work)."""
    times, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return out, np.array(times), np.array(cpu)


def _peak(fn) -> float:
    tracemalloc.start()
    tracemalloc.reset_peak()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def speed(args) -> None:
    rng = np.random.default_rng(args.seed)
    I, S, observe, R = survey_flights(args.flights, args.steps, rng)
    F, C = I.shape
    before = L.location_posterior(I, S, **PRIOR)            # also compiles
    k, excess = observe()
    touched = k > 0
    grazed = L.changed_cells(I, S, k, excess, R, **PRIOR, rtol=1e-14)
    print(f"{F} flights x {C} candidate cells after {args.steps} observations; the next one "
          f"touches {touched.mean():.0%} of the candidates ({grazed.mean():.0%} by more than 1e-14 "
          f"relatively); load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    def step(method):
        I1, S1 = I.copy(), S.copy()                          # untimed: keep the inputs
        def run():
            L.add_observation(I1, S1, k, excess, R)
            if method == "full":
                post = L.location_posterior(I1, S1, **PRIOR)
            elif method == "incremental":
                post = L.location_posterior(I1, S1, **PRIOR, previous=before, changed=touched)
            elif method == "incr. 1e-14":
                post = L.location_posterior(I1, S1, **PRIOR, previous=before, changed=grazed)
            elif method == "+ choosing":     # the same, with choosing them timed too
                chosen = L.changed_cells(I, S, k, excess, R, **PRIOR, rtol=1e-14)
                post = L.location_posterior(I1, S1, **PRIOR, previous=before, changed=chosen)
            else:
                post = L.location_posterior_reference(I1, S1, **PRIOR)
            reward = post.kl - before.kl
            I1[:] = I                                        # undo the update for the next try
            S1[:] = S
            return post, reward
        return run

    results = {}
    for method in ("full", "incremental", "incr. 1e-14", "+ choosing", "numpy"):
        reps = args.repeats if method != "numpy" else max(2, args.repeats // 3)
        (post, reward), t, cpu = _timed(step(method), reps)
        results[method] = post
        peak = _peak(step(method))
        print(f"  {method:>12}: wall {1e3 * t.min():7.1f} ms best, {1e3 * np.median(t):7.1f} ms "
              f"median of {reps}; CPU {1e3 * cpu.min():7.1f} ms (all threads); peak "
              f"{peak:5.1f} MiB beyond the inputs (the result is "
              f"{7 * F * C * 8 / 2**20:.1f} MiB)")
    a, b = results["full"], results["numpy"]
    print(f"  compiled vs numpy: max |dp| {np.abs(a.p - b.p).max():.1e}, max |dKL| "
          f"{np.abs(a.kl - b.kl).max():.1e}; incremental vs full: max |dp| "
          f"{np.abs(results['incremental'].p - a.p).max():.1e}, with rtol 1e-14 "
          f"{np.abs(results['incr. 1e-14'].p - a.p).max():.1e}")
    rules = L.cell_integrals(I, S, **PRIOR)[..., 10]
    names = {L.METHOD_PRIOR: "prior (no footprint)", L.METHOD_SERIES: "series",
             L.METHOD_HERMITE: "Gauss-Hermite", L.METHOD_SEGMENTS: "segments",
             L.METHOD_LAPLACE: "Laplace"}
    print("  rules used: " + ", ".join(f"{names[m]} {np.mean(rules == m):.0%}" for m in names))


def _brute(I, S):
    """ln int e^g, E u, Var u, E phi, Var phi per cell by a dense trapezoid (as the tests)."""
    out = np.empty((I.size, 5))
    q = 1.0 / S0**2
    for n, (i, s) in enumerate(zip(I, S)):
        lo, hi = MU0 - 15 * S0, MU0 + 15 * S0
        # beyond 15 prior sd, g <= s^2 / 2i - 112.5 (s e^u - i e^2u / 2 <= s^2 / 2i): the data's
        # mode far out carries mass only where s^2 / 2i is large
        if i > 0 and s > 0 and s * s / (2 * i) > 50:
            lo, hi = min(lo, math.log(s / i) - 5), max(hi, math.log(s / i) + 5)
        if s < 0:
            lo = min(lo, MU0 - math.log1p(S0**2 * (-s * math.exp(MU0) + i * math.exp(2 * MU0))) - 5)
        u = np.linspace(lo, hi, max(40001, int(500 * (hi - lo) / S0)))  # >= 500 per prior sd
        x = np.exp(u)
        d1 = -q * (u - MU0) + x * (s - i * x)
        parts, modes = [u], []
        for j in np.flatnonzero((d1[:-1] > 0) & (d1[1:] <= 0)):
            a, b = u[j], u[j + 1]
            for _ in range(100):
                m = 0.5 * (a + b)
                a, b = (m, b) if -q * (m - MU0) + math.exp(m) * (s - i * math.exp(m)) > 0 else (a, m)
            w = 1 / math.sqrt(max(q - math.exp(a) * (s - 2 * i * math.exp(a)), 1e-300))
            parts.append(np.linspace(a - 40 * w, a + 40 * w, 4001))
            modes.append(a)
        u = np.unique(np.concatenate(parts))
        gm = [-0.5 * q * (m - MU0) ** 2 + math.exp(m) * (s - 0.5 * i * math.exp(m)) for m in modes]
        m = modes[int(np.argmax(gm))]
        xm, t = math.exp(m), u - m
        em = np.expm1(t)
        g = (-0.5 * q * t * t + q * (m - MU0) * (em - t) + (-q * (m - MU0) + xm * (s - i * xm)) * em
             - 0.5 * i * xm * xm * em * em)
        w = np.exp(g)
        z = np.trapezoid(w, u)
        E = lambda f: np.trapezoid(f * w, u) / z  # noqa: E731
        mu, mx = E(u), E(np.exp(u))
        out[n] = max(gm) + math.log(z), mu, E((u - mu) ** 2), mx, E((np.exp(u) - mx) ** 2)
    return out


def _errors(rows, ref):
    e = np.abs(rows[:, 0] - ref[:, 0]) / np.maximum(1.0, 1e-9 * np.abs(ref[:, 0]))
    e = np.maximum(e, np.abs(rows[:, 1] - ref[:, 1]) / np.sqrt(ref[:, 2]))
    e = np.maximum(e, np.abs(np.sqrt(rows[:, 2] / ref[:, 2]) - 1))
    e = np.maximum(e, np.abs(rows[:, 3] / ref[:, 3] - 1))
    return np.maximum(e, np.abs(np.sqrt(rows[:, 4] / ref[:, 4]) - 1))


def accuracy(args) -> None:
    rng = np.random.default_rng(args.seed)
    I, S, observe, R = survey_flights(256, 0, rng)
    pools = []
    for t in range(16):
        k, e = observe()
        L.add_observation(I, S, k, e, R)
        if t in (0, 3, 7, 15):
            pools.append((I.ravel().copy(), S.ravel().copy()))
    sI = np.concatenate([p[0] for p in pools])
    sS = np.concatenate([p[1] for p in pools])
    pick = rng.choice(np.flatnonzero(sI > 0), args.cells, replace=False)
    n = args.cells
    aI = 10 ** rng.uniform(-10, 2, n)
    aS = aI * 10 ** rng.uniform(-2, 6, n) + np.sqrt(aI) * rng.normal(0, 3, n)
    aS[: n // 10] = -np.abs(aS[: n // 10])
    names = {L.METHOD_SERIES: "series", L.METHOD_HERMITE: "Gauss-Hermite",
             L.METHOD_SEGMENTS: "segments"}
    for label, (i, s) in {"survey": (sI[pick], sS[pick]), "adversarial": (aI, aS)}.items():
        t = time.perf_counter()
        ref = _brute(i, s)
        print(f"{label}: {n} candidates with a footprint (brute force {time.perf_counter() - t:.0f} s); "
              "max relative error of ln Z (absolute below 1), E u (in sd), sd u, E phi, sd phi")
        for nodes, seg in ((16, 12), (16, 16), (16, 20), (16, 24), (24, 32)):
            rows = L.cell_integrals(i, s, **PRIOR, nodes=nodes, segment_nodes=seg)
            err = _errors(rows, ref)
            parts = []
            for m, name in names.items():
                sel = rows[:, 10] == m
                if sel.any():
                    parts.append(f"{name} ({sel.mean():.0%}) max {err[sel].max():.0e} q99 "
                                 f"{np.quantile(err[sel], 0.99):.0e}")
            print(f"  nodes {nodes:2d}, segment nodes {seg:2d}: all max {err.max():.1e}, median "
                  f"{np.median(err):.0e}; " + "; ".join(parts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=argtypes.positive_int, default=4096)
    ap.add_argument("--steps", type=argtypes.positive_int, default=8)
    ap.add_argument("--repeats", type=argtypes.positive_int, default=7)
    ap.add_argument("--seed", type=argtypes.seed, default=0)
    ap.add_argument("--accuracy", action="store_true")
    ap.add_argument("--cells", type=argtypes.positive_int, default=1500)
    args = ap.parse_args()
    accuracy(args) if args.accuracy else speed(args)


if __name__ == "__main__":
    main()
