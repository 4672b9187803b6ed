"""A clairvoyant teacher: one-cell moves chosen with the flight's truth in hand.

In a survey world with the source at an unknown cell, a policy sees only its belief. The
clairvoyant is told each flight's source cell and true flux: before every move it flies,
on copies of the flight, each path of ``horizon`` one-cell moves in the flight's true
world, its observations at their expected values (the sensor's noise stays in the
likelihood, not in the draw), and takes the first move of the path after which the belief
gives the true cell the highest probability. A path that would leave the grid is not
scored; among equal paths the first in the order of :data:`~fluxpilot.model.grid.ACTIONS`
wins.

No policy can fly like this in the field; it is a training device. PPO's actor imitates it
first (``PPOConfig.teacher = "clairvoyant"``): the actor sees only its observation, so what
it learns is the move the clairvoyant makes on average over the worlds its belief allows,
and PPO goes on from there (the "learning by cheating" scheme of Chen et al. 2019). With
``horizon = 2`` it flies to 0.73-0.76 of infotaxis's final flux CRPS from the survey
study's named starts (``benchmarks/bench_oracle.py``); its cost is 25 copies of every
flight per move.

Each path is scored once, on its expected observations, not averaged over noise draws: a
prototype that averaged ln P(true cell) over 8 draws per path flew worse from the crosswind
and downwind starts (0.83 and 0.87 of infotaxis's CRPS against 0.75 and 0.76), at eight
times the cost.
"""

from __future__ import annotations

import numpy as np

from fluxpilot.config.scenario import Scenario
from fluxpilot.env.dynamics import Flights, SamplingDynamics
from fluxpilot.model import grid as moves

__all__ = ["CLAIRVOYANT", "ClairvoyantTeacher"]

CLAIRVOYANT = "clairvoyant"
"""The teacher's name (``PPOConfig.teacher``; not a registered policy: it needs the truth)."""


class ClairvoyantTeacher:
    """The clairvoyant's moves for a batch of flights (module notes).

    Parameters
    ----------
    scenario : Scenario
        A survey scenario with the source at an unknown cell.
    horizon : int
        One-cell moves looked ahead (5^horizon paths per flight and move).
    chunk : int
        Flights looked ahead at once (memory: chunk x 5^horizon flight copies).
    """

    def __init__(self, scenario: Scenario, horizon: int = 2, chunk: int = 256):
        if scenario.paper_world or scenario.source.known:
            raise ValueError("the clairvoyant needs a survey scenario with the source at an "
                             "unknown cell")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"`horizon` must be an integer >= 1, got {horizon!r}")
        self.horizon, self.chunk = horizon, int(chunk)
        self.name = CLAIRVOYANT
        self._look = SamplingDynamics(scenario, None)
        # the paths' observations are their expected values: no noise is drawn (the draw is
        # scaled by this sd); the likelihood keeps the sensor's variance (obs_var)
        self._look.obs_sd = 0.0
        self._log_c = float(np.log(len(self._look.candidates)))

    def moves(self, flights: Flights, rng: np.random.Generator) -> np.ndarray:
        """The first move of every flight's best path, shape (flights,) int64 indices into
        :data:`~fluxpilot.model.grid.ACTIONS`. ``flights`` is not changed; ``rng`` is drawn
        from (by the dynamics' noise, scaled to zero), never used for a decision."""
        return np.concatenate([self._best(flights.select(np.arange(i, min(i + self.chunk,
                                                                            flights.size))),
                                          rng)
                               for i in range(0, flights.size, self.chunk)]
                              or [np.empty(0, dtype=np.int64)])

    def _best(self, f: Flights, rng: np.random.Generator) -> np.ndarray:
        dyn, n = self._look, f.size
        left = dyn.horizon - 1 - f.t                              # moves before the battery ends
        if np.any(left < 1):
            raise ValueError("a flight has taken all its observations")
        h = int(min(self.horizon, left.min()))
        # grow the paths one move at a time: the copies after the first s moves are shared by
        # all 5^(h-s) paths that begin with them
        copies, inside, first = f, np.ones(n, dtype=bool), np.zeros(n, dtype=np.int64)
        owner = np.arange(n)
        for s in range(h):
            k = copies.size
            copies = copies.select(np.repeat(np.arange(k), moves.N_MOVES))
            owner, inside = np.repeat(owner, moves.N_MOVES), np.repeat(inside, moves.N_MOVES)
            act = np.tile(np.arange(moves.N_MOVES), k)
            first = act if s == 0 else np.repeat(first, moves.N_MOVES)
            ok = dyn.action_mask(copies)[np.arange(copies.size), act]
            inside &= ok
            dyn.step(copies, np.where(ok, act, moves.HOVER), rng)
        p = copies.posterior.p[np.arange(copies.size), copies.source]
        value = np.where(inside, np.log(np.maximum(p, 1e-300)), -np.inf)
        # the copies are in (flight, path) order, the paths in lexicographic move order
        best = value.reshape(n, -1).argmax(axis=1)
        return first.reshape(n, -1)[np.arange(n), best].astype(np.int64)
