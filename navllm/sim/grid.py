"""Shortest paths on a grid of passable cells, and the angle wrap every controller needs.

One grid search serves the nav grid (`navllm.sim.navgrid`), the demonstrators' seen-space map
(`navllm.demos`) and SemExp's planner (`navllm.models.semexp`):

- `grid_graph`: the 8-connected graph of a boolean mask ``passable[row, col]``. A straight step
  costs ``cell_size``, a diagonal one ``cell_size * sqrt(2)``, and a diagonal step is allowed only
  when both orthogonal cells beside it are passable too (no cutting a blocked corner). Node k is
  the k-th passable cell in row-major order (``np.argwhere(passable)[k]``).
- `distance_field`: multi-source Dijkstra over that graph: the distance from the nearest source
  cell to every cell, ``inf`` where unreachable or not passable.
- `descend`: steepest descent along such a field, from a cell down to a source.
- `wrap_angle`: an angle wrapped to [-pi, pi).

Results are bit-for-bit the same as before these moved here. Dijkstra's distances do not depend
on node order or edge direction, only on each edge's cost and the float sums along the paths.
That is why the demonstrators' map calls `distance_field` with ``cell_size=1`` and scales the
field to metres afterwards (it always did: summing cells and then scaling rounds differently from
summing metres), while the nav grid and SemExp sum metres. The predecessors the nav grid follows
do depend on the search order, so the graph is built exactly as the nav grid always built it.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra


def wrap_angle(a):
    """Wrap to [-pi, pi). Works on floats and numpy arrays alike (numpy's % rounds as Python's)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def grid_graph(passable: np.ndarray, cell_size: float = 1.0) -> csr_matrix:
    """The 8-connected, no-corner-cutting graph over the True cells of `passable`.

    Each edge is stored once (towards the right / lower cell), so search it with directed=False.
    """
    ny, nx = passable.shape
    node = np.full(passable.shape, -1, np.int64)
    node[passable] = np.arange(int(passable.sum()))
    rows, cols, costs = [], [], []
    diagonal = cell_size * math.sqrt(2)
    for dy, dx, cost in ((0, 1, cell_size), (1, 0, cell_size), (1, 1, diagonal), (1, -1, diagonal)):
        # a: the cells that have a neighbour at (+dy, +dx); b: those neighbours.
        a = passable[: ny - dy, max(-dx, 0): nx - max(dx, 0)]
        b = passable[dy:, max(dx, 0): nx + min(dx, 0)]
        ok = a & b
        if dx and dy:  # diagonal: both orthogonal neighbours must be passable (no corner cutting)
            ok &= passable[dy:, max(-dx, 0): nx - max(dx, 0)] & passable[: ny - dy, max(dx, 0): nx + min(dx, 0)]
        ys, xs = np.nonzero(ok)
        rows.append(node[ys, xs + max(-dx, 0)])
        cols.append(node[ys + dy, xs + max(-dx, 0) + dx])
        costs.append(np.full(len(ys), cost))
    n = int(passable.sum())
    return coo_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n)).tocsr()


def distance_field(passable: np.ndarray, sources: np.ndarray, cell_size: float = 1.0,
                   graph: csr_matrix | None = None, return_predecessors: bool = False):
    """Distance from the nearest True cell of `sources` to every cell, through passable cells.

    Sources outside `passable` are ignored; cells that are unreachable or not passable get inf.
    `graph` may pass `grid_graph(passable, cell_size)` when one grid serves many fields. With
    `return_predecessors`, also returns per cell the node (see the module docstring) that comes
    next on its shortest path towards a source, -9999 at sources, unreachable and impassable cells.
    """
    if passable.shape != sources.shape:
        raise ValueError(f"passable {passable.shape} and sources {sources.shape} differ in shape")
    field = np.full(passable.shape, np.inf)
    pred = np.full(passable.shape, -9999, np.int64)
    src = np.flatnonzero(sources[passable])  # node indices of the passable sources
    if len(src):
        if graph is None:
            graph = grid_graph(passable, cell_size)
        if return_predecessors:
            dist, pred[passable], _ = dijkstra(graph, directed=False, indices=src, min_only=True,
                                               return_predecessors=True)
        else:
            dist = dijkstra(graph, directed=False, indices=src, min_only=True)
        field[passable] = dist
    return (field, pred) if return_predecessors else field


def descend(field: np.ndarray, start: tuple[int, int], max_steps: int = 10_000) -> list[tuple[int, int]]:
    """Cells from `start` down `field` to a source (a zero), at most `max_steps` steps.

    Each step goes to the lowest of the 8 neighbours, the first in row-major order on a tie, and
    only if it is strictly lower; so the walk stops at a source or where it cannot descend.
    Returns [] if `start` is outside the field or unreachable (inf there).
    """
    h, w = field.shape
    r, c = start
    if not (0 <= r < h and 0 <= c < w) or not np.isfinite(field[r, c]):
        return []
    path = [(r, c)]
    for _ in range(max_steps):
        if field[r, c] <= 0.0:
            break
        best, best_val = None, field[r, c]
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr or dc) and 0 <= rr < h and 0 <= cc < w and field[rr, cc] < best_val:
                    best, best_val = (rr, cc), field[rr, cc]
        if best is None:
            break
        r, c = best
        path.append(best)
    return path
