"""DD-PPO: two real gloo worker processes end a PPO update with identical weights, spawned by
`launch` itself or started by `torchrun` (env://, the many-machines launch) on 127.0.0.1."""
import logging
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from navllm.config import base_config
from navllm.models.il_policy import ILPolicy
from navllm.training.ddppo import launch
from navllm.training.ppo import ppo_update

from test_ppo import TINY_POLICY, fixed_rollout


def _worker(rank, world_size, payload, dist_ctx, log_metric):
    import torch.distributed as dist

    torch.set_num_threads(1)
    torch.manual_seed(100 + rank)  # different initial weights per rank: the broadcast must fix them
    policy = ILPolicy(TINY_POLICY).eval()
    dist_ctx.broadcast_module(policy)
    start = torch.cat([p.detach().reshape(-1) for p in policy.parameters()])
    storage = fixed_rollout(policy, 8, 2, seed=rank)  # each worker its own rollout
    cfg = base_config("training.ppo", rollout_steps=8, envs_per_worker=2, lr=1e-3)
    storage.compute_returns(cfg.gamma, cfg.gae_lambda)
    # the normaliser's statistics differ per rank after its own frames
    policy.visual_encoder.normalize.train()
    with torch.no_grad():
        policy.visual_encoder(storage.obs["rgb"][0])
    policy.eval()
    opt = torch.optim.Adam([{"params": list(policy.parameters()), "name": "all"}], lr=cfg.lr)
    ppo_update(policy, opt, storage, cfg, torch.Generator().manual_seed(rank), dist_ctx.all_reduce_grads)
    dist_ctx.average_buffers(policy)
    flat = torch.cat([t.detach().reshape(-1) for t in list(policy.parameters()) + list(policy.buffers())])
    gathered = [torch.zeros_like(flat) for _ in range(world_size)]
    dist.all_gather(gathered, flat)
    moved = float((flat[: start.numel()] - start).abs().max())
    return {"weights": [g.clone() for g in gathered], "moved": moved}


def _unsynced(rank, world_size, payload, dist_ctx, log_metric):
    """Control: the same update without the gradient all-reduce diverges."""
    import torch.distributed as dist

    torch.set_num_threads(1)
    policy = ILPolicy(TINY_POLICY).eval()
    dist_ctx.broadcast_module(policy)
    storage = fixed_rollout(policy, 8, 2, seed=rank)
    cfg = base_config("training.ppo", rollout_steps=8, envs_per_worker=2, lr=1e-3)
    storage.compute_returns(cfg.gamma, cfg.gae_lambda)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    ppo_update(policy, opt, storage, cfg, torch.Generator().manual_seed(rank))
    flat = torch.cat([p.detach().reshape(-1) for p in policy.parameters()])
    gathered = [torch.zeros_like(flat) for _ in range(world_size)]
    dist.all_gather(gathered, flat)
    return [g.clone() for g in gathered]


def test_two_gloo_workers_end_update_with_identical_weights():
    out = launch(_worker, 2, None, timeout_s=120)
    w0, w1 = out["weights"]
    assert out["moved"] > 0
    assert torch.equal(w0, w1)
    w0, w1 = launch(_unsynced, 2, None, timeout_s=120)
    assert not torch.equal(w0, w1)


def _sum_ranks(rank, world_size, payload, dist_ctx, log_metric):
    """All-reduce the ranks; `payload` says how rank 1 misbehaves."""
    import torch.distributed as dist

    t = torch.tensor([float(rank)])
    dist.all_reduce(t)
    if rank == 1 and payload == "raise":
        raise ValueError("rank 1 cannot go on")
    if rank == 1 and payload == "exit":
        os._exit(3)  # dies before finishing its work
    if rank == 1 and payload == "abort_in_teardown":
        # its work is done; the process then aborts while leaving the group, as gloo's teardown once did in CI
        dist.destroy_process_group = lambda *args, **kwargs: os.abort()
    return float(t[0])


def test_a_failed_worker_fails_the_launch_and_one_that_crashes_after_its_work_does_not(caplog):
    with pytest.raises(RuntimeError, match=r"(?s)worker 1 failed:.*rank 1 cannot go on"):
        launch(_sum_ranks, 2, "raise", timeout_s=60)
    with pytest.raises(RuntimeError, match=r"died"):
        launch(_sum_ranks, 2, "exit", timeout_s=60)
    with caplog.at_level(logging.WARNING, logger="navllm.training.ddppo"):
        assert launch(_sum_ranks, 2, "abort_in_teardown", timeout_s=60) == 1.0
    assert "finished its work, then exited with code -6" in caplog.text


def test_torchrun_env_launch_two_processes_end_update_with_identical_weights(tmp_path):
    """`torchrun --nnodes=1 --nproc_per_node=2 --master_addr=127.0.0.1` (what a two-machine run
    does with --nnodes=2 --node_rank=K --master_addr=<rank 0's host>): each process is one rank,
    `launch` joins it through env:// (RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT from torchrun)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tests_dir = Path(__file__).resolve().parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tests_dir), str(tests_dir.parent),
                                                        os.environ.get("PYTHONPATH", "")]),
           "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc_per_node=2",
               "--master_addr=127.0.0.1", f"--master_port={port}", __file__, str(tmp_path)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    assert ranks[0]["moved"] > 0
    mine = [r["weights"][r["rank"]] for r in ranks]  # each rank's own weights after the update
    assert torch.equal(mine[0], mine[1])


if __name__ == "__main__":  # one torchrun rank (the test above): run the synced update, save it
    out_dir = Path(sys.argv[1])
    result = launch(_worker, 2, None, timeout_s=120)  # RANK / WORLD_SIZE set: this rank only
    rank = int(os.environ["RANK"])
    torch.save({**result, "rank": rank, "world_size": int(os.environ["WORLD_SIZE"])}, out_dir / f"rank{rank}.pt")
