"""PIRLNav's imitation-learning policy: the IL baseline and the NavLLM history collector.

    rgb ──> GroupNorm ResNet ──> visual features (visual.output_size) ─┐
    gps (2) ──> Linear(2, 32) ─────────────────────────────────────────┤
    compass ──> [cos, sin] ──> Linear(2, 32) ──────────────────────────┼─> concat ─> GRU (num_layers,
    objectgoal ──> Embedding(n_categories + 1, 32) ────────────────────┤        hidden_size)
    previous action ──> Embedding(n_actions + 1, 32), 0 = start ───────┤          │
    extra_inputs (optional) ──> grid x grid means ──> Linear, ReLU ────┘          │
                                          features (the "history features") <─────┤
                                          actor: Linear(hidden, n_actions) <──────┤
                                          critic: Linear(hidden, 1) <─────────────┘

Tensors are time-major: (T, B, ...) for sequences, or (B, ...) for a single step.
`prev_actions` are *encoded*: 0 at an episode start, else the previous action + 1 (the
`prev_actions` array of `navllm.demos.replay`). Where `episode_start` is True the GRU state is
zeroed and the previous-action index forced to 0 before that step.

`extra_inputs` (PIRLNav and the `paper` profile: none) add coarse views of other sensors:
`goal_mask`, the fraction of each cell of a `extra_grid` x `extra_grid` layout of the frame
that the segmenter (navllm/models/segmenter.py, trained on train homes with the semantic
sensor's labels) labels as the goal category, and `depth`, each cell's mean depth. They stand
in for what PIRLNav's ResNet learns from 77k demonstrations and that a few hundred cannot teach
(which pixels are the goal, how far the wall is), as Habitat-Web's IL agent reads a pretrained
segmenter's output. The semantic sensor itself is never read: a policy with `goal_mask` holds
its frozen segmenter (`ILPolicy(cfg, segmenter)`, saved in its checkpoint), and `goal_grid` is
the one path from a frame to the goal grid, in training and evaluation alike (IL training may
pass the segmenter's labels, computed once per frame by `segment`, as `obs["segmentation"]`).
`ILPolicy.obs_keys` names the observation keys it reads.

Checkpoints are safetensors (`save_policy` / `load_policy`), the config rides in the metadata.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np
from omegaconf import MISSING
import torch
import torch.nn as nn
import torch.nn.functional as F

from navllm.checkpoints import load_weights, read_metadata, save_weights
from navllm.config_values import to_dataclass
from navllm.models.resnet import ResNetEncoder
from navllm.models.segmenter import Segmenter, segment
from navllm.sim.episodes import episode_seed

FORMAT_VERSION = "1"
BASE_OBS_KEYS = ("rgb", "gps", "compass", "objectgoal")
EXTRA_INPUTS = {"goal_mask": "rgb", "depth": "depth"}  # extra input -> the sensor it reads (goal_mask:
# the segmenter's, which also reads depth when its config says so: ILPolicy.obs_keys)
SEGMENTATION_KEY = "segmentation"  # optional obs key: the segmenter's labels, precomputed (`segment`)


# --- configuration (the schema of conf/models/policy/pirlnav.yaml, cfg.policy) -------------


@dataclass
class VisualConfig:
    backbone: str = MISSING               # resnet10 | resnet18 | resnet34 | resnet50 | resnet101
    layers: list[int] | None = MISSING    # blocks per stage; null = the backbone's own
    base_planes: int = MISSING
    groups: int = MISSING                 # GroupNorm groups (must divide every stage width)
    stem_kernel: int = MISSING
    stem_stride: int = MISSING
    stem_pool: bool = MISSING             # 3x3 stride-2 max pool after the stem
    downsample: int = MISSING             # average-pool the frame by this factor first
    compression_flat_size: int = MISSING  # numbers after the 3x3 compression conv (about)
    output_size: int = MISSING            # visual feature size
    normalize_inputs: bool = MISSING      # RunningMeanAndVar on the input


@dataclass
class AugmentConfig:
    enabled: bool = MISSING               # training only; evaluation sees clean frames
    brightness: float = MISSING
    contrast: float = MISSING
    saturation: float = MISSING
    hue: float = MISSING                  # PIRLNav 0.4; our categories differ by colour
    shift_fraction: float = MISSING       # random shift of up to this fraction of the side


@dataclass
class PolicyConfig:
    name: str = MISSING
    image_size: list[int] = MISSING       # [H, W] of the rgb frames
    n_actions: int = MISSING
    n_categories: int = MISSING
    embed_size: int = MISSING             # gps, compass, goal and previous-action embeddings
    hidden_size: int = MISSING            # GRU width
    num_layers: int = MISSING             # GRU layers
    visual: VisualConfig = MISSING
    augment: AugmentConfig = MISSING
    extra_inputs: list[str] = MISSING     # goal_mask | depth (see the module doc)
    extra_grid: int = MISSING             # cells per side of the extra inputs' coarse layout

    def __post_init__(self):
        unknown = [x for x in self.extra_inputs if x not in EXTRA_INPUTS]
        if unknown:
            raise ValueError(f"policy.extra_inputs={self.extra_inputs} has {unknown}; known: {list(EXTRA_INPUTS)}")
        if self.extra_grid < 1:
            raise ValueError(f"policy.extra_grid={self.extra_grid}: need at least 1 cell per side")

    @property
    def obs_keys(self) -> tuple[str, ...]:
        """The observation keys the policy reads (without its segmenter's: see ILPolicy.obs_keys)."""
        return tuple(dict.fromkeys(BASE_OBS_KEYS + tuple(EXTRA_INPUTS[x] for x in self.extra_inputs)))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --- the policy -------------------------------------------------------------------------


class PolicyOutput(NamedTuple):
    logits: torch.Tensor    # (T, B, n_actions) or (B, n_actions)
    value: torch.Tensor     # (T, B) or (B,)
    hidden: torch.Tensor    # (num_layers, B, hidden_size): the GRU state after the last step
    features: torch.Tensor  # (T, B, hidden_size) or (B, hidden_size): per-step GRU outputs


# --- the goal grid: segmenter labels -> goal_mask (the one path, training and evaluation) --------


def goal_grid(labels: torch.Tensor, goal: torch.Tensor, grid: int) -> torch.Tensor:
    """(n, grid, grid): per cell, the fraction of pixels labelled as each row's goal category;
    `labels` (n, H, W[, 1]) from `segment`, `goal` (n,) category ids."""
    n = goal.shape[0]
    labels = labels.reshape(n, *labels.shape[1:3]).to(goal.device).long()
    return F.adaptive_avg_pool2d((labels == goal[:, None, None]).float()[:, None], grid)[:, 0]


class ILPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig | Mapping[str, Any], segmenter: Segmenter | None = None):
        super().__init__()
        cfg = to_dataclass(PolicyConfig, cfg)
        self.cfg = cfg
        if "goal_mask" in cfg.extra_inputs and segmenter is None:
            raise ValueError("policy.extra_inputs has goal_mask, which reads a trained segmenter's labels "
                             "(never the semantic sensor): pass segmenter=load_segmenter(path), the "
                             "segmenter stage's checkpoint (navllm.models.segmenter)")
        # frozen: a part of the policy's perception, not of what BC or PPO trains
        self.segmenter = segmenter.eval().requires_grad_(False) if "goal_mask" in cfg.extra_inputs else None
        v, a = cfg.visual, cfg.augment
        side = min(cfg.image_size) // max(1, v.downsample)
        augment = None
        if a.enabled:
            augment = dict(brightness=a.brightness, contrast=a.contrast, saturation=a.saturation,
                           hue=a.hue, shift=int(round(a.shift_fraction * side)))
        self.visual_encoder = ResNetEncoder(
            cfg.image_size, backbone=v.backbone, layers=v.layers, base_planes=v.base_planes,
            groups=v.groups, stem_kernel=v.stem_kernel, stem_stride=v.stem_stride,
            stem_pool=v.stem_pool, downsample=v.downsample,
            compression_flat_size=v.compression_flat_size, output_size=v.output_size,
            normalize_inputs=v.normalize_inputs, augment=augment,
        )
        e = cfg.embed_size
        self.gps_embedding = nn.Linear(2, e)
        self.compass_embedding = nn.Linear(2, e)
        self.goal_embedding = nn.Embedding(cfg.n_categories + 1, e)
        self.prev_action_embedding = nn.Embedding(cfg.n_actions + 1, e)
        self.rnn_input_size = v.output_size + 4 * e
        self.extra_embedding = None
        if cfg.extra_inputs:
            self.extra_embedding = nn.Sequential(
                nn.Linear(len(cfg.extra_inputs) * cfg.extra_grid ** 2, 2 * e), nn.ReLU())
            self.rnn_input_size += 2 * e
        self.rnn = nn.GRU(self.rnn_input_size, cfg.hidden_size, cfg.num_layers)
        self.actor = nn.Linear(cfg.hidden_size, cfg.n_actions)
        self.critic = nn.Linear(cfg.hidden_size, 1)

        for name, p in self.rnn.named_parameters():  # habitat-baselines' RNN init
            if "weight" in name:
                nn.init.orthogonal_(p)
            else:
                nn.init.zeros_(p)
        nn.init.orthogonal_(self.actor.weight, gain=0.01)
        nn.init.zeros_(self.actor.bias)
        nn.init.orthogonal_(self.critic.weight)
        nn.init.zeros_(self.critic.bias)

    @property
    def obs_keys(self) -> tuple[str, ...]:
        keys = self.cfg.obs_keys + (self.segmenter.cfg.obs_keys if self.segmenter is not None else ())
        return tuple(dict.fromkeys(keys))

    def train(self, mode: bool = True) -> "ILPolicy":
        super().train(mode)
        if self.segmenter is not None:
            self.segmenter.eval()  # frozen: always the network that was scored
        return self

    @property
    def num_recurrent_layers(self) -> int:
        return self.cfg.num_layers

    @property
    def hidden_size(self) -> int:
        return self.cfg.hidden_size

    def initial_hidden(self, batch_size: int, device: torch.device | str | None = None) -> torch.Tensor:
        device = device if device is not None else self.actor.weight.device
        return torch.zeros(self.cfg.num_layers, batch_size, self.cfg.hidden_size, device=device)

    # -- inputs --

    def _embed_inputs(self, obs: Mapping[str, torch.Tensor], prev_actions: torch.Tensor,
                      episode_start: torch.Tensor, T: int, B: int) -> torch.Tensor:
        n = T * B
        missing = [k for k in self.obs_keys if k not in obs]
        if missing:
            raise KeyError(f"observation dict lacks {missing}; this ILPolicy reads {list(self.obs_keys)}")
        device = self.actor.weight.device
        rgb = obs["rgb"].to(device).reshape(n, *obs["rgb"].shape[-3:])
        gps = obs["gps"].to(device, torch.float32).reshape(n, -1)
        if gps.shape[1] != 2:
            raise ValueError(f"gps must have 2 numbers per step, got shape {tuple(obs['gps'].shape)}")
        compass = obs["compass"].to(device, torch.float32).reshape(n, -1)
        if compass.shape[1] != 1:
            raise ValueError(f"compass must have 1 number per step, got shape {tuple(obs['compass'].shape)}")
        goal = obs["objectgoal"].to(device, torch.long).reshape(n, -1)
        if goal.shape[1] != 1:
            raise ValueError(f"objectgoal must have 1 id per step, got shape {tuple(obs['objectgoal'].shape)}")
        goal = goal[:, 0]
        prev = prev_actions.to(device, torch.long).reshape(n)
        prev = prev.masked_fill(episode_start.reshape(n), 0)
        if goal.numel() and (int(goal.min()) < 0 or int(goal.max()) >= self.cfg.n_categories):
            raise ValueError(f"objectgoal ids must be in 0..{self.cfg.n_categories - 1}, got "
                             f"{int(goal.min())}..{int(goal.max())}")
        if prev.numel() and (int(prev.min()) < 0 or int(prev.max()) > self.cfg.n_actions):
            raise ValueError(f"prev_actions must be encoded 0 (start) or action + 1 in 1..{self.cfg.n_actions}, "
                             f"got {int(prev.min())}..{int(prev.max())}")
        parts = [
            self.visual_encoder(rgb),
            self.gps_embedding(gps),
            self.compass_embedding(torch.cat([compass.cos(), compass.sin()], dim=1)),
            self.goal_embedding(goal),
            self.prev_action_embedding(prev),
        ]
        if self.extra_embedding is not None:
            parts.append(self.extra_embedding(self._extra_features(obs, goal, n)))
        return torch.cat(parts, dim=1).view(T, B, -1)

    def _extra_features(self, obs: Mapping[str, torch.Tensor], goal: torch.Tensor, n: int) -> torch.Tensor:
        """(n, len(extra_inputs) * grid^2): per-cell goal-pixel fraction (of the segmenter's
        labels) and mean depth."""
        device, grid, maps = self.actor.weight.device, self.cfg.extra_grid, []
        H, W = obs["rgb"].shape[-3:-1]
        for name in self.cfg.extra_inputs:
            if name == "goal_mask":
                labels = obs.get(SEGMENTATION_KEY)
                if labels is None:
                    flat = {k: obs[k].reshape(n, *obs[k].shape[-3:]) for k in self.segmenter.cfg.obs_keys}
                    labels = segment(self.segmenter, flat)
                maps.append(goal_grid(labels.reshape(n, H, W), goal, grid))
            else:  # depth, in [0, 1] of the sensor's range
                depth = obs["depth"].to(device, torch.float32).reshape(n, 1, H, W)
                maps.append(F.adaptive_avg_pool2d(depth, grid)[:, 0])
        return torch.stack(maps, dim=1).flatten(1)

    def _run_rnn(self, x: torch.Tensor, hidden: torch.Tensor, episode_start: torch.Tensor):
        """GRU over (T, B, D) with per-env resets: split at every step where some env starts."""
        T, B = episode_start.shape
        keep = (~episode_start).to(x.dtype)  # (T, B)
        cuts = (torch.nonzero(episode_start[1:].any(dim=1)).flatten() + 1).tolist()
        bounds = [0, *cuts, T]
        outs = []
        for s, e in zip(bounds[:-1], bounds[1:]):
            hidden = hidden * keep[s].view(1, B, 1)
            out, hidden = self.rnn(x[s:e], hidden)
            outs.append(out)
        return torch.cat(outs, dim=0), hidden

    # -- public API --

    def forward(self, obs: Mapping[str, torch.Tensor], prev_actions: torch.Tensor,
                hidden: torch.Tensor | None = None,
                episode_start: torch.Tensor | None = None) -> PolicyOutput:
        """obs: dict of tensors (T, B, ...) or (B, ...); prev_actions (T, B) or (B,), encoded
        (0 = start, else action + 1); hidden (num_layers, B, hidden_size) or None (zeros);
        episode_start bool (T, B) or (B,) or None (no resets)."""
        rgb = obs["rgb"]
        if rgb.dim() == 5:
            T, B = rgb.shape[:2]
            single = False
        elif rgb.dim() == 4:
            T, B = 1, rgb.shape[0]
            single = True
        else:
            raise ValueError(f"rgb must be (T, B, H, W, 3) or (B, H, W, 3), got shape {tuple(rgb.shape)}")
        device = self.actor.weight.device
        if episode_start is None:
            episode_start = torch.zeros(T, B, dtype=torch.bool, device=device)
        episode_start = episode_start.to(device, torch.bool).reshape(T, B)
        if prev_actions.numel() != T * B:
            raise ValueError(f"prev_actions has shape {tuple(prev_actions.shape)}, expected {(T, B)[single:]}")
        if hidden is None:
            hidden = self.initial_hidden(B, device)
        expected = (self.cfg.num_layers, B, self.cfg.hidden_size)
        if tuple(hidden.shape) != expected:
            raise ValueError(f"hidden has shape {tuple(hidden.shape)}, expected {expected} "
                             f"(num_layers, batch, hidden_size); use policy.initial_hidden(batch)")
        x = self._embed_inputs(obs, prev_actions, episode_start, T, B)
        features, hidden = self._run_rnn(x, hidden.to(device), episode_start)
        logits = self.actor(features)
        value = self.critic(features).squeeze(-1)
        if single:
            features, logits, value = features[0], logits[0], value[0]
        return PolicyOutput(logits, value, hidden, features)

    def act(self, obs: Mapping[str, torch.Tensor], hidden: torch.Tensor | None,
            prev_actions: torch.Tensor, episode_start: torch.Tensor | None = None):
        """One step for B envs (the ARCHITECTURE.md signature): -> (logits (B, n_actions), hidden)."""
        out = self.forward(obs, prev_actions, hidden, episode_start)
        return out.logits, out.hidden


# --- checkpoints (navllm.checkpoints: safetensors, never pickle) ----------------


def save_policy(path: str | Path, policy: ILPolicy, cfg_dict: Mapping[str, Any] | None = None,
                extra_metadata: Mapping[str, str] | None = None) -> Path:
    """Write the policy weights (and RunningMeanAndVar statistics) to a safetensors file; the
    policy config (`cfg_dict`, default `policy.cfg`) is stored as JSON in its metadata."""
    cfg = to_dataclass(PolicyConfig, cfg_dict if cfg_dict is not None else policy.cfg)
    metadata = {"format": "navllm.il_policy", "format_version": FORMAT_VERSION,
                "policy_config": json.dumps(cfg.to_dict(), sort_keys=True)}
    if policy.segmenter is not None:  # its weights are in the state dict, under segmenter.*
        metadata["segmenter_config"] = json.dumps(policy.segmenter.cfg.to_dict(), sort_keys=True)
    metadata.update(extra_metadata or {})
    return save_weights(path, policy.state_dict(), metadata)


def load_policy(path: str | Path, device: torch.device | str = "cpu") -> ILPolicy:
    """Rebuild an ILPolicy from a `save_policy` (or training checkpoint) file, in eval mode."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy checkpoint at {path}")
    meta = read_metadata(path)
    if "policy_config" not in meta:
        raise ValueError(f"{path} has no 'policy_config' metadata: not written by navllm save_policy")
    segmenter = Segmenter(json.loads(meta["segmenter_config"])) if "segmenter_config" in meta else None
    policy = ILPolicy(json.loads(meta["policy_config"]), segmenter)
    tensors = load_weights(path)
    prefix = "model." if any(k.startswith("model.") for k in tensors) else ""
    state = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    policy.load_state_dict(state, strict=True)
    return policy.to(device).eval()


# --- the evaluation adapter (navllm.eval.agent.Agent protocol) ---------------------------


class ILAgent:
    """Runs an ILPolicy in the evaluation loop (the navllm.eval.agent.Agent protocol): keeps each
    env slot's GRU state and previous action.

    act(obs, envs) takes the observation dict of the slots `envs` (numpy, one row per slot) and
    returns int64 actions; `last_action_probs` (len(envs), n_actions) holds that step's softmax
    and `last_features` the GRU features. `deterministic=True` takes the argmax (the paper's
    choice), else samples from the slot's episode generator (seeded by (seed, episode id)).

    The forward always runs on FORWARD_BATCH rows (the slots' rows, zero rows after them; more
    slots go in chunks): a conv or GEMM over another number of rows can round differently in
    the last bits (B=1 vs B=8 logits differ by ~1e-9 here), which would let num_envs and the
    neighbouring episodes change an episode's samples. At one shape a row's result does not
    depend on its position or on the other rows (tests/test_eval.py checks it)."""

    FORWARD_BATCH = 8  # eval.num_envs' default: no padding there

    def __init__(self, policy: ILPolicy, deterministic: bool = True, device: str | torch.device | None = None,
                 seed: int = 0):
        self.policy = policy.eval()
        if device is not None:
            self.policy.to(device)
        self.device = self.policy.actor.weight.device
        if self.device.type == "cpu":
            # The frames come in channels-last (a permuted NHWC array), so oneDNN convolves them
            # channels-last, and with channels-first weights it reorders every weight every call.
            # Channels-last weights skip that: the same kernel, the same bits (test_eval checks it).
            self.policy.visual_encoder.to(memory_format=torch.channels_last)
        self.deterministic = deterministic
        self.seed = seed
        self.num_envs = 0

    def reset(self, num_envs: int) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = num_envs
        self.hidden = self.policy.initial_hidden(num_envs, self.device)
        self.prev_actions = torch.zeros(num_envs, dtype=torch.long, device=self.device)  # encoded
        self.episode_start = np.zeros(num_envs, dtype=bool)
        self.generators: list[torch.Generator | None] = [None] * num_envs
        self.last_action_probs = self.last_features = None

    def start_episode(self, env: int, episode) -> None:
        self.hidden[:, env] = 0.0
        self.prev_actions[env] = 0
        self.episode_start[env] = True
        self.generators[env] = torch.Generator(device="cpu").manual_seed(episode_seed(self.seed, episode.episode_id))

    def _forward(self, obs: Mapping[str, np.ndarray], envs: np.ndarray):
        """(logits, hidden, features) of slots `envs`, computed FORWARD_BATCH rows at a time."""
        B = self.FORWARD_BATCH
        logits, hidden, features = [], [], []
        for lo in range(0, len(envs), B):
            rows = torch.as_tensor(envs[lo:lo + B], device=self.device)
            n = len(rows)
            batch = {k: _pad_rows(torch.as_tensor(np.asarray(obs[k])[lo:lo + B]), B) for k in self.policy.obs_keys}
            start = torch.as_tensor(self.episode_start[envs[lo:lo + B]], device=self.device)
            out = self.policy(batch, _pad_rows(self.prev_actions[rows], B), _pad_rows(self.hidden[:, rows], B, dim=1),
                              _pad_rows(start, B))
            logits.append(out.logits[:n])
            hidden.append(out.hidden[:, :n])
            features.append(out.features[:n])
        return torch.cat(logits), torch.cat(hidden, dim=1), torch.cat(features)

    def act(self, obs: Mapping[str, np.ndarray], envs) -> np.ndarray:
        if self.num_envs == 0:
            raise RuntimeError("ILAgent.act called before reset(num_envs)")
        envs = np.asarray(envs, dtype=np.int64).reshape(-1)
        if len(envs) == 0 or envs.min() < 0 or envs.max() >= self.num_envs:
            raise ValueError(f"envs {envs.tolist()}: expected some of the num_envs={self.num_envs} slots of reset()")
        with torch.inference_mode():
            logits, hidden, features = self._forward(obs, envs)
            probs = torch.softmax(logits.float(), dim=-1).cpu()
            if self.deterministic:
                actions = probs.argmax(dim=-1)
            else:  # each slot draws from its own episode's generator
                actions = torch.stack([torch.multinomial(probs[j], 1, generator=self.generators[env])[0]
                                       for j, env in enumerate(envs)])
        rows = torch.as_tensor(envs, device=self.device)
        self.hidden[:, rows] = hidden
        self.prev_actions[rows] = actions.to(self.device) + 1
        self.episode_start[envs] = False
        self.last_features = features.cpu().numpy()
        self.last_action_probs = probs.numpy().astype(np.float64)
        return actions.numpy().astype(np.int64)


def _pad_rows(x: torch.Tensor, rows: int, dim: int = 0) -> torch.Tensor:
    """`x` with zero rows appended along `dim` up to `rows`."""
    shape = list(x.shape)
    shape[dim] = rows - x.shape[dim]
    return torch.cat([x, x.new_zeros(shape)], dim=dim)
