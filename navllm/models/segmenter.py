"""A small semantic-segmentation network: what the agents see of the goal categories at evaluation.

It stands in for SemExp's Mask R-CNN (and for the segmenter Habitat-Web's IL agent reads): the
simulator's semantic sensor is ground truth, like HM3D's annotations, so it may train this
network (navllm/training/segmenter.py, on train-home frames) but never feed an agent while it
is evaluated. SemExp's semantic map and the IL policy's `goal_mask` input (navllm/models/il_policy.py)
read this network's prediction instead.

    rgb (H, W, 3) uint8 / 255 ─┐
    depth (H, W, 1) in [0, 1] ─┴─> concat ─> a tiny U-Net ─> logits (8, H, W) ─> argmax ─> labels

    U-Net: at each level two 3x3 conv + GroupNorm + ReLU blocks of `channels[i]` features, 2x2
    max pooling between levels; back up by nearest-neighbour upsampling, concatenation with the
    level's skip features and two conv blocks; a 1x1 conv to the classes.

Classes: 0 background (walls, floor, ceiling; the sensor's -1), 1..6 the goal categories 0..5,
7 other furniture (the sensor's 6). `Segmenter.predict` returns labels in the SENSOR's ids
(-1..6, int8, (N, H, W, 1)), so a prediction drops in where the semantic image was read.

Checkpoints are safetensors (`save_segmenter` / `load_segmenter`, navllm/checkpoints.py); the
config rides in the metadata.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from omegaconf import MISSING
import torch
import torch.nn as nn
import torch.nn.functional as F

from navllm.checkpoints import load_weights, read_metadata, save_weights
from navllm.config_values import to_dataclass
from navllm.sim.categories import BACKGROUND, CATEGORIES

CLASS_NAMES = ("background", *CATEGORIES, "other")  # class c is the sensor's id c - 1
NUM_CLASSES = len(CLASS_NAMES)  # 8
FORMAT = "navllm.segmenter"
SEGMENTER_FILE = "segmenter.safetensors"  # what the segmenter stage writes


# --- configuration (the schema of conf/models/segmenter/default.yaml, cfg.segmenter) ----------


@dataclass
class SegmenterConfig:
    """The schema of conf/models/segmenter/default.yaml (cfg.segmenter), which holds the values."""

    channels: list[int] = MISSING  # features per U-Net level
    groups: int = MISSING         # GroupNorm groups (must divide every level's channels)
    use_depth: bool = MISSING     # depth as a 4th input channel beside RGB
    predict_batch: int = MISSING  # frames per forward in `predict` (bounds memory, not results)

    def __post_init__(self) -> None:
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"segmenter.channels={self.channels}: list one positive width per U-Net level")
        bad = [c for c in self.channels if c % self.groups]
        if self.groups < 1 or bad:
            raise ValueError(f"segmenter.groups={self.groups} must divide every width in "
                             f"segmenter.channels={self.channels}")
        if self.predict_batch < 1:
            raise ValueError(f"segmenter.predict_batch={self.predict_batch}: must be >= 1")

    @property
    def obs_keys(self) -> tuple[str, ...]:
        """The observation keys the network reads."""
        return ("rgb", "depth") if self.use_depth else ("rgb",)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --- the network ----------------------------------------------------------------------------


def _block(c_in: int, c_out: int, groups: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.GroupNorm(groups, c_out), nn.ReLU(inplace=True))


def _max_pool2(x: torch.Tensor) -> torch.Tensor:
    """F.max_pool2d(x, 2) for even sides: the larger of each 2x2 block's four values."""
    top = torch.maximum(x[..., 0::2, 0::2], x[..., 0::2, 1::2])
    return torch.maximum(top, torch.maximum(x[..., 1::2, 0::2], x[..., 1::2, 1::2]))


def _upsample2(x: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour upsampling by 2: each value copied into its 2x2 block."""
    n, c, h, w = x.shape
    return x[:, :, :, None, :, None].expand(n, c, h, 2, w, 2).reshape(n, c, 2 * h, 2 * w)


class Segmenter(nn.Module):
    def __init__(self, cfg: SegmenterConfig | Mapping[str, Any]):
        super().__init__()
        cfg = to_dataclass(SegmenterConfig, cfg)
        self.cfg = cfg
        c_in, g = 4 if cfg.use_depth else 3, cfg.groups
        self.down = nn.ModuleList()
        for c in cfg.channels:
            self.down.append(nn.Sequential(_block(c_in, c, g), _block(c, c, g)))
            c_in = c
        self.up = nn.ModuleList()
        for c_skip in reversed(cfg.channels[:-1]):
            self.up.append(nn.Sequential(_block(c_in + c_skip, c_skip, g), _block(c_skip, c_skip, g)))
            c_in = c_skip
        self.head = nn.Conv2d(c_in, NUM_CLASSES, 1)

    def inputs(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """(N, H, W, 3) uint8 rgb [+ (N, H, W, 1) depth] -> (N, C, H, W) float network input."""
        device = self.head.weight.device
        rgb = torch.as_tensor(np.asarray(obs["rgb"]) if not torch.is_tensor(obs["rgb"]) else obs["rgb"])
        x = rgb.to(device, torch.float32).permute(0, 3, 1, 2) / 255.0
        if self.cfg.use_depth:
            depth = obs["depth"] if torch.is_tensor(obs["depth"]) else torch.as_tensor(np.asarray(obs["depth"]))
            x = torch.cat([x, depth.to(device, torch.float32).reshape(x.shape[0], 1, *x.shape[2:])], dim=1)
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) input -> (N, NUM_CLASSES, H, W) logits. H and W need not be powers of 2:
        each upsampling goes back to its skip's exact size."""
        # Without gradients, even sides pool and upsample by strided views: the same values as
        # F.max_pool2d and F.interpolate, without their index bookkeeping and copies (~10% of a
        # 4-frame forward). With gradients they would differ: maximum splits a tie's gradient.
        by_views = not torch.is_grad_enabled()
        skips = []
        for i, level in enumerate(self.down):
            if i > 0:
                even = x.shape[-2] % 2 == 0 and x.shape[-1] % 2 == 0
                x = _max_pool2(x) if by_views and even else F.max_pool2d(x, 2, ceil_mode=True)
            x = level(x)
            skips.append(x)
        for level, skip in zip(self.up, reversed(skips[:-1])):
            double = tuple(skip.shape[-2:]) == (2 * x.shape[-2], 2 * x.shape[-1])
            x = _upsample2(x) if by_views and double else F.interpolate(x, size=skip.shape[-2:], mode="nearest")
            x = level(torch.cat([x, skip], dim=1))
        return self.head(x)

    @torch.no_grad()
    def predict(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """Labels in the sensor's ids (-1 background, 0..5 goals, 6 other), int8 (N, H, W, 1), on
        the network's device: the one path from frames to what an agent knows of the categories."""
        x = self.inputs(obs)
        was_training = self.training
        self.eval()
        # argmax over the last, contiguous axis: the same labels (first maximum) at ~1/5 of the
        # cost of a reduction across the channel planes
        labels = [self(x[i:i + self.cfg.predict_batch]).permute(0, 2, 3, 1).contiguous().argmax(dim=-1)
                  for i in range(0, len(x), self.cfg.predict_batch)]
        self.train(was_training)
        out = torch.cat(labels) if labels else x.new_zeros((0, *x.shape[2:]), dtype=torch.long)
        return (out + BACKGROUND).to(torch.int8)[..., None]


def segment(segmenter: "Segmenter", obs: Mapping[str, Any]) -> torch.Tensor:
    """The segmenter's labels (N, H, W, 1) int8 in the sensor's ids for the frames of `obs`
    (rgb (N, H, W, 3), and depth if it reads depth): what SemExp's map and the IL policy's
    goal_mask read, in training and evaluation alike."""
    return segmenter.predict({k: obs[k] for k in segmenter.cfg.obs_keys})


def sensor_to_class(semantic) -> torch.Tensor:
    """The semantic sensor's ids (-1..6, any shape) -> class indices 0..7 (training targets)."""
    return torch.as_tensor(np.asarray(semantic)).long() - BACKGROUND


# --- checkpoints (navllm.checkpoints: safetensors, never pickle) --------------------------------


def save_segmenter(path: str | Path, segmenter: Segmenter, extra_metadata: Mapping[str, str] | None = None) -> Path:
    metadata = {"format": FORMAT, "segmenter_config": json.dumps(segmenter.cfg.to_dict(), sort_keys=True)}
    metadata.update(extra_metadata or {})
    return save_weights(path, segmenter.state_dict(), metadata)


def load_segmenter(path: str | Path, device: torch.device | str = "cpu") -> Segmenter:
    """Rebuild a Segmenter from a `save_segmenter` file, in eval mode, its weights frozen."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no segmenter checkpoint at {path}; the segmenter stage writes one")
    meta = read_metadata(path)
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a navllm segmenter checkpoint (format {meta.get('format')!r})")
    segmenter = Segmenter(json.loads(meta["segmenter_config"]))
    segmenter.load_state_dict(load_weights(path), strict=True)
    return segmenter.to(device).eval().requires_grad_(False)
