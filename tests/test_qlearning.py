"""Tabular Q-learning: the textbook algorithm at batch 1, determinism, resume, learning."""

import math

import numpy as np
import pytest

from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.model.grid import available_actions
from fluxpilot.agents.qlearning import (QLearningConfig, TrainingInterrupted, epsilon_at, greedy_action,
                                 greedy_path, new_q_table, train)
from fluxpilot.config.scenario import PAPER


def test_epsilon_schedule():
    cfg = QLearningConfig(epsilon_decay=0.9)
    np.testing.assert_allclose(epsilon_at([0, 1, 2], cfg), [1.0, 0.9, 0.81])
    assert epsilon_at(10_000, cfg) == 0.01
    # default: epsilon 0.1 at the last episode, whatever the number of episodes
    assert epsilon_at(1_500_000 - 1, QLearningConfig()) == pytest.approx(0.1, rel=1e-9)
    assert epsilon_at(999, QLearningConfig(episodes=1000)) == pytest.approx(0.1, rel=1e-9)
    assert QLearningConfig().epsilon_decay == pytest.approx(0.9999984649, abs=1e-10)


@pytest.mark.parametrize("key, value", [("episodes", 10**30), ("episodes", 0),
                                        ("episodes", 2.5), ("batch", True), ("batch", 0)])
def test_counts_are_whole_numbers_in_range(key, value):
    # checked before the default decay is computed from them (10**30 overflowed a float)
    with pytest.raises(ValueError, match=f"`{key}` must be an integer from 1 to"):
        QLearningConfig(**{key: value})


def test_q_table_marks_moves_off_the_grid():
    q = new_q_table(10, 10, 16)
    assert q.shape == (10, 10, 16, 5)
    assert np.isnan(q[0, 0, :, 1]).all() and np.isnan(q[0, 0, :, 3]).all()
    assert not np.isnan(q[0, 0, :, [0, 2, 4]]).any()
    assert np.isnan(q).sum() == 4 * 10 * 16


def test_greedy_ties_go_to_the_lowest_available_index():
    q = new_q_table(10, 10, 16)
    assert greedy_action(q, 0, 0, 0)[0] == 0
    assert greedy_action(q, 9, 9, 0)[0] == 1
    q[5, 5, 3, :] = [1.0, 2.0, 2.0, 0.0, 2.0]
    assert greedy_action(q, 5, 5, 3)[0] == 1
    q[9, 5, 3, :] = [np.nan, 1.0, 5.0, 5.0, 9.0]
    q[9, 5, 3, 0] = 100.0  # an unavailable action is never greedy, whatever its value
    assert greedy_action(q, 9, 5, 3)[0] == 4


def _reference_sequential(config, episodes):
    """Watkins' Q-learning written plainly, one flight at a time, with the same randomness."""
    dyn = SamplingDynamics(PAPER, config.reward)
    rng = np.random.default_rng(config.seed)
    q = new_q_table(10, 10, 16)
    for episode in range(episodes):
        eps = max(config.epsilon_min, config.epsilon_start * math.exp(
            episode * math.log(config.epsilon_decay)))
        st = dyn.reset(1, rng)
        for t in range(15):
            x, y = int(st.x[0]), int(st.y[0])
            u = rng.random((2, 1))
            avail = [a for a in range(5) if available_actions(x, y, 10, 10)[a]]
            if u[0, 0] < eps:
                a = avail[int(u[1, 0] * len(avail))]
            else:
                a = max(avail, key=lambda b: (q[x, y, t, b], -b))
            r = float(dyn.step(st, np.array([a]), rng)[0])
            x2, y2 = int(st.x[0]), int(st.y[0])
            target = r
            if t + 1 < 15:
                target += config.gamma * max(q[x2, y2, t + 1, b] for b in range(5)
                                             if available_actions(x2, y2, 10, 10)[b])
            q[x, y, t, a] += config.learning_rate * (target - q[x, y, t, a])
    return q


@pytest.mark.parametrize("reward", ["crps", "kl"])
def test_batch_one_is_exactly_sequential_q_learning(reward):
    cfg = QLearningConfig(reward=reward, episodes=60, batch=1, epsilon_decay=0.95, seed=4)
    got = train(PAPER, cfg).q
    ref = _reference_sequential(cfg, 60)
    np.testing.assert_array_equal(got, ref)


def test_same_seed_same_table_bit_for_bit():
    cfg = QLearningConfig(reward="entropy", episodes=3000, batch=256, epsilon_decay=0.999)
    a = train(PAPER, cfg)
    b = train(PAPER, cfg)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.returns, b.returns)
    c = train(PAPER, QLearningConfig(reward="entropy", episodes=3000, batch=256,
                                     epsilon_decay=0.999, seed=1))
    assert not np.array_equal(np.nan_to_num(a.q), np.nan_to_num(c.q))
    assert a.returns.dtype == np.float64 and a.returns.shape == (3000,)
    assert not np.all(a.returns == np.round(a.returns))  # float returns, not truncated


def test_checkpoint_resume_equals_an_uninterrupted_run():
    cfg = QLearningConfig(reward="kl", episodes=2500, batch=250, epsilon_decay=0.998, seed=9)
    full = train(PAPER, cfg)
    saved = []
    train(PAPER, cfg, checkpoint=saved.append, checkpoint_every=1000)
    assert [s.episodes_done for s in saved] == [1000, 2000]
    resumed = train(PAPER, cfg, saved[0])
    np.testing.assert_array_equal(resumed.q, full.q)
    np.testing.assert_array_equal(resumed.returns, full.returns)


def test_interrupt_rolls_back_to_the_last_complete_batch():
    cfg = QLearningConfig(reward="kl", episodes=2000, batch=200, epsilon_decay=0.998, seed=2)
    calls = []

    def progress(done, eps, recent):
        calls.append(done)
        if done == 600:
            raise KeyboardInterrupt

    with pytest.raises(TrainingInterrupted) as info:
        train(PAPER, cfg, progress=progress)
    st = info.value.state
    # the interrupt came after batch 3 had completed: the state includes it
    assert st.episodes_done == 600 and st.returns.shape == (600,)
    resumed = train(PAPER, cfg, st)
    np.testing.assert_array_equal(resumed.q, train(PAPER, cfg).q)


def test_learning_happens_greedy_path_reaches_the_hotspot_and_hovers():
    # a short run (about 7 s): 200k episodes, exploration decaying to 0.01 by the end
    # (this passes for seeds 0-4; full trainings are measured in benchmarks/)
    cfg = QLearningConfig(reward="kl", episodes=200_000, batch=512,
                          epsilon_decay=0.01 ** (1 / 200_000), seed=0)
    st = train(PAPER, cfg)
    cells, actions = greedy_path(st.q, PAPER.starts["upwind"])
    assert cells[4] == (2, 7)                 # the shortest path: 4 moves
    assert cells[4:].count((2, 7)) >= 10      # and it samples there (12 observations left)
    assert cells[4:9] == [(2, 7)] * 5         # hovering at first
    # the learning curve rises: late episodes earn more than early ones
    assert st.returns[-10_000:].mean() > st.returns[:10_000].mean()


@pytest.mark.parametrize("start", [0.0, 0.05, 0.1])
def test_a_start_at_or_below_the_default_final_epsilon_does_not_decay(start):
    # a start of 0 had divided by zero (a traceback from a sweep's --dry-run), one of 0.05
    # been refused for an `epsilon_decay` of 1.0035 the user never set
    cfg = QLearningConfig(episodes=1000, epsilon_start=start, epsilon_min=0.0)
    assert cfg.epsilon_decay == 1.0 and not cfg.budget_schedule
    np.testing.assert_allclose(epsilon_at([0, 999], cfg), [start, start])
    assert QLearningConfig(episodes=1000).budget_schedule
    assert not QLearningConfig(episodes=1000, epsilon_decay=0.999).budget_schedule


def test_the_default_configuration_is_the_conventions():
    # conventions.md, Q-learning: gamma = 1, learning rate 0.1, epsilon from 1 down (floor
    # 0.01), 1.5 million episodes; no test had pinned learning_rate or gamma, and every
    # rl-* row of `reproduce` trains with these defaults
    cfg = QLearningConfig()
    assert (cfg.learning_rate, cfg.gamma, cfg.epsilon_start, cfg.epsilon_min, cfg.episodes) \
        == (0.1, 1.0, 1.0, 0.01, 1_500_000)
    # the observation error variance R = s_obs^2 = 30^2 / 12 = 75 ppm^2
    assert SamplingDynamics(PAPER, reward=None).obs_var == pytest.approx(75.0, rel=1e-12)


def test_a_q_table_policy_refuses_a_table_without_five_moves():
    # the compiled greedy pass reads (x, y, t, action) without bounds checks: a table of
    # three actions had been read into the next time step's entries
    from fluxpilot.agents.qlearning import QTablePolicy

    for shape in ((10, 10, 16, 3), (10, 10, 16), (10, 10, 0, 5)):
        with pytest.raises(ValueError, match=r"`q` must be shaped \(nx, ny, T, 5\)"):
            QTablePolicy(np.zeros(shape))
