"""Stable-Baselines3 on fluxpilot's environments: its PPO trains on DroneFlux-v0 (one flight,
through SB3's own DummyVecEnv) and on the native vector env (:class:`fluxpilot.env.sb3.SB3VecEnv`)."""

import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

import gymnasium as gym  # noqa: E402

import fluxpilot.env  # noqa: E402,F401 - registers the environments
from fluxpilot.env.sb3 import SB3VecEnv  # noqa: E402


@pytest.fixture(autouse=True)
def _sb3_logs_in_tmp_path(tmp_path, monkeypatch):
    # every learn() makes SB3 a log folder, by default a new SB3-<date> one in /tmp that no
    # one removes; the test's own folder is removed with it
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3-logs"))


def test_the_adapter_resets_finished_flights_at_once_like_sb3_expects():
    env = SB3VecEnv(num_envs=3, reward="crps", seed=0)
    obs = env.reset()
    assert obs.shape == (3, 3) and np.all(obs[:, 2] == 0)
    for t in range(1, 16):
        env.step_async(np.full(3, 4))             # hover
        obs, rewards, dones, infos = env.step_wait()
        assert rewards.shape == (3,) and rewards.dtype == np.float32
        if t < 15:
            assert not dones.any() and np.all(obs[:, 2] == t)
        else:                                      # the 15th move ends every flight
            assert dones.all()
            assert all(info["terminal_observation"][2] == 15 for info in infos)
            assert np.all(obs[:, 2] == 0)          # and the returned observation is a new one
    assert env.action_masks().shape == (3, 5)


def test_the_adapters_infos_are_each_flights_as_a_single_env_gives_them():
    # every info had been {} (the estimate and the truth of a finished flight lost to SB3's
    # callbacks, where a DummyVecEnv of single envs passes them) and reset_infos never set
    env = SB3VecEnv(num_envs=3, reward="crps", seed=0, start=(4, 4))
    env.reset()
    keys = {"action_mask", "flux_geometric_mean", "flux_median", "log_flux_sd", "true_flux"}
    assert [set(i) for i in env.reset_infos] == [keys] * 3
    single = gym.make("fluxpilot/DroneFlux-v0", start=(4, 4)).reset(seed=0)[1]
    assert set(single) == keys
    for t in range(15):
        before = [dict(i) for i in env.reset_infos]
        _, _, dones, infos = env.step(np.full(3, 4))
        assert all(keys <= set(i) for i in infos)
        assert all(isinstance(i["flux_median"], float) and i["action_mask"].shape == (5,)
                   for i in infos)
    assert dones.all()
    # the final step's info is the finished flight's (its truth), reset_infos the new one's
    assert [i["true_flux"] for i in infos] != [i["true_flux"] for i in env.reset_infos]
    assert [i["true_flux"] for i in infos] == [i["true_flux"] for i in before]
    # a fractional action is refused, as the native env refuses it (a cast had truncated
    # 2.7 to move 2)
    with pytest.raises(ValueError, match=r"actions must be ints in 0-4"):
        env.step(np.array([0.9, 2.7, 1.0]))
    env.step(np.array([0.0, 2.0, 1.0]))           # integral floats pass, as SB3 gives them


def test_the_adapter_is_reproducible_by_seed():
    def returns(seed):
        env = SB3VecEnv(num_envs=4, reward="kl", seed=seed)
        env.reset()
        total = np.zeros(4)
        rng = np.random.default_rng(0)
        for _ in range(15):
            env.step_async(rng.integers(0, 5, 4))
            total += env.step_wait()[1]
        return total
    np.testing.assert_array_equal(returns(3), returns(3))
    assert not np.array_equal(returns(3), returns(4))


def test_sb3_ppo_trains_on_the_native_vector_env():
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecMonitor

    env = SB3VecEnv(num_envs=32, reward="crps", seed=0)
    model = PPO("MlpPolicy", env, n_steps=15, batch_size=480, n_epochs=2, learning_rate=3e-3,
                seed=0, device="cpu").learn(32 * 15 * 4)
    assert model.num_timesteps == 32 * 15 * 4
    mean, _ = evaluate_policy(model, VecMonitor(env), n_eval_episodes=32)
    assert np.isfinite(mean) and mean < 0          # -CRPS summed over 15 observations


def test_sb3_ppo_trains_on_the_single_environment_and_the_survey():
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env

    env = gym.make("fluxpilot/DroneFlux-v0")
    check_env(env.unwrapped)
    PPO("MlpPolicy", env, n_steps=30, batch_size=30, n_epochs=1, seed=0,
        device="cpu").learn(60)
    survey = SB3VecEnv(num_envs=4, reward="kl-joint", survey=True, seed=0)
    model = PPO("MultiInputPolicy", survey, n_steps=15, batch_size=60, n_epochs=1, seed=0,
                device="cpu").learn(60)
    action, _ = model.predict(survey.reset(), deterministic=True)
    assert action.shape == (4,)


def test_maskable_ppo_trains_on_the_adapter_and_takes_only_available_moves():
    contrib = pytest.importorskip("sb3_contrib")
    from sb3_contrib.common.maskable.utils import get_action_masks, is_masking_supported

    for survey in (False, True):
        env = SB3VecEnv(num_envs=8, survey=survey, seed=0)     # kl-joint for the survey
        assert is_masking_supported(env)
        model = contrib.MaskablePPO("MultiInputPolicy" if survey else "MlpPolicy", env,
                                    n_steps=15, batch_size=120, n_epochs=1, seed=0,
                                    device="cpu").learn(8 * 15 * 2)
        assert model.num_timesteps == 8 * 15 * 2
        obs = env.reset()
        for _ in range(15):
            masks = get_action_masks(env)
            action, _ = model.predict(obs, action_masks=masks, deterministic=False)
            assert masks[np.arange(8), action].all()
            env.step_async(action)
            obs = env.step_wait()[0]


def test_set_options_apply_to_the_next_reset_only():
    env = SB3VecEnv(num_envs=4, seed=0)
    env.set_options({"start": (0, 0), "flux": 250.0})
    obs = env.reset()
    assert obs[:, :2].tolist() == [[0, 0]] * 4
    np.testing.assert_array_equal(env.venv._state.true_flux, 250.0)
    obs = env.reset()                       # options are for one reset, as SB3's VecEnv says
    assert not np.all(env.venv._state.true_flux == 250.0)


def test_sb3_builds_the_environment_from_its_id():
    # SB3 asks an id for render_mode="rgb_array" and falls back on a TypeError only
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    assert make_vec_env("fluxpilot/DroneFlux-v0", n_envs=2, seed=0).num_envs == 2
    PPO("MlpPolicy", "fluxpilot/DroneFlux-v0", n_steps=30, batch_size=30, n_epochs=1,
        seed=0, device="cpu").learn(30)


def test_per_flight_options_apply_to_their_own_flights():
    # the first flight's options had been applied to every flight
    env = SB3VecEnv(num_envs=3, seed=0)
    env.set_options([{"start": (0, 0), "flux": 50.0}, {"start": (9, 9), "flux": 100.0},
                     {"start": (0, 0), "flux": 50.0}])
    obs = env.reset()
    assert obs[:, :2].tolist() == [[0, 0], [9, 9], [0, 0]]
    np.testing.assert_array_equal(env.venv._state.true_flux, [50.0, 100.0, 50.0])
    assert env.action_masks()[1].tolist() == [False, True, False, True, True]


def test_the_adapters_attributes_and_methods_follow_sb3s_per_env_contract():
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = SB3VecEnv(num_envs=3, seed=0)
    dummy = DummyVecEnv([lambda: gym.make("fluxpilot/DroneFlux-v0")] * 3)
    for name in ("observation_space", "action_space"):     # one flight's, not the batch's
        assert env.get_attr(name, indices=[0, 2]) == dummy.get_attr(name, indices=[0, 2])
    env.reset()
    for _ in range(3):
        env.step_async(np.array([0, 2, 4]))
        env.step_wait()
    out = env.env_method("reset", indices=[1])     # flight 1 only, its mask with it
    assert env.venv._state.t.tolist() == [3, 0, 3] and len(out) == 1
    obs, info = out[0]
    assert obs[2] == 0 and info["action_mask"].tolist() == env.action_masks()[1].astype(
        int).tolist()
    with pytest.raises(ValueError, match="one batch of all 3 flights"):
        env.set_attr("x", 1, indices=[0])
    with pytest.raises(ValueError, match="one batch of all 3 flights"):
        env.env_method("close", indices=0)
    env.set_attr("x", 1)
    assert env.get_attr("x") == [1, 1, 1]


def test_without_stable_baselines3_the_adapter_says_how_to_install_it(monkeypatch):
    # it had been a bare ModuleNotFoundError, unlike the other optional extras
    import importlib
    import sys

    monkeypatch.setitem(sys.modules, "stable_baselines3.common.vec_env.base_vec_env", None)
    monkeypatch.delitem(sys.modules, "fluxpilot.env.sb3")
    with pytest.raises(ImportError, match=r"pip install 'fluxpilot\[deep\]'"):
        importlib.import_module("fluxpilot.env.sb3")


def test_a_dependency_of_stable_baselines3_that_fails_is_named_not_sb3():
    # SB3 is installed but torch cannot be imported: the hint had said SB3 was missing
    import subprocess
    import sys

    code = "import sys; sys.modules['torch'] = None; import fluxpilot.env.sb3"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode != 0 and "torch" in out.stderr.splitlines()[-1]
    assert "fluxpilot[deep]" not in out.stderr.splitlines()[-1]


def test_sb3_actions_that_are_booleans_or_too_few_are_refused():
    # astype(int64) had read booleans as moves 0 and 1; three actions for four envs failed
    # in numpy's reshape
    env = SB3VecEnv(num_envs=4)
    env.reset()
    with pytest.raises(ValueError, match="actions must be ints in 0-4"):
        env.step_async(np.array([True, False, True, False]))
    with pytest.raises(ValueError, match=r"actions must be one per environment \(4\), got 3"):
        env.step_async(np.full(3, 4))
    with pytest.raises(ValueError, match=r"one per environment \(4\), got 4 shaped \(2, 2\)"):
        env.step_async(np.full((2, 2), 4))
    env.step_async(np.full(4, 4))
    assert env.step_wait()[0].shape[0] == 4
