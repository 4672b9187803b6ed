"""The kernels' random streams: distribution, independence of streams, reproducibility."""

import numpy as np
from scipy import stats

from fluxpilot.kernels import streams as fr


def test_normals_are_standard_normal():
    z = fr.standard_normal(np.random.default_rng(0), (200, 5000)).ravel()
    assert abs(z.mean()) < 5 / np.sqrt(z.size)
    assert abs(z.std() - 1) < 5 / np.sqrt(2 * z.size)
    assert stats.kstest(z, "norm").pvalue > 1e-3
    # the tail beyond the ziggurat's base strip (r = 3.654) has the right mass
    tail = np.mean(np.abs(z) > 3.6541528853610088)
    expected = 2 * stats.norm.sf(3.6541528853610088)
    assert abs(tail - expected) < 5 * np.sqrt(expected / z.size)


def test_uniforms():
    u = fr.uniform(np.random.default_rng(1), (10, 100000)).ravel()
    assert u.min() >= 0 and u.max() < 1
    assert stats.kstest(u, "uniform").pvalue > 1e-3


def test_streams_are_independent_and_reproducible():
    a = fr.standard_normal(np.random.default_rng(2), (500, 400))
    b = fr.standard_normal(np.random.default_rng(2), (500, 400))
    np.testing.assert_array_equal(a, b)
    r = np.corrcoef(a[:, :200].ravel(), a[:, 200:].ravel())[0, 1]
    assert abs(r) < 0.01
    rows = np.corrcoef(a)  # (500, 500) correlations between streams
    off = rows[~np.eye(500, dtype=bool)]
    assert np.abs(off).max() < 0.3 and abs(off.mean()) < 0.005


def test_replay_of_seeds():
    seeds = fr.draw_seeds(np.random.default_rng(3), 4)
    np.testing.assert_array_equal(fr.normals_for_seeds(seeds, 7), fr.normals_for_seeds(seeds, 7))
    assert fr.normals_for_seeds(seeds, 7).shape == (4, 7)
