"""PPO for SemExp's global policy (navllm/models/semexp_goal.py), CleanRL-style, in one file.

SemExp (Chaplot et al. 2020) trains its long-term-goal policy with PPO; one action of that
policy is one long-term goal, which the (deterministic) local planner then drives towards for
up to `goal_interval` steps. So a transition here is one goal choice:

    reward(choice) = distance_reward * (geodesic to goal when it was made - when the next one is)
                     + success_reward                  if the episode ends in success after it
                     - slack_reward * (env steps it drove)

The geodesic distance (the env's `distance_to_goal`) is ground truth: it scores training only.
Each update plays `episodes_per_update` whole train episodes (sampled choices, seeded), then runs
`epochs` of clipped PPO over their choices with GAE (no bootstrapping: episodes are complete).
Resumable: a checkpoint (network, Adam, the update count) every `checkpoint_every` updates; the
episode order and the sampling generator are functions of (seed, update), so a resumed run
equals an uninterrupted one.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from omegaconf import MISSING
import torch
import torch.nn as nn
from tqdm import tqdm

from navllm.checkpoints import latest_checkpoint, load_checkpoint, save_checkpoint
from navllm.config_values import to_dataclass, to_plain
from navllm.models.semexp import SemExpAgent, SemExpConfig
from navllm.models.semexp_goal import GOAL_NET_FILE, GoalNet, LearnedGoalPolicy, masked_logits, save_goal_net

CHECKPOINT_DIR = "checkpoints"


@dataclass
class SemExpTrainConfig:
    """The schema of conf/training/semexp.yaml (cfg.training.semexp), which holds the values."""

    updates: int = MISSING          # PPO updates
    episodes_per_update: int = MISSING  # whole train episodes played per update
    max_steps: int = MISSING        # env steps per training episode (evaluation keeps eval.max_steps)
    epochs: int = MISSING           # PPO epochs per update
    minibatches: int = MISSING
    lr: float = MISSING             # Adam (SemExp: 2.5e-5 over 10M frames; our budget is ~10^3x shorter)
    gamma: float = MISSING          # per choice
    gae_lambda: float = MISSING
    clip: float = MISSING
    entropy_coef: float = MISSING
    value_coef: float = MISSING
    max_grad_norm: float = MISSING
    distance_reward: float = MISSING  # per metre of geodesic progress
    success_reward: float = MISSING
    slack_reward: float = MISSING   # per env step
    checkpoint_every: int = MISSING

    def __post_init__(self) -> None:
        for key in ("updates", "episodes_per_update", "max_steps", "epochs", "minibatches", "checkpoint_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"training.semexp.{key}={getattr(self, key)}: must be >= 1")
        if not 0 < self.lr < 1:
            raise ValueError(f"training.semexp.lr={self.lr}: must be in (0, 1)")


def play_episode(env, episode, agent: SemExpAgent, policy: LearnedGoalPolicy, cfg: SemExpTrainConfig) -> dict:
    """One training episode; the policy's `decisions` get their rewards. Returns its stats."""
    policy.decisions = []
    obs, info = env.reset(options={"episode": episode})
    agent.reset(1)
    agent.start_episode(0, episode)
    start_distance = distance = float(info["distance_to_goal"])
    steps, done = 0, False
    while not done:
        action = int(agent.act({k: np.asarray(v)[None] for k, v in obs.items()}, [0])[0])
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        new_distance = float(info["distance_to_goal"])
        if policy.decisions:  # the step belongs to the latest choice (made now or before)
            last = policy.decisions[-1]
            last["reward"] += cfg.distance_reward * (distance - new_distance) - cfg.slack_reward
        distance = new_distance
        done = terminated or truncated or steps >= cfg.max_steps
    success = float(info["success"])
    if policy.decisions:
        policy.decisions[-1]["reward"] += cfg.success_reward * success
        policy.decisions[-1]["done"] = True
    return {"success": success, "steps": steps, "choices": len(policy.decisions),
            "progress": start_distance - distance}


def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """Advantages over choices in play order; an episode's last choice (done) bootstraps nothing."""
    adv = np.zeros_like(rewards)
    last = 0.0
    for t in reversed(range(len(rewards))):
        next_value = 0.0 if dones[t] else values[t + 1]
        delta = rewards[t] + gamma * next_value - values[t]
        last = delta + gamma * lam * (0.0 if dones[t] else last)
        adv[t] = last
    return adv


def train_semexp(semexp_cfg, train_cfg, sim_cfg, episodes: list, seed: int, workdir: Path,
                 log_metric: Callable | None = None, progress: bool = False, segmenter=None) -> Path:
    """Train the global policy on `episodes` (the train split); write GOAL_NET_FILE into workdir.
    The map's semantic channels are `segmenter`'s labels (navllm.models.segmenter), as at evaluation."""
    from navllm.sim.env import ObjectNavEnv

    agent_cfg = to_dataclass(SemExpConfig, semexp_cfg)
    cfg = to_dataclass(SemExpTrainConfig, train_cfg)
    net_cfg = agent_cfg.goal_net
    torch.manual_seed(seed)
    net = GoalNet(net_cfg)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=1e-5)
    ckpt_dir = workdir / CHECKPOINT_DIR
    start = 0
    if (path := latest_checkpoint(ckpt_dir)) is not None:
        state = load_checkpoint(path, optimizer)
        net.load_state_dict(state.tensors)
        start = state.step
    env = ObjectNavEnv(sim_cfg=to_plain(sim_cfg), split="train", episodes=episodes)
    policy = LearnedGoalPolicy(net, net_cfg, sample=True, frontier_reached_m=agent_cfg.frontier_reached_m)
    agent = SemExpAgent(agent_cfg, to_plain(sim_cfg), segmenter, goal_policy=policy)

    bar = tqdm(range(start, cfg.updates), desc="train_semexp", disable=not progress, unit="update",
               initial=start, total=cfg.updates)
    for update in bar:
        # the update's episodes and samples: functions of (seed, update), so resuming is exact
        rng = np.random.default_rng([seed, update])
        policy.generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        chosen = rng.choice(len(episodes), size=cfg.episodes_per_update, replace=len(episodes) < cfg.episodes_per_update)
        decisions, stats = [], []
        net.eval()
        for i in chosen:
            stats.append(play_episode(env, episodes[int(i)], agent, policy, cfg))
            decisions += policy.decisions
        if decisions:
            losses = ppo_update(net, optimizer, decisions, cfg, rng)
        else:
            losses = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0}
        metrics = {"success": float(np.mean([s["success"] for s in stats])),
                   "choices": float(sum(s["choices"] for s in stats)),
                   "frames": float(sum(s["steps"] for s in stats)),
                   "reward": float(np.mean([d["reward"] for d in decisions])) if decisions else 0.0, **losses}
        if log_metric is not None:
            for name, value in metrics.items():
                log_metric(f"train_semexp/{name}", value, step=update + 1)
        bar.set_postfix(success=f"{metrics['success']:.2f}", choices=int(metrics["choices"]))
        if (update + 1) % cfg.checkpoint_every == 0 and update + 1 < cfg.updates:
            save_checkpoint(ckpt_dir, update + 1, net.state_dict(), optimizer)
    out = workdir / GOAL_NET_FILE
    save_goal_net(net, net_cfg, out)
    return out


def ppo_update(net: GoalNet, optimizer, decisions: list[dict], cfg: SemExpTrainConfig, rng) -> dict:
    x = torch.stack([d["x"] for d in decisions])
    mask = torch.stack([d["mask"] for d in decisions])
    blocks = torch.tensor([d["block"] for d in decisions])
    old_logp = torch.tensor([d["logp"] for d in decisions])
    values = np.array([d["value"] for d in decisions] + [0.0], np.float32)
    rewards = np.array([d["reward"] for d in decisions], np.float32)
    dones = np.array([d["done"] for d in decisions])
    adv = torch.from_numpy(gae(rewards, values, dones, cfg.gamma, cfg.gae_lambda))
    returns = adv + torch.from_numpy(values[:-1])
    net.train()
    n = len(decisions)
    size = max(1, n // cfg.minibatches)
    totals = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0}
    count = 0
    for _ in range(cfg.epochs):
        order = torch.from_numpy(rng.permutation(n))
        for lo in range(0, n, size):
            idx = order[lo: lo + size]
            logits, value = net(x[idx])
            logp_all = torch.log_softmax(masked_logits(logits, mask[idx]), -1)
            logp = logp_all.gather(1, blocks[idx, None]).squeeze(1)
            probs = logp_all.exp()
            entropy = -(probs * logp_all.masked_fill(~mask[idx], 0.0)).sum(-1).mean()
            a = adv[idx]
            if len(idx) > 1:
                a = (a - a.mean()) / (a.std() + 1e-8)
            ratio = (logp - old_logp[idx]).exp()
            policy_loss = -torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a).mean()
            value_loss = 0.5 * (value - returns[idx]).pow(2).mean()
            loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            optimizer.step()
            totals["policy_loss"] += float(policy_loss.detach())
            totals["value_loss"] += float(value_loss.detach())
            totals["entropy"] += float(entropy.detach())
            count += 1
    net.eval()
    return {k: v / max(count, 1) for k, v in totals.items()}
