"""What a demonstrator that does not know the home can compute: a 2-D map of what it has
seen, its frontiers, and whether a straight segment stays in the seen free space. Shortest
paths through it are `navllm.sim.grid`'s.

Everything here works on boolean grids indexed ``mask[row, col]`` plus a `GridFrame`
that converts world metres to cells, so it can be tested on hand-made grids.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class GridFrame:
    """Maps world (x, y) to grid cells.

    ``origin`` is the world (x, y) of the outer corner of cell [0, 0]; ``row_axis`` says
    which world axis the first array index runs along (0: rows follow x, 1: rows follow y).
    """

    origin: tuple[float, float]
    cell_size: float
    shape: tuple[int, int]
    row_axis: int = 1

    def to_cell_float(self, xy: np.ndarray) -> np.ndarray:
        """Continuous (row, col) cell coordinates of world points (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        u = (xy[..., 0] - self.origin[0]) / self.cell_size  # along x
        v = (xy[..., 1] - self.origin[1]) / self.cell_size  # along y
        return np.stack([v, u] if self.row_axis == 1 else [u, v], axis=-1)

    def to_cell(self, xy: np.ndarray) -> np.ndarray:
        """Integer (row, col) of the cells containing world points (..., 2)."""
        return np.floor(self.to_cell_float(xy)).astype(np.int64)

    def to_world(self, cells: np.ndarray) -> np.ndarray:
        """World (x, y) of cell centres given integer (row, col) (..., 2)."""
        cells = np.asarray(cells, dtype=np.float64) + 0.5
        if self.row_axis == 1:
            x, y = cells[..., 1], cells[..., 0]
        else:
            x, y = cells[..., 0], cells[..., 1]
        return np.stack(
            [self.origin[0] + x * self.cell_size, self.origin[1] + y * self.cell_size], axis=-1
        )

    def inside(self, cells: np.ndarray) -> np.ndarray:
        cells = np.asarray(cells)
        return (
            (cells[..., 0] >= 0)
            & (cells[..., 0] < self.shape[0])
            & (cells[..., 1] >= 0)
            & (cells[..., 1] < self.shape[1])
        )


def visible_cells(
    occupied: np.ndarray,
    frame: GridFrame,
    position: tuple[float, float],
    heading: float,
    hfov: float,
    max_range: float,
    angle_step: float | None = None,
) -> np.ndarray:
    """Cells a camera at ``position`` looking along ``heading`` sees (2-D ray casting).

    Rays fan out over the horizontal field of view ``hfov`` (radians) up to ``max_range``
    metres; each ray sees free cells until, and including, the first occupied cell it hits.
    Cells outside the grid count as occupied (nothing is seen beyond the bounds).
    """
    if occupied.shape != tuple(frame.shape):
        raise ValueError(f"occupied has shape {occupied.shape}, the frame expects {frame.shape}")
    if angle_step is None:
        # Adjacent rays about one cell apart at full range.
        angle_step = frame.cell_size / max_range
    n_rays = max(2, int(math.ceil(hfov / angle_step)) + 1)
    angles = heading + np.linspace(-hfov / 2.0, hfov / 2.0, n_rays)
    # Samples 0.75 cell apart: walls (2 cells) and furniture (>= 5 cells) cannot be skipped.
    step = 0.75 * frame.cell_size
    n_samples = int(math.ceil(max_range / step))
    dist = np.arange(n_samples + 1) * step
    pts = np.empty((n_rays, n_samples + 1, 2))
    pts[..., 0] = position[0] + np.cos(angles)[:, None] * dist[None, :]
    pts[..., 1] = position[1] + np.sin(angles)[:, None] * dist[None, :]
    cells = frame.to_cell(pts)
    inside = frame.inside(cells)
    rows = np.clip(cells[..., 0], 0, frame.shape[0] - 1)
    cols = np.clip(cells[..., 1], 0, frame.shape[1] - 1)
    blocked = occupied[rows, cols] | ~inside
    # A sample is visible when no earlier sample on its ray was blocked.
    blocked_before = np.cumsum(blocked, axis=1) - blocked
    visible = (blocked_before == 0) & inside
    seen = np.zeros(frame.shape, dtype=bool)
    seen[rows[visible], cols[visible]] = True
    return seen


def frontier_mask(seen: np.ndarray, passable: np.ndarray, min_cluster_cells: int = 1) -> np.ndarray:
    """Frontier cells: seen, passable cells that touch (8-neighbourhood) an unseen cell.

    Connected frontier pieces smaller than ``min_cluster_cells`` are dropped (they are
    usually ray-casting slivers along walls, not unexplored space).
    """
    if seen.shape != passable.shape:
        raise ValueError(f"seen {seen.shape} and passable {passable.shape} differ in shape")
    unseen = ~seen
    touches_unseen = ndimage.binary_dilation(unseen, structure=np.ones((3, 3), bool))
    frontier = seen & passable & touches_unseen
    if min_cluster_cells > 1 and frontier.any():
        labels, n = ndimage.label(frontier, structure=np.ones((3, 3), bool))
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        keep = sizes >= min_cluster_cells
        keep[0] = False
        frontier = keep[labels]
    return frontier


def frontier_clusters(frontier: np.ndarray) -> tuple[np.ndarray, int]:
    """Label connected frontier pieces (8-neighbourhood); returns (labels, count)."""
    return ndimage.label(frontier, structure=np.ones((3, 3), bool))


def segment_is_clear(passable: np.ndarray, frame: GridFrame, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the straight world segment a->b stays on passable cells (sampled per 1/2 cell)."""
    length = float(np.hypot(*(np.asarray(b) - np.asarray(a))))
    n = max(2, int(math.ceil(length / (0.5 * frame.cell_size))) + 1)
    pts = np.linspace(a, b, n)
    cells = frame.to_cell(pts)
    if not frame.inside(cells).all():
        return False
    return bool(passable[cells[:, 0], cells[:, 1]].all())

