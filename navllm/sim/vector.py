"""Several ObjectNavEnvs stepped in parallel processes (gymnasium AsyncVectorEnv, shared memory).

    venv = make_vector_env(2, split="val", profile="small")                       # same kwargs for all
    venv = make_vector_env(2, sim_cfg=cfg, episodes_per_env=split_episodes(eps, 2))  # own list per env
    obs, infos = venv.reset()
    obs, rewards, terminated, truncated, infos = venv.step(actions)

Autoreset (default "same_step"): when env i finishes, the same `step` call resets it and returns the
*new* episode's first observation in obs[i]; the finished episode's last observation and info are in
`infos["final_obs"][i]` / `infos["final_info"][...][i]` (valid where `infos["_final_info"][i]`).
So `episode_start = terminated | truncated` for the next `act`. Each env cycles through its own
episode list in order; an evaluation loop counts finished episodes per env and stops there.
Pass autoreset_mode="next_step" for gymnasium's default (the step after the end resets instead).
Workers start with `spawn` (no pybullet or torch state inherited from the parent).

Workers poll their pipe for `spin_s` seconds (yielding the core) before blocking on it: on this
project's VMs waking a process blocked on a pipe costs 0.3-0.5 ms, a fifth of an env step, and a
caller that steps in a tight loop sends the next command well within the spin. `spin_s=0` blocks
at once (use it when the caller thinks for long between steps, e.g. a big policy on few cores).
"""
from __future__ import annotations

import os
import time
from functools import partial

import gymnasium as gym
from gymnasium.vector import AutoresetMode
from gymnasium.vector.async_vector_env import _async_worker

from navllm.sim.episodes import Episode


def _make_env(**kwargs):
    from navllm.sim.env import ObjectNavEnv

    return ObjectNavEnv(**kwargs)


class SpinningConnection:
    """A pipe end whose recv() busy-polls up to `spin_s` seconds (yielding the core) before blocking."""

    def __init__(self, conn, spin_s: float):
        self._conn, self.spin_s = conn, float(spin_s)

    def recv(self):
        deadline = time.perf_counter() + self.spin_s
        while not self._conn.poll() and time.perf_counter() < deadline:
            os.sched_yield()
        return self._conn.recv()

    def __getattr__(self, name):  # send, poll, close, ... as the wrapped connection
        return getattr(self._conn, name)


def _spinning_worker(index, env_fn, pipe, parent_pipe, shared_memory, error_queue, autoreset_mode, *rest,
                     spin_s: float = 0.0):
    """gymnasium's own AsyncVectorEnv worker, reading its commands through a SpinningConnection."""
    _async_worker(index, env_fn, SpinningConnection(pipe, spin_s), parent_pipe, shared_memory, error_queue,
                  autoreset_mode, *rest)


def split_episodes(episodes: list[Episode], n: int) -> list[list[Episode]]:
    """Contiguous, near-equal chunks (contiguous keeps each env in few homes: fewer scene rebuilds)."""
    if n < 1:
        raise ValueError(f"n={n}: need at least one chunk")
    k, r = divmod(len(episodes), n)
    bounds = [i * k + min(i, r) for i in range(n + 1)]
    return [list(episodes[bounds[i]:bounds[i + 1]]) for i in range(n)]


def make_vector_env(num_envs: int, episodes_per_env: list[list[Episode]] | None = None,
                    autoreset_mode: str = "same_step", context: str = "spawn", spin_s: float = 0.002,
                    **env_kwargs) -> gym.vector.AsyncVectorEnv:
    """`num_envs` ObjectNavEnv(**env_kwargs) in worker processes; `episodes_per_env[i]` (optional)
    becomes env i's `episodes`; `spin_s`: how long an idle worker polls before it blocks."""
    if spin_s < 0:
        raise ValueError(f"spin_s={spin_s}: must be >= 0 seconds (0 blocks at once)")
    if num_envs < 1:
        raise ValueError(f"num_envs={num_envs}: need at least 1")
    if episodes_per_env is not None:
        if len(episodes_per_env) != num_envs or any(not e for e in episodes_per_env):
            raise ValueError(f"episodes_per_env has {len(episodes_per_env)} lists (sizes "
                             f"{[len(e) for e in episodes_per_env]}); need {num_envs} non-empty lists "
                             "(split_episodes(episodes, num_envs) makes them)")
        if "episodes" in env_kwargs:
            raise ValueError("pass either episodes= (shared) or episodes_per_env=, not both")
    modes = {"same_step": AutoresetMode.SAME_STEP, "next_step": AutoresetMode.NEXT_STEP,
             "disabled": AutoresetMode.DISABLED}
    if autoreset_mode not in modes:
        raise ValueError(f"autoreset_mode={autoreset_mode!r}: expected one of {list(modes)}")
    fns = []
    for i in range(num_envs):
        kw = dict(env_kwargs)
        if episodes_per_env is not None:
            kw["episodes"] = list(episodes_per_env[i])
        fns.append(partial(_make_env, **kw))
    return gym.vector.AsyncVectorEnv(fns, shared_memory=True, context=context, autoreset_mode=modes[autoreset_mode],
                                     worker=partial(_spinning_worker, spin_s=spin_s))
