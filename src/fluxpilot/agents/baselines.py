"""Flight policies by name: trained runs, baselines and the information-optimal planner.

Every policy answers one question: at which cells does a flight from ``start`` take its
observations? Deterministic policies give one path of cells (the first at the start); the
``random`` policy gives one path per flight.

========== ===================================================================================
name       path
========== ===================================================================================
RUN folder greedy on the run's Q-table (ties to the lowest action index)
grid       a survey of the domain: a lattice of ``observations`` points (4 x 4 on the paper
           grid at x, y in {1, 3, 6, 8}) flown row by row as a lawnmower (along +x, back
           along -x one row up, ...), the same whatever the start; observations only at the
           lattice points
tomax      the shortest path to the cell of highest expected concentration, then hover
random     uniform over the available one-cell moves (hover included)
optimal    the one-cell-move path that maximises the information about the flux
========== ===================================================================================

The ``optimal`` planner: the forward model is linear in the flux and the noise Gaussian, so
an observation at cell ``c`` adds Fisher information ``k(c)^2 / sigma^2(c)`` about the flux
(times flux^2 in log-flux terms). Maximising the sum over a flight under the one-cell move rule
is a dynamic program over (cell, time) that needs no knowledge of the true flux
(:func:`plan_information_path`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluxpilot.model import plume
from fluxpilot.env.dynamics import DX, DY, available_actions
from fluxpilot.errors import FluxpilotError
from fluxpilot.config.scenario import Scenario

__all__ = ["BASELINES", "Policy", "get_policy", "grid_survey_cells", "plan_information_path",
           "shortest_path_to"]


def plan_information_path(weights, start, observations: int) -> list[tuple[int, int]]:
    """Path of one-cell moves (or hovers) maximising the summed per-cell weights.

    Dynamic programming over (cell, time): ``V[t, c] = w[c] + max_{c' reachable from c}
    V[t + 1, c']``. The first observation is at ``start``; ties go to the lowest action index
    (+x, -x, +y, -y, hover), as for the trained policies.

    Parameters
    ----------
    weights : array_like, shape (nx, ny)
        Value of one observation at each cell, e.g. ``footprint**2 / noise_variance``.
    start : (int, int)
        Cell of the first observation.
    observations : int
        Observations per flight (the path has this many cells).

    Returns
    -------
    list of (int, int)

    Examples
    --------
    A single bright cell two moves away: go there and stay.

    >>> w = np.zeros((3, 3)); w[2, 2] = 1.0
    >>> plan_information_path(w, (0, 2), 4)
    [(0, 2), (1, 2), (2, 2), (2, 2)]
    """
    w = np.asarray(weights, dtype=float)
    nx, ny = w.shape
    T = int(observations)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    avail = available_actions(i, j, nx, ny)                       # (nx, ny, 5)
    nxt_i = np.clip(i[..., None] + DX, 0, nx - 1)
    nxt_j = np.clip(j[..., None] + DY, 0, ny - 1)
    value = np.empty((T, nx, ny))
    value[T - 1] = w
    for t in range(T - 2, -1, -1):
        cont = np.where(avail, value[t + 1][nxt_i, nxt_j], -np.inf)  # (nx, ny, 5)
        value[t] = w + cont.max(axis=-1)
    x, y = (int(v) for v in start)
    path = [(x, y)]
    for t in range(1, T):
        cont = np.where(avail[x, y], value[t][nxt_i[x, y], nxt_j[x, y]], -np.inf)
        a = int(np.argmax(cont))       # first maximum: lowest action index
        x, y = x + int(DX[a]), y + int(DY[a])
        path.append((x, y))
    return path


def shortest_path_to(start, target, observations: int) -> list[tuple[int, int]]:
    """Shortest one-cell-move path to ``target``, then hover; moves in action order.

    At each step the first action in the order +x, -x, +y, -y that brings the flight closer
    is taken, so the path goes along x first.
    """
    x, y = (int(v) for v in start)
    tx, ty = (int(v) for v in target)
    path = [(x, y)]
    for _ in range(int(observations) - 1):
        if x != tx:
            x += 1 if tx > x else -1
        elif y != ty:
            y += 1 if ty > y else -1
        path.append((x, y))
    return path


def grid_survey_cells(nx: int, ny: int, observations: int) -> list[tuple[int, int]]:
    """Lattice of observation points spread over the domain, flown as a lawnmower.

    ``c = ceil(sqrt(n))`` columns and ``ceil(n / c)`` rows at evenly spaced cell indices from 1
    to nx-2 (ny-2), flown row by row from the south-west corner: along +x on the first row,
    back along -x on the next, and so on; the first ``n`` points are used. On the paper's
    10 x 10 grid with 16 observations: x, y in {1, 3, 6, 8}.

    Examples
    --------
    >>> grid_survey_cells(10, 10, 16)[:6]
    [(1, 1), (3, 1), (6, 1), (8, 1), (8, 3), (6, 3)]
    """
    n = int(observations)
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))

    def positions(size, count):
        lo, hi = (1, size - 2) if size >= 3 else (0, size - 1)
        return [int(v) for v in np.round(np.linspace(lo, hi, count))]

    xs, ys = positions(nx, cols), positions(ny, rows)
    cells = []
    for r, y in enumerate(ys):
        for x in (xs if r % 2 == 0 else xs[::-1]):
            cells.append((x, y))
    return cells[:n]


@dataclass(frozen=True)
class Policy:
    """A named flight policy.

    ``path(start)`` gives the deterministic path (a list of cells), or ``None`` for a random
    policy, whose flights come from ``random_paths``.
    """

    name: str
    scenario: Scenario
    kind: str
    q: np.ndarray | None = None

    @property
    def deterministic(self) -> bool:
        return self.kind != "random"

    def path(self, start) -> list[tuple[int, int]] | None:
        s = self.scenario
        g, T = s.grid, s.flight.observations
        if self.kind == "rl":
            from fluxpilot.agents.qlearning import greedy_path
            return greedy_path(self.q, start)[0]
        if self.kind == "grid":
            return grid_survey_cells(g.nx, g.ny, T)
        k = plume.unit_footprint(s)
        if self.kind == "tomax":
            target = np.unravel_index(int(np.argmax(k)), k.shape)
            return shortest_path_to(start, target, T)
        if self.kind == "optimal":
            return plan_information_path(k**2 / s.sensor.observation_sd_ppm**2, start, T)
        return None

    def random_paths(self, start, flights: int, rng: np.random.Generator) -> np.ndarray:
        """Random walks over the available moves, shape (flights, observations, 2)."""
        g, T = self.scenario.grid, self.scenario.flight.observations
        cells = np.empty((flights, T, 2), dtype=np.int64)
        x = np.full(flights, int(start[0]))
        y = np.full(flights, int(start[1]))
        cells[:, 0, 0], cells[:, 0, 1] = x, y
        for t in range(1, T):
            avail = available_actions(x, y, g.nx, g.ny)
            # a uniform choice among the available actions: the k-th available one
            k = np.floor(rng.random(flights) * avail.sum(axis=1)).astype(int)
            a = np.argmax(np.cumsum(avail, axis=1) > k[:, None], axis=1)
            x, y = x + DX[a], y + DY[a]
            cells[:, t, 0], cells[:, t, 1] = x, y
        return cells


BASELINES = ("grid", "tomax", "random", "optimal")


def get_policy(name: str, scenario: Scenario | None = None) -> Policy:
    """A baseline by name (on ``scenario``), or a trained run by its folder path.

    A run folder brings its own scenario; ``scenario`` then must be ``None`` or equal to it.
    """
    if name in BASELINES:
        from fluxpilot.config.scenario import PAPER
        return Policy(name, scenario or PAPER, name)
    p = Path(name)
    if p.is_dir():
        from fluxpilot.experiments.runs import load_run
        run = load_run(p)
        if scenario is not None and scenario != run.scenario:
            raise FluxpilotError(f"{p}: the run was trained on scenario {run.scenario.name!r}, "
                                 "which differs from the --scenario given; leave --scenario out")
        return Policy(f"rl-{run.config.reward}", run.scenario, "rl", q=run.q)
    raise FluxpilotError(f"unknown policy {name!r}: give a run folder written by "
                         f"`fluxpilot train` or one of: {', '.join(BASELINES)}")
