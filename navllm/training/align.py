"""MiniGPT-4's first stage in the small: align the observation projection with the LLM frozen.

MiniGPT-4 (which the paper builds on) first trains only the linear layer that maps the
Q-Former's 32 query features into the LLM's embedding space, by captioning images with the LLM
frozen; only then does anything learn the task. Here the images are frames of the TRAIN
split's homes (replayed demonstrations) and the captions come from what the simulator knows
about each frame:

    "There is a bed in the bedroom. There is a chair in the bedroom. There is other furniture in the bedroom."

(the room the agent stands in, from its pose and the home's room bounds; the goal categories
and other furniture covering at least `min_share` of the frame's semantic image). The loss is
the LLM's cross-entropy on the caption tokens only (`align/caption_loss`), with the prompt

    <Img><ImageHere></Img> Describe what you see.

The result, `obs_proj.weight` / `obs_proj.bias` in ALIGNED_PROJECTION, is what NavLLM's
`obs_proj` starts from: `no_ft` runs it zero-shot and every fine-tuned variant starts from it.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from omegaconf import MISSING
import torch
from torch import nn
from tqdm import tqdm

from navllm import checkpoints
from navllm.config_values import to_dataclass
from navllm.models.prompt import encode_text, splice
from navllm.sim.categories import CATEGORIES, OTHER

log = logging.getLogger(__name__)

ALIGNED_PROJECTION = "obs_proj.safetensors"  # what the align stage writes into its workdir
CAPTIONS_FILE = "captions.txt"               # a sample of the captions, for a person to read
ALIGN_PROMPT = "<Img><ImageHere></Img> Describe what you see."


@dataclass
class AlignConfig:
    """The schema of conf/training/align.yaml (cfg.training.align), which holds the values."""

    episodes: int = MISSING       # train demonstrations whose frames are captioned
    frame_stride: int = MISSING   # every n-th frame of a demonstration
    min_share: float = MISSING    # a category is named when it covers this share of the frame
    steps: int = MISSING          # AdamW steps on the projection (the LLM and encoder stay frozen)
    batch_size: int = MISSING
    lr: float = MISSING           # linear warm-up, then linear decay to 0
    warmup: int = MISSING
    checkpoint_every: int = MISSING
    log_every: int = MISSING
    seed: int = MISSING

    def __post_init__(self) -> None:
        for key in ("episodes", "frame_stride", "steps", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"training.align.{key}={getattr(self, key)}: must be a positive integer; "
                                 f"set training.align.{key}=1 or more")
        if not 0.0 < self.min_share < 1.0:
            raise ValueError(f"training.align.min_share={self.min_share}: must be in (0, 1) "
                             "(the share of the frame a category must cover to be named)")
        if self.warmup < 0 or not self.lr > 0:
            raise ValueError(f"training.align: need warmup >= 0 and lr > 0, got warmup={self.warmup}, "
                             f"lr={self.lr}")


# --- captions ------------------------------------------------------------------------


def room_at(home, xy) -> str | None:
    """The kind of the room whose interior holds xy ("living room"), None in a doorway."""
    for room in home.rooms:
        x0, y0, x1, y1 = room.bounds
        if x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1:
            return room.kind.replace("_", " ")
    return None


def visible_names(semantic: np.ndarray, min_share: float) -> list[str]:
    """Names of the categories covering at least `min_share` of the semantic image, largest first."""
    ids, counts = np.unique(np.asarray(semantic).reshape(-1), return_counts=True)
    share = counts / counts.sum()
    keep = [(s, int(i)) for i, s in zip(ids, share) if s >= min_share and 0 <= i <= OTHER]
    names = []
    for _, i in sorted(keep, key=lambda t: (-t[0], t[1])):
        names.append("other furniture" if i == OTHER else "a " + CATEGORIES[i].replace("_", " "))
    return names


def caption(room: str | None, names: list[str]) -> str:
    """In the pretraining corpus's own sentence form ("There is a bed in the bedroom."), so the
    frozen LLM already knows how the caption goes and the projection has to say what is seen."""
    where = f"the {room}" if room else "a doorway"
    if not names:
        return f"There is nothing in view in {where}."
    return " ".join(f"There is {name} in {where}." for name in names)


def frame_captions(home, poses: np.ndarray, semantic: np.ndarray, min_share: float) -> list[str]:
    """One caption per frame: poses (T, >=2) where the frames were seen, semantic (T, H, W, 1)."""
    return [caption(room_at(home, p[:2]), visible_names(s, min_share)) for p, s in zip(poses, semantic)]


# --- training ------------------------------------------------------------------------


def _lr_at(step: int, cfg: AlignConfig) -> float:
    return cfg.lr * min(1.0, (step + 1) / max(1, cfg.warmup)) * max(0.0, 1.0 - step / cfg.steps)


def align_projection(llm, tokenizer, features: torch.Tensor, captions: Sequence[str], align_cfg,
                     workdir: str | Path, log_metric: Callable[[str, float, int], None] | None = None,
                     progress: bool = True) -> tuple[Path, dict]:
    """Train a Linear(features' width -> the LLM's width) to caption `features` (N, 32, Dq) with
    the LLM frozen; returns (workdir/ALIGNED_PROJECTION, metrics). Resumes from its checkpoints."""
    cfg = to_dataclass(AlignConfig, align_cfg)
    workdir = Path(workdir)
    log_metric = log_metric or (lambda *a: None)
    if len(features) != len(captions) or len(captions) == 0:
        raise ValueError(f"align: {len(features)} frames but {len(captions)} captions; need as many, at least one")
    for p in llm.parameters():  # MiniGPT-4's first stage: the LLM stays frozen
        p.requires_grad_(False)
    llm.eval()
    embed = llm.get_input_embeddings()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        proj = nn.Linear(features.shape[-1], embed.weight.shape[1])
    optimizer = torch.optim.AdamW(proj.parameters(), lr=cfg.lr, weight_decay=0.0)
    answers = [encode_text(tokenizer, c) + [tokenizer.eos_token_id] for c in captions]

    start, losses = 0, []
    resume = checkpoints.latest_checkpoint(workdir)
    if resume is not None:
        saved = checkpoints.load_checkpoint(resume, optimizer)
        proj.load_state_dict({k.removeprefix("obs_proj."): v for k, v in saved.tensors.items()})
        start, losses = saved.step, json.loads(saved.metadata["losses"])
        log.info("align: resuming at step %d", start)
    bar = tqdm(range(start, cfg.steps), desc="align", disable=not progress, unit="it", initial=start,
               total=cfg.steps)
    for step in bar:
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        idx = torch.randint(len(captions), (cfg.batch_size,), generator=g)
        soft = {"image": proj(features[idx].float()).to(embed.weight.dtype)}
        sp = splice(tokenizer, embed, [ALIGN_PROMPT] * len(idx), soft, [answers[i] for i in idx.tolist()])
        loss = llm(inputs_embeds=sp.inputs_embeds, attention_mask=sp.llm_mask,
                   position_ids=sp.position_ids, labels=sp.labels).loss
        for group in optimizer.param_groups:
            group["lr"] = _lr_at(step, cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        if step % cfg.log_every == 0 or step == cfg.steps - 1:
            log_metric("align/caption_loss", loss.item(), step)
            bar.set_postfix(loss=f"{loss.item():.3f}")
        if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.steps:
            checkpoints.save_checkpoint(workdir, step + 1, _state(proj), optimizer,
                                        {"losses": json.dumps(losses)})
    out = workdir / ALIGNED_PROJECTION
    checkpoints.save_weights(out, _state(proj))
    checkpoints.remove_checkpoints(workdir)
    tenth = max(1, len(losses) // 10)
    metrics = {"caption_loss_first": float(np.mean(losses[:tenth])),
               "caption_loss_last": float(np.mean(losses[-tenth:])), "frames": len(captions)}
    return out, metrics


def _state(proj: nn.Linear) -> dict[str, torch.Tensor]:
    """The projection under NavLLM's names, so `NavLLM.load_trainable` takes it as it is."""
    return {f"obs_proj.{k}": v.detach().contiguous() for k, v in proj.state_dict().items()}
