"""Environments in worker processes, each reset to an episode of our choosing.

Evaluation needs what gymnasium's vector envs do not give: every env plays its own queue
of episodes, and an env whose queue is empty stops being stepped. With one env the pool
runs it in-process (no worker), which keeps tests and debugging simple.
"""
from __future__ import annotations

import multiprocessing as mp
import traceback
from typing import Callable

from navllm.sim.vector import stop_workers


def _worker(conn, env_factory: Callable) -> None:
    import torch

    torch.set_num_threads(1)  # rendering is the work here; leave the cores to the agent
    env = None
    try:
        env = env_factory()
        while True:
            cmd, arg = conn.recv()
            if cmd == "reset":
                conn.send(("ok", env.reset(options={"episode": arg})))
            elif cmd == "step":
                conn.send(("ok", env.step(arg)))
            elif cmd == "close":
                break
    except (EOFError, KeyboardInterrupt):
        pass
    except Exception:  # send the worker's traceback to the parent, which raises it
        conn.send(("error", traceback.format_exc()))
    finally:
        if env is not None:
            env.close()
        conn.close()


class EnvPool:
    def __init__(self, env_factory: Callable, num_envs: int):
        self.num_envs = num_envs
        if num_envs == 1:
            self.local_env = env_factory()
            return
        self.local_env = None
        ctx = mp.get_context("forkserver")  # no forked torch/pybullet state in workers
        self.conns, self.procs = [], []
        for _ in range(num_envs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, env_factory), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)

    def _recv(self, i: int):
        status, payload = self.conns[i].recv()
        if status == "error":
            raise RuntimeError(f"environment worker {i} failed:\n{payload}")
        return payload

    def reset(self, i: int, episode):
        if self.local_env is not None:
            return self.local_env.reset(options={"episode": episode})
        self.conns[i].send(("reset", episode))
        return self._recv(i)

    def step(self, actions: dict[int, int]) -> dict[int, tuple]:
        """Step the envs named in `actions` at once; returns their step results."""
        if self.local_env is not None:
            return {i: self.local_env.step(a) for i, a in actions.items()}
        for i, a in actions.items():
            self.conns[i].send(("step", a))
        return {i: self._recv(i) for i in actions}

    def close(self) -> None:
        if self.local_env is not None:
            self.local_env.close()
            return
        stop_workers(self.conns, self.procs)
