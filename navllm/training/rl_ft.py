"""PIRLNav's RL fine-tuning (RL_Ft) of the IL policy with (DD-)PPO.

From the train_il checkpoint:
- the visual encoder (with its input statistics) and the input embeddings (gps, compass,
  objectgoal, previous action) are frozen for good;
- the critic head is re-initialised (the IL critic never learned values);
- two Adam param groups with their own schedules (`learning_rates`):
    critic  (critic head): lr warmed up linearly from 0 to `critic_lr` over
            `critic_warmup_updates` updates, then constant;
    actor   (actor head + GRU): frozen (no step, no Adam moments) for the first
            `actor_frozen_updates` updates (the critic-only phase), then warmed up linearly
            from 0 to `actor_lr` over `actor_warmup_updates`, then constant;
  with `linear_lr_decay` (rl_ft.yaml: true, as PIRLNav) both rates then fall linearly to 0
  at the last update, each from where its warm-up ended;
- PPO clip 0.2, 4 epochs, 2 minibatches, value coef 0.5, entropy 0.01, grad clip 0.2,
  64-step rollouts, GAE gamma 0.99 lambda 0.95; reward = sparse success (2.5 on success).

The training loop is `navllm.training.ppo.PPOTrainer`, run on `num_workers` DD-PPO workers.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from omegaconf import MISSING
import torch
import torch.nn as nn

from navllm.training.ddppo import PPOJob, launch, ppo_worker
from navllm.config_values import to_dataclass
from navllm.training.ppo import PPOConfig

RL_FT_CHECKPOINT = "rl_ft_policy.safetensors"  # what train_rl_ft writes into its workdir
FROZEN_MODULES = ("visual_encoder", "gps_embedding", "compass_embedding", "goal_embedding",
                  "prev_action_embedding", "extra_embedding")  # extra_embedding: None without extra_inputs
ACTOR_MODULES = ("actor", "rnn")
CRITIC_MODULES = ("critic",)


@dataclass
class RLFtConfig(PPOConfig):
    """PPOConfig plus the actor/critic schedules: the schema of conf/training/rl_ft.yaml, which
    holds the values (ppo.yaml's, with the differences it states). `lr`, PPO's single rate, is unused:
    `learning_rates` sets the param groups' rates."""

    KEY = "training.rl_ft"

    critic_lr: float = MISSING
    critic_warmup_updates: int = MISSING  # critic lr ramps 0 -> critic_lr over these updates
    actor_lr: float = MISSING
    actor_frozen_updates: int = MISSING  # critic-only phase (PIRLNav: 50 updates)
    actor_warmup_updates: int = MISSING  # then actor lr ramps 0 -> actor_lr over these updates

    def __post_init__(self) -> None:
        super().__post_init__()
        where = self.KEY
        for key in ("critic_lr", "actor_lr"):
            if not getattr(self, key) > 0:
                raise ValueError(f"{where}.{key}={getattr(self, key)}: must be > 0")
        for key in ("critic_warmup_updates", "actor_frozen_updates", "actor_warmup_updates"):
            if getattr(self, key) < 0:
                raise ValueError(f"{where}.{key}={getattr(self, key)}: must be >= 0")
        if self.update_obs_norm:
            raise ValueError(f"{where}.update_obs_norm=true: RL_Ft freezes the visual encoder and its "
                             f"input statistics; set {where}.update_obs_norm=false")


def _ramp(update: int, start: int, length: int) -> float:
    """0 before `start`, then (update - start + 1) / length up to 1 (reaches 1 after `length`)."""
    if update < start:
        return 0.0
    if length <= 0:
        return 1.0
    return min(1.0, (update - start + 1) / length)


def learning_rates(update: int, cfg: RLFtConfig) -> dict[str, float]:
    """{critic, actor} learning rates for 0-based `update`. Actor lr is 0 (frozen) for updates
    0 .. actor_frozen_updates-1, then ramps linearly to actor_lr; with linear_lr_decay each
    rate then decays linearly, reaching 0 after the last update."""
    def decay(warm_end: int) -> float:
        if not cfg.linear_lr_decay or update < warm_end:
            return 1.0
        return max(0.0, 1.0 - (update - warm_end + 1) / max(cfg.updates - warm_end, 1))

    actor_warm_end = cfg.actor_frozen_updates + cfg.actor_warmup_updates
    return {
        "critic": cfg.critic_lr * _ramp(update, 0, cfg.critic_warmup_updates) * decay(cfg.critic_warmup_updates),
        "actor": cfg.actor_lr * _ramp(update, cfg.actor_frozen_updates, cfg.actor_warmup_updates)
        * decay(actor_warm_end),
    }


def prepare_policy(policy: nn.Module, seed: int) -> list[dict]:
    """Freeze the encoder and embeddings, re-initialise the critic; return Adam param groups."""
    for name in FROZEN_MODULES:
        if getattr(policy, name) is not None:
            getattr(policy, name).requires_grad_(False)
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    nn.init.orthogonal_(policy.critic.weight)
    nn.init.zeros_(policy.critic.bias)
    torch.random.set_rng_state(gen_state)
    actor = [p for n in ACTOR_MODULES for p in getattr(policy, n).parameters()]
    critic = [p for n in CRITIC_MODULES for p in getattr(policy, n).parameters()]
    covered = {id(p) for p in actor + critic}
    stray = [n for n, p in policy.named_parameters() if p.requires_grad and id(p) not in covered]
    if stray:
        raise RuntimeError(f"RL_Ft: parameters {stray} are trainable but in no param group; "
                           f"add their module to FROZEN_MODULES or ACTOR_MODULES")
    return [{"params": actor, "name": "actor"}, {"params": critic, "name": "critic"}]


def build_rl_ft(job: PPOJob, rank: int):
    from navllm.models.il_policy import load_policy

    cfg = to_dataclass(RLFtConfig, job.ppo)
    policy = load_policy(job.build_args["il_checkpoint"])
    groups = prepare_policy(policy, cfg.seed)
    policy.eval()
    optimizer = torch.optim.Adam(groups, lr=0.0, eps=cfg.eps)
    return policy, optimizer, lambda update: learning_rates(update, cfg)


def train_rl_ft(cfg, il_checkpoint: Path, episodes: list, workdir: Path,
                log_metric: Callable | None = None, progress: bool = False, device: str = "cpu") -> Path:
    """Fine-tune the IL checkpoint; returns `workdir/rl_ft_policy.safetensors` (ILPolicy format)."""
    from omegaconf import OmegaConf

    ft = to_dataclass(RLFtConfig, cfg.training.rl_ft)
    job = PPOJob(ppo=dataclasses.asdict(ft), sim_cfg=OmegaConf.to_container(cfg.sim, resolve=True),
                 episodes=list(episodes), workdir=str(workdir), final_checkpoint=RL_FT_CHECKPOINT,
                 build=build_rl_ft, build_args={"il_checkpoint": str(il_checkpoint)},
                 threads_per_worker=max(1, int(cfg.threads) // ft.num_workers), progress=progress,
                 config_cls=RLFtConfig, device=str(device))
    launch(ppo_worker, ft.num_workers, job, log_metric)
    return Path(workdir) / RL_FT_CHECKPOINT
