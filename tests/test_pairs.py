"""The exact posterior of two sources at unknown cells, against a 2-D brute force."""

import math

import numpy as np
import pytest

from fluxpilot.inference import pairs as PP
from fluxpilot.inference.location import location_posterior

MU0, S0 = math.log(100.0), math.log(3.0)
PRIOR = dict(prior_log_mean=MU0, prior_log_sd=S0)
R = 75.0


def _sums(rng, C, n_obs, cells, fluxes):
    I = np.zeros((1, C, C))
    S = np.zeros((1, C))
    for _ in range(n_obs):
        k = rng.exponential(0.2, C)
        c = sum(k[a] * phi for a, phi in zip(cells, fluxes)) + rng.normal(0, math.sqrt(R))
        PP.add_observation_pairs(I, S, k[None], [c], R)
    return I, S


def _brute_pair(Iaa, Iab, Ibb, Sa, Sb, n=1601):
    """ln Z and moments on a dense (u1, u2) grid over where the integrand is within 60 nats."""
    q = 1 / S0**2
    def lg(u1, u2):
        x1, x2 = np.exp(u1), np.exp(u2)
        return (-0.5 * q * ((u1 - MU0) ** 2 + (u2 - MU0) ** 2) + Sa * x1 + Sb * x2
                - 0.5 * (Iaa * x1 * x1 + 2 * Iab * x1 * x2 + Ibb * x2 * x2))
    lo, hi = MU0 - 12 * S0, MU0 + 12 * S0
    for _ in range(2):                               # zoom onto the region that matters
        u = np.linspace(lo, hi, n)
        U1, U2 = np.meshgrid(u, u, indexing="ij")
        g = lg(U1, U2)
        keep = g >= g.max() - 60
        lo = min(U1[keep].min(), U2[keep].min()) - 2 * (u[1] - u[0])
        hi = max(U1[keep].max(), U2[keep].max()) + 2 * (u[1] - u[0])
    u = np.linspace(lo, hi, n)
    U1, U2 = np.meshgrid(u, u, indexing="ij")
    g = lg(U1, U2)
    w = np.exp(g - g.max())
    h = u[1] - u[0]
    z = w.sum() * h * h
    E = lambda f: (w * f).sum() * h * h / z  # noqa: E731
    return dict(lev=g.max() + math.log(z) - math.log(2 * math.pi * S0**2), m1=E(U1), m2=E(U2),
                v1=E(U1**2) - E(U1) ** 2, v2=E(U2**2) - E(U2) ** 2, f1=E(np.exp(U1)),
                f2=E(np.exp(U2)))


@pytest.mark.parametrize("seed", [1, 2])
def test_pairs_match_a_two_dimensional_brute_force(seed):
    rng = np.random.default_rng(seed)
    C = 3
    I, S = _sums(rng, C, 6, cells=(0, 2), fluxes=(250.0, 120.0))
    post = PP.pair_posterior(I, S, **PRIOR)
    lev = []
    for k, (a, b) in enumerate(post.pairs):
        ref = _brute_pair(I[0, a, a], I[0, a, b], I[0, b, b], S[0, a], S[0, b])
        lev.append(ref["lev"])
        assert post.log_evidence[0, k] == pytest.approx(ref["lev"], abs=2e-4)
        np.testing.assert_allclose(post.mean_log[0, k], [ref["m1"], ref["m2"]], atol=2e-4)
        np.testing.assert_allclose(post.sd_log[0, k], np.sqrt([ref["v1"], ref["v2"]]),
                                   rtol=2e-3)
        np.testing.assert_allclose(post.mean_flux[0, k], [ref["f1"], ref["f2"]], rtol=2e-4)
    p = np.exp(np.array(lev) - np.logaddexp.reduce(lev))
    np.testing.assert_allclose(post.p[0], p, atol=2e-4)
    np.testing.assert_allclose(post.inclusion.sum(axis=1), 2.0)
    assert post.kl[0] > 0


def _brute_pair_axes(Iaa, Iab, Ibb, Sa, Sb, n=2001):
    """ln Z and the mean of u1 on a dense grid zoomed on each axis apart: the rank-1 case's
    ridge is a hundredth of a unit wide in u1, narrower than _brute_pair's shared box sees."""
    q = 1 / S0**2

    def grid(lo1, hi1, lo2, hi2):
        u1, u2 = np.linspace(lo1, hi1, n), np.linspace(lo2, hi2, n)
        U1, U2 = np.meshgrid(u1, u2, indexing="ij")
        x1, x2 = np.exp(U1), np.exp(U2)
        g = (-0.5 * q * ((U1 - MU0) ** 2 + (U2 - MU0) ** 2) + Sa * x1 + Sb * x2
             - 0.5 * (Iaa * x1 * x1 + 2 * Iab * x1 * x2 + Ibb * x2 * x2))
        return u1, u2, U1, g

    lo, hi = MU0 - 14 * S0, MU0 + 14 * S0
    u1, u2, U1, g = grid(lo, hi, lo, hi)
    keep = g >= g.max() - 45
    U2 = np.broadcast_to(u2, g.shape)
    u1, u2, U1, g = grid(U1[keep].min() - 0.1, U1[keep].max() + 0.1, U2[keep].min() - 0.1,
                         U2[keep].max() + 0.1)
    w = np.exp(g - g.max())
    z = np.trapezoid(np.trapezoid(w, u2, axis=1), u1)
    m1 = np.trapezoid(np.trapezoid(w * U1, u2, axis=1), u1) / z
    return g.max() + math.log(z) - math.log(2 * math.pi * S0**2), m1


def test_one_observation_of_two_sources_is_exact_too():
    # after one observation every pair's information is rank-1: "source 1 alone explains the
    # reading" puts a third of a pair's posterior within 0.02 of u1; 96 even outer points
    # missed it (p off by 0.03, ln Z by 0.25)
    I, S = np.zeros((1, 3, 3)), np.zeros((1, 3))
    PP.add_observation_pairs(I, S, [[0.48, 0.44, 0.73]], [1000.0], R)
    post = PP.pair_posterior(I, S, **PRIOR)
    ref = [_brute_pair_axes(I[0, a, a], I[0, a, b], I[0, b, b], S[0, a], S[0, b])
           for a, b in post.pairs]
    lev = np.array([r[0] for r in ref])
    np.testing.assert_allclose(post.log_evidence[0], lev, atol=1e-4)
    np.testing.assert_allclose(post.mean_log[0, :, 0], [r[1] for r in ref], atol=1e-3)
    np.testing.assert_allclose(post.p[0], np.exp(lev - np.logaddexp.reduce(lev)), atol=1e-5)


def test_a_feature_a_few_even_steps_wide_takes_the_sinh_rule_too():
    # nearly collinear footprints after one observation: the "source 1 alone" feature is
    # 0.05 wide against an even step of 0.13, wider than the old switch (a third of a step)
    # allowed, and the even rule left ln Z 6e-3 off (review of 2026-12-15)
    Iaa, Iab, Ibb, Sa, Sb = 1.98909e-4, 1.99170e-4, 1.99431e-4, 0.274070, 0.274430
    post = PP.pair_posterior(np.array([[[Iaa, Iab], [Iab, Ibb]]]), np.array([[Sa, Sb]]),
                             **PRIOR)
    lev, m1 = _brute_pair_axes(Iaa, Iab, Ibb, Sa, Sb)
    assert abs(post.log_evidence[0, 0] - lev) < 1e-5
    assert abs(post.mean_log[0, 0, 0] - m1) < 1e-4


def _outer_quadrature(Iaa, Iab, Ibb, Sa, Sb):
    """ln Z and the mean of u1 by an independent nested rule: for each u1 of a fine grid
    (dense about ln(S_a / I_aa)), the u2 integral on its own fine grid."""
    q = 1 / S0**2
    c = math.log(Sa / Iaa)
    lo, hi = MU0 - 14 * S0, max(MU0 + 14 * S0, c + 3)
    u1 = np.unique(np.concatenate([np.linspace(lo, hi, 3001), c + np.linspace(-0.3, 0.3, 3001)]))
    u2 = np.linspace(MU0 - 14 * S0, MU0 + 14 * S0, 20001)
    x1, x2 = np.exp(u1)[:, None], np.exp(u2)[None]
    g = (-0.5 * q * ((u1[:, None] - MU0) ** 2 + (u2[None] - MU0) ** 2) + Sa * x1 + Sb * x2
         - 0.5 * (Iaa * x1 * x1 + 2 * Iab * x1 * x2 + Ibb * x2 * x2))
    top = g.max()
    h = np.trapezoid(np.exp(g - top), u2, axis=1)
    z = np.trapezoid(h, u1)
    return top + math.log(z) - math.log(2 * math.pi * S0**2), np.trapezoid(h * u1, u1) / z


def test_a_sharp_source_1_peak_between_coarse_points_is_kept_in_either_order():
    # one 1000 ppm reading with R = 75 and footprints 3e-5 and 1.5e-5: "source 1 alone"
    # needs a flux of 3e7 (9 prior sds up), a peak 0.009 wide that both coarse grids of the
    # outer range stepped over; ln Z came out 7.5 nats low, the flux on the wrong cell, and
    # the answer changed with the cells' order (review of 2026-12-15)
    for k in ([3e-5, 1.5e-5], [1.5e-5, 3e-5]):
        I, S = np.zeros((1, 2, 2)), np.zeros((1, 2))
        PP.add_observation_pairs(I, S, [k], [1000.0], 75.0)
        post = PP.pair_posterior(I, S, **PRIOR)
        ref = _outer_quadrature(I[0, 0, 0], I[0, 0, 1], I[0, 1, 1], S[0, 0], S[0, 1])
        assert abs(post.log_evidence[0, 0] - ref[0]) < 1e-4
        assert abs(post.mean_log[0, 0, 0] - ref[1]) < 1e-3
    # three cells relabelled: the same pair probabilities
    k = {"A": 3e-5, "B": 1.5e-5, "C": 2.2e-5}
    got = []
    for order in ("ABC", "CBA", "BAC"):
        I, S = np.zeros((1, 3, 3)), np.zeros((1, 3))
        PP.add_observation_pairs(I, S, [[k[c] for c in order]], [1000.0], 75.0)
        post = PP.pair_posterior(I, S, **PRIOR)
        got.append({"".join(sorted(order[a] + order[b])): p
                    for (a, b), p in zip(post.pairs, post.p[0])})
    for g in got[1:]:
        for pair, p in got[0].items():
            assert abs(g[pair] - p) < 1e-3, (pair, g[pair], p)
    assert abs(got[0]["AB"] - 0.48) < 0.01 and abs(got[0]["BC"] - 0.018) < 0.002


def test_a_reading_that_barely_informs_a_pair_keeps_the_outer_rule_fine():
    # its features are hundreds of units wide: widening the outer range by their widths
    # (a first version of the fix above) put the 96 points 20 apart, ln Z 10.7 nats low
    I, S = np.zeros((1, 2, 2)), np.zeros((1, 2))
    PP.add_observation_pairs(I, S, [[0.0064, 0.0902]], [0.0922], R)
    post = PP.pair_posterior(I, S, **PRIOR)
    ref = _outer_quadrature(I[0, 0, 0], I[0, 0, 1], I[0, 1, 1], S[0, 0], S[0, 1])
    assert abs(post.log_evidence[0, 0] - ref[0]) < 1e-4
    assert abs(post.mean_log[0, 0, 0] - ref[1]) < 1e-3


def test_without_cross_information_a_pair_factorises_into_two_sources():
    # disjoint footprints: I_ab = 0, so Z_ab = Z_a Z_b of the one-source posterior
    rng = np.random.default_rng(3)
    C = 4
    I = np.zeros((2, C, C))
    S = np.zeros((2, C))
    for f in range(2):
        for c in range(C):
            k = np.zeros(C)
            k[c] = rng.uniform(0.05, 0.9)
            PP.add_observation_pairs(I[f:f + 1], S[f:f + 1], k[None],
                                     [k[c] * rng.uniform(0, 400) + rng.normal(0, 8.0)], R)
    post = PP.pair_posterior(I, S, **PRIOR)
    one = location_posterior(np.diagonal(I, axis1=1, axis2=2).copy(), S, **PRIOR)
    a, b = post.pairs[:, 0], post.pairs[:, 1]
    np.testing.assert_allclose(post.log_evidence, one.log_evidence[:, a] + one.log_evidence[:, b],
                               atol=1e-6)
    np.testing.assert_allclose(post.mean_log[..., 0], one.mean_log[:, a], atol=1e-6)
    np.testing.assert_allclose(post.mean_flux[..., 1], one.mean_flux[:, b], rtol=1e-6)


def test_no_data_is_the_prior_and_bad_input():
    post = PP.pair_posterior(np.zeros((1, 4, 4)), np.zeros((1, 4)), **PRIOR)
    np.testing.assert_allclose(post.p, 1 / 6, rtol=1e-12)
    np.testing.assert_allclose(post.log_evidence, 0.0, atol=1e-12)
    np.testing.assert_allclose(post.mean_log, MU0, atol=1e-10)
    np.testing.assert_allclose(post.kl, 0.0, atol=1e-10)
    with pytest.raises(ValueError, match="symmetric"):
        PP.pair_posterior(np.arange(4.0).reshape(1, 2, 2), np.zeros((1, 2)), **PRIOR)
    with pytest.raises(ValueError, match="at least 2"):
        PP.pair_posterior(np.zeros((1, 1, 1)), np.zeros((1, 1)), **PRIOR)
    # a pair's block that is not positive semi-definite has no Gaussian likelihood: its
    # integral grows without bound (the kernel's overflow had come back as the posterior)
    info = np.array([[[1e-3, 2e-3, 0.0], [2e-3, 1e-3, 0.0], [0.0, 0.0, 1e-3]]])
    with pytest.raises(ValueError, match=r"positive semi-definite .* flight 0, cells 0 and 1"):
        PP.pair_posterior(info, np.array([[0.1, 0.1, 0.1]]), **PRIOR)
    # sums of k k^T / R are, up to rounding, and pass (a rank-one block exactly at the bound)
    I, S = np.zeros((1, 3, 3)), np.zeros((1, 3))
    PP.add_observation_pairs(I, S, [[0.3, 0.7, 0.1]], [120.0], 75.0)
    assert np.isclose(PP.pair_posterior(I, S, **PRIOR).p.sum(), 1.0)
    # one cell left possible is no pair of two (numpy's "zero-size array" before)
    with pytest.raises(ValueError, match="`log_prior` leaves 1 possible cell: two sources"):
        PP.pair_posterior(I, S, **PRIOR, log_prior=[0.0, -np.inf, -np.inf])
    assert np.isclose(PP.pair_posterior(I, S, **PRIOR, log_prior=[0.0, 0.0, -np.inf]).p[0, 0], 1.0)
    with pytest.raises(ValueError, match="`footprint` must be finite and >= 0"):
        PP.add_observation_pairs(I, S, [[0.3, -0.7, 0.1]], [120.0], 75.0)


@pytest.mark.parametrize("R_precise", [1e-4, 1e-6])
def test_precise_data_resolve_the_narrow_outer_peak(R_precise):
    # a 0.01 ppm sensor makes the outer peak 4e-5 wide in u_1: two coarse grids had left a
    # range the final rule put one or two points on (sd 1e3 times too small, the mean a GLS
    # sd off, ln Z up to 44 nats low). The prior is negligible there: the posterior is the
    # generalised least squares Gaussian in the fluxes.
    rng = np.random.default_rng(5)
    k = rng.uniform(0.05, 1.0, (14, 2))
    phi = np.array([300.0, 200.0])
    I, S = np.zeros((1, 2, 2)), np.zeros((1, 2))
    for kr in k:
        y = kr @ phi + math.sqrt(R_precise) * rng.standard_normal()
        PP.add_observation_pairs(I, S, kr[None], [y], R_precise)
    post = PP.pair_posterior(I, S, **PRIOR)
    cov = np.linalg.inv(I[0])
    gls, sd = cov @ S[0], np.sqrt(np.diag(cov))
    np.testing.assert_allclose(post.sd_flux[0, 0], sd, rtol=2e-3)
    assert np.all(np.abs(post.mean_flux[0, 0] - gls) < 0.05 * sd)
    # against the Gaussian's own evidence (the prior's log density at the peak, and the
    # volume of the peak in u, are what the prior adds)
    u = np.log(gls)
    lz = (0.5 * S[0] @ gls + 0.5 * np.log(np.linalg.det(2 * np.pi * cov)) - u.sum()
          - 0.5 * ((u - MU0) ** 2).sum() / S0**2 - np.log(2 * np.pi * S0**2))
    assert abs(post.log_evidence[0, 0] - lz) < 1e-3


def test_data_past_double_precision_are_refused():
    from fluxpilot.errors import PrecisionError

    I, S = np.zeros((1, 2, 2)), np.zeros((1, 2))
    for kr in ([0.8, 0.1], [0.2, 0.9], [0.5, 0.5]):     # a 1e-7 ppm sensor: chi-square 1e19
        PP.add_observation_pairs(I, S, [kr], [np.dot(kr, [300.0, 200.0])], 1e-14)
    with pytest.raises(PrecisionError, match=r"chi-square of .* at cell \d \(flight 0\)"):
        PP.pair_posterior(I, S, **PRIOR)
