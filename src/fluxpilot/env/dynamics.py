"""The drone-sampling dynamics, written once for a batch of flights.

:class:`SamplingDynamics` moves a batch of flights, takes one noisy observation per flight,
assimilates it with the batched ES-MDA kernel and scores the new belief with a named reward.
A single flight is a batch of one: the Gymnasium views (:mod:`fluxpilot.env.gym`), the
learners and the closed-loop evaluation all go through :meth:`SamplingDynamics.step`, the one
way into the dynamics.

A policy sees an :class:`Observation` of each flight: where it is, how many observations it
has taken, and its belief; never the true flux.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fluxpilot.config.scenario import PAPER, Scenario
from fluxpilot.env.rewards import Belief, get_reward
from fluxpilot.inference import esmda
from fluxpilot.model import grid as moves
from fluxpilot.model import sensing
from fluxpilot.model.footprint import Footprint, build_footprint

__all__ = ["Flights", "Observation", "SamplingDynamics"]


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
    steps : ndarray (flights,) int64
        Most ES-MDA iterations any observation of the flight took: the scenario's
        ``iterations``, or more where the data lay so far from the belief that steps were
        restricted (:mod:`fluxpilot.inference.esmda`).
    info, score : ndarray (flights,)
        The flight's data as the exact posterior needs them: ``sum k_i^2 / R`` and
        ``sum k_i (c_i - b) / R`` over its observations so far
        (:func:`fluxpilot.inference.exact.posterior_grids`).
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
    steps: np.ndarray
    info: np.ndarray
    score: np.ndarray

    @property
    def size(self) -> int:
        return int(self.x.shape[0])

    def assign(self, mask: np.ndarray, other: "Flights") -> None:
        """Replace the flights selected by ``mask`` with those of ``other`` (same count)."""
        for name in self.__dataclass_fields__:
            getattr(self, name)[mask] = getattr(other, name)

    def select(self, mask: np.ndarray) -> "Flights":
        """A copy of the flights selected by ``mask``."""
        return Flights(**{k: getattr(self, k)[mask] for k in self.__dataclass_fields__})


@dataclass(frozen=True)
class Observation:
    """What a policy may see of a batch of flights (views into the state; do not modify).

    Attributes
    ----------
    x, y, t : ndarray (flights,) int64
        Cell and observation index (0 after the first observation).
    horizon : int
        Observations per flight; a flight with ``t = horizon - 1`` has ended.
    log_flux : ndarray (flights, members)
        The belief: ensemble of ln(flux), flux in mg m^-2 s^-1.
    mean, sd : ndarray (flights,)
        Its normal fit.
    prior_mean, prior_sd : ndarray (flights,)
        The normal fit of the flight's prior.
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    horizon: int
    log_flux: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    prior_mean: np.ndarray
    prior_sd: np.ndarray

    @property
    def size(self) -> int:
        return int(self.x.shape[0])


class SamplingDynamics:
    """Batched dynamics of drone flights over one scenario.

    Parameters
    ----------
    scenario : Scenario
        Site, weather, sensor, prior, assimilation and flight budget.
    reward : str or None
        Name of a reward in :data:`fluxpilot.env.rewards.REWARDS`, or ``None`` to compute none.
    footprint : Footprint, optional
        The scenario's plume operator, if the caller has built it already (it is built here
        otherwise: once, for every flight of every batch).

    Notes
    -----
    Actions are those of :mod:`fluxpilot.model.grid`: the five moves, and transits to any
    cell. A move that would leave the grid is not available; the learners never choose one.
    When a caller passes one anyway the drone stays in its cell (it hovers), as Gymnasium's
    Taxi treats a move into a wall; :meth:`action_mask` gives the mask.
    """

    def __init__(self, scenario: Scenario = PAPER, reward: str | None = "crps", *,
                 footprint: Footprint | None = None):
        self.scenario = scenario
        self.reward = None if reward is None else get_reward(reward)
        g = scenario.grid
        self.nx, self.ny = g.nx, g.ny
        self.horizon = scenario.flight.observations          # observations per flight
        self.footprint = build_footprint(scenario) if footprint is None else footprint
        if self.footprint.shape != (self.nx, self.ny):
            raise ValueError(f"the footprint is shaped {self.footprint.shape}, the scenario's "
                             f"grid ({self.nx}, {self.ny})")
        self._k = self.footprint.of(0)
        self.background = scenario.weather.background_ppm
        self.obs_sd = scenario.sensor.observation_sd_ppm
        self.obs_var = self.obs_sd**2
        a = scenario.assimilation
        self.members, self.iterations, self.alpha = a.members, a.iterations, a.alpha
        self.step_limit = a.step_limit
        self.edges = moves.edge_cells(self.nx, self.ny)
        self.n_actions = moves.N_MOVES + self.nx * self.ny   # moves, then a transit per cell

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
        u = esmda.prior_log_ensemble(p.median, p.geometric_sd, n, self.members, rng)
        prior_mean, prior_sd = u.mean(axis=1), u.std(axis=1)
        state = Flights(x=cells[:, 0].copy(), y=cells[:, 1].copy(), t=np.zeros(n, np.int64),
                        log_flux=u, mean=prior_mean, sd=prior_sd, prior_mean=prior_mean,
                        prior_sd=prior_sd, true_flux=true_flux,
                        steps=np.zeros(n, np.int64), info=np.zeros(n), score=np.zeros(n))
        self._observe(state, rng)
        return state

    # -- what a policy sees ------------------------------------------------------------------
    def observation(self, state: Flights) -> Observation:
        """The policy's view of ``state`` (no copies, no truth)."""
        return Observation(state.x, state.y, state.t, self.horizon, state.log_flux, state.mean,
                           state.sd, state.prior_mean, state.prior_sd)

    def action_mask(self, state: Flights) -> np.ndarray:
        """Available moves of every flight, shape (flights, 5) bool."""
        return moves.available_actions(state.x, state.y, self.nx, self.ny)

    # -- step --------------------------------------------------------------------------------
    def destinations(self, state: Flights, actions) -> tuple[np.ndarray, np.ndarray]:
        """Cells the actions lead to: moves (unavailable ones hover) and transits.

        Raises
        ------
        ValueError
            An action outside ``0 .. n_actions - 1`` or a batch of the wrong shape.
        """
        a = np.asarray(actions)
        if a.shape != (state.size,) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"`actions` must be integers shaped ({state.size},), got "
                             f"{a.dtype} {a.shape}")
        a = a.astype(np.int64, copy=False)
        if np.any((a < 0) | (a >= self.n_actions)):
            raise ValueError("actions must be 0-4 (" + ", ".join(
                f"{i} {n}" for i, n in enumerate(moves.ACTIONS)) + f") or transits "
                f"{moves.N_MOVES}-{self.n_actions - 1} (model.grid.transit_action)")
        transit = moves.is_transit(a)
        m = np.where(transit, moves.HOVER, a)
        ok = self.action_mask(state)[np.arange(state.size), m]
        x, y = moves.move(state.x, state.y, np.where(ok, m, moves.HOVER))
        if transit.any():
            tx, ty = moves.transit_target(a, self.ny)
            x, y = np.where(transit, tx, x), np.where(transit, ty, y)
        return x, y

    def step(self, state: Flights, actions, rng: np.random.Generator) -> np.ndarray | None:
        """Move, observe, assimilate; return the reward of every flight (or None).

        ``state`` is updated in place. Flights already at the last observation must be reset
        first.
        """
        if np.any(state.t >= self.horizon - 1):
            raise ValueError("a flight has taken all its observations; reset it first")
        x, y = self.destinations(state, actions)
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
        k = self._k[state.x, state.y]
        c = sensing.observe(state.true_flux, k, background_ppm=self.background,
                            sd_ppm=self.obs_sd, rng=rng)
        state.info += k * k / self.obs_var
        state.score += k * (c - self.background) / self.obs_var
        an = esmda.esmda_update(state.log_flux, c, k, background_ppm=self.background,
                                obs_var=self.obs_var, iterations=self.iterations,
                                alpha=self.alpha, rng=rng, out=state.log_flux,
                                step_limit=self.step_limit)
        state.mean, state.sd = an.mean, an.sd
        state.steps = np.maximum(state.steps, an.steps)
