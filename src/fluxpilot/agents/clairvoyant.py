"""A clairvoyant teacher: one-cell moves chosen with the flight's truth in hand.

In a survey world with the source at an unknown cell, a policy sees only its belief. The
clairvoyant is told each flight's source cell and true flux: before every move it adds,
for each path of ``horizon`` one-cell moves, the path's observations in the flight's true
world at their expected values (the sensor's noise stays in the likelihood, not in the
draw; the weather held as it is) to the flight's running sums, as the dynamics add a
reading, and takes the first move of the path after which the exact posterior gives the
true cell the highest probability. A path that would leave the grid is not scored; among
equal paths the first in lexicographic order of the moves
(:data:`~fluxpilot.model.grid.ACTIONS`) wins.

No policy can fly like this in the field; it is a training device. PPO's actor imitates it
first (``PPOConfig.teacher = "clairvoyant"``): the actor sees only its observation, so what
it learns is the move the clairvoyant makes on average over the worlds its belief allows,
and PPO goes on from there (the "learning by cheating" scheme of Chen et al. 2019). In the
survey study's setting it did no better than infotaxis as the teacher (README). With
``horizon = 2`` it flies to 0.73-0.76 of infotaxis's final flux CRPS from the survey
study's named starts (``benchmarks/bench_oracle.py``); its cost is one exact posterior
of 25 rows per flight and move.

Each path is scored once, on its expected observations, not averaged over noise draws: a
prototype that averaged ln P(true cell) over 8 draws per path flew worse from the crosswind
and downwind starts (0.83 and 0.87 of infotaxis's CRPS against 0.75 and 0.76), at eight
times the cost.
"""

from __future__ import annotations

import numpy as np

from fluxpilot.agents.base import whole
from fluxpilot.config.scenario import Scenario
from fluxpilot.env.dynamics import Flights, SamplingDynamics
from fluxpilot.inference.location import add_observation, location_posterior
from fluxpilot.model import grid as moves
from fluxpilot.model.weather import footprints_at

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
        Flights looked ahead at once (memory: chunk x 5^horizon rows of candidates).
    """

    def __init__(self, scenario: Scenario, horizon: int = 2, chunk: int = 256):
        if scenario.paper_world or scenario.source.known:
            raise ValueError("the clairvoyant needs a survey scenario with the source at an "
                             "unknown cell")
        if whole(horizon) is None or horizon < 1:
            raise ValueError(f"`horizon` must be an integer >= 1, got {horizon!r}")
        if whole(chunk) is None or chunk < 1:
            raise ValueError(f"`chunk` must be an integer >= 1 (flights per batch), got {chunk!r}")
        self.horizon, self.chunk = int(horizon), int(chunk)
        self.name = CLAIRVOYANT
        dyn = SamplingDynamics(scenario, None)
        self.candidates, self.nx, self.ny = dyn.candidates, dyn.nx, dyn.ny
        self.horizon_obs, self.obs_var = dyn.horizon, dyn.obs_var

    def moves(self, flights: Flights) -> np.ndarray:
        """The first move of every flight's best path, shape (flights,) int64 indices into
        :data:`~fluxpilot.model.grid.ACTIONS`. ``flights`` is not changed; nothing random is
        drawn."""
        left = self.horizon_obs - 1 - flights.t                  # moves before the battery ends
        if np.any(left < 1):
            raise ValueError("a flight has taken all its observations")
        h = int(min(self.horizon, left.min()))
        # every path of h moves, in lexicographic order of the moves (the first best wins)
        paths = np.stack(np.meshgrid(*[np.arange(moves.N_MOVES)] * h, indexing="ij"),
                         axis=-1).reshape(-1, h)
        return np.concatenate([self._best(flights, np.arange(i, min(i + self.chunk,
                                                                     flights.size)), paths)
                               for i in range(0, flights.size, self.chunk)]
                              or [np.empty(0, dtype=np.int64)])

    def _best(self, f: Flights, which: np.ndarray, paths: np.ndarray) -> np.ndarray:
        n, P = which.size, len(paths)
        rows = np.repeat(which, P)                                # (flight, path) order
        x, y = f.x[rows], f.y[rows]
        kernels, source = f.kernels[rows], f.source[rows]
        # the path's observations at their expected values, k_true * flux above background,
        # added to the flight's running sums as the dynamics add a reading (weather held)
        signal = f.true_flux[rows]
        info, score = f.info[rows], f.score[rows]
        inside = np.ones(rows.size, dtype=bool)
        r = np.arange(rows.size)
        for s in range(paths.shape[1]):
            a = np.tile(paths[:, s], n)
            ok = moves.available_actions(x, y, self.nx, self.ny)[r, a]
            inside &= ok
            x, y = moves.move(x, y, np.where(ok, a, moves.HOVER))
            k = footprints_at(kernels, x, y, self.candidates)
            add_observation(info, score, k, k[r, source] * signal, self.obs_var)
        post = f.posterior
        mu0, s0, nodes, segment_nodes = post.settings
        p = location_posterior(info, score, prior_log_mean=mu0, prior_log_sd=s0,
                               log_prior=post.log_prior, nodes=nodes,
                               segment_nodes=segment_nodes).p[r, source]
        value = np.where(inside, np.log(np.maximum(p, 1e-300)), -np.inf).reshape(n, P)
        return paths[value.argmax(axis=1), 0].astype(np.int64)
