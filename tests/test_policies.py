"""Policies: the information-optimal DP against brute force, and the baselines' paths."""

import itertools

import numpy as np
import pytest

from fluxpilot.env.dynamics import DX, DY, available_actions
from fluxpilot.errors import FluxpilotError
from fluxpilot.agents.baselines import (get_policy, grid_survey_cells, plan_information_path,
                                shortest_path_to)
from fluxpilot.config.scenario import PAPER


def _all_paths(nx, ny, start, T):
    """Every one-cell-move path of T observations from start (brute force)."""
    paths = [[tuple(start)]]
    for _ in range(T - 1):
        grown = []
        for p in paths:
            x, y = p[-1]
            avail = available_actions(x, y, nx, ny)
            for a in range(5):
                if avail[a]:
                    grown.append(p + [(x + int(DX[a]), y + int(DY[a]))])
        paths = grown
    return paths


def _value(w, path):
    return sum(w[c] for c in path)


@pytest.mark.parametrize("seed", range(5))
def test_dp_matches_brute_force_on_random_footprints(seed):
    rng = np.random.default_rng(seed)
    w = rng.uniform(0, 1, size=(3, 4))
    start = (int(rng.integers(3)), int(rng.integers(4)))
    best = max(_value(w, p) for p in _all_paths(3, 4, start, 6))
    path = plan_information_path(w, start, 6)
    assert path[0] == start and len(path) == 6
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) <= 1 for a, b in itertools.pairwise(path))
    assert _value(w, path) == pytest.approx(best, rel=1e-12)


def test_dp_known_answers():
    # one bright cell: go there by a shortest path and stay
    w = np.zeros((5, 5))
    w[4, 4] = 1.0
    path = plan_information_path(w, (0, 0), 10)
    assert path[8:] == [(4, 4), (4, 4)] and path.count((4, 4)) == 2
    # a bright cell out of reach is ignored for a reachable dimmer one
    w = np.zeros((1, 9))
    w[0, 8], w[0, 1] = 10.0, 1.0
    assert plan_information_path(w, (0, 0), 4) == [(0, 0), (0, 1), (0, 1), (0, 1)]
    # two cells worth staying at: the DP weighs the walk between them
    w = np.zeros((1, 5))
    w[0, 0], w[0, 4] = 1.0, 1.5
    assert plan_information_path(w, (0, 0), 6) == [(0, 0)] * 6          # 6 x 1 > 1 + 1 x 1.5
    assert plan_information_path(w, (0, 0), 12).count((0, 4)) == 8       # 1 + 8 x 1.5 > 12 x 1
    # ties go to the lowest action index (+x before +y before hover)
    assert plan_information_path(np.ones((2, 2)), (0, 0), 2) == [(0, 0), (1, 0)]


def test_optimal_policy_on_the_paper_scenario():
    p = get_policy("optimal")
    for name, moves in (("upwind", 4), ("crosswind", 9), ("downwind", 14)):
        path = p.path(PAPER.starts[name])
        assert path[moves] == (2, 7) and path[moves:] == [(2, 7)] * (16 - moves)


def test_tomax_goes_along_x_first_then_hovers():
    assert shortest_path_to((0, 0), (2, 1), 6) == [(0, 0), (1, 0), (2, 0), (2, 1), (2, 1), (2, 1)]
    path = get_policy("tomax").path(PAPER.starts["downwind"])
    assert path[14:] == [(2, 7), (2, 7)]


def test_grid_survey_is_spread_over_the_domain():
    cells = grid_survey_cells(10, 10, 16)
    assert len(set(cells)) == 16
    assert {c[0] for c in cells} == {1, 3, 6, 8} == {c[1] for c in cells}
    assert cells[:4] == [(1, 1), (3, 1), (6, 1), (8, 1)] and cells[4] == (8, 3)
    assert get_policy("grid").path((0, 9)) == get_policy("grid").path((9, 0))  # start ignored
    assert len(grid_survey_cells(7, 12, 9)) == 9


def test_random_walks_only_take_available_moves():
    p = get_policy("random")
    assert p.path((0, 0)) is None and not p.deterministic
    walks = p.random_paths((0, 0), 2000, np.random.default_rng(0))
    assert walks.shape == (2000, 16, 2)
    step = np.abs(np.diff(walks, axis=1)).sum(axis=2)
    assert np.all(step <= 1)
    assert walks.min() >= 0 and walks.max() <= 9
    # uniform over the 3 available actions at the corner (0, 0): +x, +y, hover
    first = walks[:, 1] - walks[:, 0]
    counts = [np.sum((first == d).all(axis=1)) for d in ([1, 0], [0, 1], [0, 0])]
    assert sum(counts) == 2000 and min(counts) > 560


def test_unknown_policy_lists_the_names():
    with pytest.raises(FluxpilotError, match="grid, tomax, random, optimal"):
        get_policy("zigzag")
