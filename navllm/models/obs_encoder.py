"""The observation encoder: a ViT + Q-Former (BLIP-2's design) turning the current RGB frame
into 32 query features (B, 32, Dq). It is frozen during fine-tuning (paper Sec. 3.2.2).

Two sources (`obs_encoder.name`):

- `sim_pretrained` (embedded default): transformers' Blip2VisionModel + Blip2QFormerModel at
  small sizes (conf/models/obs_encoder/sim_pretrained.yaml), pretrained by `pretrain_obs_encoder` on
  simulator frames with what the simulator knows: which categories are in view (from the
  semantic image), where (a coarse grid x grid map of category presence) and how far (the
  mean depth of each grid cell). The pretraining heads read the flattened 32 query outputs,
  so the query features themselves carry the information the LLM's linear projection needs.
- `blip2` (`obs_encoder.path=DIR`): a real BLIP-2 checkpoint's vision tower, query tokens and
  Q-Former, loaded with `Blip2Model.from_pretrained(DIR)` (its language model is dropped).

Both give an `ObsEncoder`; `save_obs_encoder` / `load_obs_encoder` store one as
config.json + model.safetensors.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import MISSING
from torch import nn

from navllm import checkpoints
from navllm.models.onednn_linear import route_linears

OBS_ENCODER_DIR = "obs_encoder"  # what pretrain_obs_encoder writes into its workdir
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)  # BLIP-2's image normalisation
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
N_SEM = 7  # semantic classes supervised: goals 0..5 and OTHER (6); background is not a class


# --- schemas: cfg.obs_encoder's types; conf/models/obs_encoder/<name>.yaml holds the values ---


@dataclass
class Blip2EncoderConfig:
    """conf/models/obs_encoder/blip2.yaml (navllm.validate checks obs_encoder.path). Its stored
    node takes extra keys (navllm.config): a profile sizes sim_pretrained's `pretrain`, which a
    BLIP-2 checkpoint ignores, so `profile=small models/obs_encoder=blip2` still composes."""

    KEY = "obs_encoder"

    name: str = MISSING
    path: Optional[str] = MISSING


@dataclass
class EncoderSizeConfig:
    hidden_size: int = MISSING
    intermediate_size: int = MISSING
    num_layers: int = MISSING
    num_heads: int = MISSING


@dataclass
class QFormerSizeConfig(EncoderSizeConfig):
    cross_attention_frequency: int = MISSING


@dataclass
class EncoderPretrainConfig:
    episodes: int = MISSING
    seed: int = MISSING
    steps: int = MISSING
    batch_size: int = MISSING
    lr: float = MISSING
    weight_decay: float = MISSING
    grid: int = MISSING
    depth_weight: float = MISSING
    val_fraction: float = MISSING
    checkpoint_every: int = MISSING
    log_every: int = MISSING

    def __post_init__(self) -> None:
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"obs_encoder.pretrain.val_fraction={self.val_fraction}: must be in [0, 1)")
        for key in ("steps", "batch_size", "grid", "checkpoint_every", "log_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"obs_encoder.pretrain.{key}={getattr(self, key)}: must be >= 1")


@dataclass
class SimEncoderConfig:
    """conf/models/obs_encoder/sim_pretrained.yaml: the encoder the obs_encoder stage pretrains."""

    KEY = "obs_encoder"

    name: str = MISSING
    path: Optional[str] = MISSING
    image_size: int = MISSING
    patch_size: int = MISSING
    num_query_tokens: int = MISSING
    vision: EncoderSizeConfig = MISSING
    qformer: QFormerSizeConfig = MISSING
    pretrain: EncoderPretrainConfig = MISSING


def _get(cfg, key, default=None):
    value = cfg.get(key, default) if hasattr(cfg, "get") else getattr(cfg, key, default)
    return default if value is None else value


class ObsEncoder(nn.Module):
    """rgb uint8 (B, H, W, 3) -> query features (B, num_queries, dim)."""

    def __init__(self, vision, qformer, query_tokens: torch.Tensor, image_size: int,
                 mean=CLIP_MEAN, std=CLIP_STD):
        super().__init__()
        self.vision, self.qformer = vision, qformer
        self.query_tokens = nn.Parameter(query_tokens.detach().clone().float())
        self.image_size = int(image_size)
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        route_linears(self)

    @property
    def num_queries(self) -> int:
        return self.query_tokens.shape[1]

    @property
    def dim(self) -> int:
        return self.query_tokens.shape[2]

    def preprocess(self, rgb) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(rgb) if not torch.is_tensor(rgb) else rgb)
        x = x.to(self.query_tokens.device).float().div(255.0).permute(0, 3, 1, 2)
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        return (x - self.mean) / self.std

    def forward(self, rgb) -> torch.Tensor:
        pixels = self.preprocess(rgb).to(next(self.vision.parameters()).dtype)
        image = self.vision(pixel_values=pixels).last_hidden_state
        queries = self.query_tokens.expand(image.shape[0], -1, -1)
        mask = torch.ones(image.shape[:2], dtype=torch.long, device=image.device)
        return self.qformer(query_embeds=queries, encoder_hidden_states=image,
                            encoder_attention_mask=mask).last_hidden_state

    @torch.no_grad()
    def encode(self, rgb, batch_size: int = 64) -> torch.Tensor:
        """Features for many frames (N, H, W, 3), in eval mode, without gradients."""
        was = self.training
        self.eval()
        out = torch.cat([self(rgb[i:i + batch_size]) for i in range(0, len(rgb), batch_size)])
        self.train(was)
        return out

    def freeze(self) -> "ObsEncoder":
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)
        return self


# --------------------------------------------------------------------------- building / io

def _configs(cfg):
    from transformers import Blip2QFormerConfig, Blip2VisionConfig
    v, q = _get(cfg, "vision", {}), _get(cfg, "qformer", {})
    vision = Blip2VisionConfig(
        hidden_size=int(_get(v, "hidden_size", 128)), intermediate_size=int(_get(v, "intermediate_size", 256)),
        num_hidden_layers=int(_get(v, "num_layers", 3)), num_attention_heads=int(_get(v, "num_heads", 4)),
        image_size=int(_get(cfg, "image_size", 64)), patch_size=int(_get(cfg, "patch_size", 8)),
        attention_dropout=0.0, qkv_bias=True)
    qformer = Blip2QFormerConfig(
        hidden_size=int(_get(q, "hidden_size", 128)), intermediate_size=int(_get(q, "intermediate_size", 256)),
        num_hidden_layers=int(_get(q, "num_layers", 2)), num_attention_heads=int(_get(q, "num_heads", 4)),
        cross_attention_frequency=int(_get(q, "cross_attention_frequency", 1)),
        encoder_hidden_size=vision.hidden_size, hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0)
    return vision, qformer


def build_sim_encoder(cfg, seed: int = 0) -> ObsEncoder:
    """A randomly initialised (seeded) sim_pretrained-shaped encoder."""
    from transformers import Blip2QFormerModel, Blip2VisionModel
    vision_cfg, qformer_cfg = _configs(cfg)
    torch.manual_seed(seed)
    vision, qformer = Blip2VisionModel(vision_cfg), Blip2QFormerModel(qformer_cfg)
    queries = torch.randn(1, int(_get(cfg, "num_query_tokens", 32)), qformer_cfg.hidden_size) * 0.02
    return ObsEncoder(vision, qformer, queries, vision_cfg.image_size)


def load_blip2(path) -> ObsEncoder:
    """Vision tower + query tokens + Q-Former of a BLIP-2 checkpoint (Blip2Model.from_pretrained)."""
    from transformers import Blip2Model
    path = Path(path).expanduser() if path is not None else None
    if path is None or not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"obs_encoder.path={str(path) if path else None!r} is not a BLIP-2 checkpoint directory "
            "(no config.json). Set obs_encoder.path=DIR to a local BLIP-2 model saved with save_pretrained "
            "(e.g. Salesforce/blip2-opt-2.7b), or use models/obs_encoder=sim_pretrained.")
    # safetensors only (a .bin checkpoint would be unpickled) and never a hub download
    try:
        model = Blip2Model.from_pretrained(path, dtype=torch.float32, use_safetensors=True, local_files_only=True)
    except OSError as error:
        raise ValueError(f"obs_encoder.path={str(path)!r}: no safetensors weights could be loaded ({error}). "
                         "navllm loads safetensors only, never pickled .bin weights: convert the checkpoint "
                         "(save_pretrained(DIR, safe_serialization=True)) and point obs_encoder.path at it") from None
    mean, std = CLIP_MEAN, CLIP_STD
    pre = path / "preprocessor_config.json"
    if pre.is_file():
        spec = json.loads(pre.read_text())
        mean, std = spec.get("image_mean", mean), spec.get("image_std", std)
    enc = ObsEncoder(model.vision_model, model.qformer, model.query_tokens.data,
                     model.config.vision_config.image_size, mean, std)
    del model.language_model
    return enc


def save_obs_encoder(enc: ObsEncoder, out_dir) -> Path:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"vision_config": enc.vision.config.to_dict(), "qformer_config": enc.qformer.config.to_dict(),
            "image_size": enc.image_size, "mean": enc.mean.flatten().tolist(), "std": enc.std.flatten().tolist()}
    (out_dir / "config.json").write_text(json.dumps(meta, indent=1))
    checkpoints.save_weights(out_dir / "model.safetensors", enc.state_dict())
    return out_dir


def load_obs_encoder(path) -> ObsEncoder:
    from transformers import Blip2QFormerConfig, Blip2QFormerModel, Blip2VisionConfig, Blip2VisionModel
    path = Path(path)
    if not (path / "model.safetensors").is_file():
        raise FileNotFoundError(f"no observation encoder at {str(path)!r} (expected config.json + "
                                "model.safetensors written by save_obs_encoder / pretrain_obs_encoder)")
    meta = json.loads((path / "config.json").read_text())
    vision = Blip2VisionModel(Blip2VisionConfig(**meta["vision_config"]))
    qformer = Blip2QFormerModel(Blip2QFormerConfig(**meta["qformer_config"]))
    state = checkpoints.load_weights(path / "model.safetensors")
    enc = ObsEncoder(vision, qformer, state["query_tokens"], meta["image_size"], meta["mean"], meta["std"])
    enc.load_state_dict(state)
    return enc


def build_obs_encoder(cfg, checkpoint=None) -> ObsEncoder:
    """The configured encoder, frozen: `blip2` from obs_encoder.path, `sim_pretrained` from the
    pretrained checkpoint directory (the obs_encoder stage's output; obs_encoder.path if set)."""
    name = _get(cfg, "name", "sim_pretrained")
    if name == "blip2":
        return load_blip2(_get(cfg, "path")).freeze()
    if name != "sim_pretrained":
        raise ValueError(f"unknown obs_encoder.name {name!r}; expected sim_pretrained or blip2")
    checkpoint = checkpoint or _get(cfg, "path")
    if checkpoint is None:
        raise ValueError("models/obs_encoder=sim_pretrained needs its pretrained checkpoint: run the obs_encoder "
                         "stage (pretrain_obs_encoder) and pass its directory, or set obs_encoder.path")
    return load_obs_encoder(checkpoint).freeze()


# --------------------------------------------------------------------------- pretraining

class PretrainHeads(nn.Module):
    """Reads the flattened query features: presence (7), grid presence (G*G*7), grid depth (G*G)."""

    def __init__(self, num_queries: int, dim: int, grid: int):
        super().__init__()
        self.grid = grid
        self.norm = nn.LayerNorm(num_queries * dim)
        self.presence = nn.Linear(num_queries * dim, N_SEM)
        self.cells = nn.Linear(num_queries * dim, grid * grid * N_SEM)
        self.depth = nn.Linear(num_queries * dim, grid * grid)
        route_linears(self)

    def forward(self, feats):
        h = self.norm(feats.flatten(1))
        return self.presence(h), self.cells(h), self.depth(h)


def pretrain_targets(semantic, depth, grid: int, min_fraction: float = 0.02):
    """(presence (N, 7), grid presence (N, G*G*7), grid depth (N, G*G)) float32 tensors."""
    sem = torch.as_tensor(np.asarray(semantic)).long()[..., 0]          # (N, H, W)
    dep = torch.as_tensor(np.asarray(depth, dtype=np.float32))[..., 0]  # (N, H, W)
    onehot = F.one_hot(sem.clamp(min=-1) + 1, N_SEM + 1)[..., 1:].permute(0, 3, 1, 2).float()  # (N,7,H,W)
    presence = (onehot.flatten(2).sum(-1) > 0).float()
    frac = F.adaptive_avg_pool2d(onehot, grid)                            # (N, 7, G, G)
    cells = (frac >= min_fraction).float().permute(0, 2, 3, 1).flatten(1)
    cell_depth = F.adaptive_avg_pool2d(dep[:, None], grid).flatten(1)
    return presence, cells, cell_depth


def _save_training_state(workdir: Path, step: int, enc, heads, opt) -> Path:
    tensors = {f"enc.{k}": v for k, v in enc.state_dict().items()}
    tensors.update({f"heads.{k}": v for k, v in heads.state_dict().items()})
    return checkpoints.save_checkpoint(workdir, step, tensors, opt)


def _restore_training_state(path: Path, enc, heads, opt) -> int:
    """Load `_save_training_state`'s checkpoint in place; returns its step."""
    saved = checkpoints.load_checkpoint(path, opt)
    enc.load_state_dict({k[len("enc."):]: v for k, v in saved.tensors.items() if k.startswith("enc.")})
    heads.load_state_dict({k[len("heads."):]: v for k, v in saved.tensors.items() if k.startswith("heads.")})
    return saved.step


def pretrain_obs_encoder(frames, semantic, depth, cfg, workdir, log_metric=None, device="cpu") -> Path:
    """Pretrain the sim_pretrained encoder on frames (N, H, W, 3) uint8 with their semantic
    (N, H, W, 1) int8 and depth (N, H, W, 1) in [0, 1]; returns the encoder directory
    (workdir/OBS_ENCODER_DIR). Resumes from the latest checkpoint in workdir; deterministic by
    obs_encoder.pretrain.seed (minibatch t is drawn from seed and t alone, so a resumed run
    matches an uninterrupted one). `log_metric(name, value, step)` receives loss and metrics
    (train and, on a held-out fraction, val)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    final = workdir / OBS_ENCODER_DIR
    if (final / "model.safetensors").is_file():
        return final
    pre = _get(cfg, "pretrain", {})
    seed, steps = int(_get(pre, "seed", 0)), int(_get(pre, "steps", 1000))
    bs, grid = int(_get(pre, "batch_size", 32)), int(_get(pre, "grid", 4))
    every, log_every = int(_get(pre, "checkpoint_every", 200)), int(_get(pre, "log_every", 50))
    depth_w = float(_get(pre, "depth_weight", 1.0))
    log_metric = log_metric or (lambda name, value, step: None)
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 (N, H, W, 3), got {frames.dtype} {frames.shape}")
    device = torch.device(device)
    presence, cells, cell_depth = (t.to(device) for t in pretrain_targets(semantic, depth, grid))
    n = len(frames)
    n_val = int(round(n * float(_get(pre, "val_fraction", 0.1)))) if n >= 10 else 0
    perm = np.random.default_rng(seed).permutation(n)
    val_idx, train_idx = perm[:n_val], perm[n_val:]

    enc = build_sim_encoder(cfg, seed)
    heads = PretrainHeads(enc.num_queries, enc.dim, grid)
    enc.to(device), heads.to(device)  # minibatches are drawn on the CPU (seeded), frames moved by enc
    params = list(enc.parameters()) + list(heads.parameters())
    lr = float(_get(pre, "lr", 3e-4))
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=float(_get(pre, "weight_decay", 0.01)))
    resume = checkpoints.latest_checkpoint(workdir)
    start = _restore_training_state(resume, enc, heads, opt) if resume is not None else 0

    def losses(idx):
        pl, cl, dl = heads(enc(frames[idx]))
        i = torch.as_tensor(idx, device=device)
        l_p = F.binary_cross_entropy_with_logits(pl, presence[i])
        l_c = F.binary_cross_entropy_with_logits(cl, cells[i])
        l_d = F.l1_loss(dl, cell_depth[i])
        return l_p + l_c + depth_w * l_d, {"presence_bce": l_p.item(), "grid_bce": l_c.item(), "depth_l1": l_d.item(),
                                           "presence_acc": ((pl > 0).float() == presence[i]).float().mean().item()}

    enc.train(), heads.train()
    for step in range(start, steps):
        g = torch.Generator().manual_seed(seed * 1_000_003 + step)
        idx = train_idx[torch.randint(len(train_idx), (min(bs, len(train_idx)),), generator=g).numpy()]
        for group in opt.param_groups:  # warmup then cosine
            group["lr"] = lr * min(1.0, (step + 1) / 50) * 0.5 * (1 + np.cos(np.pi * step / steps))
        loss, parts = losses(idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if step % log_every == 0 or step == steps - 1:
            log_metric("obs_encoder/loss", loss.item(), step)
            for k, v in parts.items():
                log_metric(f"obs_encoder/{k}", v, step)
            if n_val:
                with torch.no_grad():
                    enc.eval(), heads.eval()
                    vloss, vparts = losses(val_idx[:256])
                    enc.train(), heads.train()
                log_metric("obs_encoder/val_loss", vloss.item(), step)
                for k, v in vparts.items():
                    log_metric(f"obs_encoder/val_{k}", v, step)
        if (step + 1) % every == 0 and step + 1 < steps:
            _save_training_state(workdir, step + 1, enc, heads, opt)
    enc.eval().cpu()
    tmp = workdir / (OBS_ENCODER_DIR + ".partial")
    save_obs_encoder(enc, tmp)
    os.replace(tmp, final)
    return final
