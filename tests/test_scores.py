"""Scores: CRPS against scoringrules, KL and entropy properties."""

import numpy as np
import pytest
import scoringrules
from scipy import stats

from fluxpilot.inference.scores import (crps_ensemble, crps_lognormal, entropy_lognormal, kl_normal,
                                       lognormal_fit)


def test_crps_matches_scoringrules_energy_form():
    rng = np.random.default_rng(3)
    ens = rng.lognormal(5.5, 0.3, size=(50, 100))
    obs = rng.uniform(200, 300, size=50)
    ref = scoringrules.crps_ensemble(obs, ens, estimator="nrg")
    np.testing.assert_allclose(crps_ensemble(ens, obs), ref, rtol=1e-12)


def test_crps_matches_direct_double_sum():
    rng = np.random.default_rng(4)
    x = rng.normal(size=17)
    y = 0.3
    direct = np.mean(np.abs(x - y)) - 0.5 * np.mean(np.abs(x[:, None] - x[None, :]))
    assert crps_ensemble(x, y) == pytest.approx(direct, rel=1e-12)


def test_crps_properties():
    assert crps_ensemble(np.full((3, 100), 250.0), 250.0) == pytest.approx(np.zeros(3), abs=1e-12)
    rng = np.random.default_rng(5)
    ens = rng.normal(size=(200, 30))
    assert np.all(crps_ensemble(ens, rng.normal(size=200)) >= 0)
    # a sharper ensemble centred on the truth scores better
    assert crps_ensemble(rng.normal(0, 0.1, 100), 0.0) < crps_ensemble(rng.normal(0, 1, 100), 0.0)
    # a single member reduces to the absolute error
    assert crps_ensemble([3.0], 1.0) == pytest.approx(2.0)


def test_crps_shapes_and_errors():
    assert crps_ensemble(np.zeros((4, 5, 10)), np.zeros((4, 5))).shape == (4, 5)
    with pytest.raises(ValueError, match="not compatible"):
        crps_ensemble(np.zeros((3, 5)), np.zeros(4))
    with pytest.raises(ValueError, match="members axis"):
        crps_ensemble(np.zeros((3, 0)), np.zeros(3))


def test_kl_properties():
    assert kl_normal(1.0, 0.5, 1.0, 0.5) == 0.0
    rng = np.random.default_rng(6)
    mq, mp = rng.normal(size=(2, 1000))
    sq, sp = rng.uniform(0.01, 2, size=(2, 1000))
    assert np.all(kl_normal(mq, sq, mp, sp) >= 0)
    # against numerical integration for one pair
    q, p = stats.norm(0.3, 0.2), stats.norm(-0.1, 0.7)
    xs = np.linspace(-3, 3, 200001)
    numeric = np.trapezoid(q.pdf(xs) * (q.logpdf(xs) - p.logpdf(xs)), xs)
    assert kl_normal(0.3, 0.2, -0.1, 0.7) == pytest.approx(numeric, rel=1e-6)


def test_kl_of_identical_ensembles_is_zero():
    ens = np.random.default_rng(7).lognormal(4.6, 1.1, size=(5, 100))
    m, s = lognormal_fit(ens)
    np.testing.assert_array_equal(kl_normal(m, s, m, s), 0.0)


def test_entropy_matches_scipy_and_falls_with_median():
    for m, s in [(np.log(100), np.log(3)), (5.5, 0.01), (0.0, 2.0)]:
        assert entropy_lognormal(m, s) == pytest.approx(stats.lognorm(s=s, scale=np.exp(m)).entropy())
    assert entropy_lognormal(4.0, 0.5) < entropy_lognormal(5.0, 0.5)


def test_lognormal_fit_is_ddof0():
    x = np.exp(np.array([[1.0, 2.0, 3.0]]))
    m, s = lognormal_fit(x)
    assert m[0] == pytest.approx(2.0) and s[0] == pytest.approx(np.sqrt(2 / 3))


def test_crps_lognormal_matches_scoringrules_and_a_large_ensemble():
    y = np.array([0.5, 30.0, 100.0, 250.0, 1e4])
    got = crps_lognormal(np.log(100.0), np.log(3.0), y)
    np.testing.assert_allclose(got, scoringrules.crps_lognormal(y, np.log(100.0), np.log(3.0)),
                               rtol=1e-12)
    ens = np.exp(np.random.default_rng(0).normal(np.log(100.0), np.log(3.0), 200_000))
    np.testing.assert_allclose(got, crps_ensemble(np.tile(ens, (5, 1)), y), rtol=5e-3)


def test_a_lognormal_of_no_spread_is_a_point_mass_at_its_median():
    # sd_log = 0 is allowed, and at y = e^m the closed form had been 0/0 = nan
    y = np.array([50.0, 100.0, 250.0])
    got = crps_lognormal(np.log(100.0), 0.0, y)
    np.testing.assert_allclose(got, np.abs(y - 100.0), atol=1e-12)
    np.testing.assert_allclose(got, crps_ensemble(np.full((3, 4), 100.0), y), atol=1e-12)
    # the limit agrees: a tiny spread scores as the point mass
    np.testing.assert_allclose(crps_lognormal(np.log(100.0), 1e-9, y), got, atol=1e-6)


def test_negative_spreads_and_fluxes_are_refused():
    # entropy had scored a log-sd of -0.5 as +0.5, kl_normal returned nan with a warning,
    # crps_lognormal nan at a flux of -1
    for call in (lambda: entropy_lognormal(5.0, -0.5), lambda: kl_normal(1.0, -0.5, 0.0, 1.0),
                 lambda: kl_normal(1.0, 0.5, 0.0, -1.0), lambda: crps_lognormal(5.0, 0.5, -1.0)):
        with pytest.raises(ValueError, match="must be >= 0"):
            call()
    # at 0 the closed form is the lognormal's CRPS there, E|X| - E|X - X'| / 2
    m, s = 1.0, 0.5
    mean = np.exp(m + s * s / 2)
    spread = 2 * mean * (2 * stats.norm.cdf(s / np.sqrt(2)) - 1)      # E|X - X'|
    assert float(crps_lognormal(m, s, 0.0)) == pytest.approx(mean - spread / 2)


def test_crps_from_log_is_nan_past_exps_range_as_the_exp_is():
    # the fast exp saturates at exp(709): a member at a log of 710 had scored a finite
    # 9.1e306, which a crps reward passes on, where crps_ensemble(np.exp(...)) is nan
    from fluxpilot.inference.scores import crps_ensemble_from_log

    with np.errstate(over="ignore", invalid="ignore"):
        assert np.isnan(crps_ensemble(np.exp([0.0, 710.0, 1.0]), 2.0))
    out = crps_ensemble_from_log([[0.0, 710.0, 1.0], [0.0, 709.0, 1.0]], 2.0)
    assert np.isnan(out[0]) and out[1] == pytest.approx(
        float(crps_ensemble(np.exp([0.0, 709.0, 1.0]), 2.0)), rel=1e-12)
