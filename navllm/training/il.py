"""PIRLNav behaviour cloning with inflection weighting (CleanRL style: one file, the
hyper-parameters first).

Data: the replayed demonstrations, one dict of arrays per episode (`navllm.demos.replay`),
held in memory. `batch_episodes` streams play episodes back to back in a fresh random order
every epoch, exactly like PIRLNav's environments replaying demos with teacher forcing. Each
update takes the next `rollout_length` steps of every stream (truncated BPTT); the GRU state
is carried across rollouts and zeroed where a stream starts a new episode, so no padding is
ever needed.

Loss: sum_t w_t CE(pi(.|o_<=t), a_t) / sum_t w_t with w_t = c where a_t != a_{t-1} (t > 0),
else 1, and c = 1 / (inflection rate of the dataset) unless `inflection_coef` is given;
w_t is multiplied by the demo's per-step ``train_mask`` (0 on the demonstrator's DART-style
perturbation steps, `navllm.demos.Perturbation`) when the replayed episode carries one.
AdamW, grad-norm clipping, learning rate linearly decayed to 0 over `updates`.

Checkpoints (safetensors: model + optimizer + step + RNG + stream state + GRU state) are
written to `workdir` every `checkpoint_every` updates; a call on a workdir holding one resumes
from the latest and ends with the same weights as an uninterrupted run.
"""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from navllm import checkpoints
from navllm.devices import resolve_device
from navllm.config_values import to_dataclass, to_plain
from navllm.models.il_policy import SEGMENTATION_KEY, ILPolicy, PolicyConfig, save_policy, segment
from navllm.models.segmenter import Segmenter


@dataclass
class ILTrainConfig:
    """The schema of conf/training/il.yaml (cfg.training.il); defaults are its values."""

    updates: int = 20000                 # optimizer updates; each sees rollout_length x batch_episodes steps
    batch_episodes: int = 8              # episodes played in parallel (streams)
    rollout_length: int = 64             # truncated-BPTT window (PIRLNav: 64)
    lr: float = 2.5e-3                   # AdamW learning rate, decayed linearly to 0 (PIRLNav: 1e-3)
    eps: float = 1e-5                    # AdamW epsilon
    weight_decay: float = 0.0            # PIRLNav: IL.BehaviorCloning.wd 0.0
    max_grad_norm: float = 0.2
    lr_decay: bool = True                # linear decay to 0 over `updates`
    inflection_coef: float | None = None  # null: 1 / inflection rate of the demos
    checkpoint_every: int = 100          # updates between resumable checkpoints
    keep_checkpoints: int = 2            # older checkpoints are deleted
    seed: int = 0

    # Keys that may change between an interrupted run and its resumption.
    RESUMABLE_CHANGES = ("checkpoint_every", "keep_checkpoints")

    def __post_init__(self) -> None:
        for key in ("updates", "batch_episodes", "rollout_length", "checkpoint_every", "keep_checkpoints"):
            if getattr(self, key) < 1:
                raise ValueError(f"training.il.{key}={getattr(self, key)}: must be a positive integer; "
                                 f"set training.il.{key}=1 or more")
        for key in ("lr", "eps", "max_grad_norm"):
            if not getattr(self, key) > 0:
                raise ValueError(f"training.il.{key}={getattr(self, key)}: must be > 0")
        if self.inflection_coef is not None and not self.inflection_coef >= 1.0:
            raise ValueError(f"training.il.inflection_coef={self.inflection_coef}: must be >= 1, or null "
                             f"for 1 / the inflection rate of the demos")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


FINAL_CHECKPOINT = "il_policy.safetensors"  # what train_il writes into its workdir


# --- inflection weighting ---------------------------------------------------------------


def inflection_mask(actions: np.ndarray) -> np.ndarray:
    """True at t > 0 where a_t != a_{t-1} (the first step is never an inflection)."""
    a = np.asarray(actions).reshape(-1)
    mask = np.zeros(a.shape[0], dtype=bool)
    mask[1:] = a[1:] != a[:-1]
    return mask


def inflection_coef(actions_per_episode: Sequence[np.ndarray]) -> float:
    """c = 1 / inflection rate = total steps / inflection steps over the dataset (1 if none)."""
    steps = sum(len(a) for a in actions_per_episode)
    inflections = sum(int(inflection_mask(a).sum()) for a in actions_per_episode)
    if steps == 0:
        raise ValueError("inflection_coef: the dataset has no steps")
    return steps / inflections if inflections else 1.0


def inflection_weights(actions: np.ndarray, coef: float) -> np.ndarray:
    """w_t = coef where a_t != a_{t-1}, else 1 (float32, one per step)."""
    return np.where(inflection_mask(actions), np.float32(coef), np.float32(1.0)).astype(np.float32)


# --- data -------------------------------------------------------------------------------


def _prepare_episodes(episodes: Sequence[Mapping[str, np.ndarray]], pcfg: PolicyConfig,
                      segmenter: Segmenter | None = None) -> list[dict]:
    """Check the replayed arrays and keep only what training reads (no copies of the frames).
    With a segmenter (policy.extra_inputs has goal_mask) each frame's labels are computed once
    here, by the path evaluation takes every step (`il_policy.segment`); the semantic sensor's
    image is never kept."""
    if len(episodes) == 0:
        raise ValueError("train_il got no episodes; replay some demonstrations first")
    obs_keys = pcfg.obs_keys + (segmenter.cfg.obs_keys if segmenter is not None else ())
    out = []
    for i, ep in enumerate(episodes):
        name = f"episode {i} ({ep.get('episode_id', '?')})"
        missing = [k for k in (*obs_keys, "actions") if k not in ep]
        if missing:
            raise KeyError(f"{name} lacks {missing}; expected the arrays of navllm.demos.replay")
        actions = np.asarray(ep["actions"]).astype(np.int64).reshape(-1)
        T = actions.shape[0]
        if T == 0:
            raise ValueError(f"{name} has no steps")
        if actions.min() < 0 or actions.max() >= pcfg.n_actions:
            raise ValueError(f"{name} has actions {actions.min()}..{actions.max()}, expected 0..{pcfg.n_actions - 1}")
        rgb = np.asarray(ep["rgb"])
        if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[0] != T or rgb.shape[-1] != 3:
            raise ValueError(f"{name}: rgb must be uint8 ({T}, H, W, 3), got {rgb.dtype} {rgb.shape}")
        if list(rgb.shape[1:3]) != list(pcfg.image_size):
            raise ValueError(f"{name}: frames are {list(rgb.shape[1:3])} but policy.image_size is "
                             f"{list(pcfg.image_size)}; set policy.image_size to the sim.image_size of the demos")
        if "prev_actions" in ep:
            prev = np.asarray(ep["prev_actions"]).astype(np.int64).reshape(-1)
        else:
            prev = np.concatenate([[0], actions[:-1] + 1])
        arrays = {
            "rgb": rgb,
            "gps": np.asarray(ep["gps"], dtype=np.float32).reshape(T, 2),
            "compass": np.asarray(ep["compass"], dtype=np.float32).reshape(T, 1),
            "objectgoal": np.asarray(ep["objectgoal"]).astype(np.int64).reshape(T),
            "prev_actions": prev.reshape(T),
            "actions": actions,
        }
        if segmenter is not None:
            arrays[SEGMENTATION_KEY] = segment(segmenter, ep).cpu().numpy()
        if "depth" in obs_keys:  # float16 halves the memory; the policy pools it to a coarse grid
            arrays["depth"] = np.asarray(ep["depth"]).astype(np.float16).reshape(T, *rgb.shape[1:3], 1)
        if "train_mask" in ep:  # per-step BC weight from the demos (0 on perturbation steps)
            arrays["train_mask"] = np.asarray(ep["train_mask"], dtype=np.float32).reshape(T)
        out.append(arrays)
    return out


def data_fingerprint(data: Sequence[Mapping[str, np.ndarray]]) -> str:
    """sha256 over episode lengths, actions and goals (a cheap identity check on resume)."""
    h = hashlib.sha256()
    for ep in data:
        h.update(np.int64(len(ep["actions"])).tobytes())
        h.update(ep["actions"].astype(np.int8).tobytes())
        h.update(ep["objectgoal"].astype(np.int8).tobytes())
        h.update(ep["rgb"][:, ::8, ::8].tobytes())
        if "train_mask" in ep:
            h.update(np.asarray(ep["train_mask"], np.float32).tobytes())
    return h.hexdigest()


class EpisodeStreams:
    """`n_streams` cursors, each playing episodes back to back; the episode order is a fresh
    permutation per epoch drawn from (seed, epoch), so the whole state is a few integers."""

    def __init__(self, lengths: Sequence[int], n_streams: int, seed: int):
        self.lengths = [int(n) for n in lengths]
        self.seed = int(seed)
        self.epoch, self.queue_pos = 0, 0
        self.episode = np.zeros(n_streams, dtype=np.int64)
        self.t = np.zeros(n_streams, dtype=np.int64)
        for b in range(n_streams):
            self.episode[b] = self._next_episode()

    def _permutation(self, epoch: int) -> np.ndarray:
        if getattr(self, "_perm_epoch", None) != epoch:
            self._perm = np.random.default_rng([self.seed, epoch]).permutation(len(self.lengths))
            self._perm_epoch = epoch
        return self._perm

    def _next_episode(self) -> int:
        if self.queue_pos == len(self.lengths):
            self.epoch, self.queue_pos = self.epoch + 1, 0
        e = int(self._permutation(self.epoch)[self.queue_pos])
        self.queue_pos += 1
        return e

    def next_rollout(self, T: int) -> list[list[tuple[int, int, int]]]:
        """Per stream, the (episode, t0, t1) slices making up its next T steps."""
        plan = []
        for b in range(len(self.episode)):
            segs, need = [], T
            while need > 0:
                e, t0 = int(self.episode[b]), int(self.t[b])
                t1 = min(self.lengths[e], t0 + need)
                segs.append((e, t0, t1))
                need -= t1 - t0
                if t1 == self.lengths[e]:
                    self.episode[b], self.t[b] = self._next_episode(), 0
                else:
                    self.t[b] = t1
            plan.append(segs)
        return plan

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "queue_pos": self.queue_pos,
                "episode": self.episode.tolist(), "t": self.t.tolist()}

    def load_state_dict(self, s: Mapping[str, Any]) -> None:
        if len(s["episode"]) != len(self.episode):
            raise ValueError(f"checkpoint has {len(s['episode'])} streams, config has {len(self.episode)}")
        self.epoch, self.queue_pos = int(s["epoch"]), int(s["queue_pos"])
        self.episode = np.asarray(s["episode"], dtype=np.int64)
        self.t = np.asarray(s["t"], dtype=np.int64)


def gather_rollout(data: Sequence[Mapping[str, np.ndarray]], weights: Sequence[np.ndarray],
                   plan: list[list[tuple[int, int, int]]], device: torch.device,
                   obs_keys: Sequence[str]) -> dict[str, Any]:
    """Stack the planned slices into time-major tensors (T, B, ...)."""
    keys = (*obs_keys, "prev_actions", "actions")
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (*keys, "weights", "episode_start")}
    for segs in plan:
        for k in keys:
            cols[k].append(np.concatenate([data[e][k][t0:t1] for e, t0, t1 in segs]))
        cols["weights"].append(np.concatenate([weights[e][t0:t1] for e, t0, t1 in segs]))
        cols["episode_start"].append(np.concatenate(
            [np.arange(t0, t1) == 0 for e, t0, t1 in segs]))
    batch = {k: torch.from_numpy(np.stack(v, axis=1)).to(device) for k, v in cols.items()}
    return {"obs": {k: batch[k] for k in obs_keys}, **{k: batch[k] for k in
            ("prev_actions", "actions", "weights", "episode_start")}}


def weighted_bc_loss(logits: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.reshape(-1), reduction="none")
    w = weights.reshape(-1).to(ce.dtype)
    return (w * ce).sum() / w.sum().clamp_min(1e-8)


# --- checkpoints (navllm.checkpoints) ------------------------------------------


def _save_training_state(workdir: Path, step: int, policy: ILPolicy, optimizer: torch.optim.Optimizer,
                         streams: EpisodeStreams, hidden: torch.Tensor, meta: Mapping[str, str],
                         keep: int) -> Path:
    """Everything a resumed run needs to continue exactly: the weights, the optimizer, the
    streams' episode order, the GRU state carried across rollouts and the torch RNG (which
    drives the augmentation)."""
    tensors = {f"model.{k}": v for k, v in policy.state_dict().items()}
    tensors["hidden"] = hidden
    tensors["rng.torch"] = torch.get_rng_state()
    if hidden.is_cuda:
        tensors["rng.cuda"] = torch.cuda.get_rng_state(hidden.device)
    metadata = {**meta, "streams": json.dumps(streams.state_dict(), sort_keys=True)}
    return checkpoints.save_checkpoint(workdir, step, tensors, optimizer, metadata, keep=keep)


def _restore_training_state(path: Path, policy: ILPolicy, optimizer: torch.optim.Optimizer,
                            streams: EpisodeStreams, device: torch.device) -> tuple[int, torch.Tensor]:
    """Load `_save_training_state`'s checkpoint in place; returns (step, GRU state)."""
    saved = checkpoints.load_checkpoint(path, optimizer)
    tensors = saved.tensors
    policy.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")},
                           strict=True)
    streams.load_state_dict(json.loads(saved.metadata["streams"]))
    torch.set_rng_state(tensors["rng.torch"])
    if "rng.cuda" in tensors and device.type == "cuda":
        torch.cuda.set_rng_state(tensors["rng.cuda"], device)
    return saved.step, tensors["hidden"].to(device)


def _check_resumable(path: Path, expected: Mapping[str, str], tcfg: ILTrainConfig) -> None:
    meta = checkpoints.read_metadata(path)
    problems = []
    for key in ("policy_config", "data_fingerprint", "inflection_coef"):
        if meta.get(key) != expected[key]:
            problems.append(key)
    saved = json.loads(meta.get("train_config", "{}"))
    now = tcfg.to_dict()
    problems += [f"training.il.{k}" for k in sorted(set(saved) | set(now))
                 if k not in ILTrainConfig.RESUMABLE_CHANGES and saved.get(k) != now.get(k)]
    if problems:
        raise ValueError(f"cannot resume from {path}: {', '.join(problems)} differ from this run; "
                         f"restore the original config/data or delete {path.parent} to start afresh")


# --- training ---------------------------------------------------------------------------


def _reuse_freed_memory() -> None:
    """Let glibc's malloc serve and keep every block below 1 GiB on its heap. By default a
    block over 32 MiB is mmap'd afresh and unmapped when freed, so each of an update's
    (512, 16, 32, 32) activations (33.5 MB) page-faults in anew: ~15-20% of the CPU time of
    the ResNet's forward and backward alone at small's sizes (2.7x fewer page faults; ~5% of a
    whole update in `python -m navllm.bench il`). Only the allocator changes
    (the process keeps its peak memory); no number does. A no-op where libc is not glibc."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # mallopt parameters, malloc.h
    libc.mallopt(m_trim_threshold, 1 << 30)
    libc.mallopt(m_mmap_threshold, 1 << 30)


def train_il(episodes: Sequence[Mapping[str, np.ndarray]], cfg: Mapping[str, Any], workdir: str | Path,
             log_metric: Callable[[str, float, int], None] | None = None, progress: bool = True,
             device: torch.device | str = "auto", segmenter: Segmenter | None = None) -> Path:
    """Behaviour-clone an ILPolicy on replayed demos; returns the final safetensors checkpoint
    (`workdir/il_policy.safetensors`, loadable by `navllm.models.il_policy.load_policy`).
    `segmenter` (the segmenter stage's, frozen) is required when policy.extra_inputs has
    goal_mask: the policy reads its labels, and its checkpoint holds it.

    `cfg` is the root config (DictConfig or dict) with `policy`, `training.il`; resumes from the
    latest `checkpoint_*.safetensors` in `workdir`. `log_metric(name, value, step)` receives
    train/loss, train/accuracy, train/lr, train/grad_norm per update."""
    root = to_plain(cfg)
    pcfg = to_dataclass(PolicyConfig, root["policy"])
    tcfg = to_dataclass(ILTrainConfig, root["training"]["il"])
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    log = log_metric or (lambda name, value, step: None)
    device = resolve_device(device)  # the run's `device` key (navllm.devices)

    if "goal_mask" not in pcfg.extra_inputs:
        segmenter = None
    elif segmenter is None:
        raise ValueError("train_il: policy.extra_inputs has goal_mask but no segmenter was given; pass "
                         "segmenter=load_segmenter(...) (the segmenter stage's checkpoint)")
    else:
        segmenter = segmenter.to(device).eval()
    data = _prepare_episodes(episodes, pcfg, segmenter)
    coef = float(tcfg.inflection_coef) if tcfg.inflection_coef is not None else inflection_coef(
        [ep["actions"] for ep in data])
    weights = [inflection_weights(ep["actions"], coef) * ep.get("train_mask", np.float32(1.0))
               for ep in data]
    meta = {
        "format": "navllm.il_checkpoint",
        "policy_config": json.dumps(pcfg.to_dict(), sort_keys=True),
        "train_config": json.dumps(tcfg.to_dict(), sort_keys=True),
        "data_fingerprint": data_fingerprint(data),
        "inflection_coef": repr(coef),
    }

    if device.type == "cpu":
        torch.set_flush_denormal(True)  # subnormal grads late in training slow CPU kernels a lot
        _reuse_freed_memory()
    torch.manual_seed(tcfg.seed)
    policy = ILPolicy(pcfg, segmenter).to(device).train()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=tcfg.lr, eps=tcfg.eps, weight_decay=tcfg.weight_decay)
    streams = EpisodeStreams([len(ep["actions"]) for ep in data], tcfg.batch_episodes, tcfg.seed)
    hidden = policy.initial_hidden(tcfg.batch_episodes, device)
    start = 0
    resume = checkpoints.latest_checkpoint(workdir)
    if resume is not None:
        _check_resumable(resume, meta, tcfg)
        start, hidden = _restore_training_state(resume, policy, optimizer, streams, device)
        print(f"train_il: resuming from {resume.name} (update {start}/{tcfg.updates})", flush=True)
    else:
        log("train/inflection_coef", coef, 0)
        log("train/dataset_steps", float(sum(len(ep["actions"]) for ep in data)), 0)

    bar = tqdm(range(start, tcfg.updates), initial=start, total=tcfg.updates, desc="train_il",
               disable=not progress, dynamic_ncols=True)
    tic = time.perf_counter()
    for update in bar:
        lr = tcfg.lr * (1.0 - update / tcfg.updates) if tcfg.lr_decay else tcfg.lr
        for group in optimizer.param_groups:
            group["lr"] = lr

        keys = policy.obs_keys + ((SEGMENTATION_KEY,) if segmenter is not None else ())
        batch = gather_rollout(data, weights, streams.next_rollout(tcfg.rollout_length), device, keys)
        out = policy(batch["obs"], batch["prev_actions"], hidden, batch["episode_start"])
        loss = weighted_bc_loss(out.logits, batch["actions"], batch["weights"])
        if not torch.isfinite(loss):
            raise FloatingPointError(f"train_il: loss is {loss.item()} at update {update}; "
                                     f"lower training.il.lr (now {tcfg.lr}) or check the demos")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), tcfg.max_grad_norm)
        optimizer.step()
        hidden = out.hidden.detach()

        step = update + 1
        with torch.no_grad():
            trained = (batch["weights"] > 0).float()  # steps that are BC targets
            accuracy = (((out.logits.argmax(-1) == batch["actions"]).float() * trained).sum()
                        / trained.sum().clamp_min(1.0)).item()
        if step % tcfg.checkpoint_every == 0 or step == tcfg.updates:
            _save_training_state(workdir, step, policy, optimizer, streams, hidden, meta,
                                 keep=tcfg.keep_checkpoints)
        loss_value = loss.item()
        log("train/loss", loss_value, step)
        log("train/accuracy", accuracy, step)
        log("train/lr", lr, step)
        log("train/grad_norm", float(grad_norm), step)
        if step % 10 == 0 or step == tcfg.updates:
            bar.set_postfix(loss=f"{loss_value:.3f}", acc=f"{accuracy:.2f}", lr=f"{lr:.2e}")
    bar.close()
    done = tcfg.updates - start
    if done > 0:
        log("train/seconds_per_update", (time.perf_counter() - tic) / done, tcfg.updates)

    final = workdir / FINAL_CHECKPOINT
    save_policy(final, policy.eval(), extra_metadata={
        "train_config": meta["train_config"], "data_fingerprint": meta["data_fingerprint"],
        "inflection_coef": meta["inflection_coef"], "step": str(tcfg.updates)})
    return final
