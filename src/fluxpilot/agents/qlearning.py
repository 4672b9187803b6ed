"""Tabular Q-learning of the flight path, with a batch of flights stepping together.

The algorithm is Watkins' Q-learning with gamma = 1, a constant learning rate and
epsilon-greedy exploration over the *available* actions, epsilon = max(eps_min,
eps_start * decay**episode), the greedy choice breaking ties by the lowest action index.

Batches. ``batch`` flights run at once, all at the same time step. At each step every flight
chooses its action from the current table, the batch steps, and then every state-action pair
taken at that step gets one update toward the mean TD target of the flights that took it:
``Q(s, a) += lr (mean_f[r_f + gamma max_a' Q(s'_f, a')] - Q(s, a))``. With ``batch = 1`` this
is exactly the sequential algorithm. Averaging over the batch matters for this task: the
reward of one flight is noisy (it depends on that flight's noise and true flux) while the
value differences that decide the late-flight moves are small, and a flight-by-flight update
with a constant learning rate keeps about ten flights' worth of noise in every value.

The table is shaped (nx, ny, T, 5) with T = observations per flight; entries of actions that
would leave the grid are NaN and never read. :func:`train` reads top to bottom; the
per-flight work is in small compiled kernels.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numba import njit

from fluxpilot.agents.base import BasePolicy, check_in_table
from fluxpilot.config.scenario import Scenario
from fluxpilot.env.dynamics import Observation, SamplingDynamics
from fluxpilot.env.rewards import get_reward
from fluxpilot.errors import FluxpilotError, reduce_exception
from fluxpilot.model.grid import (ACTIONS, available_actions, available_at, moved_at,
                                  pick_available_at)

__all__ = ["DEFAULT_FINAL_EPSILON", "QLearningConfig", "QTablePolicy", "TrainingDiverged",
           "TrainingInterrupted", "TrainingState", "decay_reaching", "epsilon_at", "greedy_action",
           "greedy_path", "new_q_table", "new_training", "q_table_problem", "train"]

DEFAULT_FINAL_EPSILON = 0.1
"""By default epsilon decays to this value at the last training episode."""
MAX_EPISODES = 10**12
"""Most episodes (and flights per batch) a configuration may ask for: months of training."""


def decay_reaching(final_epsilon: float, episodes: int, start: float = 1.0) -> float:
    """Per-episode decay that takes epsilon from ``start`` to ``final_epsilon`` at the last
    episode (index ``episodes - 1``).

    Examples
    --------
    >>> round(decay_reaching(0.1, 1_500_000), 10)
    0.9999984649
    >>> round(decay_reaching(0.01, 1_500_001), 8)   # the paper-length schedule to 0.01
    0.99999693
    """
    return (final_epsilon / start) ** (1.0 / max(int(episodes) - 1, 1))


@dataclass(frozen=True)
class QLearningConfig:
    """Hyperparameters of one training run."""

    reward: str = "crps"
    """Reward name (see :data:`fluxpilot.env.rewards.REWARDS`)."""
    episodes: int = 1_500_000
    """Training episodes (flights)."""
    batch: int = 4096
    """Flights stepping together; 1 is the sequential algorithm."""
    learning_rate: float = 0.1
    gamma: float = 1.0
    """Discount factor."""
    epsilon_start: float = 1.0
    epsilon_min: float = 0.01
    epsilon_decay: float | None = None
    """Per-episode factor of the exploration rate; default: epsilon reaches
    :data:`DEFAULT_FINAL_EPSILON` (0.1) at the last episode (0.9999984649 for 1.5 million);
    1.0 (no decay) where ``epsilon_start`` is 0.1 or less."""
    seed: int = 0

    def __post_init__(self):
        get_reward(self.reward)
        for key, hi in (("episodes", MAX_EPISODES), ("batch", MAX_EPISODES)):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= hi:
                raise ValueError(f"`{key}` must be an integer from 1 to {hi:,}, got {v!r}")
        if not 0 <= self.epsilon_min <= self.epsilon_start <= 1:
            # before the default decay, which is derived from epsilon_start (a nan there
            # had been blamed on epsilon_decay, a key the user never set)
            raise ValueError("need 0 <= epsilon_min <= epsilon_start <= 1, got "
                             f"epsilon_min {self.epsilon_min!r}, epsilon_start "
                             f"{self.epsilon_start!r}")
        if self.epsilon_decay is None:
            object.__setattr__(self, "epsilon_decay", self.default_decay())
        if not 0 < self.epsilon_decay <= 1:
            raise ValueError(f"`epsilon_decay` must be in (0, 1], got {self.epsilon_decay}")
        if not 0 < self.learning_rate <= 1:
            raise ValueError(f"`learning_rate` must be in (0, 1], got {self.learning_rate}")
        if not 0 <= self.gamma <= 1:   # also refuses nan
            raise ValueError(f"`gamma` must be in [0, 1], got {self.gamma}")

    def default_decay(self) -> float:
        """The decay that takes epsilon from ``epsilon_start`` to
        :data:`DEFAULT_FINAL_EPSILON` at the last of ``episodes``; 1.0 (no decay) from a start
        already at or below it, which a decay could only raise (a start of 0 had divided by
        zero, one of 0.05 been refused for a decay of 1.0035 the user never set)."""
        if self.epsilon_start <= DEFAULT_FINAL_EPSILON:
            return 1.0
        return decay_reaching(DEFAULT_FINAL_EPSILON, self.episodes, self.epsilon_start)

    @property
    def budget_schedule(self) -> bool:
        """Whether ``epsilon_decay`` is the default for this budget, so that another number
        of episodes would want another decay."""
        return self.epsilon_start > DEFAULT_FINAL_EPSILON and \
            self.epsilon_decay == self.default_decay()


def epsilon_at(episode, config: QLearningConfig):
    """Exploration rate of (0-based) episode(s): max(eps_min, eps_start * decay**episode).

    Examples
    --------
    >>> cfg = QLearningConfig()
    >>> float(epsilon_at(0, cfg)), round(float(epsilon_at(1_499_999, cfg)), 4)
    (1.0, 0.1)
    """
    e = np.asarray(episode, dtype=float)
    return np.maximum(config.epsilon_min,
                      config.epsilon_start * np.exp(e * math.log(config.epsilon_decay)))


def new_q_table(nx: int, ny: int, horizon: int) -> np.ndarray:
    """Zero table shaped (nx, ny, horizon, 5) with NaN for the moves that leave the grid."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    avail = available_actions(i, j, nx, ny)                        # (nx, ny, 5)
    q = np.zeros((nx, ny, horizon, 5))
    q[np.broadcast_to(~avail[:, :, None, :], q.shape)] = np.nan
    return q


def q_table_problem(q, nx: int, ny: int, horizon: int) -> str | None:
    """What is wrong with ``q`` as a Q-table of an ``nx`` x ``ny`` grid and ``horizon``
    observations, in words; ``None`` if nothing.

    A table must be a float64 array shaped (nx, ny, horizon, 5) whose entries of the moves
    that stay on the grid are finite (those that leave it are never read). The compiled
    kernels index the table by cell and time without bounds checks, so every table from a
    file passes through here first.

    Examples
    --------
    >>> q = new_q_table(3, 2, 4)
    >>> q_table_problem(q, 3, 2, 4) is None
    True
    >>> q_table_problem(q[:2], 3, 2, 4)
    'shaped (2, 2, 4, 5), expected (3, 2, 4, 5) for this scenario'
    >>> q[1, 1, 2, 4] = np.inf
    >>> q_table_problem(q, 3, 2, 4)
    '1 non-finite value among the moves on the grid (first at cell (1, 1), t 2, action hover)'
    """
    expected = (int(nx), int(ny), int(horizon), 5)
    if not isinstance(q, np.ndarray):
        return f"not an array ({type(q).__name__})"
    if q.dtype != np.float64:
        return f"of dtype {q.dtype}, expected float64"
    if q.shape != expected:
        return f"shaped {q.shape}, expected {expected} for this scenario"
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    avail = np.broadcast_to(available_actions(i, j, nx, ny)[:, :, None, :], q.shape)
    bad = avail & ~np.isfinite(q)
    n = int(bad.sum())
    if n:
        x, y, t, a = (int(v) for v in np.argwhere(bad)[0])
        return (f"{n:,} non-finite value{'s' if n > 1 else ''} among the moves on the grid "
                f"(first at cell ({x}, {y}), t {t}, action {ACTIONS[a]})")
    return None


@njit(inline="always")
def _greedy(q, x, y, t, nx, ny):
    best = -1
    best_v = -np.inf
    for a in range(5):  # strictly larger wins, so ties go to the lowest index
        if available_at(x, y, a, nx, ny) and (best < 0 or q[x, y, t, a] > best_v):
            best = a
            best_v = q[x, y, t, a]
    return best


@njit(cache=True)
def _greedy_kernel(q, x, y, t, nx, ny, out):
    for f in range(x.shape[0]):
        out[f] = _greedy(q, x[f], y[f], t[f], nx, ny)


@njit(cache=True)
def _select_actions(q, x, y, t, epsilon, u_explore, u_pick, nx, ny, out):
    """Epsilon-greedy over the available actions.

    Flight f explores when ``u_explore[f] < epsilon[f]`` and then takes available action
    number ``floor(u_pick[f] * n_available)`` in index order; otherwise the greedy one.
    """
    for f in range(x.shape[0]):
        if u_explore[f] < epsilon[f]:
            out[f] = pick_available_at(x[f], y[f], nx, ny, u_pick[f])
        else:
            out[f] = _greedy(q, x[f], y[f], t[f], nx, ny)


@njit(cache=True)
def _update(q, x, y, t, a, r, x2, y2, lr, gamma, nx, ny, horizon, sums, counts):
    """One TD update per state-action pair of this time step, toward its flights' mean target.

    All flights of a batch are at the same time step, and the targets use the next step's
    values, which this call does not change. With one flight this is the textbook update
    ``Q += lr (r + gamma max Q' - Q)``. ``sums`` and ``counts`` are (nx, ny, 5) scratch.
    """
    sums[:] = 0.0
    counts[:] = 0.0
    for f in range(x.shape[0]):
        target = r[f]
        t2 = t[f] + 1
        if t2 < horizon - 1:  # the terminal state's values are 0 by definition
            best = -np.inf
            for b in range(5):
                if available_at(x2[f], y2[f], b, nx, ny) and q[x2[f], y2[f], t2, b] > best:
                    best = q[x2[f], y2[f], t2, b]
            target += gamma * best
        sums[x[f], y[f], a[f]] += target
        counts[x[f], y[f], a[f]] += 1.0
    step = t[0]
    for i in range(nx):
        for j in range(ny):
            for b in range(5):
                if counts[i, j, b] > 0:
                    old = q[i, j, step, b]
                    q[i, j, step, b] = old + lr * (sums[i, j, b] / counts[i, j, b] - old)


def greedy_action(q: np.ndarray, x, y, t) -> np.ndarray:
    """Greedy available action for each (x, y, t), ties to the lowest index, shape (n,).

    Raises ValueError for a cell or step outside the table (the compiled kernel does not
    check its indices: it would read other memory)."""
    x, y, t = (np.atleast_1d(np.asarray(v, dtype=np.int64)) for v in (x, y, t))
    check_in_table("the Q-table", q.shape[:3], x, y, t)
    out = np.empty(x.shape[0], dtype=np.int64)
    _greedy_kernel(np.ascontiguousarray(q), x, y, t, q.shape[0], q.shape[1], out)
    return out


def greedy_path(q: np.ndarray, start) -> tuple[list[tuple[int, int]], list[str]]:
    """Greedy flight from ``start`` (cell ``(x, y)``) on a Q-table ``q`` shaped
    ``(nx, ny, observations, 5)``: the cells of all observations and the actions' names."""
    nx, ny, horizon, _ = q.shape
    x, y = (int(v) for v in start)
    cells, actions = [(x, y)], []
    for t in range(horizon - 1):
        a = int(greedy_action(q, x, y, t)[0])
        x, y = moved_at(x, y, a)
        cells.append((x, y))
        actions.append(ACTIONS[a])
    return cells, actions


class QTablePolicy(BasePolicy):
    """Greedy on a Q-table (ties to the lowest action index): the trained tabular policy.

    Parameters
    ----------
    q : ndarray, shape (nx, ny, T, 5)
    name : str
    """

    cell_and_time_only = True

    def __init__(self, q: np.ndarray, name: str = "qlearning"):
        q = np.ascontiguousarray(q, dtype=float)
        # the compiled greedy pass indexes (x, y, t, action) without bounds checks: a table
        # of 3 actions had been read into the next time step's entries, one of 1 past its end
        if q.ndim != 4 or q.shape[3] != 5 or 0 in q.shape:
            raise ValueError(f"`q` must be shaped (nx, ny, T, 5): one value per cell, "
                             f"observation and move, got shape {q.shape}")
        self.q = q
        self.name = name

    def act(self, observation: Observation, action_mask, rng):
        return greedy_action(self.q, observation.x, observation.y, observation.t)


@dataclass
class TrainingState:
    """Everything needed to continue a training exactly where it stopped."""

    q: np.ndarray
    returns: np.ndarray
    """Sum of rewards of every episode so far (float64), shape (episodes_done,)."""
    episodes_done: int
    rng: np.random.Generator
    wall_time_s: float = 0.0
    """Training time so far, summed over resumed sessions (s)."""
    extra: dict = field(default_factory=dict)


class TrainingInterrupted(Exception):
    """Raised by :func:`train` on Ctrl-C or a stop request, carrying the state at the last
    completed batch."""

    __reduce__ = reduce_exception      # pickled whole: its __init__ takes no message

    def __init__(self, state: TrainingState):
        super().__init__(f"interrupted after {state.episodes_done} episodes")
        self.state = state


class TrainingDiverged(FluxpilotError):
    """The Q-table took non-finite values: the rewards overflowed. Carries the state."""

    def __init__(self, message: str, state: TrainingState):
        super().__init__(message)
        self.state = state


def new_training(scenario: Scenario, config: QLearningConfig) -> TrainingState:
    """A fresh state: zero table, no episodes, ``default_rng(config.seed)``."""
    g = scenario.grid
    return TrainingState(q=new_q_table(g.nx, g.ny, scenario.flight.observations),
                         returns=np.empty(0), episodes_done=0,
                         rng=np.random.default_rng(config.seed))


def _copy_rng(rng: np.random.Generator) -> np.random.Generator:
    return copy.deepcopy(rng)  # an independent generator in the same state


def train(scenario: Scenario, config: QLearningConfig, state: TrainingState | None = None, *,
          progress: Callable[[int, float, float], None] | None = None,
          checkpoint: Callable[[TrainingState], None] | None = None,
          checkpoint_every: int = 100_000,
          stop: Callable[[], bool] | None = None) -> TrainingState:
    """Train a Q-table; returns the final :class:`TrainingState`.

    Parameters
    ----------
    scenario, config
        The experiment and the hyperparameters.
    state : TrainingState, optional
        Continue from this state (a checkpoint); default a fresh one.
    progress : callable(episodes_done, epsilon, mean_recent_return), optional
        Called after every batch.
    checkpoint : callable(TrainingState), optional
        Called with a consistent state about every ``checkpoint_every`` episodes.
    checkpoint_every : int
        Episodes between checkpoints (100,000 by default).
    stop : callable() -> bool, optional
        Asked before every batch; when it returns true the training stops there. A caller
        whose signal handlers only set a flag (:func:`fluxpilot.experiments.signals.stop_on_signals`)
        passes the flag here, so that an interrupt never lands inside a batch or a file write.

    Raises
    ------
    TrainingInterrupted
        On a stop request or a KeyboardInterrupt, with the state at the end of the last
        completed batch.
    TrainingDiverged
        When a batch leaves a non-finite value in the table (the rewards overflowed), with
        the state before that batch.
    ValueError
        ``state`` is not one of this scenario's trainings (its table's shape), or has more
        episodes done than ``config.episodes``.
    """
    if state is None:
        state = new_training(scenario, config)
    dyn = SamplingDynamics(scenario, config.reward)
    nx, ny, horizon = dyn.nx, dyn.ny, dyn.horizon
    # a state carried over from another scenario or a longer training: the kernels index
    # the table without bounds checks
    problem = q_table_problem(state.q, nx, ny, horizon)
    if problem is not None:
        raise ValueError(f"the training state's Q-table is {problem}")
    if not 0 <= state.episodes_done <= config.episodes:
        raise ValueError(f"the training state has {state.episodes_done:,} episodes done, more "
                         f"than config.episodes = {config.episodes:,}")
    q, rng = state.q, state.rng
    returns = np.empty(config.episodes)
    returns[:state.episodes_done] = state.returns
    done = state.episodes_done
    next_checkpoint = (done // checkpoint_every + 1) * checkpoint_every
    started = time.perf_counter() - state.wall_time_s
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    off_grid = ~np.broadcast_to(available_actions(i, j, nx, ny)[:, :, None, :], q.shape)

    def snapshot() -> TrainingState:
        return TrainingState(q=q.copy(), returns=returns[:done].copy(), episodes_done=done,
                             rng=_copy_rng(rng), wall_time_s=time.perf_counter() - started)

    while done < config.episodes:
        if stop is not None and stop():
            raise TrainingInterrupted(snapshot())
        # Ctrl-C inside a batch rolls back to its start; after it, the batch counts.
        q_before, rng_before, done_before = q.copy(), _copy_rng(rng), done
        try:
            n = min(config.batch, config.episodes - done)
            eps = epsilon_at(np.arange(done, done + n), config)
            # -- reset: random edge start, random true flux, first observation assimilated
            flights = dyn.reset(n, rng)
            total = np.zeros(n)
            action = np.empty(n, dtype=np.int64)
            sums, counts = np.empty((nx, ny, 5)), np.empty((nx, ny, 5))
            for _ in range(horizon - 1):
                x, y, tt = flights.x.copy(), flights.y.copy(), flights.t.copy()
                # -- act: epsilon-greedy on the current table
                u = rng.random((2, n))
                _select_actions(q, x, y, tt, eps, u[0], u[1], nx, ny, action)
                # -- step: move, observe, assimilate, reward (a collapsed belief's reward is
                # inf or nan; the batch's check below names the cause, where numpy's
                # "divide by zero" had named nothing the user could act on)
                with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
                    r = dyn.step(flights, action, rng)
                total += r
                # -- learn: TD updates of this step's state-action pairs
                _update(q, x, y, tt, action, r, flights.x, flights.y, config.learning_rate,
                        config.gamma, nx, ny, horizon, sums, counts)
            if not (np.isfinite(q) | off_grid).all():  # a reward overflowed: stop here
                bad = int((~np.isfinite(q) & ~off_grid).sum())
                q, rng = q_before, rng_before
                lost = ~np.isfinite(total)
                if lost.any() and dyn.reward.at_fault(flights.mean[lost], flights.sd[lost]):
                    raise TrainingDiverged(
                        f"the Q-table took {bad:,} non-finite values in the batch after "
                        f"episode {done:,}: the reward {config.reward!r} was not finite (nan "
                        f"or inf) for {int(lost.sum()):,} flights whose beliefs are finite; a "
                        "reward must return finite numbers. Nothing non-finite was saved",
                        snapshot())
                raise TrainingDiverged(
                    f"the Q-table took {bad:,} non-finite values in the batch after episode "
                    f"{done:,}: the rewards overflowed. The ensemble cannot follow true fluxes "
                    f"this far from the prior (training.flux_min/flux_max against "
                    f"prior.median); nothing non-finite was saved", snapshot())
            returns[done:done + n] = total
            done += n
            state.episodes_done = done
            state.wall_time_s = time.perf_counter() - started
            if progress is not None:
                progress(done, float(eps[-1]), float(total[-min(n, 1000):].mean()))
            if checkpoint is not None and done >= next_checkpoint and done < config.episodes:
                checkpoint(TrainingState(q=q.copy(), returns=returns[:done].copy(),
                                         episodes_done=done, rng=_copy_rng(rng),
                                         wall_time_s=state.wall_time_s))
                next_checkpoint = (done // checkpoint_every + 1) * checkpoint_every
        except KeyboardInterrupt:
            if done == done_before:
                q, rng = q_before, rng_before
            raise TrainingInterrupted(snapshot()) from None
    state.returns = returns[:done]
    state.wall_time_s = time.perf_counter() - started
    return state

