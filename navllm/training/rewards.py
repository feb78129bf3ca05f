"""Rewards for the RL baselines, computed from the env's `info` dict (docs/ARCHITECTURE.md).

Habitat's ObjectNav reward (used by `rl`, DD-PPO from scratch):

    r_t = success_reward * success_t                       (2.5, on the step that stops at the goal)
        + distance_coef * (d_{t-1} - d_t)                  (reduction of DistanceToGoal, metres)
        + slack_reward                                     (-0.01 every step)
        + slack_reward * (max_steps - t)                   (on a stop that fails, if charge_skipped_slack)

Why the last term: without it, a stop ends the episode and with it the slack, so a policy that
cannot yet reach the goal scores best by stopping at once (-0.01 against -0.01 per step of
walking, the distance terms of a walk that finds nothing summing to about 0). From scratch,
with a random policy stopping one step in six, PPO learnt exactly that (RL small: every val
episode stopped within 1-3 steps). Charging a failed stop the slack of the steps it skipped makes
every failure cost the same whenever it ends, so only a stop at the goal (2.5, and the slack it
saves) pays; the distance terms still telescope to d_0 - d_T.

PIRLNav's RL fine-tuning (`rl_ft`) uses the sparse success reward only: the same formula with
`distance_coef = 0` and `slack_reward = 0` (`kind: success`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from omegaconf import MISSING

from navllm.config_values import to_dataclass

KINDS = ("habitat", "success")


@dataclass
class RewardConfig:
    """`reward` of conf/training/ppo.yaml (Habitat's) and rl_ft.yaml (sparse success), which hold the values."""

    kind: str = MISSING            # habitat (success + shaping + slack) | success (sparse)
    success_reward: float = MISSING
    slack_reward: float = MISSING
    distance_coef: float = MISSING  # weight of the DistanceToGoal reduction (habitat only)
    charge_skipped_slack: bool = MISSING  # a failed stop pays slack_reward for each step it skipped

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"reward.kind={self.kind!r} (training.ppo.reward / training.rl_ft.reward): "
                             f"expected one of {KINDS}")


class ObjectNavReward:
    """Stateful per-env reward: remembers the previous DistanceToGoal of every env. `max_steps`
    (the env's episode limit, info["steps"] counts the steps taken) prices a failed stop's
    skipped slack."""

    def __init__(self, cfg: RewardConfig | Mapping[str, Any], num_envs: int = 1,
                 max_steps: int = 500):
        self.cfg = to_dataclass(RewardConfig, cfg)
        self.max_steps = int(max_steps)
        self.prev_distance = [math.nan] * num_envs

    def reset(self, env: int, info: Mapping[str, Any]) -> None:
        self.prev_distance[env] = float(info.get("distance_to_goal", math.nan))

    def __call__(self, env: int, info: Mapping[str, Any], stopped: bool = False) -> float:
        """The reward of the step that produced `info`; `stopped`: that step was STOP."""
        c = self.cfg
        success = float(info.get("success", 0.0))
        reward = c.success_reward * success
        d = float(info.get("distance_to_goal", math.nan))
        if c.kind == "habitat":
            prev = self.prev_distance[env]
            if math.isfinite(prev) and math.isfinite(d):
                reward += c.distance_coef * (prev - d)
            reward += c.slack_reward
            if stopped and not success and c.charge_skipped_slack:
                reward += c.slack_reward * max(self.max_steps - int(info["steps"]), 0)
        self.prev_distance[env] = d
        return float(reward)
