"""Fine-tuning NavLLM on demonstrations (paper Sec. 3.3), CleanRL style.

Each example is one demonstration step: the frozen observation encoder's 32 query features
of the frame, the frozen history collector's GRU features and action distribution P_SOTA
at that step (teacher-forced on the demonstration), the demonstrated action and the
collision mask. The target is

    P = renorm(zero_colliding(w * P_SOTA + (1 - w) * P_gt))        (navllm.models.targets)

written as the paper's sentence; the direct-action variants (`model.output=action`) learn an
action phrase, by default the demonstrated action after the collision check
(`model.direct_target=demo`, navllm.models.targets.direct_targets; `mix_argmax`: the argmax of
P). Only the projections train in the paper's regime (`llm.trainable=projections`).

Before training, the share of training targets the collision check changed is logged as
`collision_check_changed` (the answer the model is taught differs from the unchecked one:
another printed distribution, or another action); 0 when `collision_check` is off.

Features are computed once per demonstration subset (`collect_examples`) and shared by every
variant and sweep trial; only the targets depend on the mixing weight and collision check.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
from omegaconf import MISSING
from safetensors.torch import load_file, save_file
import torch
from tqdm import tqdm

from navllm.config_values import to_dataclass
from navllm.models.answers import format_distribution
from navllm.models.targets import check_mix_weight, direct_targets, mix_targets
from navllm.sim.actions import STOP
from navllm import checkpoints

log = logging.getLogger(__name__)


SAMPLINGS = ("uniform", "inflection")


@dataclass
class FinetuneConfig:
    """The schema of conf/training/finetune.yaml (cfg.training.finetune), which holds the values."""

    episodes: int = MISSING       # demonstrations whose steps form the training set
    iterations: int = MISSING     # the paper: 80k iterations ...
    batch_size: int = MISSING     # ... of 6 observation-action pairs
    lr: float = MISSING           # AdamW, linear warm-up then linear decay to 0
    warmup: int = MISSING
    weight_decay: float = MISSING
    max_grad_norm: float = MISSING
    checkpoint_every: int = MISSING
    log_every: int = MISSING
    seed: int = MISSING
    # How a minibatch draws its pairs: `uniform` (the paper: every pair alike) or `inflection`
    # (the collector's own BC weighting, PIRLNav's: a step whose action differs from the
    # previous one, every STOP among them, is drawn 1 / inflection-rate times as often)
    sampling: str = MISSING

    def __post_init__(self) -> None:
        if self.sampling not in SAMPLINGS:
            raise ValueError(f"training.finetune.sampling={self.sampling!r}; expected one of {SAMPLINGS} "
                             "(uniform: the paper's; inflection: PIRLNav's inflection weighting)")
        for key in ("episodes", "iterations", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"training.finetune.{key}={getattr(self, key)}: must be a positive integer; "
                                 f"set training.finetune.{key}=1 or more")
        if self.warmup < 0:
            raise ValueError(f"training.finetune.warmup={self.warmup}: must be >= 0 (0: no warm-up)")
        for key in ("lr", "max_grad_norm"):
            if not getattr(self, key) > 0:
                raise ValueError(f"training.finetune.{key}={getattr(self, key)}: must be > 0")


# --- examples ------------------------------------------------------------------------


EXAMPLE_KEYS = ("goal", "obs_features", "history_features", "p_sota", "actions", "collision_mask",
                "gps", "compass", "prev_actions", "episode_index", "step_index", "train_mask")


@torch.no_grad()
def collect_examples(episodes: Sequence[Mapping[str, np.ndarray]], il_policy, obs_encoder,
                     progress: bool = True) -> dict[str, torch.Tensor]:
    """Per-step features of replayed demonstrations (`navllm.demos.replay` output)."""
    il_policy.eval()
    parts: dict[str, list] = {k: [] for k in EXAMPLE_KEYS}
    for e_idx, ep in enumerate(tqdm(episodes, desc="features", disable=not progress, unit="ep")):
        T = len(ep["actions"])
        obs = {k: torch.as_tensor(np.asarray(ep[k]))[:, None] for k in il_policy.obs_keys if k != "objectgoal"}
        obs["objectgoal"] = torch.as_tensor(np.asarray(ep["objectgoal"]).reshape(T, 1, 1))
        prev = torch.as_tensor(np.asarray(ep["prev_actions"]).reshape(T, 1))
        start = torch.zeros(T, 1, dtype=torch.bool)
        start[0] = True
        out = il_policy(obs, prev, None, start)
        parts["history_features"].append(out.features[:, 0].float().cpu())  # examples live on the CPU
        parts["p_sota"].append(torch.softmax(out.logits[:, 0].float(), dim=-1).cpu())
        parts["obs_features"].append(obs_encoder.encode(np.asarray(ep["rgb"])).half().cpu())
        parts["goal"].append(torch.as_tensor(np.asarray(ep["objectgoal"]).reshape(T)).long())
        parts["actions"].append(torch.as_tensor(np.asarray(ep["actions"])).long())
        parts["collision_mask"].append(torch.as_tensor(np.asarray(ep["collision_mask"])).bool())
        parts["gps"].append(torch.as_tensor(np.asarray(ep["gps"])).float())
        parts["compass"].append(torch.as_tensor(np.asarray(ep["compass"])).float().reshape(T, 1))
        parts["prev_actions"].append(prev[:, 0].long())
        parts["episode_index"].append(torch.full((T,), e_idx, dtype=torch.long))
        parts["step_index"].append(torch.arange(T))
        # False on the demonstrator's perturbation steps: kept (the consecutive_obs window reads
        # them) but never drawn as a training example, as they have BC weight 0 for IL
        parts["train_mask"].append(torch.as_tensor(np.asarray(ep.get("train_mask", np.ones(T))) > 0))
    return {k: torch.cat(v) for k, v in parts.items()}


def save_examples(path: str | Path, examples: dict[str, torch.Tensor]) -> None:
    tmp = Path(str(path) + ".tmp")
    save_file({k: v.contiguous() for k, v in examples.items()}, str(tmp))
    tmp.replace(path)


def load_examples(path: str | Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))


def make_batch(ex: dict[str, torch.Tensor], idx: torch.Tensor, history: str, window: int,
               mix_weight: float, collision_check: bool, output: str = "distribution",
               direct_target: str = "demo") -> dict:
    """The NavLLM batch (see navllm.models.navllm_model) for example indices `idx`."""
    args = (ex["p_sota"][idx].double().numpy(), ex["actions"][idx].numpy(), ex["collision_mask"][idx].numpy(),
            mix_weight, collision_check)
    batch = {"goal": ex["goal"][idx], "obs_features": ex["obs_features"][idx].float(),
             "target_probs": torch.as_tensor(mix_targets(*args))}
    if output == "action":
        batch["target_action"] = torch.as_tensor(direct_targets(*args, mode=direct_target))
    if history == "collector":
        batch["history_features"] = ex["history_features"][idx]
        batch["suggested_probs"] = ex["p_sota"][idx].double()
    elif history == "consecutive_obs":
        offsets = torch.arange(-window + 1, 1)                        # (W,)
        w_idx = (idx[:, None] + offsets[None]).clamp(min=0)           # (B, W)
        mask = ex["step_index"][idx][:, None] + offsets[None] >= 0    # inside this episode
        batch.update(window_features=ex["obs_features"][w_idx].float(), window_gps=ex["gps"][w_idx],
                     window_compass=ex["compass"][w_idx], window_prev_action=ex["prev_actions"][w_idx],
                     window_mask=mask)
    return batch


def collision_check_changed(ex: dict[str, torch.Tensor], idx: torch.Tensor, mix_weight: float,
                            collision_check: bool, output: str, direct_target: str) -> float:
    """Share of the targets at `idx` that the collision check changed (what the model is taught:
    the printed distribution, or the action); 0 with the check off."""
    if not collision_check or len(idx) == 0:
        return 0.0
    args = (ex["p_sota"][idx].double().numpy(), ex["actions"][idx].numpy(), ex["collision_mask"][idx].numpy(),
            mix_weight)
    if output == "action":
        changed = direct_targets(*args, True, direct_target) != direct_targets(*args, False, direct_target)
    else:
        checked, unchecked = mix_targets(*args, True), mix_targets(*args, False)
        changed = np.array([format_distribution(a) != format_distribution(b) for a, b in zip(checked, unchecked)])
    return float(np.mean(changed))


# --- training ------------------------------------------------------------------------


FINAL = "navllm_trainable.safetensors"  # what finetune writes into its workdir


def draw_weights(examples: dict[str, torch.Tensor], pool: torch.Tensor, sampling: str) -> torch.Tensor | None:
    """Per-pool-entry draw weights (None: uniform). `inflection`: w = c at a step whose action
    differs from the step before it in its episode, else 1, c = 1 / the pool's inflection rate
    (as navllm.training.il weights the collector's BC loss)."""
    if sampling == "uniform":
        return None
    prev = examples["prev_actions"][pool]  # 0 at an episode start, else the previous action + 1
    inflection = (prev > 0) & (prev - 1 != examples["actions"][pool])
    if not inflection.any():
        return None
    coef = len(pool) / float(inflection.sum())
    return torch.where(inflection, coef, 1.0).double()


def _lr_at(step: int, cfg: FinetuneConfig) -> float:
    warm = min(1.0, (step + 1) / max(1, cfg.warmup))
    decay = max(0.0, 1.0 - step / max(1, cfg.iterations))
    return cfg.lr * warm * decay


def finetune(model, examples: dict[str, torch.Tensor], ft_cfg: Mapping, model_cfg: Mapping,
             workdir: str | Path, log_metric: Callable[[str, float, int], None] | None = None,
             progress: bool = True) -> Path:
    """Train `model.trainable_parameters()`; returns `workdir/FINAL` (the trainable tensors).
    Resumes from the latest checkpoint in `workdir`, which is deleted once FINAL is written.

    Minibatch t is drawn from (seed, t) alone and the checkpoint holds the state of the
    model's RNG (it draws each training prompt's paraphrase), so a resumed run matches an
    uninterrupted one.
    """
    cfg = to_dataclass(FinetuneConfig, ft_cfg)
    workdir = Path(workdir)
    final = workdir / FINAL
    if final.exists():
        return final
    log_metric = log_metric or (lambda *a: None)
    w = check_mix_weight(model_cfg["mix_weight"])
    collision_check = bool(model_cfg["collision_check"])
    output, direct_target = model.output, str(model_cfg.get("direct_target", "demo"))
    history, window = model.history, model.window
    params = model.trainable_parameters()
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

    start = 0
    resume = checkpoints.latest_checkpoint(workdir)
    if resume is not None:
        saved = checkpoints.load_checkpoint(resume, optimizer)
        model.load_trainable(saved.tensors)
        model.rng.bit_generator.state = json.loads(saved.metadata["paraphrase_rng"])
        start = saved.step
        log.info("finetune: resuming at iteration %d", start)

    # the steps that are targets (perturbation steps are not; examples without a mask: all)
    pool = torch.nonzero(examples["train_mask"]).squeeze(1) if "train_mask" in examples \
        else torch.arange(len(examples["actions"]))
    if len(pool) == 0:
        raise ValueError("finetune: no example is a training target (every train_mask is 0); "
                         "check demos.perturbation (train_on_perturbations or lower prob)")
    weights = draw_weights(examples, pool, cfg.sampling)
    if weights is not None:
        stops = examples["actions"][pool] == STOP
        log.info("finetune: %s sampling draws STOP steps %.4f of the time (uniform: %.4f)", cfg.sampling,
                 float(weights[stops].sum() / weights.sum()), float(stops.float().mean()))
    changed = collision_check_changed(examples, pool, w, collision_check, output, direct_target)
    log_metric("collision_check_changed", changed, 0)
    log.info("finetune: the collision check changed %.4f of %d training targets", changed, len(pool))
    model.train()
    bar = tqdm(range(start, cfg.iterations), desc="finetune", disable=not progress, unit="it",
               initial=start, total=cfg.iterations)
    running = None
    for step in bar:
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        idx = pool[torch.randint(len(pool), (cfg.batch_size,), generator=g) if weights is None else
                   torch.multinomial(weights, cfg.batch_size, replacement=True, generator=g)]
        batch = make_batch(examples, idx, history, window, w, collision_check, output, direct_target)
        for group in optimizer.param_groups:
            group["lr"] = _lr_at(step, cfg)
        loss = model(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        optimizer.step()
        running = loss.item() if running is None else 0.95 * running + 0.05 * loss.item()
        if step % cfg.log_every == 0 or step == cfg.iterations - 1:
            log_metric("finetune/loss", loss.item(), step)
            log_metric("finetune/loss_smoothed", running, step)
            log_metric("finetune/grad_norm", float(grad_norm), step)
            log_metric("finetune/lr", _lr_at(step, cfg), step)
            bar.set_postfix(loss=f"{running:.3f}")
        if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.iterations:
            checkpoints.save_checkpoint(workdir, step + 1, model.trainable_state_dict(), optimizer,
                                        {"paraphrase_rng": json.dumps(model.rng.bit_generator.state)})
    model.eval()
    checkpoints.save_weights(final, model.trainable_state_dict())
    checkpoints.remove_checkpoints(workdir)
    return final
