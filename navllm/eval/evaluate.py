"""Run an agent on a list of episodes and keep one record per episode.

Each environment plays its own episodes in a worker process (`EnvPool`); the agent sees
the whole batch every step, so a GRU or an LLM decodes all environments at once. The
record of an episode is final when it ends (stop or 500 steps), so the results depend only
on the agent and the episodes, not on how many environments ran them.
"""
from __future__ import annotations

import logging
import math
from typing import Callable

import numpy as np
from tqdm import tqdm

from navllm.eval.agent import Agent
from navllm.eval.pool import EnvPool
from navllm.sim.categories import CATEGORIES

log = logging.getLogger(__name__)

# Metrics averaged over episodes, named as the eval runs log them (issue: exact names).
MEAN_METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "collisions")


def _stack(observations: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in observations]) for k in observations[0]}


def evaluate(
    agent: Agent,
    episodes: list,
    env_factory: Callable,
    num_envs: int = 1,
    on_block: Callable[[int, float], None] | None = None,
    block_size: int = 10,
    progress: bool = True,
) -> list[dict]:
    """Play every episode once; returns records in the order of `episodes`."""
    if not episodes:
        raise ValueError("evaluate() got no episodes: check eval.episodes and sim.splits")
    num_envs = max(1, min(num_envs, len(episodes)))
    order = {id(ep): i for i, ep in enumerate(episodes)}
    queue = list(episodes)
    records: list[dict | None] = [None] * len(episodes)
    finished = 0

    pool = EnvPool(env_factory, num_envs)
    try:
        agent.reset(num_envs)
        current: list[dict | None] = [None] * num_envs  # per env: the episode being played
        last_obs: list[dict | None] = [None] * num_envs
        episode_start = np.zeros(num_envs, dtype=bool)

        def start_next(i: int) -> None:
            if not queue:
                current[i] = None
                return
            ep = queue.pop(0)
            obs, info = pool.reset(i, ep)
            last_obs[i] = obs
            episode_start[i] = True
            current[i] = {"episode": ep, "path": [list(info["position"])], "collision_points": [],
                          "actions": [], "parse_failures": 0}

        for i in range(num_envs):
            start_next(i)

        bar = tqdm(total=len(episodes), desc="eval episodes", disable=not progress, unit="ep")
        while any(c is not None for c in current):
            actions = agent.act(_stack(last_obs), episode_start.copy())
            failures = getattr(agent, "last_parse_failures", None)
            episode_start[:] = False
            active = [i for i in range(num_envs) if current[i] is not None]
            results = pool.step({i: int(actions[i]) for i in active})
            for i in active:
                obs, _, terminated, truncated, info = results[i]
                state = current[i]
                state["actions"].append(int(actions[i]))
                state["path"].append(list(info["position"]))
                if info["collided"]:
                    state["collision_points"].append(list(info["position"]))
                if failures is not None:
                    state["parse_failures"] += int(np.asarray(failures)[i])
                last_obs[i] = obs
                if terminated or truncated:
                    idx = order[id(state["episode"])]
                    records[idx] = _record(state, info)
                    finished += 1
                    bar.update(1)
                    if on_block is not None and finished % block_size == 0:
                        done = [r for r in records if r is not None]
                        on_block(finished, float(np.mean([r["success"] for r in done])))
                    start_next(i)
        bar.close()
    finally:
        pool.close()
    return records  # type: ignore[return-value]


def _record(state: dict, info: dict) -> dict:
    ep = state["episode"]
    steps = len(state["actions"])
    return {
        "episode_id": ep.episode_id,
        "scene_seed": ep.scene_seed,
        "goal_category": CATEGORIES[ep.goal_category],
        "success": float(info["success"]),
        "spl": float(info["spl"]),
        "soft_spl": float(info["soft_spl"]),
        "geodesic_start": float(ep.geodesic_start),
        "distance_to_goal": float(info["distance_to_goal"]),
        "path_length": float(info["path_length"]),
        "collisions": int(info["collisions"]),
        "steps": steps,
        "parse_failures": int(state["parse_failures"]),
        "called_stop": bool(state["actions"] and state["actions"][-1] == 0),
        "path": state["path"],
        "collision_points": state["collision_points"],
        "actions": state["actions"],
    }


def summarize(records: list[dict]) -> dict[str, float]:
    """Means over episodes with the metric names the eval runs log."""
    out = {name: float(np.mean([r[name] for r in records])) for name in MEAN_METRICS}
    out["episodes"] = float(len(records))
    total_steps = sum(r["steps"] for r in records)
    out["parse_failure_rate"] = sum(r["parse_failures"] for r in records) / max(total_steps, 1)
    for cat in sorted({r["goal_category"] for r in records}):
        vals = [r["success"] for r in records if r["goal_category"] == cat]
        out[f"success_{cat}"] = float(np.mean(vals))
    bad = {k: v for k, v in out.items() if not math.isfinite(v)}
    if bad:
        worst = [r["episode_id"] for r in records if not all(math.isfinite(r[n]) for n in MEAN_METRICS)]
        raise ValueError(f"non-finite eval metrics {bad} from episodes {worst[:10]}: a measure returned "
                         "inf/nan (navllm.sim.measures / navgrid.distance_to_goal); the per-episode records "
                         "are saved in the stage's work dir")
    return out
