"""DistanceToGoal at any angle (navllm.sim.navgrid.anyangle_to_goal, navllm.sim.grid.anyangle_graph)
against closed forms on hand-built homes and against an independent finer reference on generated ones.

Run with -s to see the errors. Measured (reach 5, 0.05 m cells): wall with a gap +0.26% to +0.37%
over the closed form (the 8-connected grid: +2.1% to +6.3%); open room +0.06% to +0.51%
(8-connected: +2.6% to +9.4%).
"""
import math

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra

from navllm.sim.categories import CHAIR, OTHER, SOFA
from navllm.sim.config import load_sim_config
from navllm.sim.grid import anyangle_graph, grid_graph, segment_cells, stencil_offsets
from navllm.sim.episodes import home_of, make_episodes
from navllm.sim.home import Home, Room, box_object, walls_around
from navllm.sim.navgrid import NavGrid

R = 0.18  # agent radius: obstacles are inflated by it
ROOM = (0.0, 0.0, 6.0, 4.0)


def test_stencil_and_segment_cells():
    assert len(stencil_offsets(1)) == 4 and len(stencil_offsets(5)) == 40  # 8 and 80 directions
    assert segment_cells(1, 1) == [(0, 0), (0, 1), (1, 0), (1, 1)]  # a diagonal touches both corners
    assert segment_cells(1, 2) == [(0, 0), (0, 1), (1, 1), (1, 2)]
    with pytest.raises(ValueError, match="reach"):
        stencil_offsets(0)


def test_reach_one_is_the_8_connected_grid():
    passable = np.random.default_rng(0).random((30, 40)) > 0.25
    assert abs(anyangle_graph(passable, 0.05, reach=1) - grid_graph(passable, 0.05)).max() == 0


def test_open_field_distances_are_euclidean_within_half_a_percent():
    passable = np.ones((81, 81), bool)
    dist = dijkstra(anyangle_graph(passable, 1.0, reach=5), directed=False, indices=40 * 81 + 40)
    ys, xs = np.divmod(np.arange(81 * 81), 81)
    euclid = np.hypot(ys - 40, xs - 40)
    far = euclid >= 20
    excess = dist[far] / euclid[far] - 1
    assert excess.min() > -1e-9 and excess.max() < 1 / math.cos(math.atan(1 / 5) / 2) - 1 + 1e-3


def _wall_with_gap():
    """A room with a barrier from the south wall up to y = 2.5 (a gap above it) and a sofa spanning
    the east side: its view points (within 1 m) start at x = 4.62."""
    barrier = box_object(OTHER, (2.9, 0.0, 3.1, 2.5), 1.0)
    sofa = box_object(SOFA, (5.62, 0.3, 5.9, 3.7), 0.8)
    return Home([Room(0, "room", ROOM)], walls_around(ROOM), [barrier, sofa])


def _around_the_barrier(a):
    """Closed form from `a` (west of the barrier, below its top) to the view points: the tangent
    from a to the circle of radius R about the barrier's top-west corner, the arc over it to the
    circle's top, where the path heads east, then straight east to x = 4.62."""
    corner = np.array([2.9, 2.5])
    v = np.asarray(a) - corner
    d = float(np.linalg.norm(v))
    phi_tangent = math.atan2(v[1], v[0]) % (2 * math.pi) - math.acos(R / d)
    return math.sqrt(d * d - R * R) + R * (phi_tangent - math.pi / 2) + (4.62 - 2.9)


@pytest.mark.parametrize("start", [(0.5, 1.6), (1.0, 0.6), (0.3, 0.3)])
def test_wall_with_a_gap_matches_the_closed_form(start):
    grid = NavGrid(_wall_with_gap(), 0.05, R, 1.0)
    true = _around_the_barrier(start)
    d = grid.distance_to_goal(*start, SOFA)
    grid_8 = grid.geodesic_to_goal(SOFA)[grid.world_to_cell(*start)]
    print(f"wall with a gap from {start}: closed form {true:.4f} m, any-angle {d:.4f} m "
          f"({100 * (d / true - 1):+.2f}%), 8-connected {grid_8:.4f} m ({100 * (grid_8 / true - 1):+.2f}%)")
    assert 0 <= d / true - 1 < 0.01
    assert grid_8 / true - 1 > 0.015  # what the metrics measured before


@pytest.mark.parametrize("start", [(0.6, 0.9), (0.4, 2.0), (1.0, 0.3)])
def test_open_room_matches_the_closed_form(start):
    # nearest point of the view-point region (within 1 m of the chair) lies towards its south-west corner
    chair = box_object(CHAIR, (4.5, 2.5, 4.9, 2.9), 0.9)
    grid = NavGrid(Home([Room(0, "room", ROOM)], walls_around(ROOM), [chair]), 0.05, R, 1.0)
    true = math.dist(start, (4.5, 2.5)) - 1.0
    d = grid.distance_to_goal(*start, CHAIR)
    grid_8 = grid.geodesic_to_goal(CHAIR)[grid.world_to_cell(*start)]
    print(f"open room from {start}: closed form {true:.4f} m, any-angle {d:.4f} m "
          f"({100 * (d / true - 1):+.2f}%), 8-connected {grid_8:.4f} m ({100 * (grid_8 / true - 1):+.2f}%)")
    assert 0 <= d / true - 1 < 0.01


def test_episode_starts_match_a_finer_32_direction_reference():
    """d0 of generated episodes against an independent measure of the same homes: a 0.025 m grid
    (so a different inflated free space and view-point set) with the 32-direction stencil (reach 3).
    Measured: median 0.2%, max 1.5% (tiny val and 16 train episodes; small val: see the README).
    The largest gaps are short paths along a wall, where the finer grid's free space reaches
    closer to it; against the closed forms above the 0.05 m grid is within 0.6%."""
    sim = load_sim_config("tiny")
    references = {}
    errors = []
    for ep in make_episodes("val", sim):
        if ep.scene_seed not in references:
            references[ep.scene_seed] = NavGrid(home_of(ep, sim), 0.025, sim.agent_radius, sim.view_point_radius,
                                                geodesic_reach=3)
        errors.append(ep.geodesic_start / references[ep.scene_seed].distance(ep.start_position, ep.goal_category) - 1)
    errors = np.abs(errors)
    print(f"d0 vs the reference on {len(errors)} episodes: median {100 * np.median(errors):.2f}%, "
          f"max {100 * errors.max():.2f}%")
    assert np.median(errors) < 0.005 and errors.max() < 0.02
