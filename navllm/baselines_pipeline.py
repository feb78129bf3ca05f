"""Stages and pipelines of the non-NavLLM baselines of Table 1: rl, rl_ft, semexp.

    world ──> train_rl ──> eval                               (rl: DD-PPO from scratch)
    world ──> demos ──> train_il ──> train_rl_ft ──> eval     (rl_ft: PIRLNav RL fine-tuning)
    world ──> eval                                            (semexp: nothing to train with
                                                               the frontier goal policy)

world, demos, train_il and eval are `navllm.pipeline`'s own stages, so every baseline is
cached, tracked and evaluated exactly like the IL and NavLLM variants (same eval stage, same
metric names). `navllm.pipeline.all_pipelines()` adds them to the registry run.py uses.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from omegaconf import DictConfig, OmegaConf

from navllm.pipeline import (
    IL_CHECKPOINT, _log_metric, setup_run, demos_stage, eval_metrics, eval_stage, il_stage,
    load_episodes_of, policy_agent, world_stage,
)
from navllm.tracking.stages import RunContext, StageOutput, run_stage

RL_CHECKPOINT = "rl_policy.safetensors"
RL_FT_CHECKPOINT = "rl_ft_policy.safetensors"


def _training(cfg: DictConfig, name: str):
    node = cfg.get("training", {}).get(name)
    if node is None:
        raise KeyError(f"cfg.training.{name} is missing: add {name} to the `training: [...]` defaults "
                       f"list of conf/config.yaml (conf/training/{name}.yaml)")
    return node


# --- rl: DD-PPO from scratch ------------------------------------------------------------------


def train_rl_stage(ctx: RunContext, world: StageOutput) -> StageOutput:
    from navllm.training.ddppo import train_rl

    cfg = ctx.cfg
    ppo = _training(cfg, "ppo")

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, "train")
        final = train_rl(cfg, episodes, workdir, log_metric=_log_metric, progress=True)
        assert final == workdir / RL_CHECKPOINT
        return {}

    config = {"policy": cfg.policy, "ppo": ppo, "seed": cfg.seed}
    return run_stage(ctx, "train_rl", config, {"world": world}, compute)


def run_rl(cfg: DictConfig) -> dict:
    ctx = setup_run(cfg)
    world = world_stage(ctx)
    rl = train_rl_stage(ctx, world)
    make, agent_config = policy_agent(cfg, rl, RL_CHECKPOINT, "rl")
    return eval_metrics(eval_stage(ctx, world, rl, make, agent_config))


# --- rl_ft: PIRLNav RL fine-tuning of the IL checkpoint --------------------------------------


def train_rl_ft_stage(ctx: RunContext, world: StageOutput, il: StageOutput) -> StageOutput:
    from navllm.training.rl_ft import train_rl_ft

    cfg = ctx.cfg
    ft = _training(cfg, "rl_ft")

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, "train")
        final = train_rl_ft(cfg, il.path(IL_CHECKPOINT), episodes, workdir, log_metric=_log_metric,
                            progress=True)
        assert final == workdir / RL_FT_CHECKPOINT
        return {}

    config = {"rl_ft": ft, "seed": cfg.seed}
    return run_stage(ctx, "train_rl_ft", config, {"world": world, "train_il": il}, compute)


def run_rl_ft(cfg: DictConfig) -> dict:
    ctx = setup_run(cfg)
    world = world_stage(ctx)
    demos = demos_stage(ctx, world)
    il = il_stage(ctx, world, demos)
    ft = train_rl_ft_stage(ctx, world, il)
    make, agent_config = policy_agent(cfg, ft, RL_FT_CHECKPOINT, "rl_ft")
    return eval_metrics(eval_stage(ctx, world, ft, make, agent_config))


# --- semexp: map + long-term goal + local planner ----------------------------------------------


def semexp_agent_factory(cfg: DictConfig) -> Callable:
    agent_cfg = OmegaConf.to_container(cfg.semexp, resolve=True)
    sim_cfg = OmegaConf.to_container(cfg.sim, resolve=True)

    def make():
        from navllm.models.semexp import SemExpAgent

        return SemExpAgent(agent_cfg, sim_cfg)

    return make


def run_semexp(cfg: DictConfig) -> dict:
    """No training stage: the frontier goal policy and the planner are deterministic."""
    ctx = setup_run(cfg)
    agent = OmegaConf.to_container(cfg.semexp, resolve=True)
    world = world_stage(ctx)
    agent_config = {"kind": "semexp", "agent": agent}
    return eval_metrics(eval_stage(ctx, world, None, semexp_agent_factory(cfg), agent_config))


BASELINE_PIPELINES: dict[str, Callable[[DictConfig], dict]] = {
    "rl": run_rl,
    "rl_ft": run_rl_ft,
    "semexp": run_semexp,
}
