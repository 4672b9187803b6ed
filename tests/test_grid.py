"""The grid and its moves: the numpy rules and their compiled twins agree on every cell."""

import numpy as np
import pytest
from numba import njit

from fluxpilot.model import grid as g


@njit(cache=False)
def _compiled(nx, ny, u):
    avail = np.zeros((nx, ny, 5), dtype=np.bool_)
    moved = np.zeros((nx, ny, 5, 2), dtype=np.int64)
    pick = np.zeros((nx, ny, u.shape[0]), dtype=np.int64)
    for x in range(nx):
        for y in range(ny):
            for a in range(5):
                avail[x, y, a] = g.available_at(x, y, a, nx, ny)
                moved[x, y, a, 0], moved[x, y, a, 1] = g.moved_at(x, y, a)
            for k in range(u.shape[0]):
                pick[x, y, k] = g.pick_available_at(x, y, nx, ny, u[k])
    return avail, moved, pick


@pytest.mark.parametrize("nx, ny", [(10, 10), (1, 2), (2, 1), (3, 7), (13, 4)])
def test_numpy_rules_and_compiled_twins_agree_on_every_cell(nx, ny):
    u = np.linspace(0.0, 0.999999, 41)
    avail_c, moved_c, pick_c = _compiled(nx, ny, u)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    avail = g.available_actions(i, j, nx, ny)
    np.testing.assert_array_equal(avail, avail_c)
    a = np.arange(5)
    mx, my = g.move(i[..., None], j[..., None], a)
    np.testing.assert_array_equal(np.stack([mx, my], -1), moved_c)
    for k, uk in enumerate(u):
        picks = g.pick_available(avail.reshape(-1, 5), np.full(nx * ny, uk)).reshape(nx, ny)
        np.testing.assert_array_equal(picks, pick_c[:, :, k])
    # an available move never leaves the grid; hover is always available
    inside = (mx >= 0) & (mx < nx) & (my >= 0) & (my < ny)
    assert np.all(inside[avail]) and np.all(~inside[~avail]) and avail[..., 4].all()


def test_cells_centres_and_transits():
    x, y = g.cell_centres(10, 10, 100.0)
    assert (x[2, 7], y[2, 7]) == (250.0, 750.0)
    i, j = g.cell_of(x, y, cell_size_m=100.0)
    np.testing.assert_array_equal(i, np.arange(10)[:, None] + 0 * j)
    assert [int(v) for v in g.cell_of(999.9999999999999, 0.0, cell_size_m=100.0, nx=10)] == [9, 0]
    a = g.transit_action(np.array([3, 9]), np.array([4, 0]), 10)
    assert np.all(g.is_transit(a)) and not g.is_transit(4)
    tx, ty = g.transit_target(a, 10)
    assert tx.tolist() == [3, 9] and ty.tolist() == [4, 0]
    assert len(g.edge_cells(10, 10)) == 36 and len(g.edge_cells(1, 5)) == 5


def test_footprints_of_cells_off_the_grid_or_fractional_are_refused_not_wrapped():
    # an offset kernel's index wrapped round a source off the grid (a nonzero footprint where
    # the plume is 0) and truncated a fractional cell to its neighbour's
    from fluxpilot.agents.planners import plan_information_path
    from fluxpilot.model.footprint import candidate_footprints
    from fluxpilot.model.weather import footprints_at

    K = np.arange(19 * 19, dtype=float).reshape(19, 19)
    assert candidate_footprints(K, [(2, 3)])[0, 2, 3] == K[9, 9]
    for cells, said in (([(12, 3)], r"holds \(12, 3\), off the 10 x 10 grid"),
                        ([(-1, 3)], r"holds \(-1, 3\), off"),
                        ([(2.9, 3.9)], "must hold integer cell indices")):
        with pytest.raises(ValueError, match=said):
            candidate_footprints(K, cells)
        with pytest.raises(ValueError, match=said):
            footprints_at(K[None], np.array([0]), np.array([0]), cells)
    with pytest.raises(ValueError, match=r"must be shaped \(n, 2\).*got shape \(1, 4\)"):
        candidate_footprints(K, [[1, 2, 3, 4]])      # a reshape had made it two sources
    assert candidate_footprints(K, np.array([[2.0, 3.0]]))[0, 2, 3] == K[9, 9]   # whole floats
    with pytest.raises(ValueError, match="receptor cells"):
        footprints_at(K[None], np.array([10]), np.array([0]), [(2, 3)])
    w = np.zeros((3, 3))
    w[2, 2] = 1.0
    assert plan_information_path(w, (0, 2), 4) == [(0, 2), (1, 2), (2, 2), (2, 2)]
    bad = w.copy()
    bad[0, 0] = np.nan                  # argmax had flown to the NaN cell
    with pytest.raises(ValueError, match="non-finite"):
        plan_information_path(bad, (0, 2), 4)
    for start in ((7, 7), (-1, 2), (0.9, 2.9), (0, 2, 1, 1)):
        with pytest.raises(ValueError, match="`start`"):
            plan_information_path(w, start, 4)
    assert plan_information_path(w, (0.0, 2.0), 4)[-1] == (2, 2)
