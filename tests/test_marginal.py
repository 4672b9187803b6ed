"""The flux marginal of the (location, flux) posterior: CDF, quantiles and CRPS against brute
force and the one-candidate exact posterior."""

import math

import numpy as np
import pytest

from fluxpilot.inference.exact import crps_exact, exact_posterior
from fluxpilot.inference.location import location_posterior
from fluxpilot.inference.marginal import crps_flux, flux_cdf, flux_quantiles

MU0, S0 = math.log(100.0), math.log(3.0)
KW = dict(prior_log_mean=MU0, prior_log_sd=S0)


def _brute_mixture(I, S, p, u):
    """Mixture density of ln flux on a dense grid u, per flight (brute force)."""
    lg = (-0.5 * ((u[None, None, :] - MU0) / S0) ** 2 + S[..., None] * np.exp(u)
          - 0.5 * I[..., None] * np.exp(2 * u))
    d = np.exp(lg - lg.max(axis=2, keepdims=True))
    d /= np.trapezoid(d, u, axis=2)[..., None]
    return np.sum(p[..., None] * d, axis=1)


def test_one_candidate_is_the_exact_posterior():
    rng = np.random.default_rng(0)
    k = np.full(12, 0.8)
    c = 400 + k * 250 + rng.normal(0, math.sqrt(75), 12)
    I = np.array([[np.sum(k * k / 75)]])
    S = np.array([[np.sum(k * (c - 400) / 75)]])
    post = location_posterior(I, S, **KW)
    ex = exact_posterior(c, k, background_ppm=400, obs_var=75, prior_median=100,
                         prior_geometric_sd=3)
    np.testing.assert_allclose(flux_quantiles(post, I, S, [0.05, 0.5, 0.95], **KW)[0],
                               ex.quantile([0.05, 0.5, 0.95]), rtol=5e-4)
    assert flux_cdf(post, I, S, 250.0, **KW)[0] == pytest.approx(
        np.interp(math.log(250.0), ex.log_flux, ex.cdf()), abs=2e-4)
    many = 4000
    Im, Sm = np.repeat(I, many, 0), np.repeat(S, many, 0)
    cr = crps_flux(location_posterior(Im, Sm, **KW), Im, Sm, 250.0, **KW,
                   rng=np.random.default_rng(1))
    exact = float(crps_exact(I[0], S[0], 250.0, **KW)[0])
    assert abs(cr.mean() - exact) < 4 * cr.std() / math.sqrt(many)


def test_a_mixture_of_candidates_against_brute_force():
    rng = np.random.default_rng(2)
    F, C = 6, 5
    I = rng.uniform(0.0, 0.1, (F, C))
    S = I * rng.uniform(20.0, 600.0, (F, C))
    I[0] = S[0] = 0.0                                 # one flight that saw nothing
    post = location_posterior(I, S, **KW)
    u = np.linspace(MU0 - 12 * S0, MU0 + 12 * S0, 200001)
    dens = _brute_mixture(I, S, post.p, u)
    cdf = np.concatenate([np.zeros((F, 1)), np.cumsum(
        0.5 * np.diff(u) * (dens[:, 1:] + dens[:, :-1]), axis=1)], axis=1)
    ref_q = np.array([np.exp(np.interp([0.05, 0.5, 0.95], cdf[f], u)) for f in range(F)])
    np.testing.assert_allclose(flux_quantiles(post, I, S, [0.05, 0.5, 0.95], **KW), ref_q,
                               rtol=5e-4)
    y = rng.uniform(50.0, 400.0, F)
    np.testing.assert_allclose(flux_cdf(post, I, S, y, **KW),
                               [np.interp(math.log(y[f]), u, cdf[f]) for f in range(F)],
                               atol=1e-4)
    # the CRPS by draws, averaged over repeats, against the brute-force integral
    x = np.exp(u)
    ref = [np.trapezoid(np.where(x >= y[f], (1 - cdf[f]) ** 2, cdf[f] ** 2), x) for f in range(F)]
    reps = 400
    Ir, Sr = np.repeat(I, reps, 0), np.repeat(S, reps, 0)
    cr = crps_flux(location_posterior(Ir, Sr, **KW), Ir, Sr, np.repeat(y, reps), **KW,
                   rng=np.random.default_rng(3)).reshape(F, reps)
    sem = cr.std(axis=1) / math.sqrt(reps)
    assert np.all(np.abs(cr.mean(axis=1) - ref) < 4 * sem + 1e-3 * np.asarray(ref))


def test_shapes_are_checked_and_inputs_kept():
    I = np.full((3, 2), 0.01)
    S = np.full((3, 2), 2.0)
    post = location_posterior(I, S, **KW)
    I0, S0_ = I.copy(), S.copy()
    flux_cdf(post, I, S, 100.0, **KW)
    np.testing.assert_array_equal(I, I0)
    np.testing.assert_array_equal(S, S0_)
    with pytest.raises(ValueError, match="same"):
        flux_cdf(post, I[:2], S[:2], 100.0, **KW)


def test_the_fast_marginal_agrees_with_the_exact_referee_on_survey_flights():
    # inference.location's flux_cdf / crps_location integrate the marginal exactly (slowly);
    # these tables and draws are what evaluation uses at every step
    from fluxpilot.agents import get_policy
    from fluxpilot.config import SURVEY
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.inference import location

    dyn = SamplingDynamics(SURVEY, None)
    policy = get_policy("tomax", SURVEY, None)
    rng = np.random.default_rng(4)
    n = 300
    st = dyn.reset(n, rng, start=(9, 0), flux=np.exp(MU0 + S0 * rng.standard_normal(n)))
    for _ in range(8):
        dyn.step(st, policy.act(dyn.observation(st), dyn.action_mask(st), rng), rng)
    y = st.true_flux
    np.testing.assert_allclose(flux_cdf(st.posterior, st.info, st.score, y, **KW),
                               location.flux_cdf(st.info, st.score, y[:, None], **KW)[:, 0],
                               atol=2e-4)
    exact = location.crps_location(st.info, st.score, y, **KW)
    reps = 20
    mc = np.mean([crps_flux(st.posterior, st.info, st.score, y, **KW,
                            rng=np.random.default_rng(10 + r)) for r in range(reps)], axis=0)
    assert abs(mc.mean() / exact.mean() - 1.0) < 0.02


def test_crps_flux_gain_is_zero_on_average_without_data_and_positive_with():
    # the reward crps-flux-gain = CRPS of the prior - CRPS of the marginal, truths drawn from
    # the prior: with no footprint the marginal is the prior (gain 0 within its sampling
    # error); with an informative observation the gain is positive on average
    from fluxpilot.env.rewards import Belief, get_reward

    rng = np.random.default_rng(11)
    F, C = 4000, 4
    truth = np.exp(rng.normal(MU0, S0, F))
    reward = get_reward("crps-flux-gain").fn
    R = 75.0                                        # ppm^2

    def gain(I, S):
        post = location_posterior(I, S, prior_log_mean=MU0, prior_log_sd=S0)
        b = Belief(None, None, None, None, None, None, None, truth, post, None, I, S,
                   (MU0, S0), np.random.default_rng(3))
        return reward(b)

    g0 = gain(np.zeros((F, C)), np.zeros((F, C)))
    assert abs(g0.mean()) < 3 * g0.std() / math.sqrt(F) + 1e-9
    k = np.zeros((F, C))
    k[:, 0] = 0.5                                   # every flight sees candidate 0, its source
    y = k[:, 0] * truth + rng.normal(0.0, math.sqrt(R), F)
    g1 = gain(k * k / R, k * y[:, None] / R)
    assert g1.mean() > 10 * g1.std() / math.sqrt(F)


def test_the_prior_alone_to_its_closed_form_in_the_tails():
    # the tables' CDF is the cubic through the end-corrected nodes; the integral of the
    # piecewise-linear density between them was 3e-3 off at the 0.999 quantile, 4.5e-5 in
    # the CDF at 50 mg m^-2 s^-1
    from scipy import stats

    I = S = np.zeros((1, 1))
    post = location_posterior(I, S, **KW)
    q = np.array([0.001, 0.01, 0.5, 0.99, 0.999])
    np.testing.assert_allclose(flux_quantiles(post, I, S, q, **KW)[0],
                               np.exp(MU0 + S0 * stats.norm.ppf(q)), rtol=3e-4)
    for y in (20.0, 50.0, 300.0, 1000.0):
        assert flux_cdf(post, I, S, y, **KW)[0] == pytest.approx(
            stats.norm.cdf((math.log(y) - MU0) / S0), abs=1e-5)


def test_bad_probabilities_and_fluxes_are_refused():
    I = S = np.zeros((1, 2))
    post = location_posterior(I, S, **KW)
    for q in ([0.0], [1.5], [np.nan]):
        with pytest.raises(ValueError, match=r"in \(0, 1\)"):
            flux_quantiles(post, I, S, q, **KW)
    for y in (0.0, -3.0, np.inf):
        with pytest.raises(ValueError, match="finite and > 0"):
            flux_cdf(post, I, S, y, **KW)


@pytest.mark.parametrize("prior_sds, noise_sds", [(5, 5), (6, 6), (6, 7), (7, 8)])
def test_a_data_peak_far_above_the_prior_beside_its_bump_or_tail(prior_sds, noise_sds):
    # one cell whose data put the flux prior_sds prior sds above the median, at noise_sds
    # noise sds: a prior-shaped bump (or a lower tail of ~1e-3) and a peak 1/noise_sds wide.
    # Tables spread evenly over mean +- 10 sd missed the peak (quantiles 180% off, the CDF
    # non-monotone) or cut the tail (the 0.001 quantile 8 times too high)
    phi = math.exp(MU0 + prior_sds * S0)
    I = np.array([[(noise_sds / phi) ** 2]])
    S = I * phi
    lo = MU0 - 12 * S0
    u = np.unique(np.concatenate([np.linspace(lo, math.log(phi) + 2, 400001),
                                  math.log(phi) + np.linspace(-1, 1, 200001)]))
    lg = -0.5 * ((u - MU0) / S0) ** 2 + S[0, 0] * np.exp(u) - 0.5 * I[0, 0] * np.exp(2 * u)
    d = np.exp(lg - lg.max())
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * np.diff(u) * (d[1:] + d[:-1]))])
    cdf /= cdf[-1]
    probs = np.array([0.001, 0.01, 0.25, 0.5, 0.75, 0.99, 0.999])
    post = location_posterior(I, S, **KW)
    np.testing.assert_allclose(flux_quantiles(post, I, S, probs, **KW)[0],
                               np.exp(np.interp(probs, cdf, u)), rtol=5e-4)
    ys = np.exp(np.linspace(MU0 - 3 * S0, math.log(phi) + 0.5, 2000))
    many = np.repeat(I, ys.size, 0), np.repeat(S, ys.size, 0)
    got = flux_cdf(location_posterior(*many, **KW), *many, ys, **KW)
    np.testing.assert_allclose(got, np.interp(np.log(ys), u, cdf), atol=5e-5)
    assert np.all(np.diff(got) >= -1e-7)


def test_the_table_ends_where_the_density_has_fallen_not_millions_of_nats_on():
    # the data term falls as e^{2u}: a range grown from 10 widths ended 1.7e6 nats down,
    # spread the even nodes 0.18 apart and put the 0.999 quantile 1.8e-3 off
    I, S = np.array([[1.9046e-5]]), np.array([[0.009373]])
    u = np.linspace(MU0 - 12 * S0, 9.0, 800001)
    lg = -0.5 * ((u - MU0) / S0) ** 2 + S[0, 0] * np.exp(u) - 0.5 * I[0, 0] * np.exp(2 * u)
    d = np.exp(lg - lg.max())
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * np.diff(u) * (d[1:] + d[:-1]))])
    cdf /= cdf[-1]
    probs = np.array([0.001, 0.5, 0.99, 0.999])
    got = flux_quantiles(location_posterior(I, S, **KW), I, S, probs, **KW)[0]
    np.testing.assert_allclose(got, np.exp(np.interp(probs, cdf, u)), rtol=4e-4)


@pytest.mark.parametrize("flux", [1e8, 1e9])
def test_the_marginal_follows_a_posterior_far_sharper_than_its_grid(flux):
    # 16 noise-free readings of a huge source at one of two candidates: the flux posterior is
    # N(flux, 2.706^2). x (S - I x / 2) lost nats to round-off from I x^2 ~ 1e15 up: at 1e9
    # the median was 0.6 off and the 90% interval 5.1 below and 6.4 above the truth
    info = 16 * 0.64 / 75.0
    I = np.array([[info, info * 1e-4]])
    S = np.array([[info * flux, info * flux * 1e-4]])
    kw = dict(prior_log_mean=math.log(100.0), prior_log_sd=math.log(3.0))
    post = location_posterior(I, S, **kw)
    lo, mid, hi = flux_quantiles(post, I, S, [0.05, 0.5, 0.95], **kw)[0]
    sd = math.sqrt(75.0 / 16) / 0.8
    assert abs(mid - flux) < 0.01 * sd
    assert flux - lo == pytest.approx(1.6448536 * sd, rel=0.01)
    assert hi - flux == pytest.approx(1.6448536 * sd, rel=0.01)
