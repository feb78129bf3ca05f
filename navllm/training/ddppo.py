"""DD-PPO (Wijmans et al. 2019): decentralised distributed PPO with torch.distributed.

Every worker steps its own environments on its own share of the training episodes, runs the
PPO update of `navllm.training.ppo` on its own rollout, and all-reduces (averages) gradients
before each optimizer step, so all workers hold identical weights after every update (they
start from rank 0's weights, broadcast once). The RunningMeanAndVar input statistics, which
each worker accumulates from its own frames, are averaged after every update too.

Launching (`launch`):
- one machine: rank 0 runs in the calling process (it logs to the stage's MLflow run) and
  ranks 1..W-1 are spawned with torch.multiprocessing; they meet over gloo (CPU) on
  127.0.0.1 and a free port;
- torchrun / many machines: when RANK and WORLD_SIZE are in the environment (with
  MASTER_ADDR / MASTER_PORT), this process is that rank and joins with `init_method=env://`.
  Ranks other than 0 then write no checkpoint and log nothing; all ranks resume from the
  checkpoint in the (shared) stage workdir.

Not implemented from the paper: the straggler pre-emption threshold (the slowest 40% of
workers end their rollout early); on one machine with equal workers it changes little.
"""
from __future__ import annotations

import dataclasses
import datetime
import logging
import os
import socket
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
import torch.distributed as dist
import torch.nn as nn

from navllm.config_values import to_dataclass
from navllm.processes import main_not_reimported, spawn_context
from navllm.devices import resolve_device
from navllm.training.ppo import EpisodeSampler, PPOConfig, PPOTrainer, RolloutCollector, linear_decay_lr

log = logging.getLogger(__name__)

RL_CHECKPOINT = "rl_policy.safetensors"  # what train_rl writes into its workdir (ILAgent loads it)


# --- the process group ---------------------------------------------------------------------


class DistContext:
    """The collective operations DD-PPO needs, over the default (gloo) process group."""

    def __init__(self, rank: int, world_size: int):
        self.rank, self.world_size = rank, world_size

    def all_reduce_grads(self, params: Sequence[nn.Parameter]) -> None:
        """Average the gradients of `params` over all workers (one flat all-reduce)."""
        params = list(params)
        if not params:
            return
        for p in params:
            if p.grad is None:  # keep the flat buffer's layout identical on every rank
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in params])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat /= self.world_size
        offset = 0
        for p in params:
            n = p.numel()
            p.grad.copy_(flat[offset: offset + n].view_as(p.grad))
            offset += n

    def average_buffers(self, module: nn.Module) -> None:
        """Average floating-point buffers (input-normalisation statistics) over workers."""
        bufs = [b for b in module.buffers() if b.is_floating_point()]
        if not bufs:
            return
        flat = torch.cat([b.reshape(-1) for b in bufs])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat /= self.world_size
        offset = 0
        for b in bufs:
            b.copy_(flat[offset: offset + b.numel()].view_as(b))
            offset += b.numel()

    def broadcast_module(self, module: nn.Module, src: int = 0) -> None:
        with torch.no_grad():
            for t in list(module.parameters()) + list(module.buffers()):
                dist.broadcast(t.data, src=src)

    def gather(self, obj: Any) -> list:
        """Every worker's `obj` (picklable; it travels, it is never written), in rank order."""
        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def gather_episodes(self, episodes: list[dict]) -> list[dict]:
        """Every worker's finished-episode records, in rank order, on every worker."""
        return [e for part in self.gather(episodes) for e in part]

    def barrier(self) -> None:
        dist.barrier()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run_rank(rank: int, world_size: int, store, timeout_s: float, fn: Callable, payload: Any,
              log_metric: Callable | None, on_done: Callable[[], None] | None = None) -> Any:
    """`fn` on this rank, inside the process group; `on_done` runs once `fn` has returned,
    before the group is torn down."""
    kwargs = {"store": store} if store is not None else {"init_method": "env://"}
    dist.init_process_group("gloo", rank=rank, world_size=world_size,
                            timeout=datetime.timedelta(seconds=timeout_s), **kwargs)
    try:
        result = fn(rank, world_size, payload, DistContext(rank, world_size), log_metric)
        if on_done is not None:
            on_done()
        return result
    finally:
        dist.destroy_process_group()


def _child(rank: int, world_size: int, port: int, timeout_s: float, fn: Callable, payload: Any,
           reports) -> None:
    """A spawned rank: it reports (rank, DONE) once `fn` has returned, or (rank, traceback)."""
    try:
        store = dist.TCPStore("127.0.0.1", port, world_size, is_master=False,
                              timeout=datetime.timedelta(seconds=timeout_s))
        store.add(READY_KEY, 1)
        _run_rank(rank, world_size, store, timeout_s, fn, payload, None, lambda: reports.put((rank, DONE)))
    except BaseException:
        reports.put((rank, traceback.format_exc()))
        raise
    # Leave without the interpreter's teardown: gloo's threads can abort it ("terminate called
    # without an active exception", exit -6, seen once in CI after the work was done).
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


READY_KEY = "navllm_ddppo_ready"
DONE = "done"


class _Workers:
    """The spawned ranks 1..W-1 and what they reported."""

    def __init__(self, procs, reports):
        self.procs, self.reports, self.done = procs, reports, set()

    def failure(self) -> str | None:
        """A failed rank's traceback, or the ranks that died before finishing their work. A rank
        that died after reporting DONE (in the process group's teardown) lost nothing: its
        collectives are complete, so rank 0's result stands; it is logged, not raised."""
        while not self.reports.empty():
            rank, report = self.reports.get()
            if report != DONE:
                return f"DD-PPO worker {rank} failed:\n{report}"
            self.done.add(rank)
        dead = [(rank, p) for rank, p in enumerate(self.procs, start=1) if p.exitcode not in (None, 0)]
        lost = [(p.pid, p.exitcode) for rank, p in dead if rank not in self.done]
        if lost:
            return f"DD-PPO worker processes (pid, exit code) {lost} died"
        for rank, p in dead:
            log.warning("DD-PPO worker %d (pid %d) finished its work, then exited with code %s while "
                        "leaving the process group; its results are complete", rank, p.pid, p.exitcode)
        return None


def launch(fn: Callable, world_size: int, payload: Any, log_metric: Callable | None = None,
           timeout_s: float = 600.0) -> Any:
    """Run `fn(rank, world_size, payload, dist_ctx, log_metric)` on `world_size` workers and
    return rank 0's result. `fn` must be a module-level function and `payload` picklable
    (workers are spawned: a script calling this needs an `if __name__ == "__main__":` guard).

    With RANK / WORLD_SIZE set in the environment (torchrun, or one process per machine with
    MASTER_ADDR / MASTER_PORT), only this process's rank runs here. world_size == 1 runs
    `fn` in-process without torch.distributed (dist_ctx None). `timeout_s` bounds every
    collective (a worker that dies mid-update is noticed by the others after it)."""
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
        for key in ("MASTER_ADDR", "MASTER_PORT"):
            if key not in os.environ:
                raise RuntimeError(f"RANK and WORLD_SIZE are set but {key} is not: export {key} "
                                   f"(the address / port of rank 0) or unset RANK to launch locally")
        return _run_rank(rank, world, None, timeout_s, fn, payload, log_metric if rank == 0 else None)
    if world_size < 1:
        raise ValueError(f"num_workers must be >= 1, got {world_size}")
    if world_size == 1:
        return fn(0, 1, payload, None, log_metric)

    port = _free_port()
    store = dist.TCPStore("127.0.0.1", port, world_size, is_master=True, wait_for_workers=False,
                          timeout=datetime.timedelta(seconds=timeout_s))
    ctx = spawn_context()
    reports = ctx.SimpleQueue()
    procs = []
    for rank in range(1, world_size):
        p = ctx.Process(target=_child, args=(rank, world_size, port, timeout_s, fn, payload, reports), daemon=True)
        with main_not_reimported(fn):
            p.start()
        procs.append(p)
    workers = _Workers(procs, reports)
    try:
        # wait for every worker to reach the store, failing fast if one dies on the way
        deadline = time.time() + timeout_s
        while store.add(READY_KEY, 0) < world_size - 1:
            failure = workers.failure()
            if failure:
                raise RuntimeError(failure)
            if time.time() > deadline:
                raise RuntimeError(f"DD-PPO workers did not start within {timeout_s} s")
            time.sleep(0.05)
        result = _run_rank(0, world_size, store, timeout_s, fn, payload, log_metric)
    except BaseException:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)
        failure = workers.failure()
        if failure:
            raise RuntimeError(failure)
        raise
    for p in procs:
        p.join(timeout=timeout_s)
        if p.is_alive():
            p.terminate()
            raise RuntimeError(f"DD-PPO worker process {p.pid} did not finish within {timeout_s} s")
    failure = workers.failure()
    if failure:
        raise RuntimeError(failure)
    return result


# --- a PPO job: what every worker builds --------------------------------------------------


@dataclass
class PPOJob:
    """Everything a worker needs, picklable. `build(job, rank)` (module-level) returns
    (policy, optimizer, lr_schedule)."""

    ppo: dict                  # PPOConfig as a dict
    sim_cfg: dict              # cfg.sim as a plain dict
    episodes: list             # training Episodes (every worker takes its shard)
    workdir: str
    final_checkpoint: str      # the trained policy's file name in workdir (rank 0 writes it)
    build: Callable
    build_args: dict
    threads_per_worker: int = 1
    progress: bool = False
    device: str = "cpu"        # the run's `device` (navllm.devices); cuda: each rank its own GPU
    config_cls: type = PPOConfig  # PPOConfig or a subclass (RLFtConfig) that types `ppo`


def make_envs(sim_cfg: Mapping, n: int) -> list:
    from navllm.sim.env import ObjectNavEnv

    return [ObjectNavEnv(sim_cfg=dict(sim_cfg), split="train") for _ in range(n)]


def ppo_worker(rank: int, world_size: int, job: PPOJob, dist_ctx: DistContext | None,
               log_metric: Callable | None) -> dict:
    """One DD-PPO worker: its envs, its episode shards, the shared update."""
    cfg = to_dataclass(job.config_cls, job.ppo)
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, int(job.threads_per_worker)))
    torch.manual_seed(cfg.seed + rank)
    policy, optimizer, schedule = job.build(job, rank)
    policy.to(rank_device(job.device, rank))  # in place: the optimizer keeps its parameters
    envs = make_envs(job.sim_cfg, cfg.envs_per_worker)
    num_shards = world_size * cfg.envs_per_worker
    samplers = [EpisodeSampler(job.episodes, rank * cfg.envs_per_worker + i, num_shards, cfg.seed)
                for i in range(cfg.envs_per_worker)]
    collector = RolloutCollector(envs, samplers, cfg.reward)
    try:
        trainer = PPOTrainer(policy, optimizer, collector, cfg, schedule, Path(job.workdir),
                             job.final_checkpoint, rank=rank, dist=dist_ctx, log_metric=log_metric,
                             progress=job.progress)
        return trainer.train()
    finally:
        collector.close()
        torch.set_num_threads(previous_threads)


def rank_device(name: str, rank: int) -> torch.device:
    """This worker's device: `cuda` (no index) gives rank r the GPU LOCAL_RANK (torchrun) or
    r mod the GPU count (workers spawned here); `cpu` and `cuda:N` as named."""
    device = resolve_device(name)
    if device.type == "cuda" and device.index is None:
        local = int(os.environ.get("LOCAL_RANK", rank))
        device = torch.device("cuda", local % torch.cuda.device_count())
    return device


def build_rl(job: PPOJob, rank: int):
    """DD-PPO from scratch: a freshly initialised ILPolicy (same seed on every rank, and rank
    0's weights are broadcast anyway), one Adam param group."""
    from navllm.models.il_policy import ILPolicy
    from navllm.models.segmenter import load_segmenter

    cfg = to_dataclass(PPOConfig, job.ppo)
    torch.manual_seed(cfg.seed)
    segmenter = job.build_args.get("segmenter")  # the frozen segmenter goal_mask reads, if any
    policy = ILPolicy(job.build_args["policy"], load_segmenter(segmenter) if segmenter else None)
    policy.eval()
    trainable = [p for p in policy.parameters() if p.requires_grad]  # not the frozen segmenter
    optimizer = torch.optim.Adam([{"params": trainable, "name": "all"}], lr=cfg.lr, eps=cfg.eps)
    return policy, optimizer, linear_decay_lr(cfg)


# --- the train_rl stage's entry point ---------------------------------------------------------


def train_rl(cfg, episodes: list, workdir: Path, log_metric: Callable | None = None,
             progress: bool = False, device: str = "cpu", segmenter: Path | None = None) -> Path:
    """DD-PPO from scratch on the training episodes; returns the final policy checkpoint
    (`workdir/rl_policy.safetensors`, ILPolicy format). Resumes from `workdir`. `segmenter`: the
    segmenter stage's checkpoint, required when policy.extra_inputs has goal_mask."""
    from omegaconf import OmegaConf

    ppo = to_dataclass(PPOConfig, cfg.training.ppo)
    policy_cfg = OmegaConf.to_container(cfg.policy, resolve=True)
    job = PPOJob(ppo=ppo.to_dict(), sim_cfg=OmegaConf.to_container(cfg.sim, resolve=True),
                 episodes=list(episodes), workdir=str(workdir), final_checkpoint=RL_CHECKPOINT,
                 build=build_rl, build_args={"policy": policy_cfg, "segmenter": str(segmenter) if segmenter else None},
                 threads_per_worker=max(1, int(cfg.threads) // ppo.num_workers), progress=progress,
                 device=str(device))
    launch(ppo_worker, ppo.num_workers, job, log_metric)
    return Path(workdir) / RL_CHECKPOINT
