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

try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError as exc:    # one line that says how, as the other optional extras do
    if not (exc.name or "").startswith("stable_baselines3"):
        raise                 # installed, but something it needs failed: say that instead
    raise ImportError("fluxpilot.env.sb3 needs Stable-Baselines3, which is not installed: "
                      "pip install 'fluxpilot[deep]' (or pip install stable-baselines3)") from exc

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
        ``survey=True`` where the source is at an unknown cell (as the Gymnasium
        environments).
    start, flux
        Fixed start cell / true flux, as for the Gymnasium environments (default drawn).
    survey : bool
        The survey view (``DroneSurvey-v0``'s Dict observation) instead of ``DroneFlux-v0``'s.
    seed : int, optional
        Seed of the first reset (the generator then runs on).

    ``set_options({"start": ..., "flux": ...})`` applies to the next ``reset()``, as SB3's
    ``VecEnv`` promises; a list of one dict per flight too: the batch is reset with the
    first flight's options, and the flights whose options differ are reset again with
    theirs. The native env is one batch, not ``num_envs`` envs: ``get_attr`` gives its
    attribute once per index (``observation_space`` and ``action_space``: one flight's),
    ``env_method("reset", indices=...)`` resets those flights (their observation and info
    each, as a Gymnasium env's ``reset`` answers), and
    any other method, and ``set_attr``, act once on the whole batch, so they are refused
    for some of its flights only.
    """

    def __init__(self, num_envs: int = 16, scenario=None, reward: str | None = None,
                 start=None, flux=None, *, survey: bool = False, seed: int | None = None):
        cls = DroneSurveyVectorEnv if survey else DroneFluxVectorEnv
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
        options = [dict(o or {}) for o in self._options]
        # the native env resets its flights as one batch, with the first flight's options;
        # flights given other options are reset again with theirs (the generator runs on)
        obs, info = self.venv.reset(seed=seed, options=options[0])
        groups: dict[str, list[int]] = {}
        for i, o in enumerate(options):
            if _key(o) != _key(options[0]):
                groups.setdefault(_key(o), []).append(i)
        for members in groups.values():
            mask = np.zeros(self.num_envs, dtype=bool)
            mask[members] = True
            obs, info = self.venv.reset(options={**options[members[0]], "reset_mask": mask})
        self._reset_seeds()
        self._reset_options()
        self._mask = info["action_mask"].astype(bool)
        self.reset_infos = _info_rows(info)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions)
        if (a.dtype.kind == "f" and np.any(a != np.round(a))) or a.dtype.kind not in "iuf":
            # a cast would truncate them (2.7 became move 2) or read booleans as moves 0
            # and 1; the native vector env refuses them
            raise ValueError(f"actions must be ints in 0-4 (the action space), got "
                             f"{a.reshape(-1)[:8].tolist()}")
        n = self.num_envs
        if a.shape not in ((n,), (n, 1)) and not (n == 1 and a.ndim == 0):
            # a (2, 2) array for 4 flights had been flown flattened
            raise ValueError(f"actions must be one per environment ({n}), got {a.size} "
                             f"shaped {a.shape}")
        self._actions = a.astype(np.int64).reshape(self.num_envs)

    def step_wait(self):
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        # each flight's info as a single env's (the finished flights' final values: the
        # estimate, the truth), as SB3's callbacks and Monitor read them
        infos = _info_rows(info)
        if dones.any():
            done = np.flatnonzero(dones)
            for i in done:
                infos[i]["terminal_observation"] = _row(obs, i)
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            obs, info = self.venv.reset(options={"reset_mask": dones})   # SB3: reset at once
            for i, row in zip(done, _info_rows(info, done)):
                self.reset_infos[i] = row
        self._mask = info["action_mask"].astype(bool)
        return obs, rewards.astype(np.float32), dones, infos

    def action_masks(self) -> np.ndarray:
        """Available moves of every flight now, shape (num_envs, 5) bool."""
        return self._mask.copy()

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        # action_masks is ours, not the native env's: sb3-contrib's MaskablePPO asks
        # has_attr("action_masks") before it masks; the spaces are one flight's, as each
        # of a DummyVecEnv's envs has them
        if attr_name in ("render_mode", "action_masks"):
            value = getattr(self, attr_name)
        else:
            value = getattr(self.venv, _SINGLE.get(attr_name, attr_name))
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        self._whole_batch("set_attr", attr_name, indices)
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        which = list(self._get_indices(indices))
        if method_name == "action_masks":
            return list(self.action_masks()[which])
        if method_name == "reset":
            if method_args or method_kwargs:
                raise ValueError("env_method('reset') takes no arguments here: set the next "
                                 "reset's options with set_options")
            mask = np.zeros(self.num_envs, dtype=bool)
            mask[which] = True
            obs, info = self.venv.reset(options={"reset_mask": mask})
            self._mask = info["action_mask"].astype(bool)
            # as a DummyVecEnv's envs answer reset(): (observation, info) of each flight
            return [(_row(obs, i), {k: v[i] for k, v in info.items()}) for i in which]
        self._whole_batch("env_method", method_name, indices)
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in which]

    def _whole_batch(self, what: str, name: str, indices) -> None:
        """Refuse ``what`` on some flights only: the native env is one batch."""
        if sorted(set(self._get_indices(indices))) != list(range(self.num_envs)):
            raise ValueError(f"{what}({name!r}) acts on the native env, one batch of all "
                             f"{self.num_envs} flights, so it cannot be given to some "
                             "flights only: leave indices out")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


_SINGLE = {"observation_space": "single_observation_space",
           "action_space": "single_action_space"}
"""SB3's per-env attribute -> the native vector env's name for one flight's."""


def _key(options: dict) -> str:
    """``options`` as a comparable text (their values may be tuples, lists or arrays)."""
    return repr(sorted((k, np.asarray(v).tolist() if not isinstance(v, str) else v)
                       for k, v in options.items()))


def _info_rows(info: dict, flights=None) -> list[dict[str, Any]]:
    """The native env's batched ``info`` as one dict per flight of ``flights`` (default all):
    the values a single env's info holds (an action mask row, floats). The rows' masks are
    views of the step's own mask array, which the env makes anew each step: no copy (the
    rows cost about a tenth of the native step at 1024 flights)."""
    keys = list(info)
    cols = [list(v) if v.ndim > 1 else v.tolist() for v in info.values()]
    if flights is None:
        return [dict(zip(keys, row)) for row in zip(*cols)]
    return [dict(zip(keys, [c[i] for c in cols])) for i in flights]


def _row(obs, i: int):
    """Flight ``i`` of a batched observation (an array or a dict of arrays)."""
    if isinstance(obs, dict):
        return {k: v[i].copy() for k, v in obs.items()}
    return obs[i].copy()
