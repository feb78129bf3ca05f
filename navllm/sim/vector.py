"""Several ObjectNavEnvs stepped in parallel processes, several envs per process.

    venv = make_vector_env(8, num_processes=2, split="val", profile="small")          # same kwargs for all
    venv = make_vector_env(4, sim_cfg=cfg, episodes_per_env=split_episodes(eps, 4))  # own list per env
    obs, infos = venv.reset()
    obs, rewards, terminated, truncated, infos = venv.step(actions)

A `gymnasium.vector.VectorEnv` with gymnasium's batching of observations and infos. Why not
gymnasium's AsyncVectorEnv: it runs one env per process, so every env step pays a round trip
(pipe, wake-up, pickling) that on this project's VMs costs 0.3-0.5 ms, a fifth of a 64x64 step,
and 2 envs on 2 cores reach only ~1.3x one env. Here the envs are split into `num_processes`
contiguous shares. The caller steps the first share itself while each of `num_processes - 1`
worker processes steps another, in a loop, writing the observations straight into shared
memory; one small message per worker per step carries rewards, flags and infos (already as
one array per key, built by the worker). So the round trip is paid once per worker, not once
per env, and no core sits idle in a caller that only waits: on 2 cores, 8 envs in the caller
and one worker step at 1.7-1.85x one env (1.79x when all render the same views), where an idle
caller with two workers reached ~1.6x.

Autoreset (default "same_step"): when env i finishes, the same `step` call resets it and returns
the *new* episode's first observation in obs[i]; the finished episode's last observation and
info are in `infos["final_obs"][i]` / `infos["final_info"][...][i]` (valid where
`infos["_final_info"][i]`). So `episode_start = terminated | truncated` for the next `act`.
"next_step" is gymnasium's default (the step after the end resets instead); "disabled" never
resets (the caller does). Each env cycles through its own episode list in order.

Subsets: `reset(options={"reset_mask": mask})` resets only the envs where mask is True
(gymnasium's convention), and `step(actions, active=mask)` steps only those (the others keep
their observation and are absent from the infos); only the workers holding such envs are
asked. `step(...)` is `step_wait(step_async(...))`: between the two the caller may compute, or
reset and step_async the envs of other workers. Evaluation (navllm/eval/evaluate.py) runs with
autoreset "disabled" and `caller_steps=False` (the caller holds no env, two workers hold half
each): it computes one worker's actions while the other worker steps. Each env plays its own
queue of episodes once, reset by the caller when one ends, and an env whose queue is empty is
no longer stepped.

Workers start with `spawn` (no pybullet or torch state inherited from the parent).

Every process polls its pipe for `spin_s` seconds (yielding the core) before blocking on it: a
caller that steps in a tight loop sends the next command within the spin, and a worker's reply
mostly comes within it too, so neither side pays a wake-up (a cross-core wake-up costs the
most on a VM). `spin_s=0` blocks at once (use it when the caller thinks for long between steps,
e.g. a big policy on few cores, or when there are more processes than cores).
"""
from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import sys
import time
import traceback

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from navllm.processes import main_not_reimported, spawn_context
from navllm.sim.episodes import Episode

AUTORESET_MODES = {"same_step": AutoresetMode.SAME_STEP, "next_step": AutoresetMode.NEXT_STEP,
                   "disabled": AutoresetMode.DISABLED}


def _make_env(kwargs: dict, env_factory=None):
    if env_factory is None:
        from navllm.sim.env import ObjectNavEnv as env_factory
    return env_factory(**kwargs)


def _recv(conn, spin_s: float):
    """conn.recv(), after busy-polling up to `spin_s` seconds (yielding the core)."""
    deadline = time.perf_counter() + spin_s
    while not conn.poll() and time.perf_counter() < deadline:
        os.sched_yield()
    return conn.recv()


def _obs_views(buffers: dict, space: gym.spaces.Dict, num_envs: int) -> dict[str, np.ndarray]:
    """(num_envs, *shape) numpy views of the shared observation buffers."""
    return {k: np.frombuffer(buffers[k], dtype=s.dtype).reshape(num_envs, *s.shape) for k, s in space.items()}


def info_columns(env_infos: list[dict]) -> dict | None:
    """One array per key for flat infos with the same keys (a step's infos are), the arrays that
    gymnasium's per-env `_add_info` builds; None when the infos are not alike."""
    if any(info is None for info in env_infos):  # an env not reset yet
        return None
    keys = env_infos[0].keys()
    if any(info.keys() != keys for info in env_infos) or any(isinstance(v, dict) for v in env_infos[0].values()):
        return None
    columns = {}
    for key, first in env_infos[0].items():
        values = [info[key] for info in env_infos]
        if type(first) in (int, float, bool) or isinstance(first, np.number):
            columns[key] = np.array(values, dtype=type(first))
        elif isinstance(first, np.ndarray):
            columns[key] = np.stack(values).astype(first.dtype, copy=False)
        else:
            columns[key] = np.empty(len(values), dtype=object)
            columns[key][:] = values
    return columns


class EnvShare:
    """Envs first .. first+len(envs)-1 of a vector env, stepped in turn in one process (a worker's,
    or the caller's own share); their observations go to the shared buffers."""

    def __init__(self, env_kwargs: list[dict], first: int, buffers: dict, num_envs: int, autoreset_mode: str,
                 env_factory=None):
        self.envs = [_make_env(kw, env_factory) for kw in env_kwargs]
        self.first, self.autoreset_mode = first, autoreset_mode
        self.obs_buf = _obs_views(buffers, self.envs[0].observation_space, num_envs)
        self.needs_reset = [False] * len(self.envs)
        self.last_infos: list = [None] * len(self.envs)  # each env's latest info (reset or step)
        self.stepped: list = []  # which envs the last step stepped

    def _write(self, j: int, obs: dict) -> None:
        for key, value in obs.items():
            self.obs_buf[key][self.first + j] = value

    def reset(self, seeds: list, options, mask: list) -> list[tuple[int, dict]]:
        """Reset the envs where mask[j]; returns their (j, info)."""
        infos = []
        for j, env in enumerate(self.envs):
            if mask[j]:
                obs, info = env.reset(seed=seeds[j], options=options)
                self._write(j, obs)
                infos.append((j, info))
                self.needs_reset[j], self.last_infos[j] = False, info
        return infos

    def step(self, actions: list[int], active: list[bool]) -> tuple:
        """(rewards, terminated, truncated, info columns or None, [(j, final obs and info)]); an env
        that is not `active` is not stepped (reward 0, flags False, its last info as a placeholder)."""
        rewards, terminated, truncated, finals = [], [], [], []
        for j, (env, action) in enumerate(zip(self.envs, actions)):
            reward, term, trunc = 0.0, False, False
            if not active[j]:  # left as it is
                pass
            elif self.autoreset_mode == "next_step" and self.needs_reset[j]:
                obs, info = env.reset()
                self._write(j, obs)
                self.needs_reset[j], self.last_infos[j] = False, info
            else:
                obs, reward, term, trunc, info = env.step(action)
                if self.autoreset_mode == "same_step" and (term or trunc):
                    finals.append((j, {"final_obs": obs, "final_info": info}))
                    obs, info = env.reset()
                self.needs_reset[j] = term or trunc
                self._write(j, obs)
                self.last_infos[j] = info
            rewards.append(reward)
            terminated.append(term)
            truncated.append(trunc)
        self.stepped = list(active)
        # the infos as columns, built by each process for its own share, in parallel
        return rewards, terminated, truncated, info_columns(self.last_infos), finals

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _worker(conn, env_kwargs: list[dict], first: int, buffers: dict, num_envs: int, autoreset_mode: str,
            spin_s: float, env_factory) -> None:
    """Serves an EnvShare: commands come from `conn`, replies go back on it."""
    # rendering is the work here: leave the cores to the caller. The envs do not use torch, and
    # importing it only to set its threads would cost each worker ~2 s of start-up; an env that
    # imports it later reads OMP_NUM_THREADS.
    os.environ["OMP_NUM_THREADS"] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    share = None
    try:
        share = EnvShare(env_kwargs, first, buffers, num_envs, autoreset_mode, env_factory)
        while True:
            cmd, arg = _recv(conn, spin_s)
            if cmd == "reset":  # arg: (seeds, options, which envs)
                conn.send(("ok", share.reset(*arg)))
            elif cmd == "step":  # arg: this worker's (actions, which envs)
                conn.send(("ok", share.step(*arg)))
            elif cmd == "infos":  # the last step's infos one by one (when they were not alike)
                conn.send(("ok", (share.last_infos, share.stepped)))
            elif cmd == "close":
                break
    except (EOFError, KeyboardInterrupt):
        pass
    except Exception:  # the parent raises it with this worker's traceback
        conn.send(("error", traceback.format_exc()))
    finally:
        if share is not None:
            share.close()
        conn.close()


def stop_workers(conns, procs, timeout_s: float = 5.0) -> None:
    """Ask each worker to close (a ("close", None) command), wait, terminate stragglers."""
    for conn in conns:
        try:
            conn.send(("close", None))
        except (BrokenPipeError, OSError):  # the worker is gone already
            pass
    for proc in procs:
        proc.join(timeout=timeout_s)
        if proc.is_alive():
            proc.terminate()
    for conn in conns:
        conn.close()


class ObjectNavVectorEnv(gym.vector.VectorEnv):
    """`len(env_kwargs)` ObjectNavEnvs in `num_processes` processes: the caller's and
    `num_processes - 1` workers' (see the module docstring); with `caller_steps=False` the
    caller holds no env and the envs are split among the `num_processes - 1` workers."""

    def __init__(self, env_kwargs: list[dict], num_processes: int, autoreset_mode: str = "same_step",
                 spin_s: float = 0.002, context: str = "spawn", env_factory=None, caller_steps: bool = True):
        probe = _make_env(env_kwargs[0], env_factory)  # builds no pybullet world until its first reset
        self.num_envs = len(env_kwargs)
        self.single_observation_space, self.single_action_space = probe.observation_space, probe.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**probe.metadata, "autoreset_mode": AUTORESET_MODES[autoreset_mode]}
        self.render_mode, self.spin_s, self.closed = None, float(spin_s), False

        ctx = spawn_context() if context == "spawn" else mp.get_context(context)
        # RawArray: plain shared memory handed to the workers at start (no locks, no resource tracker)
        self._buffers = {k: ctx.RawArray(ctypes.c_uint8, self.num_envs * int(np.prod(s.shape)) * s.dtype.itemsize)
                         for k, s in self.single_observation_space.items()}
        self._obs = _obs_views(self._buffers, self.single_observation_space, self.num_envs)
        shares = num_processes if caller_steps else num_processes - 1
        bounds = np.linspace(0, self.num_envs, shares + 1).round().astype(int)
        self._slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        if not caller_steps:
            self._slices.insert(0, slice(0, 0))
        # _slices[0]: the caller's own share (empty with caller_steps=False), _slices[w]: worker w's.
        # By default the caller steps the first share itself: it would only wait for the workers
        # otherwise; a caller that computes while the workers step (evaluate) holds none.
        self._own = EnvShare(env_kwargs[self._slices[0]], 0, self._buffers, self.num_envs, autoreset_mode,
                             env_factory) if caller_steps else None
        self._conns, self._procs = [], []
        self._pending: list[tuple] = []  # step_async calls not yet waited for: (active, workers, own result)
        for part in self._slices[1:]:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, daemon=True, name=f"navllm-env-{part.start}-{part.stop - 1}",
                               args=(child, env_kwargs[part], part.start, self._buffers, self.num_envs,
                                     autoreset_mode, self.spin_s, env_factory))
            with main_not_reimported(env_factory):
                proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)

    @property
    def worker_envs(self) -> list[np.ndarray]:
        """The envs of each worker, in worker order (the caller's own share excluded)."""
        return [np.arange(part.start, part.stop) for part in self._slices[1:]]

    def _gather(self, workers: list[int]) -> dict:
        """{w: reply} of these workers (1-based); a failed worker's traceback is raised here."""
        replies = {}
        for w in workers:
            try:
                status, payload = _recv(self._conns[w - 1], self.spin_s)
            except (EOFError, ConnectionError):  # its end of the pipe closed
                raise RuntimeError(f"environment worker {w} (envs {self._slices[w].start}.."
                                   f"{self._slices[w].stop - 1}) died without a word") from None
            if status == "error":
                raise RuntimeError(f"environment worker {w} (envs {self._slices[w].start}.."
                                   f"{self._slices[w].stop - 1}) failed:\n{payload}")
            replies[w] = payload
        return replies

    def _workers_of(self, mask: np.ndarray) -> list[int]:
        """The workers (1-based) holding an env where mask is True."""
        return [w for w in range(1, len(self._slices)) if mask[self._slices[w]].any()]

    def _send(self, cmd: str, worker_args: dict) -> None:
        busy = {w for _, workers, _ in self._pending for w in workers} & set(worker_args)
        if busy:
            raise RuntimeError(f"{cmd}: workers {sorted(busy)} are still stepping; step_wait() for them first")
        for w, arg in worker_args.items():
            self._conns[w - 1].send((cmd, arg))

    def _run(self, cmd: str, worker_args: dict, own_call):
        """Send `cmd` to the workers in `worker_args` ({w: arg}), run `own_call()` on the caller's
        share meanwhile (when it has one), and return (own result, {w: reply}). The replies are
        collected even when the own share raises, so that no stale reply is left in a pipe."""
        self._send(cmd, worker_args)
        try:
            own = own_call() if self._own is not None else None
        finally:
            replies = self._gather(list(worker_args))
        return own, replies

    def _observations(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._obs.items()}  # the buffers are overwritten by the next step

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """All envs, or (gymnasium's convention) only those where `options["reset_mask"]` is True:
        the others keep their observation, and the infos hold the reset envs only (`_key` masks).
        Only the workers holding a reset env are asked (the others may be stepping meanwhile)."""
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset(seed=...) got {len(seeds)} seeds for {self.num_envs} envs")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        mask = np.ones(self.num_envs, bool) if mask is None else np.asarray(mask)
        if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), "
                             f"got {mask.dtype} {mask.shape}")
        own = self._slices[0]
        own_result, replies = self._run(
            "reset", {w: (seeds[self._slices[w]], options, mask[self._slices[w]].tolist())
                      for w in self._workers_of(mask)},
            lambda: self._own.reset(seeds[own], options, mask[own].tolist()))
        infos = {}
        for w, env_infos in [(0, own_result or []), *replies.items()]:
            for j, info in env_infos:
                infos = self._add_info(infos, info, self._slices[w].start + j)
        return self._observations(), infos

    def step(self, actions, active=None):
        """Step every env, or only those where `active` (bool, one per env) is True: the others are
        left as they are (observation unchanged, reward 0, flags False, absent from the infos:
        their `_key` masks are False), e.g. envs with no episode left to play."""
        active = self.step_async(actions, active)
        return self.step_wait(active)

    def step_async(self, actions, active=None) -> np.ndarray:
        """Start stepping the envs where `active` (as `step`): the workers holding them are sent
        their actions and the caller steps its own share; returns the mask to give step_wait.
        While they step, the caller may compute, reset or step_async envs of other workers."""
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,):
            raise ValueError(f"step() needs one action per env: shape ({self.num_envs},), got {actions.shape}")
        active = np.ones(self.num_envs, bool) if active is None else np.asarray(active, bool)
        if active.shape != (self.num_envs,):
            raise ValueError(f"step(active=...) needs one flag per env: shape ({self.num_envs},), got {active.shape}")
        workers = self._workers_of(active)
        self._send("step", {w: (actions[self._slices[w]].tolist(), active[self._slices[w]].tolist()) for w in workers})
        own = self._slices[0]
        own_result = None
        if self._own is not None:
            try:
                own_result = self._own.step(actions[own].tolist(), active[own].tolist())
            except BaseException:
                self._gather(workers)  # no stale reply left in a pipe
                raise
        self._pending.append((active.copy(), workers, own_result))
        return active.copy()

    def step_wait(self, active=None):
        """(obs, rewards, terminated, truncated, infos) of the step_async call made with `active`
        (default: the oldest pending one); only the rows of its envs are new."""
        match = [i for i, (mask, _, _) in enumerate(self._pending) if active is None or np.array_equal(mask, active)]
        if not match:
            raise RuntimeError("step_wait(): no step_async call with these envs is pending")
        mask, workers, own_result = self._pending.pop(match[0])
        shares = ([(0, own_result)] if own_result is not None else []) + list(self._gather(workers).items())
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        columns, finals = [], []
        for w, (r, term, trunc, cols, share_finals) in shares:
            part = self._slices[w]
            rewards[part], terminated[part], truncated[part] = r, term, trunc
            columns.append((w, cols))
            finals += [(part.start + j, final) for j, final in share_finals]
        infos = self._merge_columns(columns, mask)
        for i, final in finals:
            infos = self._add_info(infos, final, i)
        return self._observations(), rewards, terminated, truncated, infos

    def _merge_columns(self, columns: list, present: np.ndarray) -> dict:
        """The stepped shares' info columns ([(w, columns)]) as full-length arrays, with
        gymnasium's `_key` masks (True where the env was stepped); when some share's infos were
        not alike, they are fetched one by one and added as gymnasium does."""
        if columns and all(c is not None for _, c in columns) and all(c.keys() == columns[0][1].keys()
                                                                        for _, c in columns):
            infos = {}
            for key in columns[0][1]:
                first = columns[0][1][key]
                full = np.empty(self.num_envs, dtype=object) if first.dtype == object else \
                    np.zeros((self.num_envs, *first.shape[1:]), dtype=first.dtype)
                for w, c in columns:
                    full[self._slices[w]] = c[key]
                infos[key], infos[f"_{key}"] = full, present.copy()
            return infos
        own, replies = self._run("infos", {w: None for w, _ in columns if w > 0},
                                 lambda: (self._own.last_infos, self._own.stepped))
        infos = {}
        for w, (share_infos, stepped) in ([(0, own)] if any(w == 0 for w, _ in columns) else []) + list(replies.items()):
            for j, (info, was_stepped) in enumerate(zip(share_infos, stepped)):
                if was_stepped:
                    infos = self._add_info(infos, info, self._slices[w].start + j)
        return infos

    def _batch_infos(self, env_infos: list[dict]) -> dict:
        """What `step` returns as infos for these per-env infos (one share's columns, or one by one)."""
        columns = info_columns(env_infos)
        if columns is None:
            infos = {}
            for i, info in enumerate(env_infos):
                infos = self._add_info(infos, info, i)
            return infos
        present = np.ones(len(env_infos), dtype=np.bool_)
        return {k: v for key, col in columns.items() for k, v in ((key, col), (f"_{key}", present.copy()))}

    def close_extras(self, **kwargs):
        stop_workers(self._conns, self._procs)
        if self._own is not None:
            self._own.close()


def split_episodes(episodes: list[Episode], n: int) -> list[list[Episode]]:
    """Contiguous, near-equal chunks (contiguous keeps each env in few homes: fewer scene rebuilds)."""
    if n < 1:
        raise ValueError(f"n={n}: need at least one chunk")
    k, r = divmod(len(episodes), n)
    bounds = [i * k + min(i, r) for i in range(n + 1)]
    return [list(episodes[bounds[i]:bounds[i + 1]]) for i in range(n)]


def make_vector_env(num_envs: int, episodes_per_env: list[list[Episode]] | None = None,
                    num_processes: int | None = None, autoreset_mode: str = "same_step", context: str = "spawn",
                    spin_s: float = 0.002, env_factory=None, caller_steps: bool = True,
                    **env_kwargs) -> ObjectNavVectorEnv:
    """`num_envs` ObjectNavEnv(**env_kwargs) stepped in `num_processes` processes, the caller's
    and `num_processes - 1` workers' (default: one per core, at most one per env; 1 steps all in
    the caller); `episodes_per_env[i]` (optional) becomes env i's `episodes`; `spin_s`: how long
    an idle worker polls before it blocks. `env_factory` (default ObjectNavEnv; picklable, as the
    workers are spawned) builds each env as env_factory(**env_kwargs, episodes=...). With
    `caller_steps=False` the caller holds no env: the envs go to `num_processes - 1` workers
    (evaluate: the caller computes for one worker's envs while the other steps)."""
    if num_envs < 1:
        raise ValueError(f"num_envs={num_envs}: need at least 1")
    num_processes = min(num_envs, os.cpu_count() or 1) if num_processes is None else int(num_processes)
    if not 1 <= num_processes <= num_envs + (0 if caller_steps else 1) or (not caller_steps and num_processes < 2):
        raise ValueError(f"num_processes={num_processes}: need 1 <= num_processes <= num_envs={num_envs} (with "
                         f"caller_steps=False: 2 <= num_processes <= num_envs + 1, the caller holding no env)")
    if spin_s < 0:
        raise ValueError(f"spin_s={spin_s}: must be >= 0 seconds (0 blocks at once)")
    if autoreset_mode not in AUTORESET_MODES:
        raise ValueError(f"autoreset_mode={autoreset_mode!r}: expected one of {list(AUTORESET_MODES)}")
    if episodes_per_env is not None:
        if len(episodes_per_env) != num_envs or any(not e for e in episodes_per_env):
            raise ValueError(f"episodes_per_env has {len(episodes_per_env)} lists (sizes "
                             f"{[len(e) for e in episodes_per_env]}); need {num_envs} non-empty lists "
                             "(split_episodes(episodes, num_envs) makes them)")
        if "episodes" in env_kwargs:
            raise ValueError("pass either episodes= (shared) or episodes_per_env=, not both")
    kwargs = [dict(env_kwargs) for _ in range(num_envs)]
    if episodes_per_env is not None:
        for kw, eps in zip(kwargs, episodes_per_env):
            kw["episodes"] = list(eps)
    return ObjectNavVectorEnv(kwargs, num_processes, autoreset_mode=autoreset_mode, spin_s=spin_s, context=context,
                              env_factory=env_factory, caller_steps=caller_steps)
