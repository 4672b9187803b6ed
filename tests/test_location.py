"""The exact (cell, flux) posterior of one source at an unknown cell, against brute force."""

import math

import numpy as np
import pytest

from fluxpilot.inference import location as L
from fluxpilot.inference.exact import crps_exact, exact_posterior

MU0, S0 = math.log(100.0), math.log(3.0)          # the paper's prior: median 100, gsd 3
PRIOR = dict(prior_log_mean=MU0, prior_log_sd=S0)
R = 75.0                                          # ppm^2: 30 ppm noise averaged over 12


# --------------------------------------------------------------------------------------------
# Brute force: dense trapezoid over u = ln(flux) per candidate, resolving every mode
# --------------------------------------------------------------------------------------------

def _grid(I, S, mu0=MU0, s0=S0, n=40001, nloc=4001):
    """A grid of u resolving e^g, and g minus its maximum on it: uniform over a wide range,
    plus +-40 widths around each stationary point found by a sign change of g' on the
    uniform grid. ``g - g(m)`` is written about the highest mode ``m`` as ``-q t^2 / 2 +
    q (m - mu0) (em - t) + g'(m) em - I x_m^2 em^2 / 2`` (t = u - m, em = e^t - 1), which
    keeps its digits where g itself is ~1e12."""
    q = 1.0 / s0**2
    lo, hi = mu0 - 15 * s0, mu0 + 15 * s0
    if I > 0 and S > 0:
        r = math.log(S / I)
        lo, hi = min(lo, r - 5), max(hi, r + 5)
    if S < 0:
        lo = min(lo, mu0 - math.log1p(s0**2 * (-S * math.exp(mu0) + I * math.exp(2 * mu0))) - 5)
    u = np.linspace(lo, hi, n)
    x = np.exp(u)
    d1 = -q * (u - mu0) + x * (S - I * x)
    parts = [u]
    modes = []
    for i in np.flatnonzero((d1[:-1] > 0) & (d1[1:] <= 0)):
        a, b = u[i], u[i + 1]
        for _ in range(100):                      # bisection on g'
            m = 0.5 * (a + b)
            if -q * (m - mu0) + math.exp(m) * (S - I * math.exp(m)) > 0:
                a = m
            else:
                b = m
        h = q - math.exp(a) * (S - 2 * I * math.exp(a))
        w = 1.0 / math.sqrt(max(h, 1e-300))
        parts.append(np.linspace(a - 40 * w, a + 40 * w, nloc))
        modes.append(a)
    u = np.unique(np.concatenate(parts))
    gm = [-0.5 * q * (m - mu0) ** 2 + math.exp(m) * (S - 0.5 * I * math.exp(m)) for m in modes]
    m = modes[int(np.argmax(gm))]
    xm = math.exp(m)
    t = u - m
    em = np.expm1(t)
    g = (-0.5 * q * t * t + q * (m - mu0) * (em - t) + (-q * (m - mu0) + xm * (S - I * xm)) * em
         - 0.5 * I * xm * xm * em * em)
    keep = g >= g.max() - 80
    i0, i1 = max(np.argmax(keep) - 1, 0), min(len(u) - np.argmax(keep[::-1]) + 1, len(u))
    return u[i0:i1], g[i0:i1] + max(gm)


def brute_cell(I, S, mu0=MU0, s0=S0):
    """ln Z_c, E u, Var u, E phi, Var phi, KL(p(u|c) || p0), and the grid with the density."""
    u, g = _grid(I, S, mu0, s0)
    gm = g.max()
    w = np.exp(g - gm)
    z = np.trapezoid(w, u)
    dens = w / z
    E = lambda f: np.trapezoid(f * dens, u)  # noqa: E731
    mu = E(u)
    x = np.exp(u)
    mx = E(x)
    lz = gm + math.log(z) - 0.5 * math.log(2 * math.pi * s0**2)
    loglik = x * (S - 0.5 * I * x)
    return dict(lev=lz, mu=mu, vu=E((u - mu) ** 2), mx=mx, vx=E((x - mx) ** 2),
                kl=E(loglik) - lz, u=u, dens=dens)


def brute_flight(I, S, log_prior=None):
    """Joint summaries of one flight from brute-force cells (the module's formulas written
    directly: the joint posterior pi_c p0(u) L_c(u) / Z on each candidate's grid)."""
    C = len(I)
    logpi = np.full(C, -math.log(C)) if log_prior is None else log_prior - np.logaddexp.reduce(
        log_prior)
    cells = [brute_cell(a, b) for a, b in zip(I, S)]
    lev = np.array([c["lev"] for c in cells])
    logz = np.logaddexp.reduce(logpi + lev)
    p = np.exp(logpi + lev - logz)
    kl = ent = 0.0
    for c, pc, lpi in zip(cells, p, logpi):
        if pc == 0:
            continue
        u, dens = c["u"], c["dens"]
        joint = pc * dens                                     # density of (c, u)
        prior = math.exp(lpi) * np.exp(-0.5 * ((u - MU0) / S0) ** 2) / math.sqrt(2 * math.pi) / S0
        with np.errstate(divide="ignore", invalid="ignore"):
            kl += np.trapezoid(np.where(joint > 0, joint * np.log(joint / prior), 0.0), u)
            ent -= np.trapezoid(np.where(joint > 0, joint * np.log(joint), 0.0), u)
    mu = np.array([c["mu"] for c in cells])
    vu = np.array([c["vu"] for c in cells])
    m = np.sum(p * mu)
    return dict(p=p, kl=kl, entropy=ent + m, hloc=-np.sum(p[p > 0] * np.log(p[p > 0])),
                mean=m, sd=math.sqrt(np.sum(p * (vu + (mu - m) ** 2))), cells=cells,
                logz=logz)


def _data(rng, F, C):
    """Running sums of random flights: footprints from 0 to strong, data from the prior, far
    above it, and below zero."""
    I = np.zeros((F, C))
    S = np.zeros((F, C))
    n = rng.integers(1, 12, F)
    for f in range(F):
        true = rng.integers(C)
        phi = math.exp(rng.normal(MU0, S0)) * (40.0 if f % 5 == 4 else 1.0)
        for _ in range(n[f]):
            k = rng.exponential(0.05, C) * (rng.random(C) < 0.7)
            k[true] *= 8.0
            c = k[true] * phi + rng.normal(0.0, math.sqrt(R))
            I[f] += k * k / R
            S[f] += k * c / R
    return I, S


RNG_SEED = 20240911


@pytest.fixture(scope="module")
def flights():
    rng = np.random.default_rng(RNG_SEED)
    I, S = _data(rng, 12, 9)                  # a 3 x 3 grid of candidates
    I[0] = 0.0                                # nothing seen yet
    S[0] = 0.0
    I[1, :4] = 0.0                            # some candidates never seen
    S[1, :4] = 0.0
    S[2] = -np.abs(S[2])                      # readings below background
    I[3, 0], S[3, 0] = 1e-7, 1.5e-2           # weak data far above the prior: two modes
    I[3, 1], S[3, 1] = 3.4e-6, 4.0e-3         # a flat top and a cliff
    I[3, 2], S[3, 2] = 50.0, 1.3e7            # a flux of 2.6e5 known to 1e-6
    I[3, 3], S[3, 3] = 1e-30, 1e-18           # a plume's far tail
    return I, S


# --------------------------------------------------------------------------------------------
# Against brute force
# --------------------------------------------------------------------------------------------

def test_candidates_match_brute_force(flights):
    I, S = flights
    post = L.location_posterior(I, S, **PRIOR)
    worst = 0.0
    for f in range(I.shape[0]):
        for c in range(I.shape[1]):
            b = brute_cell(I[f, c], S[f, c])
            got = (post.log_evidence[f, c], post.mean_log[f, c], post.var_log[f, c],
                   post.mean_flux[f, c], post.var_flux[f, c], post.kl_flux[f, c])
            err = max(abs(got[0] - b["lev"]) / max(1.0, 1e-9 * abs(b["lev"])),
                      abs(got[1] - b["mu"]) / math.sqrt(b["vu"]),
                      abs(math.sqrt(got[2] / b["vu"]) - 1), abs(got[3] / b["mx"] - 1),
                      abs(math.sqrt(got[4] / b["vx"]) - 1),
                      abs(got[5] - b["kl"]) / max(1.0, abs(b["kl"])))
            worst = max(worst, err)
    assert worst < 1e-5, worst


def test_joint_summaries_match_brute_force(flights):
    I, S = flights
    post = L.location_posterior(I, S, **PRIOR)
    for f in range(I.shape[0]):
        b = brute_flight(I[f], S[f])
        np.testing.assert_allclose(post.p[f], b["p"], rtol=1e-5, atol=1e-12)
        assert post.kl[f] == pytest.approx(b["kl"], rel=1e-5, abs=1e-6)
        # H = E[-ln pi] + E[-ln p0] - KL: the KL's error carries over
        assert post.entropy[f] == pytest.approx(b["entropy"], abs=1e-5 * max(1.0, b["kl"]))
        assert post.location_entropy[f] == pytest.approx(b["hloc"], rel=1e-6, abs=1e-9)
        assert post.marginal_mean_log[f] == pytest.approx(b["mean"], rel=1e-6, abs=1e-6)
        assert post.marginal_sd_log[f] == pytest.approx(b["sd"], rel=1e-5)
        assert post.log_marginal[f] == pytest.approx(b["logz"], rel=1e-9, abs=1e-6)


def test_compiled_kernel_equals_the_numpy_reference(flights):
    I, S = flights
    rng = np.random.default_rng(3)
    I2, S2 = _data(rng, 40, 25)
    for a, b in ((I, S), (I2, S2)):
        got = L.location_posterior(a, b, **PRIOR)
        ref = L.location_posterior_reference(a, b, **PRIOR, chunk=97)
        for name in ("p", "log_evidence", "mean_log", "var_log", "mean_flux", "var_flux", "kl",
                     "entropy", "location_entropy", "marginal_mean_log", "marginal_sd_log",
                     "log_marginal"):
            np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=1e-9,
                                       atol=1e-11, err_msg=name)
        np.testing.assert_allclose(got.kl_flux, ref.kl_flux, rtol=1e-8, atol=1e-10)
        rows_k = L.cell_integrals(a, b, **PRIOR)
        assert set(np.unique(rows_k[..., 10])) <= {0.0, 1.0, 2.0, 3.0, 4.0}


def test_every_rule_is_exercised_and_accurate():
    # one (I, S) per regime; each must take its rule and match brute force
    cases = {L.METHOD_PRIOR: (0.0, 0.0), L.METHOD_SERIES: (1e-30, 1e-20),
             L.METHOD_HERMITE: (1.6e5, 4e7), L.METHOD_SEGMENTS: (3.4e-6, 4.0e-3)}
    for method, (i, s) in cases.items():
        row = L.cell_integrals(np.array([i]), np.array([s]), **PRIOR)[0]
        assert row[10] == method
        b = brute_cell(i, s)
        assert row[1] == pytest.approx(b["mu"], abs=1e-6 * math.sqrt(b["vu"]))
        assert row[4] == pytest.approx(b["vx"], rel=2e-6)
    # a flux known to 3e-17: below what nodes can resolve, the Laplace limit, finite
    lap = L.cell_integrals(np.array([8.0e7]), np.array([1.44e21]), **PRIOR)[0]
    assert lap[10] == L.METHOD_LAPLACE and np.all(np.isfinite(lap[:6]))
    assert lap[3] == pytest.approx(1.44e21 / 8.0e7, rel=1e-9)
    two = L.cell_integrals(np.array([8.18e-14]), np.array([2.655e-6]), **PRIOR)[0]
    assert two[10] == L.METHOD_SEGMENTS and np.isfinite(two[8])   # both modes integrated


def test_series_holds_where_a_far_data_mode_is_negligible():
    # a footprint in the plume's far tail: the data alone would put the flux ~1e30 times the
    # prior's, where S^2 / 2I nats (0.5 .. 100) cannot outweigh the prior's tail; the series
    # about the prior must take these and agree with adaptive quadrature over the prior
    from scipy.integrate import quad

    cases = [(2.4e-177, 5.1e-89), (1.8e-71, 2.1e-36), (3.0e-161, 8.7e-80), (4.7e-34, 1.6e-17)]
    for i, s in cases:
        row = L.cell_integrals(np.array([i]), np.array([s]), **PRIOR)[0]
        assert row[10] == L.METHOD_SERIES, (i, s)
        g = lambda u: math.exp(-0.5 * ((u - MU0) / S0) ** 2 + s * math.exp(u)  # noqa: E731
                               - 0.5 * i * math.exp(2 * u))
        span = (MU0 - 40 * S0, MU0 + 40 * S0)
        z = quad(g, *span, epsabs=0, epsrel=1e-13, limit=500)[0]
        ephi = quad(lambda u: math.exp(u) * g(u), *span, epsabs=0, epsrel=1e-13, limit=500)[0]
        assert row[0] == pytest.approx(math.log(z), abs=1e-13)
        assert row[3] == pytest.approx(ephi / z, rel=1e-13)
    # where the data's mode does carry mass (S^2 / 2I = 800 nats), no series
    row = L.cell_integrals(np.array([1e-6]), np.array([0.04]), **PRIOR)[0]
    assert row[10] != L.METHOD_SERIES


# --------------------------------------------------------------------------------------------
# Properties and limits
# --------------------------------------------------------------------------------------------

def test_one_candidate_is_the_known_location_posterior():
    obs = np.array([420.0, 455.0, 610.0, 580.0])
    k = np.array([0.05, 0.3, 0.8, 0.75])
    ex = exact_posterior(obs, k, background_ppm=400.0, obs_var=R, prior_median=100.0,
                         prior_geometric_sd=3.0, points=20001)
    I = np.array([[np.sum(k * k / R)]])
    S = np.array([[np.sum(k * (obs - 400.0) / R)]])
    post = L.location_posterior(I, S, **PRIOR)
    assert post.p[0, 0] == 1.0
    assert post.marginal_mean_log[0] == pytest.approx(ex.mean_log, abs=1e-7)
    assert post.marginal_sd_log[0] == pytest.approx(ex.sd_log, rel=1e-6)
    assert post.mean_flux[0, 0] == pytest.approx(ex.mean, rel=1e-7)
    # differential entropy of the flux: -int p(u) ln p(u) du + E[u]
    h = -np.trapezoid(ex.density * np.log(ex.density), ex.log_flux) + ex.mean_log
    assert post.entropy[0] == pytest.approx(h, rel=1e-6)
    assert post.location_entropy[0] == 0.0
    np.testing.assert_allclose(L.flux_quantiles(I, S, [0.05, 0.5, 0.95], **PRIOR)[0],
                               ex.quantile([0.05, 0.5, 0.95]), rtol=1e-5)


def test_no_footprints_is_the_prior():
    C = 9
    post = L.location_posterior(np.zeros((3, C)), np.zeros((3, C)), **PRIOR)
    np.testing.assert_allclose(post.p, 1.0 / C, rtol=1e-14)
    np.testing.assert_allclose(post.kl, 0.0, atol=1e-14)
    np.testing.assert_allclose(post.location_entropy, math.log(C))
    h_lognormal = MU0 + 0.5 * math.log(2 * math.pi * math.e * S0**2)
    np.testing.assert_allclose(post.entropy, math.log(C) + h_lognormal, rtol=1e-14)
    np.testing.assert_allclose(post.marginal_mean_log, MU0)
    np.testing.assert_allclose(post.marginal_sd_log, S0)


def test_probabilities_sum_to_one_and_kl_is_not_negative(flights):
    I, S = flights
    rng = np.random.default_rng(4)
    I2, S2 = _data(rng, 200, 16)
    for a, b in ((I, S), (I2, S2)):
        post = L.location_posterior(a, b, **PRIOR)
        np.testing.assert_allclose(post.p.sum(axis=1), 1.0, rtol=1e-12)
        assert np.all(post.p >= 0)
        assert np.all(post.kl > -1e-12) and np.all(post.kl_flux > -1e-12)
        assert np.all(post.location_entropy <= math.log(a.shape[1]) + 1e-12)
        # the joint entropy falls below the prior's only as far as the KL allows
        assert np.all(np.isfinite(post.entropy))


def test_location_prior_weights_and_an_excluded_cell(flights):
    I, S = flights
    lp = np.log(np.linspace(1.0, 3.0, I.shape[1]))
    lp[4] = -np.inf
    post = L.location_posterior(I, S, **PRIOR, log_prior=lp)
    assert np.all(post.p[:, 4] == 0.0)
    f = 5
    b = brute_flight(I[f], S[f], log_prior=lp)
    np.testing.assert_allclose(post.p[f], b["p"], rtol=1e-5, atol=1e-12)
    assert post.kl[f] == pytest.approx(b["kl"], rel=1e-5)
    # uniform weights given explicitly change nothing
    u = L.location_posterior(I, S, **PRIOR, log_prior=np.zeros(I.shape[1]))
    np.testing.assert_array_equal(u.p, L.location_posterior(I, S, **PRIOR).p)


def test_incremental_update_equals_recomputation_and_inputs_are_not_mutated():
    rng = np.random.default_rng(7)
    F, C = 64, 25
    I = np.zeros((F, C))
    S = np.zeros((F, C))
    post = L.location_posterior(I, S, **PRIOR)
    for _ in range(5):
        k = rng.exponential(0.1, (F, C)) * (rng.random((F, C)) < 0.3)
        excess = k[:, 0] * 250.0 + rng.normal(0, math.sqrt(R), F)
        L.add_observation(I, S, k, excess, R)
        I0, S0_, k0 = I.copy(), S.copy(), k.copy()
        inc = L.location_posterior(I, S, **PRIOR, previous=post, changed=k > 0)
        full = L.location_posterior(I, S, **PRIOR)
        # the candidates' results are the same numbers; the flights' sums over them agree to
        # round-off (the compiled summation may order them differently between runs)
        np.testing.assert_array_equal(inc._cells(), full._cells())
        for name in ("p", "kl", "entropy"):
            np.testing.assert_allclose(getattr(inc, name), getattr(full, name), rtol=1e-13,
                                       atol=1e-300)
        np.testing.assert_array_equal(I, I0)
        np.testing.assert_array_equal(S, S0_)
        np.testing.assert_array_equal(k, k0)
        post = inc
    with pytest.raises(ValueError, match="changed"):
        L.location_posterior(I, S, **PRIOR, previous=post)
    with pytest.raises(ValueError, match="settings"):
        L.location_posterior(I, S, prior_log_mean=MU0 + 1, prior_log_sd=S0, previous=post,
                             changed=np.ones((F, C), bool))


def test_grazed_candidates_can_keep_their_results():
    rng = np.random.default_rng(12)
    F, C = 32, 25
    I, S = np.zeros((F, C)), np.zeros((F, C))
    post = L.location_posterior(I, S, **PRIOR)
    for _ in range(6):
        k = rng.exponential(0.1, (F, C)) * 10.0 ** rng.uniform(-25, 0, (F, C))
        excess = k[:, 3] * 250.0 + rng.normal(0, math.sqrt(R), F)
        ch = L.changed_cells(I, S, k, excess, R, **PRIOR)
        assert ch.mean() < (k > 0).mean()
        L.add_observation(I, S, k, excess, R)
        post = L.location_posterior(I, S, **PRIOR, previous=post, changed=ch)
    full = L.location_posterior(I, S, **PRIOR)
    np.testing.assert_allclose(post.p, full.p, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(post.kl, full.kl, rtol=1e-11, atol=1e-12)


def test_add_observation_accumulates_the_sums():
    I, S = np.zeros((2, 3)), np.zeros((2, 3))
    k = np.array([[0.5, 0.0, 0.1], [0.2, 0.3, 0.0]])
    L.add_observation(I, S, k, [10.0, -4.0], [25.0, 50.0])
    np.testing.assert_allclose(I, k * k / np.array([[25.0], [50.0]]))
    np.testing.assert_allclose(S, k * np.array([[10.0], [-4.0]]) / np.array([[25.0], [50.0]]))
    with pytest.raises(ValueError, match="obs_var"):
        L.add_observation(I, S, k, [1.0, 1.0], 0.0)


def test_footprints_whose_square_underflows_count_as_none():
    from fluxpilot.config.scenario import SURVEY
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.inference.exact import FOOTPRINT_FLOOR, sufficient_statistics

    # a strong plume over the first candidate; the second's footprint is 3e-161, whose square
    # over R is a few subnormal ulps: left in, S kept what I lost, and ln(S / I) put a false
    # data mode at a flux of 1e163 that took all the probability (p = [0, 1])
    k = np.array([[0.05, 3e-161]])
    I, S = np.zeros((1, 2)), np.zeros((1, 2))
    for _ in range(16):
        L.add_observation(I, S, k, [2700.0], R)
    assert I[0, 1] == 0.0 and S[0, 1] == 0.0
    post = L.location_posterior(I, S, **PRIOR)
    np.testing.assert_array_equal(post.p, [[1.0, 0.0]])
    assert np.all(np.isfinite(post.cells))
    info, score = sufficient_statistics([2700.0 + 400.0] * 3, np.repeat(k, 3, axis=0),
                                        background_ppm=400.0, obs_var=R)
    assert info[1] == 0.0 and score[1] == 0.0 and info[0] > 0.0
    # the dynamics form their sums the same way: every candidate's I is 0 or a normal number
    # (without the floor, 123 cells of these 512 flights had a subnormal I)
    dyn = SamplingDynamics(SURVEY, None)
    rng = np.random.default_rng(3)
    f = dyn.reset(512, rng)
    for _ in range(dyn.horizon - 1):
        dyn.step(f, rng.integers(0, 5, f.size), rng)
    assert np.all((f.info == 0.0) | (f.info >= np.finfo(float).tiny))
    assert np.all(np.isfinite(f.posterior.p))
    assert FOOTPRINT_FLOOR ** 2 / R > np.finfo(float).tiny


# --------------------------------------------------------------------------------------------
# The flux marginal and the predictive moments
# --------------------------------------------------------------------------------------------

def _brute_mixture(I, S, n=400001):
    """The flux marginal's CDF on a fine uniform grid of u over the candidates' ranges: each
    candidate's density exact there (ln p(u | c) = g_c(u) - ln int e^{g_c}, g_c about its mode
    as in :func:`_grid`), mixed with the brute-force probabilities."""
    b = brute_flight(I, S)
    keep = [c for c, p in enumerate(b["p"]) if p > 1e-15]
    lo = min(b["cells"][c]["u"][0] for c in keep)
    hi = max(b["cells"][c]["u"][-1] for c in keep)
    u = np.linspace(lo, hi, n)
    dens = np.zeros(n)
    q = 1.0 / S0**2
    for c in keep:
        uc, gc = _grid(I[c], S[c])
        m = uc[np.argmax(gc)]
        xm = math.exp(m)
        t = u - m
        em = np.expm1(t)
        g = (gc.max() - 0.5 * q * t * t + q * (m - MU0) * (em - t)
             + (-q * (m - MU0) + xm * (S[c] - I[c] * xm)) * em - 0.5 * I[c] * xm * xm * em * em)
        lint = gc.max() + math.log(np.trapezoid(np.exp(gc - gc.max()), uc))
        dens += b["p"][c] * np.exp(np.minimum(g - lint, 700.0))
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * np.diff(u) * (dens[1:] + dens[:-1]))])
    return u, cdf / cdf[-1]


def _crps_brute(u, cdf, y):
    """int (F - 1{phi >= y})^2 dphi by the trapezoid on the grid with ln y inserted, each side
    of the jump at y on its own (across it the trapezoid would be first order)."""
    ly = math.log(y)
    if ly <= u[0]:
        return np.trapezoid((1 - cdf) ** 2, np.exp(u)) + math.exp(u[0]) - y
    if ly >= u[-1]:
        return np.trapezoid(cdf**2, np.exp(u)) + y - math.exp(u[-1])
    i = np.searchsorted(u, ly)
    fy = np.interp(ly, u, cdf)
    left = np.trapezoid(np.r_[cdf[:i], fy] ** 2, np.exp(np.r_[u[:i], ly]))
    right = np.trapezoid((1 - np.r_[fy, cdf[i:]]) ** 2, np.exp(np.r_[ly, u[i:]]))
    return left + right


def test_flux_marginal_cdf_quantiles_and_crps_match_brute_force(flights):
    I, S = flights
    for f in (1, 4, 6):
        u, cdf = _brute_mixture(I[f], S[f])
        qs = np.array([0.05, 0.25, 0.5, 0.75, 0.95])
        want_q = np.exp(np.interp(qs, cdf, u))
        got_q = L.flux_quantiles(I[f:f + 1], S[f:f + 1], qs, **PRIOR)[0]
        np.testing.assert_allclose(got_q, want_q, rtol=2e-4)
        x = np.exp(np.interp([0.1, 0.6, 0.9], cdf, u))
        got_c = L.flux_cdf(I[f:f + 1], S[f:f + 1], x, **PRIOR)[0]
        np.testing.assert_allclose(got_c, [0.1, 0.6, 0.9], atol=2e-5)
        for y in (want_q[2], 3 * want_q[4], 0.1 * want_q[0]):
            got = L.crps_location(I[f:f + 1], S[f:f + 1], y, **PRIOR)[0]
            assert got == pytest.approx(_crps_brute(u, cdf, y), rel=1e-5)


def test_crps_of_one_candidate_is_the_known_location_crps():
    rng = np.random.default_rng(9)
    I = rng.uniform(0.001, 0.2, (20, 1))
    S = I * np.exp(rng.normal(MU0, S0, (20, 1))) + np.sqrt(I) * rng.normal(size=(20, 1))
    truth = np.exp(rng.normal(MU0, S0, 20))
    got = L.crps_location(I, S, truth, **PRIOR)
    for f in range(20):
        u, cdf = _brute_mixture(I[f], S[f])
        assert got[f] == pytest.approx(_crps_brute(u, cdf, truth[f]), rel=1e-5)
    # exact.crps_exact integrates across the truth's jump with the trapezoid: first order,
    # within 1e-3 of the brute force here
    want = crps_exact(I[:, 0], S[:, 0], truth, **PRIOR, points=20001)
    np.testing.assert_allclose(got, want, rtol=2e-3)


def test_predictive_moments_mix_the_candidates(flights):
    I, S = flights
    post = L.location_posterior(I, S, **PRIOR)
    rng = np.random.default_rng(5)
    k = rng.exponential(0.2, I.shape)
    mc, vc, m, v = L.predictive_moments(post, k, obs_var=R)
    # E[y] and E[y^2] of the mixture, written out
    want_m = np.sum(post.p * k * post.mean_flux, axis=1)
    ey2 = np.sum(post.p * k * k * (post.var_flux + post.mean_flux**2), axis=1)
    np.testing.assert_allclose(m, want_m, rtol=1e-12)
    np.testing.assert_allclose(v, ey2 - want_m**2 + R, rtol=1e-6)
    np.testing.assert_allclose(vc, k * k * post.var_flux + R)
    # several candidate receptors at once
    k3 = np.stack([k, 2 * k], axis=1)
    _, _, m3, v3 = L.predictive_moments(post, k3)
    np.testing.assert_allclose(m3[:, 1], 2 * m3[:, 0])
    np.testing.assert_allclose(v3[:, 1], 4 * v3[:, 0])


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------

def test_bad_input_names_the_argument():
    I, S = np.zeros((2, 3)), np.zeros((2, 3))
    with pytest.raises(ValueError, match="info"):
        L.location_posterior(I[:, :2], S, **PRIOR)
    with pytest.raises(ValueError, match="info"):
        L.location_posterior(-np.ones((2, 3)), S, **PRIOR)
    with pytest.raises(ValueError, match="finite"):
        L.location_posterior(I, np.full((2, 3), np.nan), **PRIOR)
    with pytest.raises(ValueError, match="prior_log_sd"):
        L.location_posterior(I, S, prior_log_mean=MU0, prior_log_sd=0.0)
    with pytest.raises(ValueError, match="log_prior"):
        L.location_posterior(I, S, **PRIOR, log_prior=np.full(3, -np.inf))
    with pytest.raises(ValueError, match="log_prior"):
        L.location_posterior(I, S, **PRIOR, log_prior=np.zeros(4))
    with pytest.raises(ValueError, match="nodes"):
        L.location_posterior(I, S, **PRIOR, nodes=0)
    with pytest.raises(ValueError, match="q"):
        L.flux_quantiles(I, S, [0.0, 0.5], **PRIOR)
    with pytest.raises(ValueError, match="truth"):
        L.crps_location(I, S, -1.0, **PRIOR)
    post = L.location_posterior(I, S, **PRIOR)
    with pytest.raises(ValueError, match="footprint"):
        L.predictive_moments(post, np.zeros((2, 4)))
    # a negative variance made the predictive variance smaller than the flux's share; a
    # negative footprint added information no plume gives (both the running sums' whole say)
    with pytest.raises(ValueError, match="`obs_var` must be a finite variance >= 0"):
        L.predictive_moments(post, np.zeros((2, 3)), obs_var=-1.0)
    with pytest.raises(ValueError, match="`footprint` must be finite and >= 0"):
        L.predictive_moments(post, -np.ones((2, 3)))
    for bad, name in (([[-0.5, 0.0, 0.0]] * 2, "footprint"), ([[np.nan, 0.0, 0.0]] * 2,
                                                              "footprint")):
        with pytest.raises(ValueError, match=f"`{name}` must be finite and >= 0"):
            L.add_observation(I, S, bad, [10.0, 10.0], 25.0)
    with pytest.raises(ValueError, match="`excess_ppm` must be finite"):
        L.add_observation(I, S, np.ones((2, 3)), [np.nan, 10.0], 25.0)
    assert not I.any() and not S.any()           # nothing was added before the refusal


_KERNEL_HASH = """
import hashlib, numpy as np
from fluxpilot.inference.location import location_posterior
rng = np.random.default_rng(0)
info = rng.exponential(1e-3, (64, 100)) * (rng.random((64, 100)) < 0.6)
score = info * rng.normal(250, 150, info.shape) + rng.normal(0, 0.05, info.shape) * info ** 0.5
post = location_posterior(info, score, prior_log_mean=np.log(100), prior_log_sd=np.log(3))
h = hashlib.sha256()
for a in (post.p, post.mean_flux, post.var_flux, post.marginal_mean_log, post.marginal_sd_log):
    h.update(np.ascontiguousarray(a).tobytes())
print(h.hexdigest())
"""


def test_a_freshly_compiled_kernel_and_its_cached_copy_agree_to_the_bit(tmp_path):
    # fastmath "contract" (FMA fusion) compiled differently in numba's JIT and in the object
    # code it caches: a study's first run and its rerun differed in the last bits, and near
    # ties in the planners' argmax then flipped moves. Compile in a fresh cache, then load.
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    runs = [subprocess.run([sys.executable, "-c", _KERNEL_HASH], env=env, capture_output=True,
                           text=True, check=True).stdout for _ in range(2)]
    assert any((tmp_path / "numba").rglob("*.nbi"))             # the second run loaded it
    assert runs[0] == runs[1] and len(runs[0].strip()) == 64


def test_sums_beyond_double_precision_are_refused_not_answered_wrong():
    # one observation, two candidates: as the noise shrinks the answer tends to the prior's
    # density at ln(e / k), and beyond a chi-square of ~1e13 the cells' few nats were lost
    # (at sd 1e-7 the code gave [1.6e-28, 1] for [0.645, 0.355])
    import math

    from fluxpilot.errors import PrecisionError
    from fluxpilot.inference.location import SIGNAL_LIMIT

    k, e = np.array([0.5, 0.25]), 100.0
    mu0, s0 = math.log(100.0), math.log(3.0)
    z = (np.log(e / k) - mu0) / s0
    theory = np.exp(-z**2 / 2) / np.exp(-z**2 / 2).sum()
    for sd in (1e-1, 1e-3, 1e-4):
        post = L.location_posterior((k * k / sd**2)[None], (k * e / sd**2)[None],
                                  prior_log_mean=mu0, prior_log_sd=s0)
        np.testing.assert_allclose(post.p[0], theory, atol=1e-6)
    assert (e / 1e-5) ** 2 > SIGNAL_LIMIT
    for sd in (1e-5, 1e-7):       # 1e-7 had swapped them: [1.6e-28, 1]
        with pytest.raises(PrecisionError, match=r"chi-square of 1e\+\d+ .*candidate 0 "
                           r"\(flight 0\), which another candidate nearly matches"):
            L.location_posterior((k * k / sd**2)[None], (k * e / sd**2)[None],
                                 prior_log_mean=mu0, prior_log_sd=s0)
    # a candidate seen so faintly that only a flux of 1e155 explains it: every probability
    # had become NaN
    info = np.array([[16 * 0.5**2 / 6.25, 16 * 1.01e-150**2 / 6.25]])
    score = np.array([[16 * 0.5 * 1e5 / 6.25, 16 * 1.01e-150 * 1e5 / 6.25]])
    with pytest.raises(PrecisionError, match=r"candidate 1 .* flux of 9.9e\+154"):
        L.location_posterior(info, score, prior_log_mean=mu0, prior_log_sd=s0)


def test_running_sums_of_another_dtype_or_read_only_are_refused_before_either_is_written():
    # float32 sums were updated in place without a word, and a 0.1 ppm sensor's most
    # probable cell swapped (0.69 / 0.31 became 0.08 / 0.92); a read-only or int info had
    # taken the score's update and then failed, so a retry counted it twice
    from fluxpilot.inference.pairs import add_observation_pairs

    p = {}
    for dt in (np.float64, np.float32):
        I, S, rng = np.zeros((1, 2), dt), np.zeros((1, 2), dt), np.random.default_rng(0)
        try:
            for t in range(16):
                k = np.array([[0.5 + 0.01 * t, 0.5 + 0.01001 * t]])
                L.add_observation(I, S, k, [250.0 * k[0, 0] + rng.normal(0, 0.1)], 0.01)
        except TypeError as exc:
            assert "`info` must be a writeable float64 numpy array" in str(exc)
            assert dt is np.float32 and not S.any()
            continue
        p[dt] = L.location_posterior(I, S, prior_log_mean=math.log(100.0),
                                     prior_log_sd=math.log(3.0)).p[0]
    assert list(p) == [np.float64] and p[np.float64][0] > 0.6
    ro = np.zeros((1, 2))
    ro.flags.writeable = False
    for info, score in ((ro, np.zeros((1, 2))), (np.zeros((1, 2), np.int64), np.zeros((1, 2))),
                        (np.zeros((1, 2)), [[0.0, 0.0]])):
        with pytest.raises(TypeError, match="must be a writeable float64 numpy array"):
            L.add_observation(info, score, [[0.5, 0.0]], [10.0], 25.0)
        if isinstance(score, np.ndarray):
            assert not score.any()
    S = np.zeros((1, 2))
    with pytest.raises(TypeError, match="`info` must be a writeable float64"):
        add_observation_pairs(np.zeros((1, 2, 2), np.float32), S, [[0.5, 0.2]], [10.0], 25.0)
    assert not S.any()


def test_sufficient_statistics_refuse_footprints_of_another_shape_and_a_bad_variance():
    # a reshape had read 4 footprints of 2 observations as 2 candidates' (k = 0.5, 0.7)
    # and a transposed (candidates, observations) matrix scrambled; a negative variance
    # gave a negative information
    from fluxpilot.inference.exact import sufficient_statistics

    kw = dict(background_ppm=400.0, obs_var=75.0)
    info, score = sufficient_statistics([420.0, 420.0], [0.5, 0.6], **kw)
    assert info == pytest.approx((0.25 + 0.36) / 75) and score == pytest.approx(22 / 75)
    for k in ([0.5, 0.6, 0.7, 0.8], np.ones((3, 2)), np.ones((2, 2, 1))):
        with pytest.raises(ValueError, match=r"`footprint` must be shaped \(n_obs,\) or "):
            sufficient_statistics([420.0, 420.0], k, **kw)
    for var in (-75.0, 0.0, np.nan, [75.0, 0.0]):
        with pytest.raises(ValueError, match="`obs_var` must be finite and > 0"):
            sufficient_statistics([420.0, 420.0], [0.5, 0.6], background_ppm=400.0,
                                  obs_var=var)
    assert sufficient_statistics(420.0, 0.5, **kw)[0] == pytest.approx(0.25 / 75)
