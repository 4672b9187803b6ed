"""ES-MDA on a parameter vector: it is esmda_update for one known source, and it tracks the
exact posterior of two known sources."""

import math

import numpy as np
import pytest

from fluxpilot.inference import esmda as A
from fluxpilot.inference.esmda_vector import (esmda_known_cells, esmda_sources,
                                              esmda_vector_update)
from fluxpilot.inference.pairs import add_observation_pairs, pair_posterior

SD = 30.0 / math.sqrt(12.0)


@pytest.mark.parametrize("far", [False, True])
def test_one_known_source_is_esmda_update(far):
    rng = np.random.default_rng(11)
    F, M = 37, 100
    u = A.prior_log_ensemble(100.0, 3.0, F, M, rng)
    k = rng.uniform(0.05, 0.9, F)
    truth = rng.uniform(2000, 10000, F) if far else np.full(F, 250.0)   # far: restricted steps
    c = 400.0 + k * truth + rng.normal(0, SD, F)
    R = rng.uniform(50, 100, F)
    a = A.esmda_update(u, c, k, background_ppm=400.0, obs_var=R, rng=np.random.default_rng(9))
    b = esmda_known_cells(u[:, :, None], c, k[:, None], background_ppm=400.0, obs_var=R,
                          rng=np.random.default_rng(9))
    np.testing.assert_allclose(b.params[..., 0], a.log_flux, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(b.steps, a.steps)
    assert np.any(a.steps > 4) == far


def test_same_seed_same_numbers_input_untouched_and_bounds():
    rng = np.random.default_rng(2)
    th = rng.normal(0, 1, (8, 50, 3))
    th0 = th.copy()
    pred = lambda t: 400.0 + 10.0 * np.exp(0.1 * t).sum(axis=-1)  # noqa: E731
    a = esmda_vector_update(th, pred, np.full(8, 450.0), obs_var=75.0, rng=np.random.default_rng(5))
    b = esmda_vector_update(th, pred, np.full(8, 450.0), obs_var=75.0, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(th, th0)
    c = esmda_vector_update(th, pred, np.full(8, 450.0), obs_var=75.0,
                            rng=np.random.default_rng(5), bounds=[[-0.5, 0.5]] * 3)
    assert c.params.min() >= -0.5 and c.params.max() <= 0.5
    with pytest.raises(ValueError, match="predict"):
        esmda_vector_update(th, lambda t: np.zeros(3), np.zeros(8), obs_var=1.0,
                            rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="obs_var"):
        esmda_vector_update(th, pred, np.zeros(8), obs_var=0.0, rng=np.random.default_rng(0))
    # a step limit per parameter of the wrong length: numpy's broadcasting error had said
    # nothing of the argument
    with pytest.raises(ValueError, match=r"`step_limit` must be a number or shaped \(P,\) = "
                       r"\(3,\), got shape \(2,\)"):
        esmda_vector_update(th, pred, np.full(8, 450.0), obs_var=75.0,
                            rng=np.random.default_rng(5), step_limit=[1.0, 2.0])
    d = esmda_vector_update(th, pred, np.full(8, 450.0), obs_var=75.0,
                            rng=np.random.default_rng(5), step_limit=[2.0])
    e = esmda_vector_update(th, pred, np.full(8, 450.0), obs_var=75.0,
                            rng=np.random.default_rng(5), step_limit=2.0)
    np.testing.assert_array_equal(d.params, e.params)


def test_restriction_limits_the_largest_component_move():
    rng = np.random.default_rng(4)
    u = A.prior_log_ensemble(100.0, 3.0, 16, 100, rng)[:, :, None].repeat(2, axis=2)
    c = np.full(16, 400.0 + 0.8 * 1e5)                # far in the prior's tail
    kw = dict(background_ppm=400.0, obs_var=75.0, iterations=1, alpha=1.0, max_steps=50)
    free = esmda_known_cells(u, c, np.full((16, 2), 0.4), rng=np.random.default_rng(1),
                             step_limit=0.0, **kw)
    held = esmda_known_cells(u, c, np.full((16, 2), 0.4), rng=np.random.default_rng(1), **kw)
    assert np.all(free.steps == 1) and np.all(held.steps > 1)
    assert np.max(np.abs(held.mean - u.mean(axis=1))) < np.max(np.abs(free.mean - u.mean(axis=1)))


def test_two_known_sources_track_the_exact_posterior():
    rng = np.random.default_rng(21)
    F, M = 60, 200
    truth = (250.0, 90.0)
    I = np.zeros((F, 2, 2))
    S = np.zeros((F, 2))
    u = A.prior_log_ensemble(100.0, 3.0, F, M * 2, rng).reshape(F, M, 2)
    for t in range(12):
        k = np.array([0.8, 0.1]) if t % 2 == 0 else np.array([0.1, 0.7])
        k = np.broadcast_to(k, (F, 2))
        c = 400.0 + k @ np.array(truth) + rng.normal(0, SD, F)
        add_observation_pairs(I, S, k, c - 400.0, SD**2)
        u = esmda_known_cells(u, c, k, background_ppm=400.0, obs_var=SD**2, rng=rng).params
    exact = pair_posterior(I, S, prior_log_mean=math.log(100.0), prior_log_sd=math.log(3.0))
    m = exact.mean_log[:, 0, :]                       # the one pair (0, 1)
    sd = exact.sd_log[:, 0, :]
    err = (u.mean(axis=1) - m) / sd
    assert np.median(np.abs(err)) < 0.3
    ratio = u.std(axis=1) / sd
    assert 0.7 < np.median(ratio) < 1.3


def test_positions_as_parameters_move_toward_the_source():
    # a 1-D toy plume: footprint falls off with distance from the receptor at x = 0
    rng = np.random.default_rng(8)
    F, M = 32, 200
    src = np.array([150.0, 0.0])
    th = np.empty((F, M, 1, 3))
    th[..., 0] = rng.normal(math.log(100.0), math.log(3.0), (F, M, 1))
    th[..., 1] = rng.uniform(0.0, 400.0, (F, M, 1))
    th[..., 2] = 0.0
    for rx in (0.0, 100.0, 200.0, 300.0, 50.0, 250.0):
        fp = lambda xy, rx=rx: 0.8 * np.exp(-0.5 * ((xy[..., 0] - rx) / 60.0) ** 2)  # noqa: E731
        c = 400.0 + fp(src[None, None, None, :])[..., 0, 0] * 250.0 + rng.normal(0, SD, (F, 1))
        th = esmda_sources(th, c[:, 0] if c.ndim > 1 else c, fp, background_ppm=400.0,
                           obs_var=SD**2, rng=rng, position_step_m=100.0,
                           bounds_m=[[0.0, 400.0], [0.0, 0.0]]).params.reshape(F, M, 1, 3)
    x_mean = th[..., 1].mean(axis=(1, 2))
    assert np.median(np.abs(x_mean - 150.0)) < 40.0


def test_restriction_holds_the_component_that_would_move_most():
    # two components seen ten times apart: the one the data move most is the one held to
    # the step limit (the test above has two equal components, where max and min agree)
    rng = np.random.default_rng(4)
    u = A.prior_log_ensemble(100.0, 3.0, 16, 200, rng).reshape(16, 100, 2)
    k = np.broadcast_to([0.4, 0.04], (16, 2))
    c = np.full(16, 400.0 + 0.4 * 1e5)                # far in the prior's tail
    held = esmda_known_cells(u, c, k, background_ppm=400.0, obs_var=75.0, iterations=1,
                             alpha=1.0, max_steps=100, rng=np.random.default_rng(1),
                             step_limit=1.0)
    moved = np.abs(held.mean - u.mean(axis=1))         # (flights, components)
    assert np.all(moved[:, 0] > moved[:, 1])           # the first is the one held
    assert np.all(moved[:, 0] <= 1.5 * held.steps)     # about one step limit per step
