"""SemExp: depth projection, the map, the planner, and the agent in hand-built homes."""
import math

import numpy as np
import pytest
from omegaconf.errors import ConfigKeyError

from navllm.config import base_config, base_values
from navllm.config_values import to_dataclass
from navllm.models.semexp import (
    Camera, LocalPlanner, SemanticMap, SemExpAgent, SemExpConfig, depth_to_points, steer,
)
from navllm.sim.actions import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from navllm.sim.categories import BED, CHAIR, OTHER, PLANT, SOFA
from navllm.sim.home import Home, Room, box_object, walls_around

SIM = {"image_size": [32, 32], "hfov_deg": 79.0, "sensor_height": 0.88, "depth_min": 0.5, "depth_max": 5.0,
       "agent_radius": 0.18, "turn_deg": 30.0, "forward_step": 0.25, "tilt_deg": 30.0}


def normalised(z):
    return ((np.clip(z, 0.5, 5.0) - 0.5) / 4.5).astype(np.float32)


def wall_depth(cam: Camera, distance: float) -> np.ndarray:
    """z-depth of a fronto-parallel wall `distance` ahead (z is constant on it)."""
    return normalised(np.full((cam.height, cam.width, 1), distance))


def test_depth_to_points_wall_and_floor():
    cam = Camera.from_sim(SIM)
    pts, valid = depth_to_points(wall_depth(cam, 2.0), cam)
    assert valid.all()
    assert np.allclose(pts[..., 0], 2.0)
    half = 2.0 * math.tan(math.radians(79.0) / 2)
    assert pts[..., 1].max() == pytest.approx(half * (1 - 1 / 32), rel=1e-4)  # leftmost pixel centre
    assert pts[0, :, 1].max() > 0 and pts[0, 0, 1] > pts[0, -1, 1]  # column 0 is on the left
    assert pts[0, 0, 2] > 0.88 > pts[-1, 0, 2]  # row 0 is the top of the image
    # the floor: the pixel row whose ray hits z = 0 at forward distance d
    f = cam.focal
    v = 28.5  # a pixel-row centre below the horizon
    d = 0.88 * f / (v - 16)
    depth = np.ones((32, 32, 1), np.float32)
    depth[28] = normalised(np.array(d))
    pts, valid = depth_to_points(depth, cam)
    assert valid[28].all() and not valid[0].any()
    assert np.allclose(pts[28, :, 2], 0.0, atol=1e-4) and np.allclose(pts[28, :, 0], d, atol=1e-4)
    # looking down 30 deg, the centre ray reaches the floor at 0.88 / tan(30 deg)
    z = 0.88 / math.sin(math.radians(30))
    pts, _ = depth_to_points(normalised(np.full((32, 32, 1), z)), cam, tilt=-math.radians(30))
    assert pts[15:17, 15:17, 2].mean() == pytest.approx(0.0, abs=0.05)
    assert pts[15:17, 15:17, 0].mean() == pytest.approx(0.88 / math.tan(math.radians(30)), abs=0.05)


def test_map_marks_wall_obstacle_free_space_and_semantics():
    cam = Camera.from_sim(SIM)
    m = SemanticMap(base_config("semexp", initial_spin=False, goal_min_frames=1), cam)  # the first glimpse counts
    semantic = np.full((32, 32, 1), -1, np.int8)
    semantic[10:20, 14:18] = CHAIR
    # heading 90 deg (facing +y) at (1, 0): the wall lies along y = 2
    m.update(wall_depth(cam, 2.0), semantic, (1.0, 0.0, math.pi / 2))
    iy, ix = np.nonzero(m.obstacle)
    c = m.cell_center(iy, ix)
    assert np.all(np.abs(c[:, 1] - 2.0) < 0.06) and c[:, 0].min() < 0 < c[:, 0].max()
    free = m.cell_center(*np.nonzero(m.explored & ~m.obstacle))
    assert free[:, 1].max() < 2.0 and free[:, 1].min() < 0.2  # the ray from the agent up to the wall
    chair = m.cell_center(*np.nonzero(m.semantic[CHAIR]))
    assert len(chair) and np.all(np.abs(chair[:, 1] - 2.0) < 0.06) and np.all(np.abs(chair[:, 0] - 1.0) < 0.2)
    assert not m.semantic[SOFA].any()


def test_goal_cells_need_goal_min_frames_frames_of_evidence():
    """A cell joins the goal channel once that many frames labelled it (each frame counts once
    per cell, however many of its pixels land there); 1 is the first glimpse."""
    cam = Camera.from_sim(SIM)
    semantic = np.full((32, 32, 1), -1, np.int8)
    semantic[10:20, 14:18] = CHAIR
    pose, depth = (1.0, 0.0, math.pi / 2), wall_depth(cam, 2.0)
    first = SemanticMap(base_config("semexp", initial_spin=False, goal_min_frames=1), cam)
    first.update(depth, semantic, pose)
    m = SemanticMap(base_config("semexp", initial_spin=False, goal_min_frames=3), cam)
    for frame in range(3):
        assert not m.semantic[CHAIR].any(), f"goal cells after {frame} of 3 frames"
        m.update(depth, semantic, pose)
    assert np.array_equal(m.semantic[CHAIR], first.semantic[CHAIR])  # the same cells, once seen 3 times
    assert m.semantic_frames[CHAIR].max() == 3
    with pytest.raises(ValueError, match="semexp.goal_min_frames=0"):
        base_config("semexp", goal_min_frames=0)


def test_steer_turns_when_off_by_more_than_15_degrees():
    pose = (0.0, 0.0, 0.0)
    assert steer(pose, np.array([1.0, 0.2]), 15.0) == MOVE_FORWARD  # 11 deg
    assert steer(pose, np.array([1.0, 0.5]), 15.0) == TURN_LEFT  # 27 deg to the left
    assert steer(pose, np.array([1.0, -0.5]), 15.0) == TURN_RIGHT


def test_planner_goes_around_a_mapped_obstacle():
    cam = Camera.from_sim(SIM)
    cfg = base_config("semexp")
    m = SemanticMap(cfg, cam)
    # a wall across x = 1, from y = -2 to y = 0.5: the way to (2, 0) passes y > 0.5 + radius
    ys = np.arange(-2.0, 0.5, 0.02)
    m._mark(m.obstacle, np.stack([np.full_like(ys, 1.0), ys], 1))
    m._mark(m.explored, np.array([[0.0, 0.0], [2.0, 2.0], [2.0, -2.0]]))
    goal = np.array([m.cell_of((2.0, 0.0))])
    planner = LocalPlanner(cfg)
    action, field = planner.plan(m, (0.0, 0.0, 0.0), goal)  # facing the wall
    assert action == TURN_LEFT  # the path leaves to the left (+y), around the wall's end
    action, _ = planner.plan(m, (0.0, 0.0, math.radians(60)), goal)
    assert action in (MOVE_FORWARD, TURN_RIGHT)


def test_blocked_is_the_inflation_inside_each_window_and_follows_every_write():
    """blocked() inflates once per map state over `touched` and cuts windows from it: the same
    cells as inflating inside the window (any window that holds `touched`), after every write."""
    from scipy import ndimage

    from navllm.models.semexp import _disk

    cam = Camera.from_sim(SIM)
    cfg = base_config("semexp")
    m = SemanticMap(cfg, cam)
    rng = np.random.default_rng(0)

    def window_inflation(win, scale, collisions):
        occ = m.obstacle[win] | m.collision[win] if collisions else m.obstacle[win]
        return ndimage.binary_dilation(occ, structure=_disk(scale * cam.agent_radius / m.cs))

    for step in range(4):
        m._mark(m.obstacle, rng.uniform(-2, 2, (30, 2)))
        m.mark_collision((rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3)))
        for extra in (None, np.array([[m.n // 2 + 80, m.n // 2 - 90]])):
            win = m.window((rng.uniform(-1, 1), rng.uniform(-1, 1), 0.0), extra)
            for scale, collisions in ((1.0, True), (0.6, True), (1.0, False)):
                np.testing.assert_array_equal(m.blocked(win, scale, collisions),
                                              window_inflation(win, scale, collisions))


def test_planner_answers_none_when_the_agent_is_walled_in():
    cam = Camera.from_sim(SIM)
    cfg = base_config("semexp")
    m = SemanticMap(cfg, cam)
    ring = np.linspace(0, 2 * math.pi, 400)  # a closed wall 0.6 m around the agent
    m._mark(m.obstacle, 0.6 * np.stack([np.cos(ring), np.sin(ring)], 1))
    m._mark(m.explored, np.array([[0.0, 0.0], [2.0, 2.0], [-2.0, -2.0]]))
    goal = np.array([m.cell_of((1.5, 0.0))])
    assert LocalPlanner(cfg).plan(m, (0.0, 0.0, 0.0), goal) == (None, None)


def test_the_planners_reachability_labelling_agrees_with_the_distance_field():
    """_plan skips the Dijkstra when ndimage.label's 4-connected components put no goal cell
    beside the agent: exactly where the no-corner-cutting 8-connected field is inf."""
    from scipy import ndimage

    from navllm.sim.grid import distance_field

    rng = np.random.default_rng(0)
    finite = 0
    for _ in range(300):
        free = rng.random((12, 12)) > rng.uniform(0.2, 0.5)
        goals = np.zeros_like(free)
        goals[tuple(rng.integers(0, 12, (2, 2)))] = True
        agent = tuple(rng.integers(0, 12, 2))
        free[agent] = True
        components, _ = ndimage.label(free)
        shares = bool(goals[components == components[agent]].any())
        reachable = bool(np.isfinite(distance_field(free, goals)[agent]))
        assert shares == reachable
        finite += reachable
    assert 30 < finite < 270  # both outcomes were tried

# --- the agent in the simulator, in hand-built homes ------------------------------------------


class SensorLabels:
    """Perfect perception for these planning tests: the env's semantic image as the segmenter's
    labels (evaluation never has it: navllm.stages.env_factory builds envs without the sensor)."""

    cfg = type("Cfg", (), {"obs_keys": ("semantic",)})()

    def predict(self, obs):
        import torch

        return torch.as_tensor(np.asarray(obs["semantic"]))


def play(monkeypatch, home, start, heading, goal_category, max_steps=300, image_size=(32, 32)):
    """Run SemExpAgent in ObjectNavEnv on a hand-built home; returns (actions, last info)."""
    import navllm.sim.env as env_mod
    from navllm.sim.config import load_sim_config
    from navllm.sim.env import ObjectNavEnv
    from navllm.sim.episodes import Episode

    monkeypatch.setattr(env_mod, "home_of", lambda episode, sim_cfg: home)
    sim = load_sim_config("tiny", [f"image_size=[{image_size[0]},{image_size[1]}]", f"max_steps={max_steps}"])
    env = ObjectNavEnv(sim_cfg=sim, split="val")
    ep = Episode("hand_0", "val", -1, start, heading, goal_category, 0.0)
    obs, info = env.reset(options={"episode": ep})
    # the planner with the frontier rule; perfect labels need no evidence threshold
    agent = SemExpAgent(base_values("semexp", goal_policy="frontier", goal_min_frames=1), sim, SensorLabels())
    agent.reset(1)
    agent.start_episode(0, ep)
    actions, distances = [], []
    try:
        while True:
            a = int(agent.act({k: v[None] for k, v in obs.items()}, np.array([0]))[0])
            obs, _, term, trunc, info = env.step(a)
            actions.append(a)
            distances.append(info["distance_to_goal"])
            if term or trunc:
                return actions, distances, info
    finally:
        env.close()


def corridor(length=8.0, width=1.2):
    bounds = (0.0, 0.0, length, width)
    plant = box_object(PLANT, (length - 0.4, 0.4, length, 0.8), 0.8, kind="plant")
    return Home([Room(0, "corridor", bounds)], walls_around(bounds), [plant])


def test_reaches_visible_goal_down_a_corridor_and_stops_there(monkeypatch):
    actions, distances, info = play(monkeypatch, corridor(), (0.6, 0.6), 0.0, PLANT)
    assert actions[-1] == STOP and actions.count(STOP) == 1
    assert info["success"] == 1.0 and distances[-1] < 0.1
    assert info["spl"] > 0.6  # no detour: 6.6 m down the corridor plus the look-around
    assert info["collisions"] <= 1


def test_goes_around_furniture_to_a_goal_in_the_next_room(monkeypatch):
    # two rooms joined by a 1 m doorway; a cabinet blocks the straight line to the bed
    rooms = [Room(0, "living_room", (0.0, 0.0, 4.0, 4.0)), Room(1, "bedroom", (4.1, 0.0, 8.1, 4.0))]
    walls = walls_around((0.0, 0.0, 8.1, 4.0))
    from navllm.sim.home import Wall

    walls += [Wall((4.0, 0.0, 4.1, 1.5)), Wall((4.0, 2.5, 4.1, 4.0))]  # the doorway y in [1.5, 2.5]
    bed = box_object(BED, (6.5, 2.6, 8.1, 4.0), 0.5, kind="bed", room=1)
    cabinet = box_object(OTHER, (2.0, 1.2, 2.4, 2.8), 1.0, kind="cabinet")
    home = Home(rooms, walls, [bed, cabinet])
    actions, distances, info = play(monkeypatch, home, (0.8, 2.0), 0.0, BED, max_steps=400)
    assert info["success"] == 1.0 and actions[-1] == STOP and actions.count(STOP) == 1
    assert distances[-1] < 0.1


def test_never_stops_when_the_goal_is_absent(monkeypatch):
    actions, distances, info = play(monkeypatch, corridor(length=5.0), (0.6, 0.6), 0.0, SOFA, max_steps=150)
    assert STOP not in actions and len(actions) == 150 and info["success"] == 0.0


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="semexp.goal_policy='random'"):
        base_config("semexp", goal_policy="random")
    with pytest.raises(ConfigKeyError, match="map_cel_size"):
        to_dataclass(SemExpConfig, {"map_cel_size": 0.1})
    with pytest.raises(ValueError, match="semexp.inflations"):
        base_config("semexp", inflations=[])
    with pytest.raises(KeyError, match="hfov_deg"):
        Camera.from_sim({k: v for k, v in SIM.items() if k != "hfov_deg"})


def test_learned_goal_policy_needs_its_network():
    with pytest.raises(ValueError, match="train_semexp"):
        SemExpAgent(base_values("semexp", goal_policy="learned"), SIM, SensorLabels())


def test_learned_goal_policy_picks_a_block_with_candidates_never_its_own():
    """The global policy's choices on a hand-made map: blocks with no usable cell are masked, the
    agent's own (centre) block is never a goal, and the goal cells lie in the chosen block."""
    import torch

    from navllm.models.semexp import SemanticMap
    from navllm.models.semexp_goal import GoalNet, LearnedGoalPolicy

    cfg = base_config("semexp")
    m = SemanticMap(cfg, Camera.from_sim(SIM))
    m.obstacle[:] = True                     # everything known to be wall ...
    iy, ix = m.cell_of((0.0, 0.0, 0.0))
    m.obstacle[iy - 10: iy + 10, ix - 10: ix + 60] = False  # ... but a corridor towards +x
    m.explored[iy - 10: iy + 10, ix - 10: ix + 30] = True
    net_cfg = base_config("semexp.goal_net")
    torch.manual_seed(0)
    policy = LearnedGoalPolicy(GoalNet(net_cfg), net_cfg)
    cells = policy.choose(m, (0.0, 0.0, 0.0))
    assert len(cells) and not m.obstacle[cells[:, 0], cells[:, 1]].any()
    block = 2.0  # m: crop_m / grid
    xy = m.cell_center(cells[:, 0], cells[:, 1])
    assert (xy[:, 0] > block / 2 - 0.05).all()  # east of the agent's block: the only open way
    assert np.array_equal(cells, policy.choose(m, (0.0, 0.0, 0.0)))  # argmax: deterministic
    sampler = LearnedGoalPolicy(GoalNet(net_cfg), net_cfg, sample=True, generator=torch.Generator().manual_seed(1))
    sampler.choose(m, (0.0, 0.0, 0.0), category=PLANT)
    (d,) = sampler.decisions
    assert d["mask"].sum() >= 1 and not d["mask"][12] and d["mask"][d["block"]]  # 12: the centre of 5 x 5


def test_semexp_ppo_advantages_and_exact_resume(tmp_path):
    """GAE stops at an episode's end; a run resumed from its checkpoint ends with the same weights
    as one that was never interrupted (episodes and samples are functions of (seed, update))."""
    import shutil

    from omegaconf import OmegaConf

    from navllm.checkpoints import load_weights
    from navllm.config import load_config
    from navllm.models.semexp_goal import GOAL_NET_FILE
    from navllm.sim.episodes import make_episodes
    from navllm.training.semexp import CHECKPOINT_DIR, gae, train_semexp

    adv = gae(np.array([1.0, 0.0, 2.0]), np.array([0.5, 0.5, 0.5, 9.0]), np.array([False, True, True]), 1.0, 1.0)
    assert np.allclose(adv, [1.0 + 0.0 - 0.5, -0.5, 1.5])

    cfg = load_config(["+variant=semexp", "profile=tiny", "sim.max_steps=30"])
    episodes = make_episodes("train", cfg.sim)[:3]
    train = {**OmegaConf.to_container(cfg.training.semexp), "updates": 2, "episodes_per_update": 1,
             "max_steps": 30, "checkpoint_every": 1}
    import torch

    from navllm.models.segmenter import Segmenter

    torch.manual_seed(0)
    segmenter = Segmenter(OmegaConf.to_container(cfg.segmenter, resolve=True))  # untrained: resume is what matters
    whole = train_semexp(cfg.semexp, train, cfg.sim, episodes, 0, tmp_path / "whole", segmenter=segmenter)
    # interrupted after update 1: its work dir holds the checkpoint the whole run wrote then
    shutil.copytree(tmp_path / "whole" / CHECKPOINT_DIR, tmp_path / "resumed" / CHECKPOINT_DIR)
    resumed = train_semexp(cfg.semexp, train, cfg.sim, episodes, 0, tmp_path / "resumed", segmenter=segmenter)
    a, b = load_weights(whole), load_weights(resumed)
    assert whole.name == GOAL_NET_FILE and a.keys() == b.keys()
    assert all(torch_equal(a[k], b[k]) for k in a)


def torch_equal(x, y) -> bool:
    import torch

    return bool(torch.equal(x, y))
