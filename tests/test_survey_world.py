"""The survey world (issue 9): weather per flight, a source at an unknown cell, the planners
that act on the posterior, the Gymnasium view."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fluxpilot.agents import get_policy
from fluxpilot.agents.infotaxis import expected_concentration, expected_information_gain
from fluxpilot.agents.qlearning import QLearningConfig, train
from fluxpilot.config import SURVEY, scenario_from_mapping
from fluxpilot.config.scenario import PAPER, Weather
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.env.gym import DroneSurveyEnv
from fluxpilot.errors import FluxpilotError
from fluxpilot.inference.exact import usable_footprint
from fluxpilot.model.footprint import offset_kernel
from fluxpilot.model.weather import draw_weather, footprints_at, scenario_kernels

DYN = SamplingDynamics(SURVEY, reward="kl-joint")


def test_weather_is_drawn_per_flight_and_its_kernels_are_the_plume():
    rng = np.random.default_rng(0)
    st = DYN.reset(400, rng, start=(0, 9))
    w = st.weather
    assert w.wind_direction_deg.min() >= 280 and w.wind_direction_deg.max() < 360
    assert set(np.unique(w.stability)) == {2, 3, 4} and np.all(w.wind_speed_m_s == 4.0)
    for f in (0, 7, 99):
        ref = offset_kernel(SURVEY.grid, Weather(wind_direction_deg=float(w.wind_direction_deg[f]),
                                                 stability=int(w.stability[f])),
                            source_z_m=0.0, molar_mass=44.01)
        np.testing.assert_allclose(st.kernels[f], ref, rtol=1e-11, atol=1e-300)


def test_running_sums_are_the_observations_footprints_and_the_truth_is_hidden():
    rng = np.random.default_rng(1)
    st = DYN.reset(64, rng, start=(4, 4))
    cells = [(int(x), int(y)) for x, y in zip(st.x, st.y)]
    k0 = usable_footprint(footprints_at(st.kernels, st.x, st.y, DYN.candidates))
    np.testing.assert_allclose(st.info, k0 ** 2 / DYN.obs_var)
    assert np.all((st.source >= 0) & (st.source < 100)) and len(np.unique(st.source)) > 20
    obs = DYN.observation(st)
    assert not hasattr(obs, "true_flux") and not hasattr(obs, "source")
    np.testing.assert_allclose(obs.posterior.p.sum(axis=1), 1.0, rtol=1e-9)
    assert cells == [(4, 4)] * 64


def test_the_posterior_is_updated_where_the_footprint_reaches_and_equals_a_recompute():
    # the dynamics recompute only the candidates an observation's footprint touches; after
    # moves, resets of some flights (assign) and a selection (select: 6 flights, as many as
    # the posterior has per-cell quantities), every number is that of a full recompute
    from fluxpilot.inference.location import location_posterior

    rng = np.random.default_rng(5)
    dyn = SamplingDynamics(SURVEY, reward="kl-joint")
    st = dyn.reset(40, rng, start=(0, 9))
    for t in range(6):
        if t == 3:
            fresh = np.zeros(40, bool)
            fresh[::3] = True
            st.assign(fresh, dyn.reset(int(fresh.sum()), rng, start=(5, 5)))
        dyn.step(st, rng.integers(0, 5, 40), rng)
    sub = st.select(np.arange(40) % 7 == 1)
    dyn.step(sub, rng.integers(0, 5, sub.size), rng)
    p = SURVEY.prior
    for state in (st, sub):
        full = location_posterior(state.info, state.score, prior_log_mean=p.log_mean,
                                  prior_log_sd=p.log_sd)
        for name in ("cells", "p", "kl", "entropy", "location_entropy", "marginal_mean_log",
                     "marginal_sd_log", "log_marginal"):
            np.testing.assert_array_equal(getattr(state.posterior, name), getattr(full, name),
                                          err_msg=name)
        assert state.posterior.mean_log.base is state.posterior.cells
    assert sub.size == 6


@pytest.mark.parametrize("name", ["grid", "tomax", "random", "infotaxis"])
def test_survey_policies_act_on_available_moves(name):
    rng = np.random.default_rng(2)
    policy = get_policy(name, SURVEY, None)
    st = DYN.reset(32, rng, start=policy.reset(np.tile((0, 9), (32, 1))))
    for _ in range(15):
        mask = DYN.action_mask(st)
        a = policy.act(DYN.observation(st), mask, rng)
        moves = a < 5
        assert np.all(mask[np.arange(32)[moves], a[moves]])
        r = DYN.step(st, a, rng)
        assert np.all(np.isfinite(r))
    assert np.all(DYN.terminated(st))


def test_infotaxis_hop_is_infotaxis_over_the_cells_within_its_reach():
    from fluxpilot.agents.baselines import grid_survey_reach
    from fluxpilot.agents.infotaxis import HopInfotaxis, expected_information_map, reach_offsets
    from fluxpilot.model.grid import is_transit, transit_target

    assert reach_offsets(1).tolist() == [[1, 0], [-1, 0], [0, 1], [0, -1], [0, 0]]
    off = reach_offsets(3)
    assert len(off) == 25 == len({tuple(o) for o in off}) and np.abs(off).sum(axis=1).max() == 3
    assert grid_survey_reach(SURVEY) == 3           # the lattice x, y in {1, 3, 6, 8}
    rng = np.random.default_rng(4)
    st = DYN.reset(48, rng, start=(0, 9))
    for _ in range(3):
        DYN.step(st, rng.integers(0, 5, 48), rng)
    obs, mask = DYN.observation(st), DYN.action_mask(st)
    var = SURVEY.sensor.observation_sd_ppm ** 2
    # reach 1 is one-cell infotaxis, move for move
    one = HopInfotaxis(var, 1, SURVEY.grid.ny).act(obs, mask, rng)
    np.testing.assert_array_equal(one, get_policy("infotaxis", SURVEY, None).act(obs, mask, rng))
    # reach 3: the cell of most information within 3 cells, by transit beyond a neighbour
    a = get_policy("infotaxis-hop", SURVEY, None).act(obs, mask, rng)
    gain = expected_information_map(obs, var)
    ii, jj = np.meshgrid(np.arange(10), np.arange(10), indexing="ij")
    for f in range(48):
        if is_transit(a[f]):
            tx, ty = (int(v) for v in transit_target(a[f], 10))
        else:
            tx, ty = st.x[f] + (1, -1, 0, 0, 0)[a[f]], st.y[f] + (0, 0, 1, -1, 0)[a[f]]
        near = np.abs(ii - st.x[f]) + np.abs(jj - st.y[f]) <= 3
        assert abs(tx - st.x[f]) + abs(ty - st.y[f]) <= 3
        assert gain[f, tx, ty] == pytest.approx(gain[f][near].max(), rel=1e-12)
    assert np.any(is_transit(a))


def test_infotaxis_hop_finds_the_source_from_upwind_where_one_cell_infotaxis_cannot():
    # from the upwind corner one-cell moves see no candidate's plume for several observations;
    # hops of the grid survey's length reach it (the README's table: 0.49 against 0.18)
    from fluxpilot.experiments.evaluation import evaluate

    p_true = {}
    for name in ("infotaxis", "infotaxis-hop"):
        r = evaluate(get_policy(name, SURVEY, None), DYN, SURVEY.starts["upwind"], flights=200,
                     flux="prior", rng=np.random.default_rng(8), start_name="upwind")
        p_true[name] = r.final["p_true_cell"].mean()
    assert p_true["infotaxis-hop"] > p_true["infotaxis"] + 0.15, p_true


def test_infotaxis_prefers_the_informative_move_and_tomax_the_bright_cell():
    # two candidate cells, the wind from the north: their plumes run south along columns 1
    # and 8. From (0, 1), +x enters the plume of (1, 8): the observation that tells them apart
    s = scenario_from_mapping({"source": {"location": "unknown", "candidates": [[1, 8], [8, 8]]},
                               "weather": {"wind_direction_deg": 0.0}})
    dyn = SamplingDynamics(s, reward=None)
    rng = np.random.default_rng(3)
    st = dyn.reset(8, rng, start=(0, 1), source=(8, 8))
    obs = dyn.observation(st)
    gain = expected_information_gain(obs, dyn.obs_var)
    assert gain.shape == (8, 5) and np.all(gain[:, 1] == -np.inf)      # -x leaves the grid
    assert np.all(gain[:, 0] > 1.5 * gain[:, 4]) and np.all(gain[np.isfinite(gain)] >= -1e-9)
    a = get_policy("infotaxis", s, None).act(obs, dyn.action_mask(st), rng)
    np.testing.assert_array_equal(a, 0)
    bright = expected_concentration(obs)
    assert bright.shape == (8, 10, 10) and np.all(bright >= 0)
    column = bright.sum(axis=2).argsort(axis=1)[:, -2:]               # the two brightest
    assert all(set(c) == {1, 8} for c in column.tolist())


def test_planners_refuse_a_world_they_cannot_plan_in():
    with pytest.raises(FluxpilotError, match="infotaxis"):
        get_policy("optimal", SURVEY, None)
    with pytest.raises(FluxpilotError, match="optimal"):
        from fluxpilot.model.footprint import build_footprint
        get_policy("infotaxis", PAPER, build_footprint(PAPER))
    # a known source under varying weather: each had pointed at the other
    from dataclasses import replace

    drift = PAPER.replace(weather=replace(PAPER.weather, direction_drift_deg=5.0))
    for name in ("optimal", "infotaxis"):
        with pytest.raises(FluxpilotError, match="use tomax, grid, a path or a trained policy"):
            get_policy(name, drift, None)
    with pytest.raises(FluxpilotError, match="crps-flux"):
        SamplingDynamics(SURVEY, reward="crps")
    with pytest.raises(FluxpilotError, match="crps, kl"):
        SamplingDynamics(PAPER, reward="kl-joint")


def test_the_tabular_agent_trains_blind_to_varying_weather():
    # a known source under a wind that varies between flights: the Q-table's (x, y, t) state
    # cannot see it, the ES-MDA belief uses each flight's own footprints
    s = PAPER.replace(weather=Weather(wind_direction_deg={"uniform": [300.0, 340.0]}))
    state = train(s, QLearningConfig(reward="kl", episodes=3000, batch=500, seed=0))
    assert np.all(np.isfinite(state.returns)) and np.nanmax(state.q) > 0
    dyn = SamplingDynamics(s, reward="kl")
    st = dyn.reset(16, np.random.default_rng(0))
    assert st.kernels.shape == (16, 19, 19) and st.log_flux.shape == (16, 100)


def test_drift_moves_the_direction_between_observations():
    s = SURVEY.replace(weather=Weather(wind_direction_deg={"uniform": [280.0, 360.0]},
                                       stability=["B", "C", "D"], direction_drift_deg=10.0))
    dyn = SamplingDynamics(s, reward=None)
    rng = np.random.default_rng(4)
    st = dyn.reset(200, rng, start=(0, 9))
    d0 = st.weather.wind_direction_deg.copy()
    dyn.step(st, np.full(200, 4), rng)
    change = (st.weather.wind_direction_deg - d0 + 180) % 360 - 180
    assert 7.0 < change.std() < 13.0
    np.testing.assert_allclose(st.kernels, scenario_kernels(s, st.weather))


def test_the_survey_gymnasium_env_passes_the_checker():
    env = DroneSurveyEnv()
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=5)
    assert obs["location"].shape == (10, 10) and abs(obs["location"].sum() - 1) < 1e-5
    venv = gym.make_vec("fluxpilot/DroneSurvey-v0", num_envs=16)
    obs, _ = venv.reset(seed=6)
    assert type(venv).__name__ == "DroneSurveyVectorEnv" and obs["weather"].shape == (16, 3)
    for _ in range(17):                          # through an autoreset
        obs, r, term, trunc, info = venv.step(venv.action_space.sample())
    assert venv.observation_space.contains(obs) and np.all(np.isfinite(r))


def test_draw_weather_normal_is_truncated_to_the_keys_range():
    from scipy import stats

    w = Weather(wind_speed_m_s={"normal": [1.0, 3.0]})
    d = draw_weather(w, 20000, np.random.default_rng(7))
    v = d.wind_speed_m_s
    assert v.min() >= 0.1 and v.max() <= 50.0
    # drawn again outside the range, not clipped to it: no pile of draws at 0.1 m/s, and the
    # law is the truncated normal's (scipy's truncnorm, an independent oracle)
    assert np.mean(v == 0.1) == 0.0
    law = stats.truncnorm((0.1 - 1.0) / 3.0, (50.0 - 1.0) / 3.0, loc=1.0, scale=3.0)
    assert stats.kstest(v, law.cdf).pvalue > 1e-3


def test_a_circular_normal_direction_wraps_around_north():
    # centred at 355 degrees: draws past 360 wrap to a few degrees, none is clipped
    w = Weather(wind_direction_deg={"normal": [355.0, 15.0]})
    d = draw_weather(w, 20000, np.random.default_rng(3)).wind_direction_deg
    assert 0.0 <= d.min() and d.max() < 360.0
    assert abs(np.mean(d < 180.0) - 0.3694) < 0.015         # P(355 + 15 z >= 360)
    assert abs(np.mean(d < 10.0) - 0.2107) < 0.015          # P(360 <= 355 + 15 z < 370)
    mean = np.degrees(np.angle(np.exp(1j * np.radians(d)).mean())) % 360
    assert abs(mean - 355.0) < 0.5


def test_the_joint_rewards_obey_the_entropy_kl_identity():
    # independent of how the posterior computes them: with a uniform location prior over C
    # cells and a lognormal flux prior, H(joint) = ln C - E[ln prior_flux(F)] - KL(joint ||
    # prior), E taken with the flux marginal's moments of ln F; the location entropy is
    # -sum p ln p; and KL(joint) >= KL(location) >= 0 (the chain rule)
    rewards = {}
    for name in ("kl-joint", "entropy-joint", "location-entropy"):
        dyn = SamplingDynamics(SURVEY, reward=name)
        rng = np.random.default_rng(5)
        st = dyn.reset(300, rng, start=(9, 0))
        for _ in range(4):
            r = dyn.step(st, np.full(300, 1), rng)       # -x along the south edge
        rewards[name] = r
    post, pr = st.posterior, SURVEY.prior
    p = post.p
    m, sd = post.marginal_mean_log, post.marginal_sd_log
    e_log_prior = (-m - np.log(pr.log_sd * np.sqrt(2 * np.pi))
                   - (sd ** 2 + (m - pr.log_mean) ** 2) / (2 * pr.log_sd ** 2))
    entropy = np.log(p.shape[1]) - e_log_prior - rewards["kl-joint"]
    np.testing.assert_allclose(rewards["entropy-joint"], -entropy, atol=1e-10)
    plogp = np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0).sum(axis=1)
    np.testing.assert_allclose(rewards["location-entropy"], plogp, atol=1e-10)
    kl_location = plogp + np.log(p.shape[1])
    assert np.all(rewards["kl-joint"] >= kl_location - 1e-12) and np.all(kl_location >= -1e-12)


def test_a_weather_draw_that_does_not_fit_is_refused_before_the_compiled_kernels():
    # the kernels index the draw and the ISC3 tables unchecked: a draw of 1 for 5 points was
    # a segmentation fault, of 3 speeds and 1 direction a bus error, class 9 a footprint of
    # 0 and class 0 silently class F, a negative speed negative footprints
    from fluxpilot.model.weather import WeatherDraw, footprints_at_points, offset_kernels

    def points(draw, y=np.full(5, 750.0)):
        return footprints_at_points(np.full(5, 250.0), y, np.full(5, 10.0), [[150.0, 850.0]],
                                    draw, cell_size_m=100.0, source_z_m=0.0,
                                    weather=PAPER.weather, molar_mass=44.01)

    def kernels(draw):
        return offset_kernels(PAPER.grid, draw, source_z_m=0.0, weather=PAPER.weather,
                              molar_mass=44.01)

    one = WeatherDraw(np.array([3.0]), np.array([270.0]), np.array([4]))
    five = WeatherDraw(np.full(5, 3.0), np.full(5, 270.0), np.full(5, 4))
    with pytest.raises(ValueError, match=r"one weather per point \(5\): got 1 speeds"):
        points(one)
    with pytest.raises(ValueError, match="x_m, y_m and z_m must be shaped"):
        points(five, y=[750.0])
    with pytest.raises(ValueError, match=r"per flight \(3\): got 3 speeds, 1 directions"):
        kernels(WeatherDraw(np.full(3, 3.0), np.array([270.0]), np.array([4])))
    for cls in (0, 9):
        with pytest.raises(ValueError, match="integers 1-6"):
            kernels(WeatherDraw(np.array([3.0]), np.array([270.0]), np.array([cls])))
    with pytest.raises(ValueError, match="finite and > 0"):
        kernels(WeatherDraw(np.array([-3.0]), np.array([270.0]), np.array([4])))
    assert points(five).shape == (5, 1) and kernels(one).shape == (1, 19, 19)
