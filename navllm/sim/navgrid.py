"""Navigation grid of a home: occupancy, navigability, view points and geodesic distance fields.

Arrays are indexed [iy, ix] (row = y), so `plt.imshow(a, origin="lower", extent=grid.extent)`
draws them in world orientation. Cell (iy, ix) has its centre at
(x0 + (ix + 0.5) * cell_size, y0 + (iy + 0.5) * cell_size).

- `occupied`: cell centre inside a raw obstacle box (walls + furniture footprints); `wall_occupied`
  the same for walls only. For visibility ray casting.
- `navigable`: an agent circle of `agent_radius` centred on the cell centre touches no obstacle,
  the same test `navllm.sim.agent` applies to the continuous pose.
- Geodesic fields: multi-source Dijkstra from the view points of a category = navigable cells
  within `view_point_radius` of an instance's footprint, in that instance's room. Computed lazily
  and cached per category, on two graphs (`navllm.sim.grid`):
  - `geodesic_to_goal` / `geodesic_path`: the 8-connected grid (diagonal cost sqrt(2) * cell, no
    corner cutting). What the demonstrators plan with; unchanged.
  - `anyangle_to_goal` / `distance_to_goal`: the `geodesic_reach` stencil (80 directions for 5),
    within 1% of the any-angle shortest path Habitat's navmesh gives: what the metrics measure
    (DistanceToGoal, so d0, Success, SPL, SoftSPL) and what episode sampling's min_geodesic
    filters on. The 8-connected grid overstates it by 5-6% on the median episode.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from navllm.sim.categories import NUM_CATEGORIES
from navllm.sim.grid import anyangle_graph, distance_field, grid_graph
from navllm.sim.home import Home, HomeObject


FINE = 5  # the metrics' graph checks its edges on a lattice this many times finer than the grid


class NavGrid:
    def __init__(self, home: Home, cell_size: float = 0.05, agent_radius: float = 0.18,
                 view_point_radius: float = 1.0, geodesic_reach: int = 5):
        if cell_size <= 0 or agent_radius < 0 or view_point_radius < 0 or geodesic_reach < 1:
            raise ValueError(f"NavGrid(cell_size={cell_size}, agent_radius={agent_radius}, "
                             f"view_point_radius={view_point_radius}, geodesic_reach={geodesic_reach}): "
                             f"need cell_size > 0, radii >= 0 and geodesic_reach >= 1")
        self.home, self.cell_size, self.agent_radius = home, float(cell_size), float(agent_radius)
        self.geodesic_reach = int(geodesic_reach)
        self.view_point_radius = float(view_point_radius)
        bx0, by0, bx1, by1 = home.bounds
        self.x0, self.y0 = bx0 - cell_size, by0 - cell_size  # one cell of margin
        self.nx = int(math.ceil((bx1 - bx0) / cell_size)) + 2
        self.ny = int(math.ceil((by1 - by0) / cell_size)) + 2
        self.xs = self.x0 + (np.arange(self.nx) + 0.5) * cell_size  # cell centres
        self.ys = self.y0 + (np.arange(self.ny) + 0.5) * cell_size

        boxes = home.obstacles
        self.occupied = np.zeros((self.ny, self.nx), bool)
        self.wall_occupied = np.zeros((self.ny, self.nx), bool)
        for i, box in enumerate(boxes):
            self._box_distance_mask(box, 0.0, self.occupied, inclusive=True)
            if i < len(home.walls):
                self._box_distance_mask(box, 0.0, self.wall_occupied, inclusive=True)
        free = np.ones((self.ny, self.nx), bool)
        blocked = np.zeros_like(free)
        for box in boxes:
            self._box_distance_mask(box, self.agent_radius, blocked, inclusive=False)
        self.navigable = free & ~blocked
        self._graph = grid_graph(self.navigable, self.cell_size)
        self._cells = np.argwhere(self.navigable)  # graph node -> (iy, ix)
        self._fields: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._anyangle_graph = None  # built on first use (the metrics' stencil graph)
        self._anyangle_fields: dict[int, np.ndarray] = {}
        self._view_points: dict[int, np.ndarray] = {}
        self._components = None

    @classmethod
    def for_home(cls, home: Home, cell_size: float = 0.05, agent_radius: float = 0.18,
                 view_point_radius: float = 1.0) -> "NavGrid":
        """The grid of `home`, built once and cached on the Home object."""
        key = ("navgrid", float(cell_size), float(agent_radius), float(view_point_radius))
        if key not in home._cache:
            home._cache[key] = cls(home, cell_size, agent_radius, view_point_radius)
        return home._cache[key]

    @classmethod
    def from_config(cls, home: Home, sim_cfg) -> "NavGrid":
        return cls.for_home(home, sim_cfg["cell_size"], sim_cfg["agent_radius"], sim_cfg["view_point_radius"])

    # ------------------------------------------------------------------ geometry helpers
    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) for matplotlib's imshow."""
        return (self.x0, self.x0 + self.nx * self.cell_size, self.y0, self.y0 + self.ny * self.cell_size)

    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        """(iy, ix) of the cell containing (x, y), clipped to the grid."""
        ix = min(max(int((x - self.x0) // self.cell_size), 0), self.nx - 1)
        iy = min(max(int((y - self.y0) // self.cell_size), 0), self.ny - 1)
        return iy, ix

    def cell_to_world(self, iy: int, ix: int) -> tuple[float, float]:
        return (float(self.xs[ix]), float(self.ys[iy]))

    def _window(self, box, pad):
        x0, y0, x1, y1 = box
        ix0 = max(int((x0 - pad - self.x0) // self.cell_size) - 1, 0)
        ix1 = min(int((x1 + pad - self.x0) // self.cell_size) + 2, self.nx)
        iy0 = max(int((y0 - pad - self.y0) // self.cell_size) - 1, 0)
        iy1 = min(int((y1 + pad - self.y0) // self.cell_size) + 2, self.ny)
        return iy0, iy1, ix0, ix1

    def _box_distance_mask(self, box, radius, out, inclusive):
        """Mark in `out` the cells whose centre lies within `radius` of the box (< radius, or <= when
        inclusive; radius 0 inclusive = centre inside the box)."""
        iy0, iy1, ix0, ix1 = self._window(box, radius)
        if iy0 >= iy1 or ix0 >= ix1:
            return
        cx, cy = self.xs[ix0:ix1][None, :], self.ys[iy0:iy1][:, None]
        dx = np.maximum(np.maximum(box[0] - cx, cx - box[2]), 0.0)
        dy = np.maximum(np.maximum(box[1] - cy, cy - box[3]), 0.0)
        d2 = dx * dx + dy * dy
        hit = d2 <= radius * radius if inclusive else d2 < radius * radius
        out[iy0:iy1, ix0:ix1] |= hit

    # ------------------------------------------------------------------ graph and fields
    def components(self) -> np.ndarray:
        """Connected-component label per cell (-1 for non-navigable), as an [iy, ix] array."""
        if self._components is None:
            _, labels = connected_components(self._graph, directed=False)
            self._components = np.full(self.shape, -1, np.int64)
            self._components[self.navigable] = labels
        return self._components

    def footprint_mask(self, obj: HomeObject) -> np.ndarray:
        mask = np.zeros(self.shape, bool)
        self._box_distance_mask(obj.footprint, 0.0, mask, inclusive=True)
        return mask

    def _in_room(self, obj: HomeObject) -> np.ndarray | bool:
        """Cells whose centre lies in the object's room (True everywhere if it has none)."""
        if not 0 <= obj.room < len(self.home.rooms):
            return True
        x0, y0, x1, y1 = self.home.rooms[obj.room].bounds
        return ((self.xs >= x0) & (self.xs <= x1))[None, :] & ((self.ys >= y0) & (self.ys <= y1))[:, None]

    def instance_view_points(self, obj: HomeObject) -> np.ndarray:
        """Navigable cells within view_point_radius of the object's footprint, in its room."""
        near = np.zeros(self.shape, bool)
        self._box_distance_mask(obj.footprint, self.view_point_radius, near, inclusive=True)
        return near & self._in_room(obj) & self.navigable

    def view_points(self, category: int) -> np.ndarray:
        """Union of the view points of every instance of `category` (bool [iy, ix])."""
        _check_category(category)
        if category not in self._view_points:
            mask = np.zeros(self.shape, bool)
            for obj in self.home.instances(category):
                mask |= self.instance_view_points(obj)
            self._view_points[category] = mask
        return self._view_points[category]

    def _field(self, category: int) -> tuple[np.ndarray, np.ndarray]:
        if category not in self._fields:
            self._fields[category] = distance_field(self.navigable, self.view_points(category),
                                                    graph=self._graph, return_predecessors=True)
        return self._fields[category]

    def geodesic_to_goal(self, category: int) -> np.ndarray:
        """Geodesic distance (m) from every cell to the nearest view point of `category`; inf where
        unreachable or not navigable."""
        return self._field(category)[0]

    def anyangle_to_goal(self, category: int) -> np.ndarray:
        """Any-angle geodesic distance (m) from every cell to the nearest view point of `category`
        (the `geodesic_reach` stencil, see navllm.sim.grid); inf where unreachable or not navigable.

        The goal is the continuous view-point region (within view_point_radius of a footprint, in
        its room), not its cell centres: cells up to 1.5 cells outside it start from their straight
        distance to its edge (a virtual source joined to each by that length; outside the room, the
        larger of the distances to the room and to the rounded footprint), so the region's rounding
        to cell centres (up to 0.05 m, 3-5% of a 1 m path) does not add to every path."""
        _check_category(category)
        if category not in self._anyangle_fields:
            if self._anyangle_graph is None:
                self._anyangle_graph = anyangle_graph(self.navigable, self.cell_size, self.geodesic_reach,
                                                      fine_free=self._fine_navigable(), fine=FINE)
            start = np.full(self.shape, np.inf)  # straight distance to the region's edge, near it
            margin = 1.5 * self.cell_size
            for obj in self.home.instances(category):
                near = np.zeros(self.shape, bool)
                self._box_distance_mask(obj.footprint, self.view_point_radius + margin, near, inclusive=True)
                iy, ix = np.nonzero(near & self.navigable)
                to_edge = np.maximum(_box_distance(obj.footprint, self.xs[ix], self.ys[iy]) - self.view_point_radius, 0.0)
                if 0 <= obj.room < len(self.home.rooms):  # the region ends at the room's bounds (a door)
                    to_edge = np.maximum(to_edge, _box_distance(self.home.rooms[obj.room].bounds, self.xs[ix], self.ys[iy]))
                keep = to_edge <= margin
                iy, ix = iy[keep], ix[keep]
                start[iy, ix] = np.minimum(start[iy, ix], to_edge[keep])
            start[self.view_points(category)] = 0.0
            field = np.full(self.shape, np.inf)
            seeds = np.flatnonzero(np.isfinite(start[self.navigable]))  # node ids
            if len(seeds):
                n, eps = self._anyangle_graph.shape[0], 1e-9  # eps: scipy drops zero-weight edges
                graph = self._anyangle_graph.tocoo()
                rows = np.concatenate([graph.row, np.full(len(seeds), n)])
                cols = np.concatenate([graph.col, seeds])
                costs = np.concatenate([graph.data, start[self.navigable][seeds] + eps])
                augmented = coo_matrix((costs, (rows, cols)), shape=(n + 1, n + 1)).tocsr()
                dist = dijkstra(augmented, directed=False, indices=n)[:n] - eps
                field[self.navigable] = np.maximum(dist, 0.0)
                field[self.view_points(category)] = 0.0
            self._anyangle_fields[category] = field
        return self._anyangle_fields[category]

    def _fine_navigable(self) -> np.ndarray:
        """`navigable`'s test (agent circle clear of every box) on a lattice FINE times finer, whose
        point (FINE * iy + FINE // 2, FINE * ix + FINE // 2) is cell (iy, ix)'s centre: lets the
        metrics' paths hug obstacles to within a lattice step (cell_size / FINE), not a cell."""
        step = self.cell_size / FINE
        fy0, fx0 = self.y0 + 0.5 * step, self.x0 + 0.5 * step  # lattice point 0's coordinates
        fxs, fys = fx0 + np.arange(FINE * self.nx) * step, fy0 + np.arange(FINE * self.ny) * step
        free = np.ones((FINE * self.ny, FINE * self.nx), bool)
        r = self.agent_radius
        for box in self.home.obstacles:
            ix0 = max(int((box[0] - r - fx0) // step) - 1, 0)
            ix1 = min(int((box[2] + r - fx0) // step) + 2, len(fxs))
            iy0 = max(int((box[1] - r - fy0) // step) - 1, 0)
            iy1 = min(int((box[3] + r - fy0) // step) + 2, len(fys))
            if iy0 >= iy1 or ix0 >= ix1:
                continue
            cx, cy = fxs[ix0:ix1][None, :], fys[iy0:iy1][:, None]
            dx = np.maximum(np.maximum(box[0] - cx, cx - box[2]), 0.0)
            dy = np.maximum(np.maximum(box[1] - cy, cy - box[3]), 0.0)
            free[iy0:iy1, ix0:ix1] &= ~(dx * dx + dy * dy < r * r)
        return free

    def distance_to_goal(self, x: float, y: float, category: int) -> float:
        """DistanceToGoal: any-angle geodesic distance (m) from the continuous position (x, y) to the
        nearest view point. 0 in a view-point cell; else the best of the 3x3 cells around plus the
        straight hop from (x, y) to its centre (so a position off the cell centre is not rounded to
        it); failing that (the agent stands free but the cells around are too close to an
        obstacle) the same over 5x5, and failing that the best reachable cell anywhere plus the hop."""
        field = self.anyangle_to_goal(category)
        iy, ix = self.world_to_cell(x, y)
        if field[iy, ix] == 0.0:
            return 0.0
        for r in (1, 2):
            y0, y1, x0, x1 = max(iy - r, 0), min(iy + r + 1, self.ny), max(ix - r, 0), min(ix + r + 1, self.nx)
            patch = field[y0:y1, x0:x1]
            if np.isfinite(patch).any():
                hop = np.hypot(self.xs[x0:x1][None, :] - x, self.ys[y0:y1][:, None] - y)
                return float((patch + hop).min())
        # Still nothing: the agent stands in a pocket the inflated grid does not connect to the goal
        # (it squeezed through a gap narrower than the grid allows). Snap to the nearest reachable
        # cell, as Habitat snaps to its navmesh; inf only when the goal is unreachable everywhere.
        finite = np.isfinite(field)
        if not finite.any():
            return math.inf
        cy, cx = np.nonzero(finite)
        return float((field[cy, cx] + np.hypot(self.xs[cx] - x, self.ys[cy] - y)).min())

    def distance(self, pos, category: int) -> float:
        return self.distance_to_goal(float(pos[0]), float(pos[1]), category)

    def geodesic_path(self, start, category: int) -> np.ndarray:
        """Shortest grid path (K, 2) of world points from the cell of `start` to the nearest view point
        of `category` (the shortest-path demonstrator follows it). Empty (0, 2) if unreachable."""
        field, pred = self._field(category)
        iy, ix = self.world_to_cell(float(start[0]), float(start[1]))
        if not np.isfinite(field[iy, ix]):
            return np.zeros((0, 2))
        cells = [(iy, ix)]
        node = pred[iy, ix]
        while node >= 0:
            cy, cx = self._cells[node]
            cells.append((int(cy), int(cx)))
            node = pred[cy, cx]
        cells = np.asarray(cells)
        return np.stack([self.xs[cells[:, 1]], self.ys[cells[:, 0]]], axis=1)

    def line_of_sight(self, p, q, walls_only: bool = True) -> bool:
        """True if the segment p -> q crosses no occupied cell (walls only by default)."""
        mask = self.wall_occupied if walls_only else self.occupied
        p, q = np.asarray(p, float), np.asarray(q, float)
        n = max(int(np.linalg.norm(q - p) / (0.5 * self.cell_size)), 1) + 1
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts = p + t * (q - p)
        ix = np.clip(((pts[:, 0] - self.x0) // self.cell_size).astype(int), 0, self.nx - 1)
        iy = np.clip(((pts[:, 1] - self.y0) // self.cell_size).astype(int), 0, self.ny - 1)
        return not mask[iy, ix].any()


def _box_distance(box, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Euclidean distance from points (x, y) to an axis-aligned box (0 inside)."""
    dx = np.maximum(np.maximum(box[0] - x, x - box[2]), 0.0)
    dy = np.maximum(np.maximum(box[1] - y, y - box[3]), 0.0)
    return np.hypot(dx, dy)


def _check_category(category: int):
    if not 0 <= int(category) < NUM_CATEGORIES:
        raise ValueError(f"goal category {category!r} out of range: expected 0..{NUM_CATEGORIES - 1}")
