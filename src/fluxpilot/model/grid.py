"""The grid of cells and the drone's moves, defined once (with compiled twins for the kernels).

Cells are indexed ``(i, j)``, ``i`` along x (east) and ``j`` along y (north); cell ``(i, j)``
is the half-open square ``[i c, (i+1) c) x [j c, (j+1) c)`` of edge ``c`` m, centred at
``((i + 0.5) c, (j + 0.5) c)``.

Actions, as the authors' implementation numbers them: 0 ``+x``, 1 ``-x``, 2 ``+y``, 3 ``-y``,
4 ``hover``. A move that would leave the grid is *not available* (masked), never clipped.
Beside the five moves, a *transit* action ``N_MOVES + i ny + j`` flies to cell ``(i, j)``
wherever it is, without observing on the way: survey patterns whose observation points lie
further apart than one cell (the grid survey, a user's own path) use it; learners never do,
and it is not part of any action mask.

Every rule has a numpy form over arrays of flights and, where a compiled kernel needs it, a
numba twin beside it (``*_at`` functions, one flight at a time, ``inline="always"``); a test
checks that the two agree on every cell of several grid sizes.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["ACTIONS", "DX", "DY", "HOVER", "N_MOVES", "available_actions", "available_at",
           "cell_centres", "cell_of", "cell_runs", "centre_of", "edge_cells", "grid_cells",
           "is_transit", "move", "off_grid", "whole_indices",
           "moved_at", "pick_available", "pick_available_at", "source_cell", "transit_action",
           "transit_target"]

ACTIONS = ("+x", "-x", "+y", "-y", "hover")
"""Action names by index."""
N_MOVES = len(ACTIONS)
HOVER = 4
DX = np.array([1, -1, 0, 0, 0], dtype=np.int64)
"""Change of ``i`` of each move."""
DY = np.array([0, 0, 1, -1, 0], dtype=np.int64)
"""Change of ``j`` of each move."""


def off_grid(cells, nx: int, ny: int) -> np.ndarray:
    """Which of ``cells`` (array_like (n, 2), cell indices) lie off an ``nx`` x ``ny`` grid,
    shape (n,) bool (numpy would wrap a negative index round to the far edge).

    Examples
    --------
    >>> off_grid([(0, 0), (-1, 3), (9, 10)], 10, 10).tolist()
    [False, True, True]
    """
    c = np.asarray(cells).reshape(-1, 2)
    return (c[:, 0] < 0) | (c[:, 0] >= nx) | (c[:, 1] < 0) | (c[:, 1] >= ny)


def whole_indices(a: np.ndarray) -> bool:
    """Whether the array ``a`` holds cell indices: integers, or finite floats of whole values
    such as 2.0 (an empty one does), which a cast to int takes without cutting a fraction.

    Examples
    --------
    >>> whole_indices(np.array([2.0, 7.0])), whole_indices(np.array([2.7, 7.0]))
    (True, False)
    """
    return bool(a.size == 0 or np.issubdtype(a.dtype, np.integer) or (
        np.issubdtype(a.dtype, np.floating) and np.all(np.isfinite(a))
        and np.all(a == np.round(a))))


def grid_cells(cells, nx: int, ny: int, name: str = "cells") -> np.ndarray:
    """``cells`` (array_like (n, 2), or (2,) for one; integer cell indices, or floats of
    whole values) as an int64 array (n, 2), or a ValueError naming ``name`` where one is
    fractional or off the ``nx`` x ``ny`` grid (an index into an offset kernel would wrap
    round it, or truncate to another cell), or the array is shaped otherwise (a reshape
    would pair an (n, 4) array's columns across rows).

    Examples
    --------
    >>> grid_cells([(0, 9), (2, 7)], 10, 10).tolist()
    [[0, 9], [2, 7]]
    >>> grid_cells((2.0, 7.0), 10, 10).tolist()
    [[2, 7]]
    """
    c = np.asarray(cells)
    if not whole_indices(c):
        raise ValueError(f"`{name}` must hold integer cell indices, got {c.dtype} values"
                         + (" that are not whole" if c.dtype.kind == "f" else ""))
    if c.size and not (c.shape == (2,) or (c.ndim == 2 and c.shape[1] == 2)):
        raise ValueError(f"`{name}` must be shaped (n, 2), one (x, y) per cell, or (2,) for "
                         f"one, got shape {c.shape}")
    c = c.reshape(-1, 2)
    off = off_grid(c, nx, ny)           # before the cast, which would wrap 1e20
    if off.any():
        x, y = (float(v) for v in c[int(np.argmax(off))])
        raise ValueError(f"`{name}` holds ({x:g}, {y:g}), off the {nx} x {ny} grid: 0 <= x < "
                         f"{nx}, 0 <= y < {ny}")
    return c.astype(np.int64)


# -- moves -----------------------------------------------------------------------------------

def available_actions(x, y, nx: int, ny: int) -> np.ndarray:
    """Which moves keep each flight on the grid, shape ``x.shape + (5,)`` bool (hover always).

    Examples
    --------
    >>> available_actions(0, 9, 10, 10).tolist()    # the paper's upwind corner
    [True, False, False, True, True]
    """
    x = np.asarray(x)
    y = np.asarray(y)
    return np.stack([x < nx - 1, x > 0, y < ny - 1, y > 0, np.ones_like(x, dtype=bool)], axis=-1)


@njit(inline="always")
def available_at(x, y, a, nx, ny):
    """Compiled twin of :func:`available_actions` for one flight and one move."""
    if a == 0:
        return x < nx - 1
    if a == 1:
        return x > 0
    if a == 2:
        return y < ny - 1
    if a == 3:
        return y > 0
    return True


def move(x, y, a) -> tuple[np.ndarray, np.ndarray]:
    """Cells after moves ``a`` (0-4) from ``(x, y)``; no check of availability."""
    a = np.asarray(a)
    return np.asarray(x) + DX[a], np.asarray(y) + DY[a]


@njit(inline="always")
def moved_at(x, y, a):
    """Compiled twin of :func:`move` for one flight."""
    if a == 0:
        return x + 1, y
    if a == 1:
        return x - 1, y
    if a == 2:
        return x, y + 1
    if a == 3:
        return x, y - 1
    return x, y


def pick_available(mask: np.ndarray, u) -> np.ndarray:
    """A uniform choice among the available moves: the ``floor(u n)``-th of the ``n`` available.

    Parameters
    ----------
    mask : ndarray of bool, shape (flights, 5)
        Available moves (:func:`available_actions`).
    u : array_like, shape (flights,)
        Uniform numbers on [0, 1).

    Returns
    -------
    ndarray of int64, shape (flights,)
    """
    mask = np.asarray(mask, dtype=bool)
    k = np.floor(np.asarray(u) * mask.sum(axis=1)).astype(np.int64)
    return np.argmax(np.cumsum(mask, axis=1) > k[:, None], axis=1).astype(np.int64)


@njit(inline="always")
def pick_available_at(x, y, nx, ny, u):
    """Compiled twin of :func:`pick_available` for one flight."""
    n_avail = 0
    for a in range(5):
        if available_at(x, y, a, nx, ny):
            n_avail += 1
    pick = int(u * n_avail)
    for a in range(5):
        if available_at(x, y, a, nx, ny):
            if pick == 0:
                return a
            pick -= 1
    return 4


def transit_action(i, j, ny: int):
    """The action that flies to cell ``(i, j)`` and observes there: ``N_MOVES + i ny + j``."""
    return N_MOVES + np.asarray(i, dtype=np.int64) * ny + np.asarray(j, dtype=np.int64)


def is_transit(a) -> np.ndarray:
    """Whether actions are transits (>= ``N_MOVES``) rather than one-cell moves."""
    return np.asarray(a) >= N_MOVES


def transit_target(a, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell ``(i, j)`` a transit action flies to; the inverse of :func:`transit_action`."""
    flat = np.asarray(a, dtype=np.int64) - N_MOVES
    return flat // ny, flat % ny


# -- cells -----------------------------------------------------------------------------------

def edge_cells(nx: int, ny: int) -> np.ndarray:
    """The cells on the grid's border, shape (n, 2), in row-major order (36 on 10 x 10).

    Examples
    --------
    >>> len(edge_cells(10, 10)), edge_cells(3, 3).tolist()[:4]
    (36, [[0, 0], [0, 1], [0, 2], [1, 0]])
    """
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    edge = (i == 0) | (i == nx - 1) | (j == 0) | (j == ny - 1)
    return np.stack([i[edge], j[edge]], axis=1)


def cell_centres(nx: int, ny: int, cell_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre coordinates (m) of every cell, each shaped (nx, ny) and indexed ``[i, j]``."""
    return centre_of(*np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"),
                     cell_size_m=cell_size_m)


def centre_of(i, j, *, cell_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre (m) of cells ``(i, j)``: ``((i + 0.5) c, (j + 0.5) c)``.

    Examples
    --------
    >>> [float(v) for v in centre_of(2, 7, cell_size_m=100.0)]
    [250.0, 750.0]
    """
    return ((np.asarray(i, dtype=float) + 0.5) * cell_size_m,
            (np.asarray(j, dtype=float) + 0.5) * cell_size_m)


def cell_of(x, y, *, cell_size_m: float, nx: int | None = None, ny: int | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """Cell ``(i, j)`` containing points ``(x, y)`` (m); with ``nx``, ``ny`` clamped to the grid.

    The clamp guards only against rounding at the far edges (a point at ``x = nx c - 1e-13``
    may round onto the edge); points outside the domain are the caller's to refuse.

    Examples
    --------
    >>> [int(v) for v in cell_of(150.0, 850.0, cell_size_m=100.0)]   # the paper's source
    [1, 8]
    """
    i = np.floor_divide(np.asarray(x, dtype=float), cell_size_m).astype(np.int64)
    j = np.floor_divide(np.asarray(y, dtype=float), cell_size_m).astype(np.int64)
    if nx is not None:
        i = np.minimum(i, nx - 1)
    if ny is not None:
        j = np.minimum(j, ny - 1)
    return i, j


def cell_runs(i, j) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The runs of one cell in a sequence of cells ``(i, j)`` (n,): a drone's visits in its
    readings' cells, a plan's waypoints in its observations'. Returns ``(new, run, start)``:
    whether each item begins a run (n,), its run's index (n,), and each run's first item
    (runs,).

    Examples
    --------
    >>> new, run, start = cell_runs(np.array([1, 1, 2, 2, 1]), np.zeros(5, int))
    >>> new.tolist(), run.tolist(), start.tolist()
    ([True, False, True, False, True], [0, 0, 1, 1, 2], [0, 2, 4])
    """
    i, j = np.asarray(i), np.asarray(j)
    new = np.ones(i.size, dtype=bool)
    new[1:] = (i[1:] != i[:-1]) | (j[1:] != j[:-1])
    return new, np.cumsum(new) - 1, np.flatnonzero(new)


def source_cell(scenario) -> tuple[int, int]:
    """The cell that contains a scenario's source.

    Examples
    --------
    >>> from fluxpilot.config.scenario import PAPER
    >>> source_cell(PAPER)
    (1, 8)
    """
    i, j = cell_of(scenario.source.x_m, scenario.source.y_m,
                   cell_size_m=scenario.grid.cell_size_m)
    return int(i), int(j)
