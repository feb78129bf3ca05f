"""Shortest paths on a grid of passable cells, and the angle wrap every controller needs.

One grid search serves the nav grid (`navllm.sim.navgrid`), the demonstrators' seen-space map
(`navllm.demos`) and SemExp's planner (`navllm.models.semexp`):

- `grid_graph`: the 8-connected graph of a boolean mask ``passable[row, col]``. A straight step
  costs ``cell_size``, a diagonal one ``cell_size * sqrt(2)``, and a diagonal step is allowed only
  when both orthogonal cells beside it are passable too (no cutting a blocked corner). Node k is
  the k-th passable cell in row-major order (``np.argwhere(passable)[k]``). Each edge is stored
  once (the nav grid's graph, whose predecessors it follows), or with ``symmetric=True`` both
  ways, for a directed search: scipy's undirected search transposes the graph on every call.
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


def grid_graph(passable: np.ndarray, cell_size: float = 1.0, symmetric: bool = False) -> csr_matrix:
    """The 8-connected, no-corner-cutting graph over the True cells of `passable`.

    Each edge is stored once (towards the right / lower cell), so search it with directed=False;
    with `symmetric`, both ways (search it with directed=True).
    """
    if symmetric:
        return _symmetric_grid_graph(passable, cell_size)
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


_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _symmetric_grid_graph(passable: np.ndarray, cell_size: float) -> csr_matrix:
    """`grid_graph`'s edges, each stored both ways, built straight into CSR (no COO sort): row k
    lists node k's neighbours in `_NEIGHBOURS` order, read off a padded node-index image."""
    ny, nx = passable.shape
    n = int(passable.sum())
    node = np.full((ny + 2, nx + 2), -1, np.int32)  # a border of -1: no neighbour off the grid
    node[1:-1, 1:-1][passable] = np.arange(n, dtype=np.int32)
    ok = node >= 0
    nbrs, costs = [], []
    for dy, dx in _NEIGHBOURS:
        nbr = node[1 + dy: 1 + dy + ny, 1 + dx: 1 + dx + nx][passable]
        if dy and dx:  # diagonal: both orthogonal neighbours must be passable (no corner cutting)
            beside = ok[1 + dy: 1 + dy + ny, 1: 1 + nx] & ok[1: 1 + ny, 1 + dx: 1 + dx + nx]
            nbr = np.where(beside[passable], nbr, -1)
        nbrs.append(nbr)
        costs.append(cell_size * math.sqrt(2) if dy and dx else cell_size)
    nbrs = np.stack(nbrs, axis=1)  # (n, 8), -1 where there is no edge
    has = nbrs >= 0
    indptr = np.zeros(n + 1, np.int32)
    np.cumsum(has.sum(axis=1), out=indptr[1:])
    data = np.broadcast_to(np.array(costs), nbrs.shape)[has]
    return csr_matrix((data, nbrs[has], indptr), shape=(n, n))


def distance_field(passable: np.ndarray, sources: np.ndarray, cell_size: float = 1.0,
                   graph: csr_matrix | None = None, return_predecessors: bool = False):
    """Distance from the nearest True cell of `sources` to every cell, through passable cells.

    Sources outside `passable` are ignored; cells that are unreachable or not passable get inf.
    `graph` may pass `grid_graph(passable, cell_size)` when one grid serves many fields; without
    it the search runs on the symmetric graph (the same distances, see the module docstring).
    With `return_predecessors`, also returns per cell the node (see the module docstring) that
    comes next on its shortest path towards a source, -9999 at sources, unreachable and
    impassable cells; the search order breaks ties, so pass the graph whose ties you mean.
    """
    if passable.shape != sources.shape:
        raise ValueError(f"passable {passable.shape} and sources {sources.shape} differ in shape")
    field = np.full(passable.shape, np.inf)
    pred = np.full(passable.shape, -9999, np.int64)
    src = np.flatnonzero(sources[passable])  # node indices of the passable sources
    if len(src):
        directed = graph is None
        if graph is None:
            graph = grid_graph(passable, cell_size, symmetric=True)
        if return_predecessors:
            dist, pred[passable], _ = dijkstra(graph, directed=directed, indices=src, min_only=True,
                                               return_predecessors=True)
        else:
            dist = dijkstra(graph, directed=directed, indices=src, min_only=True)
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


# --- any-angle distances (what the metrics measure) -------------------------------------------
# Habitat's geodesic is the shortest path on its navmesh, at any angle. The 8-connected graph
# above overstates it by up to 8% (a path at 22.5 deg must zig-zag), so the metrics use a finer
# stencil: an edge from each cell to every cell at a primitive offset (dy, dx) with
# max(|dy|, |dx|) <= reach, costing its straight length, allowed only when every cell the
# straight segment between the two centres touches (its supercover, corners included) is
# passable. reach 5 (NavGrid's default) gives 80 directions at most 11.3 deg apart: a straight
# line between two of them costs at most 1 / cos(5.7 deg) - 1 = 0.49% more than its length (0%
# along a stencil direction); with `fine_free` paths round corners within a fine lattice step.


def stencil_offsets(reach: int) -> list[tuple[int, int]]:
    """The primitive offsets (dy, dx) with max(|dy|, |dx|) <= reach, one of each +- pair
    (dy > 0, or dy == 0 and dx > 0): each undirected edge is stored once."""
    if reach < 1:
        raise ValueError(f"stencil reach {reach}: must be >= 1 (1 = the 8-connected grid)")
    return [(dy, dx) for dy in range(0, reach + 1) for dx in range(-reach, reach + 1)
            if (dy > 0 or dx > 0) and math.gcd(dy, abs(dx)) == 1]


def segment_cells(dy: int, dx: int) -> list[tuple[int, int]]:
    """Cells (unit squares centred on integer points) that the closed segment from (0, 0) to
    (dy, dx) touches, its two end cells included (a Liang-Barsky clip against each square)."""
    cells = []
    for cy in range(min(0, dy), max(0, dy) + 1):
        for cx in range(min(0, dx), max(0, dx) + 1):
            t0, t1 = 0.0, 1.0  # the part of the segment t * (dy, dx), t in [0, 1], inside the square
            for d, c in ((dy, cy), (dx, cx)):
                lo, hi = c - 0.5 - 1e-9, c + 0.5 + 1e-9
                if d == 0:
                    if not lo <= 0.0 <= hi:
                        t0, t1 = 1.0, 0.0
                    continue
                a, b = sorted((lo / d, hi / d))
                t0, t1 = max(t0, a), min(t1, b)
            if t0 <= t1:
                cells.append((cy, cx))
    return cells


def anyangle_graph(passable: np.ndarray, cell_size: float = 1.0, reach: int = 4,
                   fine_free: np.ndarray | None = None, fine: int = 5) -> csr_matrix:
    """The multi-direction graph over the True cells of `passable` (see above), nodes numbered
    as in `grid_graph`, each edge stored once (search it with directed=False). reach=1 without
    `fine_free` is `grid_graph`'s 8-connected, no-corner-cutting graph.

    Without `fine_free` an edge needs its segment's whole supercover passable. That stays a cell
    clear of the true free-space boundary and so rounds every corner a cell wide (+1% on a path
    that turns a corner). `fine_free`, the same free-space test on a lattice `fine` (odd) times
    finer whose point (fine * iy + fine // 2, fine * ix + fine // 2) is cell (iy, ix)'s centre,
    replaces it: an edge needs every lattice point nearest to its segment's samples (one per
    lattice step) free, so paths may pass within a lattice step of the boundary, as the agent does."""
    ny, nx = passable.shape
    node = np.full(passable.shape, -1, np.int64)
    node[passable] = np.arange(int(passable.sum()))
    if fine_free is not None:
        if fine % 2 != 1 or fine_free.shape != (fine * ny, fine * nx):
            raise ValueError(f"fine_free {fine_free.shape} must be ({fine} * {ny}, {fine} * {nx}), fine odd")
        m = fine * reach  # margin: no sample leaves the padded lattice
        fine_pad = np.zeros((fine * ny + 2 * m, fine * nx + 2 * m), bool)
        fine_pad[m: m + fine * ny, m: m + fine * nx] = fine_free
    pad = np.zeros((ny + 2 * reach, nx + 2 * reach), bool)  # False outside the grid
    pad[reach: reach + ny, reach: reach + nx] = passable

    def shifted(oy, ox):  # shifted(oy, ox)[y, x] = passable[y + oy, x + ox], False outside
        return pad[reach + oy: reach + oy + ny, reach + ox: reach + ox + nx]

    rows, cols, costs = [], [], []
    cy, cx = np.nonzero(passable)
    for dy, dx in stencil_offsets(reach):
        ok = passable[cy, cx] & shifted(dy, dx)[cy, cx]  # both ends passable
        if fine_free is None:
            for oy, ox in segment_cells(dy, dx):
                ok &= shifted(oy, ox)[cy, cx]
        else:
            steps = fine * max(abs(dy), abs(dx))
            fy, fx = fine * cy + fine // 2 + m, fine * cx + fine // 2 + m
            for k in range(1, steps):
                ok &= fine_pad[fy + round(k * fine * dy / steps), fx + round(k * fine * dx / steps)]
        ys, xs = cy[ok], cx[ok]
        rows.append(node[ys, xs])
        cols.append(node[ys + dy, xs + dx])
        costs.append(np.full(len(ys), cell_size * math.hypot(dy, dx)))
    n = int(passable.sum())
    return coo_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n)).tocsr()
