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

The budget is counted in epochs over the training pairs (`FinetuneConfig`, `finetune_budget`;
the paper profile keeps the paper's fixed 80k iterations), and every variant fine-tunes under
the same regime. Features are computed once per demonstration subset (`collect_examples`) and
shared by every variant and sweep trial; only the targets depend on the mixing weight and
collision check. The held-out learning curve scores a navllm.training.heldout.HeldOut of the
val homes' demonstrations as it trains.
"""
from __future__ import annotations

import json
import logging
import math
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


SAMPLINGS = ("uniform", "inflection", "stop_oversample")


@dataclass
class FinetuneConfig:
    """The schema of conf/training/finetune.yaml (cfg.training.finetune), which holds the values.

    The budget is stated in one of two ways: `epochs` over the training pairs (every target step
    of the demonstrations used; how many that is, `pairs_per_epoch`, comes from the data and is
    logged), iterations = ceil(epochs * pairs_per_epoch / batch_size), when `iterations` is null;
    or a fixed `iterations` count, as the paper states its budget (80k iterations of 6 pairs),
    which then sets the budget whatever `epochs` says (a quick run: training.finetune.iterations=6)."""

    episodes: int | None = MISSING   # demonstrations whose steps form the training set (null: every train demo)
    epochs: float | None = MISSING   # passes over the training pairs, when iterations is null
    iterations: int | None = MISSING  # a fixed count, which wins over epochs
    batch_size: int = MISSING
    lr: float = MISSING           # AdamW, linear warm-up then linear decay to 0
    warmup: int = MISSING
    weight_decay: float = MISSING
    max_grad_norm: float = MISSING
    checkpoint_every: int = MISSING
    log_every: int = MISSING
    seed: int = MISSING
    # How minibatches draw their pairs: `uniform` (the paper: every pair alike; each epoch is one
    # seeded shuffle, so an epoch draws every pair once), `inflection` (PIRLNav's inflection
    # weighting) or `stop_oversample` (a STOP step drawn `stop_weight` times as often)
    sampling: str = MISSING
    stop_weight: float = MISSING
    # The held-out learning curve (navllm.training.heldout): every `heldout_every` iterations
    # (0: never), `heldout_pairs` steps (null: all) of the VAL homes' demonstrations, teacher-forced
    heldout_every: int = MISSING
    heldout_pairs: int | None = MISSING

    def __post_init__(self) -> None:
        if self.sampling not in SAMPLINGS:
            raise ValueError(f"training.finetune.sampling={self.sampling!r}; expected one of {SAMPLINGS} "
                             "(uniform: the paper's; inflection: PIRLNav's inflection weighting; "
                             "stop_oversample: STOP steps stop_weight times as often)")
        if self.epochs is None and self.iterations is None:
            raise ValueError("training.finetune.epochs and iterations are both null: set a budget (e.g. "
                             "training.finetune.epochs=2, or training.finetune.iterations=800)")
        if self.epochs is not None and not self.epochs > 0:
            raise ValueError(f"training.finetune.epochs={self.epochs}: must be > 0")
        for key in ("episodes", "iterations", "heldout_pairs"):
            if getattr(self, key) is not None and getattr(self, key) < 1:
                raise ValueError(f"training.finetune.{key}={getattr(self, key)}: must be a positive integer "
                                 f"or null")
        for key in ("batch_size", "checkpoint_every", "log_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"training.finetune.{key}={getattr(self, key)}: must be a positive integer; "
                                 f"set training.finetune.{key}=1 or more")
        for key in ("warmup", "heldout_every"):
            if getattr(self, key) < 0:
                raise ValueError(f"training.finetune.{key}={getattr(self, key)}: must be >= 0 (0: none)")
        for key in ("lr", "max_grad_norm", "stop_weight"):
            if not getattr(self, key) > 0:
                raise ValueError(f"training.finetune.{key}={getattr(self, key)}: must be > 0")


@dataclass(frozen=True)
class Budget:
    """What a fine-tuning run draws: `iterations` minibatches of `batch_size` pairs, `epochs`
    passes over the `pairs_per_epoch` training pairs."""
    pairs_per_epoch: int
    epochs: float
    iterations: int
    batch_size: int

    @property
    def draws(self) -> int:
        return self.iterations * self.batch_size


def finetune_budget(cfg: FinetuneConfig, pairs_per_epoch: int) -> Budget:
    if cfg.iterations is not None:
        return Budget(pairs_per_epoch, cfg.iterations * cfg.batch_size / max(pairs_per_epoch, 1), cfg.iterations,
                      cfg.batch_size)
    return Budget(pairs_per_epoch, float(cfg.epochs), math.ceil(cfg.epochs * pairs_per_epoch / cfg.batch_size),
                  cfg.batch_size)


def training_pool(examples: dict[str, torch.Tensor]) -> torch.Tensor:
    """The example indices that are targets (perturbation steps are not; no mask: all)."""
    if "train_mask" not in examples:
        return torch.arange(len(examples["actions"]))
    return torch.nonzero(examples["train_mask"]).squeeze(1)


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
HELDOUT_FILE = "heldout.json"  # ... and, with held-out examples, their final scores and shuffle


def draw_weights(examples: dict[str, torch.Tensor], pool: torch.Tensor, sampling: str,
                 stop_weight: float = 10.0) -> torch.Tensor | None:
    """Per-pool-entry draw weights (None: uniform). `inflection`: w = c at a step whose action
    differs from the step before it in its episode, else 1, c = 1 / the pool's inflection rate
    (as navllm.training.il weights the collector's BC loss). `stop_oversample`: w = stop_weight
    at a STOP step, else 1."""
    if sampling == "uniform":
        return None
    if sampling == "stop_oversample":
        stops = examples["actions"][pool] == STOP
        return torch.where(stops, float(stop_weight), 1.0).double() if stops.any() else None
    prev = examples["prev_actions"][pool]  # 0 at an episode start, else the previous action + 1
    inflection = (prev > 0) & (prev - 1 != examples["actions"][pool])
    if not inflection.any():
        return None
    coef = len(pool) / float(inflection.sum())
    return torch.where(inflection, coef, 1.0).double()


class Draws:
    """Minibatch t's pool entries, a function of (seed, t) alone (a resumed run draws what an
    uninterrupted one would). Uniform: epoch e is one seeded shuffle of the pool and minibatches
    read it in order, so every pair is drawn once per epoch; weighted: independent draws with
    replacement."""

    def __init__(self, pool: torch.Tensor, weights: torch.Tensor | None, batch_size: int, seed: int):
        self.pool, self.weights, self.batch_size, self.seed = pool, weights, batch_size, seed
        self._epochs: dict[int, torch.Tensor] = {}

    def _shuffle(self, epoch: int) -> torch.Tensor:
        if epoch not in self._epochs:
            self._epochs = {epoch: torch.randperm(len(self.pool), generator=torch.Generator().manual_seed(
                self.seed * 1_000_003 + epoch))}  # one epoch at a time in memory
        return self._epochs[epoch]

    def __call__(self, step: int) -> torch.Tensor:
        if self.weights is not None:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + step)
            return self.pool[torch.multinomial(self.weights, self.batch_size, replacement=True, generator=g)]
        n = len(self.pool)
        at = torch.arange(step * self.batch_size, (step + 1) * self.batch_size)
        order = torch.cat([self._shuffle(int(e))[at[at // n == e] % n] for e in torch.unique(at // n)])
        return self.pool[order]


def _lr_at(step: int, cfg: FinetuneConfig, iterations: int) -> float:
    warm = min(1.0, (step + 1) / max(1, cfg.warmup))
    decay = max(0.0, 1.0 - step / max(1, iterations))
    return cfg.lr * warm * decay


def finetune(model, examples: dict[str, torch.Tensor], ft_cfg: Mapping, model_cfg: Mapping,
             workdir: str | Path, log_metric: Callable[[str, float, int], None] | None = None,
             progress: bool = True, heldout=None) -> Path:
    """Train `model.trainable_parameters()`; returns `workdir/FINAL` (the trainable tensors).
    Resumes from the latest checkpoint in `workdir`, which is deleted once FINAL is written.

    Minibatch t is drawn from (seed, t) alone (`Draws`) and the checkpoint holds the state of
    the model's RNG (it draws each training prompt's paraphrase), so a resumed run matches an
    uninterrupted one. `heldout`: a navllm.training.heldout.HeldOut of the val homes'
    demonstrations, scored every `heldout_every` iterations (metric step = pairs seen) and, at
    the end, with their soft tokens shuffled.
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

    pool = training_pool(examples)
    if len(pool) == 0:
        raise ValueError("finetune: no example is a training target (every train_mask is 0); "
                         "check demos.perturbation (train_on_perturbations or lower prob)")
    budget = finetune_budget(cfg, len(pool))
    log.info("finetune: %d pairs per epoch, %.3f epochs: %d iterations of %d pairs", budget.pairs_per_epoch,
             budget.epochs, budget.iterations, budget.batch_size)
    for name, value in (("pairs_per_epoch", budget.pairs_per_epoch), ("epochs", budget.epochs),
                        ("iterations", budget.iterations)):
        log_metric(f"finetune/{name}", float(value), 0)
    weights = draw_weights(examples, pool, cfg.sampling, cfg.stop_weight)
    if weights is not None:
        stops = examples["actions"][pool] == STOP
        log.info("finetune: %s sampling draws STOP steps %.4f of the time (uniform: %.4f)", cfg.sampling,
                 float(weights[stops].sum() / weights.sum()), float(stops.float().mean()))
    draws = Draws(pool, weights, cfg.batch_size, cfg.seed)
    changed = collision_check_changed(examples, pool, w, collision_check, output, direct_target)
    log_metric("collision_check_changed", changed, 0)
    log.info("finetune: the collision check changed %.4f of %d training targets", changed, len(pool))
    scorer = heldout if cfg.heldout_every > 0 else None
    if scorer is not None:
        log.info("finetune: held-out curve on %d val pairs every %d iterations", len(scorer.index),
                 cfg.heldout_every)

    def score_heldout(step: int) -> dict[str, float]:
        scores = scorer.score(model)
        for name, value in scores.items():
            log_metric(f"heldout/{name}", value, step * cfg.batch_size)  # x: pairs seen
        model.train()
        return scores

    model.train()
    bar = tqdm(range(start, budget.iterations), desc="finetune", disable=not progress, unit="it",
               initial=start, total=budget.iterations)
    running = None
    for step in bar:
        if scorer is not None and step % cfg.heldout_every == 0:
            score_heldout(step)
        batch = make_batch(examples, draws(step), history, window, w, collision_check, output, direct_target)
        for group in optimizer.param_groups:
            group["lr"] = _lr_at(step, cfg, budget.iterations)
        loss = model(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        optimizer.step()
        running = loss.item() if running is None else 0.95 * running + 0.05 * loss.item()
        if step % cfg.log_every == 0 or step == budget.iterations - 1:
            log_metric("finetune/loss", loss.item(), step)
            log_metric("finetune/loss_smoothed", running, step)
            log_metric("finetune/grad_norm", float(grad_norm), step)
            log_metric("finetune/lr", _lr_at(step, cfg, budget.iterations), step)
            bar.set_postfix(loss=f"{running:.3f}")
        if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < budget.iterations:
            checkpoints.save_checkpoint(workdir, step + 1, model.trainable_state_dict(), optimizer,
                                        {"paraphrase_rng": json.dumps(model.rng.bit_generator.state)})
    if scorer is not None:
        scores = score_heldout(budget.iterations)
        shuffle = scorer.shuffle(model, seed=cfg.seed)
        for name, value in shuffle.items():
            log_metric(f"shuffle/{name}", value, budget.iterations * cfg.batch_size)
        (workdir / HELDOUT_FILE).write_text(json.dumps({"pairs": int(len(scorer.index)), "heldout": scores,
                                                        "shuffle": shuffle}, indent=2))
    model.eval()
    checkpoints.save_weights(final, model.trainable_state_dict())
    checkpoints.remove_checkpoints(workdir)
    return final
