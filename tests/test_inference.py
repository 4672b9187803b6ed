"""ES-MDA against its numpy reference and the exact posterior; the exact posterior itself."""

import math
import re

import numpy as np
import pytest
from scipy import integrate

from fluxpilot.kernels import streams as fr
from fluxpilot.config.scenario import PAPER
from fluxpilot.inference import esmda as A
from fluxpilot.inference.exact import exact_posterior
from fluxpilot.model import sensing
from fluxpilot.model.footprint import build_footprint

K = build_footprint(PAPER).of(0)
SD = PAPER.sensor.observation_sd_ppm
HOTSPOT_PATH = [(0, 9), (1, 9), (2, 9), (2, 8)] + [(2, 7)] * 12  # upwind start, then hover


def _flights(path, flights, truth, rng):
    kk = np.array([K[c] for c in path])
    obs = np.stack([sensing.observe(np.full(flights, truth), np.full(flights, kc),
                                    background_ppm=400.0, sd_ppm=SD, rng=rng) for kc in kk], axis=1)
    return kk, obs


def test_kernel_equals_numpy_reference_with_the_same_normals():
    rng = np.random.default_rng(11)
    F, M, iters = 37, 100, 4
    u = A.prior_log_ensemble(100.0, 3.0, F, M, rng)
    k = rng.uniform(0.0, 0.9, F)
    c = 400.0 + k * 250.0 + rng.normal(0, SD, F)
    R = rng.uniform(50, 100, F)
    got = A.esmda_update(u, c, k, background_ppm=400.0, obs_var=R, iterations=iters,
                         rng=np.random.default_rng(99))
    seeds = fr.draw_seeds(np.random.default_rng(99), F)
    z = fr.normals_for_seeds(seeds, iters * M).reshape(F, iters, M)
    ref = A.esmda_update_reference(u, c, k, background_ppm=400.0, obs_var=R, alpha=4.0, normals=z)
    np.testing.assert_allclose(got.log_flux, ref.log_flux, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(got.mean, ref.mean, rtol=1e-11)
    np.testing.assert_allclose(got.sd, ref.sd, rtol=1e-9)


def test_the_reference_without_a_step_limit_is_quiet_and_equals_the_kernel():
    # it divided by 1e-300 to compute a restriction it then ignored: an overflow warning
    import warnings

    rng = np.random.default_rng(3)
    u = A.prior_log_ensemble(100.0, 3.0, 50, 100, rng)
    k = rng.uniform(0.1, 0.9, 50)
    c = 400.0 + k * 2e4 + rng.normal(0, SD, 50)      # far up the tail: large steps
    got = A.esmda_update(u, c, k, background_ppm=400.0, obs_var=SD**2, iterations=4,
                         rng=np.random.default_rng(5), step_limit=0.0)
    z = fr.normals_for_seeds(fr.draw_seeds(np.random.default_rng(5), 50), 400).reshape(50, 4, 100)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ref = A.esmda_update_reference(u, c, k, background_ppm=400.0, obs_var=SD**2,
                                       normals=z, step_limit=0.0)
    np.testing.assert_allclose(got.log_flux, ref.log_flux, rtol=1e-11, atol=1e-11)


def test_restricted_steps_equal_the_reference_and_reach_the_data_far_in_the_tail():
    # true fluxes 2000-10000 under a prior of median 100 (2.7-3.6 prior sd): unrestricted,
    # the linear update overshoots by orders of magnitude; restricted, it tempers its way there
    rng = np.random.default_rng(12)
    F, M = 48, 100
    u = A.prior_log_ensemble(100.0, 3.0, F, M, rng)
    truth = rng.uniform(2000.0, 10000.0, F)
    c = 400.0 + 0.8 * truth + rng.normal(0, SD, F)
    got = A.esmda_update(u, c, 0.8, background_ppm=400.0, obs_var=SD**2,
                         rng=np.random.default_rng(7))
    assert np.all(got.steps >= 4) and np.any(got.steps > 4)
    seeds = fr.draw_seeds(np.random.default_rng(7), F)
    S = int(got.steps.max())
    z = fr.normals_for_seeds(seeds, S * M).reshape(F, S, M)
    ref = A.esmda_update_reference(u, c, 0.8, background_ppm=400.0, obs_var=SD**2, normals=z)
    np.testing.assert_array_equal(ref.steps, got.steps)
    np.testing.assert_allclose(got.log_flux, ref.log_flux, rtol=1e-9, atol=1e-9)
    err = np.abs(np.exp(got.mean) / truth - 1.0)
    assert np.median(err) < 0.05 and err.max() < 0.3
    off = A.esmda_update(u, c, 0.8, background_ppm=400.0, obs_var=SD**2,
                         rng=np.random.default_rng(7), step_limit=0.0)
    assert np.all(off.steps == 4)
    assert np.max(np.abs(np.exp(off.mean) / truth - 1.0)) > 10.0   # the overshoot it fixes


def test_same_seed_same_numbers_and_input_untouched():
    u = A.prior_log_ensemble(100.0, 3.0, 64, 100, np.random.default_rng(1))
    u0 = u.copy()
    kw = dict(background_ppm=400.0, obs_var=75.0)
    a = A.esmda_update(u, np.full(64, 550.0), np.full(64, 0.8), rng=np.random.default_rng(5), **kw)
    b = A.esmda_update(u, np.full(64, 550.0), np.full(64, 0.8), rng=np.random.default_rng(5), **kw)
    np.testing.assert_array_equal(a.log_flux, b.log_flux)
    np.testing.assert_array_equal(u, u0)
    assert a.log_flux.dtype == np.float64
    c = A.esmda_update(u, np.full(64, 550.0), np.full(64, 0.8), rng=np.random.default_rng(6), **kw)
    assert not np.array_equal(a.log_flux, c.log_flux)
    # in place
    A.esmda_update(u, np.full(64, 550.0), np.full(64, 0.8), rng=np.random.default_rng(5), out=u, **kw)
    np.testing.assert_array_equal(u, a.log_flux)


def test_zero_footprint_leaves_the_belief_alone():
    u = A.prior_log_ensemble(100.0, 3.0, 8, 100, np.random.default_rng(2))
    a = A.esmda_update(u, np.full(8, 400.0), 0.0, background_ppm=400.0, obs_var=75.0,
                       rng=np.random.default_rng(3))
    np.testing.assert_array_equal(a.log_flux, u)


def test_posterior_moves_toward_the_truth_and_narrows():
    rng = np.random.default_rng(21)
    F, truth = 400, 250.0
    kk, obs = _flights(HOTSPOT_PATH, F, truth, rng)
    u = A.prior_log_ensemble(100.0, 3.0, F, 100, rng)
    errs, sds = [], []
    for t in range(len(HOTSPOT_PATH)):
        a = A.esmda_update(u, obs[:, t], np.full(F, kk[t]), background_ppm=400.0, obs_var=SD**2,
                           rng=rng, out=u)
        errs.append(np.mean(np.abs(np.exp(a.mean) - truth)))
        sds.append(np.mean(a.sd))
    assert errs[-1] < 0.05 * abs(100.0 - truth)
    # after the first hotspot observation every further one narrows the belief
    assert np.all(np.diff(sds[4:]) < 0)
    assert sds[-1] < 0.5 * sds[4] < math.log(3.0)


def _gap(path, flights, seed):
    rng = np.random.default_rng(seed)
    kk, obs = _flights(path, flights, 250.0, rng)
    u = A.prior_log_ensemble(100.0, 3.0, flights, 100, rng)
    for t in range(len(path)):
        A.esmda_update(u, obs[:, t], np.full(flights, kk[t]), background_ppm=400.0, obs_var=SD**2,
                       rng=rng, out=u)
    rel, ratio = [], []
    for f in range(flights):
        ex = exact_posterior(obs[f], kk, background_ppm=400.0, obs_var=SD**2,
                               prior_median=100.0, prior_geometric_sd=3.0)
        rel.append(math.exp(np.median(u[f])) / ex.median - 1.0)
        ratio.append(np.std(u[f]) / ex.sd_log)
    return np.array(rel), np.array(ratio)


def test_sequential_esmda_agrees_with_the_exact_posterior_on_a_paper_flight():
    rel, ratio = _gap(HOTSPOT_PATH, 300, seed=31)
    assert np.mean(np.abs(rel)) < 0.006       # measured 0.25 % over 1000 flights
    assert abs(np.mean(rel)) < 0.002
    assert 0.95 < np.median(ratio) < 1.08     # measured 1.01


def test_whole_flight_esmda_agrees_with_the_exact_posterior():
    rng = np.random.default_rng(41)
    F = 200
    kk, obs = _flights(HOTSPOT_PATH, F, 250.0, rng)
    u = A.prior_log_ensemble(100.0, 3.0, F, 100, rng)
    a = A.esmda_flight(u, obs, np.broadcast_to(kk, obs.shape), background_ppm=400.0,
                       obs_var=SD**2, rng=rng)
    rel = []
    for f in range(F):
        ex = exact_posterior(obs[f], kk, background_ppm=400.0, obs_var=SD**2,
                               prior_median=100.0, prior_geometric_sd=3.0)
        rel.append(math.exp(np.median(a.log_flux[f])) / ex.median - 1.0)
    assert np.mean(np.abs(rel)) < 0.02


def test_whole_flight_step_restriction_reaches_a_flux_deep_in_the_prior_tail():
    # 5,000 under a prior of median 100, geometric sd 3 (3.6 prior sds): plain ES-MDA
    # extrapolates the exponential and overshoots by orders of magnitude; the restricted
    # update matches the exact posterior. Flights at 250 in the same batch are never
    # restricted and come out bit for bit as with the restriction off.
    rng = np.random.default_rng(43)
    F = 40
    truth = np.where(np.arange(F) % 2 == 0, 5000.0, 250.0)
    kk = np.array([K[c] for c in HOTSPOT_PATH])
    obs = np.stack([sensing.observe(truth, np.full(F, kc), background_ppm=400.0, sd_ppm=SD,
                                    rng=rng) for kc in kk], axis=1)
    u = A.prior_log_ensemble(100.0, 3.0, F, 100, rng)
    lo, hi = math.log(100.0) - 12 * math.log(3.0), math.log(100.0) + 12 * math.log(3.0)
    kw = dict(background_ppm=400.0, obs_var=SD**2, log_bounds=(lo, hi))
    plain = A.esmda_flight(u, obs, kk[None, :], rng=np.random.default_rng(1), step_limit=0.0,
                           **kw)
    held = A.esmda_flight(u, obs, kk[None, :], rng=np.random.default_rng(1), **kw)  # limit 3
    far = truth == 5000.0
    assert np.all(plain.steps == 4) and np.all(held.steps[far] > 4)
    np.testing.assert_array_equal(held.log_flux[~far], plain.log_flux[~far])
    np.testing.assert_array_equal(held.steps[~far], 4)
    ex = np.array([exact_posterior(obs[f], kk, background_ppm=400.0, obs_var=SD**2,
                                   prior_median=100.0, prior_geometric_sd=3.0).median
                   for f in np.flatnonzero(far)])
    got_plain = np.exp(np.median(plain.log_flux[far], axis=1))
    got_held = np.exp(np.median(held.log_flux[far], axis=1))
    assert np.median(got_plain / ex) > 10.0               # measured 10,600 times
    assert np.max(np.abs(got_held / ex - 1.0)) < 0.02      # measured within 0.4 %


def test_whole_flight_esmda_refuses_bad_settings():
    u = np.zeros((1, 10))
    kw = dict(background_ppm=400.0, obs_var=1.0, rng=np.random.default_rng(0))
    for bad, match in ((dict(step_limit=-1.0), "step_limit"), (dict(iterations=0), "iterations"),
                       (dict(alpha=0.0), "alpha"), (dict(max_steps=2), "max_steps")):
        with pytest.raises(ValueError, match=match):
            A.esmda_flight(u, [[401.0]], [[1.0]], **kw, **bad)



def test_whole_flight_esmda_says_why_its_covariance_is_singular_and_what_to_do():
    # 16 readings of 1e5 ppm under 1e-12 ppm^2 noise: numpy's bare "Singular matrix" had
    # reached the caller; the message now names the cause and the one-observation route
    u = A.prior_log_ensemble(100.0, 3.0, flights=1, members=100, rng=np.random.default_rng(1))
    with pytest.raises(np.linalg.LinAlgError, match=r"singular in floating point: .*"
                                                    r"sufficient_statistics"):
        A.esmda_flight(u, np.full((1, 16), 1e5), np.full((1, 16), 0.05), background_ppm=400.0,
                       obs_var=1e-12, rng=np.random.default_rng(0))


def test_exact_posterior_against_adaptive_quadrature():
    obs = np.array([420.0, 455.0, 610.0])
    kk = np.array([K[3, 6], K[2, 6], K[2, 7]])
    ex = exact_posterior(obs, kk, background_ppm=400.0, obs_var=75.0, prior_median=100.0,
                           prior_geometric_sd=3.0)

    def unnorm(u):
        resid = obs - 400.0 - kk * math.exp(u)
        return math.exp(-0.5 * ((u - math.log(100)) / math.log(3)) ** 2 - 0.5 * np.sum(resid**2) / 75.0)

    z, _ = integrate.quad(unnorm, 0.0, 10.0, points=[5.5], limit=200)
    mean, _ = integrate.quad(lambda u: math.exp(u) * unnorm(u) / z, 0.0, 10.0, points=[5.5],
                             limit=200)
    assert ex.mean == pytest.approx(mean, rel=1e-6)
    half, _ = integrate.quad(lambda u: unnorm(u) / z, 0.0, math.log(ex.median), limit=200)
    assert half == pytest.approx(0.5, abs=1e-5)
    q = ex.quantile([0.05, 0.95])
    assert q[0] < ex.median < q[1]


def test_exact_posterior_prior_only_is_lognormal():
    ex = exact_posterior([400.0], [0.0], background_ppm=400.0, obs_var=75.0,
                           prior_median=100.0, prior_geometric_sd=3.0)
    assert ex.median == pytest.approx(100.0, rel=1e-6)
    assert ex.mean == pytest.approx(100.0 * math.exp(0.5 * math.log(3) ** 2), rel=1e-5)
    assert ex.quantile(0.95) == pytest.approx(100.0 * 3 ** 1.6448536, rel=1e-4)


def test_bad_shapes():
    u = np.zeros((4, 10))
    with pytest.raises(ValueError, match="obs_ppm"):
        A.esmda_update(u, np.zeros(3), 0.5, background_ppm=400.0, obs_var=75.0,
                       rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="members"):
        A.esmda_update(np.zeros((4, 1)), np.zeros(4), 0.5, background_ppm=400.0, obs_var=75.0,
                       rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="obs_var"):
        A.esmda_update(u, np.zeros(4), 0.5, background_ppm=400.0, obs_var=0.0,
                       rng=np.random.default_rng(0))


@pytest.mark.parametrize("bad", [dict(obs_ppm=[math.nan] * 4), dict(footprint=math.inf),
                                 dict(obs_var=math.inf), dict(background_ppm=math.nan),
                                 dict(alpha=math.inf)])
def test_the_updates_refuse_data_that_is_not_finite(bad):
    # each had passed a NaN into the ensemble (or, alpha = inf, returned the prior unchanged)
    u = A.prior_log_ensemble(100.0, 3.0, 4, 20, np.random.default_rng(0))
    kw = dict(obs_ppm=np.full(4, 600.0), footprint=0.8, background_ppm=400.0, obs_var=75.0)
    kw.update(bad)
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        A.esmda_update(u, kw.pop("obs_ppm"), kw.pop("footprint"), rng=np.random.default_rng(1),
                       **kw)
    kw = dict(obs_ppm=np.full((4, 2), 600.0), footprint=0.8, background_ppm=400.0, obs_var=75.0)
    kw.update({k: (np.full((4, 2), v[0]) if k == "obs_ppm" else v) for k, v in bad.items()})
    with pytest.raises(ValueError, match=name):
        A.esmda_flight(u, kw.pop("obs_ppm"), kw.pop("footprint"), rng=np.random.default_rng(1),
                       **kw)


def test_exact_forms_refuse_inconsistent_sums_and_find_a_mode_far_below_the_prior():
    import math

    from fluxpilot.inference.exact import crps_exact, exact_posterior

    kw = dict(prior_log_mean=math.log(100.0), prior_log_sd=math.log(3.0))
    for info, score in ((-1.0, 0.0), (0.0, 5.0), (np.nan, 0.0)):
        with pytest.raises(ValueError):
            crps_exact([info], [score], [100.0], **kw)
    with pytest.raises(ValueError, match="obs_var"):
        exact_posterior([500.0], [1.0], background_ppm=400.0, obs_var=-75.0,
                        prior_median=100.0, prior_geometric_sd=3.0)
    # a reading far below background with a strong footprint: the mode is many prior sds
    # under the prior's (the grid used to stop at -12 sd and miss it)
    Rv, k = 75.0, math.sqrt(1e9 * 75.0)
    p = exact_posterior([400.0 - 30 * math.sqrt(1e9) * Rv / k], [k], background_ppm=400.0,
                        obs_var=Rv, prior_median=100.0, prior_geometric_sd=3.0)
    u = np.linspace(-60, 10, 200001)
    lg = -0.5 * ((u - math.log(100.0)) / math.log(3.0)) ** 2 - 30 * math.sqrt(1e9) * np.exp(u) \
        - 0.5 * 1e9 * np.exp(2 * u)
    w = np.exp(lg - lg.max())
    assert p.mean_log == pytest.approx(np.sum(w * u) / np.sum(w), abs=1e-3)


@pytest.mark.parametrize("z", [500.0, 1e4, 1e5])
def test_crps_exact_of_a_sharp_posterior_is_the_normal_closed_form(z):
    # signal-to-noise z at 250 mg m^-2 s^-1: the posterior is N(250, (250 / z)^2) to within
    # 1/z, the prior negligible. One coarse pass placed 801 nodes over at least 0.1 in ln
    # flux, a few nodes on a posterior 1e-4 wide: the CRPS 57% off at the median (z = 1e4)
    from scipy import stats

    from fluxpilot.inference.exact import crps_exact

    info, score = (z / 250.0) ** 2, 250.0 * (z / 250.0) ** 2
    sd = 250.0 / z
    zz = np.linspace(-2.5, 2.5, 21)
    got = crps_exact(np.full(21, info), np.full(21, score), 250.0 + sd * zz,
                     prior_log_mean=np.log(100.0), prior_log_sd=np.log(3.0))
    want = sd * (zz * (2 * stats.norm.cdf(zz) - 1) + 2 * stats.norm.pdf(zz) - 1 / np.sqrt(np.pi))
    np.testing.assert_allclose(got, want, rtol=5e-3)


@pytest.mark.parametrize("gsd, rtol", [(3.0, 5e-5), (10.0, 1e-4), (1000.0, 1e-3)])
def test_crps_exact_of_an_uninformed_flight_is_the_lognormal_closed_form(gsd, rtol):
    # with no information the posterior is the prior: 801 nodes had scored it 0.5% high at a
    # prior geometric sd of 1000 (4e-4 at 10), the trapezoid's second-order bias
    from fluxpilot.inference.exact import crps_exact
    from fluxpilot.inference.scores import crps_lognormal

    truth = np.array([3.0, 100.0, 250.0, 1e4])
    got = crps_exact(np.zeros(4), np.zeros(4), truth, prior_log_mean=np.log(100.0),
                     prior_log_sd=np.log(gsd))
    want = crps_lognormal(np.log(100.0), np.log(gsd), truth)
    np.testing.assert_allclose(got, want, rtol=rtol)


@pytest.mark.parametrize("flux", [1e6, 1e7, 1e8, 1e9])
def test_exact_forms_follow_a_posterior_far_sharper_than_their_first_grid(flux):
    # 16 noise-free readings of a huge source: the posterior is N(flux, 2.706^2) in the
    # flux, an sd of ln flux of 2.7 / flux. One refinement left 1e8 a node wide (sd_log
    # 4e-15, median 20 off, CRPS 14 for 0.63), and -info phi^2 / 2 + score phi lost nats
    # to round-off from 1e8 up
    from fluxpilot.inference.exact import crps_exact, sufficient_statistics

    c, k = np.full(16, 400.0 + 0.8 * flux), np.full(16, 0.8)
    sd = math.sqrt(75.0 / 16) / 0.8
    p = exact_posterior(c, k, background_ppm=400.0, obs_var=75.0, prior_median=100.0,
                        prior_geometric_sd=3.0)
    assert p.median == pytest.approx(flux, abs=0.05 * sd)
    assert p.sd_log == pytest.approx(sd / flux, rel=0.01)
    info, score = sufficient_statistics(c, k, background_ppm=400.0, obs_var=np.full(16, 75.0))
    got = crps_exact([info], [score], flux, prior_log_mean=math.log(100.0),
                     prior_log_sd=math.log(3.0))[0]
    assert got == pytest.approx(sd * (2 * 0.3989422804014327 - 1 / math.sqrt(math.pi)),
                                rel=0.01)


def test_exact_posterior_refuses_no_or_non_finite_observations():
    kw = dict(background_ppm=400.0, obs_var=75.0, prior_median=100.0, prior_geometric_sd=3.0)
    with pytest.raises(ValueError, match="must be finite"):
        exact_posterior([np.nan, 600.0], [0.8, 0.8], **kw)
    with pytest.raises(ValueError, match="must be finite"):
        exact_posterior([600.0], [np.inf], **kw)
    with pytest.raises(ValueError, match="no observations"):
        exact_posterior([], [], **kw)


def test_the_sufficient_statistics_under_an_uncertain_background_stay_exact_and_nonnegative():
    # info - a^2 / (1/sb^2 + D) cancelled below 0 for flat footprints under a background sd of
    # 1e4 ppm and readings good to 1e-3 ppm, and the location posterior refused it
    from fractions import Fraction

    from fluxpilot.inference.exact import sufficient_statistics

    rng = np.random.default_rng(0)
    k = 1.0 + 1e-7 * rng.random((50, 16))
    info, _ = sufficient_statistics(600.0 + rng.random(50), k, background_ppm=400.0,
                                    obs_var=1e-6, background_sd_ppm=1e4)
    assert info.min() >= 0.0
    # against exact rational arithmetic, on well-posed cases
    for _ in range(10):
        n = int(rng.integers(1, 8))
        k, c = rng.random((n, 3)), 400.0 + 50.0 * rng.random(n)
        var, sb = rng.uniform(1.0, 100.0, n), float(rng.uniform(0.1, 50.0))
        info, score = sufficient_statistics(c, k, background_ppm=400.0, obs_var=var,
                                            background_sd_ppm=sb)
        d = [1 / Fraction(float(v)) for v in var]
        e = [Fraction(float(x)) - 400 for x in c]
        for j in range(3):
            kj = [Fraction(float(x)) for x in k[:, j]]
            a = sum(di * ki for di, ki in zip(d, kj))
            den = 1 / Fraction(sb) ** 2 + sum(d)
            exact_info = sum(di * ki * ki for di, ki in zip(d, kj)) - a * a / den
            exact_score = (sum(di * ki * ei for di, ki, ei in zip(d, kj, e))
                           - a * sum(di * ei for di, ei in zip(d, e)) / den)
            assert info[j] == pytest.approx(float(exact_info), rel=1e-13)
            assert score[j] == pytest.approx(float(exact_score), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("info, score, gsd", [(1e6, -1e11, 3.0), (1e12, -1e14, 30.0)])
def test_the_exact_posterior_of_readings_far_below_the_background(info, score, gsd):
    # written about its peak score/info < 0, the log-likelihood carried 1/2 score^2 / info
    # (5e15 nats) at every node and rounded the flux's own nats away: a median 4% (12%) off
    from fluxpilot.inference.exact import posterior_grids

    mu0, s0 = math.log(100.0), math.log(gsd)
    # the reference: a dense grid over ln flux of -1/2 info phi^2 + score phi (no
    # cancellation for score < 0)
    u = np.linspace(-80.0, mu0 + 8 * s0, 2_000_001)
    lp = -0.5 * ((u - mu0) / s0) ** 2 - 0.5 * info * np.exp(2 * u) + score * np.exp(u)
    d = np.exp(lp - lp.max())
    cdf = np.cumsum(d) / d.sum()
    median = math.exp(float(np.interp(0.5, cdf, u)))
    k = math.sqrt(info)
    ex = exact_posterior([400.0 + score / k], [k], background_ppm=400.0, obs_var=1.0,
                         prior_median=100.0, prior_geometric_sd=gsd)
    assert ex.median == pytest.approx(median, rel=2e-4, abs=0.0)
    g, dens = posterior_grids([info], [score], prior_log_mean=mu0, prior_log_sd=s0)
    c = np.cumsum(dens[0] * np.gradient(g[0]))
    assert math.exp(float(np.interp(0.5, c / c[-1], g[0]))) == pytest.approx(median, rel=1e-2,
                                                                         abs=0.0)


@pytest.mark.parametrize("kw, said", [
    ({"prior_geometric_sd": 1.0}, r"`prior_geometric_sd` must be a finite number > 1, not 1.0"),
    ({"prior_geometric_sd": 0.5}, r"> 1, not 0.5"),           # had given a median of 248.6
    ({"footprint": [-0.8]}, r"`footprint` must be >= 0"),      # assimilated as a plume
    ({"prior_median": 0.0}, r"`prior_median` must be a finite number > 0"),
    ({"points": 1}, r"`points` must be an integer >= 2, got 1"),
    ({"obs_ppm": [[600.0]]}, r"shape \(n,\), not \(1, 1\)"),
    ({"footprint": [0.8, 0.5]}, r"of the shape of `obs_ppm`, \(1,\)"),
])
def test_the_exact_posterior_refuses_what_the_prior_and_the_ensemble_refuse(kw, said):
    args = {"obs_ppm": [600.0], "footprint": [0.8], "background_ppm": 400.0, "obs_var": 75.0,
            "prior_median": 100.0, "prior_geometric_sd": 3.0, **kw}
    with pytest.raises(ValueError, match=said):
        exact_posterior(args.pop("obs_ppm"), args.pop("footprint"), **args)


def test_a_footprint_refuses_cells_off_its_grid_and_unknown_sources():
    # numpy had wrapped (-1, 0) round to the far edge's (9, 0)
    fp = build_footprint(PAPER)
    for call, said in [(lambda: fp.at(-1, 0), r"cell \(-1, 0\) is off the 10 x 10 grid"),
                       (lambda: fp.at(np.array([1, 2]), np.array([3, 12])), r"cell \(2, 12\)"),
                       (lambda: fp.at(2.5, 7), "integer indices"),
                       (lambda: fp.of(1), r"an index 0 to 0 of the footprint's 1 source"),
                       (lambda: fp.at(2, 7, source=-1), "an index 0 to 0"),
                       # field and hotspot had taken -1 for the last source, True for [1]
                       (lambda: fp.field(1.0, -1), "an index 0 to 0"),
                       (lambda: fp.field(1.0, True), "not True"),
                       (lambda: fp.hotspot(1), "an index 0 to 0")]:
        with pytest.raises(ValueError, match=said):
            call()
    assert fp.at(2, 7) == fp.values[0, 2, 7] and fp.at(np.array([[2]]), [[7]]).shape == (1, 1)
    from fluxpilot.model.footprint import Footprint
    with pytest.raises(ValueError, match="finite and >= 0"):
        Footprint(-fp.values, 400.0)


def test_the_exact_posterior_runs_on_numpy_1_26_which_has_trapz_not_trapezoid():
    # requirements allow numpy 1.26, whose integral is np.trapz: infer had raised
    # AttributeError there
    import subprocess
    import sys

    code = ("import numpy as np\nt = np.trapezoid\ndel np.trapezoid\nnp.trapz = t\n"
            "from fluxpilot.inference.exact import exact_posterior\n"
            "p = exact_posterior([410.0, 420.0], [0.05, 0.1], background_ppm=400.0, "
            "obs_var=4.0, prior_median=100.0, prior_geometric_sd=3.0)\n"
            "print(round(float(p.median), 6))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    from fluxpilot.inference.exact import exact_posterior

    p = exact_posterior([410.0, 420.0], [0.05, 0.1], background_ppm=400.0, obs_var=4.0,
                        prior_median=100.0, prior_geometric_sd=3.0)
    assert float(r.stdout) == round(float(p.median), 6)


@pytest.mark.parametrize("call, said", [
    # a negative or nan background sd had been a known background; a nan background an
    # IndexError; a nan prior median a nan belief without a word
    (lambda: _posterior(background_sd_ppm=-5.0), "`background_sd_ppm` must be a finite"),
    (lambda: _posterior(background_sd_ppm=float("nan")), "`background_sd_ppm` must be"),
    (lambda: _posterior(background_ppm=float("nan")), "`background_ppm` must be a finite"),
    (lambda: _posterior(background_ppm=float("inf")), "`background_ppm` must be a finite"),
    (lambda: _ensemble(float("nan"), 3.0), "`median` must be a finite number > 0, not nan"),
    (lambda: _ensemble(0.0, 3.0), "`median` must be a finite number > 0, not 0.0"),
    (lambda: _ensemble(100.0, 0.5), "`geometric_sd` must be a finite number > 1, not 0.5"),
])
def test_the_exact_posterior_and_the_prior_ensemble_refuse_what_they_cannot_mean(call, said):
    with pytest.raises(ValueError, match=re.escape(said)):
        call()


def _posterior(**kw):
    from fluxpilot.inference.exact import exact_posterior
    return exact_posterior([430.0, 450.0], [0.8, 0.1], **{"background_ppm": 400.0, **kw},
                           obs_var=75.0, prior_median=100.0, prior_geometric_sd=3.0)


def _ensemble(median, gsd):
    from fluxpilot.inference.esmda import prior_log_ensemble
    return prior_log_ensemble(median, gsd, 1, 5, np.random.default_rng(0))


def test_one_update_is_the_textbook_gain_with_moments_over_n():
    # conventions.md: covariances with 1/N (ddof 0), perturbed observations c + sqrt(alpha R)
    # z. Every property test had passed ddof 1 in the kernel and the reference together
    from fluxpilot.inference.esmda import esmda_update_reference

    u, z = [3.9, 4.6, 5.3], [0.3, -1.1, 0.8]
    c, k, b, R = 600.0, 0.8, 400.0, 75.0
    y = [b + k * math.exp(v) for v in u]
    mu, my = sum(u) / 3, sum(y) / 3
    cov = sum((ui - mu) * (yi - my) for ui, yi in zip(u, y)) / 3
    var = sum((yi - my) ** 2 for yi in y) / 3
    want = [ui + cov / (var + R) * (c + math.sqrt(R) * zi - yi) for ui, yi, zi in zip(u, y, z)]
    got = esmda_update_reference(np.array([u]), c, k, background_ppm=b, obs_var=R,
                                 iterations=1, normals=np.array([[z]]), step_limit=0.0)
    np.testing.assert_allclose(got.log_flux[0], want, rtol=1e-13)
