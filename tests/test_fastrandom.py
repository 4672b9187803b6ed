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


def _digest(a) -> str:
    import hashlib
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def test_streams_give_the_numbers_they_always_gave():
    # the numbers of fluxpilot 0.2.0 (every training and evaluation depends on them): the
    # generator's speed-ups keep them to the bit. 100,000 draws reach the ziggurat's tail
    # and its rejection steps; the seeds include 0 and the largest.
    z = fr.normals_for_seeds(np.array([0, 1, 2**63, 2**64 - 1], dtype=np.uint64), 25000)
    assert (np.abs(z) > 3.6541528853610088).sum() == 14
    assert _digest(z) == "536fedcae60050df9db3848776b7bc5406d3e2f03260a3833d73ed2f83ff7256"
    u = fr.uniform(np.random.default_rng(7), (2, 1000))
    assert _digest(u) == "24d310d20df217b5b302f306f8114c9508381af493fa6f4461a2a3b041cd3f37"


def test_batched_normals_are_the_one_by_one_draws():
    from numba import njit

    @njit
    def both(seed, n):
        s = np.empty(4, dtype=np.uint64)
        fr.seed_state(seed, s)
        one = np.empty(n)
        for m in range(n):
            one[m] = fr.next_normal(s)
        after_one = s.copy()
        fr.seed_state(seed, s)
        batch = np.empty(n)
        fr.normals_into(s, batch[: n // 3])        # in two pieces: the state carries over
        fr.normals_into(s, batch[n // 3:])
        return one, batch, after_one, s

    one, batch, s_one, s_batch = both(np.uint64(12345), 5000)
    np.testing.assert_array_equal(one, batch)
    np.testing.assert_array_equal(s_one, s_batch)
