"""Every cached stage of navllm, in the order data flows through them.

    world ──> demos ──> train_il ──> eval                              (il)
      │                     └──────> train_rl_ft ──> eval              (rl_ft)
      ├──> train_rl ──> eval                                           (rl)
      ├──> eval                                                        (semexp)
      └──> demos, train_il ──> llm, obs_encoder ──> align, examples ──> finetune ──> eval
                                                                       (NavLLM variants)

A stage function takes the run context and the upstream stages it reads, and returns the
`StageOutput` later stages consume. `run_stage` (navllm/tracking/stage_cache.py) caches it by
the hash of its config and upstream keys and tracks it as one MLflow run. File names come
from the module that writes the file, so a stage and its reader cannot drift apart.
`navllm/pipeline.py` chains these stages into one pipeline per variant kind.
"""
from __future__ import annotations

import functools
import json
import logging
from pathlib import Path
from typing import Callable

import mlflow
import numpy as np
import pandas as pd
import torch
from omegaconf import DictConfig, OmegaConf

from navllm.config_values import to_plain
from navllm.tracking.stage_cache import RunContext, StageOutput, run_stage

log = logging.getLogger(__name__)

EPISODES_FILE = "{split}_episodes.json"


def log_metric(name: str, value: float, step: int | None = None) -> None:
    """What trainers call to log a metric of the active stage's run."""
    mlflow.log_metric(name, float(value), step=step)


def setup_run(cfg: DictConfig) -> RunContext:
    """Threads and seeds from the config, and the run context (cache, MLflow) every stage takes."""
    torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(int(cfg.seed))
    np.random.seed(int(cfg.seed))
    return RunContext.from_config(cfg)


# --- world ----------------------------------------------------------------------------


def world_stage(ctx: RunContext) -> StageOutput:
    """Homes are pure functions of their seeds; this stage fixes the episode sets."""
    from navllm.sim.episodes import make_episodes, save_episodes

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        metrics = {}
        for split in ("train", "val"):
            episodes = make_episodes(split, cfg.sim, seed=int(cfg.seed))
            save_episodes(workdir / EPISODES_FILE.format(split=split), episodes)
            metrics[f"{split}_episodes"] = len(episodes)
            metrics[f"{split}_mean_geodesic_start"] = float(
                np.mean([e.geodesic_start for e in episodes])
            )
        _log_home_previews(cfg, workdir)
        return metrics

    return run_stage(ctx, "world", {"sim": cfg.sim, "seed": cfg.seed}, {}, compute)


def _log_home_previews(cfg: DictConfig, workdir: Path, count: int = 2) -> None:
    """Top-down maps of the first val homes, so a person can see what the agent faces."""
    from navllm.sim.home import generate_home
    from navllm.sim.navgrid import NavGrid
    from navllm.sim.topdown import render_topdown

    seed0 = int(cfg.sim.splits.val.seed_offset)
    for seed in range(seed0, seed0 + min(count, int(cfg.sim.splits.val.scenes))):
        home = generate_home(seed, cfg.sim.home)
        grid = NavGrid(home, cfg.sim.cell_size, cfg.sim.agent_radius)
        out = workdir / f"home_{seed}.png"
        render_topdown(home, grid, out=out)
        mlflow.log_artifact(str(out), artifact_path="homes")


def load_episodes_of(world: StageOutput, split: str) -> list:
    from navllm.sim.episodes import load_episodes

    return load_episodes(world.path(EPISODES_FILE.format(split=split)))


# --- demonstrations ------------------------------------------------------------------


DEMOS_FILE = "demos.npz"


def demos_stage(ctx: RunContext, world: StageOutput) -> StageOutput:
    from navllm.demos import demo_stats, generate_demos, save_demos, training_demos

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, "train")
        demos = generate_demos(episodes, cfg.sim, cfg.demos, progress=True)
        save_demos(workdir / DEMOS_FILE, training_demos(demos, cfg.demos))
        return demo_stats(demos)  # over all demos, failed ones included

    config = {"demos": cfg.demos, "sim": cfg.sim}
    return run_stage(ctx, "demos", config, {"world": world}, compute)


# --- IL (PIRLNav behaviour cloning; also the NavLLM history collector) ---------------


def il_stage(ctx: RunContext, world: StageOutput, demos: StageOutput) -> StageOutput:
    from navllm.demos import load_demos, replay
    from navllm.training.il import train_il

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        demo_list = load_demos(demos.path(DEMOS_FILE))
        arrays = replay(demo_list, cfg.sim, num_workers=int(cfg.workers), progress=True)
        train_il(arrays, cfg, workdir, log_metric=log_metric, progress=True)
        return {}

    config = {"policy": cfg.policy, "il": cfg.training.il, "seed": cfg.seed}
    return run_stage(ctx, "train_il", config, {"world": world, "demos": demos}, compute)


# --- RL: DD-PPO from scratch, and PIRLNav's RL fine-tuning of the IL checkpoint ---------


def train_rl_stage(ctx: RunContext, world: StageOutput) -> StageOutput:
    from navllm.training.ddppo import train_rl

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, "train")
        train_rl(cfg, episodes, workdir, log_metric=log_metric, progress=True)
        return {}

    config = {"policy": cfg.policy, "ppo": cfg.training.ppo, "seed": cfg.seed}
    return run_stage(ctx, "train_rl", config, {"world": world}, compute)



def train_rl_ft_stage(ctx: RunContext, world: StageOutput, il: StageOutput) -> StageOutput:
    from navllm.training.rl_ft import train_rl_ft

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, "train")
        train_rl_ft(cfg, policy_checkpoint(il), episodes, workdir, log_metric=log_metric, progress=True)
        return {}

    config = {"rl_ft": cfg.training.rl_ft, "seed": cfg.seed}
    return run_stage(ctx, "train_rl_ft", config, {"world": world, "train_il": il}, compute)


# --- NavLLM (the paper's method and its variants) -------------------------------------


LLM_DIR = "llm"
EXAMPLES_FILE = "examples.safetensors"
BUILD_ONLY_LLM_KEYS = ("trainable", "lora", "dtype")  # how the LLM is used, not how it is built


def llm_stage(ctx: RunContext, world: StageOutput) -> StageOutput | None:
    """Builds the embedded tiny LLM and LM-pretrains it on text about the TRAIN split's homes
    (`world`: the train world stage); a local checkpoint needs no stage."""
    from navllm.models.llm import CORPUS_FILE, build_tiny_llm
    from navllm.sim.home import cached_home

    llm_cfg = ctx.cfg.llm
    if llm_cfg.get("path") is not None:
        return None
    if llm_cfg.name != "tiny":
        raise SystemExit(f"models/llm={llm_cfg.name} needs llm.path=DIR (a local save_pretrained checkpoint)")
    build_cfg = {k: v for k, v in to_plain(llm_cfg).items() if k not in BUILD_ONLY_LLM_KEYS}

    def compute(workdir: Path) -> dict:
        seeds = sorted({e.scene_seed for e in load_episodes_of(world, "train")})
        homes = [cached_home(s, ctx.cfg.sim.home) for s in seeds]
        out = build_tiny_llm(workdir / LLM_DIR, build_cfg, homes=homes, log=log.info)
        mlflow.log_artifact(str(out / CORPUS_FILE))
        return {"corpus_homes": len(homes)}

    # version 2: the corpus is text about the train homes (no answers), so it reads the world
    return run_stage(ctx, "llm", build_cfg, {"world": world}, compute, version=2)


def llm_config(cfg: DictConfig, llm: StageOutput | None) -> dict:
    llm_cfg = to_plain(cfg.llm)
    if llm is not None:
        llm_cfg["path"] = str(llm.path(LLM_DIR))
    return llm_cfg


def demo_subset(demos: StageOutput, count: int) -> list:
    """The first `count` demonstrations (episode order is seeded, so this is a fixed sample)."""
    from navllm.demos import load_demos

    demo_list = load_demos(demos.path(DEMOS_FILE))
    return demo_list[: max(1, int(count))]


def obs_encoder_stage(ctx: RunContext, world: StageOutput, demos: StageOutput) -> StageOutput | None:
    """Pretrains the sim observation encoder on demo frames (stands in for BLIP-2's pretraining)."""
    from navllm.demos import replay
    from navllm.models.obs_encoder import pretrain_obs_encoder

    cfg = ctx.cfg
    if cfg.obs_encoder.name != "sim_pretrained" or cfg.obs_encoder.get("path") is not None:
        return None  # a real BLIP-2 (models/obs_encoder=blip2 obs_encoder.path=DIR) or a given checkpoint

    def compute(workdir: Path) -> dict:
        subset = demo_subset(demos, cfg.obs_encoder.pretrain.episodes)
        arrays = replay(subset, cfg.sim, num_workers=int(cfg.workers), progress=True)
        cat = lambda key: np.concatenate([a[key] for a in arrays])  # noqa: E731
        pretrain_obs_encoder(cat("rgb"), cat("semantic"), cat("depth"), cfg.obs_encoder, workdir,
                             log_metric=log_metric)
        return {"frames": sum(len(a["actions"]) for a in arrays)}

    config = {"obs_encoder": cfg.obs_encoder, "sim_image_size": cfg.sim.image_size}
    return run_stage(ctx, "obs_encoder", config, {"world": world, "demos": demos}, compute)


def load_obs_encoder_of(cfg: DictConfig, obs_enc: StageOutput | None):
    from navllm.models.obs_encoder import OBS_ENCODER_DIR, build_obs_encoder

    checkpoint = obs_enc.path(OBS_ENCODER_DIR) if obs_enc is not None else None
    return build_obs_encoder(cfg.obs_encoder, checkpoint)


def align_stage(ctx: RunContext, world: StageOutput, demos: StageOutput, llm: StageOutput | None,
                obs_enc: StageOutput | None) -> StageOutput:
    """MiniGPT-4's first stage: the observation projection learns to caption frames of the TRAIN
    homes (`world`: the train world stage) with the LLM frozen (navllm/training/align.py)."""
    from navllm.demos import replay
    from navllm.models.llm import load_llm
    from navllm.sim.home import cached_home
    from navllm.training.align import CAPTIONS_FILE, align_projection, frame_captions

    cfg = ctx.cfg
    align_cfg = cfg.training.align

    def compute(workdir: Path) -> dict:
        train_ids = {e.episode_id for e in load_episodes_of(world, "train")}
        subset = [d for d in demo_subset(demos, align_cfg.episodes) if d.episode_id in train_ids]
        arrays = replay(subset, cfg.sim, num_workers=int(cfg.workers), progress=True)
        encoder, stride = load_obs_encoder_of(cfg, obs_enc), int(align_cfg.frame_stride)
        features, captions = [], []
        for demo, ep in zip(subset, arrays):
            home = cached_home(demo.episode.scene_seed, cfg.sim.home)
            frames = slice(0, len(ep["actions"]), stride)  # pose t is where frame t was seen
            captions += frame_captions(home, demo.poses[frames], ep["semantic"][frames],
                                       float(align_cfg.min_share))
            features.append(encoder.encode(np.asarray(ep["rgb"][frames])).float())
        (workdir / CAPTIONS_FILE).write_text("\n".join(captions[:200]) + "\n")
        mlflow.log_artifact(str(workdir / CAPTIONS_FILE))
        model_llm, tokenizer = load_llm(llm_config(cfg, llm), str(ctx.cache_dir), log=log.info)
        _, metrics = align_projection(model_llm, tokenizer, torch.cat(features), captions, align_cfg, workdir,
                                      log_metric=log_metric, progress=True)
        return metrics

    upstream = {"world": world, "demos": demos}
    upstream.update({s.name: s for s in (llm, obs_enc) if s is not None})
    config = {"align": align_cfg, "llm": {k: v for k, v in llm_config(cfg, None).items()
                                           if k not in BUILD_ONLY_LLM_KEYS},
              "obs_encoder": cfg.obs_encoder}
    return run_stage(ctx, "align", config, upstream, compute)


def examples_stage(ctx: RunContext, world: StageOutput, demos: StageOutput, il: StageOutput,
                   obs_enc: StageOutput | None) -> StageOutput:
    """Per-step features (frozen encoder + frozen history collector) shared by every variant."""
    from navllm.demos import replay
    from navllm.models.il_policy import load_policy
    from navllm.training.finetune import collect_examples, save_examples

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        subset = demo_subset(demos, cfg.training.finetune.episodes)
        arrays = replay(subset, cfg.sim, num_workers=int(cfg.workers), progress=True)
        examples = collect_examples(arrays, load_policy(policy_checkpoint(il)),
                                    load_obs_encoder_of(cfg, obs_enc))
        save_examples(workdir / EXAMPLES_FILE, examples)
        return {"examples": len(examples["actions"]), "episodes": len(arrays)}

    upstream = {"world": world, "demos": demos, "train_il": il}
    if obs_enc is not None:
        upstream["obs_encoder"] = obs_enc
    config = {"episodes": cfg.training.finetune.episodes, "obs_encoder": cfg.obs_encoder}
    # version 2: examples carry the demos' train_mask (finetune draws only its True steps)
    return run_stage(ctx, "examples", config, upstream, compute, version=2)


def build_navllm_of(cfg: DictConfig, llm: StageOutput | None, obs_enc: StageOutput | None,
                    il: StageOutput | None, align: StageOutput | None = None):
    from navllm.models.il_policy import load_policy
    from navllm.models.navllm_model import NavLLM
    from navllm.models.llm import load_llm

    model_llm, tokenizer = load_llm(llm_config(cfg, llm), str(RunContext.from_config(cfg).cache_dir),
                                    log=log.info)
    history_dim = load_policy(policy_checkpoint(il)).hidden_size if il is not None else None
    model = NavLLM(cfg.model, model_llm, tokenizer, load_obs_encoder_of(cfg, obs_enc),
                   history_dim=history_dim, prompt_cfg=cfg.get("prompt"))
    if align is not None:  # the observation projection starts from the aligned one (MiniGPT-4)
        from navllm.models.navllm_model import load_trainable
        from navllm.training.align import ALIGNED_PROJECTION

        load_trainable(model, align.path(ALIGNED_PROJECTION))
    return model


def finetune_stage(ctx: RunContext, examples: StageOutput, llm: StageOutput | None,
                   obs_enc: StageOutput | None, il: StageOutput, align: StageOutput | None = None) -> StageOutput:
    from navllm.training.finetune import finetune, load_examples

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        model = build_navllm_of(cfg, llm, obs_enc, il, align)
        trainable = sum(p.numel() for p in model.trainable_parameters())
        mlflow.log_param("trainable_parameters", trainable)
        finetune(model, load_examples(examples.path(EXAMPLES_FILE)), cfg.training.finetune, cfg.model,
                 workdir, log_metric=log_metric, progress=True)
        return {"trainable_parameters": trainable}

    upstream = {"examples": examples, "train_il": il}
    upstream.update({s.name: s for s in (llm, obs_enc, align) if s is not None})
    config = {"model": cfg.model, "llm": llm_config(cfg, None), "finetune": cfg.training.finetune,
              "prompt": cfg.get("prompt")}
    return run_stage(ctx, "finetune", config, upstream, compute)


# --- evaluation ----------------------------------------------------------------------


def env_factory(cfg: DictConfig, split: str) -> Callable:
    """Builds the evaluation env in a worker; `eval.max_steps` caps episodes (default 500)."""
    from navllm.sim.env import ObjectNavEnv

    sim_cfg = OmegaConf.to_container(cfg.sim, resolve=True)
    sim_cfg["max_steps"] = int(cfg.eval.max_steps)
    return functools.partial(ObjectNavEnv, sim_cfg=sim_cfg, split=split)


def eval_stage(
    ctx: RunContext,
    world: StageOutput,
    agent_stage: StageOutput | None,
    make_agent: Callable,
    agent_config: dict,
    also_upstream: tuple[StageOutput, ...] = (),
) -> StageOutput:
    """Evaluate on `eval.split`'s episodes; the run is what every report reads."""
    from navllm.eval.evaluate import evaluate, summarize
    from navllm.sweep import reporter

    cfg = ctx.cfg
    upstream = {"world": world}
    for stage in (agent_stage, *also_upstream):  # also_upstream: e.g. NavLLM's align (tagged on the run)
        if stage is not None:
            upstream[stage.name] = stage

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, cfg.eval.split)[: int(cfg.eval.episodes)]
        trial = reporter(cfg)

        def on_block(done: int, mean_success: float) -> None:
            mlflow.log_metric("success_running", mean_success, step=done)
            trial.report(done, mean_success)

        records = evaluate(
            make_agent(), episodes, env_factory(cfg, cfg.eval.split),
            num_envs=int(cfg.eval.num_envs), on_block=on_block,
            block_size=int(cfg.eval.block_size), progress=True,
        )
        _save_eval_artifacts(records, workdir)  # first: a failing summary keeps the records
        return summarize(records)

    config = {"eval": cfg.eval, "agent": agent_config}
    return run_stage(
        ctx, "eval", config, upstream, compute,
        tags={"navllm.agent": json.dumps(to_plain(agent_config), default=str)[:5000]},
    )


TRAJECTORY_KEYS = ("path", "collision_points", "actions")


def _save_eval_artifacts(records: list[dict], workdir: Path) -> None:
    table = pd.DataFrame([{k: v for k, v in r.items() if k not in TRAJECTORY_KEYS} for r in records])
    table.to_csv(workdir / "episodes.csv", index=False)
    trajectories = {r["episode_id"]: {k: r[k] for k in TRAJECTORY_KEYS} for r in records}
    (workdir / "trajectories.json").write_text(json.dumps(trajectories))
    mlflow.log_artifact(str(workdir / "episodes.csv"))
    mlflow.log_artifact(str(workdir / "trajectories.json"))


def eval_metrics(out: StageOutput) -> dict:
    """Metrics of a (possibly reused) eval stage, read back from its episode table."""
    from navllm.eval.evaluate import summarize

    table = pd.read_csv(out.path("episodes.csv"))
    records = table.to_dict("records")
    for r in records:
        r.setdefault("parse_failures", 0)
    return summarize(records)


# --- the agents an eval stage runs -------------------------------------------------------


def policy_checkpoint(stage: StageOutput) -> Path:
    """The final ILPolicy-format checkpoint of a train_il, train_rl or train_rl_ft stage (IL, RL
    and RL_Ft share the network), under the name its trainer writes."""
    if stage.name == "train_il":
        from navllm.training.il import FINAL_CHECKPOINT
    elif stage.name == "train_rl":
        from navllm.training.ddppo import RL_CHECKPOINT as FINAL_CHECKPOINT
    elif stage.name == "train_rl_ft":
        from navllm.training.rl_ft import RL_FT_CHECKPOINT as FINAL_CHECKPOINT
    else:
        raise ValueError(f"stage {stage.name!r} holds no policy checkpoint")
    return stage.path(FINAL_CHECKPOINT)


def policy_agent(cfg: DictConfig, stage: StageOutput, kind: str) -> tuple[Callable, dict]:
    """(factory, agent config) of an ILAgent on a trained policy stage; the agent config keys the
    eval stage. `eval.deterministic: false` samples the action, seeded by `seed`."""
    deterministic, seed = bool(cfg.eval.deterministic), int(cfg.seed)
    agent_config = {"kind": kind, "checkpoint": stage.key, "deterministic": deterministic, "seed": seed}
    checkpoint = policy_checkpoint(stage)

    def make():
        from navllm.models.il_policy import ILAgent, load_policy

        return ILAgent(load_policy(checkpoint), deterministic=deterministic, seed=seed)

    return make, agent_config


def navllm_agent_factory(cfg: DictConfig, llm, obs_enc, il, finetuned: StageOutput | None,
                         align: StageOutput | None = None) -> Callable:
    def make():
        from navllm.models.il_policy import load_policy
        from navllm.models.navllm_agent import NavLLMAgent
        from navllm.models.navllm_model import load_trainable
        from navllm.training.finetune import FINAL

        model = build_navllm_of(cfg, llm, obs_enc, il, align)
        if finetuned is not None:
            load_trainable(model, finetuned.path(FINAL))
        collector = load_policy(policy_checkpoint(il)) if model.history == "collector" else None
        return NavLLMAgent(model, collector)

    return make


def semexp_agent_factory(cfg: DictConfig) -> Callable:
    agent_cfg = OmegaConf.to_container(cfg.semexp, resolve=True)
    sim_cfg = OmegaConf.to_container(cfg.sim, resolve=True)

    def make():
        from navllm.models.semexp import SemExpAgent

        return SemExpAgent(agent_cfg, sim_cfg)

    return make
