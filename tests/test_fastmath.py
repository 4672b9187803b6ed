"""The kernels' vectorised exp against numpy."""

import numpy as np
from numba import njit

from fluxpilot.kernels.fastmath import exp_into


@njit
def _exp(x):
    out = np.empty_like(x)
    exp_into(x, out, np.empty(x.shape[0], dtype=np.int64))
    return out


def test_exp_within_two_ulp_of_numpy():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-708, 709, 200_000), rng.normal(5.5, 1.5, 200_000),
                        np.linspace(-1, 1, 10_001), [0.0, 1.0, -1.0, 709.0, -708.0]])
    got, ref = _exp(x), np.exp(x)
    ulp = np.abs(got - ref) / np.spacing(ref)
    assert ulp.max() <= 2.0
    assert _exp(np.array([0.0]))[0] == 1.0


def test_exp_saturates_outside_the_range():
    got = _exp(np.array([-1000.0, 1000.0]))
    np.testing.assert_allclose(got, np.exp([-708.0, 709.0]), rtol=5e-16)
    assert np.all(np.isfinite(got))
