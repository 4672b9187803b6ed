"""Path planners: the information-optimal dynamic program, shortest paths, the survey lattice.

The forward model is linear in the flux and the noise Gaussian, so an observation at cell
``c`` adds Fisher information ``k(c)^2 / sigma^2`` about the flux (times flux^2 in log-flux
terms), whatever the flux. Maximising the sum over a flight under the one-cell move rule is a
dynamic program over (time, cell) that needs no knowledge of the true flux:
``V[t, c] = w[c] + max_{c' reachable from c} V[t + 1, c']`` (:func:`information_values`).
"""

from __future__ import annotations

import numpy as np

from fluxpilot.model.grid import DX, DY, available_actions, grid_cells, move

__all__ = ["best_move", "grid_survey_cells", "information_values", "plan_information_path",
           "shortest_path_to"]


def _neighbours(nx: int, ny: int):
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    avail = available_actions(i, j, nx, ny)                       # (nx, ny, 5)
    # where a move is unavailable the clip keeps the index valid; its value is masked anyway
    return avail, np.clip(i[..., None] + DX, 0, nx - 1), np.clip(j[..., None] + DY, 0, ny - 1)


def information_values(weights, observations: int) -> np.ndarray:
    """Value table of the dynamic program: the best summed weight from (t, cell) on.

    Parameters
    ----------
    weights : array_like, shape (nx, ny)
        Value of one observation at each cell, e.g. ``footprint**2 / noise_variance``.
    observations : int
        Observations per flight, ``T``.

    Returns
    -------
    ndarray, shape (T, nx, ny)
        ``V[t, i, j]``: the weight of cell (i, j) observed at step t plus the best the
        remaining ``T - 1 - t`` observations can add.
    """
    w = np.asarray(weights, dtype=float)
    nx, ny = w.shape
    T = int(observations)
    avail, ni, nj = _neighbours(nx, ny)
    value = np.empty((T, nx, ny))
    value[T - 1] = w
    for t in range(T - 2, -1, -1):
        cont = np.where(avail, value[t + 1][ni, nj], -np.inf)    # (nx, ny, 5)
        value[t] = w + cont.max(axis=-1)
    return value


def best_move(values_next: np.ndarray, x, y, mask: np.ndarray) -> np.ndarray:
    """The available move into the cell of highest value, ties to the lowest action index.

    Parameters
    ----------
    values_next : ndarray, shape (flights, nx, ny) or (nx, ny)
        Value of each cell at the next step.
    x, y : ndarray (flights,) int
    mask : ndarray (flights, 5) bool

    Returns
    -------
    ndarray (flights,) int64
    """
    nx, ny = values_next.shape[-2:]
    a = np.arange(5)
    x2, y2 = move(np.asarray(x)[:, None], np.asarray(y)[:, None], a[None, :])
    x2, y2 = np.clip(x2, 0, nx - 1), np.clip(y2, 0, ny - 1)
    if values_next.ndim == 2:
        v = values_next[x2, y2]
    else:
        v = values_next[np.arange(x2.shape[0])[:, None], x2, y2]
    return np.argmax(np.where(mask, v, -np.inf), axis=1).astype(np.int64)


def plan_information_path(weights, start, observations: int) -> list[tuple[int, int]]:
    """Path of one-cell moves (or hovers) maximising the summed per-cell weights.

    ``weights`` is shaped ``(nx, ny)`` (one per grid cell, any unit: the path maximises their
    sum over its ``observations`` cells, a cell counted each time it is observed). The first
    observation is at ``start``; ties go to the lowest action index (+x, -x, +y, -y,
    hover), as for the trained policies.

    Examples
    --------
    A single bright cell two moves away: go there and stay.

    >>> w = np.zeros((3, 3)); w[2, 2] = 1.0
    >>> plan_information_path(w, (0, 2), 4)
    [(0, 2), (1, 2), (2, 2), (2, 2)]
    """
    w = np.asarray(weights, dtype=float)
    if w.ndim != 2 or not np.all(np.isfinite(w)):
        # argmax takes a NaN for the largest weight: the path had flown to it
        raise ValueError(f"`weights` must be a finite array shaped (nx, ny), got shape "
                         f"{w.shape}" + ("" if w.ndim != 2 else " with non-finite values"))
    nx, ny = w.shape
    value = information_values(w, observations)
    x, y = (np.array([v]) for v in grid_cells(start, nx, ny, "start")[0])
    path = [(int(x[0]), int(y[0]))]
    for t in range(1, int(observations)):
        a = best_move(value[t], x, y, available_actions(x, y, nx, ny))
        x, y = move(x, y, a)
        path.append((int(x[0]), int(y[0])))
    return path


def shortest_path_to(start, target, observations: int) -> list[tuple[int, int]]:
    """Shortest one-cell-move path to ``target`` along x first, then y, then hover.

    (The ``tomax`` baseline of fluxpilot 0.1; kept as a reference path.)

    Examples
    --------
    >>> shortest_path_to((0, 0), (2, 1), 5)
    [(0, 0), (1, 0), (2, 0), (2, 1), (2, 1)]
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
