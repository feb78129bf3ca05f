"""Run an agent on a list of episodes and keep one record per episode.

The episodes are split into `num_envs` contiguous queues (episodes come grouped by home, so an
env mostly stays in one home), one per env of a vector env (navllm.sim.vector: several envs per
process, observations in shared memory). For an agent whose compute outweighs the simulation
(`agent.pipelined`, NavLLMAgent) two worker processes step the envs, half each, and the caller
holds none: it computes the actions of one worker's envs while the other worker
steps its own (`step_async` / `step_wait`), so on 2 cores the simulation hides behind the
model's compute; other agents step all envs together, the caller stepping a share itself.
Each env plays its queue once, in order, with autoreset disabled: when its episode ends the
env is reset to the next one and the agent is told (`agent.start_episode`); once its queue is
empty it is no longer stepped, and the agent acts for the envs still playing only.

An agent's actions in an episode depend only on the agent and the episode (the protocol in
navllm.eval.agent), and an env's observations only on its episode and actions, so an episode's
record does not depend on num_envs, on which other episodes are evaluated, on the order in
which they end, or on which envs the agent is asked about together (the same records as a loop
that steps all envs at once).
"""
from __future__ import annotations

import logging
import math
from typing import Callable

import numpy as np
from tqdm import tqdm

from navllm.eval.agent import Agent
from navllm.sim.categories import CATEGORIES
from navllm.sim.vector import make_vector_env, split_episodes

log = logging.getLogger(__name__)

# Metrics averaged over episodes, named as the eval runs log them (issue: exact names).
MEAN_METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "collisions")


def evaluate(
    agent: Agent,
    episodes: list,
    env_factory: Callable,
    num_envs: int = 1,
    on_block: Callable[[int, float], None] | None = None,
    block_size: int = 10,
    progress: bool = True,
    on_record: Callable[[dict], None] | None = None,
    finished_before: int = 0,
) -> list[dict]:
    """Play every episode once; returns records in the order of `episodes`.

    `env_factory(episodes=[...])` builds one env (an ObjectNavEnv playing those episodes in
    order); it must pickle, as the vector env's workers are spawned. `on_record(record)` is
    called as each episode ends (in the order they end, not the order of `episodes`). The
    progress bar counts `finished_before` episodes (an interrupted attempt's) as done."""
    if not episodes:
        raise ValueError("evaluate() got no episodes: check eval.episodes and sim.splits")
    num_envs = max(1, min(num_envs, len(episodes)))
    queues = split_episodes(episodes, num_envs)
    first = np.cumsum([0] + [len(q) for q in queues])  # queue i is episodes[first[i]:first[i + 1]]
    started = np.zeros(num_envs, dtype=np.int64)  # episodes each env has begun
    records: list[dict | None] = [None] * len(episodes)
    traces: list[dict | None] = [None] * num_envs  # per env: the episode being played
    finished = 0

    def begin(i: int, info: dict) -> None:  # env i has been reset to the next episode of its queue
        ep = queues[i][started[i]]
        if info["episode_id"] != ep.episode_id:
            raise RuntimeError(f"env {i} was reset to {info['episode_id']}, expected {ep.episode_id}")
        agent.start_episode(i, ep)
        traces[i] = {"episode": ep, "index": int(first[i] + started[i]), "path": [info["position"].tolist()],
                     "collision_points": [], "actions": [], "parse_failures": 0, "followed_suggestion": None}
        started[i] += 1

    # Two workers step the envs (one each half); the caller holds none, so that it computes the
    # agent's actions for one worker's envs while the other worker steps its own (on 2 cores the
    # simulation then hides behind the model's compute). An env's actions depend on its own
    # observations only, so the records are those of a loop that steps all envs together.
    # Only for an agent whose compute outweighs the simulation (`pipelined = True`, NavLLMAgent):
    # for a light one (IL: ~0.7x on 2 cores) the caller steps a share itself, all envs together.
    pipelined = bool(getattr(agent, "pipelined", False)) and num_envs >= 2
    if pipelined:
        venv = make_vector_env(num_envs, episodes_per_env=queues, autoreset_mode="disabled", env_factory=env_factory,
                               num_processes=3, caller_steps=False)
    else:
        venv = make_vector_env(num_envs, episodes_per_env=queues, autoreset_mode="disabled", env_factory=env_factory)
    try:
        agent.reset(num_envs)
        obs, infos = venv.reset()
        for i in range(num_envs):
            begin(i, _info_of(infos, i))
        active = np.ones(num_envs, dtype=bool)  # envs still playing an episode
        bar = tqdm(total=finished_before + len(episodes), initial=finished_before, desc="eval episodes",
                   disable=not progress, unit="ep")
        pending: dict[int, tuple] = {}  # worker -> (envs acting, their actions, parse failures, followed, step mask)

        def act_and_step(w: int, group: np.ndarray) -> None:
            envs = group[active[group]]
            if len(envs) == 0:
                return
            env_actions = agent.act({k: v[envs] for k, v in obs.items()}, envs)
            failures = getattr(agent, "last_parse_failures", None)
            followed = getattr(agent, "last_followed_suggestion", None)
            actions = np.zeros(num_envs, dtype=np.int64)  # inactive envs are not stepped
            actions[envs] = env_actions
            mask = np.zeros(num_envs, dtype=bool)
            mask[envs] = True
            pending[w] = (envs, env_actions, None if failures is None else np.asarray(failures),
                          None if followed is None else np.asarray(followed), venv.step_async(actions, active=mask))

        groups = venv.worker_envs if pipelined else [np.arange(num_envs)]
        for w, group in enumerate(groups):
            act_and_step(w, group)
        while pending:
            for w, group in enumerate(groups):
                if w not in pending:
                    continue
                envs, env_actions, failures, followed, mask = pending.pop(w)
                new_obs, _, terminated, truncated, infos = venv.step_wait(mask)
                for k in obs:
                    obs[k][envs] = new_obs[k][envs]
                ended = terminated | truncated
                for j, i in enumerate(envs):
                    trace = traces[i]
                    trace["actions"].append(int(env_actions[j]))
                    trace["path"].append(infos["position"][i].tolist())
                    if infos["collided"][i]:
                        trace["collision_points"].append(infos["position"][i].tolist())
                    if failures is not None:
                        trace["parse_failures"] += int(failures[j])
                    if followed is not None:
                        trace["followed_suggestion"] = (trace["followed_suggestion"] or 0) + int(followed[j])
                    if ended[i]:
                        records[trace["index"]] = _record(trace, _info_of(infos, i))
                        if on_record is not None:
                            on_record(records[trace["index"]])
                        finished += 1
                        bar.update(1)
                        if on_block is not None and finished % block_size == 0:
                            done = [r for r in records if r is not None]
                            on_block(finished, float(np.mean([r["success"] for r in done])))
                more = ended & (started < first[1:] - first[:-1])
                active &= ~ended | more
                if more.any():  # only this worker's envs: the other may be stepping
                    reset_obs, infos = venv.reset(options={"reset_mask": more})
                    for k in obs:
                        obs[k][more] = reset_obs[k][more]
                    for i in np.flatnonzero(more):
                        begin(i, _info_of(infos, i))
                act_and_step(w, group)
        bar.close()
    finally:
        venv.close()
    return records  # type: ignore[return-value]


def _info_of(infos: dict, i: int) -> dict:
    """Env i's info out of the vector env's batched infos (one array per key)."""
    return {k: v[i] for k, v in infos.items() if not k.startswith("_")}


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
        # steps whose action was the history collector's most likely one (NavLLM with a collector)
        "followed_suggestion": state["followed_suggestion"],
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
    followed = [r.get("followed_suggestion") for r in records]
    if followed and all(f is not None and f == f for f in followed):  # NaN: a CSV row without it
        # how often Ours took the IL collector's most likely action: near 1, Ours is IL (argmax)
        out["suggestion_follow_rate"] = sum(followed) / max(total_steps, 1)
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
