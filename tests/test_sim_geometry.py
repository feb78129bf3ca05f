"""Pure-geometry tests of navllm.sim (no rendering): homes, navgrid, kinematics, metrics, episodes."""
import math

import numpy as np
import pytest

from navllm.sim.actions import LOOK_DOWN, LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from navllm.sim.agent import AgentKinematics, Pose, segment_blocked, segment_hits_boxes
from navllm.sim.categories import CHAIR, NUM_CATEGORIES, OTHER, PLANT, SOFA
from navllm.sim.config import load_sim_config
from navllm.sim.episodes import load_episodes, make_episodes, save_episodes, split_seeds, visible_from
from navllm.sim.home import Home, Room, box_object, cached_home, generate_home, walls_around
from navllm.sim.measures import EpisodeMeasures, soft_spl, spl
from navllm.sim.navgrid import NavGrid


@pytest.fixture(scope="module")
def tiny():
    return load_sim_config("tiny")


def corridor(length=10.0, width=1.0):
    """A straight corridor with a plant box at the far end."""
    bounds = (0.0, 0.0, length, width)
    plant = box_object(PLANT, (length - 0.4, 0.3, length, 0.7), 0.8, kind="plant")
    return Home([Room(0, "corridor", bounds)], walls_around(bounds), [plant])


def test_corridor_geodesic_distance():
    home = corridor()
    grid = NavGrid(home, cell_size=0.05, agent_radius=0.18, view_point_radius=1.0)
    # view points start 1 m before the plant (x >= 8.6); along the corridor axis that is a straight run
    d = grid.distance_to_goal(1.0, 0.5, PLANT)
    assert d == pytest.approx(8.6 - 1.0, abs=0.08)
    assert grid.distance_to_goal(9.0, 0.5, PLANT) == 0.0
    path = grid.geodesic_path((1.0, 0.5), PLANT)
    # the demonstrators' grid path; DistanceToGoal measures from the position itself, any angle
    grid_d = grid.geodesic_to_goal(PLANT)[grid.world_to_cell(1.0, 0.5)]
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() == pytest.approx(grid_d, abs=1e-6)
    assert d <= grid_d
    assert grid.view_points(PLANT)[grid.world_to_cell(*path[-1])]
    assert math.isinf(grid.distance_to_goal(1.0, 0.5, SOFA))  # no sofa in the corridor
    assert len(grid.geodesic_path((1.0, 0.5), SOFA)) == 0


def test_detour_around_obstacle_is_longer_than_straight_line():
    bounds = (0.0, 0.0, 6.0, 3.0)
    goal = box_object(CHAIR, (5.6, 1.3, 6.0, 1.7), 0.9)
    barrier = box_object(OTHER, (2.9, 0.0, 3.1, 2.4), 1.0)  # leaves a 0.6 m gap at the top
    home = Home([Room(0, "room", bounds)], walls_around(bounds), [goal, barrier])
    grid = NavGrid(home, 0.05, 0.18, 1.0)
    d = grid.distance_to_goal(1.0, 1.5, CHAIR)
    assert d > (4.6 - 1.0) + 0.3  # has to go up through the gap and back down


def test_distance_from_a_pocket_cut_off_by_the_grid_snaps_to_the_reachable_part():
    # A wall across the room: the left half is free space with no grid path to the chair (as when
    # an agent squeezed through a gap narrower than the inflated grid allows). Its distance is the
    # nearest reachable cell's plus the straight hop, finite, so the eval's means stay finite.
    bounds = (0.0, 0.0, 6.0, 3.0)
    goal = box_object(CHAIR, (5.6, 1.3, 6.0, 1.7), 0.9)
    wall = box_object(OTHER, (2.9, 0.0, 3.1, 3.0), 1.0)
    grid = NavGrid(Home([Room(0, "room", bounds)], walls_around(bounds), [goal, wall]), 0.05, 0.18, 1.0)
    d = grid.distance_to_goal(1.0, 1.5, CHAIR)
    right = grid.distance_to_goal(3.3, 1.5, CHAIR)
    assert math.isfinite(d) and d == pytest.approx(right + 2.3, abs=0.1)
    assert math.isinf(grid.distance_to_goal(1.0, 1.5, SOFA))  # no sofa at all: still inf


def test_navigable_matches_continuous_collision(tiny):
    home = generate_home(3, tiny.home)
    grid = NavGrid(home, 0.05, 0.18)
    kin = AgentKinematics.from_config(home, tiny)
    rng = np.random.default_rng(0)
    for iy, ix in zip(rng.integers(0, grid.ny, 300), rng.integers(0, grid.nx, 300)):
        x, y = grid.cell_to_world(iy, ix)
        assert grid.navigable[iy, ix] == kin.is_free(x, y)


def test_blocked_forward_step_stays_in_place():
    home = corridor()
    kin = AgentKinematics(home.obstacles, radius=0.18, forward_step=0.25)
    pose = Pose(0.3, 0.5, math.pi, 0.0)  # 0.3 m from the west wall's face, facing it
    mask = kin.collision_mask(pose)
    assert mask.tolist() == [False, True, False, False, False, False]
    new, collided = kin.step(pose, MOVE_FORWARD)
    assert collided and new == pose
    free, collided = kin.step(Pose(0.3, 0.5, 0.0, 0.0), MOVE_FORWARD)
    assert not collided and free.x == pytest.approx(0.55) and free.y == pytest.approx(0.5)


def test_turns_and_tilts():
    kin = AgentKinematics(np.zeros((0, 4)))
    pose = Pose(0.0, 0.0, 0.0, 0.0)
    left, _ = kin.step(pose, TURN_LEFT)
    assert left.heading == pytest.approx(math.radians(30))
    right, _ = kin.step(pose, TURN_RIGHT)
    assert right.heading == pytest.approx(math.radians(-30))
    up = pose
    for _ in range(6):  # no clamp, as in Habitat
        up, collided = kin.step(up, LOOK_UP)
        assert not collided
    assert up.tilt == pytest.approx(math.pi)
    down, _ = kin.step(pose, LOOK_DOWN)
    assert down.tilt == pytest.approx(-math.radians(30))
    assert kin.step(pose, STOP) == (pose, False)
    with pytest.raises(ValueError, match="out of range"):
        kin.step(pose, 7)


def test_fast_and_vectorised_collision_tests_agree():
    rng = np.random.default_rng(1)
    lo = rng.uniform(0, 5, (40, 2))
    boxes = np.concatenate([lo, lo + rng.uniform(0.05, 0.8, (40, 2))], axis=1)
    for _ in range(800):
        p = rng.uniform(-0.5, 5.5, 2)
        a = rng.uniform(0, 2 * math.pi)
        q = p + rng.choice([0.0, 0.25]) * np.array([math.cos(a), math.sin(a)])
        assert segment_blocked(p, q, boxes, 0.18) == segment_hits_boxes(p, q, boxes, 0.18).any()


def test_spl_and_soft_spl_arithmetic():
    assert spl(1.0, 4.0, 5.0) == pytest.approx(0.8)
    assert spl(1.0, 4.0, 3.0) == pytest.approx(1.0)  # shorter than d0 cannot beat 1
    assert spl(0.0, 4.0, 4.0) == 0.0
    assert soft_spl(4.0, 1.0, 5.0) == pytest.approx(0.75 * 0.8)
    assert soft_spl(4.0, 6.0, 8.0) == 0.0  # ended farther than it started
    m = EpisodeMeasures(2.0, (0.0, 0.0), success_distance=0.1)
    m.update((1.0, 0.0), 1.0, collided=False, called_stop=False)
    m.update((1.0, 0.0), 1.0, collided=True, called_stop=False)
    m.update((1.0, 1.5), 0.05, collided=False, called_stop=True)
    assert m.path_length == pytest.approx(2.5) and m.collisions == 1 and m.success == 1.0
    assert m.spl == pytest.approx(2.0 / 2.5)
    assert m.soft_spl == pytest.approx((1 - 0.05 / 2.0) * 2.0 / 2.5)


def test_home_is_a_pure_function_of_the_seed(tiny):
    a, b, c = generate_home(7, tiny.home), generate_home(7, tiny.home), generate_home(8, tiny.home)
    assert a == b
    assert a != c
    assert np.array_equal(a.obstacles, b.obstacles)


@pytest.mark.parametrize("profile", ["tiny", "small"])
def test_homes_have_connected_rooms_and_several_goals(profile):
    cfg = load_sim_config(profile)
    lo, hi = cfg.home.rooms
    seen = set()
    for seed in range(12):
        home = generate_home(seed, cfg.home)
        assert lo <= len(home.rooms) <= hi
        assert len(home.categories()) >= 3
        seen |= set(home.categories())
        grid = NavGrid(home, cfg.cell_size, cfg.agent_radius, cfg.view_point_radius)
        comp = grid.components()
        labels = set()
        for r in home.rooms:  # every room's free space belongs to one connected component
            x0, y0, x1, y1 = r.bounds
            inside = ((grid.xs >= x0) & (grid.xs <= x1))[None, :] & ((grid.ys >= y0) & (grid.ys <= y1))[:, None]
            labels |= set(np.unique(comp[inside & grid.navigable]).tolist())
        assert len(labels) == 1, f"seed {seed}: rooms split into components {labels}"
        for obj in home.objects:
            if obj.category != OTHER:
                assert grid.instance_view_points(obj).any(), f"seed {seed}: {obj.kind} has no view point"
            fx0, fy0, fx1, fy1 = obj.footprint
            for p in obj.parts:  # axis-aligned parts inside the footprint
                assert fx0 - 1e-9 <= p.center[0] - p.half_extents[0] and p.center[0] + p.half_extents[0] <= fx1 + 1e-9
    assert len(seen) >= 5


def test_episodes_reproducible_and_valid(tiny, tmp_path):
    eps = make_episodes("val", tiny, seed=0)
    assert eps == make_episodes("val", tiny, seed=0)
    assert eps != make_episodes("val", tiny, seed=1)
    assert len(eps) == tiny.splits.val.episodes
    assert not set(split_seeds("train", tiny)) & set(split_seeds("val", tiny))
    hidden = 0
    for e in eps:
        home = cached_home(e.scene_seed, tiny.home)
        grid = NavGrid.from_config(home, tiny)
        assert AgentKinematics.from_config(home, tiny).is_free(*e.start_position)
        assert 0 <= e.goal_category < NUM_CATEGORIES and home.instances(e.goal_category)
        assert math.isfinite(e.geodesic_start) and e.geodesic_start > 0
        hidden += not visible_from(grid, e.start_position, home.instances(e.goal_category), tiny.depth_max)
    assert hidden >= len(eps) / 2
    save_episodes(tmp_path / "eps.json", eps)
    assert load_episodes(tmp_path / "eps.json") == eps
    assert not set(split_seeds("test", tiny)) & (set(split_seeds("train", tiny)) | set(split_seeds("val", tiny)))
    with pytest.raises(ValueError, match="unknown split"):
        make_episodes("holdout", tiny)
