"""Train the segmenter (navllm/models/segmenter.py) on train-home frames with the semantic
sensor's labels; score it on val-home frames (CleanRL style: one file, hyper-parameters first).

Data: the replayed demonstrations' frames (`navllm.demos.replay`: rgb, depth, semantic), the
first `episodes` demos of the train split. Each step draws `batch_size` frames from
(seed, step) alone, so a resumed run draws what an uninterrupted one would; `flip` mirrors
half of them left-right (a mirrored room is still a room).

Loss: per-pixel cross-entropy, classes weighted by 1 / sqrt(pixel frequency) (normalised to
mean 1) when `class_weighting`, because goal pixels are a few percent of a frame and an
unweighted network learns "background" first. AdamW, learning rate cosine-decayed to 0.

Scoring (`segmentation_scores`): per class, over all pixels of the val frames (rendered at the
val episodes' starts, `val_views` headings each: `render_views`), IoU = TP / (TP + FP + FN),
precision = TP / (TP + FP), recall = TP / (TP + FN); a class that neither occurs nor is predicted
scores NaN (not 0 or 1).

Checkpoints (safetensors: weights + optimizer + step) are written to `workdir` every
`checkpoint_every` steps; a call on a workdir holding one resumes from the latest and ends with
the same weights as an uninterrupted run.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from omegaconf import MISSING
import torch
import torch.nn.functional as F

from navllm import checkpoints
from navllm.config_values import to_dataclass
from navllm.devices import resolve_device
from navllm.models.segmenter import (
    CLASS_NAMES, NUM_CLASSES, SEGMENTER_FILE, Segmenter, SegmenterConfig, save_segmenter, sensor_to_class,
)


@dataclass
class SegmenterTrainConfig:
    """The schema of conf/training/segmenter.yaml (cfg.training.segmenter), which holds the values."""

    episodes: int = MISSING          # train demos whose replayed frames are the training set
    steps: int = MISSING             # optimizer steps
    batch_size: int = MISSING        # frames per step
    lr: float = MISSING              # AdamW, cosine-decayed to 0 over `steps`
    weight_decay: float = MISSING
    class_weighting: bool = MISSING  # 1 / sqrt(pixel frequency) class weights (see the module doc)
    flip: bool = MISSING             # mirror half of each batch left-right
    val_views: int = MISSING         # headings per val episode start (12 x 30 deg: a full turn)
    checkpoint_every: int = MISSING  # steps between resumable checkpoints
    log_every: int = MISSING
    seed: int = MISSING

    RESUMABLE_CHANGES = ("checkpoint_every", "log_every")

    def __post_init__(self) -> None:
        for key in ("episodes", "steps", "batch_size", "val_views", "checkpoint_every", "log_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"training.segmenter.{key}={getattr(self, key)}: must be a positive integer")
        if not self.lr > 0:
            raise ValueError(f"training.segmenter.lr={self.lr}: must be > 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --- data -----------------------------------------------------------------------------------


def frames_of(arrays: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate replayed episodes' rgb, depth and semantic arrays into one frame set."""
    if not arrays:
        raise ValueError("the segmenter got no frames; replay some demonstrations first")
    return {k: np.concatenate([np.asarray(a[k]) for a in arrays]) for k in ("rgb", "depth", "semantic")}


def render_views(episodes: Sequence, sim_cfg, views: int) -> dict[str, np.ndarray]:
    """Frames (rgb, depth, semantic) at each episode's start, turning left `views` - 1 times.
    The semantic sensor is on: these frames score the segmenter, they feed no agent."""
    from navllm.sim.actions import TURN_LEFT
    from navllm.sim.env import ObjectNavEnv

    env = ObjectNavEnv(sim_cfg=sim_cfg, episodes=list(episodes))
    out: dict[str, list] = {"rgb": [], "depth": [], "semantic": []}
    try:
        for episode in episodes:
            obs, _ = env.reset(options={"episode": episode})
            for v in range(views):
                for k in out:
                    out[k].append(obs[k])
                if v + 1 < views:
                    obs, *_ = env.step(TURN_LEFT)
    finally:
        env.close()
    return {k: np.stack(v) for k, v in out.items()}


def class_weights(semantic: np.ndarray) -> torch.Tensor:
    """1 / sqrt(pixel frequency) per class (absent classes get the largest weight), mean 1."""
    counts = np.bincount(sensor_to_class(semantic).numpy().ravel(), minlength=NUM_CLASSES).astype(np.float64)
    freq = counts / counts.sum()
    w = 1.0 / np.sqrt(np.maximum(freq, freq[freq > 0].min()))
    return torch.as_tensor(w / w.mean(), dtype=torch.float32)


# --- scoring --------------------------------------------------------------------------------


def segmentation_scores(predicted: np.ndarray, semantic: np.ndarray) -> list[dict]:
    """Per class (CLASS_NAMES order): pixels, iou, precision, recall of `predicted` against the
    sensor's `semantic` (both in the sensor's ids, any equal shapes)."""
    p = sensor_to_class(predicted).numpy().ravel()
    t = sensor_to_class(semantic).numpy().ravel()
    confusion = np.bincount(t * NUM_CLASSES + p, minlength=NUM_CLASSES ** 2).reshape(NUM_CLASSES, NUM_CLASSES)
    rows = []
    for c, name in enumerate(CLASS_NAMES):
        tp = float(confusion[c, c])
        fp = float(confusion[:, c].sum()) - tp
        fn = float(confusion[c, :].sum()) - tp
        ratio = lambda a, b: a / b if b > 0 else math.nan  # noqa: E731
        rows.append({"class": name, "pixels": int(tp + fn), "iou": ratio(tp, tp + fp + fn),
                     "precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn)})
    return rows


# --- checkpoints ------------------------------------------------------------------------------


def _check_resumable(path: Path, expected: Mapping[str, str]) -> None:
    meta = checkpoints.read_metadata(path)
    saved, now = json.loads(meta.get("train_config", "{}")), json.loads(expected["train_config"])
    problems = [k for k in ("segmenter_config", "data") if meta.get(k) != expected[k]]
    problems += [f"training.segmenter.{k}" for k in sorted(set(saved) | set(now))
                 if k not in SegmenterTrainConfig.RESUMABLE_CHANGES and saved.get(k) != now.get(k)]
    if problems:
        raise ValueError(f"cannot resume from {path}: {', '.join(problems)} differ from this run; "
                         f"restore the original config/data or delete {path.parent} to start afresh")


# --- training ---------------------------------------------------------------------------------


def train_segmenter(train: Mapping[str, np.ndarray], val: Mapping[str, np.ndarray] | None,
                    model_cfg: SegmenterConfig | Mapping[str, Any], train_cfg: SegmenterTrainConfig | Mapping[str, Any],
                    workdir: str | Path, log_metric: Callable[[str, float, int], None] | None = None,
                    progress: bool = True, device: torch.device | str = "cpu") -> tuple[Path, list[dict]]:
    """Train on `train` frames (rgb, depth, semantic arrays), score on `val` frames (None: no
    scores; the pipeline scores in a stage of its own, `segmenter_scores`); returns the
    final checkpoint (`workdir/segmenter.safetensors`, `load_segmenter` reads it) and the val
    scores (`segmentation_scores` rows). Resumes from the latest checkpoint in `workdir`."""
    from tqdm.auto import tqdm

    cfg = to_dataclass(SegmenterTrainConfig, train_cfg)
    mcfg = to_dataclass(SegmenterConfig, model_cfg)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    log = log_metric or (lambda name, value, step: None)
    device = resolve_device(device)  # the run's `device` key (navllm.devices)
    n = len(train["rgb"])
    targets = sensor_to_class(train["semantic"])[..., 0]  # (N, H, W) class indices
    weights = class_weights(train["semantic"]) if cfg.class_weighting else torch.ones(NUM_CLASSES)
    meta = {"segmenter_config": json.dumps(mcfg.to_dict(), sort_keys=True),
            "train_config": json.dumps(cfg.to_dict(), sort_keys=True),
            "data": f"{n} frames, {int(np.asarray(train['rgb'][:, ::4, ::4], np.int64).sum())}"}

    torch.manual_seed(cfg.seed)
    model = Segmenter(mcfg).to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    resume = checkpoints.latest_checkpoint(workdir)
    if resume is not None:
        _check_resumable(resume, meta)
        saved = checkpoints.load_checkpoint(resume, optimizer)
        model.load_state_dict(saved.tensors, strict=True)
        start = saved.step
        print(f"train_segmenter: resuming from {resume.name} (step {start}/{cfg.steps})", flush=True)

    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc="segmenter", disable=not progress)
    tic = time.perf_counter()
    for step in bar:
        rng = np.random.default_rng([cfg.seed, step])  # the batch depends on (seed, step) alone
        idx = np.sort(rng.choice(n, size=min(cfg.batch_size, n), replace=False))
        x = model.inputs({k: train[k][idx] for k in mcfg.obs_keys})
        y = targets[idx].to(device)
        if cfg.flip:
            flip = torch.as_tensor(rng.random(len(idx)) < 0.5, device=device)
            x = torch.where(flip[:, None, None, None], x.flip(-1), x)
            y = torch.where(flip[:, None, None], y.flip(-1), y)
        for group in optimizer.param_groups:
            group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        logits = model(x)
        loss = F.cross_entropy(logits, y, weight=weights.to(device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            accuracy = (logits.argmax(1) == y).float().mean().item()
            log("segmenter/train_loss", loss.item(), done)
            log("segmenter/train_pixel_accuracy", accuracy, done)
            bar.set_postfix(loss=f"{loss.item():.3f}", acc=f"{accuracy:.3f}")
        if done % cfg.checkpoint_every == 0 and done < cfg.steps:
            tensors = {k: v.detach().cpu() for k, v in model.state_dict().items()}
            checkpoints.save_checkpoint(workdir, done, tensors, optimizer, meta, keep=1)
    bar.close()
    if cfg.steps > start:
        log("segmenter/seconds_per_step", (time.perf_counter() - tic) / (cfg.steps - start), cfg.steps)

    model.eval()
    scores = segmentation_scores(model.predict(val).cpu().numpy(), val["semantic"]) if val is not None else []
    extra = {"train_config": meta["train_config"]}
    if val is not None:
        extra["val_scores"] = json.dumps(scores)
    final = save_segmenter(workdir / SEGMENTER_FILE, model.cpu(), extra_metadata=extra)
    checkpoints.remove_checkpoints(workdir)
    return final, scores
