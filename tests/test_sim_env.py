"""Rendering, gymnasium env, top-down map and vector env tests (real pybullet, tiny sizes)."""
import math
import weakref

import gymnasium
import numpy as np
import pybullet
import pytest

import navllm.sim
from navllm.sim.actions import LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT
from navllm.sim.agent import Pose
from navllm.sim.config import load_sim_config
from navllm.sim.env import ObjectNavEnv
from navllm.sim.episodes import Episode, home_of, make_episodes
from navllm.sim.home import cached_home
from navllm.sim.navgrid import NavGrid
from navllm.sim.topdown import render_topdown
from navllm.sim.world import World


@pytest.fixture(scope="module")
def tiny():
    return load_sim_config("tiny")


def test_gymnasium_make_and_env_checker():
    env = gymnasium.make(navllm.sim.ENV_ID, split="val", profile="tiny", seed=0)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for key in ("distance_to_goal", "success", "spl", "soft_spl", "collisions", "collided", "path_length",
                "position", "heading", "collision_mask"):
        assert key in info
    from gymnasium.utils.env_checker import check_env

    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_same_seed_gives_identical_observations(tiny):
    actions = np.random.default_rng(0).integers(1, 6, 25)
    runs = []
    for _ in range(2):
        env = ObjectNavEnv(split="val", sim_cfg=tiny, seed=0)
        obs, _ = env.reset()
        frames = [obs]
        for a in actions:
            obs, _, term, trunc, _ = env.step(int(a))
            frames.append(obs)
        env.close()
        runs.append(frames)
    for a, b in zip(*runs):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])


def open_spot(home, clearance=0.8):
    """A cell centre with `clearance` metres free all around."""
    grid = NavGrid(home, 0.05, clearance)
    iy, ix = np.argwhere(grid.navigable)[len(np.argwhere(grid.navigable)) // 2]
    return grid.cell_to_world(iy, ix)


def test_gps_compass_and_collision_counting(tiny):
    seed = tiny.splits.val.seed_offset
    home = cached_home(seed, tiny.home)
    x, y = open_spot(home)
    ep = Episode("probe", "val", seed, (x, y), 0.3, home.categories()[0], 0.0)
    env = ObjectNavEnv(split="val", sim_cfg=tiny)
    obs, info = env.reset(options={"episode": ep})
    assert obs["gps"].tolist() == [0.0, 0.0] and obs["compass"][0] == 0.0
    obs, _, _, _, info = env.step(MOVE_FORWARD)
    np.testing.assert_allclose(obs["gps"], [0.25, 0.0], atol=1e-6)  # forward along the start heading
    for _ in range(3):
        obs, _, _, _, info = env.step(TURN_LEFT)
    assert obs["compass"][0] == pytest.approx(math.pi / 2, abs=1e-6)  # left is positive
    obs, _, _, _, info = env.step(MOVE_FORWARD)
    np.testing.assert_allclose(obs["gps"], [0.25, 0.25], atol=1e-6)  # ... and gps[1] is to the left
    assert info["path_length"] == pytest.approx(0.5) and info["collisions"] == 0
    obs, _, _, _, info = env.step(LOOK_UP)  # tilt moves the camera only
    np.testing.assert_allclose(obs["gps"], [0.25, 0.25], atol=1e-6)
    # walk straight on until a wall stops the agent: it stays put and the collision is counted
    for _ in range(200):
        before = info["position"].copy()
        obs, _, _, _, info = env.step(MOVE_FORWARD)
        if info["collided"]:
            break
    assert info["collided"] and info["collisions"] == 1 and info["collision_mask"][MOVE_FORWARD]
    np.testing.assert_array_equal(info["position"], before)
    obs, _, _, _, info = env.step(MOVE_FORWARD)
    assert info["collisions"] == 2
    obs, reward, terminated, truncated, info = env.step(STOP)
    assert terminated and not truncated and reward == info["success"]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(MOVE_FORWARD)
    env.close()


def test_truncation_after_max_steps(tiny):
    env = ObjectNavEnv(split="val", sim_cfg=tiny, overrides=["max_steps=5"])
    env.reset()
    for i in range(5):
        _, _, terminated, truncated, _ = env.step(TURN_LEFT)
    assert truncated and not terminated
    env.close()


def test_render_shows_goal_pixels_when_facing_an_object(tiny):
    cfg = load_sim_config("tiny", ["image_size=[48,64]"])
    world = World(cfg)
    hits = total = 0
    for seed in (100000, 100001, 0):
        home = cached_home(seed, cfg.home)
        grid = NavGrid.from_config(home, cfg)
        world.load(home)
        for obj in home.objects:
            if obj.category > 5:
                continue
            cells = np.argwhere(grid.instance_view_points(obj))
            cx, cy = obj.center
            pts = np.stack([grid.xs[cells[:, 1]], grid.ys[cells[:, 0]]], 1)
            x, y = pts[np.argmax(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy))]  # farthest view point
            pose = Pose(float(x), float(y), math.atan2(cy - y, cx - x), -math.radians(30))
            rgb, depth, semantic = world.render(pose)
            assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8
            assert depth.shape == (48, 64, 1) and depth.dtype == np.float32 and 0 <= depth.min() <= depth.max() <= 1
            assert semantic.dtype == np.int8
            total += 1
            hits += (semantic == obj.category).sum() > 0
    world.close()
    assert total >= 6 and hits >= 0.9 * total


def test_world_keeps_scene_for_same_home(tiny):
    world = World(tiny)
    home = cached_home(0, tiny.home)
    world.load(home)
    client = world.client
    world.load(home)
    assert world.client == client and world.home is home
    world.load(cached_home(1, tiny.home))
    assert world.home is not home
    world.close()


def test_envs_in_one_home_share_a_world(tiny):
    import gc

    eps = make_episodes("val", tiny)
    first = eps[0]
    same = next(e for e in eps[1:] if e.scene_seed == first.scene_seed)
    other = next(e for e in eps if e.scene_seed != first.scene_seed)
    a, b = ObjectNavEnv(sim_cfg=tiny, episodes=[first, other]), ObjectNavEnv(sim_cfg=tiny, episodes=[same])
    b.reset()
    a.reset()
    assert a._world is b._world  # one pybullet client for the home
    a.reset()  # a moves to another home, in a World of its own; b's scene stays as it was
    assert a._world is not b._world and a._world.home is home_of(other, tiny)
    obs_b, *_ = b.step(TURN_LEFT)
    alone = World(tiny)
    alone.load(home_of(same, tiny))
    np.testing.assert_array_equal(obs_b["rgb"], alone.render(b.pose)[0])
    alone.close()
    worlds = [weakref.ref(a._world), weakref.ref(b._world)]
    a.close()
    b.close()
    gc.collect()
    assert all(w() is None for w in worlds)  # closing the last env that held a World let it go


def test_world_rebuilds_the_scene_in_a_new_process(tiny):
    world = World(tiny)
    home = cached_home(0, tiny.home)
    world.load(home)
    x0, y0, x1, y1 = home.rooms[0].bounds
    pose = Pose((x0 + x1) / 2, (y0 + y1) / 2, 0.0, 0.0)
    before = world.render(pose)[0]
    parent_client = world.client
    world._pid = -1  # as in a forked child: the parent's client is not this process's
    world.load(home)  # a new client, so the same home must be built again
    assert world.client != parent_client
    np.testing.assert_array_equal(world.render(pose)[0], before)
    world.close()
    pybullet.disconnect(physicsClientId=parent_client)


def test_topdown_png(tiny, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = make_episodes("val", tiny)[0]
    home = home_of(ep, tiny)
    grid = NavGrid.from_config(home, tiny)
    path = grid.geodesic_path(ep.start_position, ep.goal_category)
    out = tmp_path / "map.png"
    render_topdown(home, grid, path=path, collisions=path[:1], goal_category=ep.goal_category,
                   start=(*ep.start_position, ep.start_heading), out=out)
    assert out.stat().st_size > 2000
    fig, (a, b) = plt.subplots(1, 2)
    render_topdown(home, grid, path=path, ax=a, title="A")
    render_topdown(home, grid, ax=b, out=tmp_path / "pair.png", title="B")
    plt.close(fig)
    assert (tmp_path / "pair.png").stat().st_size > 2000


@pytest.mark.parametrize("spin_s", [0.0, 0.002])  # workers that block at once, or poll first
def test_vector_env_with_own_episode_lists(tiny, spin_s):
    from navllm.sim.vector import make_vector_env, split_episodes

    eps = make_episodes("val", tiny)
    per_env = split_episodes(eps, 3)
    with pytest.raises(ValueError, match="spin_s"):
        make_vector_env(2, sim_cfg=tiny, spin_s=-1)
    with pytest.raises(ValueError, match="num_processes"):
        make_vector_env(2, num_processes=3, sim_cfg=tiny)
    # 3 envs in 2 processes: the caller steps envs 0 and 1, a worker env 2
    venv = make_vector_env(3, num_processes=2, sim_cfg=tiny, episodes_per_env=per_env, spin_s=spin_s)
    try:
        obs, infos = venv.reset()
        assert obs["rgb"].shape == (3, 32, 32, 3) and venv.observation_space.contains(obs)
        assert list(infos["episode_id"]) == [e[0].episode_id for e in per_env]
        single = ObjectNavEnv(sim_cfg=tiny, episodes=per_env[1])  # env 1 shares the caller's process with env 0
        single_obs, _ = single.reset()
        np.testing.assert_array_equal(obs["rgb"][1], single_obs["rgb"])
        obs, rewards, terminated, truncated, infos = venv.step(np.array([MOVE_FORWARD, STOP, TURN_LEFT]))
        single_obs, *_ = single.step(STOP)
        single.close()
        assert list(terminated) == [False, True, False]
        # same-step autoreset: env 1 already shows its next episode; the finished one is in final_info
        assert infos["episode_id"][1] == per_env[1][1].episode_id
        assert infos["_final_info"][1] and not infos["_final_info"][0]
        assert infos["final_info"]["episode_id"][1] == per_env[1][0].episode_id
        np.testing.assert_array_equal(infos["final_obs"][1]["rgb"], single_obs["rgb"])
        obs, _, _, _, infos = venv.step(np.array([TURN_LEFT, TURN_LEFT, TURN_LEFT]))
        assert obs["semantic"].shape == (3, 32, 32, 1)
        # the one-array-per-key batching gives what gymnasium's per-env _add_info gives
        raw = []
        for env_episodes in per_env:
            env = ObjectNavEnv(sim_cfg=tiny, episodes=env_episodes)
            env.reset()
            raw.append(env.step(TURN_LEFT)[4])
            env.close()
        one_by_one = {}
        for i, env_info in enumerate(raw):
            one_by_one = venv._add_info(one_by_one, env_info, i)
        batched = venv._batch_infos(raw)
        assert batched.keys() == one_by_one.keys() and batched.keys() == infos.keys()
        for key, value in one_by_one.items():
            assert batched[key].dtype == value.dtype, key
            np.testing.assert_array_equal(batched[key], value)
        with pytest.raises(ValueError, match="one action per env"):
            venv.step(np.array([TURN_LEFT]))
    finally:
        venv.close()


def test_vector_env_next_step_autoreset_and_errors(tiny):
    from navllm.sim.vector import make_vector_env

    venv = make_vector_env(3, num_processes=2, sim_cfg=tiny, autoreset_mode="next_step")  # caller: 0, 1; worker: 2
    try:
        venv.reset(seed=0)
        _, _, terminated, *_ = venv.step(np.array([STOP, TURN_LEFT, STOP]))
        assert list(terminated) == [True, False, True]
        _, rewards, terminated, _, infos = venv.step(np.array([TURN_LEFT] * 3))  # envs 0 and 2 reset here
        assert not terminated.any() and rewards[0] == rewards[2] == 0.0
        assert list(infos["steps"]) == [0, 2, 0]
        with pytest.raises(RuntimeError, match=r"worker 1 \(envs 2..2\) failed"):
            venv.step(np.array([0, 0, 9]))  # not an action: the worker's traceback reaches the caller
    finally:
        venv.close()
    venv = make_vector_env(2, num_processes=2, sim_cfg=tiny)
    try:
        venv.reset(seed=0)
        with pytest.raises(ValueError, match="action"):
            venv.step(np.array([9, TURN_LEFT]))  # the caller's own env fails; the worker's reply is still read
        _, _, _, _, infos = venv.step(np.array([TURN_LEFT, TURN_LEFT]))  # so the next step gets fresh replies
        assert infos["steps"][1] == 2
    finally:
        venv.close()


def _vector_env_step_counts(sim_cfg) -> list[int]:
    from navllm.sim.vector import make_vector_env

    venv = make_vector_env(2, num_processes=2, sim_cfg=sim_cfg)  # env 1 lives in a spawned worker
    try:
        venv.reset(seed=0)
        _, _, _, _, infos = venv.step(np.array([TURN_LEFT, TURN_LEFT]))
        return [int(n) for n in infos["steps"]]
    finally:
        venv.close()


def test_vector_env_workers_start_inside_a_joblib_worker(tiny):
    """A sweep trial under hydra/launcher=local_parallel runs in a joblib (loky) worker, whose
    default start method is loky's: a spawned env worker used to die at start ("cannot find
    context for 'loky'"), failing every trial's evaluation (navllm.processes)."""
    import joblib

    # n_jobs=2 as the launcher's (n_jobs=1 would run in this process, not in a loky worker)
    results = joblib.Parallel(n_jobs=2, backend="loky")(joblib.delayed(_vector_env_step_counts)(tiny) for _ in [0, 1])
    assert results == [[1, 1], [1, 1]]


def test_vector_env_steps_and_resets_a_subset(tiny):
    """What evaluation uses: autoreset disabled, `step(actions, active=)` and a masked reset."""
    from navllm.sim.vector import make_vector_env

    eps = make_episodes("val", tiny)
    per_env = [eps[0:2], eps[2:3], eps[3:5]]
    venv = make_vector_env(3, num_processes=2, sim_cfg=tiny, episodes_per_env=per_env, autoreset_mode="disabled")
    try:
        obs, _ = venv.reset()
        _, _, terminated, _, infos = venv.step(np.array([STOP, TURN_LEFT, STOP]))
        assert list(terminated) == [True, False, True]
        # envs 0 and 2 (caller and worker) are done: step env 1 alone, then reset 0 and 2
        before = {k: v.copy() for k, v in venv._obs.items()}
        obs, rewards, terminated, truncated, infos = venv.step(np.array([0, TURN_LEFT, 0]),
                                                               active=np.array([False, True, False]))
        assert not terminated.any() and list(rewards) == [0.0, 0.0, 0.0]
        assert list(infos["_steps"]) == [False, True, False] and infos["steps"][1] == 2
        for i in (0, 2):
            np.testing.assert_array_equal(obs["rgb"][i], before["rgb"][i])
        stepped = obs["rgb"][1]
        obs, infos = venv.reset(options={"reset_mask": np.array([True, False, True])})
        assert list(infos["_episode_id"]) == [True, False, True]
        assert (infos["episode_id"][0], infos["episode_id"][2]) == (eps[1].episode_id, eps[4].episode_id)
        np.testing.assert_array_equal(obs["rgb"][1], stepped)  # env 1 was not reset
        single = ObjectNavEnv(sim_cfg=tiny, episodes=[eps[4]])
        np.testing.assert_array_equal(obs["rgb"][2], single.reset()[0]["rgb"])
        single.close()
        _, _, _, _, infos = venv.step(np.array([TURN_LEFT] * 3))
        assert list(infos["steps"]) == [1, 3, 1]
    finally:
        venv.close()


def test_vector_env_steps_one_worker_while_the_caller_resets_another(tiny):
    """What evaluation's pipeline uses: caller_steps=False (two workers, the caller holds no env),
    step_async on one worker's envs, a reset of the other worker's meanwhile, step_wait; the
    observations are those of a single env playing the same actions."""
    from navllm.sim.vector import make_vector_env

    eps = make_episodes("val", tiny)
    venv = make_vector_env(4, num_processes=3, caller_steps=False, sim_cfg=tiny,
                           episodes_per_env=[eps[0:1], eps[1:2], eps[2:4], eps[4:5]], autoreset_mode="disabled")
    try:
        assert [g.tolist() for g in venv.worker_envs] == [[0, 1], [2, 3]]
        venv.reset()
        first = venv.step_async(np.array([TURN_LEFT, TURN_LEFT, 0, 0]), active=np.array([True, True, False, False]))
        with pytest.raises(RuntimeError, match="still stepping"):
            venv.step_async(np.array([TURN_LEFT] * 4))
        _, infos = venv.reset(options={"reset_mask": np.array([False, False, True, False])})  # worker 2 only
        assert infos["episode_id"][2] == eps[3].episode_id
        obs, _, _, _, infos = venv.step_wait(first)
        assert list(infos["_steps"]) == [True, True, False, False] and list(infos["steps"][:2]) == [1, 1]
        single = ObjectNavEnv(sim_cfg=tiny, episodes=[eps[1]])
        single.reset()
        np.testing.assert_array_equal(obs["rgb"][1], single.step(TURN_LEFT)[0]["rgb"])
        single.close()
        with pytest.raises(RuntimeError, match="no step_async call"):
            venv.step_wait(first)
    finally:
        venv.close()


def test_bench_sim_prints_the_three_rates(capsys):
    import json

    from navllm.bench.sim import main

    assert main(["--profile", "tiny", "--steps", "40", "--num-envs", "2", "--same-walk"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("env_steps_per_s", "raw_render_per_s", "vector_steps_per_s"):
        assert out[key] > 0, out
    assert out["same_walk"] is True and out["num_envs"] == 2 and out["steps"] == 40


WORKER_SCRIPT = '''
import os
import sys

if __name__ == "__mp_main__":  # a spawned child imported this script
    with open(os.environ["NAVLLM_MAIN_IMPORTS"], "a") as f:
        f.write("imported\\n")


def factory(**kwargs):
    from navllm.sim.env import ObjectNavEnv
    return ObjectNavEnv(**kwargs)


if __name__ == "__main__":
    import numpy as np
    from navllm.sim.config import load_sim_config
    from navllm.sim.vector import make_vector_env

    venv = make_vector_env(2, num_processes=2, sim_cfg=load_sim_config("tiny"),
                           env_factory=factory if sys.argv[1] == "main_factory" else None)
    try:
        venv.reset(seed=0)
        _, _, _, _, infos = venv.step(np.array([2, 2]))
        print("steps", [int(n) for n in infos["steps"]])
    finally:
        venv.close()
'''


@pytest.mark.parametrize("factory,imports", [("default", 0), ("main_factory", 1)])
def test_env_workers_import_the_main_script_only_for_a_factory_defined_there(tmp_path, factory, imports):
    """A spawned worker re-imports the parent's __main__ (~2.5 s under `python -m navllm.run`)
    only when it needs something defined there: a user's env factory (navllm.processes)."""
    import os
    import subprocess
    import sys

    script, marker = tmp_path / "script.py", tmp_path / "imports.txt"
    script.write_text(WORKER_SCRIPT)
    out = subprocess.run([sys.executable, str(script), factory], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "NAVLLM_MAIN_IMPORTS": str(marker)})
    assert out.returncode == 0, out.stderr[-3000:]
    assert "steps [1, 1]" in out.stdout
    assert (marker.read_text().count("imported") if marker.exists() else 0) == imports
