"""Teacher-forced scores of a NavLLM on demonstration steps: the fine-tuning run's held-out
learning curve (`finetune`, on the VAL homes' demonstrations) and `python -m navllm.teacher_forced`.

Each scored step's observation, history tokens and prompt are the demonstrator's (teacher
forcing: ground truth may score a model in training, it never feeds an evaluated agent), and
the prompt is the evaluation one (paraphrase 0). The model acts as in evaluation: the most
likely action of its decoded answer (`model.decode`), decoded in fixed batches of `ROWS`.

`scores` (a dict of floats):
- `nll`: the answer's mean per-token negative log-likelihood of the target it is taught
  (the fine-tuning loss, on steps it never trained on);
- `accuracy`: the chosen action is the demonstrated one;
- `stop_recall`: STOP chosen at the demonstration's stop steps; `stop_precision`: a chosen STOP
  is a stop step (absent when it never chose STOP);
- `follow_rate`: the chosen action is the history collector's most likely one;
- `blocked_forward_rate`: it chose move forward where the collision check zeroes it (the
  step's collision mask).

`shuffle` asks whether the soft tokens carry what the answer uses: it permutes the observation
tokens (then, separately, the history tokens) across the scored steps, leaving the text
prompt alone, and reports `obs/changed` (the share of steps whose chosen action changes) and
`obs/nll_rise` (the target NLL with shuffled tokens minus without), and `history/...` alike.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from navllm.devices import autocast
from navllm.models.targets import check_mix_weight
from navllm.sim.actions import MOVE_FORWARD, STOP
from navllm.training.finetune import make_batch, training_pool

ROWS = 4        # fixed-batch rows, as the evaluation agent decodes
CHUNK = 24      # steps per LLM call
HISTORY_KEYS = {"collector": ("history_features",),
                "consecutive_obs": ("window_features", "window_gps", "window_compass", "window_prev_action",
                                    "window_mask")}


def take(batch: dict, rows) -> dict:
    """The rows `rows` (a slice or an index array) of every per-step entry of a batch."""
    return {k: v[rows] for k, v in batch.items()}


def answer_nll(model, batch: dict) -> np.ndarray:
    """(B,) each step's mean per-token NLL of its target answer (the fine-tuning loss, per row)."""
    with torch.no_grad(), autocast(model.device, model.llm_autocast):
        sp = model.splice(batch, model.answer_ids(batch), "right")
        logits = model.llm(inputs_embeds=sp.inputs_embeds, attention_mask=sp.llm_mask,
                           position_ids=sp.position_ids).logits[:, :-1].float()
    labels = sp.labels[:, 1:]
    nll = torch.nn.functional.cross_entropy(logits.transpose(1, 2), labels.clamp(min=0), reduction="none")
    answer = labels != -100
    return ((nll * answer).sum(1) / answer.sum(1).clamp(min=1)).cpu().numpy()


def answers(model, batch: dict, decode: str | None = None) -> dict[str, np.ndarray]:
    """The chosen action, the target NLL and (decode=expected) the digit distributions, per step."""
    n = len(batch["goal"])
    chosen, nll, cents, digit_probs = [], [], [], []
    for lo in range(0, n, CHUNK):
        part = take(batch, slice(lo, lo + CHUNK))
        out = model.act(part, decode=decode, rows=ROWS)
        chosen.append(np.asarray(out.actions, dtype=np.int64))
        nll.append(answer_nll(model, part))
        if out.cents is not None:
            cents.append(out.cents)
        if out.digit_probs is not None:
            digit_probs.append(out.digit_probs)
    result = {"chosen": np.concatenate(chosen), "nll": np.concatenate(nll)}
    if cents:
        result["cents"] = np.concatenate(cents)
    if digit_probs:
        result["digit_probs"] = np.concatenate(digit_probs)
    return result


def action_scores(chosen: np.ndarray, demo: np.ndarray, suggestion: np.ndarray, collision_mask: np.ndarray,
                  nll: np.ndarray) -> dict[str, float]:
    """The module docstring's `scores` from per-step arrays."""
    stop, chose_stop = demo == STOP, chosen == STOP
    scores = {"nll": float(nll.mean()), "accuracy": float(np.mean(chosen == demo)),
              "follow_rate": float(np.mean(chosen == suggestion)),
              "blocked_forward_rate": float(np.mean((chosen == MOVE_FORWARD) & collision_mask[:, MOVE_FORWARD]))}
    if stop.any():
        scores["stop_recall"] = float(chose_stop[stop].mean())
    if chose_stop.any():
        scores["stop_precision"] = float(stop[chose_stop].mean())
    return scores


def greedy_stop_understated(cents: np.ndarray, digit_probs: np.ndarray, threshold: int = 3) -> np.ndarray:
    """(B,) bool: greedy decoding wrote STOP as "0.0x" while the model put more than half of the
    tenths digit's probability on `threshold` and above (given the greedy units digit 0)."""
    tenths = digit_probs[:, 1]  # digit positions: STOP's units, tenths, hundredths come first
    return (cents[:, STOP] < 10) & (tenths[:, threshold:].sum(1) > 0.5)


def stop_steps_first(pool: torch.Tensor, is_stop: torch.Tensor, pairs: int, seed: int) -> torch.Tensor:
    """`pairs` steps of `pool`, sorted: its STOP steps (up to half of them, drawn at random when
    there are more), the rest drawn at random from the other steps. A demonstration has one
    stop step among dozens, so a plain draw of a few dozen steps may hold none, and STOP recall
    is what fine-tuning learns last."""
    g = torch.Generator().manual_seed(int(seed))
    stops, others = pool[is_stop], pool[~is_stop]
    stops = stops[torch.randperm(len(stops), generator=g)[:pairs // 2]]
    others = others[torch.randperm(len(others), generator=g)[:pairs - len(stops)]]
    return torch.cat([stops, others]).sort().values


class HeldOut:
    """A fixed sample of `pairs` target steps (null: all) of `examples` (or the steps `index`),
    scored teacher-forced."""

    def __init__(self, examples: dict[str, torch.Tensor], model_cfg: Mapping, pairs: int | None = None,
                 seed: int = 0, index: torch.Tensor | None = None):
        pool = training_pool(examples) if index is None else index
        if len(pool) == 0:
            raise ValueError("held-out scoring: no target step among the held-out examples (every train_mask 0)")
        if pairs is not None and pairs < len(pool):
            pool = stop_steps_first(pool, examples["actions"][pool] == STOP, pairs, seed)
        self.examples, self.index = examples, pool
        self.mix_weight = check_mix_weight(model_cfg["mix_weight"])
        self.collision_check = bool(model_cfg["collision_check"])
        self.direct_target = str(model_cfg.get("direct_target", "demo"))
        self._batch = None

    def batch(self, model) -> dict:
        if self._batch is None:
            self._batch = make_batch(self.examples, self.index, model.history, model.window, self.mix_weight,
                                     self.collision_check, model.output, self.direct_target)
            self._batch["paraphrase"] = np.zeros(len(self.index), dtype=np.int64)  # the evaluation prompt
            self._batch["suggested_probs"] = self.examples["p_sota"][self.index].double()  # the fallback
        return self._batch

    def _truth(self):
        ex, idx = self.examples, self.index
        return (ex["actions"][idx].numpy(), ex["p_sota"][idx].numpy().argmax(1),
                ex["collision_mask"][idx].numpy().astype(bool))

    def score(self, model, decode: str | None = None) -> dict[str, float]:
        model.eval()
        out = answers(model, self.batch(model), decode)
        return action_scores(out["chosen"], *self._truth(), out["nll"])

    def shuffle(self, model, seed: int = 0) -> dict[str, float]:
        """The module docstring's soft-token shuffle: obs/{changed,nll_rise}, history/{...}."""
        model.eval()
        batch = self.batch(model)
        base = answers(model, batch)
        n = len(self.index)
        # a permutation that moves every step (a cyclic shift of a seeded shuffle)
        order = np.random.default_rng(seed).permutation(n)
        perm = np.empty(n, dtype=np.int64)
        perm[order] = np.roll(order, 1)
        parts = {"obs": ("obs_features",), "history": HISTORY_KEYS.get(model.history, ())}
        result = {}
        for name, keys in parts.items():
            if not keys or n < 2:
                continue
            shuffled = dict(batch)
            for key in keys:
                shuffled[key] = batch[key][torch.as_tensor(perm)]
            out = answers(model, shuffled)
            result[f"{name}/changed"] = float(np.mean(out["chosen"] != base["chosen"]))
            result[f"{name}/nll_rise"] = float(out["nll"].mean() - base["nll"].mean())
        return result


def stop_decoding(model, examples: dict[str, torch.Tensor], model_cfg: Mapping) -> dict[str, float]:
    """At every held-out STOP step (distribution form): how often greedy digits write STOP as
    "0.0x" while the model's tenths digit says >= 3 with probability > 0.5
    (`greedy_stop_understated`), and STOP recall under greedy and expected decoding."""
    pool = training_pool(examples)
    stops = pool[examples["actions"][pool] == STOP]
    if len(stops) == 0 or model.output != "distribution":
        return {}
    batch = HeldOut(examples, model_cfg, index=stops).batch(model)
    model.eval()
    greedy = answers(model, batch, "constrained")["chosen"]
    out = answers(model, batch, "expected")
    return {"stop_steps": int(len(stops)), "greedy_writes_0_0x": float(np.mean(out["cents"][:, STOP] < 10)),
            "greedy_0_0x_tenths_ge3_over_half": float(np.mean(greedy_stop_understated(out["cents"],
                                                                                     out["digit_probs"]))),
            "greedy_stop_recall": float(np.mean(greedy == STOP)),
            "expected_stop_recall": float(np.mean(out["chosen"] == STOP))}
