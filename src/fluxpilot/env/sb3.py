"""Stable-Baselines3 on fluxpilot's environments: a ``VecEnv`` over the native vector env.

SB3's algorithms take a :class:`stable_baselines3.common.vec_env.VecEnv`. A single
``fluxpilot/DroneFlux-v0`` (or ``DroneSurvey-v0``) works as it is (SB3 wraps it in a
``DummyVecEnv``, one Python call per flight per step); :class:`SB3VecEnv` instead gives SB3
the native batched vector env (:class:`~fluxpilot.env.gym.DroneFluxVectorEnv`), so that all
flights step as one array. It converts the two autoreset conventions: Gymnasium's vector env
resets a finished flight at the *next* step, SB3 expects it reset in the same step, with the
last observation in ``infos[i]["terminal_observation"]``. ``action_masks()`` gives the moves
available to every flight (for sb3-contrib's ``MaskablePPO``); plain PPO may choose an
unavailable move, which leaves the drone where it is.

Example (also in the README)::

    from stable_baselines3 import PPO
    from fluxpilot.env.sb3 import SB3VecEnv

    env = SB3VecEnv(num_envs=64, reward="crps", seed=0)     # the paper's world
    model = PPO("MlpPolicy", env, n_steps=15, batch_size=960, seed=0).learn(100_000)

Stable-Baselines3 is an optional dependency (the ``deep`` extra); this module imports it and
nothing else in fluxpilot imports this module.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from fluxpilot.env.gym import DroneFluxVectorEnv, DroneSurveyVectorEnv

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """``num_envs`` flights of the native vector env as one Stable-Baselines3 ``VecEnv``.

    Parameters
    ----------
    num_envs : int
        Flights stepping together.
    scenario : Scenario, str or None
        As for the Gymnasium environments (default: the paper's; with ``survey=True`` the
        built-in survey).
    reward : str, optional
        Reward by name; default ``crps`` (the paper's world), ``kl-joint`` with
        ``survey=True`` (as the Gymnasium environments).
    start, flux
        Fixed start cell / true flux, as for the Gymnasium environments (default drawn).
    survey : bool
        The survey view (``DroneSurvey-v0``'s Dict observation) instead of ``DroneFlux-v0``'s.
    seed : int, optional
        Seed of the first reset (the generator then runs on).

    ``set_options({"start": ..., "flux": ...})`` applies to the next ``reset()``, as SB3's
    ``VecEnv`` promises.
    """

    def __init__(self, num_envs: int = 16, scenario=None, reward: str | None = None,
                 start=None, flux=None, *, survey: bool = False, seed: int | None = None):
        cls = DroneSurveyVectorEnv if survey else DroneFluxVectorEnv
        if reward is None:
            reward = "kl-joint" if survey else "crps"
        self.venv = cls(num_envs, scenario=scenario, reward=reward, start=start, flux=flux)
        self.render_mode = None
        super().__init__(int(num_envs), self.venv.single_observation_space,
                         self.venv.single_action_space)
        self._first_seed = seed
        self._actions: np.ndarray | None = None
        self._mask = np.ones((self.num_envs, 5), dtype=bool)

    # -- the VecEnv protocol ---------------------------------------------------------------
    def reset(self):
        seed = self._seeds[0] if self._seeds[0] is not None else self._first_seed
        self._first_seed = None
        # one set of options for all flights: the native env resets them as one batch
        obs, info = self.venv.reset(seed=seed, options=dict(self._options[0] or {}))
        self._reset_seeds()
        self._reset_options()
        self._mask = info["action_mask"].astype(bool)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)

    def step_wait(self):
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = _row(obs, i)
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            obs, info = self.venv.reset(options={"reset_mask": dones})   # SB3: reset at once
        self._mask = info["action_mask"].astype(bool)
        return obs, rewards.astype(np.float32), dones, infos

    def action_masks(self) -> np.ndarray:
        """Available moves of every flight now, shape (num_envs, 5) bool."""
        return self._mask.copy()

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        # action_masks is ours, not the native env's: sb3-contrib's MaskablePPO asks
        # has_attr("action_masks") before it masks
        return [getattr(self, attr_name) if attr_name in ("render_mode", "action_masks")
                else getattr(self.venv, attr_name)
                for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        if method_name == "action_masks":
            return list(self.action_masks()[list(self._get_indices(indices))])
        return [getattr(self.venv, method_name)(*method_args, **method_kwargs)
                for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


def _row(obs, i: int):
    """Flight ``i`` of a batched observation (an array or a dict of arrays)."""
    if isinstance(obs, dict):
        return {k: v[i].copy() for k, v in obs.items()}
    return obs[i].copy()
