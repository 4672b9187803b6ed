"""infotaxis-path: the joint information of the next observations along a path of moves,
checked against the Gaussian-mixture estimator written out with full matrices."""

from types import SimpleNamespace

import numpy as np
import pytest

from fluxpilot.agents import get_policy
from fluxpilot.agents.infotaxis import (PathInfotaxis, expected_information_gain,
                                        expected_information_paths, path_moves, reach_offsets)
from fluxpilot.config import SURVEY
from fluxpilot.env.dynamics import SamplingDynamics

R = SURVEY.sensor.observation_sd_ppm ** 2
MOVES = reach_offsets(1)


def _bhattacharyya(m1, s1, m2, s2):
    s = (s1 + s2) / 2
    d = m1 - m2
    return d @ np.linalg.solve(s, d) / 8 + 0.5 * np.log(
        np.linalg.det(s) / np.sqrt(np.linalg.det(s1) * np.linalg.det(s2)))


def _reference(kernel, cand, p, mean, var, cells):
    """I(c, phi; y) of observations at ``cells`` with full H x H matrices: the within-cell
    term and the pairwise Bhattacharyya estimator over the seen components, the unseen
    merged into one background component."""
    nx, ny = (kernel.shape[0] + 1) // 2, (kernel.shape[1] + 1) // 2
    H = len(cells)
    comps = [(0.0, np.zeros(H), R * np.eye(H))]          # (weight, mean, covariance)
    within = 0.0
    for c, (ci, cj) in enumerate(cand):
        k = np.array([kernel[x - ci + nx - 1, y - cj + ny - 1] for x, y in cells])
        if np.all(k * mean[c] < 1e-3 * np.sqrt(R)):
            comps[0] = (comps[0][0] + p[c], comps[0][1], comps[0][2])
            continue
        cov = var[c] * np.outer(k, k) + R * np.eye(H)
        within += p[c] * 0.5 * np.log(np.linalg.det(cov / R))
        comps.append((p[c], mean[c] * k, cov))
    w = np.array([c[0] for c in comps])
    keep = w > 0
    comps = [c for c, k in zip(comps, keep) if k]
    w = w[keep] / w[keep].sum()
    e = np.array([[np.exp(-_bhattacharyya(a[1], a[2], b[1], b[2])) for b in comps]
                  for a in comps])
    return within - np.sum(w * np.log(e @ w))


def _fake(rng, flights=6, C=20, t=3):
    """A batch of flights on the survey's kernels with a random posterior over C cells
    (fewer than the path estimator keeps, so that the reference keeps them all)."""
    dyn = SamplingDynamics(SURVEY, None)
    st = dyn.reset(flights, rng, start=(4, 4))
    cand = np.array(SURVEY.candidate_cells)[rng.choice(100, C, replace=False)]
    p = rng.dirichlet(np.ones(C), flights)
    post = SimpleNamespace(p=p, mean_flux=rng.uniform(20, 400, (flights, C)),
                           var_flux=rng.uniform(10, 400, (flights, C)) ** 2)
    obs = SimpleNamespace(x=rng.integers(0, 10, flights), y=rng.integers(0, 10, flights),
                          t=np.full(flights, t), horizon=SURVEY.flight.observations,
                          kernels=st.kernels, candidates=cand, posterior=post, size=flights)
    mask = np.ones((flights, 5), bool)
    mask[:, 0] &= obs.x < 9
    mask[:, 1] &= obs.x > 0
    mask[:, 2] &= obs.y < 9
    mask[:, 3] &= obs.y > 0
    return obs, mask


def test_path_moves_are_every_sequence_first_move_slowest():
    P = path_moves(2)
    assert P.shape == (25, 2) and P.dtype == np.int64
    assert P[:6].tolist() == [[0, 0], [0, 1], [0, 2], [0, 3], [0, 4], [1, 0]]
    assert len({tuple(r) for r in path_moves(3)}) == 125
    with pytest.raises(ValueError, match="horizon"):
        path_moves(0)


@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_the_paths_information_is_the_mixture_estimator_with_full_matrices(horizon):
    rng = np.random.default_rng(horizon)
    obs, mask = _fake(rng)
    _check_against_reference(obs, mask, horizon)


def _check_against_reference(obs, mask, horizon):
    gain = expected_information_paths(obs, R, horizon, mask)
    post = obs.posterior
    for f in range(obs.size):
        best = np.full(5, -np.inf)
        for path in path_moves(horizon):
            cells, x, y = [], obs.x[f], obs.y[f]
            for a in path:
                x, y = x + MOVES[a, 0], y + MOVES[a, 1]
                cells.append((x, y))
            if not mask[f, path[0]] or any(not (0 <= u < 10 and 0 <= v < 10) for u, v in cells):
                continue
            ref = _reference(obs.kernels[f], obs.candidates, post.p[f], post.mean_flux[f],
                             post.var_flux[f], cells)
            best[path[0]] = max(best[path[0]], ref)
        np.testing.assert_allclose(gain[f], best, rtol=1e-9)
        assert np.all(np.isneginf(gain[f][~mask[f]]))


def test_one_move_ahead_is_infotaxis_and_the_battery_cuts_the_horizon():
    rng = np.random.default_rng(7)
    obs, mask = _fake(rng, flights=16)
    one = np.where(mask, expected_information_gain(obs, R), -np.inf)
    np.testing.assert_allclose(expected_information_paths(obs, R, 1, mask), one, rtol=1e-9,
                               atol=1e-12)
    # one move left: a path of three is one move
    last = SimpleNamespace(**{**vars(obs), "t": np.full(16, obs.horizon - 2)})
    np.testing.assert_allclose(expected_information_paths(last, R, 3, mask), one, rtol=1e-9,
                               atol=1e-12)
    # two moves left: the paths of two
    two = SimpleNamespace(**{**vars(obs), "t": np.full(16, obs.horizon - 3)})
    np.testing.assert_array_equal(expected_information_paths(two, R, 3, mask),
                                  expected_information_paths(obs, R, 2, mask))
    # a longer path never tells less than its first move
    three = expected_information_paths(obs, R, 3, mask)
    assert np.all(three[mask] >= one[mask] - 1e-12)


def test_infotaxis_path_flies_on_the_grid_from_the_registry_and_refuses_a_known_source():
    dyn = SamplingDynamics(SURVEY, None)
    rng = np.random.default_rng(3)
    policy = get_policy("infotaxis-path", SURVEY, None)
    assert isinstance(policy, PathInfotaxis) and policy.horizon == 3
    st = dyn.reset(32, rng, start=SURVEY.starts["crosswind"])
    while not np.all(dyn.terminated(st)):
        obs, mask = dyn.observation(st), dyn.action_mask(st)
        a = policy.act(obs, mask, rng)
        assert np.all(mask[np.arange(32), a])
        gain = expected_information_paths(obs, R, 3, mask)
        assert np.all(gain[np.arange(32), a] == gain.max(axis=1))
        dyn.step(st, a, rng)
    with pytest.raises(ValueError, match="horizon"):
        PathInfotaxis(R, 0)


def test_a_mask_of_the_wrong_shape_or_a_bad_noise_variance_is_refused():
    # the compiled kernel indexes the mask unchecked: a (flights, 4) one read past its rows
    from fluxpilot.agents.infotaxis import GlobalInfotaxis, HopInfotaxis, Infotaxis

    obs, mask = _fake(np.random.default_rng(7), flights=4)
    for bad in (mask[:, :4], mask[:3], mask[0]):
        with pytest.raises(ValueError, match=r"`action_mask` must be shaped \(flights, 5\)"):
            expected_information_paths(obs, R, 2, bad)
    with pytest.raises(ValueError, match="horizon"):
        expected_information_paths(obs, R, 0, mask)
    # 0 or NaN made every gain NaN, and every policy hovered
    for v in (0.0, -1.0, float("nan"), float("inf")):
        for make in (lambda: Infotaxis(v), lambda: PathInfotaxis(v, 2),
                     lambda: HopInfotaxis(v, 3, 10), lambda: GlobalInfotaxis(v)):
            with pytest.raises(ValueError, match="`obs_var` must be a finite noise variance"):
                make()
        with pytest.raises(ValueError, match="obs_var"):
            expected_information_paths(obs, v, 2, mask)
        # the other public gains had returned NaN for them
        from fluxpilot.agents.infotaxis import (expected_information_gain,
                                                expected_information_hops,
                                                expected_information_map)
        for gain in (lambda: expected_information_gain(obs, v),
                     lambda: expected_information_map(obs, v),
                     lambda: expected_information_hops(obs, v, np.array([[0, 0], [1, 0]]))):
            with pytest.raises(ValueError, match="`obs_var` must be a finite noise variance"):
                gain()
    from fluxpilot.config.scenario import PAPER
    from fluxpilot.errors import FluxpilotError
    with pytest.raises(FluxpilotError, match="unknown cell"):
        get_policy("infotaxis-path", PAPER, None)


def test_an_observation_whose_arrays_do_not_fit_is_refused_before_the_compiled_kernels():
    # the kernels index the posterior, candidates, cells and kernels unchecked: a posterior of
    # fewer flights, a candidate off the grid or kernels of fewer flights had read past them
    from fluxpilot.agents.infotaxis import (expected_concentration, expected_information_hops,
                                            expected_information_map)

    obs, mask = _fake(np.random.default_rng(8), flights=4)
    calls = (lambda o: expected_information_gain(o, R),
             lambda o: expected_information_map(o, R),
             lambda o: expected_information_hops(o, R, reach_offsets(2)),
             lambda o: expected_information_paths(o, R, 2, mask),
             expected_concentration)
    post = obs.posterior
    bad = {
        r"posterior's `p` must be shaped \(flights, candidates\) = \(4, 20\)":
            dict(posterior=SimpleNamespace(p=post.p[:2], mean_flux=post.mean_flux,
                                           var_flux=post.var_flux)),
        r"posterior's `var_flux` must be shaped":
            dict(posterior=SimpleNamespace(p=post.p, mean_flux=post.mean_flux,
                                           var_flux=post.var_flux[:, :5])),
        r"`candidates` must be cells of the kernels' 10 x 10 grid":
            dict(candidates=obs.candidates + 10),
        r"`candidates` must be shaped \(candidates, 2\)": dict(candidates=obs.candidates[:, 0]),
        r"`kernels` must be shaped \(flights, 2 nx - 1, 2 ny - 1\) with 4 flights":
            dict(kernels=obs.kernels[:2]),
        r"`x`, `y` must be 4 cells of the kernels' 10 x 10 grid": dict(x=obs.x + 10),
        r"`t` must be shaped \(4,\)": dict(t=obs.t[:1]),
    }
    for message, change in bad.items():
        wrong = SimpleNamespace(**{**vars(obs), **change})
        for call in calls:
            if "`t`" in message and call is not calls[3]:
                continue                      # only the path planner reads the time
            with pytest.raises(ValueError, match=message):
                call(wrong)
    for call in calls:                        # the fitting observation still plans
        assert not np.any(np.isnan(call(obs)))


def test_a_cell_of_huge_flux_variance_leaves_every_available_move_finite():
    # the survey posterior gives a cell the data all but rule out a flux variance of 1e22
    # and more: the pair terms' a d - b^2 had cancelled to 0, the path's information was
    # -inf, and available moves were taken for masked ones
    rng = np.random.default_rng(4)
    obs, mask = _fake(rng)
    post = obs.posterior
    base = expected_information_paths(obs, R, 3, mask)
    for p_odd in (1e-116, 1e-3):
        p = post.p.copy()
        p[:, 0] = p_odd
        p /= p.sum(axis=1, keepdims=True)
        mean, var = post.mean_flux.copy(), post.var_flux.copy()
        mean[:, 0], var[:, 0] = 7e12, 3.7e22
        odd = SimpleNamespace(**{**vars(obs), "posterior": SimpleNamespace(
            p=p, mean_flux=mean, var_flux=var)})
        gain = expected_information_paths(odd, R, 3, mask)
        assert np.all(np.isfinite(gain[mask])) and np.all(np.isneginf(gain[~mask]))
        var[:, 0] = 1e200                       # squares of it overflow: still finite
        huge = SimpleNamespace(**{**vars(obs), "posterior": SimpleNamespace(
            p=p, mean_flux=mean, var_flux=var)})
        assert np.all(np.isfinite(expected_information_paths(huge, R, 3, mask)[mask]))
        var[:, 0] = 3.7e22
        if p_odd < 1e-12:       # negligible: the paths tell what they tell without it
            q = p.copy()
            q[:, 0] = 0.0
            without = SimpleNamespace(**{**vars(obs), "posterior": SimpleNamespace(
                p=q / q.sum(axis=1, keepdims=True), mean_flux=mean, var_flux=var)})
            np.testing.assert_allclose(gain, expected_information_paths(without, R, 3, mask),
                                       rtol=1e-9)
    assert np.all(np.isfinite(base[mask]))


def test_one_move_ahead_is_infotaxis_on_a_flown_survey_flight():
    # the reviewer's state: a candidate of p 2.5e-116 and flux variance 3.7e22 had made +x
    # and +y -inf at one move ahead, where infotaxis scores them 0.25 and 2e-6
    dyn = SamplingDynamics(SURVEY, None)
    rng = np.random.default_rng(11)
    st = dyn.reset(4, rng, start=SURVEY.starts["crosswind"])
    policy = get_policy("infotaxis", SURVEY, None)
    for _ in range(7):
        dyn.step(st, policy.act(dyn.observation(st), dyn.action_mask(st), rng), rng)
    obs, mask = dyn.observation(st), dyn.action_mask(st)
    one = np.where(mask, expected_information_gain(obs, R), -np.inf)
    np.testing.assert_allclose(expected_information_paths(obs, R, 1, mask), one, rtol=1e-6)


def test_a_cell_of_no_flux_variance_is_scored_as_the_full_matrices_score_it():
    # a variance of 0 (or 1e-200) had set the means' difference to 0 in the pair terms:
    # such a cell was taken for the unseen background
    rng = np.random.default_rng(9)
    obs, mask = _fake(rng)
    for v in (0.0, 1e-200):
        var = obs.posterior.var_flux.copy()
        var[:, :3] = v
        odd = SimpleNamespace(**{**vars(obs), "posterior": SimpleNamespace(
            p=obs.posterior.p, mean_flux=obs.posterior.mean_flux, var_flux=var)})
        _check_against_reference(odd, mask, 2)
