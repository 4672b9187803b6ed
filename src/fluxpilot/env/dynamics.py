"""The drone-sampling dynamics, written once for a batch of flights.

:class:`SamplingDynamics` moves a batch of flights, takes one noisy observation per flight,
assimilates it with the batched ES-MDA kernel and scores the new belief with a named reward.
A single flight is a batch of one: the Gymnasium views (:mod:`fluxpilot.env.gym`), the
learners and the closed-loop evaluation all go through :meth:`SamplingDynamics.step`, the one
way into the dynamics.

A policy sees an :class:`Observation` of each flight: where it is, how many observations it
has taken, its weather and its belief; never the truth.

Two worlds, one dynamics:

* the paper's (:attr:`~fluxpilot.config.scenario.Scenario.paper_world`): one source at a
  known position under steady, known weather. The plume is one footprint for every flight,
  the belief an ES-MDA ensemble of ln(flux), the rewards the paper's. This path is the paper's
  experiment, number for number.
* a survey: the weather drawn per flight (and drifting between observations), the source at
  a known cell or at an unknown one of the candidate cells. Every flight carries its own
  offset kernel of the plume (:mod:`fluxpilot.model.weather`), and the belief is an ES-MDA
  ensemble with the flight's own footprints (known cell) or the exact posterior over
  (location, flux) (unknown cell, :mod:`fluxpilot.inference.location`), kept by two running
  sums per candidate cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fluxpilot.config.scenario import PAPER, Scenario, check_scenario, resolve_start
from fluxpilot.env.rewards import Belief, Reward, get_reward, rewards_for
from fluxpilot.errors import ContractError, FluxpilotError, ScenarioError, check_count
from fluxpilot.inference import esmda
from fluxpilot.inference.exact import usable_footprint
from fluxpilot.kernels.streams import check_generator
from fluxpilot.model import grid as moves
from fluxpilot.model import sensing
from fluxpilot.model.footprint import Footprint, build_footprint
from fluxpilot.model.weather import (WeatherDraw, draw_weather, drift_direction, footprints_at,
                                     scenario_kernels)

__all__ = ["Flights", "Observation", "SamplingDynamics", "check_reward", "start_cell"]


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
    info, score : ndarray (flights, candidates)
        The flight's data as the exact posterior needs them, per candidate source cell:
        ``sum k_i^2 / R`` and ``sum k_i (c_i - b) / R`` over its observations so far
        (:func:`fluxpilot.inference.exact.posterior_grids`; one column in the paper's world).
    source : ndarray (flights,) int64
        The true source: an index into the dynamics' ``candidates`` (0 in the paper's world).
    weather : WeatherDraw or None
        Each flight's weather now (survey worlds).
    kernels : ndarray (flights, 2 nx - 1, 2 ny - 1) or None
        Each flight's plume offset kernel under that weather (survey worlds).
    posterior : object or None
        The exact (location, flux) posterior after the last observation (unknown location).
    last_ppm : ndarray (flights,) or None
        The last observation itself (ppm): the mean of its readings as the sensor would
        report it, which the belief took in (a simulated log writes these, not new ones).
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
    source: np.ndarray
    weather: WeatherDraw | None = None
    kernels: np.ndarray | None = None
    posterior: object | None = None
    last_ppm: np.ndarray | None = None

    @property
    def size(self) -> int:
        return int(self.x.shape[0])

    def assign(self, mask: np.ndarray, other: "Flights") -> None:
        """Replace the flights selected by ``mask`` with those of ``other`` (same count)."""
        for name in self.__dataclass_fields__:
            mine, theirs = getattr(self, name), getattr(other, name)
            if isinstance(mine, np.ndarray):
                mine[mask] = theirs
            elif isinstance(mine, WeatherDraw):
                mine.assign(mask, theirs)
            elif mine is not None:          # the posterior
                mine.assign(mask, theirs)

    def select(self, mask: np.ndarray) -> "Flights":
        """A copy of the flights selected by ``mask``."""
        def take(v):
            if isinstance(v, np.ndarray):
                return v[mask]
            if isinstance(v, WeatherDraw):
                return v.select(mask)
            return None if v is None else v.select(mask)
        return Flights(**{k: take(getattr(self, k)) for k in self.__dataclass_fields__})


def _read_only(a):
    """A read-only view of an array (anything else as it is): what a policy or a reward is
    handed of the flights' state, which they had been able to change in place (a policy's
    ``x = obs.x; x += 2`` had moved the drones onto the hotspot, a CRPS of 1.6 for 85)."""
    if isinstance(a, np.ndarray):
        a = a.view()
        a.flags.writeable = False
    return a


@dataclass(frozen=True)
class Observation:
    """What a policy may see of a batch of flights (views into the state: its arrays here
    are read-only, a write raises numpy's "assignment destination is read-only"; the
    ``weather`` and ``posterior`` objects are the state's own: do not modify them).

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
    weather : WeatherDraw or None
        The flight's weather (survey worlds; measured on site).
    kernels : ndarray (flights, 2 nx - 1, 2 ny - 1) or None
        The flight's plume offset kernel under that weather (survey worlds): with
        :func:`~fluxpilot.model.weather.footprints_at` the footprint of any candidate source
        at any cell.
    candidates : ndarray (candidates, 2) or None
        The candidate source cells (unknown location).
    posterior : object or None
        The exact (location, flux) posterior (unknown location); ``mean``, ``sd`` are then
        its flux marginal's ln-flux moments and ``log_flux`` is empty.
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
    weather: WeatherDraw | None = None
    kernels: np.ndarray | None = None
    candidates: np.ndarray | None = None
    posterior: object | None = None

    @property
    def size(self) -> int:
        return int(self.x.shape[0])


def check_reward(scenario: Scenario, name: str) -> Reward:
    """The reward ``name`` if it scores the belief this scenario's dynamics keep (an ES-MDA
    ensemble for a known source, the exact (location, flux) posterior for one at an unknown
    cell); otherwise a :class:`FluxpilotError` naming the rewards that do."""
    reward = get_reward(name)
    exact = not scenario.source.known
    needs = "posterior" if exact else "ensemble"
    if reward.needs != needs:
        belief = "the exact (location, flux) posterior" if exact else "an ES-MDA ensemble"
        raise FluxpilotError(f"reward {reward.name!r} scores {reward.needs_text}; this "
                             f"scenario's belief is {belief}: choose one of "
                             + ", ".join(r.name for r in rewards_for(needs)))
    return reward


def _per_flight(name: str, value, flights: int, shape: tuple, dtype) -> np.ndarray:
    """``value`` for every flight, shape ``(flights,) + shape``: one for all, or one per
    flight; a ValueError naming ``name`` otherwise (a fractional cell index included)."""
    a = np.asarray(value)
    want = (flights,) + shape
    if a.shape not in (shape, want):
        raise ValueError(f"`{name}` must be shaped {shape or 'scalar'} (all flights) or "
                         f"{want} (one per flight), got shape {a.shape}")
    if np.issubdtype(np.dtype(dtype), np.integer) and not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"`{name}` must hold integer cell indices, got {a.dtype} values")
    return np.broadcast_to(a.astype(dtype), want)


def start_cell(scenario: Scenario, start) -> tuple[int, int]:
    """A start's name (``"upwind"``, :func:`~fluxpilot.config.scenario.resolve_start`) or
    cell ``(x, y)`` of two integers inside the grid, as its cell; a ValueError naming the
    argument otherwise (a fractional cell had been truncated to another start's flights)."""
    if isinstance(start, str):
        try:
            return resolve_start(scenario, start)
        except ScenarioError as exc:
            raise ValueError(f"`start` = {start!r} is not allowed: {exc.allowed}") from None
    a = np.asarray(start)
    g = scenario.grid
    if a.shape != (2,) or not moves.whole_indices(a):
        raise ValueError(f"`start` must be a start's name ({', '.join(scenario.starts)}) or a "
                         f"cell (x, y) of two integers, got {start!r}")
    if not (0 <= a[0] < g.nx and 0 <= a[1] < g.ny):     # before the cast, which wraps 1e20
        raise ValueError(f"`start` = ({a[0]:g}, {a[1]:g}) must be inside the grid: 0 <= x < "
                         f"{g.nx}, 0 <= y < {g.ny}")
    return int(a[0]), int(a[1])


def check_one_source(scenario: Scenario) -> None:
    """Refuse a scenario of several sources, which no flight is flown over.

    Raises
    ------
    FluxpilotError
        ``source.count`` (or the known ``source.cells``) is not one source.
    """
    src = scenario.source
    if src.count != 1:
        raise FluxpilotError(f"scenario {scenario.name!r}: {src.count_written()}, but "
                             + ONE_SOURCE)


ONE_SOURCE = ("the sampling dynamics (and every command that flies, simulates or infers a "
              "flight) take one source; several sources are inferred from Python only, by "
              "fluxpilot.inference (esmda_vector, the exact posterior over cell pairs)")
"""What :func:`check_one_source` says is allowed."""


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
        self.scenario = scenario = check_scenario(scenario)
        g = scenario.grid
        self.nx, self.ny = g.nx, g.ny
        self.horizon = scenario.flight.observations          # observations per flight
        self.paper_world = scenario.paper_world
        src = scenario.source
        check_one_source(scenario)
        self.candidates = np.array(scenario.candidate_cells, dtype=np.int64).reshape(-1, 2)
        self.exact_belief = not src.known        # the exact (location, flux) posterior
        self.reward = None if reward is None else check_reward(scenario, reward)
        if self.paper_world:
            self.footprint = build_footprint(scenario) if footprint is None else footprint
            if self.footprint.shape != (self.nx, self.ny):
                raise ValueError(f"the footprint is shaped {self.footprint.shape}, the "
                                 f"scenario's grid ({self.nx}, {self.ny})")
            self._k = self.footprint.of(0)
        else:
            self.footprint = None                # one kernel per flight instead
        self.background = scenario.weather.background_ppm
        self.obs_sd = scenario.sensor.observation_sd_ppm
        self.obs_var = self.obs_sd**2
        a = scenario.assimilation
        self.members, self.iterations, self.alpha = a.members, a.iterations, a.alpha
        self.step_limit = a.step_limit
        self.edges = moves.edge_cells(self.nx, self.ny)
        self.n_actions = moves.N_MOVES + self.nx * self.ny   # moves, then a transit per cell

    # -- reset -------------------------------------------------------------------------------
    def reset(self, flights: int, rng: np.random.Generator, *, start=None, flux=None,
              source=None) -> Flights:
        """New flights: prior drawn, first observation at the start cell assimilated.

        Parameters
        ----------
        flights : int
            Batch size.
        rng : numpy.random.Generator
        start : (int, int) or ndarray (flights, 2), optional
            Start cell(s); default uniform over the edge cells.
        flux : float or ndarray (flights,), optional
            True flux (mg m^-2 s^-1); default drawn as ``training.source_flux`` says
            (uniform on the training range, or from the prior).
        source : (int, int) or ndarray (flights, 2), optional
            True source cell of an unknown-location world (a candidate); default uniform over
            the candidates.

        Raises
        ------
        ValueError
            ``flights`` is not an integer >= 1, a start is off the grid, a flux is not a
            finite number > 0, or ``source`` is given where the source is known.
        """
        check_generator(rng)
        n = check_count(flights, "flights")
        if source is not None and not self.exact_belief:
            # it would be ignored: a user moving the source would get the same numbers
            raise ValueError(f"`source` = {source!r} is the true cell of a source at an unknown "
                             "cell; this scenario's source is known (source.x_m, source.y_m "
                             "place it): leave `source` out, or give the scenario "
                             'location = "unknown"')
        if start is None:
            cells = self.edges[rng.integers(0, len(self.edges), size=n)]
        else:
            cells = _per_flight("start", start, n, (2,), np.int64)
            if moves.off_grid(cells, self.nx, self.ny).any():
                raise ValueError(f"start cells must lie in the {self.nx} x {self.ny} grid")
        s = self.scenario
        if flux is None:
            tr = s.training
            if tr.source_flux == "prior":
                true_flux = np.exp(s.prior.log_mean + s.prior.log_sd * rng.standard_normal(n))
            else:
                true_flux = rng.uniform(tr.flux_min, tr.flux_max, size=n)
        else:
            if np.asarray(flux).dtype.kind not in "iuf":
                # True had flown a flux of 1, "250" been read as 250
                raise ValueError(f"`flux` must be a number > 0 (mg m^-2 s^-1) or one per "
                                 f"flight, got {flux!r}")
            true_flux = _per_flight("flux", flux, n, (), float).copy()
            ok = np.isfinite(true_flux) & (true_flux > 0)
            if not ok.all():     # a prior's draws may pass the command line's 1e9 cap
                raise ValueError(f"`flux` = {float(true_flux[~ok][0])!r} is not allowed: a "
                                 "true flux is a finite number > 0 (mg m^-2 s^-1)")
        weather = kernels = None
        src_index = np.zeros(n, np.int64)
        if not self.paper_world:
            weather = draw_weather(s.weather, n, rng)
            kernels = scenario_kernels(s, weather)
            if self.exact_belief:
                src_index = self._source_index(source, n, rng)
        C = len(self.candidates) if self.exact_belief else 1
        p = s.prior
        if self.exact_belief:
            u = np.empty((n, 0))                 # no ensemble: the posterior is exact
            prior_mean, prior_sd = np.full(n, p.log_mean), np.full(n, p.log_sd)
        else:
            u = esmda.prior_log_ensemble(p.median, p.geometric_sd, n, self.members, rng)
            prior_mean, prior_sd = u.mean(axis=1), u.std(axis=1)
        state = Flights(x=cells[:, 0].copy(), y=cells[:, 1].copy(), t=np.zeros(n, np.int64),
                        log_flux=u, mean=prior_mean.copy(), sd=prior_sd.copy(),
                        prior_mean=prior_mean, prior_sd=prior_sd, true_flux=true_flux,
                        steps=np.zeros(n, np.int64), info=np.zeros((n, C)),
                        score=np.zeros((n, C)), source=src_index, weather=weather,
                        kernels=kernels)
        self._observe(state, rng)
        return state

    def _source_index(self, source, n: int, rng: np.random.Generator) -> np.ndarray:
        if source is None:
            return rng.integers(0, len(self.candidates), size=n).astype(np.int64)
        cells = _per_flight("source", source, n, (2,), np.int64)
        if moves.off_grid(cells, self.nx, self.ny).any():   # flattened, (0, 10) would be (1, 0)
            raise ValueError(f"true source cells must lie in the {self.nx} x {self.ny} grid")
        flat = self.candidates[:, 0] * self.ny + self.candidates[:, 1]
        lookup = np.full(self.nx * self.ny, -1, np.int64)
        lookup[flat] = np.arange(len(flat))
        idx = lookup[cells[:, 0] * self.ny + cells[:, 1]]
        if np.any(idx < 0):
            raise ValueError("true source cells must be candidate cells")
        return idx

    # -- what a policy sees ------------------------------------------------------------------
    def observation(self, state: Flights) -> Observation:
        """The policy's view of ``state`` (read-only views, no copies, no truth)."""
        v = _read_only
        return Observation(v(state.x), v(state.y), v(state.t), self.horizon, v(state.log_flux),
                           v(state.mean), v(state.sd), v(state.prior_mean), v(state.prior_sd),
                           state.weather, v(state.kernels),
                           v(self.candidates) if self.exact_belief else None, state.posterior)

    def action_mask(self, state: Flights) -> np.ndarray:
        """Available moves of every flight, shape (flights, 5) bool."""
        return moves.available_actions(state.x, state.y, self.nx, self.ny)

    # -- step --------------------------------------------------------------------------------
    def destinations(self, state: Flights, actions) -> tuple[np.ndarray, np.ndarray]:
        """Cells the actions lead to: moves (unavailable ones hover) and transits.

        Raises
        ------
        ContractError
            An action outside ``0 .. n_actions - 1`` or a batch of the wrong shape (a
            ``ValueError`` too).
        """
        if actions is None:
            raise ContractError(f"`actions` must be integers shaped ({state.size},), got None",
                                of="actions")
        a = np.asarray(actions)
        if a.shape != (state.size,) or not np.issubdtype(a.dtype, np.integer):
            raise ContractError(f"`actions` must be integers shaped ({state.size},), got "
                                f"{a.dtype} {a.shape}", of="actions")
        a = a.astype(np.int64, copy=False)
        if np.any((a < 0) | (a >= self.n_actions)):
            raise ContractError("actions must be 0-4 (" + ", ".join(
                f"{i} {n}" for i, n in enumerate(moves.ACTIONS)) + f") or transits "
                f"{moves.N_MOVES}-{self.n_actions - 1} (model.grid.transit_action)",
                of="actions")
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

        Parameters
        ----------
        state : Flights
            The batch, shape (flights,) per field; updated in place. Flights already at the
            last observation must be reset first.
        actions : array_like of int, shape (flights,)
            Each flight's action: a move of :data:`fluxpilot.model.grid.ACTIONS` (0-4) or a
            transit (:func:`fluxpilot.model.grid.transit_action`).
        rng : numpy.random.Generator
            The observation noise and the ES-MDA perturbations.

        Returns
        -------
        ndarray, shape (flights,), or None
            The reward of each flight for this step (None without a reward).
        """
        if np.any(state.t >= self.horizon - 1):
            raise ValueError("a flight has taken all its observations; reset it first")
        x, y = self.destinations(state, actions)
        state.x[:] = x
        state.y[:] = y
        state.t += 1
        previous_mean, previous_sd = state.mean, state.sd
        if state.weather is not None and self.scenario.weather.direction_drift_deg > 0:
            drift_direction(state.weather, self.scenario.weather.direction_drift_deg, rng)
            state.kernels = scenario_kernels(self.scenario, state.weather)
        self._observe(state, rng)
        if self.reward is None:
            return None
        p = self.scenario.prior
        v = _read_only
        return self.reward(Belief(v(state.log_flux), v(state.mean), v(state.sd),
                                  v(previous_mean), v(previous_sd), v(state.prior_mean),
                                  v(state.prior_sd), v(state.true_flux), state.posterior,
                                  v(state.source), v(state.info), v(state.score),
                                  (p.log_mean, p.log_sd), rng))

    def terminated(self, state: Flights) -> np.ndarray:
        """Whether each flight has taken its last observation, shape (flights,) bool."""
        return state.t >= self.horizon - 1

    def footprints(self, state: Flights) -> np.ndarray:
        """Footprint at each flight's cell of every candidate source (survey worlds), or of the
        one source (the paper's world): shape (flights, candidates)."""
        if self.paper_world:
            return self._k[state.x, state.y][:, None]
        return footprints_at(state.kernels, state.x, state.y,
                             self.candidates if self.exact_belief else self.candidates[:1])

    def _observe(self, state: Flights, rng: np.random.Generator) -> None:
        if self.paper_world:
            k = self._k[state.x, state.y]
            k_all = k[:, None]
        else:
            k_all = self.footprints(state)                        # (flights, candidates)
            k = k_all[np.arange(state.size), state.source]        # the true source's
        c = sensing.observe(state.true_flux, k, background_ppm=self.background,
                            sd_ppm=self.obs_sd, rng=rng)
        state.last_ppm = c
        # a footprint whose square underflows would add to S what it cannot add to I (the
        # paper's world keeps the sums for --exact too: a class-A edge cell's 2.6e-266)
        k_sums = usable_footprint(k_all)
        state.info += k_sums * k_sums / self.obs_var
        state.score += k_sums * (c - self.background)[:, None] / self.obs_var
        if self.exact_belief:
            from fluxpilot.inference.location import location_posterior

            p = self.scenario.prior
            # only the candidates this observation's footprint reaches changed their sums:
            # the others keep their results (the same numbers as recomputing them)
            previous = state.posterior
            post = location_posterior(state.info, state.score, prior_log_mean=p.log_mean,
                                      prior_log_sd=p.log_sd, previous=previous,
                                      changed=None if previous is None else k_sums > 0)
            state.posterior = post
            state.mean, state.sd = _marginal_moments(post)
            return
        an = esmda.esmda_update(state.log_flux, c, k, background_ppm=self.background,
                                obs_var=self.obs_var, iterations=self.iterations,
                                alpha=self.alpha, rng=rng, out=state.log_flux,
                                step_limit=self.step_limit)
        state.mean, state.sd = an.mean, an.sd
        state.steps = np.maximum(state.steps, an.steps)


def _marginal_moments(post) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sd of ln(flux) under the flux marginal of an exact posterior."""
    return post.marginal_mean_log, post.marginal_sd_log
