"""PPO for the recurrent ILPolicy actor-critic (CleanRL style: hyper-parameters first).

    rollout (T steps x N envs, policy in eval mode, actions sampled)
      -> GAE(gamma, lambda) advantages and returns, bootstrapped from V(o_T)
      -> `epochs` passes over `num_minibatches` minibatches of whole env sequences
         (or, with fewer envs than minibatches, of contiguous time chunks started from the
         stored GRU state), each re-running the GRU over its sequence:
         L = -min(r A, clip(r, 1-eps, 1+eps) A) + value_coef * 0.5 max((V-R)^2, (V_clip-R)^2)
             - entropy_coef * H
      -> `sync_grads` (DD-PPO: all-reduce over the workers) -> clip grad norm -> Adam step

Tensors are time-major like ILPolicy: (T, N, ...). `prev_actions` are encoded (0 = start,
else action + 1) and `episode_start[t]` is True where step t begins an episode.

The same loop (`PPOTrainer`) serves `rl` (DD-PPO from scratch, one param group) and
`rl_ft` (PIRLNav fine-tuning: an actor group and a critic group with their own learning-rate
schedules, see `navllm.training.rl_ft`). Distributed training lives in
`navllm.training.ddppo`; this file never imports torch.distributed.

Resuming is bit-exact: a checkpoint holds, besides the policy, the optimizer and the stats
window, every rank's rollout state (each env's episode id and the actions taken since its
reset, the episode samplers' generator states, the GRU state / previous action / mask the
next rollout starts from); a resumed worker replays those actions through its collector,
and the per-update randomness is seeded from (seed, rank, update). So a run killed after a
checkpoint and resumed ends with the uninterrupted run's weights and logs its metrics (fps
aside).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
from omegaconf import MISSING
import torch
from torch.distributions import Categorical
import torch.nn as nn

from navllm import checkpoints
from navllm.models.il_policy import save_policy
from navllm.training.rewards import ObjectNavReward, RewardConfig

POLICY_KEYS = ("rgb", "depth", "gps", "compass", "objectgoal")  # what ILPolicy may read (goal_mask: its
# segmenter's labels of rgb/depth, navllm.models.il_policy.goal_grid; never the semantic sensor)


# --- hyper-parameters (the schema of conf/training/ppo.yaml, cfg.training.ppo) -----------------


@dataclass
class PPOConfig:
    """The schema of conf/training/ppo.yaml (cfg.training.ppo), which holds the values."""

    KEY = "training.ppo"               # where it sits in the composed config (for error messages)

    updates: int = MISSING             # PPO updates (each = one rollout per worker)
    num_workers: int = MISSING         # DD-PPO processes (gloo on CPU); 1 = no torch.distributed
    envs_per_worker: int = MISSING     # environments each worker steps (in its own process)
    rollout_steps: int = MISSING       # T
    epochs: int = MISSING
    num_minibatches: int = MISSING
    clip: float = MISSING
    value_coef: float = MISSING
    entropy_coef: float = MISSING
    max_grad_norm: float = MISSING
    lr: float = MISSING
    eps: float = MISSING
    linear_lr_decay: bool = MISSING    # decay lr linearly to 0 over `updates`
    gamma: float = MISSING
    gae_lambda: float = MISSING
    normalize_advantage: bool = MISSING
    clip_value_loss: bool = MISSING    # habitat-baselines' use_clipped_value_loss
    update_obs_norm: bool = MISSING    # accumulate the RunningMeanAndVar input statistics in rollouts
    checkpoint_every: int = MISSING    # updates between resumable checkpoints
    log_every: int = MISSING           # updates between MLflow metric points
    stats_window: int = MISSING        # finished episodes averaged in the logged return/success
    seed: int = MISSING
    reward: RewardConfig = MISSING

    def __post_init__(self) -> None:
        where = self.KEY
        for key in ("updates", "num_workers", "envs_per_worker", "rollout_steps", "epochs",
                    "num_minibatches", "checkpoint_every", "log_every", "stats_window"):
            if getattr(self, key) < 1:
                raise ValueError(f"{where}.{key}={getattr(self, key)}: must be a positive integer; "
                                 f"set {where}.{key}=1 or more")
        if self.num_minibatches > max(self.envs_per_worker, self.rollout_steps):
            raise ValueError(f"{where}.num_minibatches={self.num_minibatches} exceeds both envs_per_worker="
                             f"{self.envs_per_worker} and rollout_steps={self.rollout_steps}; lower it")
        for key in ("clip", "lr", "eps", "max_grad_norm"):
            if not getattr(self, key) > 0:
                raise ValueError(f"{where}.{key}={getattr(self, key)}: must be > 0")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"{where}.gamma={self.gamma}: must be in (0, 1]")
        if not 0 <= self.gae_lambda <= 1:
            raise ValueError(f"{where}.gae_lambda={self.gae_lambda}: must be in [0, 1]")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def frames(self) -> int:
        """Env frames (steps) the whole run takes: updates x rollout_steps x envs of all workers."""
        return self.updates * self.rollout_steps * self.envs_per_worker * self.num_workers


# --- GAE ------------------------------------------------------------------------------------


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor,
                gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """rewards (T, N); values (T+1, N) with V(o_T) last; dones (T, N): step t ended an episode.
    Returns (advantages, returns), both (T, N)."""
    T = rewards.shape[0]
    if values.shape[0] != T + 1:
        raise ValueError(f"values must have T+1={T + 1} rows (bootstrap last), got {values.shape[0]}")
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(T)):
        nonterminal = 1.0 - dones[t].to(rewards.dtype)
        delta = rewards[t] + gamma * values[t + 1] * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        advantages[t] = last
    return advantages, advantages + values[:-1]


# --- rollout storage ------------------------------------------------------------------------


class RolloutStorage:
    """One rollout of T steps for N envs. Row t holds the inputs the policy saw at step t
    (obs, encoded previous action, episode start, GRU state before the step) and what came
    out (action, log-prob, value) and back (reward, done). Row T holds the next inputs."""

    def __init__(self, T: int, N: int, obs_space: Mapping[str, tuple[tuple[int, ...], torch.dtype]],
                 num_layers: int, hidden_size: int):
        self.T, self.N = T, N
        self.obs = {k: torch.zeros((T + 1, N, *shape), dtype=dtype) for k, (shape, dtype) in obs_space.items()}
        self.prev_actions = torch.zeros(T + 1, N, dtype=torch.long)
        self.episode_start = torch.ones(T + 1, N, dtype=torch.bool)
        self.hidden = torch.zeros(T + 1, num_layers, N, hidden_size)
        self.actions = torch.zeros(T, N, dtype=torch.long)
        self.logprobs = torch.zeros(T, N)
        self.values = torch.zeros(T + 1, N)
        self.rewards = torch.zeros(T, N)
        self.dones = torch.zeros(T, N, dtype=torch.bool)
        self.advantages = torch.zeros(T, N)
        self.returns = torch.zeros(T, N)
        self.step = 0

    @classmethod
    def like(cls, T: int, obs: Mapping[str, np.ndarray], num_layers: int, hidden_size: int) -> "RolloutStorage":
        """Storage shaped after one batched observation (N, ...)."""
        space = {}
        for k in POLICY_KEYS:
            a = torch.as_tensor(np.asarray(obs[k]))
            space[k] = (tuple(a.shape[1:]), a.dtype)
        N = int(np.asarray(obs["rgb"]).shape[0])
        return cls(T, N, space, num_layers, hidden_size)

    def set_inputs(self, t: int, obs: Mapping[str, np.ndarray], prev_actions: torch.Tensor,
                   episode_start: torch.Tensor, hidden: torch.Tensor) -> None:
        for k in self.obs:
            self.obs[k][t].copy_(torch.as_tensor(np.asarray(obs[k])))
        self.prev_actions[t].copy_(prev_actions)
        self.episode_start[t].copy_(episode_start)
        self.hidden[t].copy_(hidden)

    def inputs(self, t: int) -> tuple[dict, torch.Tensor, torch.Tensor, torch.Tensor]:
        return ({k: v[t] for k, v in self.obs.items()}, self.prev_actions[t], self.hidden[t],
                self.episode_start[t])

    def compute_returns(self, gamma: float, lam: float) -> None:
        self.advantages, self.returns = compute_gae(self.rewards, self.values, self.dones, gamma, lam)

    def after_update(self) -> None:
        """The last row becomes the first of the next rollout."""
        for v in self.obs.values():
            v[0].copy_(v[-1])
        self.prev_actions[0].copy_(self.prev_actions[-1])
        self.episode_start[0].copy_(self.episode_start[-1])
        self.hidden[0].copy_(self.hidden[-1])

    def minibatches(self, num_minibatches: int, generator: torch.Generator) -> Iterable[dict]:
        """Whole env sequences when N >= num_minibatches (habitat-baselines' recurrent
        generator), else contiguous time chunks of all envs started from the stored GRU state."""
        T, N = self.T, self.N
        if N >= num_minibatches:
            perm = torch.randperm(N, generator=generator)
            chunks = [(idx, 0, T) for idx in perm.chunk(num_minibatches)]
        else:
            bounds = np.linspace(0, T, num_minibatches + 1).round().astype(int)
            order = torch.randperm(num_minibatches, generator=generator).tolist()
            chunks = [(torch.arange(N), int(bounds[i]), int(bounds[i + 1])) for i in order]
        for envs, s, e in chunks:
            yield {
                "obs": {k: v[s:e, envs] for k, v in self.obs.items()},
                "prev_actions": self.prev_actions[s:e, envs],
                "episode_start": self.episode_start[s:e, envs],
                "hidden": self.hidden[s][:, envs],
                "actions": self.actions[s:e, envs],
                "logprobs": self.logprobs[s:e, envs],
                "values": self.values[s:e, envs],
                "advantages": self.advantages[s:e, envs],
                "returns": self.returns[s:e, envs],
            }


# --- the PPO loss and update ----------------------------------------------------------------


def ppo_loss(policy: nn.Module, mb: Mapping[str, Any], cfg: PPOConfig,
             advantages: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    out = policy(mb["obs"], mb["prev_actions"], mb["hidden"], mb["episode_start"])
    dist = Categorical(logits=out.logits.float())
    logp = dist.log_prob(mb["actions"])
    ratio = torch.exp(logp - mb["logprobs"])
    surr1 = ratio * advantages
    surr2 = ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip) * advantages
    surrogate = torch.min(surr1, surr2).mean()
    values = out.value.float()
    if cfg.clip_value_loss:
        clipped = mb["values"] + (values - mb["values"]).clamp(-cfg.clip, cfg.clip)
        value_loss = 0.5 * torch.max((values - mb["returns"]).pow(2), (clipped - mb["returns"]).pow(2)).mean()
    else:
        value_loss = 0.5 * (values - mb["returns"]).pow(2).mean()
    entropy = dist.entropy().mean()
    loss = -surrogate + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
    with torch.no_grad():
        approx_kl = ((ratio - 1) - torch.log(ratio)).mean()  # CleanRL's low-variance estimator
        clip_frac = ((ratio - 1.0).abs() > cfg.clip).float().mean()
    stats = {"policy_loss": -surrogate.item(), "value_loss": value_loss.item(), "entropy": entropy.item(),
             "approx_kl": approx_kl.item(), "clip_fraction": clip_frac.item(), "loss": loss.item()}
    return loss, stats


def clipped_surrogate(policy: nn.Module, storage: RolloutStorage, cfg: PPOConfig) -> float:
    """mean_t min(r A, clip(r) A) over the whole rollout (what PPO maximises), no grad."""
    adv = _normalized(storage.advantages, cfg)
    with torch.no_grad():
        obs = {k: v[:-1] for k, v in storage.obs.items()}
        out = policy(obs, storage.prev_actions[:-1], storage.hidden[0], storage.episode_start[:-1])
        logp = Categorical(logits=out.logits.float().cpu()).log_prob(storage.actions)
        ratio = torch.exp(logp - storage.logprobs)
        return float(torch.min(ratio * adv, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv).mean())


def _to_device(tree: Any, device: torch.device) -> Any:
    """A minibatch (nested dicts of tensors) on `device`; no copy when already there."""
    if isinstance(tree, Mapping):
        return {k: _to_device(v, device) for k, v in tree.items()}
    return tree.to(device)


def _normalized(adv: torch.Tensor, cfg: PPOConfig) -> torch.Tensor:
    if not cfg.normalize_advantage:
        return adv
    return (adv - adv.mean()) / (adv.std() + 1e-5)


def ppo_update(policy: nn.Module, optimizer: torch.optim.Optimizer, storage: RolloutStorage,
               cfg: PPOConfig, generator: torch.Generator,
               sync_grads: Callable[[list[torch.nn.Parameter]], None] | None = None,
               frozen_groups: Sequence[str] = ()) -> dict[str, float]:
    """`epochs` x `num_minibatches` gradient steps on one rollout. Param groups named in
    `frozen_groups` (their `name` key) get no gradient step and no Adam moment update.
    `sync_grads(params)` averages gradients over DD-PPO workers before clipping."""
    adv_all = _normalized(storage.advantages, cfg)
    storage_adv = storage.advantages
    storage.advantages = adv_all  # minibatches() slices the normalised advantages
    params = [p for g in optimizer.param_groups if g.get("name") not in frozen_groups for p in g["params"]]
    frozen = [p for g in optimizer.param_groups if g.get("name") in frozen_groups for p in g["params"]]
    totals: dict[str, float] = {}
    n = 0
    device = next(policy.parameters()).device
    try:
        for _ in range(cfg.epochs):
            for mb in storage.minibatches(cfg.num_minibatches, generator):
                mb = _to_device(mb, device)  # the storage stays on the CPU, the update on the policy's device
                loss, stats = ppo_loss(policy, mb, cfg, mb["advantages"])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                for p in frozen:
                    p.grad = None
                if sync_grads is not None:
                    sync_grads(params)
                grad_norm = nn.utils.clip_grad_norm_([p for p in params if p.grad is not None], cfg.max_grad_norm)
                optimizer.step()
                stats["grad_norm"] = float(grad_norm)
                for k, v in stats.items():
                    totals[k] = totals.get(k, 0.0) + v
                n += 1
    finally:
        storage.advantages = storage_adv
    return {k: v / max(n, 1) for k, v in totals.items()}


# --- environments, episodes and rollouts ----------------------------------------------------


class EpisodeSampler:
    """An endless, seeded shuffle of one worker-env's share of the training episodes."""

    def __init__(self, episodes: Sequence, shard: int, num_shards: int, seed: int):
        mine = list(episodes[shard::num_shards]) or list(episodes)
        if not mine:
            raise ValueError("no training episodes: check sim.splits.train.episodes")
        self.episodes = mine
        self.rng = np.random.default_rng([seed, shard])
        self.order: list[int] = []

    def __call__(self):
        if not self.order:
            self.order = [int(i) for i in self.rng.permutation(len(self.episodes))]
        return self.episodes[self.order.pop()]

    def state_dict(self) -> dict:
        """JSON-able: the generator's state and the episodes still to come in this shuffle."""
        return {"bit_generator": self.rng.bit_generator.state, "order": [int(i) for i in self.order]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.rng.bit_generator.state = state["bit_generator"]
        self.order = [int(i) for i in state["order"]]

    def episode(self, episode_id: str):
        """The episode of this shard with `episode_id` (to resume one that was being played)."""
        for episode in self.episodes:
            if episode.episode_id == episode_id:
                return episode
        raise ValueError(f"episode {episode_id!r} of the checkpoint is not in this worker-env's share of "
                         f"the training episodes: resume with the episodes and config it was trained with")


def _stack(observations: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([np.asarray(o[k]) for o in observations]) for k in POLICY_KEYS}


class RolloutCollector:
    """Steps N gymnasium ObjectNav envs (in this process), resetting each to its next sampled
    episode when one ends; computes the reward from `info` (navllm.training.rewards).

    It remembers, per env, the episode being played and the actions taken since its reset:
    `state_dict` saves them (with the samplers' states) and `load_state_dict` rebuilds the
    envs, the reward state, the observations and the running returns by replaying those
    actions, so a resumed run goes on exactly where the checkpointed one was (the env is a
    deterministic function of its episode and actions; pickling a pybullet world is not an
    option)."""

    EPISODE_KEYS = ("success", "spl", "soft_spl", "collisions", "distance_to_goal")

    def __init__(self, envs: Sequence, samplers: Sequence[EpisodeSampler], reward: RewardConfig):
        self.envs, self.samplers = list(envs), list(samplers)
        self.reward = ObjectNavReward(reward, len(self.envs), max_steps=getattr(self.envs[0], "max_steps", 500))
        self.obs: list[dict] = [None] * len(self.envs)  # type: ignore[list-item]
        self.episodes: list = [None] * len(self.envs)
        self.actions: list[list[int]] = [[] for _ in self.envs]  # per env, since its last reset
        self.returns = np.zeros(len(self.envs))
        self.lengths = np.zeros(len(self.envs), dtype=int)
        self.finished: list[dict] = []
        for i in range(len(self.envs)):
            self._reset(i)

    def _reset(self, i: int, episode=None) -> None:
        episode = self.samplers[i]() if episode is None else episode
        obs, info = self.envs[i].reset(options={"episode": episode})
        self.obs[i] = obs
        self.episodes[i] = episode
        self.actions[i] = []
        self.reward.reset(i, info)
        self.returns[i] = 0.0
        self.lengths[i] = 0

    def observations(self) -> dict[str, np.ndarray]:
        return _stack(self.obs)

    def _step_env(self, i: int, action: int) -> tuple[float, bool]:
        obs, _, terminated, truncated, info = self.envs[i].step(action)
        reward = np.float32(self.reward(i, info, stopped=bool(terminated)))
        self.returns[i] += reward
        self.lengths[i] += 1
        self.obs[i] = obs
        self.actions[i].append(action)
        if terminated or truncated:
            rec = {k: float(info[k]) for k in self.EPISODE_KEYS if k in info}
            rec.update(episode_return=float(self.returns[i]), episode_length=float(self.lengths[i]))
            self.finished.append(rec)
            self._reset(i)
        return float(reward), bool(terminated or truncated)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rewards = np.zeros(len(self.envs), dtype=np.float32)
        dones = np.zeros(len(self.envs), dtype=bool)
        for i in range(len(self.envs)):
            rewards[i], dones[i] = self._step_env(i, int(actions[i]))
        return rewards, dones

    def pop_finished(self) -> list[dict]:
        out, self.finished = self.finished, []
        return out

    def state_dict(self) -> dict:
        """JSON-able: per env the episode id and the actions since its reset, the samplers'
        states, the running returns and lengths (a check on the replay)."""
        return {"episodes": [e.episode_id for e in self.episodes], "actions": [list(a) for a in self.actions],
                "samplers": [s.state_dict() for s in self.samplers],
                "returns": [float(r) for r in self.returns], "lengths": [int(n) for n in self.lengths]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if len(state["episodes"]) != len(self.envs):
            raise ValueError(f"the checkpoint's rollout state has {len(state['episodes'])} envs, this worker "
                             f"{len(self.envs)}: resume with the num_workers / envs_per_worker it was trained with")
        if self.finished:
            raise RuntimeError("load_state_dict with finished episodes not yet popped")
        for i, (episode_id, actions) in enumerate(zip(state["episodes"], state["actions"])):
            self._reset(i, self.samplers[i].episode(episode_id))
            for action in actions:  # through the training step path: same reward state and obs
                _, done = self._step_env(i, int(action))
                if done:
                    raise RuntimeError(f"replaying env {i}'s saved actions ended episode {episode_id} early: "
                                       f"the env is not deterministic")
        # after the replay's resets: the samplers continue their shuffles where they were
        for sampler, sampler_state in zip(self.samplers, state["samplers"]):
            sampler.load_state_dict(sampler_state)
        if [float(r) for r in self.returns] != state["returns"] or [int(n) for n in self.lengths] != state["lengths"]:
            raise RuntimeError("replaying the saved actions did not rebuild the saved episode returns: "
                               "the env is not deterministic")

    def close(self) -> None:
        for env in self.envs:
            env.close()


def collect_rollout(policy: nn.Module, collector: RolloutCollector, storage: RolloutStorage,
                    generator: torch.Generator, update_obs_norm: bool = False) -> None:
    """Fill `storage` rows 0..T-1 (row 0 already holds the current inputs) and row T."""
    policy.eval()
    norm = getattr(getattr(policy, "visual_encoder", None), "normalize", None)
    if update_obs_norm and isinstance(norm, nn.Module):
        norm.train()  # accumulate input statistics; augmentation stays off (encoder in eval)
    try:
        with torch.no_grad():
            for t in range(storage.T):
                obs, prev, hidden, start = storage.inputs(t)
                out = policy(obs, prev, hidden, start)
                # sampled on the CPU from the CPU generator whatever the policy's device: the
                # rollout (and the storage) stay on the CPU, the actions seeded the same way
                dist = Categorical(logits=out.logits.float().cpu())
                action = torch.multinomial(dist.probs, 1, generator=generator).view(-1)
                storage.actions[t] = action
                storage.logprobs[t] = dist.log_prob(action)
                storage.values[t] = out.value.float().cpu()
                rewards, dones = collector.step(action.numpy())
                storage.rewards[t] = torch.as_tensor(rewards)
                storage.dones[t] = torch.as_tensor(dones)
                done_t = torch.as_tensor(dones)
                storage.set_inputs(t + 1, collector.observations(), action + 1, done_t, out.hidden.cpu())
            obs, prev, hidden, start = storage.inputs(storage.T)
            if isinstance(norm, nn.Module):
                norm.eval()
            storage.values[storage.T] = policy(obs, prev, hidden, start).value.float().cpu()
    finally:
        policy.eval()


# --- checkpoints (navllm.checkpoints) ----------------------------------------------


ROLLOUT_PREFIX = "rollout."  # checkpoint tensors / metadata of the workers' rollout state, per rank


def _rollout_state(collector: RolloutCollector, storage: RolloutStorage) -> tuple[str, dict[str, torch.Tensor]]:
    """What a worker needs to go on exactly where it is between updates: the collector's
    state (JSON) and storage row 0's inputs besides the observation, which the collector's
    replay rebuilds (the GRU state, the previous action, the episode-start mask)."""
    tensors = {"hidden": storage.hidden[0], "prev_actions": storage.prev_actions[0],
               "episode_start": storage.episode_start[0]}
    return json.dumps(collector.state_dict(), sort_keys=True), {k: v.clone() for k, v in tensors.items()}


def _save_training_state(workdir: Path, policy: nn.Module, optimizer: torch.optim.Optimizer, update: int,
                         window: Sequence[dict], rollouts: Sequence[tuple[str, dict[str, torch.Tensor]]]) -> Path:
    """The policy, the optimizer, the episode-statistics window and every rank's rollout
    state (`rollouts[rank]`, see `_rollout_state`) after `update` updates; the previous
    checkpoint is deleted once this one is in place."""
    tensors = dict(policy.state_dict())
    metadata = {"window": json.dumps(list(window), sort_keys=True)}
    for rank, (collector_state, inputs) in enumerate(rollouts):
        metadata[f"{ROLLOUT_PREFIX}{rank}"] = collector_state
        tensors.update({f"{ROLLOUT_PREFIX}{rank}.{k}": v for k, v in inputs.items()})
    return checkpoints.save_checkpoint(workdir, update, tensors, optimizer, metadata)


def _restore_training_state(workdir: Path, policy: nn.Module, optimizer: torch.optim.Optimizer, rank: int = 0
                            ) -> tuple[int, list[dict], tuple[dict, dict[str, torch.Tensor]] | None]:
    """Load the latest checkpoint in `workdir` into `policy` and `optimizer`; returns
    (updates done, the episode-statistics window, this rank's (collector state, storage
    row-0 inputs) or None if the checkpoint has none); (0, [], None) if there is no checkpoint."""
    path = checkpoints.latest_checkpoint(workdir)
    if path is None:
        return 0, [], None
    saved = checkpoints.load_checkpoint(path, optimizer)
    policy.load_state_dict({k: v for k, v in saved.tensors.items() if not k.startswith(ROLLOUT_PREFIX)},
                           strict=True)
    rollout = None
    key = f"{ROLLOUT_PREFIX}{rank}"
    if key in saved.metadata:
        inputs = {k[len(key) + 1:]: v for k, v in saved.tensors.items() if k.startswith(key + ".")}
        rollout = json.loads(saved.metadata[key]), inputs
    elif any(k.startswith(ROLLOUT_PREFIX) for k in saved.metadata):
        raise ValueError(f"{path} holds no rollout state for worker {rank}: resume with the num_workers "
                         f"it was trained with")
    return saved.step, json.loads(saved.metadata["window"]), rollout


# --- the training loop ----------------------------------------------------------------------


def linear_decay_lr(cfg: PPOConfig) -> Callable[[int], dict[str, float]]:
    def schedule(update: int) -> dict[str, float]:
        if not cfg.linear_lr_decay:
            return {"all": cfg.lr}
        return {"all": cfg.lr * (1.0 - update / cfg.updates)}
    return schedule


@dataclass
class PPOTrainer:
    """One worker's PPO loop. `lr_schedule(update) -> {group name: lr}`; a group whose lr is 0
    is frozen for that update. `dist` (navllm.training.ddppo.DistContext or None) syncs
    gradients, buffers and episode statistics across workers.

    Rank 0 writes a resumable checkpoint into `workdir` every `checkpoint_every` updates and,
    at the end, the trained policy (ILPolicy format) as `workdir / final_checkpoint`; every
    rank resumes from the latest checkpoint there (each from its own saved rollout state)."""

    policy: nn.Module
    optimizer: torch.optim.Optimizer
    collector: RolloutCollector
    cfg: PPOConfig
    lr_schedule: Callable[[int], dict[str, float]]
    workdir: Path
    final_checkpoint: str
    rank: int = 0
    dist: Any = None
    log_metric: Callable[[str, float, int], None] | None = None
    progress: bool = False

    def train(self) -> dict[str, float]:
        cfg, policy = self.cfg, self.policy
        start_update, window_records, rollout = _restore_training_state(self.workdir, policy, self.optimizer,
                                                                        self.rank)
        if self.dist is not None:
            self.dist.broadcast_module(policy)
        window: deque = deque(window_records, maxlen=cfg.stats_window)
        storage = RolloutStorage.like(cfg.rollout_steps, self.collector.observations(),
                                      policy.num_recurrent_layers, policy.hidden_size)
        if rollout is None:  # a fresh start (or a checkpoint written before rollout state was saved)
            storage.set_inputs(0, self.collector.observations(),
                               torch.zeros(storage.N, dtype=torch.long), torch.ones(storage.N, dtype=torch.bool),
                               policy.initial_hidden(storage.N).cpu())
        else:  # go on mid-episode, exactly where the checkpointed run was
            collector_state, inputs = rollout
            self.collector.load_state_dict(collector_state)
            storage.set_inputs(0, self.collector.observations(), inputs["prev_actions"],
                               inputs["episode_start"], inputs["hidden"])
        stats: dict[str, float] = {}
        bar = None
        if self.progress and self.rank == 0:
            from tqdm.auto import tqdm
            bar = tqdm(total=cfg.updates, initial=start_update, desc="ppo updates", unit="upd")
        t0, frames = time.time(), 0
        for update in range(start_update, cfg.updates):
            lrs = self.lr_schedule(update)
            for g in self.optimizer.param_groups:
                g["lr"] = float(lrs[g.get("name", "all")])
            frozen = [g.get("name") for g in self.optimizer.param_groups if g["lr"] <= 0.0]
            gen = torch.Generator().manual_seed(_seed(cfg.seed, self.rank, update))
            collect_rollout(policy, self.collector, storage, gen, cfg.update_obs_norm)
            frames += storage.T * storage.N
            storage.compute_returns(cfg.gamma, cfg.gae_lambda)
            sync = self.dist.all_reduce_grads if self.dist is not None else None
            stats = ppo_update(policy, self.optimizer, storage, cfg, gen, sync, frozen)
            if self.dist is not None:
                self.dist.average_buffers(policy)
            storage.after_update()
            finished = self.collector.pop_finished()
            if self.dist is not None:
                finished = self.dist.gather_episodes(finished)
            window.extend(finished)
            stats.update(_episode_means(window))
            stats["episodes_finished"] = float(len(finished))
            stats["rollout_reward_mean"] = float(storage.rewards.mean())
            stats["value_mean"] = float(storage.values[:-1].mean())
            for name, lr in lrs.items():
                stats[f"lr_{name}"] = float(lr)
            world_size = self.dist.world_size if self.dist else 1
            stats["fps"] = frames * world_size / max(time.time() - t0, 1e-6)
            stats["frames"] = float((update + 1) * storage.T * storage.N * world_size)  # the curve's x
            if self.rank == 0 and self.log_metric is not None and (
                    update % cfg.log_every == 0 or update + 1 == cfg.updates):
                for k, v in stats.items():
                    if math.isfinite(v):
                        self.log_metric(f"train/{k}", v, update)
            if (update + 1) % cfg.checkpoint_every == 0 or update + 1 == cfg.updates:
                # every rank's envs go on from where they are: rank 0 writes them all in one file
                rollout_state = _rollout_state(self.collector, storage)
                rollouts = self.dist.gather(rollout_state) if self.dist is not None else [rollout_state]
                if self.rank == 0:
                    _save_training_state(self.workdir, policy, self.optimizer, update + 1, window, rollouts)
            if self.dist is not None:
                self.dist.barrier()  # no rank races ahead of a checkpoint being written
            if bar is not None:
                bar.update(1)
                bar.set_postfix(ret=f"{stats.get('episode_return', float('nan')):.2f}",
                                succ=f"{stats.get('success', float('nan')):.2f}")
        if bar is not None:
            bar.close()
        if self.rank == 0:
            save_policy(self.workdir / self.final_checkpoint, policy,
                        extra_metadata={"update": str(max(start_update, cfg.updates))})
        return stats


def _seed(seed: int, rank: int, update: int) -> int:
    return int(np.random.SeedSequence([seed, rank, update]).generate_state(1)[0])


def _episode_means(window: Iterable[dict]) -> dict[str, float]:
    window = list(window)
    if not window:
        return {}
    keys = sorted({k for r in window for k in r})
    return {k: float(np.mean([r[k] for r in window if k in r])) for k in keys}
