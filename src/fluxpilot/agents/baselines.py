"""Baseline policies, by name: the survey lattice, the plume follower, a random walk, the
information-optimal planner, and a user's own path.

========== ===================================================================================
name       what it does
========== ===================================================================================
grid       a survey of the domain: a lattice of ``observations`` points (4 x 4 on the paper
           grid at x, y in {1, 3, 6, 8}) flown row by row as a lawnmower, the same whatever
           the start; it flies to its first point before observing, and transits between
           points without observing
tomax      follows the plume to the cell of highest expected concentration, then hovers:
           among the moves that shorten the (Manhattan) distance to that cell it takes the one
           into the neighbour of higher expected concentration (lowest action index on ties);
           in a survey the expected concentration is the flight's, on its current posterior
infotaxis  a survey's: the move of most expected information about (location, flux)
           (:mod:`fluxpilot.agents.infotaxis`); ``infotaxis-hop`` flies to the cell of most
           within the grid survey's hop (transits), ``infotaxis-global`` one move toward the
           cell of most anywhere, ``infotaxis-path`` the first move of the path of 3 moves
           whose observations together carry the most
random     uniform over the available one-cell moves (hover included)
optimal    the one-cell-move path that maximises the information about the flux (the
           dynamic program of :mod:`fluxpilot.agents.planners`), acted on closed loop
path       a given list of observation cells (:class:`PathPolicy`, ``path:FILE`` on the
           command line)
========== ===================================================================================

All act through the protocol of :mod:`fluxpilot.agents.base` on whole batches of flights.
"""

from __future__ import annotations

import numpy as np

from fluxpilot.agents.base import BasePolicy, check_in_table, register_policy
from fluxpilot.agents.infotaxis import (GlobalInfotaxis, HopInfotaxis, Infotaxis,
                                        PathInfotaxis, expected_concentration)
from fluxpilot.agents.planners import best_move, grid_survey_cells, information_values
from fluxpilot.config.scenario import Scenario
from fluxpilot.env.dynamics import Observation, check_one_source
from fluxpilot.errors import FluxpilotError
from fluxpilot.model import grid as moves
from fluxpilot.model.footprint import Footprint, scenario_footprint

__all__ = ["GridSurvey", "InformationOptimal", "PathPolicy", "PlumeFollower", "RandomWalk",
           "toward"]


class PathPolicy(BasePolicy):
    """Fly a fixed list of observation cells: one-cell moves where they are adjacent (or the
    same cell), transits where they are not.

    Parameters
    ----------
    cells : array_like of int, shape (observations, 2)
        Cell of every observation, the first included; its length must be the flight's
        observation budget.
    scenario : Scenario
    name : str

    Raises
    ------
    FluxpilotError
        A cell off the grid or not of whole indices, cells not shaped (observations, 2), or
        a path of another length than the budget.
    """

    cell_and_time_only = True

    def __init__(self, cells, scenario: Scenario, name: str = "path"):
        g, T = scenario.grid, scenario.flight.observations
        raw = np.asarray(cells)
        if not moves.whole_indices(raw):
            # a cast had cut 2.7 down to 2
            raise FluxpilotError(f"the path's cells must be integer cell indices (x, y), got "
                                 f"{raw.dtype} values")
        if raw.size and (raw.ndim != 2 or raw.shape[1] != 2):
            # a reshape had paired an (8, 4) array's columns across rows
            raise FluxpilotError(f"the path's cells must be shaped (observations, 2): one "
                                 f"(x, y) per observation, got shape {raw.shape}")
        if len(raw) != T:
            raise FluxpilotError(f"the path has {len(raw)} observations; the scenario's flight "
                                 f"takes {T} (flight.observations): give exactly {T} cells")
        off = moves.off_grid(raw, g.nx, g.ny)        # before the cast, which wraps 1e20
        if off.any():
            n = int(np.argmax(off))
            raise FluxpilotError(f"observation {n + 1} of the path, cell ({raw[n, 0]:g}, "
                                 f"{raw[n, 1]:g}), leaves the grid: 0 <= x < {g.nx}, "
                                 f"0 <= y < {g.ny}")
        c = raw.astype(np.int64)
        self.cells = c
        self.name = name
        self._ny = g.ny
        step = np.abs(np.diff(c, axis=0)).sum(axis=1)
        # the one-cell move of each offset (dx + 1, dy + 1); -1 where no move is one
        self._move_at = np.full((3, 3), -1, dtype=np.int64)
        self._move_at[moves.DX + 1, moves.DY + 1] = np.arange(moves.N_MOVES)
        self.transits = int(np.sum(step > 1))
        """Steps between observations that are not one-cell moves (flown without observing)."""

    def reset(self, starts, mask=None):
        return np.broadcast_to(self.cells[0], np.shape(starts)).astype(np.int64)

    def act(self, observation: Observation, action_mask, rng):
        # toward the path's next cell from wherever the drone is: on the path, the move to
        # it where it is one cell away, else a transit; off it (a field log read by `next`)
        # the move or transit that reaches the path again; after the last cell, hover
        t = np.asarray(observation.t)
        last = t >= len(self.cells) - 1
        nxt = self.cells[np.minimum(t + 1, len(self.cells) - 1)]
        dx, dy = nxt[..., 0] - observation.x, nxt[..., 1] - observation.y
        one = np.abs(dx) + np.abs(dy) <= 1
        move = self._move_at[np.clip(dx, -1, 1) + 1, np.clip(dy, -1, 1) + 1]
        act = np.where(one, move, moves.transit_action(nxt[..., 0], nxt[..., 1], self._ny))
        return np.where(last, moves.HOVER, act).astype(np.int64)


class GridSurvey(PathPolicy):
    """The lawnmower survey lattice of :func:`~fluxpilot.agents.planners.grid_survey_cells`."""

    def __init__(self, scenario: Scenario):
        g = scenario.grid
        super().__init__(grid_survey_cells(g.nx, g.ny, scenario.flight.observations), scenario,
                         name="grid")


def toward(bright: np.ndarray, x, y) -> np.ndarray:
    """The move toward each flight's brightest cell: of the (at most two) moves that shorten
    the Manhattan distance to it, the one into the brighter neighbour (ties to the lowest
    action index); hover on arrival.

    Parameters
    ----------
    bright : ndarray, shape (flights, nx, ny)
        What to head for (an expected concentration, an expected information).
    x, y : ndarray (flights,) int
        The flights' cells.

    Returns
    -------
    ndarray (flights,) int64
    """
    F, nx, ny = bright.shape
    if F and bright.strides[0] == 0:
        # one map broadcast to every flight (the paper's world): reshaping it would copy
        # a (flights, cells) array, 37 GiB for 5,000 flights over 1000 x 1000 cells
        flat = np.full(F, int(bright[0].argmax()))
    else:
        flat = bright.reshape(F, -1).argmax(axis=1)
    tx, ty = flat // ny, flat % ny
    f = np.arange(F)
    ax = np.where(tx > x, 0, np.where(tx < x, 1, -1))           # the x move toward it
    ay = np.where(ty > y, 2, np.where(ty < y, 3, -1))           # the y move toward it
    kx = np.where(ax >= 0, bright[f, np.clip(x + np.sign(tx - x), 0, nx - 1), y], -np.inf)
    ky = np.where(ay >= 0, bright[f, x, np.clip(y + np.sign(ty - y), 0, ny - 1)], -np.inf)
    # x moves (0, 1) come before y moves (2, 3): >= gives ties to the lower index
    a = np.where(ax < 0, ay, np.where(ay < 0, ax, np.where(kx >= ky, ax, ay)))
    return np.where(a < 0, moves.HOVER, a).astype(np.int64)


class PlumeFollower(BasePolicy):
    """``tomax``: toward the cell of highest expected concentration through the plume.

    Among the (at most two) moves that shorten the Manhattan distance to the hotspot, the one
    into the neighbour with the larger expected concentration; ties to the lowest action
    index; hover on arrival. In the paper's world the expected concentration is the
    footprint's; in a survey it is each flight's, under its weather and its current posterior
    over the source's cell (:func:`~fluxpilot.agents.infotaxis.expected_concentration`), so
    the target moves as the belief does.

    Parameters
    ----------
    footprint : Footprint or None
        The paper world's footprint; ``None`` in a survey.
    source : (int, int), optional
        A survey's known source cell (for a source at an unknown cell the posterior decides).
    """

    name = "tomax"

    def __init__(self, footprint: Footprint | None, source: tuple[int, int] | None = None):
        self.k = None if footprint is None else footprint.of(0)
        self.source = source

    def act(self, observation: Observation, action_mask, rng):
        x, y = observation.x, observation.y
        if self.k is not None:
            check_in_table("tomax", self.k.shape, x, y)
            bright = np.broadcast_to(self.k, (observation.size,) + self.k.shape)
        elif observation.posterior is not None:
            bright = expected_concentration(observation)
        else:                      # a known source under the flight's weather
            K = observation.kernels
            nx, ny = (K.shape[1] + 1) // 2, (K.shape[2] + 1) // 2
            bright = K[:, nx - 1 - self.source[0]:2 * nx - 1 - self.source[0],
                       ny - 1 - self.source[1]:2 * ny - 1 - self.source[1]]
        return toward(bright, x, y)


class RandomWalk(BasePolicy):
    """Uniform over the available one-cell moves, hover included."""

    name = "random"
    deterministic = False

    def act(self, observation: Observation, action_mask, rng):
        return moves.pick_available(action_mask, rng.random(observation.size))


class InformationOptimal(BasePolicy):
    """``optimal``: the dynamic program maximising the summed Fisher information
    ``k^2 / sigma^2`` of the flight, acted on closed loop from its value table."""

    name = "optimal"
    cell_and_time_only = True          # its value table is over (time, cell)

    def __init__(self, scenario: Scenario, footprint: Footprint):
        w = footprint.of(0) ** 2 / scenario.sensor.observation_sd_ppm ** 2
        self.values = information_values(w, scenario.flight.observations)   # (T, nx, ny)

    def act(self, observation: Observation, action_mask, rng):
        T, nx, ny = self.values.shape
        check_in_table("optimal", (nx, ny, T), observation.x, observation.y, observation.t)
        t_next = np.minimum(observation.t + 1, T - 1)
        if np.all(t_next == t_next[0]):   # a batch steps together: one table slice
            return best_move(self.values[t_next[0]], observation.x, observation.y, action_mask)
        return best_move(self.values[t_next], observation.x, observation.y, action_mask)


@register_policy("grid", "lawnmower survey of a lattice of points over the domain")
def _grid(scenario: Scenario, footprint: Footprint):
    return GridSurvey(scenario)


@register_policy("tomax", "follow the plume to the cell of highest expected concentration")
def _tomax(scenario: Scenario, footprint: Footprint | None):
    if footprint is None:        # the paper's world, but no footprint given (as optimal)
        footprint = scenario_footprint(scenario)
    return PlumeFollower(footprint, scenario.candidate_cells[0])


@register_policy("random", "uniform over the available one-cell moves")
def _random(scenario: Scenario, footprint: Footprint):
    return RandomWalk()


def _needs_paper_world(name: str, scenario: Scenario) -> None:
    """Refuse a planner on one known footprint where no one footprint is shared by every
    flight (the world check of ``optimal``; :func:`~fluxpilot.agents.base.get_policy` runs it)."""
    check_one_source(scenario)       # several sources: no planner flies them, whatever the weather
    if not scenario.paper_world:
        if scenario.source.known:    # a known source under weather that varies or drifts
            raise FluxpilotError(f"{name} plans on a known footprint: it needs the paper's "
                                 "world (a known source under steady weather), and this "
                                 "scenario's weather varies between flights or drifts within "
                                 "one (weather.direction_drift_deg > 0 or a distribution); "
                                 "here use tomax, grid, a path or a trained policy")
        raise FluxpilotError(f"{name} plans on a known footprint: it needs the paper's world "
                             "(a known source under steady weather); in a survey use "
                             "infotaxis")


@register_policy("optimal", "the path of most information about the flux (dynamic program)",
                 holds_table=True, world=_needs_paper_world)
def _optimal(scenario: Scenario, footprint: Footprint | None):
    if footprint is None:        # the paper's world, but no footprint given
        footprint = scenario_footprint(scenario)
    return InformationOptimal(scenario, footprint)


def _needs_unknown_source(name: str, scenario: Scenario) -> None:
    """Refuse a planner on the location posterior where the source's cell is known (the
    world check of the infotaxis planners)."""
    check_one_source(scenario)
    if scenario.source.known:
        where = ("in the paper's world use optimal" if scenario.paper_world else
                 "with a known source under varying weather use tomax, grid, a path or a "
                 "trained policy")
        raise FluxpilotError(f"{name} plans on a posterior over candidate cells: it needs a "
                             f'source at an unknown cell (source.location = "unknown"); {where}')


def _obs_var(scenario: Scenario) -> float:
    """The scenario's observation variance (ppm^2), for a planner on the location posterior."""
    return scenario.sensor.observation_sd_ppm ** 2


@register_policy("infotaxis", "greedy one-step expected information about (location, flux)",
                 world=_needs_unknown_source)
def _infotaxis(scenario: Scenario, footprint: Footprint | None):
    return Infotaxis(_obs_var(scenario))


def grid_survey_reach(scenario: Scenario) -> int:
    """The longest hop (Manhattan, cells) between consecutive points of the grid survey."""
    g = scenario.grid
    cells = np.array(grid_survey_cells(g.nx, g.ny, scenario.flight.observations))
    return max(1, int(np.abs(np.diff(cells, axis=0)).sum(axis=1).max(initial=1)))


@register_policy("infotaxis-hop", "infotaxis over every cell within the grid survey's hop",
                 world=_needs_unknown_source)
def _infotaxis_hop(scenario: Scenario, footprint: Footprint | None):
    return HopInfotaxis(_obs_var(scenario),
                        grid_survey_reach(scenario), scenario.grid.ny)


PATH_HORIZON = 3
"""Moves ``infotaxis-path`` looks ahead (5^3 = 125 paths a step)."""


@register_policy("infotaxis-path", "the first move of the most informative path of 3 moves",
                 world=_needs_unknown_source)
def _infotaxis_path(scenario: Scenario, footprint: Footprint | None):
    return PathInfotaxis(_obs_var(scenario), PATH_HORIZON)


@register_policy("infotaxis-global", "toward the cell of most expected information, anywhere",
                 world=_needs_unknown_source)
def _infotaxis_global(scenario: Scenario, footprint: Footprint | None):
    return GlobalInfotaxis(_obs_var(scenario))
