"""The batched sampling dynamics, the rewards and the Gymnasium views."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fluxpilot.config.scenario import PAPER
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.env.gym import DroneFluxEnv, DroneFluxVectorEnv  # importing registers the env
from fluxpilot.env.rewards import REWARDS, get_reward
from fluxpilot.errors import ContractError, FluxpilotError
from fluxpilot.inference.scores import crps_ensemble, entropy_lognormal, kl_normal
from fluxpilot.model.grid import available_actions, edge_cells


def test_action_mask_and_edges():
    m = available_actions([0, 9, 4], [0, 9, 5], 10, 10)
    np.testing.assert_array_equal(m, [[1, 0, 1, 0, 1], [0, 1, 0, 1, 1], [1, 1, 1, 1, 1]])
    e = edge_cells(10, 10)
    assert len(e) == 36 and len({tuple(c) for c in e}) == 36
    assert all(c[0] in (0, 9) or c[1] in (0, 9) for c in e)


def test_reset_distribution_and_first_observation():
    dyn = SamplingDynamics(PAPER, reward=None)
    st = dyn.reset(36000, np.random.default_rng(0))
    assert np.all(st.t == 0)
    assert st.true_flux.min() >= 200 and st.true_flux.max() <= 300
    # uniform on [200, 300] (conventions.md, Episode): bounds alone had passed U(200, 250)
    from scipy import stats
    assert stats.kstest(st.true_flux, "uniform", args=(200.0, 100.0)).pvalue > 1e-3
    cells, counts = np.unique(np.stack([st.x, st.y], 1), axis=0, return_counts=True)
    assert len(cells) == 36
    # chi-square for uniformity over the 36 edge cells (df = 35; 99.9 % quantile 66.6)
    chi2 = np.sum((counts - 1000.0) ** 2 / 1000.0)
    assert chi2 < 66.6
    # the prior moments are those of the drawn ensemble, before the first observation (not
    # the analytic prior's): catch the ensemble as reset draws it, the observation held back
    assert np.all(np.abs(st.prior_mean - np.log(100)) < 0.5)
    assert st.log_flux.shape == (36000, 100)
    dyn._observe = lambda state, rng: None
    st = dyn.reset(500, np.random.default_rng(0))
    np.testing.assert_array_equal(st.prior_mean, st.log_flux.mean(axis=1))
    np.testing.assert_array_equal(st.prior_sd, st.log_flux.std(axis=1))
    assert np.ptp(st.prior_mean) > 0.05                      # each flight its own fit


def test_episode_has_16_observations_and_masked_moves_stay():
    dyn = SamplingDynamics(PAPER, reward="kl")
    rng = np.random.default_rng(1)
    st = dyn.reset(2, rng, start=(0, 0), flux=250.0)
    dyn.step(st, np.array([1, 3]), rng)  # -x and -y are off the grid at (0, 0): stay
    assert list(zip(st.x, st.y)) == [(0, 0), (0, 0)]
    for _ in range(14):
        assert not dyn.terminated(st).any()
        dyn.step(st, np.array([0, 2]), rng)
    assert dyn.terminated(st).all() and np.all(st.t == 15)
    assert (st.x[0], st.y[0]) == (9, 0) and (st.x[1], st.y[1]) == (0, 9)
    with pytest.raises(ValueError, match="reset"):
        dyn.step(st, np.array([4, 4]), rng)


def test_rewards_match_their_definitions():
    rng = np.random.default_rng(2)
    for name in ("crps", "kl", "entropy", "kl-step"):
        dyn = SamplingDynamics(PAPER, reward=name)
        st = dyn.reset(50, rng, start=(2, 8), flux=250.0)
        prior_m, prior_s = st.prior_mean.copy(), st.prior_sd.copy()
        prev_m, prev_s = st.mean.copy(), st.sd.copy()
        r = dyn.step(st, np.full(50, 3), rng)  # -y: into the hotspot cell (2, 7)
        u = st.log_flux
        m, s = u.mean(1), u.std(1)
        np.testing.assert_allclose(st.mean, m, rtol=1e-12)
        expected = {"crps": -crps_ensemble(np.exp(u), 250.0),
                    "kl": kl_normal(m, s, prior_m, prior_s),
                    "entropy": -entropy_lognormal(m, s),
                    "kl-step": kl_normal(m, s, prev_m, prev_s)}[name]
        np.testing.assert_allclose(r, expected, rtol=1e-9, atol=1e-12)


def test_reward_registry():
    assert set(REWARDS) >= {"crps", "kl", "entropy", "kl-step"}
    assert get_reward("crps").needs_truth and not get_reward("kl").needs_truth
    with pytest.raises(FluxpilotError, match="crps, kl, entropy, kl-step"):
        get_reward("mse")


def test_single_env_passes_the_gymnasium_checker():
    env = DroneFluxEnv(reward="entropy")
    check_env(env, skip_render_check=True)


def test_single_env_episode_and_seeding():
    env = gym.make("fluxpilot/DroneFlux-v0", reward="kl", start="upwind", flux=250.0)
    obs, info = env.reset(seed=7)
    assert obs.tolist() == [0, 9, 0]
    assert info["action_mask"].tolist() == [1, 0, 0, 1, 1]
    rewards, done = [], False
    for a in [0, 3, 0, 3] + [4] * 11:
        assert not done
        obs, r, done, trunc, info = env.step(a)
        rewards.append(r)
        assert not trunc
    assert done and obs.tolist() == [2, 7, 15]
    # same seed, same numbers
    env.reset(seed=7)
    again = [env.step(a)[1] for a in [0, 3, 0, 3] + [4] * 11]
    assert again == rewards
    with pytest.raises(RuntimeError, match="reset"):
        env.step(4)
    with pytest.raises(ValueError, match="0-4"):
        env.reset()
        env.step(7)


def test_make_vec_returns_the_native_batched_env():
    venv = gym.make_vec("fluxpilot/DroneFlux-v0", num_envs=64, reward="entropy")
    assert isinstance(venv, DroneFluxVectorEnv)
    obs, info = venv.reset(seed=3)
    assert obs.shape == (64, 3) and info["action_mask"].shape == (64, 5)
    assert venv.observation_space.contains(obs)
    for t in range(15):
        obs, r, term, trunc, info = venv.step(np.full(64, 4))
        assert r.shape == (64,) and np.all(np.isfinite(r))
        assert term.all() == (t == 14)
    # next-step autoreset: this step's actions are ignored, rewards are 0, t restarts at 0
    obs, r, term, trunc, info = venv.step(np.full(64, 0))
    assert np.all(obs[:, 2] == 0) and np.all(r == 0) and not term.any()


def test_vector_env_partial_reset():
    venv = DroneFluxVectorEnv(num_envs=4, start=(5, 5), flux=250.0)
    venv.reset(seed=0)
    venv.step(np.array([0, 0, 0, 0]))
    obs, _ = venv.reset(options={"reset_mask": np.array([True, False, False, False])})
    assert obs[:, 2].tolist() == [0, 1, 1, 1]
    assert obs[:, 0].tolist() == [5, 6, 6, 6]


def test_per_flight_fluxes_stay_each_flights_own_when_some_flights_reset():
    # a partial reset, and the autoreset of flights out of step, had handed the whole
    # batch's fluxes to the flights reset and failed on their shape
    venv = DroneFluxVectorEnv(num_envs=3, start=(5, 5), flux=[50.0, 100.0, 200.0])
    venv.reset(seed=0)
    venv.reset(options={"reset_mask": np.array([False, False, True])})
    np.testing.assert_array_equal(venv._state.true_flux, [50.0, 100.0, 200.0])
    venv.reset(options={"reset_mask": np.array([True, False, True]),
                        "flux": [7.0, 8.0, 9.0]})
    np.testing.assert_array_equal(venv._state.true_flux, [7.0, 100.0, 9.0])
    venv.reset(options={"reset_mask": np.array([True, False, False]), "flux": 60.0})
    for _ in range(2 * venv.dynamics.horizon):    # the flights end at different steps
        venv.step(np.full(3, 4))
    np.testing.assert_array_equal(venv._state.true_flux, [50.0, 100.0, 200.0])


def test_the_vector_env_takes_only_its_action_space():
    # the dynamics read actions from 5 on as transits to any cell; the view's space is 0-4
    venv = DroneFluxVectorEnv(num_envs=2, start=(0, 0), flux=250.0)
    venv.reset(seed=0)
    for bad in ([104, 5], [-1, 0], [0.5, 1]):
        with pytest.raises(ValueError, match="ints in 0-4"):
            venv.step(np.array(bad))
    # a batch of another size: numpy's "cannot reshape array of size 3 into shape (2,)"
    with pytest.raises(ValueError, match=r"one per environment, shaped \(2,\), got 3 shaped "
                       r"\(3,\)"):
        venv.step(np.array([0, 1, 2]))
    # nor is one of the right size and another shape flown flattened, each move to a flight
    venv4 = DroneFluxVectorEnv(num_envs=4, start=(0, 0), flux=250.0)
    venv4.reset(seed=0)
    for bad in (np.array([[0, 1], [2, 3]]), np.zeros((1, 4), dtype=int)):
        with pytest.raises(ValueError, match=r"shaped \(4,\), got 4 shaped \((2, 2|1, 4)\)"):
            venv4.step(bad)
    assert venv4.step(np.zeros((4, 1), dtype=int))[0].shape == (4, 3)
    obs = venv.step(np.array([0.0, 2.0]))[0]          # whole numbers of any dtype are moves
    assert obs[:, :2].tolist() == [[1, 0], [0, 1]]
    # per-flight true fluxes as an array
    venv.reset(options={"flux": np.array([100.0, 300.0])})
    np.testing.assert_array_equal(venv._state.true_flux, [100.0, 300.0])


def test_a_true_source_off_the_grid_is_refused_not_wrapped():
    from fluxpilot.config import SURVEY

    dyn = SamplingDynamics(SURVEY, None)
    for cell in ((0, 10), (-1, 5), (10, 0)):
        with pytest.raises(ValueError, match="lie in the 10 x 10 grid"):
            dyn.reset(1, np.random.default_rng(0), start=(0, 0), source=cell)


def test_bad_true_fluxes_starts_and_sources_are_refused_at_reset():
    # a flux <= 0, NaN or infinite gave NaN or meaningless rewards; a start of three numbers,
    # a fractional cell or a flux per flight of the wrong length gave numpy's errors
    from fluxpilot.config import SURVEY

    dyn = SamplingDynamics(PAPER, "crps")
    rng = np.random.default_rng(0)
    for flux in (-5.0, 0.0, np.nan, np.inf, [250.0, -1.0]):
        with pytest.raises(ValueError, match=r"`flux` = .* a true flux is a finite number > 0"):
            dyn.reset(2, rng, flux=flux)
    # beyond the command line's 1e9: a prior of median 5e8 draws such fluxes (evaluate
    # --flux prior)
    assert dyn.reset(2, rng, flux=[3e9, np.float32(1e-6)]).true_flux[0] == 3e9
    with pytest.raises(ValueError, match=r"`flux` must be shaped scalar .* or \(2,\)"):
        dyn.reset(2, rng, flux=[250.0, 250.0, 250.0])
    for start, match in (((1, 2, 3), "`start` must be shaped"), ((1.5, 2), "integer cell"),
                         (np.zeros((3, 2), int), "`start` must be shaped")):
        with pytest.raises(ValueError, match=match):
            dyn.reset(2, rng, start=start)
    assert dyn.reset(2, rng, start=np.array([(0, 9), (9, 0)]), flux=[200.0, 300.0]).x.tolist() \
        == [0, 9]
    with pytest.raises(ValueError, match="`source` must be shaped"):
        SamplingDynamics(SURVEY, None).reset(2, rng, source=(1, 2, 3))
    # the Gymnasium views say `start`, not the command line's --start
    for start, match in (((1, 2, 3), "two integers"), (5, "two integers"),
                         ((1.5, 2), "two integers"), ((10, 10), "inside the grid"),
                         ("upwnd", "must be one of upwind")):
        with pytest.raises(ValueError, match=match) as exc:
            DroneFluxEnv(start=start)
        assert "--start" not in str(exc.value)
    env = DroneFluxEnv()
    with pytest.raises(ValueError, match="a true flux is a finite number"):
        env.reset(seed=0, options={"flux": float("nan")})
    assert env.reset(seed=0, options={"start": (np.int64(3), 9)})[0].tolist() == [3, 9, 0]


TOMAX = [0, 0, 3, 3] + [4] * 11        # upwind (0, 9) to the hotspot (2, 7), then hover


def test_a_flux_far_in_the_tail_warns_and_an_overflowing_reward_raises():
    # the plain ES-MDA update cannot follow a truth of 1e4 (4.2 prior sds up): its ensemble
    # collapsed, 264 of 960 kl rewards were inf, and the survey view's flux left its Box
    with pytest.warns(UserWarning, match=r"flux = 10000 lies 4.2 prior sds above .*"
                      r"step_limit = 3"):
        venv = gym.make_vec("fluxpilot/DroneFlux-v0", num_envs=64, start="upwind",
                            reward="kl", flux=1e4)
    venv.reset(seed=0)
    with pytest.raises(FloatingPointError, match=r"the reward of \d+ of 64 flights is not "
                       r"finite \(true flux 10000\).*step_limit = 3"):
        for a in TOMAX:
            venv.step(np.full(64, a))
    with pytest.warns(UserWarning, match="4.2 prior sds above"):
        survey = gym.make_vec("fluxpilot/DroneSurvey-v0", num_envs=64, scenario="paper",
                              reward="crps", start="upwind", flux=1e4)
    obs, _ = survey.reset(seed=0)
    beyond = False
    for a in TOMAX:
        obs, r, *_ = survey.step(np.full(64, a))
        beyond |= bool(np.any(np.abs(survey.unwrapped._state.mean) > 30))
        assert survey.observation_space.contains(obs)
    assert beyond          # the ensemble's mean ln flux left the Box; the observation did not
    # the restricted update follows it: no warning, finite rewards
    from fluxpilot.config.scenario import Assimilation
    held = PAPER.replace(assimilation=Assimilation(step_limit=3.0))
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        venv = DroneFluxVectorEnv(64, scenario=held, start="upwind", reward="kl", flux=1e4)
    venv.reset(seed=0)
    for a in TOMAX:
        assert np.isfinite(venv.step(np.full(64, a))[1]).all()


def test_render_mode_none_is_taken_and_others_are_refused_by_name():
    env = gym.make("fluxpilot/DroneFlux-v0", render_mode=None)
    assert env.unwrapped.render_mode is None
    # render() under None renders nothing, as Gymnasium's convention has it: it had raised
    # NotImplementedError, through the checker's wrapper and from the vector env alike
    env.reset(seed=0)
    assert env.render() is None and env.unwrapped.render() is None
    vec = gym.make_vec("fluxpilot/DroneFlux-v0", num_envs=2)
    assert vec.render() is None
    with pytest.raises(ValueError, match="`render_mode` = 'human' is not available"):
        gym.make("fluxpilot/DroneFlux-v0", render_mode="human")
    # also a TypeError: Stable-Baselines3 asks an env id for "rgb_array" and falls back
    # without it on a TypeError only (it had failed on the ValueError)
    with pytest.raises(TypeError, match="`render_mode` = 'rgb_array' is not available"):
        gym.make("fluxpilot/DroneFlux-v0", render_mode="rgb_array")
    with pytest.raises(ValueError, match=r"`flux` must be a number > 0 .* got 'abc'"):
        gym.make("fluxpilot/DroneFlux-v0", flux="abc")
    with pytest.raises(ValueError, match="a true flux is a finite number > 0"):
        DroneFluxEnv(flux=-1.0)


def test_reset_refuses_options_it_does_not_know_and_fixes_a_survey_source():
    # a misspelt option (`strat`) had been dropped silently: a random start, no message
    env = DroneFluxEnv()
    for bad in ({"strat": "upwind"}, {"true_flux": 5.0}):
        with pytest.raises(ValueError, match="the options are 'start', 'flux', 'source'"):
            env.reset(seed=0, options=bad)
    with pytest.raises(ValueError, match="this scenario's source is known"):
        env.reset(seed=0, options={"source": (1, 8)})
    survey = gym.make("fluxpilot/DroneSurvey-v0").unwrapped
    cands = survey.dynamics.candidates
    for cell in (cands[0], cands[-1]):
        survey.reset(seed=0, options={"source": tuple(cell)})
        assert cands[survey._state.source[0]].tolist() == cell.tolist()
    venv = gym.make_vec("fluxpilot/DroneSurvey-v0", num_envs=3).unwrapped
    venv.reset(seed=1, options={"source": cands[:3]})
    venv.reset(options={"reset_mask": np.array([False, True, False]), "source": cands[5:8]})
    assert cands[venv._state.source].tolist() == [cands[0].tolist(), cands[6].tolist(),
                                                  cands[2].tolist()]
    with pytest.raises(ValueError, match="'reset_mask'"):
        venv.reset(options={"bogus": 1})


def test_a_registered_reward_is_checked_and_sees_the_truth_only_if_it_says_so():
    from fluxpilot.env.rewards import register_reward

    for bad in ("", 3, "my reward"):               # names --reward could not take
        with pytest.raises(ValueError, match="reward name"):
            register_reward(bad, "x", needs_truth=False)
    with pytest.raises(TypeError, match="register a function of a Belief"):
        register_reward("test-int", "x", needs_truth=False)(42)
    made = {"test-cheat": lambda b: -np.abs(b.mean - np.log(b.true_flux)),
            "test-wide": lambda b: b.log_flux, "test-one": lambda b: 1.0,
            "test-nan": lambda b: np.full(b.sd.shape, np.nan),
            "test-typo": lambda b: -b.sdd}
    for name, fn in made.items():
        register_reward(name, "x", needs_truth=False)(fn)
    try:
        rng = np.random.default_rng(0)
        dyn = SamplingDynamics(PAPER, "test-cheat")     # the truth is not handed to it
        with pytest.raises(ValueError, match="registered with needs_truth=False, so its "
                           "belief's true_flux and source are None"):
            dyn.step(dyn.reset(7, rng), np.full(7, 4), rng)
        # the function's own bug is its own, not blamed on the truth it does not see
        dyn = SamplingDynamics(PAPER, "test-typo")
        with pytest.raises(AttributeError, match="no attribute 'sdd'") as raised:
            dyn.step(dyn.reset(7, rng), np.full(7, 4), rng)
        assert "needs_truth" not in str(raised.value)
        for name, got in (("test-wide", r"shaped \(7, 100\)"), ("test-one", "one float")):
            dyn = SamplingDynamics(PAPER, name)
            with pytest.raises(ValueError, match=f"reward '{name}' returned .*{got}"):
                dyn.step(dyn.reset(7, rng), np.full(7, 4), rng)
        env = DroneFluxEnv(reward="test-nan")
        env.reset(seed=0)
        # a ContractError as the README says (a FloatingPointError is not a ValueError)
        with pytest.raises(ContractError, match="reward 'test-nan' is not finite .* "
                           "whose beliefs are finite"):
            env.step(4)
        from fluxpilot.agents.qlearning import QLearningConfig, TrainingDiverged, train
        with pytest.raises(TrainingDiverged, match="the reward 'test-nan' was not finite"):
            train(PAPER, QLearningConfig(reward="test-nan", episodes=2000))
    finally:
        for name in made:
            REWARDS.pop(name)


def test_a_reset_that_resets_no_flight_still_checks_its_options():
    venv = gym.make_vec("fluxpilot/DroneSurvey-v0", num_envs=4).unwrapped
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="reset option 'strat' is not known"):
        venv.reset(options={"reset_mask": np.zeros(4, bool), "strat": 1})
    with pytest.raises(ValueError, match=r"shaped \(4, 2\); got shape \(4, 3\)"):
        venv.reset(options={"reset_mask": np.array([1, 0, 1, 0], bool),
                            "source": np.zeros((4, 3), int)})


def test_drone_flux_warns_of_a_world_drawn_per_flight_that_its_observation_hides():
    # (x, y, t) hides the weather a varying scenario draws: an agent learns one path for every
    # flight, scored under winds it cannot see; DroneSurvey-v0's observation shows them
    import warnings

    from fluxpilot.config.toml import scenario_from_mapping
    from fluxpilot.env.gym import DroneSurveyEnv, DroneSurveyVectorEnv

    varying = scenario_from_mapping({"weather": {"wind_speed_m_s": {"uniform": [2.0, 8.0]}}})
    for make in (lambda: DroneFluxEnv(scenario=varying),
                 lambda: DroneFluxVectorEnv(3, scenario=varying),
                 lambda: gym.make("fluxpilot/DroneFlux-v0", scenario="survey",
                                          reward="kl-joint")):
        with pytest.warns(UserWarning, match=r"draws each flight's weather.*DroneSurvey-v0"):
            make()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DroneFluxEnv()                                 # the paper's world: nothing drawn
        DroneSurveyEnv(scenario=varying, reward="crps")
        DroneSurveyVectorEnv(2)
    assert varying.drawn_per_flight == "weather" and PAPER.drawn_per_flight is None


def test_reward_none_is_the_default_reward_not_a_reward_of_zero():
    # the dynamics read reward=None as "step without a reward" (evaluation); through a
    # Gymnasium view a learner would have seen 0 on every step
    from fluxpilot.env.gym import DroneSurveyVectorEnv

    for make in (lambda r: DroneFluxVectorEnv(4, reward=r),
                 lambda r: DroneSurveyVectorEnv(4, reward=r)):
        env_none, env_default = make(None), make(make(None).default_reward)
        assert env_none.dynamics.reward.name == env_default.dynamics.reward.name
        rewards = []
        for env in (env_none, env_default):
            env.reset(seed=3)
            rewards.append(np.stack([env.step(np.full(4, 4))[1] for _ in range(3)]))
        np.testing.assert_array_equal(rewards[0], rewards[1])
        assert np.any(rewards[0] != 0.0)
    assert gym.make("fluxpilot/DroneFlux-v0", reward=None).unwrapped.dynamics.reward.name == "crps"


def test_reset_refuses_a_source_cell_where_the_source_is_known_and_a_bad_count():
    # evaluate(..., source=(99, 99)) in the paper's world had given the same numbers as
    # without it; reset(-2) numpy's "negative dimensions are not allowed"
    from fluxpilot.agents import get_policy
    from fluxpilot.experiments.evaluation import evaluate

    dyn = SamplingDynamics(PAPER, None)
    with pytest.raises(ValueError, match=r"`source` = \(3, 3\) is the true cell of a source "
                                         r"at an unknown cell; this scenario's source is known"):
        dyn.reset(2, np.random.default_rng(0), source=(3, 3))
    with pytest.raises(ValueError, match="source is known"):
        evaluate(get_policy("tomax", PAPER, dyn.footprint), dyn, (0, 9), flights=2,
                 rng=np.random.default_rng(0), source=(7, 1))
    for n in (-2, 0, 2.5, True):
        with pytest.raises(ValueError, match=r"`flights` must be an integer >= 1"):
            dyn.reset(n, np.random.default_rng(0))


def test_the_survey_view_of_a_known_source_defaults_to_the_papers_reward():
    # its docstring said a known source "takes the paper's rewards instead", and reward=None
    # (the default) had refused the paper's scenario with kl-joint's posterior over cells
    from fluxpilot.env.gym import DroneSurveyEnv

    env = DroneSurveyEnv(scenario="paper")
    assert env.dynamics.reward.name == "crps"
    env.reset(seed=0)
    assert np.isfinite(env.step(4)[1])
    assert DroneSurveyEnv().dynamics.reward.name == "kl-joint"


def test_a_reset_mask_of_indices_a_bool_flux_and_a_flux_string_are_refused():
    # np.asarray(mask, dtype=bool) had read the indices [0, 2, 1, 3] as "all but the first";
    # True had flown a true flux of 1 and "250" been read as 250
    env = DroneFluxVectorEnv(num_envs=4)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="reset_mask must be booleans"):
        env.reset(options={"reset_mask": [0, 2, 1, 3]})
    env.reset(options={"reset_mask": np.array([True, False, True, False])})
    dyn = SamplingDynamics(PAPER, reward="crps")
    for flux in (True, "250", np.array([True, False])):
        with pytest.raises(ValueError, match="`flux` must be a number > 0"):
            DroneFluxVectorEnv(num_envs=2, flux=flux)
        with pytest.raises(ValueError, match="`flux` must be a number > 0"):
            dyn.reset(2, np.random.default_rng(0), flux=flux)
    assert dyn.reset(2, np.random.default_rng(0), flux=np.int64(3)).true_flux.tolist() == [3, 3]


def test_the_envs_warnings_name_the_users_line_and_a_bool_action_is_refused():
    # a fixed stacklevel had named fluxpilot's sb3.py or gymnasium's registration.py when the
    # env was built by SB3VecEnv or gym.make; step(True) had flown move 1
    from fluxpilot.env.sb3 import SB3VecEnv

    for build in (lambda: DroneFluxEnv(flux=1e5), lambda: SB3VecEnv(2, flux=3e5),
                  lambda: gym.make("fluxpilot/DroneFlux-v0", flux=2e5)):
        with pytest.warns(UserWarning, match="prior sds above") as said:
            build()
        assert [w.filename for w in said if "prior sds" in str(w.message)] == [__file__]
    env = DroneFluxEnv()
    env.reset(seed=0)
    for action in (True, np.True_):
        with pytest.raises(ValueError, match="action must be an int in 0-4"):
            env.step(action)
