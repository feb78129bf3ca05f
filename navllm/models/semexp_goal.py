"""SemExp's learned long-term-goal policy (Chaplot et al. 2020, the "global policy"), on our map.

Whenever SemExpAgent needs a long-term goal (after its look-around, every `goal_interval`
steps, when the goal is reached or proves unreachable) and the goal category is not on the map
yet, this policy looks at an agent-centred crop of the map and picks one of `grid` x `grid`
blocks of it; the goal is that block's frontier cells, else its cells not known to be
obstacles. The local planner drives there; as with the frontier rule, the goal category's own
cells take over as soon as they are on the map.

    crop (crop_m x crop_m, agent at the centre; outside the map = unknown)
      -> max-pooled to 5 channels: obstacle, explored, visited, frontier, goal-category cells
      -> 3 strided convs -> actor: one logit per block (blocks with no candidate cell masked)
                         -> critic: the value of the choice

It is trained with PPO (navllm/training/semexp_ppo.py) on train episodes, with SemExp's
ObjectNav reward: the decrease of the geodesic distance to the goal over the steps a choice
drives, and a bonus at success. Ground truth only scores training; at evaluation the policy
sees nothing but the map it built.

This module knows the map only by its arrays (obstacle, explored, visited, semantic, cs, n,
cell_of, cell_center), so navllm/models/semexp.py can import it without a cycle.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from omegaconf import MISSING
from scipy import ndimage
import torch
import torch.nn as nn

from navllm.checkpoints import load_weights, save_weights

CHANNELS = ("obstacle", "explored", "visited", "frontier", "goal")
GOAL_NET_FILE = "semexp_goal_policy.safetensors"


@dataclass
class GoalNetConfig:
    """The global policy's input and network (cfg.semexp.goal_net)."""

    crop_m: float = MISSING     # side of the agent-centred map crop the policy sees
    grid: int = MISSING         # blocks per side of the crop: the policy's grid^2 choices (odd: the
                                # agent's own block is the centre one, which is never a goal)
    pool: int = MISSING         # map cells max-pooled into one input pixel (5 cm -> 25 cm)
    channels: int = MISSING     # conv width

    def __post_init__(self) -> None:
        if self.grid < 3 or self.grid % 2 == 0:
            raise ValueError(f"semexp.goal_net.grid={self.grid}: must be an odd number >= 3 (the agent's "
                             "block is the centre one)")
        if not self.crop_m > 0 or self.pool < 1 or self.channels < 1:
            raise ValueError(f"semexp.goal_net: crop_m={self.crop_m}, pool={self.pool}, channels={self.channels} "
                             "must be positive")


class GoalNet(nn.Module):
    """Map crop (B, 5, S, S) -> (block logits (B, grid*grid), value (B,))."""

    def __init__(self, cfg: GoalNetConfig):
        super().__init__()
        c, g = cfg.channels, cfg.grid
        self.trunk = nn.Sequential(
            nn.Conv2d(len(CHANNELS), c // 2, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c // 2, c, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(g),            # one feature vector per block
        )
        self.actor = nn.Conv2d(c, 1, 1)        # a logit per block
        self.critic = nn.Sequential(nn.Flatten(), nn.Linear(c * g * g, 64), nn.ReLU(), nn.Linear(64, 1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(x)
        return self.actor(h).flatten(1), self.critic(h).squeeze(-1)


def save_goal_net(net: GoalNet, cfg: GoalNetConfig, path) -> None:
    meta = {f"goal_net.{k}": str(v) for k, v in vars(cfg).items()}
    save_weights(path, net.state_dict(), meta)


def load_goal_net(path, cfg: GoalNetConfig) -> GoalNet:
    net = GoalNet(cfg)
    net.load_state_dict(load_weights(path))
    return net.eval()


def masked_logits(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return logits.masked_fill(~mask, torch.finfo(logits.dtype).min)


class LearnedGoalPolicy:
    """`choose(map, pose, avoid) -> goal cells`, SemExpAgent's goal-policy interface.

    `sample=False` takes the most likely block (evaluation); with `sample=True` it draws from
    `generator` and keeps every decision in `decisions` (crop, mask, block, log-prob, value) for
    the PPO trainer, which adds each decision's reward."""

    def __init__(self, net: GoalNet, cfg: GoalNetConfig, sample: bool = False,
                 generator: torch.Generator | None = None, frontier_reached_m: float = 0.5):
        self.net, self.cfg = net, cfg
        self.sample, self.generator = sample, generator
        self.frontier_reached_m = frontier_reached_m
        self.decisions: list[dict] = []

    # -- what the policy sees and may choose -------------------------------------------------

    def _crop(self, m, pose, category: int | None) -> tuple[np.ndarray, tuple[int, int]]:
        """(channels, S, S) booleans of the map around the agent, and the crop's corner cell."""
        half = int(round(self.cfg.crop_m / m.cs / 2))
        size = 2 * half
        iy, ix = m.cell_of(pose)
        y0, x0 = iy - half, ix - half
        out = np.zeros((len(CHANNELS), size, size), bool)
        sy0, sx0, sy1, sx1 = max(y0, 0), max(x0, 0), min(y0 + size, m.n), min(x0 + size, m.n)
        dst = (slice(sy0 - y0, sy1 - y0), slice(sx0 - x0, sx1 - x0))
        src = (slice(sy0, sy1), slice(sx0, sx1))
        obstacle, explored = m.obstacle[src], m.explored[src]
        out[0][dst], out[1][dst], out[2][dst] = obstacle, explored, m.visited[src]
        unknown = ~explored & ~obstacle
        near_unknown = ndimage.binary_dilation(unknown, structure=ndimage.generate_binary_structure(2, 1))
        out[3][dst] = explored & near_unknown & ~obstacle
        if category is not None:
            out[4][dst] = m.semantic[category][src]
        return out, (y0, x0)

    def _pooled(self, crop: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(crop.astype(np.float32))[None]
        return nn.functional.max_pool2d(x, self.cfg.pool, ceil_mode=True)

    def _candidates(self, m, crop: np.ndarray, corner, pose, avoid) -> list[np.ndarray]:
        """Per block: its goal cells [iy, ix] (frontier cells, else cells not known to be
        obstacles), without unreachable ones and those the agent has already reached."""
        g, size = self.cfg.grid, crop.shape[1]
        bounds = np.linspace(0, size, g + 1).round().astype(int)
        blocked_out = np.zeros((size, size), bool)
        for cells in avoid:
            ly, lx = cells[:, 0] - corner[0], cells[:, 1] - corner[1]
            ok = (ly >= 0) & (ly < size) & (lx >= 0) & (lx < size)
            blocked_out[ly[ok], lx[ok]] = True
        ys, xs = np.mgrid[0:size, 0:size]
        gy, gx = ys + corner[0], xs + corner[1]
        inside = (gy >= 0) & (gy < m.n) & (gx >= 0) & (gx < m.n)
        centre = np.array(m.cell_of(pose)) - np.array(corner)
        near = np.hypot(ys - centre[0], xs - centre[1]) * m.cs < self.frontier_reached_m + m.cs
        usable = inside & ~blocked_out & ~near & ~crop[0]
        out = []
        for by in range(g):
            for bx in range(g):
                sl = (slice(bounds[by], bounds[by + 1]), slice(bounds[bx], bounds[bx + 1]))
                block = usable[sl]
                frontier = block & crop[3][sl]
                pick = frontier if frontier.any() else block
                ly, lx = np.nonzero(pick)
                out.append(np.stack([ly + bounds[by] + corner[0], lx + bounds[bx] + corner[1]], axis=1))
        centre_block = (g // 2) * g + g // 2
        out[centre_block] = np.zeros((0, 2), np.int64)  # never the agent's own block
        return out

    # -- the interface -------------------------------------------------------------------------

    @torch.no_grad()
    def choose(self, m, pose, avoid=(), category: int | None = None) -> np.ndarray:
        crop, corner = self._crop(m, pose, category)
        candidates = self._candidates(m, crop, corner, pose, list(avoid))
        mask = torch.tensor([len(c) > 0 for c in candidates])
        if not mask.any():
            return np.zeros((0, 2), np.int64)
        x = self._pooled(crop)
        logits, value = self.net(x)
        logits = masked_logits(logits[0], mask)
        if self.sample:
            block = int(torch.multinomial(torch.softmax(logits, -1), 1, generator=self.generator))
            self.decisions.append({"x": x[0], "mask": mask, "block": block,
                                   "logp": float(torch.log_softmax(logits, -1)[block]), "value": float(value[0]),
                                   "reward": 0.0, "done": False})
        else:
            block = int(torch.argmax(logits))
        return candidates[block].astype(np.int64)
