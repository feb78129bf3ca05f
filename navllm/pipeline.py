"""One pipeline per variant kind: which stages (navllm/stages.py) it chains, in which order, and
which agent (navllm/agents.py) its eval stage runs.

    il       world_train -> demos -> segmenter -> train_il -> eval
    rl       world_train -> demos -> segmenter -> train_rl -> eval     (DD-PPO from scratch)
    rl_ft    world_train -> demos -> segmenter -> train_il -> train_rl_ft -> eval   (PIRLNav's RL fine-tuning)
    semexp   world_train -> demos -> segmenter, train_semexp -> eval   (SemExp's global policy; frontier: no train_semexp)
    navllm   world_train -> demos -> llm, obs_encoder -> align, segmenter, train_il -> examples -> finetune -> eval

The segmenter (scored on world_val's frames) is what goal_mask (IL, RL, RL_Ft, the NavLLM
collector) and SemExp's map read. Every eval reads the world of its own split (`eval.split`:
test; val in a sweep's trials), a stage of its own, so changing the test split recomputes that
world and the evals, nothing trained.

Every pipeline returns the eval metrics (`run.py` logs them; a sweep optimises one).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from omegaconf import DictConfig

from navllm.agents import navllm_agent, policy_agent, semexp_agent
from navllm.stages import (
    align_stage, demos_stage, eval_metrics, eval_stage, examples_stage, finetune_stage, heldout_examples_stage,
    il_stage, llm_stage, obs_encoder_stage, segmenter_scores_stage, segmenter_stage, train_rl_ft_stage,
    train_rl_stage, train_semexp_stage, world_stage,
)
from navllm.tracking.stage_cache import keys_only
from navllm.tracking.types import RunContext, StageOutput


def setup_run(cfg: DictConfig) -> RunContext:
    """Threads and seeds from the config, and the run context (cache, MLflow) every stage takes."""
    torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(int(cfg.seed))
    np.random.seed(int(cfg.seed))
    return RunContext.from_config(cfg)


def run_il(cfg: DictConfig) -> dict:
    ctx = setup_run(cfg)
    world = world_stage(ctx, "train")
    demos = demos_stage(ctx, world)
    il = il_stage(ctx, world, demos, segmenter_of(ctx, world, demos))
    make, agent_config = policy_agent(cfg, il, "il")
    return eval_metrics(eval_stage(ctx, eval_world(ctx), il, make, agent_config))


def run_rl(cfg: DictConfig) -> dict:
    ctx = setup_run(cfg)
    world = world_stage(ctx, "train")
    rl = train_rl_stage(ctx, world, segmenter_of(ctx, world, demos_stage(ctx, world)))
    make, agent_config = policy_agent(cfg, rl, "rl")
    return eval_metrics(eval_stage(ctx, eval_world(ctx), rl, make, agent_config))


def run_rl_ft(cfg: DictConfig) -> dict:
    ctx = setup_run(cfg)
    world = world_stage(ctx, "train")
    demos = demos_stage(ctx, world)
    il = il_stage(ctx, world, demos, segmenter_of(ctx, world, demos))
    rl_ft = train_rl_ft_stage(ctx, world, il)
    make, agent_config = policy_agent(cfg, rl_ft, "rl_ft")
    return eval_metrics(eval_stage(ctx, eval_world(ctx), rl_ft, make, agent_config))


def run_semexp(cfg: DictConfig) -> dict:
    ctx = setup_run(cfg)
    segmenter = segmenter_of(ctx, world_stage(ctx, "train"))
    goal_policy = None
    if cfg.semexp.goal_policy == "learned":  # SemExp's global policy, trained with PPO on train homes
        goal_policy = train_semexp_stage(ctx, world_stage(ctx, "train"), segmenter)
    make, agent_config = semexp_agent(cfg, goal_policy, segmenter)
    return eval_metrics(eval_stage(ctx, eval_world(ctx), goal_policy or segmenter, make, agent_config))


@dataclass
class NavLLMChain:
    """The stages a NavLLM variant's model is made of (examples/finetuned: None without fine-tuning;
    il: None when neither the history nor the examples need the collector)."""
    world: StageOutput
    demos: StageOutput
    llm: StageOutput
    obs_enc: StageOutput
    align: StageOutput
    il: StageOutput | None
    examples: StageOutput | None
    finetuned: StageOutput | None
    heldout: StageOutput | None = None  # the val homes' demonstration features (heldout_examples)


def navllm_chain(ctx, need_examples: bool = False) -> NavLLMChain:
    """world_train -> demos -> llm, obs_encoder -> align, segmenter, train_il -> examples -> finetune.
    need_examples: build the examples (and the collector) even for a variant that does not fine-tune."""
    cfg = ctx.cfg
    world = world_stage(ctx, "train")
    demos = demos_stage(ctx, world)
    llm = llm_stage(ctx, world)
    obs_enc = obs_encoder_stage(ctx, world, demos)
    align = align_stage(ctx, world, demos, llm, obs_enc)  # MiniGPT-4's first stage: no_ft's model
    # the IL collector: the history source, and the source of the fine-tuning examples' P_SOTA.
    # After llm and obs_encoder, so that a parallel job computes those while another trains IL.
    needs_examples = bool(cfg.model.finetune) or need_examples
    needs_il = cfg.model.history == "collector" or needs_examples
    il = il_stage(ctx, world, demos, segmenter_of(ctx, world, demos)) if needs_il else None
    examples = examples_stage(ctx, world, demos, il, obs_enc) if needs_examples else None
    # the val demos the learning curve is scored on (also teacher_forced's held-out figures)
    needs_heldout = needs_examples and int(cfg.training.finetune.heldout_every) > 0
    heldout = heldout_examples_stage(ctx, world_stage(ctx, "val"), il, obs_enc) if needs_heldout else None
    finetuned = finetune_stage(ctx, examples, llm, obs_enc, il, align, heldout) if cfg.model.finetune else None
    return NavLLMChain(world, demos, llm, obs_enc, align, il, examples, finetuned, heldout)


def run_navllm(cfg: DictConfig) -> dict:
    ctx = setup_run(cfg)
    chain = navllm_chain(ctx)
    make, agent_config = navllm_agent(cfg, chain.llm, chain.obs_enc, chain.il, chain.finetuned, chain.align)
    agent_stage = chain.finetuned or chain.il
    metrics = eval_metrics(eval_stage(ctx, eval_world(ctx), agent_stage, make, agent_config,
                                      also_upstream=(chain.align,)))
    return {**metrics, **heldout_figures(chain.finetuned)}


def heldout_figures(finetuned) -> dict[str, float]:
    """The fine-tuned model's final held-out teacher-forced scores and soft-token shuffle
    (heldout/*, shuffle/*; none without a held-out curve): a sweep keeps them as user attrs."""
    from navllm.training.finetune import HELDOUT_FILE

    if finetuned is None or finetuned.keys_only or not finetuned.path(HELDOUT_FILE).exists():
        return {}
    saved = json.loads(finetuned.path(HELDOUT_FILE).read_text())
    return {f"{part}/{k}": float(v) for part in ("heldout", "shuffle") for k, v in saved[part].items()}


def segmenter_of(ctx, train_world, demos=None) -> "StageOutput":
    """The segmenter, trained on the train demos' frames (and scored on the val split's)."""
    demos = demos if demos is not None else demos_stage(ctx, train_world)
    segmenter = segmenter_stage(ctx, demos)
    segmenter_scores_stage(ctx, segmenter, world_stage(ctx, "val"))
    return segmenter


def eval_world(ctx) -> "StageOutput":
    """The world of the split this run evaluates on (`eval.split`: test, or val in a sweep)."""
    return world_stage(ctx, str(ctx.cfg.eval.split))


# variant.kind (conf/variant/*.yaml) -> its pipeline
PIPELINES: dict[str, Callable[[DictConfig], dict]] = {
    "il": run_il, "rl": run_rl, "rl_ft": run_rl_ft, "semexp": run_semexp, "navllm": run_navllm,
}


def stage_keys(cfg: DictConfig) -> dict[str, str]:
    """The cache key of every stage a run of `cfg` has ({stage name: key}), from the config alone:
    no stage is read, computed or logged. The report keeps the eval runs whose key is the one
    the composed config gives (navllm/report/store.py)."""
    with keys_only() as keys:
        PIPELINES[cfg.variant.kind](cfg)
    return keys
