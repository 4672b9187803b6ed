"""The neural agents: encoders, PPO and DQN on the batched dynamics, their run folders.

Learning tests use small budgets on the paper's site with a smaller ensemble (the dynamics are
the same, only cheaper); they still fail when the agent does not learn: the greedy flight
from the upwind start must reach the hotspot's plume peak and stay on the plume.
"""

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from fluxpilot.agents import dqn, ppo  # noqa: E402
from fluxpilot.agents.encoders import ENCODERS, Encoder  # noqa: E402
from fluxpilot.agents.networks import load_module_arrays, module_arrays  # noqa: E402
from fluxpilot.config.scenario import PAPER, SURVEY, Assimilation  # noqa: E402
from fluxpilot.env.dynamics import SamplingDynamics  # noqa: E402
from fluxpilot.errors import FluxpilotError, InputFileError  # noqa: E402
from fluxpilot.experiments.evaluation import evaluate, rollout  # noqa: E402
from fluxpilot.experiments.neural import (check_neural_config,  # noqa: E402
                                          open_neural_training, run_neural_training)
from fluxpilot.experiments.runs import RunFolder, load_run  # noqa: E402
from fluxpilot.experiments.signals import StopRequest  # noqa: E402
from fluxpilot.files import OutputExistsError, sha256_file, write_npz  # noqa: E402

SMALL = PAPER.replace(assimilation=Assimilation(members=25))
PEAK = (2, 7)                       # the paper's plume peaks there (604 ppm at 250)
NEAR_PEAK = {(2, 7), (2, 6), (3, 6), (3, 7), (1, 7), (2, 8)}


def _observation(scenario, n=4, seed=0):
    dyn = SamplingDynamics(scenario, None)
    state = dyn.reset(n, np.random.default_rng(seed))
    return dyn, state, dyn.observation(state)


# -- encoders ---------------------------------------------------------------------------------

def test_paper_encoder_one_hot_position_time_and_belief():
    dyn, state, obs = _observation(PAPER)
    enc = Encoder("paper", PAPER)
    x = enc(obs)
    assert x.shape == (4, 10 + 10 + 16 + 2) and x.dtype == np.float32
    assert np.all(x[np.arange(4), state.x] == 1) and np.all(x[:, :10].sum(axis=1) == 1)
    assert np.all(x[np.arange(4), 10 + state.y] == 1) and np.all(x[:, 20] == 1)   # t = 0
    np.testing.assert_allclose(x[:, -1], state.sd / PAPER.prior.log_sd, rtol=1e-6)


def test_survey_encoders_carry_weather_and_the_location_map():
    dyn, state, obs = _observation(SURVEY)
    enc = Encoder("survey", SURVEY)
    x = enc(obs)
    assert enc.map_shape == (10, 10) and x.shape == (4, enc.vector_size + 100)
    np.testing.assert_allclose(x[:, enc.vector_size:].sum(axis=1), 1.0, rtol=1e-5)
    w = x[:, 36:45]                               # after cell (20) and time (16)
    rad = np.deg2rad(state.weather.wind_direction_deg)
    np.testing.assert_allclose(w[:, 0], np.sin(rad), rtol=1e-5)
    assert np.all(w[np.arange(4), 3 + state.weather.stability - 1] == 1)
    c = Encoder("survey-centred", SURVEY)
    m = c(obs)[:, c.vector_size:].reshape(4, 19, 19)
    p = obs.posterior.p.reshape(4, 10, 10)
    for f in range(4):            # the drone's own cell is the window's centre
        assert m[f, 9, 9] == pytest.approx(p[f, state.x[f], state.y[f]])
        assert m[f].sum() == pytest.approx(1.0, rel=1e-5)


def test_the_information_parts_are_the_planners_criteria():
    from fluxpilot.agents.infotaxis import (expected_information_gain,
                                            expected_information_paths)

    dyn, state, _ = _observation(SURVEY, n=6, seed=2)
    rng = np.random.default_rng(2)
    for _ in range(3):
        dyn.step(state, np.full(6, 4), rng)                    # hover: t = 3, posterior moved
    obs, mask = dyn.observation(state), dyn.action_mask(state)
    var = SURVEY.sensor.observation_sd_ppm ** 2
    one, path = Encoder("infogain", SURVEY)(obs), Encoder("infogain-path", SURVEY)(obs)
    np.testing.assert_allclose(one, np.where(mask, expected_information_gain(obs, var), 0),
                               rtol=1e-6)
    np.testing.assert_allclose(path, np.where(mask, expected_information_paths(obs, var, 2,
                                                                               mask), 0),
                               rtol=1e-6)
    assert np.all(path[mask] >= 0) and np.any(path > one)      # two moves see further


def test_encoder_names_and_errors():
    for name in ENCODERS:
        world = PAPER if name.startswith("paper") else SURVEY
        assert Encoder(name, world).size > 0
    with pytest.raises(FluxpilotError, match="unknown part 'wind'.*cell-scaled"):
        Encoder("cell+wind", PAPER)
    with pytest.raises(FluxpilotError, match="share one shape"):
        Encoder("cell+map+concentration-centred", SURVEY)
    with pytest.raises(FluxpilotError, match="unknown cell"):
        Encoder("cell+concentration", PAPER)


# -- PPO ----------------------------------------------------------------------------------------

PPO_SMALL = ppo.PPOConfig(episodes=24_576, flights=2048, seed=3)


@pytest.fixture(scope="module")
def ppo_state():
    return ppo.train(SMALL, PPO_SMALL)


def test_named_training_starts_need_named_starts():
    # a scenario built in code without starts gave numpy's "high <= 0"
    rng = np.random.default_rng(0)
    cells = ppo.draw_starts(SMALL, "named", 6, rng)
    assert cells.shape == (6, 2) and {tuple(c) for c in cells} <= set(SMALL.starts.values())
    assert ppo.draw_starts(SMALL, "edges", 6, rng) is None
    with pytest.raises(ValueError, match="has no named starts"):
        ppo.draw_starts(SMALL.replace(starts={}), "named", 6, rng)


def test_ppo_learns_to_fly_to_the_plume(ppo_state):
    policy = ppo.ppo_policy(SMALL, PPO_SMALL, ppo_state.arrays)
    dyn = SamplingDynamics(SMALL, None)
    cells = rollout(policy, dyn, (0, 9), flux=250.0, rng=np.random.default_rng(0))
    assert PEAK in cells[:9], cells                    # 4 moves away: reached early
    assert sum(c in NEAR_PEAK for c in cells) >= 10, cells
    start = np.mean(ppo_state.returns[:2048])
    end = np.mean(ppo_state.returns[-2048:])
    assert end > start                                  # the return went up


def test_ppo_same_seed_same_weights_and_numbers():
    cfg = ppo.PPOConfig(episodes=1024, flights=512, seed=8)
    first, again = ppo.train(SMALL, cfg), ppo.train(SMALL, cfg)
    for k, v in first.arrays.items():
        np.testing.assert_array_equal(v, again.arrays[k], err_msg=k)
    np.testing.assert_array_equal(first.returns, again.returns)
    dyn = SamplingDynamics(SMALL, None)
    scores = [evaluate(ppo.ppo_policy(SMALL, cfg, st.arrays), dyn, (9, 0), flights=200,
                       flux=250.0, rng=np.random.default_rng(1)).final_crps
              for st in (first, again)]
    np.testing.assert_array_equal(*scores)
    other = ppo.new_training(SMALL, ppo.PPOConfig(seed=4)).arrays["actor.0.net.0.weight"]
    assert not np.array_equal(other, ppo.new_training(SMALL, PPO_SMALL).arrays[
        "actor.0.net.0.weight"])


@pytest.mark.parametrize("teacher", [None, "tomax"])
def test_ppo_stopped_and_resumed_is_bit_identical(teacher):
    # with a teacher the stop falls inside its 1,024 episodes; the resumed run goes on to PPO
    cfg = ppo.PPOConfig(episodes=3 * 512, flights=512, seed=1, teacher=teacher,
                        teacher_episodes=0 if teacher is None else 1024)
    straight = ppo.train(SMALL, cfg)
    calls = []
    with pytest.raises(ppo.TrainingInterrupted) as info:
        ppo.train(SMALL, cfg, stop=lambda: calls.append(1) or len(calls) > 1)
    assert info.value.state.episodes_done == 512
    resumed = ppo.train(SMALL, cfg, info.value.state.copy())
    for k, v in straight.arrays.items():
        np.testing.assert_array_equal(v, resumed.arrays[k], err_msg=k)
    np.testing.assert_array_equal(straight.returns, resumed.returns)


def test_ppo_final_reward_form_reports_the_last_score():
    cfg = ppo.PPOConfig(episodes=256, flights=256, reward_form="final", epochs=1)
    st = ppo.train(SMALL, cfg)
    assert st.returns.shape == (256,) and np.all(st.returns < 0)   # -CRPS of the last belief
    assert st.returns.mean() > -200


def _agreement(policy, teacher, flights: int = 300, start=None) -> float:
    """Share of steps on which ``policy`` takes ``teacher``'s move, on the teacher's flights
    (a policy, or the clairvoyant, which reads the flights' state)."""
    from fluxpilot.agents.clairvoyant import ClairvoyantTeacher

    dyn = SamplingDynamics(SURVEY, None)
    rng = np.random.default_rng(5)
    f = dyn.reset(flights, rng, start=start)
    same = []
    for _ in range(dyn.horizon - 1):
        o, m = dyn.observation(f), dyn.action_mask(f)
        a = (teacher.moves(f) if isinstance(teacher, ClairvoyantTeacher)
             else teacher.act(o, m, rng))
        same.append(np.mean(policy.act(o, m, rng) == a))
        dyn.step(f, a, rng)
    return float(np.mean(same))


def test_ppo_imitates_its_teacher_first():
    from fluxpilot.agents import get_policy

    cfg = ppo.PPOConfig(reward="crps-flux", reward_form="final", encoder="survey-info",
                        hidden=(32,), episodes=1024, flights=256, epochs=4, minibatches=4,
                        teacher="infotaxis", teacher_episodes=1024)
    cloned = ppo.ppo_policy(SURVEY, cfg, ppo.train(SURVEY, cfg).arrays)
    untrained = ppo.ppo_policy(SURVEY, cfg, ppo.new_training(SURVEY, cfg).arrays)
    teacher = get_policy("infotaxis", SURVEY, None)
    # 1,024 cloned flights: about 2 moves in 3 are infotaxis's (an untrained actor: ~1 in 4)
    assert _agreement(cloned, teacher) > 0.55
    assert _agreement(untrained, teacher) < 0.4


def test_ppo_imitates_the_clairvoyant_teacher_from_its_belief():
    from fluxpilot.agents.clairvoyant import ClairvoyantTeacher

    cfg = ppo.PPOConfig(reward="location", reward_form="final", encoder="survey-info",
                        hidden=(32,), episodes=512, flights=256, epochs=4, minibatches=4,
                        teacher="clairvoyant", teacher_episodes=512, starts="named")
    cloned = ppo.ppo_policy(SURVEY, cfg, ppo.train(SURVEY, cfg).arrays)
    untrained = ppo.ppo_policy(SURVEY, cfg, ppo.new_training(SURVEY, cfg).arrays)
    teacher = ClairvoyantTeacher(SURVEY)
    # the actor cannot see the source the teacher flies to, but its belief and the flight so
    # far say something of where it goes: from the downwind corner, after 512 cloned flights
    # it takes nearly 2 in 5 of the teacher's moves (measured 0.38; an untrained actor 0.13)
    cloned_share = _agreement(cloned, teacher, flights=100, start=(9, 0))
    untrained_share = _agreement(untrained, teacher, flights=100, start=(9, 0))
    assert cloned_share > untrained_share + 0.15, (cloned_share, untrained_share)
    with pytest.raises(FluxpilotError, match="unknown cell"):
        ppo.new_training(SMALL, ppo.PPOConfig(teacher="clairvoyant", teacher_episodes=256))
    with pytest.raises(FluxpilotError, match="or 'clairvoyant', got 'clairvoyance'"):
        ppo.train(SURVEY, ppo.PPOConfig(reward="location", teacher="clairvoyance",
                                        teacher_episodes=10))


def test_hop_actions_index_and_mask_round_trip():
    from fluxpilot.agents.infotaxis import hop_actions, hop_index, hop_mask, reach_offsets
    from fluxpilot.model.grid import available_actions

    rng = np.random.default_rng(6)
    x, y = rng.integers(0, 10, 500), rng.integers(0, 10, 500)
    np.testing.assert_array_equal(hop_mask(x, y, reach_offsets(1), 10, 10),
                                  available_actions(x, y, 10, 10))
    off = reach_offsets(3)
    mask = hop_mask(x, y, off, 10, 10)
    idx = np.array([rng.choice(np.flatnonzero(m)) for m in mask])
    acts = hop_actions(x, y, idx, off, 10)
    assert np.all((acts < 5) == (idx < 5))
    np.testing.assert_array_equal(hop_index(x, y, acts, off, 10), idx)
    assert np.all(hop_index(x, y, acts, reach_offsets(1), 10)[idx >= 5] == -1)


def test_ppo_with_hops_imitates_infotaxis_hop():
    from fluxpilot.agents import get_policy
    from fluxpilot.model.grid import is_transit

    with pytest.raises(ValueError, match="reach"):
        ppo.PPOConfig(reach=0)
    cfg = ppo.PPOConfig(reward="crps-flux", reward_form="final", encoder="survey-hops",
                        hidden=(32,), episodes=1024, flights=256, epochs=4, minibatches=4,
                        teacher="infotaxis-hop", teacher_episodes=1024, reach=3)
    cloned = ppo.ppo_policy(SURVEY, cfg, ppo.train(SURVEY, cfg).arrays)
    rows = cloned.encoder(SamplingDynamics(SURVEY, None).observation(
        SamplingDynamics(SURVEY, None).reset(2, np.random.default_rng(1))))
    assert cloned.network(torch.from_numpy(rows)).shape == (2, 25)     # one logit per hop
    untrained = ppo.ppo_policy(SURVEY, cfg, ppo.new_training(SURVEY, cfg).arrays)
    teacher = get_policy("infotaxis-hop", SURVEY, None)
    # 25 actions: an untrained actor agrees about 1 in 25; 1,024 cloned flights far more often
    assert _agreement(cloned, teacher) > 0.3
    assert _agreement(untrained, teacher) < 0.15
    dyn = SamplingDynamics(SURVEY, None)
    f = dyn.reset(64, np.random.default_rng(2), start=(0, 9))
    assert is_transit(cloned.act(dyn.observation(f), dyn.action_mask(f), None)).any()
    # a one-cell actor cannot learn from a teacher that hops
    one = ppo.PPOConfig(reward="crps-flux", reward_form="final", encoder="survey-info",
                        episodes=256, flights=256, teacher="infotaxis-hop", teacher_episodes=256)
    with pytest.raises(FluxpilotError, match="further than the actor's reach"):
        ppo.train(SURVEY, one)


def test_truth_features_are_the_flights_truth():
    from fluxpilot.env.rewards import Belief, get_reward

    dyn = SamplingDynamics(SURVEY, None)
    f = dyn.reset(300, np.random.default_rng(3))
    z = ppo.truth_features(dyn, f)
    assert z.shape == (300, ppo.TRUTH_FEATURES) and z.dtype == np.float32
    lp = get_reward("location")(Belief(*(None,) * 8, posterior=f.posterior, source=f.source))
    sure = lp > np.log(1e-12)
    np.testing.assert_allclose(z[sure, 0] * np.log(len(dyn.candidates)), lp[sure], rtol=1e-5)
    src = dyn.candidates[f.source]
    np.testing.assert_allclose(z[:, 1] * dyn.nx + f.x, src[:, 0], atol=1e-5)
    np.testing.assert_allclose(z[:, 2] * dyn.ny + f.y, src[:, 1], atol=1e-5)
    # ln(true flux) drawn from the prior: standardised, about N(0, 1)
    assert abs(z[:, 3].mean()) < 0.25 and 0.8 < z[:, 3].std() < 1.2


def _critic_r2(state, cfg, flights: int = 400, steps: int = 5) -> float:
    """R^2 of the trained critic's values against the scaled returns of fresh infotaxis
    flights (location reward after the last observation), over their first ``steps``."""
    from fluxpilot.agents import get_policy

    dyn = SamplingDynamics(SURVEY, "location")
    enc, _, critic = ppo.build_networks(SURVEY, cfg, torch.Generator().manual_seed(0))
    load_module_arrays(critic, state.arrays, "critic.")
    teacher = get_policy("infotaxis", SURVEY, None)
    rng = np.random.default_rng(11)
    f = dyn.reset(flights, rng, start=(9, 0))
    rows = []
    for t in range(dyn.horizon - 1):
        o = dyn.observation(f)
        x, _ = enc.encode(o)
        if t < steps:
            rows.append(np.concatenate([x, ppo.truth_features(dyn, f)], axis=1)
                        if cfg.critic_truth else x)
        last = dyn.step(f, teacher.act(o, dyn.action_mask(f), rng), rng)
    with torch.no_grad():
        v = critic(torch.from_numpy(np.concatenate(rows)))[:, 0].numpy()
    target = np.tile(last * state.extra["reward_scale"], len(rows))
    return 1.0 - np.mean((v - target) ** 2) / target.var()


def test_ppo_asymmetric_critic_sees_the_truth_and_the_actor_does_not():
    kw = dict(reward="location", reward_form="final", encoder="survey-info", hidden=(32, 32),
              episodes=2048, flights=512, epochs=4, minibatches=4, teacher="infotaxis",
              teacher_episodes=2048, starts="named")
    blind, sees = ppo.PPOConfig(**kw), ppo.PPOConfig(**kw, critic_truth=True)
    st_blind, st_sees = ppo.train(SURVEY, blind), ppo.train(SURVEY, sees)
    size = Encoder("survey-info", SURVEY).size
    assert st_blind.arrays["critic.0.net.0.weight"].shape == (32, size)
    assert st_sees.arrays["critic.0.net.0.weight"].shape == (32, size + ppo.TRUTH_FEATURES)
    assert st_sees.arrays["actor.0.net.0.weight"].shape == (32, size)
    # early in a flight the belief says little of the final ln P(true cell); the truth says
    # more (R^2 over the first 5 steps from the downwind corner: 0.17 blind, 0.32 seeing;
    # 0.17 with the truth's columns zeroed)
    r2_blind, r2_sees = _critic_r2(st_blind, blind), _critic_r2(st_sees, sees)
    assert r2_sees > r2_blind + 0.08, (r2_blind, r2_sees)
    # the policy is the actor alone, flown as any other
    dyn = SamplingDynamics(SURVEY, None)
    r = evaluate(ppo.ppo_policy(SURVEY, sees, st_sees.arrays), dyn, (9, 0), flights=50,
                 flux="prior", rng=np.random.default_rng(1))
    assert np.isfinite(r.final_crps).all()
    with pytest.raises(FluxpilotError, match="unknown cell"):
        ppo.new_training(SMALL, ppo.PPOConfig(critic_truth=True))
    with pytest.raises(ValueError, match="true or false"):
        ppo.PPOConfig(critic_truth="yes")
    with pytest.raises(ValueError, match="mlp"):
        ppo.PPOConfig(critic_truth=True, network="cnn", encoder="survey")


@pytest.mark.parametrize("hidden", [(10**30,), (0, 4), (), (4096,) * 9, (1.5,), (True,)])
def test_layer_widths_are_checked_as_the_hidden_flag_checks_them(hidden):
    # a run.json or sweep file is read into these configs without the flag's check
    for config in (ppo.PPOConfig, dqn.DQNConfig):
        with pytest.raises(ValueError, match="1-8 integer widths of 1-4096"):
            config(hidden=hidden)
    assert ppo.PPOConfig(hidden=[4096] * 8).hidden == (4096,) * 8


def test_a_teacher_must_fly_moves_and_come_with_episodes():
    with pytest.raises(ValueError, match="go together"):
        ppo.PPOConfig(teacher="infotaxis")
    # an unknown teacher is refused where it would fly (a finished run's is never flown)
    unknown = ppo.PPOConfig(episodes=256, flights=256, teacher="infotax", teacher_episodes=10)
    with pytest.raises(FluxpilotError, match="registered policy .* got 'infotax'"):
        ppo.train(SMALL, unknown)
    with pytest.raises(FluxpilotError, match="registered policy .* got 'infotax'"):
        check_neural_config(unknown, SMALL)
    with pytest.raises(ValueError, match="a policy's name"):
        ppo.PPOConfig(teacher=3, teacher_episodes=10)
    with pytest.raises(ValueError, match="from 0 to `episodes`"):
        ppo.PPOConfig(episodes=100, teacher="infotaxis", teacher_episodes=200)
    cfg = ppo.PPOConfig(episodes=256, flights=256, teacher="grid", teacher_episodes=256)
    with pytest.raises(FluxpilotError, match="does not start where the flight starts"):
        ppo.train(SMALL, cfg)


# -- DQN ----------------------------------------------------------------------------------------

def test_dqn_learns_to_fly_to_the_plume():
    cfg = dqn.DQNConfig(episodes=16_384, flights=1024, learning_starts=2048,
                        exploration_fraction=0.6, seed=0)
    st = dqn.train(SMALL, cfg)
    policy = dqn.dqn_policy(SMALL, cfg, st.arrays)
    cells = rollout(policy, SamplingDynamics(SMALL, None), (0, 9), flux=250.0,
                    rng=np.random.default_rng(0))
    assert sum(c in NEAR_PEAK for c in cells) >= 6, cells


def test_dqn_stopped_and_resumed_is_bit_identical():
    cfg = dqn.DQNConfig(episodes=3 * 256, flights=256, learning_starts=256,
                        buffer_episodes=512, batch_size=256, target_every=3, seed=2)
    straight = dqn.train(SMALL, cfg)
    calls = []
    with pytest.raises(dqn.TrainingInterrupted) as info:
        dqn.train(SMALL, cfg, stop=lambda: calls.append(1) or len(calls) > 2)
    assert info.value.state.episodes_done == 512
    resumed = dqn.train(SMALL, cfg, info.value.state.copy())
    for k, v in straight.arrays.items():
        np.testing.assert_array_equal(v, resumed.arrays[k], err_msg=k)


def test_dqn_never_takes_a_masked_move():
    # a barely trained Q-network's argmax points off the grid at the corners about 2 times
    # in 5: the mask, in the greedy policy as in training, must rule those moves out
    cfg = dqn.DQNConfig(episodes=512, flights=256, learning_starts=256, buffer_episodes=512,
                        seed=1)
    policy = dqn.dqn_policy(SMALL, cfg, dqn.train(SMALL, cfg).arrays)
    dyn, rng = SamplingDynamics(SMALL, None), np.random.default_rng(0)
    starts = np.array([(0, 0), (0, 9), (9, 0), (9, 9)] * 100)
    state = dyn.reset(len(starts), rng, start=policy.reset(starts))
    for _ in range(dyn.horizon - 1):
        mask = dyn.action_mask(state)
        actions = policy.act(dyn.observation(state), mask, rng)
        assert mask[np.arange(len(actions)), actions].all()
        dyn.step(state, actions, rng)


def test_configs_refuse_bad_values():
    with pytest.raises(ValueError, match="`flights` must be an integer >= 1"):
        ppo.PPOConfig(flights=0)
    with pytest.raises(ValueError, match="reward_form"):
        dqn.DQNConfig(reward_form="last")
    with pytest.raises(FluxpilotError, match="unknown reward"):
        ppo.PPOConfig(reward="mse")
    # coefficients a sweep file may set: finite and in range (nan, inf and 0 clip norms)
    for bad in ({"clip_coef": -0.5}, {"ent_coef": float("nan")}, {"vf_coef": float("inf")},
                {"max_grad_norm": 0.0}, {"reward_scale": float("inf")}):
        with pytest.raises(ValueError, match=f"`{next(iter(bad))}` must be a finite number"):
            ppo.PPOConfig(**bad)
    for bad in ({"max_grad_norm": -1.0}, {"replay_ratio": float("inf")}):
        with pytest.raises(ValueError, match=f"`{next(iter(bad))}` must be a finite number"):
            dqn.DQNConfig(**bad)
    with pytest.raises(ValueError, match="`learning_starts` must be an integer >= 0"):
        dqn.DQNConfig(learning_starts=-5)
    # a DQN run that would end before its first gradient step is refused, not written
    with pytest.raises(ValueError, match="no step would be taken"):
        dqn.DQNConfig(episodes=4096)


def test_configs_take_numpy_numbers_and_keep_them_as_a_run_json_does():
    # a budget or seed from numpy (np.arange, a sweep grid) had been refused: "`episodes`
    # must be an integer >= 1, got np.int64(8192)"
    c = ppo.PPOConfig(episodes=np.int64(8192), seed=np.uint32(3), flights=np.int32(512),
                      learning_rate=np.float32(1e-3), teacher_episodes=np.int64(0))
    d = dqn.DQNConfig(episodes=np.int64(9000), learning_starts=np.int64(0),
                      target_every=np.int16(2), gamma=np.float32(0.5))
    for config in (c, d):
        values = config.to_dict()
        assert all(type(v) in (int, float, str, bool, list, type(None))
                   for v in values.values()), values
        assert values == json.loads(json.dumps(values))
    assert (c.episodes, c.seed, c.flights, c.learning_rate) == (8192, 3, 512, float(
        np.float32(1e-3)))
    assert (d.episodes, d.learning_starts, d.target_every, d.gamma) == (9000, 0, 2, 0.5)
    for bad in ({"episodes": np.bool_(True)}, {"episodes": np.float64(8192)},
                {"seed": np.int64(-1)}):
        with pytest.raises(ValueError, match=f"`{next(iter(bad))}` must be an integer >= "):
            ppo.PPOConfig(**bad)


@pytest.mark.parametrize("flags, said", [
    (["--teacher-episodes", "5"], "--teacher and --teacher-episodes go together"),
    (["--learning-rate", "2"], "--learning-rate must be a finite number in (0, 1), got 2.0"),
    (["--flights", "2", "--minibatches", "4"], "--minibatches (4) must not exceed --flights (2)"),
    (["--threads", "300"], "--threads 300 is not allowed")])
def test_train_refusals_name_the_command_lines_flags(tmp_path, capsys, flags, said):
    # they had named the configuration's fields (`learning_rate`, `teacher_episodes`), and
    # the minibatches refusal neither value
    from fluxpilot.cli.main import main

    out = tmp_path / "run"
    assert main(["train", "--agent", "ppo", "--reward", "crps", "--episodes", "100",
                 "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert said in err and "`" not in err and not out.exists()


def test_ppo_last_iteration_with_fewer_rows_than_minibatches():
    # 33 episodes of 32 flights: the last iteration has 1 flight, 15 rows, < 32 minibatches;
    # every minibatch must hold a row (no NaN entropy, no step on an empty batch)
    cfg = ppo.PPOConfig(episodes=33, flights=32, minibatches=32, epochs=1, seed=0)
    seen = []
    st = ppo.train(SMALL, cfg, progress=lambda done, info: seen.append(info))
    assert all(np.isfinite(v) for info in seen for v in info.values()), seen[-1]
    assert all(np.isfinite(v).all() for v in st.arrays.values() if v.dtype.kind == "f")


# -- run folders -----------------------------------------------------------------------------

def _train_into(path, agent, config, scenario=SMALL, **kw):
    folder = RunFolder(path)
    with folder.lock():
        start = open_neural_training(folder, agent, scenario=scenario, config=config, **kw)
        return run_neural_training(folder, agent, start.scenario, start.config, start.state,
                                   checkpoint_every=512, run_id=start.run_id)


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("neural") / "ppo"
    _train_into(path, "ppo", ppo.PPOConfig(episodes=1024, flights=512, seed=5))
    return path


def test_a_neural_run_trained_with_a_python_reward_says_it_is_not_registered(tmp_path):
    from fluxpilot.env.rewards import REWARDS, register_reward

    register_reward("test-neg-sd", "x", needs_truth=False)(lambda b: -b.sd)
    try:
        _train_into(tmp_path / "r", "ppo", ppo.PPOConfig(episodes=256, flights=256,
                                                         reward="test-neg-sd"))
        load_run(tmp_path / "r")
    finally:
        REWARDS.pop("test-neg-sd")
    with pytest.raises(InputFileError, match="which is not registered in this process"):
        load_run(tmp_path / "r")

def test_a_run_taught_by_a_python_policy_loads_without_it(tmp_path):
    # its config had been called "invalid" in a process without the registration, although
    # the finished weights never fly the teacher again
    from fluxpilot.agents import get_policy
    from fluxpilot.agents.base import POLICIES, register_policy

    register_policy("test-tomax-teacher", "x")(lambda s, k: get_policy("tomax", s, k))
    try:
        _train_into(tmp_path / "t", "ppo", ppo.PPOConfig(episodes=512, flights=256,
                                                         teacher="test-tomax-teacher",
                                                         teacher_episodes=256))
    finally:
        POLICIES.pop("test-tomax-teacher")
    run = load_run(tmp_path / "t")
    assert run.config.teacher == "test-tomax-teacher"
    r = evaluate(run.policy(), SamplingDynamics(run.scenario, None), (0, 0), flights=8,
                 rng=np.random.default_rng(0))
    assert r.flights == 8
    # stopped while the teacher still flies: a resume without it is refused before the run's
    # files are touched (the training had marked the interrupted run failed)
    register_policy("test-tomax-teacher", "x")(lambda s, k: get_policy("tomax", s, k))
    try:
        folder = _interrupted_ppo(tmp_path / "i", teacher="test-tomax-teacher",
                                  teacher_episodes=1536)
    finally:
        POLICIES.pop("test-tomax-teacher")
    before = (tmp_path / "i" / "run.json").read_bytes()
    with folder.lock(), pytest.raises(FluxpilotError, match="got 'test-tomax-teacher' .a "
                                                            "policy registered in Python"):
        open_neural_training(folder, "ppo", resume=True)
    assert (tmp_path / "i" / "run.json").read_bytes() == before


def test_run_folder_round_trip_without_pickle(ppo_run):
    names = sorted(p.name for p in ppo_run.iterdir())
    assert names == ["learning_curve.npz", "run.json", "scenario.toml", "weights.npz"]
    info = json.loads((ppo_run / "run.json").read_text())
    assert info["agent"] == "ppo" and info["status"] == "complete"
    assert info["versions"]["torch"] and info["versions"]["torch_threads"] == 1
    assert info["config"]["encoder"] == "paper" and info["encoder"]["features"] == 38
    run = load_run(ppo_run)
    assert run.label == "ppo-crps" and run.config.episodes == 1024
    with np.load(ppo_run / "weights.npz", allow_pickle=False) as z:
        assert all(z[k].dtype == np.float32 for k in z.files)
        assert {k.split(".")[0] for k in z.files} == {"actor", "critic"}
    policy = run.policy()
    dyn = SamplingDynamics(run.scenario, None)
    assert len(rollout(policy, dyn, (0, 0), flux=250.0, rng=np.random.default_rng(0))) == 16


def test_weights_of_the_wrong_shape_are_refused(ppo_run, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(ppo_run, bad)
    with np.load(bad / "weights.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["actor.0.net.0.weight"] = arrays["actor.0.net.0.weight"][:, :30]
    write_npz(bad / "weights.npz", force=True, **arrays)
    info = json.loads((bad / "run.json").read_text())
    # the damaged file's checksum, past which the shape check must find the damage
    info["sha256"]["weights.npz"] = sha256_file(bad / "weights.npz")
    (bad / "run.json").write_text(json.dumps(info))
    with pytest.raises(InputFileError, match=r"actor.0.net.0.weight is float32 shaped "
                                             r"\(64, 30\), expected float32 shaped \(64, 38\)"):
        load_run(bad)
    # a deeper network than the file's: all its missing arrays counted (the list had been
    # cut to three without a word)
    deep = tmp_path / "deep"
    shutil.copytree(ppo_run, deep)
    info = json.loads((deep / "run.json").read_text())
    info["config"]["hidden"] = [*info["config"]["hidden"], 64]
    (deep / "run.json").write_text(json.dumps(info))
    with pytest.raises(InputFileError, match=r"missing actor\.0\.net\.4\.bias, "
                       r"actor\.0\.net\.4\.weight, critic\.0\.net\.4\.bias and 1 more; "
                       r"unexpected none\)"):
        load_run(deep)


class _StopAfter(StopRequest):
    """A stop request that arrives (as SIGINT would) when asked the n-th time."""

    def __init__(self, n):
        super().__init__()
        self.n = n

    def __call__(self):
        self.n -= 1
        if self.n < 0:
            self.set(signal.SIGINT)
        return super().__call__()


def test_folder_checkpoint_resume_is_bit_identical(tmp_path):
    cfg = ppo.PPOConfig(episodes=1536, flights=512, seed=6)
    _train_into(tmp_path / "a", "ppo", cfg)
    folder = RunFolder(tmp_path / "b")
    with folder.lock():
        start = open_neural_training(folder, "ppo", scenario=SMALL, config=cfg)
        with pytest.raises(ppo.TrainingInterrupted):
            run_neural_training(folder, "ppo", SMALL, cfg, None, checkpoint_every=512,
                                run_id=start.run_id, stop=_StopAfter(2))
    info = json.loads((tmp_path / "b" / "run.json").read_text())
    assert info["status"] == "interrupted" and (tmp_path / "b" / "checkpoint.npz").exists()
    with folder.lock():
        start = open_neural_training(folder, "ppo", resume=True)
        assert start.state.episodes_done == 1024
        run_neural_training(folder, "ppo", start.scenario, start.config, start.state,
                            run_id=start.run_id)
    a, b = load_run(tmp_path / "a"), load_run(tmp_path / "b")
    for k, v in a.arrays.items():
        np.testing.assert_array_equal(v, b.arrays[k], err_msg=k)
    assert (tmp_path / "b" / "learning_curve.npz").read_bytes() == \
        (tmp_path / "a" / "learning_curve.npz").read_bytes()
    assert not (tmp_path / "b" / "checkpoint.npz").exists()


def _interrupted_ppo(path, *, cfg=None, every: int = 512, stops: int = 2,
                     **settings) -> RunFolder:
    """A PPO run folder stopped at its ``stops``-th checkpoint every ``every`` episodes, the
    checkpoint written: by default after 1,024 of 1,536 episodes."""
    cfg = cfg or ppo.PPOConfig(episodes=1536, flights=512, seed=6, **settings)
    return _interrupted(path, "ppo", cfg, every=every, stops=stops)


def _interrupted(path, agent: str, cfg, *, every: int = 512, stops: int = 2) -> RunFolder:
    """A run folder of ``agent`` stopped at its ``stops``-th checkpoint every ``every``
    episodes, the checkpoint written."""
    folder = RunFolder(path)
    with folder.lock():
        start = open_neural_training(folder, agent, scenario=SMALL, config=cfg)
        with pytest.raises(ppo.TrainingInterrupted):
            run_neural_training(folder, agent, SMALL, cfg, None, checkpoint_every=every,
                                run_id=start.run_id, stop=_StopAfter(stops))
    return folder


def test_a_studys_own_neural_training_of_other_settings_is_refused(ppo_run, tmp_path):
    # the survey study's rerun with other settings had trained its finished (and
    # checkpointed) trainings again without a word
    other = ppo.PPOConfig(episodes=1024, flights=512, seed=6)
    done = RunFolder(shutil.copytree(ppo_run, tmp_path / "done"))
    with done.lock():
        with pytest.raises(OutputExistsError, match=r"holds a complete training of other "
                           r"settings than those given \(seed 5, not 6\)"):
            open_neural_training(done, "ppo", scenario=SMALL, config=other,
                                 reuse_complete=True)
        same = open_neural_training(done, "ppo", scenario=SMALL, config=ppo.PPOConfig(
            episodes=1024, flights=512, seed=5), reuse_complete=True)
        assert same.complete
    half = _interrupted_ppo(tmp_path / "half")
    before = (tmp_path / "half" / "checkpoint.npz").read_bytes()
    with half.lock(), pytest.raises(OutputExistsError, match="episodes 1536, not 1024"):
        open_neural_training(half, "ppo", scenario=SMALL, config=other, reuse_complete=True)
    assert (tmp_path / "half" / "checkpoint.npz").read_bytes() == before
    # a plain train's take-over names what differs too: it had said "at episode 1,024 of
    # another scenario or other settings" only
    with half.lock(), pytest.raises(OutputExistsError, match=(
            r"holds an interrupted training \(1,024 episodes, a checkpoint\) of other "
            r"settings than those given \(episodes 1536, not 1024; seed 6, not 7\)")) as err:
        open_neural_training(half, "ppo", scenario=SMALL,
                             config=dataclasses.replace(other, seed=7))
    assert "at episode" not in str(err.value)
    assert (tmp_path / "half" / "checkpoint.npz").read_bytes() == before


def test_an_interrupted_neural_training_is_kept_from_a_qlearning_train(tmp_path, capsys):
    # its checkpoint, read as a Q-learning one, failed and the folder was wiped (exit 0)
    from fluxpilot.cli.main import main

    _interrupted_ppo(tmp_path / "b")
    before = (tmp_path / "b" / "checkpoint.npz").read_bytes()
    assert main(["train", "--reward", "crps", "--episodes", "2000", "--batch", "500",
                 "--out", str(tmp_path / "b"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "of the 'ppo' agent; fluxpilot train --agent 'ppo' --resume" in err, err
    assert (tmp_path / "b" / "checkpoint.npz").read_bytes() == before


def test_a_damaged_run_json_beside_a_checkpoint_still_resumes_bit_for_bit(tmp_path, capsys):
    # --resume said "nothing to resume", and the plain command started over from episode 0:
    # the checkpoint records the run's settings, as a Q-learning one does
    import shutil

    from fluxpilot.cli.main import main

    cfg = ppo.PPOConfig(episodes=1536, flights=512, seed=6)
    _train_into(tmp_path / "a", "ppo", cfg)
    folder = _interrupted_ppo(tmp_path / "b")
    (tmp_path / "b" / "run.json").write_text("[")
    shutil.copytree(tmp_path / "b", tmp_path / "c")
    with folder.lock():
        start = open_neural_training(folder, "ppo", resume=True)
        assert start.state.episodes_done == 1024
    with RunFolder(tmp_path / "c").lock():
        start = open_neural_training(RunFolder(tmp_path / "c"), "ppo", scenario=SMALL,
                                     config=cfg)
        assert start.state.episodes_done == 1024 and "continuing it from episode 1,024" in \
            start.note
        run_neural_training(RunFolder(tmp_path / "c"), "ppo", start.scenario, start.config,
                            start.state, run_id=start.run_id)
    a, c = load_run(tmp_path / "a"), load_run(tmp_path / "c")
    for k, v in a.arrays.items():
        np.testing.assert_array_equal(v, c.arrays[k], err_msg=k)
    # the hints for another agent kind's folder name its --agent
    assert main(["policy", str(tmp_path / "b"), "--start", "upwind"]) == 2
    assert "fluxpilot train --agent ppo --resume --out" not in capsys.readouterr().err
    interrupted = _interrupted_ppo(tmp_path / "d")
    assert main(["policy", str(interrupted.path), "--start", "upwind"]) == 2
    assert "continue it with `fluxpilot train --agent ppo --resume --out" in \
        capsys.readouterr().err
    assert main(["train", "--agent", "dqn", "--reward", "crps", "--episodes", "9000",
                 "--out", str(interrupted.path), "--quiet"]) == 2
    assert "of the 'ppo' agent; fluxpilot train --agent 'ppo' --resume continues it, " \
        "--force starts over with a dqn training" in capsys.readouterr().err


def test_resume_episodes_that_the_runs_settings_refuse_are_one_line(tmp_path):
    # 1,100 episodes pass "at least the 1,024 done" but not "teacher_episodes (1,536) <=
    # episodes": the config's ValueError came out as a traceback (exit 1). Without an
    # annealed learning rate another budget is allowed, so the settings decide
    folder = _interrupted_ppo(tmp_path / "b", teacher="tomax", teacher_episodes=1536,
                              anneal_lr=False)
    with folder.lock(), pytest.raises(InputFileError, match=r"--episodes 1,100 does not fit "
                                      r"the run's settings: `teacher_episodes`"):
        open_neural_training(folder, "ppo", resume=True, episodes=1100)


def test_a_resumed_neural_training_keeps_its_budget(tmp_path):
    # PPO's learning rate anneals over the budget and DQN's epsilon decays over a share of
    # it: --resume --episodes 10x had sent DQN's epsilon from 0.27 back to 0.93
    folder = _interrupted_ppo(tmp_path / "b")
    with folder.lock():
        with pytest.raises(InputFileError, match=r"--episodes 15,360 differs from the run's "
                           r"budget of 1,536: .*leave --episodes out"):
            open_neural_training(folder, "ppo", resume=True, episodes=15360)
        same = open_neural_training(folder, "ppo", resume=True, episodes=1536)
        assert same.config.episodes == 1536 and same.state.episodes_done == 1024
    # without an annealed learning rate nothing is laid over the budget: it may grow
    flat = _interrupted_ppo(tmp_path / "c", anneal_lr=False)
    with flat.lock():
        more = open_neural_training(flat, "ppo", resume=True, episodes=3072)
        assert more.config.episodes == 3072 and more.state.episodes_done == 1024


def test_hand_edited_checkpoint_counters_and_run_threads_are_one_line(tmp_path):
    # extra.reward_scale = "abc" gave a numpy traceback, [1] was taken; threads = 1e9 in a
    # run.json made evaluate allocate 216 GB in libgomp
    folder = _interrupted_ppo(tmp_path / "b")
    ck = tmp_path / "b" / "checkpoint.npz"
    original = dict(np.load(ck))
    meta = json.loads(str(original["meta"]))
    assert meta["extra"]["reward_scale"] > 0
    for bad, fragment in (("abc", "extra.reward_scale = 'abc'"), (None, "reward_scale"),
                          ([1], "reward_scale"), (-1.0, "a finite number > 0")):
        edited = {**meta, "extra": {**meta["extra"], "reward_scale": bad}}
        np.savez(ck, **{**original, "meta": np.array(json.dumps(edited))})
        with folder.lock(), pytest.raises(InputFileError, match=re.escape(fragment)):
            open_neural_training(folder, "ppo", resume=True)
    edited = {**meta, "extra": {**meta["extra"], "iterations": True}}
    np.savez(ck, **{**original, "meta": np.array(json.dumps(edited))})
    with folder.lock(), pytest.raises(InputFileError, match="extra.iterations"):
        open_neural_training(folder, "ppo", resume=True)
    # a counter the training reads, missing or past the episodes done: a DQN's resume had
    # crashed on KeyError 'stored', a PPO's fixed another reward scale mid-training
    for extra, fragment in (({k: v for k, v in meta["extra"].items() if k != "reward_scale"},
                             "'extra' has no reward_scale"),
                            ({}, "'extra' has no iterations, reward_scale"),
                            ({**meta["extra"], "iterations": 10**30},
                             "extra.iterations = 1000000000000000000000000000000 is not "
                             "allowed: a count, an integer from 0 to 1,024")):
        np.savez(ck, **{**original, "meta": np.array(json.dumps({**meta, "extra": extra}))})
        with folder.lock(), pytest.raises(InputFileError, match=re.escape(fragment)):
            open_neural_training(folder, "ppo", resume=True)
    # a complete run whose run.json asks for a billion threads
    done = tmp_path / "a"
    _train_into(done, "ppo", ppo.PPOConfig(episodes=512, flights=256))
    info = json.loads((done / "run.json").read_text())
    info["config"]["threads"] = 1_000_000_000
    (done / "run.json").write_text(json.dumps(info))
    with pytest.raises(InputFileError, match=r"run.json: invalid ppo configuration for its "
                                             r"scenario \(`threads` = 1000000000"):
        load_run(done)


def test_a_damaged_checkpoint_array_or_seed_is_one_line_naming_the_file(tmp_path):
    # an optimiser step of -5 or shaped (3,), a moment missing, had ended in torch's
    # tracebacks (exit 1) with the run marked failed; NaN weights or an extra array were
    # refused as "ppo state", naming no file; a seed of -1 failed in numpy
    folder = _interrupted_ppo(tmp_path / "b")
    ck = tmp_path / "b" / "checkpoint.npz"
    original = dict(np.load(ck))
    meta = json.loads(str(original["meta"]))
    status = json.loads((tmp_path / "b" / "run.json").read_text())["status"]
    nan_bias = original["a.actor.1.bias"].copy()
    nan_bias[0] = np.nan
    cases = [({"a.opt.0.step": np.array(-5.0, np.float32)}, "opt.0.step must be one whole "
              "number >= 1"),
             ({"a.opt.0.step": np.ones(3, np.float32)}, "opt.0.step must be one whole number"),
             ({"a.opt.0.step": np.array(2.5, np.float32)}, "opt.0.step must be one whole"),
             ({"a.opt.0.exp_avg_sq": None}, "opt.0.exp_avg_sq is missing"),
             ({"a.opt.0.exp_avg_sq": -np.abs(original["a.opt.0.exp_avg_sq"]) - 1},
              "is negative"),
             ({"a.opt.999.step": np.array(1.0, np.float32)}, "unexpected optimiser state"),
             # stripped of its optimiser, or of one parameter's, it had resumed as a fresh
             # Adam without a word, 0.175 off the uninterrupted run's weights
             ({k: None for k in original if k.startswith("a.opt.")}, "optimiser state "
              "opt.0.step and the rest of parameter 0's are missing, though the training has "
              "stepped: the checkpoint is damaged"),
             ({k: None for k in original if k.startswith("a.opt.3.")}, "parameter 3's are "
              "missing"),
             ({"a.actor.1.bias": nan_bias}, "actor.1.bias holds non-finite values"),
             ({"a.actor.extra": np.zeros(2, np.float32)}, "unexpected array 'actor.extra'"),
             ({"meta": np.array(json.dumps({**meta, "config": {**meta["config"], "seed": -1}}))},
              "`seed` must be an integer >= 0, got -1")]
    for change, fragment in cases:
        arrays = {**original, **change}
        np.savez(ck, **{k: v for k, v in arrays.items() if v is not None})
        with folder.lock(), pytest.raises(FluxpilotError) as err:
            open_neural_training(folder, "ppo", resume=True)
        assert fragment in str(err.value) and str(ck) in str(err.value), str(err.value)
    assert json.loads((tmp_path / "b" / "run.json").read_text())["status"] == status
    # a run.json's configuration of the wrong type names the field
    done = tmp_path / "a"
    _train_into(done, "ppo", ppo.PPOConfig(episodes=512, flights=256))
    info = json.loads((done / "run.json").read_text())
    for key, bad in (("learning_rate", "x"), ("seed", None), ("seed", 0.5)):
        (done / "run.json").write_text(json.dumps({**info, "config": {**info["config"],
                                                                      key: bad}}))
        with pytest.raises(InputFileError, match=f"`{key}`"):
            load_run(done)
    # an encoder of the same width, its parts in another order, had flown the weights on the
    # wrong inputs without a word (CRPS 35.8 for 6.1)
    (done / "run.json").write_text(json.dumps({**info, "config": {**info["config"],
                                                                  "encoder": "flux+time+cell"}}))
    with pytest.raises(InputFileError, match=re.escape(
            "run.json: config.encoder = 'flux+time+cell' builds 'flux+time+cell' (38 "
            "features), but the run was trained on 'cell+time+flux' (38 features")):
        load_run(done)


def test_a_checkpoint_edited_to_other_valid_values_is_refused_not_resumed(tmp_path):
    # checkpoint.npz had no checksum: a weight nudged by 1.0, another RNG state or another
    # learning rate in its meta (which the finished run.json then recorded) were resumed
    # without a word, where the finished run's files are refused for less
    folder = _interrupted_ppo(tmp_path / "b")
    ck = tmp_path / "b" / "checkpoint.npz"
    original = dict(np.load(ck))
    meta = json.loads(str(original["meta"]))
    assert len(meta["digest"]) == 64
    nudged = original["a.actor.0.net.0.weight"].copy()
    nudged.flat[0] += 1.0
    rng = np.random.default_rng(99).bit_generator.state
    for change in ({"a.actor.0.net.0.weight": nudged},
                   {"meta": {**meta, "config": {**meta["config"], "learning_rate": 0.01}}},
                   {"meta": {**meta, "rng_state": rng}},
                   {"returns": original["returns"] + 1.0}):
        arrays = {**original, **change}
        if isinstance(arrays["meta"], dict):
            arrays["meta"] = np.array(json.dumps(arrays["meta"]))
        np.savez(ck, **arrays)
        with folder.lock(), pytest.raises(InputFileError) as err:
            open_neural_training(folder, "ppo", resume=True)
        assert str(err.value) == (
            f"{ck}: its content is not what it was written with (its SHA-256 differs from "
            "the one it records: edited or damaged); resume from a copy of the folder, or "
            "start over with --force"), (change.keys(), str(err.value))
    np.savez(ck, **original)                       # as written: resumed
    with folder.lock():
        assert open_neural_training(folder, "ppo", resume=True).state.episodes_done == 1024


def test_optimiser_state_must_match_whether_the_training_stepped(tmp_path):
    # a DQN checkpoint stripped of its optimiser after it had stepped resumed as a fresh
    # Adam (as PPO's had: found unpinned by mutation testing), and state beside a training
    # that took no step was let through
    cfg = dqn.DQNConfig(episodes=1024, flights=256, learning_starts=256, buffer_episodes=512,
                        seed=6)
    folder = _interrupted(tmp_path / "d", "dqn", cfg, stops=1)
    ck = tmp_path / "d" / "checkpoint.npz"
    original = dict(np.load(ck))
    assert json.loads(str(original["meta"]))["extra"]["updates"] > 0
    np.savez(ck, **{k: v for k, v in original.items() if ".opt." not in k})
    with folder.lock(), pytest.raises(FluxpilotError, match="are missing, though the training "
                                                            "has stepped"):
        open_neural_training(folder, "dqn", resume=True)
    # a PPO checkpoint whose meta says no iteration was taken, its optimiser state there
    ppo_folder = _interrupted_ppo(tmp_path / "p")
    ck = tmp_path / "p" / "checkpoint.npz"
    original = dict(np.load(ck))
    meta = json.loads(str(original["meta"]))
    meta["extra"]["iterations"] = 0
    np.savez(ck, **{**original, "meta": np.array(json.dumps(meta))})
    with ppo_folder.lock(), pytest.raises(FluxpilotError, match="is there, though the "
                                                                "training has taken no step"):
        open_neural_training(ppo_folder, "ppo", resume=True)


def test_dqn_run_folder_and_policy(tmp_path):
    cfg = dqn.DQNConfig(episodes=512, flights=256, learning_starts=256, buffer_episodes=512)
    _train_into(tmp_path / "d", "dqn", cfg)
    run = load_run(tmp_path / "d")
    assert run.agent == "dqn" and run.label == "dqn-crps"
    assert {k.split(".")[0] for k in run.arrays} == {"q", "target"}
    res = evaluate(run.policy(), SamplingDynamics(run.scenario, None), (0, 9), flights=64,
                   flux=250.0, rng=np.random.default_rng(0))
    assert res.final_crps.shape == (64,)


# -- without torch ---------------------------------------------------------------------------

def test_without_torch_the_neural_commands_say_how_to_install(tmp_path):
    code = ("import sys; sys.modules['torch'] = None; from fluxpilot.cli import main; "
            f"sys.exit(main(['train', '--agent', 'ppo', '--reward', 'crps', '--out', "
            f"{str(tmp_path / 'r')!r}, '--quiet']))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 2, out.stderr
    assert "pip install 'fluxpilot[deep]'" in out.stderr and len(out.stderr.splitlines()) == 1
    # --hidden is checked as it is parsed, before the command was known: "fluxpilot ?:"
    code = code.replace("'--quiet'", "'--quiet', '--hidden', '64,64'")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 2 and out.stderr.startswith("fluxpilot train: error: the neural"), \
        out.stderr
    # a sweep of ppo: the agent is refused, not a table the file never wrote (agents.ppo = {})
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "s"\n[axes]\nagent = ["ppo", "tomax"]\n')
    code = ("import sys; sys.modules['torch'] = None; from fluxpilot.cli import main; "
            f"sys.exit(main(['sweep', {str(f)!r}, '--dry-run']))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 2, out.stderr
    assert 'line 4: axes.agent = "ppo" is not allowed' in out.stderr
    assert "pip install 'fluxpilot[deep]'" in out.stderr and "agents.ppo" not in out.stderr


def test_the_main_commands_do_not_import_torch():
    code = ("import sys; sys.modules['torch'] = None; "
            "from fluxpilot.cli.main import build_parser; "
            "import fluxpilot.experiments.vanhove2023, fluxpilot.experiments.runs, "
            "fluxpilot.experiments.policies, fluxpilot.env, fluxpilot.agents; "
            "build_parser(); print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "ok", out.stderr


def test_a_qlearning_run_is_read_without_torch(tmp_path, capsys):
    # the check of run.json's config keys had imported the neural agents for every run:
    # without torch no Q-learning folder could be read (policy, evaluate, --resume)
    from fluxpilot.cli.main import main

    run = tmp_path / "q"
    assert main(["train", "--reward", "kl", "--episodes", "500", "--batch", "250", "--out",
                 str(run), "--quiet"]) == 0
    capsys.readouterr()
    code = ("import sys; sys.modules['torch'] = None\n"
            "from fluxpilot.cli.main import main\n"
            f"r = {str(run)!r}\n"
            "print(main(['policy', r, '--start', 'upwind']),\n"
            "      main(['evaluate', r, '--start', 'upwind', '--flights', '4']),\n"
            "      main(['train', '--resume', '--out', r]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.stdout.split()[-3:] == ["0", "0", "0"], out.stderr


# -- the command line ------------------------------------------------------------------------

@pytest.mark.parametrize("flags, fragment", [
    (["--agent", "ppo", "--flights", "1000000000"], "would need about"),
    (["--agent", "dqn", "--flights", "50000000", "--episodes", "100000000"], "would need about"),
    (["--agent", "ppo", "--reach", "1000"], "at most 18"),
    (["--agent", "ppo", "--threads", "5000"], "--threads 5000 is not allowed: at most 256"),
    (["--agent", "dqn", "--threads", "100000", "--episodes", "9000"], "at most 256"),
    # a teacher for the wrong world, or one that hops past the actor's reach: refused after
    # the folder was written (the second after 54 s of training)
    (["--agent", "ppo", "--teacher", "infotaxis", "--teacher-episodes", "256"],
     "infotaxis plans on a posterior over candidate cells"),
    (["--agent", "ppo", "--scenario", "survey", "--reward", "location", "--teacher",
      "infotaxis-hop", "--teacher-episodes", "256", "--flights", "64"],
     "teacher 'infotaxis-hop' hops up to 3 cells and the actor's reach is 1"),
    (["--agent", "ppo", "--teacher", "grid", "--teacher-episodes", "256"],
     "teacher 'grid' does not start where the flight starts"),
])
def test_cli_train_refuses_what_would_exhaust_the_machine_before_any_file(tmp_path, capsys,
                                                                          flags, fragment):
    # these gave a MemoryError traceback, an OOM kill, a segfault or a 120 s crawl, each
    # leaving a run folder marked running
    from fluxpilot.cli.main import main

    out = tmp_path / "run"
    code = main(["train", "--reward", "kl", "--episodes", "512", "--out", str(out), "--quiet",
                 *flags])
    err = capsys.readouterr().err
    assert code == 2 and fragment in err and not out.exists(), err
    assert len(err.strip().splitlines()) == 1


def test_cli_train_ppo_then_policy_evaluate_and_resume(tmp_path, capsys):
    from fluxpilot.cli.main import main

    out = tmp_path / "run"
    flags = ["--episodes", "512", "--flights", "256", "--quiet"]
    assert main(["train", "--agent", "ppo", "--reward", "kl", "--out", str(out), *flags,
                 "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    trained = info
    assert info["agent"] == "ppo" and info["episodes"] == 512 and info["torch_threads"] == 1
    assert info["trained"] is True
    assert set(info["greedy_paths"]) == {"upwind", "crosswind", "downwind"}
    assert main(["policy", str(out), "--start", "upwind", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["path"]) == 16
    assert main(["evaluate", str(out), "--start", "downwind", "--flights", "50", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["policy"] == "ppo-kl"
    assert main(["train", "--agent", "ppo", "--resume", "--out", str(out), "--quiet"]) == 0
    assert "already complete" in capsys.readouterr().out
    assert main(["train", "--agent", "ppo", "--resume", "--out", str(out), "--json"]) == 0
    done = capsys.readouterr()
    assert json.loads(done.out) == {**trained, "trained": False}
    assert "already complete" in done.err
    # a complete run cannot be extended (no checkpoint) nor resumed as another reward
    assert main(["train", "--agent", "ppo", "--resume", "--out", str(out), "--quiet",
                 "--episodes", "1024"]) == 2
    assert "complete at 512 episodes" in capsys.readouterr().err
    assert main(["train", "--agent", "ppo", "--resume", "--out", str(out), "--quiet",
                 "--reward", "crps"]) == 2
    assert "--reward crps differs from the run being resumed (kl)" in capsys.readouterr().err
    assert main(["train", "--agent", "ppo", "--reward", "kl", "--out", str(out), *flags]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["train", "--agent", "dqn", "--reward", "kl", "--batch", "8",
                 "--out", str(tmp_path / "x")]) == 2
    assert "qlearning flag" in capsys.readouterr().err
    assert main(["train", "--reward", "kl", "--encoder", "paper", "--out", str(tmp_path / "y")]) == 2
    assert "--agent ppo or dqn" in capsys.readouterr().err
    assert main(["train", "--agent", "ppo", "--reward", "crps", "--scenario", "survey",
                 "--out", str(tmp_path / "z")]) == 2
    assert "crps-flux" in capsys.readouterr().err          # the survey's rewards are listed
    assert not (tmp_path / "z").exists()
    assert main(["train", "--agent", "dqn", "--reward", "kl", "--reach", "3",
                 "--out", str(tmp_path / "w")]) == 2
    # the flag given, not all six PPO flags
    assert "error: --reach is a flag of --agent ppo, not dqn\n" in capsys.readouterr().err
    assert main(["train", "--reward", "kl", "--reach", "3", "--out", str(tmp_path / "u")]) == 2
    assert "give --agent ppo\n" in capsys.readouterr().err       # not dqn: it has no reach
    assert main(["train", "--agent", "ppo", "--reward", "kl", "--critic-truth",
                 "--out", str(tmp_path / "v")]) == 2
    assert "unknown cell" in capsys.readouterr().err and not (tmp_path / "v").exists()
    assert main(["train", "--agent", "ppo", "--reward", "kl", "--teacher", "clairvoyant",
                 "--teacher-episodes", "256", "--out", str(tmp_path / "k")]) == 2
    assert "unknown cell" in capsys.readouterr().err and not (tmp_path / "k").exists()
    assert main(["train", "--agent", "ppo", "--scenario", "survey", "--reward", "location",
                 "--network", "cnn", "--encoder", "survey", "--critic-truth",
                 "--out", str(tmp_path / "c")]) == 2
    assert "mlp network" in capsys.readouterr().err and not (tmp_path / "c").exists()
    assert main(["train", "--agent", "ppo", "--reward", "kl", "--network", "cnn",
                 "--out", str(tmp_path / "m")]) == 2
    assert "needs an encoder with a map" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()          # refused before the folder is written
    assert main(["train", "--agent", "ppo", "--scenario", "survey", "--reward", "location",
                 "--reward-form", "final", "--critic-truth", "--out", str(tmp_path / "s"),
                 *flags]) == 0
    assert json.loads((tmp_path / "s" / "run.json").read_text())["config"]["critic_truth"]
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "s"), "--start", "downwind", "--flights", "20",
                 "--json"]) == 0                  # the weights load; the actor alone flies
    assert json.loads(capsys.readouterr().out)["policy"] == "ppo-location"
    assert json.loads((out / "run.json").read_text())["config"]["starts"] == "edges"
    assert main(["train", "--agent", "ppo", "--reward", "kl", "--starts", "named",
                 "--out", str(tmp_path / "named"), *flags]) == 0
    assert json.loads((tmp_path / "named" / "run.json").read_text())["config"]["starts"] == "named"
    assert main(["train", "--reward", "kl", "--starts", "named", "--out", str(tmp_path / "t")]) == 2
    assert "--agent ppo or dqn" in capsys.readouterr().err


def test_the_readme_command_of_the_study_ppo_is_the_study_configuration():
    import argparse
    import re
    import shlex
    from pathlib import Path

    from fluxpilot.cli.main import build_parser
    from fluxpilot.cli.neural import _given
    from fluxpilot.experiments.survey_study import StudySettings

    readme = (Path(__file__).parents[1] / "README.md").read_text(encoding="utf-8")
    found = re.search(r"^(fluxpilot train --agent ppo --scenario survey .*?)# the study's PPO",
                      readme, re.M | re.S)
    assert found, "README: no command marked '# the study's PPO'"
    words = shlex.split(found.group(1).replace("\\\n", " "))[1:]
    args = build_parser().parse_args(words)
    assert isinstance(args, argparse.Namespace) and args.agent == "ppo"
    assert ppo.PPOConfig(**_given(args)) == StudySettings().ppo


def test_the_readme_test_command_is_what_ci_runs():
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    if not (root / ".ci" / "run").exists():
        pytest.skip("not a source checkout")
    command = "pip install -c .ci/constraints.txt '.[test]' && python -m pytest"
    assert command in (root / "README.md").read_text()
    assert (root / ".ci" / "run").read_text().strip().endswith(command)
    assert "torch==" in (root / ".ci" / "constraints.txt").read_text()


def test_cli_ctrl_c_leaves_a_checkpoint_and_resume_finishes(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fluxpilot", "train", "--agent", "ppo", "--reward", "kl",
           "--episodes", "5120", "--flights", "256", "--checkpoint-every", "256", "--out",
           str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "checkpoint.npz").exists() and time.time() < deadline:
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "--agent ppo --resume" in err
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "interrupted" and 0 < info["episodes_done"] < 5120
    assert (out / "checkpoint.npz").exists()
    r = subprocess.run([sys.executable, "-m", "fluxpilot", "train", "--agent", "ppo", "--resume",
                        "--out", str(out), "--quiet", "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["episodes"] == 5120
    assert json.loads((out / "run.json").read_text())["resumed_from"] == info["episodes_done"]
    assert not (out / "checkpoint.npz").exists()



def test_policy_says_when_its_path_is_one_flight_of_a_policy_that_reads_its_readings(
        ppo_run, capsys):
    # a neural policy in the paper's world had printed "path of ..." and "deterministic":
    # true for one flight, though flights with other readings fly other paths
    from fluxpilot.cli.main import main

    paths = []
    for seed in range(4):
        assert main(["policy", str(ppo_run), "--start", "upwind", "--seed", str(seed),
                     "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        paths.append(out["path"])
    assert any(p != paths[0] for p in paths)      # this run's paths from upwind differ
    assert out["same_path_every_flight"] is False
    assert main(["policy", str(ppo_run), "--start", "upwind", "--seed", "3"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("one sampled path of") and "the policy acts on its readings" in text
    # a fixed path, and a planner whose path does not depend on readings, say "path"
    assert main(["policy", "tomax", "--start", "downwind", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["same_path_every_flight"] is True


@pytest.mark.parametrize("setting, printed", [
    # numba's OpenMP pool, started by the dynamics' first parallel kernel, had set the
    # process's OpenMP count (torch's too) back to every core: a training of --threads 1
    # ran on two while run.json said 1
    ("from fluxpilot.agents.networks import set_threads\nset_threads(1)\n", ["1", "1"]),
    # and, started by the first simulated flight after a run's policy was built, a user's
    # own torch.set_num_threads(3) to its own count (2 here)
    ("torch.set_num_threads(3)\nimport fluxpilot.agents.networks\n", ["3", "3"]),
])
def test_the_torch_thread_count_holds_through_the_first_numba_parallel_kernel(setting,
                                                                               printed):
    # a fresh process: the pool starts once per process
    code = ("import torch\n" + setting +
            "from fluxpilot.config import PAPER\n"
            "from fluxpilot.env.dynamics import SamplingDynamics\n"
            "import numpy as np\n"
            "before = torch.get_num_threads()\n"      # torch's pool up before numba's
            "SamplingDynamics(PAPER, 'crps').reset(64, np.random.default_rng(0))\n"
            "print(before, torch.get_num_threads())\n")
    env = {**os.environ, "NUMBA_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == printed


def test_a_training_and_a_policy_set_the_callers_torch_threads_back():
    # set_threads is process-wide: after a training or one neural evaluation from Python, a
    # user's own torch work had gone on with one thread
    import torch

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        for module, cfg in ((ppo, ppo.PPOConfig(episodes=64, flights=32)),
                            (dqn, dqn.DQNConfig(episodes=64, flights=32, learning_starts=32,
                                                buffer_episodes=64))):
            st = module.train(PAPER, cfg)
            assert torch.get_num_threads() == 2
        st = ppo.train(PAPER, ppo.PPOConfig(episodes=64, flights=32))
        evaluate(ppo.ppo_policy(PAPER, ppo.PPOConfig(), st.arrays), SamplingDynamics(PAPER, None),
                 (0, 0), flights=4, rng=np.random.default_rng(0))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_final_reward_form_refuses_a_reward_that_scores_an_increment(tmp_path, capsys):
    # kl-step with reward_form "final" had trained on the last observation's KL increment;
    # a run trained so before still loads (it was trained as it says)
    from fluxpilot.cli.main import main
    from fluxpilot.experiments.neural import check_neural_config, folder_config

    for cls in (ppo.PPOConfig, dqn.DQNConfig):
        cfg = cls(reward="kl-step", reward_form="final")
        with pytest.raises(FluxpilotError, match=r"reward_form 'final' scores the last belief, "
                           r"and kl-step is an observation's increment"):
            check_neural_config(cfg, PAPER)
        agent = "ppo" if cls is ppo.PPOConfig else "dqn"
        data = dataclasses.asdict(cfg.resolved(PAPER))
        assert folder_config(agent, data, "run.json", PAPER).reward_form == "final"
    assert main(["train", "--agent", "ppo", "--reward", "kl-step", "--reward-form", "final",
                 "--episodes", "128", "--out", str(tmp_path / "k"), "--quiet"]) == 2
    assert "an observation's increment" in capsys.readouterr().err
    assert not (tmp_path / "k").exists()


@pytest.mark.parametrize("agent", ["ppo", "dqn"])
def test_a_reward_that_is_not_finite_stops_the_training_naming_it(agent):
    # every flight's reward nan had left PPO's update empty: an UnboundLocalError traceback
    # from the CLI, and from Python a "trained" run that learned nothing
    from fluxpilot.env.rewards import REWARDS, register_reward

    # one flight's nan had passed (the 1% the inference may lose), its return recorded as
    # 0, a perfect episode of a reward <= 0
    def one_nan(b):
        r = -b.sd.copy()
        r[0] = np.nan
        return r

    register_reward("test-nan", "nan for every flight", needs_truth=False)(
        lambda b: np.full(b.sd.shape, np.nan))
    register_reward("test-one-nan", "nan for the first flight", needs_truth=False)(one_nan)
    try:
        module = ppo if agent == "ppo" else dqn
        for name, said in (("test-nan", "256 of 256"), ("test-one-nan", "1 of 256")):
            cfg = (ppo.PPOConfig(episodes=256, flights=256, reward=name, seed=0)
                   if agent == "ppo" else dqn.DQNConfig(episodes=512, flights=256,
                                                        learning_starts=256, reward=name))
            with pytest.raises(FluxpilotError, match=f"the reward '{name}' was not finite "
                                                     rf"\(nan or inf\) for {said} flights"):
                module.train(SMALL, cfg)
    finally:
        REWARDS.pop("test-nan")
        REWARDS.pop("test-one-nan")


def test_a_neural_training_of_several_sources_is_refused_before_the_folder(ppo_run, tmp_path,
                                                                          capsys):
    # the source count was found inside the training, after the folder was prepared: exit 2
    # left a "failed" run folder, and with --force removed a finished run's weights
    from fluxpilot.cli.main import main

    two = tmp_path / "two.toml"
    two.write_text('name = "two-known"\n[source]\ncells = [[1, 8], [5, 5]]\n')
    kept = shutil.copytree(ppo_run, tmp_path / "kept")
    before = {p.name: p.read_bytes() for p in kept.iterdir()}
    for agent, out, extra in (("ppo", kept, ["--force"]), ("dqn", tmp_path / "new", [])):
        assert main(["train", "--agent", agent, "--reward", "kl", "--episodes", "9000",
                     "--flights", "32", "--scenario", str(two), "--out", str(out), "--quiet",
                     *extra]) == 2
        assert "source.cells = [[1, 8], [5, 5]] (2 known sources)" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in kept.iterdir()} == before
    assert not (tmp_path / "new").exists()


def test_a_teacher_that_chooses_an_invalid_or_forbidden_action_is_named():
    # an action of 999 had been told it "flew further than the actor's reach (1 cells)", and
    # a move off the grid was cloned as if chosen (the dynamics fly it as a hover)
    from fluxpilot.agents.base import POLICIES, BasePolicy, register_policy
    from fluxpilot.errors import ContractError

    class Fixed(BasePolicy):
        def __init__(self, action):
            self.action, self.name = action, f"test-teacher-{action}"

        def act(self, observation, action_mask, rng):
            return np.full(action_mask.shape[0], self.action, dtype=np.int64)

    for action, said in ((999, "actions must be 0-4"), (1, "chose -x, which its action mask "
                                                           "forbids")):
        register_policy(f"test-teacher-{action}", "x")(
            lambda scenario, footprint, a=action: Fixed(a))
        try:
            cfg = ppo.PPOConfig(episodes=64, flights=64, seed=0, hidden=(8, 8),
                                teacher=f"test-teacher-{action}", teacher_episodes=64,
                                starts="named")
            with pytest.raises(ContractError, match=rf"teacher 'test-teacher-{action}': its "
                                                    rf"act\(\) before observation \d+: .*{said}"):
                ppo.train(SMALL, cfg)
        finally:
            POLICIES.pop(f"test-teacher-{action}")


def test_a_network_flown_outside_the_world_it_was_trained_in_is_refused():
    # the encoder's one-hot clipped x = 6..9 to 5: a 6 x 8 policy flew the paper's grid
    # seeing other cells, without a word (a Q-table had refused)
    from fluxpilot.config.scenario import Grid, Source

    small = PAPER.replace(grid=Grid(nx=6, ny=8), source=Source(x_m=250.0, y_m=550.0))
    cfg = ppo.PPOConfig(episodes=64, flights=64, seed=0, hidden=(8, 8))
    pol = ppo.ppo_policy(small, cfg, ppo.train(small, cfg).arrays)
    dyn = SamplingDynamics(PAPER, None)
    with pytest.raises(ValueError, match=r"was built for a 6 x 8 grid of 16 observations, and "
                                         r"a flight is at cell \(9, 9\) at step 0"):
        evaluate(pol, dyn, (9, 9), flights=4, rng=np.random.default_rng(0))
    assert evaluate(pol, SamplingDynamics(small, None), (5, 7), flights=4,
                    rng=np.random.default_rng(0)).flights == 4


def test_a_batch_with_a_few_percent_of_nonfinite_beliefs_stops_the_training():
    # the inference may lose the rare flight (1%, or one); 10 of 256 (4%) is a fault of the
    # flux range against the prior, and had gone on training around it silently
    from fluxpilot.env.rewards import get_reward

    reward = get_reward("crps")
    assert reward.builtin
    bad = np.zeros(256, bool)
    bad[:10] = True
    with pytest.raises(FluxpilotError, match=r"10 of 256 flights in the batch after 512 "
                                             r"episodes had a belief or a reward \('crps'\) "
                                             r"that is not finite: the inference cannot follow "
                                             r"their true fluxes"):
        ppo.check_nonfinite(bad, bad, reward, 512)
    one = np.zeros(256, bool)
    one[3] = True
    ppo.check_nonfinite(one, one, reward, 512)            # the rare lost flight is left out


def test_a_checkpoint_counting_more_iterations_than_episodes_done_is_refused(tmp_path):
    # a PPO iteration trains at least one episode: iterations = done + 1 is a hand-edited or
    # damaged counter, refused as one line, not taken for any count up to 2**62
    folder = _interrupted_ppo(tmp_path / "b", every=64, stops=1, cfg=ppo.PPOConfig(
        episodes=256, flights=64, seed=0, hidden=(8, 8)))
    ck = tmp_path / "b" / "checkpoint.npz"
    original = dict(np.load(ck))
    meta = json.loads(str(original["meta"]))
    with folder.lock():
        done = open_neural_training(folder, "ppo", resume=True).state.episodes_done
    assert 0 < done < 256
    # without its digest, as a checkpoint of before it (the digest refuses any edit)
    meta.pop("digest")
    for iterations, refused in ((done, False), (done + 1, True)):
        extra = {**meta["extra"], "iterations": iterations}
        np.savez(ck, **{**original, "meta": np.array(json.dumps({**meta, "extra": extra}))})
        with folder.lock():
            if not refused:
                open_neural_training(folder, "ppo", resume=True)
                continue
            with pytest.raises(InputFileError, match=re.escape(
                    f"extra.iterations = {done + 1} is not allowed: a count, an integer from "
                    f"0 to {done:,}, the episodes done")):
                open_neural_training(folder, "ppo", resume=True)


def test_resume_of_a_complete_run_loads_its_outputs_first(ppo_run, tmp_path, capsys):
    # a truncated weights.npz had been "already complete; nothing to resume", exit 0, where
    # policy refused it; a run.json without a status was trained again, then refused as
    # complete; one without its weights was "a training without its q_table.npz"
    from fluxpilot.cli.main import main

    def resume(folder):
        code = main(["train", "--resume", "--agent", "ppo", "--out", str(folder), "--quiet"])
        return code, capsys.readouterr()

    same = tmp_path / "same"
    shutil.copytree(ppo_run, same)
    code, said = resume(same)
    assert code == 0 and "training is already complete" in said.out, said
    cut = tmp_path / "cut"
    shutil.copytree(ppo_run, cut)
    data = (cut / "weights.npz").read_bytes()
    (cut / "weights.npz").write_bytes(data[:len(data) // 2])
    code, said = resume(cut)
    # (trained from Python, the run records no command to give)
    assert code == 2 and "weights.npz" in said.err and said.err.endswith(
        "(the run.json records the training complete, but its outputs do not load)\n"), said.err
    bare = tmp_path / "bare"
    shutil.copytree(ppo_run, bare)
    info = json.loads((bare / "run.json").read_text())
    del info["status"]
    (bare / "run.json").write_text(json.dumps(info))
    code, said = resume(bare)
    assert code == 0 and "training is already complete" in said.out, said
    (bare / "weights.npz").unlink()
    info["status"] = "complete"
    (bare / "run.json").write_text(json.dumps(info))
    assert resume(bare)[1].err.count("a training without its weights.npz") == 1


def test_a_run_json_whose_agent_is_not_its_configs_says_so(ppo_run, tmp_path, capsys):
    # "invalid dqn configuration (DQNConfig.__init__() got an unexpected keyword argument
    # 'anneal_lr')" had been all a PPO run edited to agent = dqn was told
    from fluxpilot.cli.main import main

    for agent, said in (("dqn", "which a dqn training's has not, and is a ppo training's: "
                                "the run.json's agent (read as 'dqn') does not match it; set "
                                "\"agent\" to 'ppo'"),
                        (None, "which a qlearning training's has not, and is a ppo "
                               "training's: the run.json's agent (read as 'qlearning')")):
        bad = tmp_path / str(agent)
        shutil.copytree(ppo_run, bad)
        info = json.loads((bad / "run.json").read_text())
        info.pop("agent") if agent is None else info.update(agent=agent)
        (bad / "run.json").write_text(json.dumps(info))
        assert main(["policy", str(bad), "--start", "upwind"]) == 2
        err = capsys.readouterr().err
        assert said in err and "its config holds 'anneal_lr'" in err, err


def test_a_stop_while_the_lock_is_awaited_cancels_a_forced_neural_training(
        ppo_run, tmp_path, stop_while_locking, capsys):
    # as for a Q-table: `train --agent ppo --force` had removed the finished weights for a
    # Ctrl-C that came while it waited for the folder's lock
    from fluxpilot.cli.main import main

    out = tmp_path / "ppo"
    shutil.copytree(ppo_run, out)
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    stop_while_locking(signal.SIGINT)
    assert main(["train", "--agent", "ppo", "--reward", "crps", "--out", str(out), "--force",
                 "--episodes", "1024", "--quiet"]) == 130
    assert "fluxpilot train: interrupted before it changed anything" in capsys.readouterr().err
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
