"""Demonstrations on the real (tiny-profile) world: success, collision masks, storage, replay,
determinism."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from navllm.demos import (
    Demo,
    ReplayMismatch,
    SimDemoWorld,
    demonstrate,
    explorer_params,
    generate_demos,
    load_demos,
    load_demos_metadata,
    prev_actions_of,
    replay,
    save_demos,
    summarize,
    training_demos,
)
from navllm.sim.actions import MOVE_FORWARD, NUM_ACTIONS, STOP, TURN_LEFT, TURN_RIGHT
from navllm.sim.categories import CHAIR
from navllm.sim.config import load_sim_config
from navllm.sim.episodes import Episode, make_episodes
from navllm.sim.home import Home, Room, box_object, walls_around
from navllm.sim.navgrid import NavGrid

CONF = Path(__file__).resolve().parents[1] / "conf" / "demos"


def demos_cfg(source: str, **overrides):
    cfg = OmegaConf.load(CONF / f"{source}.yaml")
    return OmegaConf.merge(cfg, overrides)


@pytest.fixture(scope="module")
def sim_cfg():
    return load_sim_config("tiny")


@pytest.fixture(scope="module")
def train_demos(sim_cfg):
    return generate_demos(make_episodes("train", sim_cfg), sim_cfg, demos_cfg("human_like"),
                          progress=False)


def test_every_source_config_is_valid():
    for path in sorted(CONF.glob("*.yaml")):
        cfg = OmegaConf.load(path)
        assert cfg.source == path.stem
        explorer_params(cfg)  # raises on a bad key or value
    with pytest.raises(ValueError, match="frontier_choice"):
        explorer_params(demos_cfg("human_like", frontier_choice="best"))
    with pytest.raises(ValueError, match="look_pair_prob"):
        explorer_params(demos_cfg("human_like", imperfection={"look_pair_prob": 1.5}))


def test_human_like_succeeds_on_tiny_train(train_demos):
    stats = summarize(train_demos)
    assert stats["success"] >= 0.9, stats
    assert stats["goal_out_of_view_at_start"] >= 0.5, stats  # history matters
    for d in train_demos:
        assert d.poses.shape == (d.num_steps + 1, 4) and d.collision_masks.shape == (d.num_steps, 6)
        if d.success:
            assert d.actions[-1] == STOP and (d.actions[:-1] != STOP).all()
        # The demonstrator's own steps (the BC targets) bump only as a human does: a forward press
        # into an obstacle (demos.imperfection.press_blocked_prob), at most a few percent of them;
        # its perturbations (train_mask False) may bump too.
        blocked = d.collision_masks[np.arange(d.num_steps), d.actions.astype(int)]
        assert (d.actions[blocked & d.train_mask] == MOVE_FORWARD).all()
    targets = np.concatenate([d.train_mask for d in train_demos])
    pressed = np.concatenate([d.collision_masks[np.arange(d.num_steps), d.actions.astype(int)] & d.train_mask
                              for d in train_demos])
    assert 0 < pressed.sum() < 0.05 * targets.sum()


@pytest.mark.parametrize("source", ["human_like", "frontier", "shortest_path"])
def test_every_source_succeeds_on_tiny_val(sim_cfg, source):
    demos = generate_demos(make_episodes("val", sim_cfg), sim_cfg, demos_cfg(source), progress=False)
    assert summarize(demos)["success"] >= 0.9


def test_human_like_explores_and_shortest_path_does_not(sim_cfg, train_demos):
    # Without the goal in view, the human-like demonstrator starts by looking around.
    for d in train_demos:
        if not d.goal_visible_at_start:  # its first own action (perturbations aside)
            assert d.actions[int(np.argmax(d.train_mask))] in (TURN_LEFT, TURN_RIGHT)
    episodes = [d.episode for d in train_demos[:6]]
    oracle = generate_demos(episodes, sim_cfg, demos_cfg("shortest_path"), progress=False)
    assert sum(d.num_steps for d in train_demos[:6]) > sum(d.num_steps for d in oracle)
    assert np.mean([d.spl for d in oracle]) >= np.mean([d.spl for d in train_demos[:6]]) - 1e-6


def test_spin_stops_when_the_goal_comes_into_view(sim_cfg):
    home = _box_room()
    world = SimDemoWorld(home, sim_cfg)
    grid = NavGrid.from_config(home, sim_cfg)
    # Facing west, the chair (north-east corner, bearing ~62 deg) is out of the 79 deg view:
    # a left spin sees it after 7 turns, a right spin after 3; then the spin stops (the next
    # turn, if any, is the path follower turning toward the chair, 30 deg further at most).
    ep = Episode("hand_1", "test", -1, (1.5, 0.5), math.pi, CHAIR, grid.distance_to_goal(1.5, 0.5, CHAIR))
    for seed in range(4):
        demo = demonstrate(ep, world, "human_like", explorer_params(demos_cfg("human_like")), seed)
        assert not demo.goal_visible_at_start and demo.success
        first = demo.actions[0]
        run = int(np.argmax(demo.actions != first))
        assert first in (TURN_LEFT, TURN_RIGHT)
        seen_after = 7 if first == TURN_LEFT else 3
        assert seen_after <= run <= seen_after + 1, demo.actions


def test_stop_inside_stops_inside_the_inner_view_points(sim_cfg):
    # The success zone's edge is 1 m from the chair; by default the demonstrator stops on
    # entering it, with stop_inside it walks goal_margin deeper first.
    home = _box_room()
    world = SimDemoWorld(home, sim_cfg)
    grid = NavGrid.from_config(home, sim_cfg)
    for stop_inside in (False, True):
        params = explorer_params(demos_cfg("human_like", stop_inside=stop_inside, goal_margin=0.35,
                                           perturbation={"overshoot_prob": 0.0}))
        for x, y in ((0.5, 0.5), (0.4, 2.6), (2.6, 0.4)):
            ep = Episode("hand_2", "test", -1, (x, y), 0.0, CHAIR, grid.distance_to_goal(x, y, CHAIR))
            demo = demonstrate(ep, world, "human_like", params, seed=0)
            fx, fy = demo.poses[-1, :2]
            to_chair = math.hypot(max(2.4 - fx, 0.0, fx - 2.9), max(2.4 - fy, 0.0, fy - 2.9))
            assert demo.success, (stop_inside, x, y)
            if stop_inside:
                assert to_chair <= 1.0 - 0.35 + grid.cell_size, (x, y, to_chair)
            else:
                assert to_chair > 1.0 - 0.35 + grid.cell_size, (x, y, to_chair)


def _box_room():
    """A 3 m x 3 m room with a chair in the far corner."""
    bounds = (0.0, 0.0, 3.0, 3.0)
    return Home(rooms=[Room(0, "living_room", bounds)], walls=walls_around(bounds),
                objects=[box_object(CHAIR, (2.4, 2.4, 2.9, 2.9), 0.9)])


def test_collision_mask_on_hand_made_blocked_case(sim_cfg):
    home = _box_room()
    world = SimDemoWorld(home, sim_cfg)
    # 0.3 m from the west wall: facing it, the 0.25 m step would bring the 0.18 m-radius
    # agent 0.05 m from the wall (blocked); facing away (east) is free.
    facing_wall = np.array([0.3, 1.5, math.pi, 0.0])
    facing_room = np.array([0.3, 1.5, 0.0, 0.0])
    expected = np.zeros(NUM_ACTIONS, bool)
    expected[MOVE_FORWARD] = True
    np.testing.assert_array_equal(world.collision_mask(facing_wall), expected)
    assert not world.collision_mask(facing_room).any()
    # The blocked forward step leaves the agent in place (no sliding).
    pose, collided = world.step(facing_wall, MOVE_FORWARD)
    assert collided and np.allclose(pose, facing_wall)

    # A demo started facing the wall records the blocked forward action at step 0, and every
    # recorded mask agrees with the kinematics at the recorded pose.
    grid = NavGrid.from_config(home, sim_cfg)
    ep = Episode("hand_0", "test", -1, (0.3, 1.5), math.pi, CHAIR,
                 grid.distance_to_goal(0.3, 1.5, CHAIR))
    for source in ("human_like", "shortest_path"):
        demo = demonstrate(ep, world, source, explorer_params(demos_cfg(source)), seed=0)
        assert demo.success
        assert demo.collision_masks[0, MOVE_FORWARD]
        for t in range(demo.num_steps):
            pose = demo.poses[t].astype(np.float64)
            np.testing.assert_array_equal(demo.collision_masks[t], world.collision_mask(pose))


def test_save_load_round_trip(tmp_path, train_demos):
    demos = train_demos[:5]
    path = save_demos(tmp_path / "demos.npz", demos, metadata={"source": "human_like", "seed": 0})
    loaded = load_demos(path)
    assert load_demos_metadata(path) == {"source": "human_like", "seed": 0}
    assert len(loaded) == len(demos)
    for a, b in zip(demos, loaded):
        assert a.episode == b.episode
        assert isinstance(b.episode.start_position, tuple)
        assert (a.source, a.success, a.goal_visible_at_start) == (b.source, b.success, b.goal_visible_at_start)
        assert math.isclose(a.spl, b.spl, rel_tol=1e-6)
        assert b.actions.dtype == np.int8 and b.collision_masks.dtype == bool and b.poses.dtype == np.float32
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.collision_masks, b.collision_masks)
        np.testing.assert_array_equal(a.poses, b.poses)
        assert a.extra.keys() == b.extra.keys()
    # Only plain arrays inside: loading never needs pickle.
    with np.load(path, allow_pickle=False) as data:
        assert all(data[k].dtype != object for k in data.files)
    with pytest.raises(ValueError, match=r"\.npz"):
        save_demos(tmp_path / "demos.bin", demos)
    with pytest.raises(FileNotFoundError, match="no demo file"):
        load_demos(tmp_path / "missing.npz")


def test_training_demos_drop_failures(train_demos):
    failed = replace(train_demos[0], success=False, spl=0.0)
    demos = [failed, *train_demos[1:3]]
    assert [d.success for d in training_demos(demos, demos_cfg("human_like"))] == [True, True]
    assert len(training_demos(demos, demos_cfg("human_like", drop_failures=False))) == 3
    with pytest.raises(ValueError, match="none of the 1 demos"):
        training_demos([failed], demos_cfg("human_like"))


def test_demo_validates_shapes(train_demos):
    d = train_demos[0]
    with pytest.raises(ValueError, match="poses must have shape"):
        Demo(d.episode, d.source, d.actions, d.collision_masks, d.poses[:-1], d.success, d.spl,
             d.goal_visible_at_start)


def test_replay_reproduces_poses_and_shapes(sim_cfg, train_demos):
    demos = train_demos[:3]
    out = replay(demos, sim_cfg, progress=False)
    h, w = (int(v) for v in sim_cfg.image_size)
    for demo, item in zip(demos, out):
        t = demo.num_steps
        assert item["episode_id"] == demo.episode_id
        assert item["rgb"].shape == (t, h, w, 3) and item["rgb"].dtype == np.uint8
        assert item["depth"].shape == (t, h, w, 1)
        assert item["semantic"].shape == (t, h, w, 1) and item["semantic"].dtype == np.int8
        assert item["gps"].shape == (t, 2) and item["compass"].shape == (t, 1)
        assert item["objectgoal"].shape == (t,) and (item["objectgoal"] == demo.episode.goal_category).all()
        np.testing.assert_array_equal(item["actions"], demo.actions)
        np.testing.assert_array_equal(item["prev_actions"][1:], demo.actions[:-1].astype(int) + 1)
        assert item["prev_actions"][0] == 0
        np.testing.assert_array_equal(item["collision_mask"], demo.collision_masks)
        np.testing.assert_allclose(item["gps"][0], 0.0, atol=1e-6)  # relative to the start
        assert item["success"] == float(demo.success)
    # A demo whose recorded trajectory the world does not reproduce fails loudly.
    bad = demos[0]
    poses = bad.poses.copy()
    poses[2, 0] += 0.5
    with pytest.raises(ReplayMismatch, match="regenerate"):
        replay([replace(bad, poses=poses)], sim_cfg, progress=False)


def test_prev_actions_convention():
    np.testing.assert_array_equal(prev_actions_of(np.array([2, 2, 1, 0])), [0, 3, 3, 2])


def test_determinism_by_seed(sim_cfg):
    episodes = make_episodes("train", sim_cfg)[:4]
    a = generate_demos(episodes, sim_cfg, demos_cfg("human_like", seed=0), progress=False)
    b = generate_demos(episodes, sim_cfg, demos_cfg("human_like", seed=0), progress=False)
    c = generate_demos(episodes, sim_cfg, demos_cfg("human_like", seed=1), progress=False)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.poses, y.poses)
    assert any(not np.array_equal(x.actions, z.actions) for x, z in zip(a, c))
    # A demo does not depend on the other episodes in the run (per-episode random streams).
    alone = generate_demos(episodes[3:4], sim_cfg, demos_cfg("human_like", seed=0), progress=False)
    np.testing.assert_array_equal(alone[0].actions, a[3].actions)


def test_worker_processes_give_the_same_results(sim_cfg, train_demos):
    episodes = [d.episode for d in train_demos[:2]]
    parallel = generate_demos(episodes, sim_cfg, demos_cfg("human_like"), num_workers=2, progress=False)
    for a, b in zip(parallel, train_demos[:2]):
        np.testing.assert_array_equal(a.actions, b.actions)
    serial = replay(train_demos[:2], sim_cfg, num_workers=1, progress=False)
    spawned = replay(train_demos[:2], sim_cfg, num_workers=2, progress=False, pool_min_demos=1)
    for a, b in zip(serial, spawned):
        assert a["episode_id"] == b["episode_id"]
        np.testing.assert_array_equal(a["rgb"], b["rgb"])
        np.testing.assert_array_equal(a["semantic"], b["semantic"])
