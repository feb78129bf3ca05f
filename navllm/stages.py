"""Every cached stage of navllm, in the order data flows through them.

    world ──> demos ──> segmenter ──> train_il ──> eval                (il)
      │                     │             └──────> train_rl_ft ──> eval  (rl_ft)
      │                     ├──> train_rl ──> eval                       (rl)
      │                     └──> train_semexp ──> eval                   (semexp)
      └──> demos, segmenter, train_il ──> llm, obs_encoder ──> align, examples ──> finetune ──> eval
                                                                         (NavLLM variants)

The segmenter (trained on train demos' frames, scored on val frames) is what every agent and
every policy that reads `goal_mask` sees of the goal categories: evaluation envs have no
semantic sensor (`env_factory`).

A stage function takes the run context and the upstream stages it reads, and returns the
`StageOutput` later stages consume. `run_stage` (navllm/tracking/stage_cache.py) caches it by
the hash of its config and upstream keys and tracks it as one MLflow run. File names come
from the module that writes the file, so a stage and its reader cannot drift apart.
`navllm/agents.py` makes the agents an eval stage runs from the stages that trained them;
`navllm/pipeline.py` chains the stages into one pipeline per variant kind.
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
from navllm.devices import resolve_device
from navllm.tracking import mlflow_store
from navllm.tracking.mlflow_store import log_metric
from navllm.tracking.stage_cache import finished_stage, run_stage
from navllm.tracking.types import RunContext, StageOutput

log = logging.getLogger(__name__)

EPISODES_FILE = "{split}_episodes.json"


# --- world ----------------------------------------------------------------------------


SPLITS = ("train", "val", "test")


def split_sim_config(sim_cfg, split: str) -> dict:
    """The part of `sim` that one split's world depends on: everything but the other splits. A
    stage keyed on it is not recomputed when another split changes (sim.splits.test.* reruns
    the test world and the evals on it, nothing trained)."""
    plain = to_plain(sim_cfg)
    plain["splits"] = {split: plain["splits"][split]}
    return plain


def world_stage(ctx: RunContext, split: str) -> StageOutput:
    """One split's episodes. Homes are pure functions of their seeds; this stage fixes the
    episodes, from `sim.episodes_seed` (not the training `seed`, so every training seed meets the
    same episodes)."""
    from navllm.sim.episodes import make_episodes, save_episodes

    cfg = ctx.cfg
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}: one of {', '.join(SPLITS)}")

    def compute(workdir: Path) -> dict:
        episodes = make_episodes(split, cfg.sim, seed=int(cfg.sim.episodes_seed))
        save_episodes(workdir / EPISODES_FILE.format(split=split), episodes)
        if split != "train":
            _log_home_previews(cfg, split, workdir)
        return {"episodes": len(episodes), "homes": len({e.scene_seed for e in episodes}),
                "mean_geodesic_start": float(np.mean([e.geodesic_start for e in episodes]))}

    # version 3: one stage per split, episodes from sim.episodes_seed (2); geodesic_start and the
    # min_geodesic filter any-angle (navllm.sim.navgrid) (3)
    return run_stage(ctx, f"world_{split}", {"sim": split_sim_config(cfg.sim, split)}, {}, compute,
                     version=3)


def _log_home_previews(cfg: DictConfig, split: str, workdir: Path, count: int = 2) -> None:
    """Top-down maps of a split's first homes, so a person can see what the agent faces."""
    from navllm.sim.home import generate_home
    from navllm.sim.navgrid import NavGrid
    from navllm.sim.topdown import render_topdown

    seed0 = int(cfg.sim.splits[split].seed_offset)
    for seed in range(seed0, seed0 + min(count, int(cfg.sim.splits[split].scenes))):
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

    config = {"demos": cfg.demos, "sim": split_sim_config(cfg.sim, "train")}
    return run_stage(ctx, "demos", config, {"world": world}, compute)


# --- the segmenter (stands in for SemExp's Mask R-CNN; feeds goal_mask and SemExp's map) -----


SEGMENTER_SCORES_FILE = "segmenter_val.csv"


def segmenter_stage(ctx: RunContext, demos: StageOutput) -> StageOutput:
    """Train the segmenter on the first train demos' replayed frames (the sensor's labels). Keyed
    on the train split only, so tuning on val or a new test split never retrains it (nor what
    reads its masks); `segmenter_scores_stage` scores it on val."""
    from navllm.demos import replay
    from navllm.training.segmenter import frames_of, train_segmenter

    cfg = ctx.cfg
    tcfg = cfg.training.segmenter

    def compute(workdir: Path) -> dict:
        arrays = replay(demo_subset(demos, tcfg.episodes), cfg.sim, num_workers=int(cfg.workers), progress=True)
        train = frames_of(arrays)
        del arrays
        train_segmenter(train, None, cfg.segmenter, tcfg, workdir, log_metric=log_metric,
                        device=resolve_device(cfg.device))
        return {"train_frames": len(train["rgb"])}

    config = {"segmenter": cfg.segmenter, "training": tcfg, "sim": split_sim_config(cfg.sim, "train")}
    # version 2: the val scores moved to the segmenter_scores stage
    return run_stage(ctx, "segmenter", config, {"demos": demos}, compute, version=2)


def segmenter_scores_stage(ctx: RunContext, segmenter: StageOutput, val_world: StageOutput) -> StageOutput:
    """The segmenter's per-class IoU, precision and recall on frames at the val episodes' starts
    (`training.segmenter.val_views` headings each), as metrics and a table."""
    from navllm.models.segmenter import load_segmenter
    from navllm.training.segmenter import render_views, segmentation_scores

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        val = render_views(load_episodes_of(val_world, "val"), to_plain(cfg.sim), int(cfg.training.segmenter.val_views))
        model = load_segmenter(segmenter_checkpoint(segmenter))
        scores = segmentation_scores(model.predict(val).cpu().numpy(), val["semantic"])
        table = pd.DataFrame(scores)
        table.to_csv(workdir / SEGMENTER_SCORES_FILE, index=False)
        mlflow.log_artifact(str(workdir / SEGMENTER_SCORES_FILE))
        metrics = {"val_frames": len(val["rgb"])}
        for row in scores:
            for k in ("iou", "precision", "recall"):
                if np.isfinite(row[k]):
                    metrics[f"val_{k}_{row['class']}"] = row[k]
        metrics["val_goal_mean_iou"] = float(table.iloc[1:-1]["iou"].mean())  # the six goals, NaN-skipping
        return metrics

    config = {"val_views": cfg.training.segmenter.val_views, "sim": split_sim_config(cfg.sim, "val")}
    return run_stage(ctx, "segmenter_scores", config, {"segmenter": segmenter, "world": val_world}, compute)


def segmenter_checkpoint(stage: StageOutput) -> Path:
    from navllm.models.segmenter import SEGMENTER_FILE

    return stage.path(SEGMENTER_FILE)


# --- IL (PIRLNav behaviour cloning; also the NavLLM history collector) ---------------


def il_stage(ctx: RunContext, world: StageOutput, demos: StageOutput, segmenter: StageOutput) -> StageOutput:
    from navllm.demos import load_demos, replay
    from navllm.models.segmenter import load_segmenter
    from navllm.training.il import train_il

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        demo_list = load_demos(demos.path(DEMOS_FILE))
        arrays = replay(demo_list, cfg.sim, num_workers=int(cfg.workers), progress=True)
        train_il(arrays, cfg, workdir, log_metric=log_metric, progress=True, device=resolve_device(cfg.device),
                 segmenter=load_segmenter(segmenter_checkpoint(segmenter)))
        return {}

    config = {"policy": cfg.policy, "il": cfg.training.il, "seed": cfg.seed}
    upstream = {"world": world, "demos": demos, "segmenter": segmenter}
    return run_stage(ctx, "train_il", config, upstream, compute)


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


# --- RL: DD-PPO from scratch, and PIRLNav's RL fine-tuning of the IL checkpoint ---------


def train_rl_stage(ctx: RunContext, world: StageOutput, segmenter: StageOutput) -> StageOutput:
    from navllm.config_values import to_dataclass
    from navllm.training.ddppo import train_rl
    from navllm.training.ppo import PPOConfig

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, "train")
        train_rl(cfg, episodes, workdir, log_metric=log_metric, progress=True, device=cfg.device,
                 segmenter=segmenter_checkpoint(segmenter))
        return {"frames": to_dataclass(PPOConfig, cfg.training.ppo).frames}

    config = {"policy": cfg.policy, "ppo": cfg.training.ppo, "seed": cfg.seed}
    return run_stage(ctx, "train_rl", config, {"world": world, "segmenter": segmenter}, compute)



def train_rl_ft_stage(ctx: RunContext, world: StageOutput, il: StageOutput) -> StageOutput:
    from navllm.config_values import to_dataclass
    from navllm.training.rl_ft import RLFtConfig, train_rl_ft

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, "train")
        train_rl_ft(cfg, policy_checkpoint(il), episodes, workdir, log_metric=log_metric, progress=True,
                    device=cfg.device)
        return {"frames": to_dataclass(RLFtConfig, cfg.training.rl_ft).frames}

    config = {"rl_ft": cfg.training.rl_ft, "seed": cfg.seed}
    return run_stage(ctx, "train_rl_ft", config, {"world": world, "train_il": il}, compute)


# --- SemExp's global policy (PPO over the semantic map) ---------------------------------------


def train_semexp_stage(ctx: RunContext, world: StageOutput, segmenter: StageOutput) -> StageOutput:
    from navllm.models.segmenter import load_segmenter
    from navllm.training.semexp import train_semexp

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, "train")
        train_semexp(cfg.semexp, cfg.training.semexp, cfg.sim, episodes, int(cfg.seed), workdir,
                     log_metric=log_metric, progress=True,
                     segmenter=load_segmenter(segmenter_checkpoint(segmenter)))
        return {}

    config = {"semexp": cfg.semexp, "train": cfg.training.semexp, "seed": cfg.seed}
    return run_stage(ctx, "train_semexp", config, {"world": world, "segmenter": segmenter}, compute)


# --- NavLLM (the paper's method and its variants) -------------------------------------


LLM_DIR = "llm"
EXAMPLES_FILE = "examples.safetensors"
BUILD_ONLY_LLM_KEYS = ("trainable", "lora", "dtype", "autocast")  # how the LLM is used, not how it is built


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

    # version 2: the corpus is text about the train homes (no answers), so it reads the world;
    # 3: linear layers by oneDNN (navllm.models.onednn_linear), so every NavLLM stage after it differs
    return run_stage(ctx, "llm", build_cfg, {"world": world}, compute, version=3)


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
                             log_metric=log_metric, device=resolve_device(cfg.device))
        return {"frames": sum(len(a["actions"]) for a in arrays)}

    config = {"obs_encoder": cfg.obs_encoder, "sim_image_size": cfg.sim.image_size}
    # version 2: linear layers by oneDNN (navllm.models.onednn_linear)
    return run_stage(ctx, "obs_encoder", config, {"world": world, "demos": demos}, compute, version=2)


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


def save_demo_features(cfg: DictConfig, demo_list: list, il: StageOutput, obs_enc: StageOutput | None,
                       workdir: Path) -> dict:
    """Replays `demo_list` and writes its per-step features (navllm.training.finetune.collect_examples)."""
    from navllm.demos import replay
    from navllm.models.il_policy import load_policy
    from navllm.training.finetune import collect_examples, save_examples

    arrays = replay(demo_list, cfg.sim, num_workers=int(cfg.workers), progress=True)
    device = resolve_device(cfg.device)
    examples = collect_examples(arrays, load_policy(policy_checkpoint(il)).to(device),
                                load_obs_encoder_of(cfg, obs_enc).to(device))
    save_examples(workdir / EXAMPLES_FILE, examples)
    return {"examples": len(examples["actions"]), "pairs": int(examples["train_mask"].sum()),
            "episodes": len(arrays)}


def examples_stage(ctx: RunContext, world: StageOutput, demos: StageOutput, il: StageOutput,
                   obs_enc: StageOutput | None) -> StageOutput:
    """Per-step features (frozen encoder + frozen history collector) shared by every variant:
    the first `training.finetune.episodes` train demonstrations (null: every one)."""
    from navllm.demos import load_demos

    cfg = with_canonical_training_set(ctx.cfg)
    episodes = cfg.training.finetune.episodes

    def compute(workdir: Path) -> dict:
        demo_list = load_demos(demos.path(DEMOS_FILE))
        subset = demo_list if episodes is None else demo_list[: max(1, int(episodes))]
        return save_demo_features(cfg, subset, il, obs_enc, workdir)

    upstream = {"world": world, "demos": demos, "train_il": il}
    if obs_enc is not None:
        upstream["obs_encoder"] = obs_enc
    config = {"episodes": episodes, "obs_encoder": cfg.obs_encoder}
    # version 2: examples carry the demos' train_mask (finetune draws only its True steps)
    return run_stage(ctx, "examples", config, upstream, compute, version=2)


def heldout_examples_stage(ctx: RunContext, val_world: StageOutput, il: StageOutput,
                           obs_enc: StageOutput | None) -> StageOutput:
    """examples_stage's features of demonstrations in the VAL homes (the same demonstrator,
    its successful demos), for fine-tuning's held-out learning curve (navllm.training.heldout)."""
    from navllm.demos import generate_demos, training_demos

    cfg = ctx.cfg

    def compute(workdir: Path) -> dict:
        demo_list = generate_demos(load_episodes_of(val_world, "val"), cfg.sim, cfg.demos, progress=True)
        return save_demo_features(cfg, training_demos(demo_list, cfg.demos), il, obs_enc, workdir)

    upstream = {"world_val": val_world, "train_il": il}
    if obs_enc is not None:
        upstream["obs_encoder"] = obs_enc
    config = {"demos": cfg.demos, "sim": split_sim_config(cfg.sim, "val"), "obs_encoder": cfg.obs_encoder}
    return run_stage(ctx, "heldout_examples", config, upstream, compute)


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
    model.llm_autocast = bool(cfg.llm.get("autocast", True))  # bf16 autocast on CUDA (navllm.devices)
    return model.to(resolve_device(cfg.device))


def with_canonical_training_set(cfg: DictConfig) -> DictConfig:
    """cfg with `training.finetune.episodes` at null (every train demonstration) when it asks
    for at least as many as there are: the train split has one demonstration per episode at
    most, so a data sweep's largest point (`episodes: 400` at small) is the default's training
    and shares its examples and fine-tune instead of recomputing them."""
    episodes = cfg.training.finetune.episodes
    if episodes is None or int(episodes) < int(cfg.sim.splits.train.episodes):
        return cfg
    canonical = cfg.copy()
    OmegaConf.update(canonical, "training.finetune.episodes", None)
    return canonical


def with_training_decoding(cfg: DictConfig) -> DictConfig:
    """cfg with `model.decode` at the default. Decoding is how an evaluation reads the answer:
    fine-tuning never reads it, but the model it builds scores its held-out curve with it. So
    every decoding shares one fine-tune, keyed (and scored) as one made with the default."""
    from navllm.models.navllm_model import DECODES

    pinned = cfg.copy()
    OmegaConf.update(pinned, "model.decode", DECODES[0])
    return pinned


def finetune_stage(ctx: RunContext, examples: StageOutput, llm: StageOutput | None,
                   obs_enc: StageOutput | None, il: StageOutput, align: StageOutput | None = None,
                   heldout: StageOutput | None = None) -> StageOutput:
    """Fine-tunes NavLLM on `examples`; `heldout` (heldout_examples_stage): the val demos its
    learning curve and soft-token shuffle are scored on (metrics heldout/*, shuffle/*)."""
    from navllm.config_values import to_dataclass
    from navllm.training.finetune import FinetuneConfig, finetune, finetune_budget, load_examples, training_pool
    from navllm.training.heldout import HeldOut

    cfg = with_training_decoding(with_canonical_training_set(ctx.cfg))

    def compute(workdir: Path) -> dict:
        model = build_navllm_of(cfg, llm, obs_enc, il, align)
        trainable = sum(p.numel() for p in model.trainable_parameters())
        mlflow.log_param("trainable_parameters", trainable)
        train = load_examples(examples.path(EXAMPLES_FILE))
        ft_cfg = to_dataclass(FinetuneConfig, cfg.training.finetune)
        budget = finetune_budget(ft_cfg, len(training_pool(train)))
        mlflow.log_params({"pairs_per_epoch": budget.pairs_per_epoch, "epochs": round(budget.epochs, 4),
                           "iterations": budget.iterations})
        scorer = None if heldout is None else HeldOut(load_examples(heldout.path(EXAMPLES_FILE)), cfg.model,
                                                      ft_cfg.heldout_pairs, seed=ft_cfg.seed)
        finetune(model, train, cfg.training.finetune, cfg.model, workdir, log_metric=log_metric, progress=True,
                 heldout=scorer)
        return {"trainable_parameters": trainable, "pairs_per_epoch": budget.pairs_per_epoch,
                "iterations": budget.iterations}

    upstream = {"examples": examples, "train_il": il}
    upstream.update({s.name: s for s in (llm, obs_enc, align, heldout) if s is not None})
    config = {"model": cfg.model, "llm": llm_config(cfg, None), "finetune": cfg.training.finetune,
              "prompt": cfg.get("prompt")}
    return run_stage(ctx, "finetune", config, upstream, compute)


# --- evaluation ----------------------------------------------------------------------


def env_factory(cfg: DictConfig, split: str) -> Callable:
    """Builds the evaluation env in a worker; `eval.max_steps` caps episodes (default 500). It
    has no semantic sensor: ground truth may train or score a method, never feed it."""
    from navllm.sim.env import ObjectNavEnv

    sim_cfg = OmegaConf.to_container(cfg.sim, resolve=True)
    sim_cfg["max_steps"] = int(cfg.eval.max_steps)
    return functools.partial(ObjectNavEnv, sim_cfg=sim_cfg, split=split, semantic_sensor=False)


def eval_identity(cfg: DictConfig, world: StageOutput, mode: str) -> dict:
    """What makes two eval runs comparable: the report's tables take only runs of one identity."""
    return {"split": str(cfg.eval.split), "world": world.key, "episodes": int(cfg.eval.episodes),
            "max_steps": int(cfg.eval.max_steps), "mode": mode}


def eval_stage(
    ctx: RunContext,
    world: StageOutput,
    agent_stage: StageOutput | None,
    make_agent: Callable,
    agent_config: dict,
    also_upstream: tuple[StageOutput, ...] = (),
) -> StageOutput:
    """Evaluate on the episodes of `world` (the `eval.split` world); the run is what every report
    reads. `agent_config["mode"]` is the resolved evaluation mode."""
    from navllm.eval.evaluate import evaluate, summarize
    from navllm.sweep import reporter

    cfg = ctx.cfg
    split = str(cfg.eval.split)
    if world.name != f"world_{split}":
        raise ValueError(f"eval.split={split} but the eval stage was given the {world.name} stage")
    upstream = {"world": world}
    for stage in (agent_stage, *also_upstream):  # also_upstream: e.g. NavLLM's align (tagged on the run)
        if stage is not None:
            upstream[stage.name] = stage
    identity = eval_identity(cfg, world, str(agent_config["mode"]))

    def compute(workdir: Path) -> dict:
        episodes = load_episodes_of(world, split)[: int(cfg.eval.episodes)]
        prefix = evaluated_prefix(ctx, config, upstream, episodes)  # an earlier round's episodes
        finished = FinishedEpisodes(workdir)  # those an interrupted attempt of this eval finished
        rest = episodes[len(prefix):]
        known = prefix + [finished.records[e.episode_id] for e in rest if e.episode_id in finished.records]
        todo = [e for e in rest if e.episode_id not in finished.records]
        trial = reporter(cfg)
        known_successes = sum(r["success"] for r in known)

        def on_block(done: int, mean_success: float) -> None:  # `done` of the episodes in `todo`
            total = len(known) + done
            running = (known_successes + mean_success * done) / total
            mlflow.log_metric("success_running", running, step=total)
            trial.report(total, running)

        if todo:
            if len(known) > len(prefix):
                log.info("stage %-12s %d episodes finished before the interruption: evaluating the other %d",
                         "eval", len(known) - len(prefix), len(todo))
            for record in evaluate(
                make_agent(), todo, env_factory(cfg, split),
                num_envs=int(cfg.eval.num_envs), on_block=on_block,
                block_size=int(cfg.eval.block_size), progress=True, on_record=finished.add,
                finished_before=len(known) - len(prefix),
            ):
                finished.records[record["episode_id"]] = record
        records = prefix + [finished.records[e.episode_id] for e in rest]
        _save_eval_artifacts(records, workdir)  # first: a failing summary keeps the records
        finished.remove()  # the entry holds what an uninterrupted eval's holds
        return summarize(records)

    # num_envs and block_size change no record (tests/test_eval.py), so they key nothing
    config = {"eval": {k: identity[k] for k in ("split", "episodes", "max_steps")}, "agent": agent_config}
    tags = {"navllm.agent": json.dumps(to_plain(agent_config), default=str)[:5000]}
    tags.update({f"navllm.eval.{k}": str(v) for k, v in identity.items()})
    out = run_stage(ctx, "eval", config, upstream, compute, tags=tags)
    if out.reused and cfg.tracking.get("parent_run_id"):  # a sweep trial: its point needs a run
        run_tags = {**mlflow_store.stage_tags(ctx, "eval", out.key, upstream), **tags}
        run_id = mlflow_store.log_reused_stage(ctx, out, config, run_tags, files=("episodes.csv",),
                                               metrics=eval_metrics(out))
        log.info("stage %-12s reused for this sweep trial: recorded as run %s", "eval", run_id)
    return out


def evaluated_prefix(ctx: RunContext, config: dict, upstream: dict[str, StageOutput], episodes: list) -> list[dict]:
    """The records of the longest finished eval of the same agent on the first n < len(episodes)
    of these episodes (`eval.episodes=n`: a round of navllm.ablate), or []. An episode's record
    does not depend on which episodes are evaluated beside it (navllm.eval.evaluate), so these
    are the first n records this eval would compute: evaluating the rest and appending them
    gives the records of one unsplit evaluation, byte for byte (tests/test_eval_rounds.py)."""
    for n in range(len(episodes) - 1, 0, -1):
        found = finished_stage(ctx, "eval", {**config, "eval": {**config["eval"], "episodes": n}}, upstream)
        if found is None:
            continue
        records = _load_eval_records(found)
        if [r["episode_id"] for r in records] != [e.episode_id for e in episodes[:n]]:
            raise RuntimeError(f"eval entry {found.dir} holds other episodes than the first {n} of this "
                               f"eval; delete it (it is a cache entry) and run again")
        log.info("stage %-12s the first %d of %d episodes evaluated already (key %s): evaluating the other %d",
                 "eval", n, len(episodes), found.key, len(episodes) - n)
        mlflow.set_tag("navllm.eval.prefix_key", found.key)
        return records
    return []


def _load_eval_records(out: StageOutput) -> list[dict]:
    """A finished eval entry's records as `evaluate` returned them (pandas reads floats back exactly)."""
    table = pd.read_csv(out.path("episodes.csv"), dtype={"episode_id": str})
    trajectories = json.loads(out.path("trajectories.json").read_text())
    records = table.to_dict("records")
    for record in records:
        if record.get("followed_suggestion") != record.get("followed_suggestion"):  # NaN: written as None
            record["followed_suggestion"] = None
        record.update(trajectories[record["episode_id"]])
    return records


class FinishedEpisodes:
    """The records of an eval's finished episodes, one JSON line each in its partial entry,
    appended as the episodes end: a killed eval resumes at the episodes it had not finished.
    An episode's record depends on that episode alone (navllm.eval.evaluate), and JSON gives
    floats back exactly, so the resumed eval's records are an uninterrupted one's."""

    FILE = "finished_episodes.jsonl"

    def __init__(self, workdir: Path):
        self.path = workdir / self.FILE
        self.records: dict[str, dict] = {}
        if self.path.exists():
            lines = self.path.read_text().split("\n")
            for line in lines[:-1]:  # the text after the last newline is a line a kill cut short
                record = json.loads(line)
                self.records[record["episode_id"]] = record
            self.path.write_text("".join(line + "\n" for line in lines[:-1]))

    def add(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


TRAJECTORY_KEYS = ("path", "collision_points", "actions")


def _save_eval_artifacts(records: list[dict], workdir: Path) -> None:
    table = pd.DataFrame([{k: v for k, v in r.items() if k not in TRAJECTORY_KEYS} for r in records])
    table.to_csv(workdir / "episodes.csv", index=False)
    trajectories = {r["episode_id"]: {k: r[k] for k in TRAJECTORY_KEYS} for r in records}
    (workdir / "trajectories.json").write_text(json.dumps(trajectories))
    mlflow.log_artifact(str(workdir / "episodes.csv"))
    mlflow.log_artifact(str(workdir / "trajectories.json"))


def eval_metrics(out: StageOutput) -> dict:
    """Metrics of a (possibly reused) eval stage, read back from its episode table (none for a
    key alone: `stage_cache.keys_only`)."""
    from navllm.eval.evaluate import summarize

    if out.keys_only:
        return {}

    table = pd.read_csv(out.path("episodes.csv"))
    records = table.to_dict("records")
    for r in records:
        r.setdefault("parse_failures", 0)
    return summarize(records)
