"""The demonstrator's map pieces on hand-made grids (no simulator needed)."""

import math

import numpy as np
import pytest

from navllm.demos.mapping import (
    GridFrame,
    frontier_mask,
    segment_is_clear,
    visible_cells,
)

CELL = 0.05


def _room(h=100, w=100):
    occ = np.zeros((h, w), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return occ, GridFrame((0.0, 0.0), CELL, (h, w))


def test_frame_round_trip_and_axes():
    frame = GridFrame((1.0, -2.0), CELL, (40, 60))  # rows follow y, cols follow x
    cell = frame.to_cell(np.array([1.0 + 0.26, -2.0 + 0.51]))
    assert tuple(cell) == (10, 5)
    np.testing.assert_allclose(frame.to_world(cell), [1.0 + 0.275, -2.0 + 0.525])
    frame_x = GridFrame((0.0, 0.0), CELL, (40, 60), row_axis=0)
    assert tuple(frame_x.to_cell(np.array([0.26, 0.51]))) == (5, 10)


def test_visibility_stops_at_walls_fov_and_range():
    occ, frame = _room()
    occ[20:80, 60] = True  # a wall at x = 3.0 m
    seen = visible_cells(occ, frame, (1.0, 2.5), 0.0, math.radians(79), 5.0)
    r = frame.to_cell(np.array([2.0, 2.5]))
    assert seen[r[0], r[1]]  # straight ahead, free
    assert seen[50, 60]  # the wall face itself is seen
    assert not seen[50, 61:].any()  # behind the wall
    behind = frame.to_cell(np.array([0.5, 2.5]))
    assert not seen[behind[0], behind[1]]  # behind the camera
    side = frame.to_cell(np.array([1.0, 4.0]))  # 90 deg to the left: outside the 79 deg HFOV
    assert not seen[side[0], side[1]]
    short = visible_cells(occ, frame, (1.0, 2.5), 0.0, math.radians(79), 0.5)
    far = frame.to_cell(np.array([1.8, 2.5]))
    assert not short[far[0], far[1]]


def test_visibility_checks_shape():
    occ, frame = _room()
    with pytest.raises(ValueError, match="shape"):
        visible_cells(occ[:50], frame, (1.0, 1.0), 0.0, 1.0, 5.0)


def test_frontier_is_seen_free_next_to_unseen():
    seen = np.zeros((20, 20), bool)
    seen[:, :10] = True
    passable = np.ones((20, 20), bool)
    frontier = frontier_mask(seen, passable)
    assert frontier[:, 9].all() and not frontier[:, :9].any() and not frontier[:, 10:].any()
    # A lone sliver is dropped by the cluster-size filter.
    seen2 = np.ones((20, 20), bool)
    seen2[5, 5] = False
    assert frontier_mask(seen2, passable).sum() == 8
    assert not frontier_mask(seen2, passable, min_cluster_cells=9).any()


def test_segment_clear():
    passable = np.ones((20, 20), bool)
    passable[:, 10] = False
    frame = GridFrame((0.0, 0.0), CELL, (20, 20))
    assert segment_is_clear(passable, frame, np.array([0.1, 0.1]), np.array([0.4, 0.9]))
    assert not segment_is_clear(passable, frame, np.array([0.1, 0.1]), np.array([0.9, 0.1]))
