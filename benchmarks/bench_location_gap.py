"""Where does ES-MDA with a continuous source position depart from the exact posterior?

Survey flights (the ``survey`` scenario: one source at an unknown cell of the 10 x 10 grid,
wind direction and stability drawn per flight, true cell and flux drawn from the prior) observe
along random-walk paths. After each of ``--steps`` observations, two beliefs are updated from
the same readings:

* exact: :func:`~fluxpilot.inference.location.location_posterior` over the 100 candidate cells
  (the referee), with its flux marginal's CRPS and 90 % interval;
* ES-MDA on (ln flux, x, y) with ``--members`` members (:func:`~fluxpilot.inference.esmda_vector.esmda_sources`),
  positions drawn uniformly over the site, the forward model the candidate footprints at the
  receptor interpolated bilinearly between cell centres (so that at cell centres it is the
  exact posterior's model), positions clipped to the site, a position step limited to one cell.

Reported, overall and split by whether the exact location posterior is ambiguous (more than 20 %
of its mass outside the 3 x 3 cells around its most probable cell: the multimodal case): the
probability each gives the true cell (ES-MDA: the share of members in it), whether the most
probable cell is the true one, the distance from the posterior-mean position to the truth (m),
the total-variation distance between the two location posteriors, the flux CRPS and the 90 %
flux interval coverage.

``--pairs`` instead measures the cost of the exact two-source posterior over cell pairs
(:func:`~fluxpilot.inference.pairs.pair_posterior`) for growing candidate sets.

    python benchmarks/bench_location_gap.py [--flights 500] [--steps 16] [--members 200]
    python benchmarks/bench_location_gap.py --pairs
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_location import MU0, PRIOR, S0, SURVEY, survey_flights  # noqa: E402

from fluxpilot.cli import argtypes  # noqa: E402
from fluxpilot.inference import location as L  # noqa: E402
from fluxpilot.inference.esmda_vector import esmda_sources  # noqa: E402
from fluxpilot.inference.pairs import add_observation_pairs, pair_posterior  # noqa: E402
from fluxpilot.inference.scores import crps_ensemble_from_log  # noqa: E402


def bilinear(field, xy, cell):
    """Footprint of sources at continuous positions ``xy`` (F, M, K, 2) m, interpolated in a
    per-flight field (F, nx, ny) of sources at cell centres; shape (F, M, K)."""
    F, nx, ny = field.shape
    fx = np.clip(xy[..., 0] / cell - 0.5, 0.0, nx - 1.0)
    fy = np.clip(xy[..., 1] / cell - 0.5, 0.0, ny - 1.0)
    i0 = np.minimum(np.floor(fx).astype(int), nx - 2)
    j0 = np.minimum(np.floor(fy).astype(int), ny - 2)
    tx, ty = fx - i0, fy - j0
    f = np.arange(F)[:, None, None]
    v = lambda di, dj: field[f, i0 + di, j0 + dj]  # noqa: E731
    return ((1 - tx) * (1 - ty) * v(0, 0) + tx * (1 - ty) * v(1, 0) + (1 - tx) * ty * v(0, 1)
            + tx * ty * v(1, 1))


def gap(args) -> None:
    rng = np.random.default_rng(args.seed)
    s = SURVEY
    nx, ny, cell = s.grid.nx, s.grid.ny, s.grid.cell_size_m
    F, M = args.flights, args.members
    I, S, observe, R = survey_flights(F, 0, rng)
    # the paths and footprints of survey_flights; the truth and the readings drawn here
    true = rng.integers(0, nx * ny, F)
    phi = np.exp(rng.normal(MU0, S0, F))
    centres = np.array([((i + 0.5) * cell, (j + 0.5) * cell) for i in range(nx)
                        for j in range(ny)])
    th = np.empty((F, M, 1, 3))
    th[..., 0] = rng.normal(MU0, S0, (F, M, 1))
    th[..., 1] = rng.uniform(0.0, nx * cell, (F, M, 1))
    th[..., 2] = rng.uniform(0.0, ny * cell, (F, M, 1))
    bounds = [[0.0, nx * cell], [0.0, ny * cell]]
    t0 = time.perf_counter()
    for _ in range(args.steps):
        k, _ = observe()
        excess = k[np.arange(F), true] * phi + rng.normal(0.0, math.sqrt(R), F)
        L.add_observation(I, S, k, excess, R)
        field = k.reshape(F, nx, ny)
        th = esmda_sources(th, s.weather.background_ppm + excess,
                           lambda xy: bilinear(field, xy, cell),
                           background_ppm=s.weather.background_ppm, obs_var=R, rng=rng,
                           position_step_m=cell, bounds_m=bounds).params.reshape(F, M, 1, 3)
    t_enkf = time.perf_counter() - t0
    post = L.location_posterior(I, S, **PRIOR)
    # -- exact
    p_true = post.p[np.arange(F), true]
    map_ok = post.map_cell == true
    mean_xy = post.p @ centres
    err = np.linalg.norm(mean_xy - centres[true], axis=1)
    crps = L.crps_location(I, S, phi, **PRIOR)
    q = L.flux_quantiles(I, S, [0.05, 0.95], **PRIOR)
    cover = (q[:, 0] <= phi) & (phi <= q[:, 1])
    # -- ES-MDA
    xy = th[:, :, 0, 1:]
    ci = np.minimum((xy[..., 0] // cell).astype(int), nx - 1)
    cj = np.minimum((xy[..., 1] // cell).astype(int), ny - 1)
    member_cell = ci * ny + cj
    hist = np.zeros((F, nx * ny))
    np.add.at(hist, (np.repeat(np.arange(F), M), member_cell.ravel()), 1.0 / M)
    e_true = hist[np.arange(F), true]
    e_map = np.argmax(hist, axis=1) == true
    e_err = np.linalg.norm(xy.mean(axis=1) - centres[true], axis=1)
    u = th[:, :, 0, 0]
    e_crps = crps_ensemble_from_log(u, phi)
    lo, hi = np.quantile(np.exp(u), [0.05, 0.95], axis=1)
    e_cover = (lo <= phi) & (phi <= hi)
    tv = 0.5 * np.abs(hist - post.p).sum(axis=1)
    # -- ambiguity of the exact location posterior
    mi, mj = np.divmod(post.map_cell, ny)
    ii, jj = np.divmod(np.arange(nx * ny), ny)
    near = (np.abs(ii[None, :] - mi[:, None]) <= 1) & (np.abs(jj[None, :] - mj[:, None]) <= 1)
    ambiguous = (post.p * ~near).sum(axis=1) > 0.2
    print(f"{F} survey flights, {args.steps} observations on random walks, {M} ES-MDA members "
          f"(ES-MDA {t_enkf:.1f} s); {ambiguous.mean():.0%} of flights have an ambiguous exact "
          "location posterior (> 20 % of its mass beyond the 3 x 3 cells around its mode)")
    sem = lambda a: a.std(ddof=1) / math.sqrt(a.size) if a.size > 1 else float("nan")  # noqa: E731
    rows = [("P(true cell)", p_true, e_true), ("MAP cell right", map_ok * 1.0, e_map * 1.0),
            ("location error (m)", err, e_err), ("flux CRPS", crps, e_crps),
            ("90% flux coverage", cover * 1.0, e_cover * 1.0)]
    for name, mask in (("all", np.ones(F, bool)), ("ambiguous", ambiguous),
                       ("unambiguous", ~ambiguous)):
        if not mask.any():     # a small run can leave a group empty: nothing to average
            print(f"  {name} (0 flights)")
            continue
        print(f"  {name} ({mask.sum()} flights): TV(exact, ES-MDA) location "
              f"{tv[mask].mean():.3f} +- {sem(tv[mask]):.3f}")
        for label, a, b in rows:
            print(f"    {label:>20}: exact {a[mask].mean():9.3f} +- {sem(a[mask]):.3f}   "
                  f"ES-MDA {b[mask].mean():9.3f} +- {sem(b[mask]):.3f}")


def pairs_cost(args) -> None:
    rng = np.random.default_rng(args.seed)
    print("exact two-source posterior over unordered cell pairs (8 observations per flight)")
    for C in (4, 9, 16, 25):
        F = 8
        I = np.zeros((F, C, C))
        S = np.zeros((F, C))
        for _ in range(8):
            k = rng.exponential(0.1, (F, C))
            add_observation_pairs(I, S, k, k[:, 0] * 250 + k[:, 1] * 120
                                  + rng.normal(0, 8.66, F), 75.0)
        pair_posterior(I[:1], S[:1], **PRIOR)                       # compile
        t = time.perf_counter()
        pair_posterior(I, S, **PRIOR)
        dt = time.perf_counter() - t
        P = C * (C - 1) // 2
        per = dt / (F * P)
        print(f"  C = {C:3d}: {P:5d} pairs, {1e3 * dt / F:8.1f} ms per flight, "
              f"{1e6 * per:6.1f} us per pair and flight")
    print(f"  extrapolated at {1e6 * per:.0f} us per pair: C = 100 (4950 pairs) "
          f"{4950 * per:.2f} s per flight, 4096 flights {4096 * 4950 * per / 3600:.1f} h on this "
          f"machine; load average {os.getloadavg()[0]:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=argtypes.positive_int, default=500)
    ap.add_argument("--steps", type=argtypes.positive_int, default=16)
    ap.add_argument("--members", type=argtypes.positive_int, default=200)
    ap.add_argument("--seed", type=argtypes.seed, default=0)
    ap.add_argument("--pairs", action="store_true")
    args = ap.parse_args()
    if args.members < 2:
        ap.error(f"--members must be at least 2 (an ensemble's spread needs two), got "
                 f"{args.members}")
    pairs_cost(args) if args.pairs else gap(args)


if __name__ == "__main__":
    main()
