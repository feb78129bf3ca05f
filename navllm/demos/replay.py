"""Teacher forcing: re-render a demo's observations by replaying its actions in the real env.

The replay checks, step by step, that the environment reproduces the recorded poses and
collision masks, so a demo made by a different version of the world fails loudly instead of
silently training on frames that do not match the actions.
"""

from __future__ import annotations

from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from typing import Iterator

import numpy as np
from omegaconf import DictConfig, OmegaConf

from navllm.demos.storage import Demo
from navllm.processes import main_not_reimported, spawn_context
from navllm.sim.actions import STOP
from navllm.sim.grid import wrap_angle

POSITION_TOLERANCE = 1e-3  # metres; poses are stored as float32
ANGLE_TOLERANCE = 1e-3  # radians


class ReplayMismatch(RuntimeError):
    """The environment did not reproduce a demo's recorded trajectory."""


def prev_actions_of(actions: np.ndarray) -> np.ndarray:
    """PIRLNav's previous-action input: 0 at the episode start, else previous action + 1."""
    prev = np.zeros(len(actions), dtype=np.int64)
    prev[1:] = np.asarray(actions[:-1], dtype=np.int64) + 1
    return prev


def _check_pose(demo: Demo, t: int, info: dict) -> None:
    want = demo.poses[t]
    pos = np.asarray(info["position"], dtype=np.float64)
    bad = (
        np.abs(pos - want[:2]).max() > POSITION_TOLERANCE
        or abs(wrap_angle(float(info["heading"]) - float(want[2]))) > ANGLE_TOLERANCE
        or abs(float(info.get("tilt", want[3])) - float(want[3])) > ANGLE_TOLERANCE
    )
    if bad:
        got = (pos[0], pos[1], float(info["heading"]), float(info.get("tilt", np.nan)))
        raise ReplayMismatch(
            f"demo {demo.episode_id} (scene {demo.episode.scene_seed}): at step {t} the env is at "
            f"pose {np.round(got, 4).tolist()} but the demo recorded {np.round(want, 4).tolist()}; "
            "the world changed since the demos were generated - regenerate them "
            "(navllm.demos.generate_demos) with the current sim config"
        )


def replay_demo(env, demo: Demo) -> dict[str, np.ndarray]:
    """Replay one demo in ``env`` (an `ObjectNavEnv`); returns its per-step arrays."""
    obs, info = env.reset(options={"episode": demo.episode})
    _check_pose(demo, 0, info)
    frames: dict[str, list] = defaultdict(list)
    final_info = info
    for t, action in enumerate(demo.actions):
        for key in ("rgb", "depth", "semantic", "gps", "compass", "objectgoal"):
            frames[key].append(obs[key])
        obs, _, terminated, truncated, final_info = env.step(int(action))
        if not np.array_equal(np.asarray(final_info["collision_mask"], bool), demo.collision_masks[t]):
            raise ReplayMismatch(
                f"demo {demo.episode_id}: collision mask at step {t} is "
                f"{np.asarray(final_info['collision_mask'], bool).astype(int).tolist()} in the env but "
                f"{demo.collision_masks[t].astype(int).tolist()} in the demo; regenerate the demos"
            )
        _check_pose(demo, t + 1, final_info)
        done = terminated or truncated
        if done and t != demo.num_steps - 1:
            raise ReplayMismatch(
                f"demo {demo.episode_id}: the env ended the episode at step {t} of {demo.num_steps}"
            )
    if demo.actions[-1] == STOP and bool(final_info["success"]) != demo.success:
        raise ReplayMismatch(
            f"demo {demo.episode_id}: success is {final_info['success']} in the env but "
            f"{demo.success} in the demo; regenerate the demos"
        )
    actions = demo.actions.astype(np.int64)
    return {
        "episode_id": demo.episode_id,
        "rgb": np.stack(frames["rgb"]).astype(np.uint8),
        "depth": np.stack(frames["depth"]).astype(np.float32),
        "semantic": np.stack(frames["semantic"]).astype(np.int8),
        "gps": np.stack(frames["gps"]).astype(np.float32),
        "compass": np.stack(frames["compass"]).astype(np.float32),
        "objectgoal": np.stack(frames["objectgoal"]).reshape(-1).astype(np.int64),
        "actions": actions,
        "prev_actions": prev_actions_of(actions),
        "collision_mask": demo.collision_masks.copy(),
        "train_mask": demo.train_mask.astype(np.float32),
        "success": float(final_info["success"]),
        "spl": float(final_info["spl"]),
    }


_WORKER_ENV = None
# Fewer demos than this replay in the calling process: starting the pool (two spawned
# interpreters importing the simulator, ~1 s) costs more than the rendering it would split
# (tiny: 8 demos 0.35-0.47 s in process, 1.05 s on 2 workers; 16: 0.64-0.78 against 1.24; 128:
# 5.1-6.1 against 3.9). Rendering is the same either way (tests/test_demos.py).
POOL_MIN_DEMOS = 32


def _replay_chunk(args) -> list[dict]:
    """Worker: one env (and pybullet client) per process, reused across chunks."""
    global _WORKER_ENV
    demos, sim_cfg = args
    if _WORKER_ENV is None:
        from navllm.sim.env import ObjectNavEnv

        _WORKER_ENV = ObjectNavEnv(sim_cfg=sim_cfg, episodes=[demos[0].episode])
    return [replay_demo(_WORKER_ENV, d) for d in demos]


def iter_replay(demos: list[Demo], sim_cfg, num_workers: int = 1, progress: bool = True,
                chunk_size: int = 8, pool_min_demos: int = POOL_MIN_DEMOS) -> Iterator[dict]:
    """Yield `replay_demo` dicts in the order of ``demos`` (streaming, so memory stays bounded);
    `num_workers` processes replay them when there are at least `pool_min_demos`."""
    if num_workers < 1:
        raise ValueError(f"num_workers={num_workers}: need at least 1")
    if not demos:
        return
    scfg = OmegaConf.to_container(sim_cfg, resolve=True) if isinstance(sim_cfg, DictConfig) else sim_cfg
    from tqdm.auto import tqdm

    bar = tqdm(total=len(demos), desc="replay demos", disable=not progress, unit="ep")
    try:
        if num_workers == 1 or len(demos) < pool_min_demos:
            from navllm.sim.env import ObjectNavEnv

            env = ObjectNavEnv(sim_cfg=scfg, episodes=[demos[0].episode])
            try:
                for demo in demos:
                    yield replay_demo(env, demo)
                    bar.update(1)
            finally:
                env.close()
            return
        chunks = [demos[i:i + chunk_size] for i in range(0, len(demos), chunk_size)]
        with ProcessPoolExecutor(max_workers=num_workers, mp_context=spawn_context()) as pool:
            with main_not_reimported():  # map submits every chunk, so every worker starts here
                outputs = pool.map(_replay_chunk, [(c, scfg) for c in chunks])
            for out in outputs:
                for item in out:
                    yield item
                bar.update(len(out))
    finally:
        bar.close()


def replay(demos: list[Demo], sim_cfg, num_workers: int = 1, progress: bool = True,
           pool_min_demos: int = POOL_MIN_DEMOS) -> list[dict]:
    """Re-render every demo's observations (teacher forcing) with the real env.

    Returns one dict per demo, in order: ``rgb`` (T, H, W, 3) uint8, ``depth`` (T, H, W, 1),
    ``semantic`` (T, H, W, 1), ``gps`` (T, 2), ``compass`` (T, 1), ``objectgoal`` (T,),
    ``actions`` (T,), ``prev_actions`` (T,) (0 = start, else previous action + 1),
    ``collision_mask`` (T, 6), ``train_mask`` (T,) float (BC weight 0 on
    perturbation steps), ``episode_id``, plus the env's ``success`` and ``spl``.
    Observation t is what the agent saw before taking ``actions[t]``. Raises
    `ReplayMismatch` if the env does not reproduce the recorded poses.
    """
    return list(iter_replay(demos, sim_cfg, num_workers=num_workers, progress=progress,
                            pool_min_demos=pool_min_demos))
