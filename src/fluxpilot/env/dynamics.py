"""The drone-sampling environment: dynamics written once, for a batch of flights.

:class:`SamplingDynamics` moves a batch of flights, takes one noisy observation per flight,
assimilates it with the batched ES-MDA kernel and scores the new belief with a named reward.
A single flight is a batch of one: :class:`DroneFluxEnv` (Gymnasium ``Env``) and
:class:`DroneFluxVectorEnv` (Gymnasium ``VectorEnv``) are thin views of the same dynamics, and
the Q-learner drives the dynamics directly.

Registered as ``fluxpilot/DroneFlux-v0`` on ``import fluxpilot``;
``gymnasium.make_vec("fluxpilot/DroneFlux-v0", num_envs=N)`` returns the native batched
:class:`DroneFluxVectorEnv`.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from fluxpilot.inference import assimilation
from fluxpilot.model import plume
from fluxpilot.model import sensing
from fluxpilot.env.rewards import Belief, get_reward
from fluxpilot.config.scenario import PAPER, Scenario, load_scenario, resolve_start

__all__ = ["ACTIONS", "DX", "DY", "DroneFluxEnv", "DroneFluxVectorEnv", "Flights",
           "SamplingDynamics", "available_actions", "edge_cells"]

ACTIONS = ("+x", "-x", "+y", "-y", "hover")
"""Action names by index: 0 +x, 1 -x, 2 +y, 3 -y, 4 hover."""
DX = np.array([1, -1, 0, 0, 0], dtype=np.int64)
DY = np.array([0, 0, 1, -1, 0], dtype=np.int64)


def available_actions(x, y, nx: int, ny: int) -> np.ndarray:
    """Which actions keep each flight on the grid, shape (flights, 5) bool (hover always)."""
    x = np.asarray(x)
    y = np.asarray(y)
    return np.stack([x < nx - 1, x > 0, y < ny - 1, y > 0, np.ones_like(x, dtype=bool)], axis=-1)


def edge_cells(nx: int, ny: int) -> np.ndarray:
    """The cells on the grid's border, shape (n, 2), in row-major order (36 on 10 x 10)."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    edge = (i == 0) | (i == nx - 1) | (j == 0) | (j == ny - 1)
    return np.stack([i[edge], j[edge]], axis=1)


@dataclass
class Flights:
    """Mutable state of a batch of flights (flights axis first).

    Attributes
    ----------
    x, y : ndarray (flights,) int64
        Current cell.
    t : ndarray (flights,) int64
        Observations taken so far minus one (0 after the first observation at the start cell).
    log_flux : ndarray (flights, members)
        Current ensemble of ln(flux), flux in mg m^-2 s^-1.
    mean, sd : ndarray (flights,)
        Normal fit of ``log_flux``.
    prior_mean, prior_sd : ndarray (flights,)
        Normal fit of the prior ensemble drawn at reset.
    true_flux : ndarray (flights,)
        True source flux (mg m^-2 s^-1).
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    log_flux: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    prior_mean: np.ndarray
    prior_sd: np.ndarray
    true_flux: np.ndarray

    @property
    def size(self) -> int:
        return int(self.x.shape[0])

    def assign(self, mask: np.ndarray, other: "Flights") -> None:
        """Replace the flights selected by ``mask`` with those of ``other`` (same count)."""
        for name in self.__dataclass_fields__:
            getattr(self, name)[mask] = getattr(other, name)


class SamplingDynamics:
    """Batched dynamics of drone flights over one scenario.

    Parameters
    ----------
    scenario : Scenario
        Site, weather, sensor, prior, assimilation and flight budget.
    reward : str or None
        Name of a reward in :data:`fluxpilot.env.rewards.REWARDS`, or ``None`` to compute none.

    Notes
    -----
    An action that would leave the grid is not available; the learners never choose one. When
    a caller passes one anyway the drone stays in its cell (it hovers), as Gymnasium's Taxi
    treats a move into a wall; ``available_actions`` gives the mask.
    """

    def __init__(self, scenario: Scenario = PAPER, reward: str | None = "crps"):
        self.scenario = scenario
        self.reward = None if reward is None else get_reward(reward)
        g = scenario.grid
        self.nx, self.ny = g.nx, g.ny
        self.horizon = scenario.flight.observations          # observations per flight
        self.footprint = np.ascontiguousarray(plume.unit_footprint(scenario))
        self.background = scenario.weather.background_ppm
        self.obs_sd = scenario.sensor.observation_sd_ppm
        self.obs_var = self.obs_sd**2
        a = scenario.assimilation
        self.members, self.iterations, self.alpha = a.members, a.iterations, a.alpha
        self.edges = edge_cells(self.nx, self.ny)

    # -- reset -------------------------------------------------------------------------------
    def reset(self, flights: int, rng: np.random.Generator, *, start=None, flux=None) -> Flights:
        """New flights: prior drawn, first observation at the start cell assimilated.

        Parameters
        ----------
        flights : int
            Batch size.
        rng : numpy.random.Generator
        start : (int, int) or ndarray (flights, 2), optional
            Start cell(s); default uniform over the edge cells.
        flux : float or ndarray (flights,), optional
            True flux (mg m^-2 s^-1); default uniform on the scenario's training range.
        """
        n = int(flights)
        if start is None:
            cells = self.edges[rng.integers(0, len(self.edges), size=n)]
        else:
            cells = np.broadcast_to(np.asarray(start, dtype=np.int64), (n, 2))
            if np.any((cells[:, 0] < 0) | (cells[:, 0] >= self.nx) | (cells[:, 1] < 0)
                       | (cells[:, 1] >= self.ny)):
                raise ValueError(f"start cells must lie in the {self.nx} x {self.ny} grid")
        if flux is None:
            tr = self.scenario.training
            true_flux = rng.uniform(tr.flux_min, tr.flux_max, size=n)
        else:
            true_flux = np.broadcast_to(np.asarray(flux, dtype=float), (n,)).copy()
        p = self.scenario.prior
        u = assimilation.prior_log_ensemble(p.median, p.geometric_sd, n, self.members, rng)
        prior_mean, prior_sd = u.mean(axis=1), u.std(axis=1)
        state = Flights(x=cells[:, 0].copy(), y=cells[:, 1].copy(), t=np.zeros(n, np.int64),
                        log_flux=u, mean=prior_mean, sd=prior_sd, prior_mean=prior_mean,
                        prior_sd=prior_sd, true_flux=true_flux)
        self._observe(state, rng)
        return state

    # -- step --------------------------------------------------------------------------------
    def action_mask(self, state: Flights) -> np.ndarray:
        """Available actions of every flight, shape (flights, 5) bool."""
        return available_actions(state.x, state.y, self.nx, self.ny)

    def step(self, state: Flights, actions, rng: np.random.Generator) -> np.ndarray | None:
        """Move, observe, assimilate; return the reward of every flight (or None).

        ``state`` is updated in place. Flights already at the last observation must be reset
        first.
        """
        a = np.asarray(actions, dtype=np.int64)
        if a.shape != (state.size,):
            raise ValueError(f"`actions` must be shaped ({state.size},), got {a.shape}")
        if np.any((a < 0) | (a > 4)):
            raise ValueError("actions must be integers 0-4 (" + ", ".join(
                f"{i} {n}" for i, n in enumerate(ACTIONS)) + ")")
        ok = self.action_mask(state)[np.arange(state.size), a]
        a = np.where(ok, a, 4)
        return self.observe_at(state, state.x + DX[a], state.y + DY[a], rng)

    def observe_at(self, state: Flights, x, y, rng: np.random.Generator) -> np.ndarray | None:
        """Take the next observation of every flight at cells (x, y), wherever they are.

        :meth:`step` is this after a one-cell move; evaluation uses it directly for paths
        whose observation points are not adjacent (the grid survey). Returns the reward.
        """
        x = np.broadcast_to(np.asarray(x, dtype=np.int64), (state.size,))
        y = np.broadcast_to(np.asarray(y, dtype=np.int64), (state.size,))
        if np.any((x < 0) | (x >= self.nx) | (y < 0) | (y >= self.ny)):
            raise ValueError(f"observation cells must lie in the {self.nx} x {self.ny} grid")
        if np.any(state.t >= self.horizon - 1):
            raise ValueError("a flight has taken all its observations; reset it first")
        state.x[:] = x
        state.y[:] = y
        state.t += 1
        previous_mean, previous_sd = state.mean, state.sd
        self._observe(state, rng)
        if self.reward is None:
            return None
        return self.reward(Belief(state.log_flux, state.mean, state.sd, previous_mean,
                                  previous_sd, state.prior_mean, state.prior_sd, state.true_flux))

    def terminated(self, state: Flights) -> np.ndarray:
        """Whether each flight has taken its last observation, shape (flights,) bool."""
        return state.t >= self.horizon - 1

    def _observe(self, state: Flights, rng: np.random.Generator) -> None:
        k = self.footprint[state.x, state.y]
        c = sensing.observe(state.true_flux, k, background_ppm=self.background,
                            sd_ppm=self.obs_sd, rng=rng)
        an = assimilation.esmda_update(state.log_flux, c, k, background_ppm=self.background,
                                       obs_var=self.obs_var, iterations=self.iterations,
                                       alpha=self.alpha, rng=rng, out=state.log_flux)
        state.mean, state.sd = an.mean, an.sd


# ---------------------------------------------------------------------------------------------
# Gymnasium views of the dynamics


def _scenario_arg(scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    return load_scenario(scenario)


def _start_arg(scenario: Scenario, start):
    if start is None:
        return None
    if isinstance(start, str):
        return resolve_start(scenario, start)
    x, y = (int(v) for v in start)
    return resolve_start(scenario, f"{x},{y}")


def _info(dyn: SamplingDynamics, state: Flights) -> dict:
    return {"action_mask": dyn.action_mask(state).astype(np.int8),
            "flux_median": np.exp(state.mean), "log_flux_sd": state.sd.copy(),
            "true_flux": state.true_flux.copy()}


class _FlightsView:
    """What both Gymnasium views share: the dynamics, the configured start and flux."""

    def _configure(self, scenario, reward: str, start, flux) -> tuple[spaces.Space, spaces.Space]:
        self.scenario = _scenario_arg(scenario)
        self.dynamics = SamplingDynamics(self.scenario, reward)
        self._start = _start_arg(self.scenario, start)
        self._flux = flux
        self._state: Flights | None = None
        d = self.dynamics
        return spaces.Discrete(5), spaces.MultiDiscrete([d.nx, d.ny, d.horizon])

    def _new_flights(self, n: int, options: dict) -> Flights:
        start = _start_arg(self.scenario, options["start"]) if "start" in options else self._start
        return self.dynamics.reset(n, self.np_random, start=start,
                                   flux=options.get("flux", self._flux))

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
    true flux uniform on the scenario's training range (or ``flux=``), a fresh prior ensemble,
    and the first observation at the start cell already assimilated (no reward for it).

    ## Episode End
    Terminated when t = observations - 1 (15 moves); never truncated.

    ## Arguments
    ``scenario`` (Scenario, TOML path or None for the paper's), ``reward`` (str), ``start``
    (name, (x, y) or None), ``flux`` (float or None).

    ## Version History
    * v0: the experiment of van Hove et al. (2023).
    """

    metadata = {"render_modes": []}

    def __init__(self, scenario=None, reward: str = "crps", start=None, flux=None):
        self.action_space, self.observation_space = self._configure(scenario, reward, start, flux)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = self._new_flights(1, options or {})
        return self._obs()[0], {k: v[0] for k, v in _info(self.dynamics, self._state).items()}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in 0-4, got {action!r}")
        if self.dynamics.terminated(self._state)[0]:
            raise RuntimeError("the flight has ended; call reset()")
        r = self.dynamics.step(self._state, np.array([int(action)]), self.np_random)
        reward = 0.0 if r is None else float(r[0])
        terminated = bool(self.dynamics.terminated(self._state)[0])
        info = {k: v[0] for k, v in _info(self.dynamics, self._state).items()}
        return self._obs()[0], reward, terminated, False, info


class DroneFluxVectorEnv(_FlightsView, VectorEnv):
    """``num_envs`` flights stepping together on the batched dynamics (no loop over flights).

    Same spaces, rewards and episodes as :class:`DroneFluxEnv`, batched. Autoreset mode
    ``NEXT_STEP``: the step after a flight's last observation resets it (its action is
    ignored) and returns its first observation with reward 0. ``reset(options={"reset_mask":
    mask})`` resets only the flights selected.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, scenario=None, reward: str = "crps", start=None,
                 flux=None):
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
        if mask is None or self._state is None:
            self._state = self._new_flights(self.num_envs, options)
            self._autoreset[:] = False
        else:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must be shaped ({self.num_envs},)")
            if mask.any():
                self._state.assign(mask, self._new_flights(int(mask.sum()), options))
            self._autoreset[mask] = False
        return self._obs(), _info(self.dynamics, self._state)

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)
        rewards = np.zeros(self.num_envs)
        reset_now = self._autoreset.copy()
        if reset_now.any():
            self._state.assign(reset_now, self._new_flights(int(reset_now.sum()), {}))
        stepping = ~reset_now
        if stepping.all():
            r = self.dynamics.step(self._state, actions, self.np_random)
            if r is not None:
                rewards[:] = r
        elif stepping.any():
            sub = Flights(**{k: getattr(self._state, k)[stepping]
                             for k in self._state.__dataclass_fields__})
            r = self.dynamics.step(sub, actions[stepping], self.np_random)
            self._state.assign(stepping, sub)
            if r is not None:
                rewards[stepping] = r
        terminated = self.dynamics.terminated(self._state) & stepping
        self._autoreset = terminated.copy()
        truncated = np.zeros(self.num_envs, dtype=bool)
        return self._obs(), rewards, terminated, truncated, _info(self.dynamics, self._state)
