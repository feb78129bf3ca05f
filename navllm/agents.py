"""The agents an eval stage runs, made from the stages that trained them.

Each function here takes the config and the trained stages' outputs and returns the pair
`navllm.stages.eval_stage` takes: `make`, which builds the agent (in the process that
evaluates), and the agent config, which keys the eval stage and resolves its evaluation mode
(`navllm.eval.modes`). `navllm/pipeline.py` chains a stage's output into one of these."""
from __future__ import annotations

from typing import Callable

from omegaconf import DictConfig, OmegaConf

from navllm.config_values import to_plain
from navllm.devices import resolve_device
from navllm.eval.modes import eval_mode
from navllm.stages import build_navllm_of, policy_checkpoint, segmenter_checkpoint
from navllm.tracking.types import StageOutput


def policy_agent(cfg: DictConfig, stage: StageOutput, kind: str) -> tuple[Callable, dict]:
    """An ILAgent on a trained policy stage (IL, RL and RL_Ft share the network). In `sampled`
    mode each episode draws from its own generator, seeded by (`seed`, episode id)."""
    mode, seed = eval_mode(cfg.eval.mode, kind), int(cfg.seed)
    agent_config = {"kind": kind, "checkpoint": stage.key, "mode": mode, "seed": seed}
    checkpoint = policy_checkpoint(stage)

    def make():
        from navllm.models.il_policy import ILAgent, load_policy

        return ILAgent(load_policy(checkpoint), deterministic=mode == "argmax", seed=seed,
                       device=resolve_device(cfg.device))

    return make, agent_config


def finetuned_navllm_of(cfg: DictConfig, llm, obs_enc, il, finetuned: StageOutput | None,
                        align: StageOutput | None = None):
    """build_navllm_of, then the finetune stage's weights (none: the aligned model, no_ft's)."""
    from navllm.models.navllm_model import load_trainable
    from navllm.training.finetune import FINAL

    model = build_navllm_of(cfg, llm, obs_enc, il, align)
    if finetuned is not None:
        load_trainable(model, finetuned.path(FINAL))
    return model


def navllm_agent(cfg: DictConfig, llm: StageOutput | None, obs_enc: StageOutput | None, il: StageOutput | None,
                 finetuned: StageOutput | None, align: StageOutput) -> tuple[Callable, dict]:
    """A NavLLM variant's agent: the aligned model with the finetune stage's weights (none for
    no_ft) and, for `model.history: collector`, the IL stage's policy as its history collector."""
    mode = eval_mode(cfg.eval.mode, "navllm")
    agent_config = {
        "kind": "navllm", "history": cfg.model.history, "output": cfg.model.output,
        "mix_weight": cfg.model.mix_weight, "collision_check": cfg.model.collision_check,
        "finetune": cfg.model.finetune, "llm": cfg.llm.name, "trainable": cfg.llm.trainable,
        "decode": cfg.model.decode, "mode": mode, "seed": int(cfg.seed),
        "checkpoint": finetuned.key if finetuned is not None else None, "align": align.key,
        "history_collector": il.key if il is not None else None,
    }

    def make():
        from navllm.models.il_policy import load_policy
        from navllm.models.navllm_agent import NavLLMAgent

        model = finetuned_navllm_of(cfg, llm, obs_enc, il, finetuned, align)
        collector = load_policy(policy_checkpoint(il)).to(model.device) if model.history == "collector" else None
        # sampled mode draws from the decoded distribution with each episode's own generator
        return NavLLMAgent(model, collector, sample=mode == "sampled", seed=int(cfg.seed))

    return make, agent_config


def semexp_agent(cfg: DictConfig, goal_policy: StageOutput | None, segmenter: StageOutput) -> tuple[Callable, dict]:
    """SemExp with its learned global policy (the train_semexp stage) or, with
    `semexp.goal_policy=frontier` (goal_policy None), the frontier rule; its map's semantic
    channels are the segmenter stage's labels."""
    agent_config = {"kind": "semexp", "agent": to_plain(cfg.semexp), "mode": eval_mode(cfg.eval.mode, "semexp"),
                    "checkpoint": goal_policy.key if goal_policy is not None else None,
                    "segmenter": segmenter.key}
    agent_cfg = OmegaConf.to_container(cfg.semexp, resolve=True)
    sim_cfg = OmegaConf.to_container(cfg.sim, resolve=True)
    checkpoint = segmenter_checkpoint(segmenter)
    net_file = None
    if goal_policy is not None:
        from navllm.models.semexp_goal import GOAL_NET_FILE

        net_file = goal_policy.path(GOAL_NET_FILE)

    def make():
        from navllm.config_values import to_dataclass
        from navllm.models.segmenter import load_segmenter
        from navllm.models.semexp import SemExpAgent, SemExpConfig
        from navllm.models.semexp_goal import LearnedGoalPolicy, load_goal_net

        typed = to_dataclass(SemExpConfig, agent_cfg)
        policy = None
        if net_file is not None:
            policy = LearnedGoalPolicy(load_goal_net(net_file, typed.goal_net), typed.goal_net,
                                       frontier_reached_m=typed.frontier_reached_m)
        return SemExpAgent(typed, sim_cfg, load_segmenter(checkpoint), goal_policy=policy)

    return make, agent_config
