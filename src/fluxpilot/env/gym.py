"""Gymnasium views of the sampling dynamics: ``fluxpilot/DroneFlux-v0`` and its vector env.

:class:`DroneFluxEnv` (one flight, ``gymnasium.Env``) and :class:`DroneFluxVectorEnv`
(``num_envs`` flights, ``gymnasium.vector.VectorEnv``) are thin views of the same batched
:class:`~fluxpilot.env.dynamics.SamplingDynamics`; neither writes the dynamics again.
Registered under ``fluxpilot/DroneFlux-v0`` (and ``fluxpilot/DroneSurvey-v0``) on
``import fluxpilot.env``; ``gymnasium.make_vec("fluxpilot/DroneFlux-v0", num_envs=N)`` then
returns the native batched :class:`DroneFluxVectorEnv`.

Every ``info`` holds (one value per flight in the vector envs): ``action_mask`` (int8, the
five moves, 1 = allowed), ``flux_geometric_mean`` (mg m^-2 s^-1, exp of the belief's mean
ln flux), ``log_flux_sd`` (the belief's sd of ln flux) and ``true_flux`` (mg m^-2 s^-1);
where the source is known (an ES-MDA ensemble: ``DroneFlux-v0``) also ``flux_median``, the
ensemble's lognormal fit's median (the same number). The flux marginal of a source at an
unknown cell (``DroneSurvey-v0``), a mixture over the candidate cells, has no cheap median:
``fluxpilot.inference.location.flux_quantiles`` gives it.
"""

from __future__ import annotations

import os
import warnings

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from fluxpilot.config.scenario import Scenario
from fluxpilot.errors import ContractError, FluxpilotWarning
from fluxpilot.config.toml import load_scenario
from fluxpilot.env.dynamics import Flights, SamplingDynamics, start_cell
from fluxpilot.inference.esmda import TAIL_SDS

__all__ = ["DroneFluxEnv", "DroneFluxVectorEnv", "DroneSurveyEnv", "DroneSurveyVectorEnv",
           "RenderModeError", "register_envs"]

ENV_ID = "fluxpilot/DroneFlux-v0"
RESET_OPTIONS = ("start", "flux", "source")
"""The keys ``reset(options=...)`` takes: a start (name or cell), a true flux (a number, one
per flight, or ``"prior"``), a true source cell (x, y) of an unknown-location world (one,
or one per flight); the vector envs also take ``reset_mask``. Any other key is refused."""
SURVEY_ENV_ID = "fluxpilot/DroneSurvey-v0"


def register_envs() -> None:
    """Register fluxpilot's environments with Gymnasium (idempotent; ``import fluxpilot.env``
    calls it). Only the entry-point strings are registered, so nothing heavy is imported
    until ``make()``."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="fluxpilot.env.gym:DroneFluxEnv",
                     vector_entry_point="fluxpilot.env.gym:DroneFluxVectorEnv")
    if SURVEY_ENV_ID not in gym.registry:
        gym.register(id=SURVEY_ENV_ID, entry_point="fluxpilot.env.gym:DroneSurveyEnv",
                     vector_entry_point="fluxpilot.env.gym:DroneSurveyVectorEnv")


def _scenario_arg(scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    return load_scenario(scenario)


def _start_arg(scenario: Scenario, start):
    """A start's name or cell ``(x, y)`` as its cell (:func:`start_cell`), None as None."""
    return None if start is None else start_cell(scenario, start)


class RenderModeError(ValueError, TypeError):
    """A ``render_mode`` other than None. Also a ``TypeError``, so that callers that ask
    for a render mode in case the environment has one, and fall back without it on a
    ``TypeError`` (Stable-Baselines3's ``make_vec_env`` and its algorithms given an env id
    ask for ``"rgb_array"``), build the environment without."""


def _render_arg(render_mode):
    if render_mode is not None:
        raise RenderModeError(f"`render_mode` = {render_mode!r} is not available: these "
                         "environments draw nothing (metadata['render_modes'] is empty; "
                         "fluxpilot's figures are made by the `fluxpilot` commands)")


def _flux_arg(flux):
    """``flux=`` checked: None, ``"prior"``, or finite numbers > 0 (mg m^-2 s^-1; one, or
    one per flight, whose count the dynamics check)."""
    if flux is None or (isinstance(flux, str) and flux == "prior"):
        return flux
    if isinstance(flux, (str, bytes, bool, np.bool_)) or np.asarray(flux).dtype.kind in "bUSO":
        # True had flown a flux of 1, "250" been read as 250
        raise ValueError(f"`flux` must be a number > 0 (mg m^-2 s^-1) or one per flight, "
                         f"\"prior\" or None, got {flux!r}")
    try:
        v = np.asarray(flux, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"`flux` must be a number > 0 (mg m^-2 s^-1) or one per flight, "
                         f"\"prior\" or None, got {flux!r}") from None
    ok = np.isfinite(v) & (v > 0)
    if v.size == 0 or not ok.all():    # the dynamics' words, before any reset
        raise ValueError(f"`flux` = {float(v[~ok][0]) if v.size else flux!r} is not allowed: "
                         "a true flux is a finite number > 0 (mg m^-2 s^-1)")
    return float(v) if v.ndim == 0 else v


def _callers_level() -> int:
    """The ``stacklevel`` of a warning from the caller of this function's caller that names
    the first frame outside fluxpilot, gymnasium and Stable-Baselines3: the user's line,
    whether the env was built directly, by ``gym.make``, by ``SB3VecEnv`` or by SB3's
    ``make_vec_env`` (a fixed level had named fluxpilot's or gymnasium's own line there)."""
    import sys

    ours = tuple(os.path.dirname(os.path.abspath(m.__file__)) for m in (
        sys.modules["fluxpilot"], gym, sys.modules.get("stable_baselines3")) if m is not None)
    frame, level = sys._getframe(2), 2
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(ours):
        frame, level = frame.f_back, level + 1
    return level


def _warn_tail(dyn: SamplingDynamics, flux) -> None:
    """Warn where an ensemble is asked to follow a truth far in the prior's tail."""
    if flux is None or isinstance(flux, str) or dyn.exact_belief \
            or dyn.scenario.assimilation.step_limit > 0:
        return
    p = dyn.scenario.prior
    every = p.sds(np.ravel(flux))
    i = int(np.argmax(np.abs(every)))
    far, sds = float(np.ravel(flux)[i]), float(every[i])
    if abs(sds) > TAIL_SDS:
        warnings.warn(f"flux = {far:g} lies {abs(sds):.1f} prior sds "
                      f"{'above' if sds > 0 else 'below'} the prior median ({p.median:g}), "
                      "where ES-MDA's linear updates fail: rewards and beliefs stop meaning "
                      "anything (under the paper's prior a mean CRPS of 4,233 at 2,000 from "
                      "upwind, inf kl rewards from 1e4)"
                      + ("; assimilation.step_limit = 3 in the scenario restricts the steps"
                         if sds > 0 else ""), FluxpilotWarning, stacklevel=_callers_level())


def _checked(dyn: SamplingDynamics, state: Flights, r):
    """The step's rewards; a :class:`ContractError` where a registered reward was not finite
    for finite beliefs, a ``FloatingPointError`` where they overflowed (a diverged
    ensemble)."""
    if r is not None and not np.all(np.isfinite(r)):
        bad = ~np.isfinite(r)
        if dyn.reward.at_fault(state.mean[bad], state.sd[bad]):
            # the user's code is at fault, as for a reward of the wrong shape
            raise ContractError(
                f"the reward {dyn.reward.name!r} is not finite (nan or inf) for "
                f"{int(bad.sum())} of {r.size} flights, whose beliefs are finite: a reward "
                "must return finite numbers")
        raise FloatingPointError(
            f"the reward of {int(bad.sum())} of {r.size} flights is not finite (true flux "
            f"{float(state.true_flux[np.flatnonzero(bad)[0]]):g}): the ensemble diverged far in "
            "the prior's tail; bring the flux nearer the prior, or set "
            "assimilation.step_limit = 3 in the scenario")
    return r


def _info(dyn: SamplingDynamics, state: Flights) -> dict:
    """The step's info (module notes): the mask, the belief's centre and spread, the truth."""
    info = {"action_mask": dyn.action_mask(state).astype(np.int8),
            "flux_geometric_mean": np.exp(state.mean), "log_flux_sd": state.sd.copy(),
            "true_flux": state.true_flux.copy()}
    if dyn.scenario.source.known:
        # an ES-MDA ensemble's lognormal fit: its median is exp(mean ln flux); the flux
        # marginal of a source at an unknown cell is a mixture over the cells, whose median
        # is another number
        info["flux_median"] = info["flux_geometric_mean"].copy()
    return info


def _first(batch):
    """Flight 0 of a batched observation (an array or a dict of arrays)."""
    if isinstance(batch, dict):
        return {k: v[0] for k, v in batch.items()}
    return batch[0]


class _FlightsView:
    """What the Gymnasium views share: the dynamics, the configured start and flux, and the
    observation of a batch (the paper's ``(x, y, t)``; the survey's is a dict)."""

    default_scenario = None
    default_reward = "crps"

    def _default_reward(self) -> str:
        """The reward ``reward=None`` names: the view's, or the paper's ``crps`` where the
        scenario's source is known (the survey's scores a posterior over cells)."""
        return self.default_reward if not self.scenario.source.known else "crps"

    def _configure(self, scenario, reward: str | None, start,
                   flux) -> tuple[spaces.Space, spaces.Space]:
        self.scenario = _scenario_arg(self.default_scenario if scenario is None else scenario)
        # None is the view's default, never "no reward": the dynamics read None as a batch
        # stepped without one (evaluation), which a learner would see as a reward of 0
        self.dynamics = SamplingDynamics(self.scenario,
                                         self._default_reward() if reward is None else reward)
        self._start = _start_arg(self.scenario, start)
        self._flux = _flux_arg(flux)
        _warn_tail(self.dynamics, self._flux)
        drawn = self.scenario.drawn_per_flight
        if drawn and not isinstance(self, _SurveyView):
            # an agent would learn one path for every flight, scored in worlds it cannot see
            warnings.warn(f"the scenario draws each flight's {drawn}, which DroneFlux-v0's "
                          "observation (x, y, t) does not show: fluxpilot/DroneSurvey-v0 "
                          "(SB3VecEnv(survey=True)) observes the weather and the belief",
                          FluxpilotWarning, stacklevel=_callers_level())
        self.render_mode = None
        self._state: Flights | None = None
        return spaces.Discrete(5), self._single_space()

    def render(self) -> None:
        """Nothing: these views draw nothing (``render_mode`` None only), and by Gymnasium's
        convention a ``render()`` under None renders nothing (it had raised
        ``NotImplementedError`` to code that calls it every episode)."""
        return None

    def _single_space(self) -> spaces.Space:
        d = self.dynamics
        return spaces.MultiDiscrete([d.nx, d.ny, d.horizon])

    def _check_options(self, options: dict) -> None:
        """Refuse a ``reset`` option that is not one of :data:`RESET_OPTIONS`, or a source
        where the scenario's is known (``reset_mask`` is the vector envs' own, taken out
        before)."""
        unknown = sorted(set(options) - set(RESET_OPTIONS), key=str)
        if unknown:
            raise ValueError(f"reset option {unknown[0]!r} is not known: the options are "
                             + ", ".join(f"{k!r}" for k in RESET_OPTIONS)
                             + (", 'reset_mask'" if isinstance(self, VectorEnv) else ""))
        if options.get("source") is not None and not self.dynamics.exact_belief:
            raise ValueError("reset option 'source' is for a source at an unknown cell "
                             "(DroneSurvey-v0 on a scenario with source.location = "
                             "\"unknown\"); this scenario's source is known")

    def _new_flights(self, n: int, options: dict, mask: np.ndarray | None = None) -> Flights:
        """``n`` new flights; ``mask``: (num_envs,) bool, the flights of the batch they
        replace, whose own entries a per-flight ``flux`` or ``source`` (one per flight of the
        batch) gives them; the caller has checked ``options`` (:meth:`_check_options`)."""
        start = _start_arg(self.scenario, options["start"]) if "start" in options else self._start
        source = options.get("source")
        if source is not None:
            source = np.asarray(source)
            if mask is not None and source.ndim == 2 and source.shape == (mask.size, 2):
                source = source[mask]
            elif mask is not None and source.ndim == 2 and source.shape != (n, 2):
                raise ValueError(f"`source` must be a cell (x, y) or one per flight of the "
                                 f"batch, shaped ({mask.size}, 2); got shape {source.shape}")
        if "flux" in options:
            flux = _flux_arg(options["flux"])
            _warn_tail(self.dynamics, flux)
        else:
            flux = self._flux
        if isinstance(flux, str) and flux == "prior":
            p = self.scenario.prior
            flux = np.exp(p.log_mean + p.log_sd * self.np_random.standard_normal(n))
        elif flux is not None and mask is not None and np.ndim(flux) == 1 \
                and np.shape(flux)[0] == mask.size:
            flux = np.asarray(flux, dtype=float)[mask]
        return self.dynamics.reset(n, self.np_random, start=start, flux=flux, source=source)

    def _obs(self) -> np.ndarray:
        s = self._state
        return np.stack([s.x, s.y, s.t], axis=-1).astype(np.int64)


class DroneFluxEnv(_FlightsView, gym.Env):
    """A drone samples a CO2 plume to estimate the source flux (one flight).

    ## Description
    Each flight takes ``observations`` (16) noisy concentration observations: the first at the
    start cell, then one after each move. Every observation is assimilated into a lognormal
    flux belief by ES-MDA; the reward scores the belief after each move.

    ## Action Space
    ``Discrete(5)``: 0 move +x, 1 move -x, 2 move +y, 3 move -y, 4 hover. Moves off the grid
    are not available; ``info["action_mask"]`` marks the available ones (1). A masked action
    leaves the drone where it is.

    ## Observation Space
    ``MultiDiscrete([nx, ny, observations])``:

    | index | meaning | range |
    |---|---|---|
    | 0 | cell x | 0 .. nx-1 |
    | 1 | cell y | 0 .. ny-1 |
    | 2 | t, observations taken minus one | 0 .. observations-1 |

    ## Rewards
    By name (``reward=``): ``crps`` (-CRPS against the true flux, mg m^-2 s^-1), ``kl``
    (KL of the posterior from the episode's initial prior), ``entropy`` (-entropy of the
    lognormal fit), ``kl-step`` (KL from the belief before the observation).

    ## Starting State
    A start cell uniform over the edge cells (or ``start=`` / ``options={"start": ...}``), a
    true flux drawn as the scenario's training says, uniform on its range or from the prior
    (or ``flux=`` / ``options={"flux": ...}``), a fresh prior ensemble, and the first
    observation at the start cell already assimilated (no reward for it). ``reset`` takes
    the options of :data:`RESET_OPTIONS` only.

    ## Episode End
    Terminated when t = observations - 1 (15 moves); never truncated.

    ## Arguments
    ``scenario`` (Scenario, TOML path or None for the paper's), ``reward`` (str; None for
    the default ``crps``), ``start``
    (name, (x, y) or None), ``flux`` (a number > 0, ``"prior"`` or None; a truth more than
    ``TAIL_SDS`` = 2.5 prior sds from the prior median warns, for the plain ES-MDA update
    fails there, and a reward that overflows raises ``FloatingPointError``),
    ``render_mode`` (None only: nothing is drawn).

    ## Version History
    * v0: the experiment of van Hove et al. (2023).
    """

    metadata = {"render_modes": []}

    def __init__(self, scenario=None, reward: str | None = "crps", start=None, flux=None,
                 render_mode=None):
        _render_arg(render_mode)
        self.action_space, self.observation_space = self._configure(scenario, reward, start, flux)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        self._check_options(options)
        self._state = self._new_flights(1, options)
        return _first(self._obs()), {k: v[0] for k, v in _info(self.dynamics, self._state).items()}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if isinstance(action, (bool, np.bool_)) or not self.action_space.contains(action):
            # True is an int to Python, and had been flown as move 1 (-x)
            raise ValueError(f"action must be an int in 0-4, got {action!r}")
        if self.dynamics.terminated(self._state)[0]:
            raise RuntimeError("the flight has ended; call reset()")
        r = _checked(self.dynamics, self._state,
                     self.dynamics.step(self._state, np.array([int(action)]), self.np_random))
        reward = 0.0 if r is None else float(r[0])
        terminated = bool(self.dynamics.terminated(self._state)[0])
        info = {k: v[0] for k, v in _info(self.dynamics, self._state).items()}
        return _first(self._obs()), reward, terminated, False, info


class DroneFluxVectorEnv(_FlightsView, VectorEnv):
    """``num_envs`` flights stepping together on the batched dynamics (no loop over flights).

    Same spaces, rewards and episodes as :class:`DroneFluxEnv`, batched. Autoreset mode
    ``NEXT_STEP``: the step after a flight's last observation resets it (its action is
    ignored) and returns its first observation with reward 0. ``reset(options={"reset_mask":
    mask})`` resets only the flights selected.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, scenario=None, reward: str | None = "crps", start=None,
                 flux=None, render_mode=None):
        _render_arg(render_mode)
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.single_action_space, self.single_observation_space = self._configure(
            scenario, reward, start, flux)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed=None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        self._check_options(options)         # once, also where the mask resets no flight
        if mask is None or self._state is None:
            self._state = self._new_flights(self.num_envs, options)
            self._autoreset[:] = False
        else:
            raw = np.asarray(mask)
            if raw.dtype != bool:
                # a cast had read the indices [0, 2, 1, 3] as "every flight but the first"
                raise ValueError(f"reset_mask must be booleans, one per environment (which "
                                 f"to reset), got {raw.dtype} values")
            mask = raw
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must be shaped ({self.num_envs},)")
            if mask.any():
                self._state.assign(mask, self._new_flights(int(mask.sum()), options, mask))
            self._autoreset[mask] = False
        return self._obs(), _info(self.dynamics, self._state)

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        n = self.num_envs
        # a (2, 2) array for 4 flights had been flown flattened, each move to some flight
        if actions.shape not in ((n,), (n, 1)) and not (n == 1 and actions.ndim == 0):
            raise ValueError(f"actions must be one per environment, shaped ({n},), got "
                             f"{actions.size} shaped {actions.shape}")
        actions = actions.reshape(n)
        if not np.issubdtype(actions.dtype, np.number) or np.any(
                (actions < 0) | (actions > 4) | (actions != np.floor(actions))):
            # the dynamics read 5.. as transits to any cell: not this space's actions
            raise ValueError(f"actions must be ints in 0-4 (the action space), got "
                             f"{actions[:8].tolist()}{' ...' if actions.size > 8 else ''}")
        actions = actions.astype(np.int64)
        rewards = np.zeros(self.num_envs)
        reset_now = self._autoreset.copy()
        if reset_now.any():
            self._state.assign(reset_now, self._new_flights(int(reset_now.sum()), {},
                                                            reset_now))
        stepping = ~reset_now
        if stepping.all():
            r = _checked(self.dynamics, self._state,
                         self.dynamics.step(self._state, actions, self.np_random))
            if r is not None:
                rewards[:] = r
        elif stepping.any():
            sub = self._state.select(stepping)
            r = _checked(self.dynamics, sub,
                         self.dynamics.step(sub, actions[stepping], self.np_random))
            self._state.assign(stepping, sub)
            if r is not None:
                rewards[stepping] = r
        terminated = self.dynamics.terminated(self._state) & stepping
        self._autoreset = terminated.copy()
        truncated = np.zeros(self.num_envs, dtype=bool)
        return self._obs(), rewards, terminated, truncated, _info(self.dynamics, self._state)


class _SurveyView(_FlightsView):
    """The survey's observation: cell, time, the flight's weather and a summary of the belief."""

    default_scenario = "survey"
    default_reward = "kl-joint"

    def _single_space(self) -> spaces.Space:
        d = self.dynamics
        return spaces.Dict({
            "cell": spaces.MultiDiscrete([d.nx, d.ny]),
            "t": spaces.Discrete(d.horizon),
            "weather": spaces.Box(low=np.array([0.0, 0.0, 1.0], dtype=np.float32),
                                  high=np.array([50.0, 360.0, 6.0], dtype=np.float32)),
            "location": spaces.Box(0.0, 1.0, shape=(d.nx, d.ny), dtype=np.float32),
            "flux": spaces.Box(low=np.array([-30.0, 0.0], dtype=np.float32),
                               high=np.array([30.0, 30.0], dtype=np.float32)),
        })

    def _obs(self) -> dict:
        s, d = self._state, self.dynamics
        n = s.size
        if s.weather is None:            # steady weather: the scenario's, for every flight
            w = d.scenario.weather
            weather = np.tile([w.wind_speed_m_s, w.wind_direction_deg, w.stability], (n, 1))
        else:
            weather = np.stack([s.weather.wind_speed_m_s, s.weather.wind_direction_deg,
                                s.weather.stability], axis=1)
        loc = np.zeros((n, d.nx, d.ny), dtype=np.float32)
        if s.posterior is None:          # a known source: all the probability at its cell
            c = d.candidates[0]
            loc[:, c[0], c[1]] = 1.0
        else:
            loc[:, d.candidates[:, 0], d.candidates[:, 1]] = s.posterior.p
        return {"cell": np.stack([s.x, s.y], axis=-1).astype(np.int64),
                "t": s.t.astype(np.int64),
                "weather": weather.astype(np.float32), "location": loc,
                # a diverged ensemble's moments can leave the space: kept inside it
                "flux": np.clip(np.stack([s.mean, s.sd], axis=-1), [-30.0, 0.0],
                                [30.0, 30.0]).astype(np.float32)}


class DroneSurveyEnv(_SurveyView, DroneFluxEnv):
    """A drone surveys a site whose hotspot it must find and quantify (one flight).

    ## Description
    The survey world of issue 9: the wind speed, direction and stability are drawn for every
    flight (and the direction may drift between observations), and the source sits at an
    unknown candidate cell. Each observation updates the exact posterior over (location,
    flux); the reward scores it after each move.

    ## Action Space
    ``Discrete(5)`` as in ``DroneFlux-v0``; ``info["action_mask"]`` marks the available moves.

    ## Observation Space
    ``Dict``:

    | key | meaning | space |
    |---|---|---|
    | cell | the drone's cell (x, y) | MultiDiscrete([nx, ny]) |
    | t | observations taken minus one | Discrete(observations) |
    | weather | wind speed m/s, direction degrees (from), stability class 1-6 | Box(3,) |
    | location | posterior probability of the source in each cell, indexed [x, y] | Box((nx, ny)) |
    | flux | mean and sd of ln(flux) under the flux marginal (flux in mg m^-2 s^-1) | Box(2,) |

    ## Rewards
    By name: ``kl-joint`` (default, also for ``reward=None``), ``entropy-joint``,
    ``crps-flux`` (estimated from 256 draws of the flux marginal: unbiased, its sd about
    9% of its value), ``location``,
    ``location-entropy``, ``crps-flux-gain`` (:mod:`fluxpilot.env.rewards`). A scenario with
    a known source takes the paper's rewards instead (``crps`` for ``reward=None``).

    ## Starting State
    A start cell uniform over the edge cells (or ``start=``), the weather drawn, the source
    cell uniform over the candidates (or ``options={"source": (x, y)}``, a candidate cell),
    the true flux as the scenario's training says (or ``flux=``, a number or ``"prior"``),
    the first observation assimilated (no reward).

    ## Episode End
    Terminated when t = observations - 1; never truncated.

    ## Arguments
    ``scenario`` (default the built-in ``survey``), ``reward``, ``start``, ``flux``,
    ``render_mode`` as in ``DroneFlux-v0``.

    ## Version History
    * v0: issue 9's survey world.
    """

    def __init__(self, scenario=None, reward: str | None = None, start=None, flux=None,
                 render_mode=None):
        super().__init__(scenario, reward, start, flux, render_mode)


class DroneSurveyVectorEnv(_SurveyView, DroneFluxVectorEnv):
    """``num_envs`` survey flights stepping together (the native vector env of
    ``fluxpilot/DroneSurvey-v0``); autoreset ``NEXT_STEP`` as :class:`DroneFluxVectorEnv`."""

    def __init__(self, num_envs: int = 1, scenario=None, reward: str | None = None,
                 start=None, flux=None, render_mode=None):
        super().__init__(num_envs, scenario, reward, start, flux, render_mode)
