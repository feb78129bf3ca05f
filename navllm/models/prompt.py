"""The text prompt and MiniGPT-4-style soft-token splicing.

Prompt (paper Sec. 3.2.4), for the collector history source and paraphrase 0:

    Imagine you are a robot, and you are navigating to find <Goal>chair</Goal>. With current
    observation <Img><ImageHere></Img>, history tokens <History><HistoryHere></History>, and
    suggested actions probabilities <ActionProb>Stop with probability 0.03, ...</ActionProb>,
    please plan out your following action.

`<GoalHere>` and `<ActionProbHere>` are replaced by text (the category name; the history
collector's distribution in the answer sentence format); `<ImageHere>` and `<HistoryHere>`
stay as placeholders and become soft tokens at splicing time. History sources decide which
blocks a prompt has (`HISTORY_BLOCKS`): `collector` image+history+probs, `consecutive_obs`
image+history (the history tokens then come from the last 15 observations), `none` image.
The paraphrases live in conf/models/prompt/default.yaml (>= 10); `Prompter.sample_index(rng)`
draws one for training, evaluation uses index 0.

Splicing (`splice`): the prompt is split at each soft placeholder; text parts are embedded
with the LLM's own input embedding table; rows are [BOS, text, soft tokens, text, ...,
answer ids]; labels are -100 everywhere except the answer; rows are padded on the left
(generation) or the right (training); position ids count real tokens only (the same rule as
`generate`: cumsum(attention_mask) - 1), so a padded row computes exactly what it would alone.
"""
from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import MISSING

from navllm.models.answers import format_distribution
from navllm.sim.categories import CATEGORIES

PROMPT_CONF = Path(__file__).resolve().parents[2] / "conf" / "models" / "prompt" / "default.yaml"
HISTORY_BLOCKS = {"collector": ("image", "history", "probs"),
                  "consecutive_obs": ("image", "history"),
                  "none": ("image",)}
SOFT_PLACEHOLDERS = {"<ImageHere>": "image", "<HistoryHere>": "history"}
_TAGS = {"image": ("<Img>", "<ImageHere>", "</Img>"),
         "history": ("<History>", "<HistoryHere>", "</History>"),
         "probs": ("<ActionProb>", None, "</ActionProb>")}
_SPLIT = re.compile("(" + "|".join(re.escape(k) for k in SOFT_PLACEHOLDERS) + ")")


@dataclass
class ParaphraseConfig:
    text: str = MISSING       # with {goal} and {inputs}
    image: str = MISSING      # the nouns that introduce each block of {inputs}
    history: str = MISSING
    probs: str = MISSING


@dataclass
class PromptConfig:
    """cfg.prompt's types (conf/models/prompt/default.yaml holds the values); `load_prompt_config`
    checks the placeholders."""

    KEY = "prompt"

    wrapper: str = MISSING
    paraphrases: list[ParaphraseConfig] = MISSING


def goal_text(category: int) -> str:
    return CATEGORIES[int(category)].replace("_", " ")


def load_prompt_config(cfg=None) -> dict:
    """The prompt config as a plain dict (conf/models/prompt/default.yaml when cfg is None)."""
    from omegaconf import OmegaConf
    cfg = OmegaConf.load(PROMPT_CONF) if cfg is None else cfg
    if not OmegaConf.is_config(cfg):
        cfg = OmegaConf.create(cfg)
    cfg = OmegaConf.to_container(cfg, resolve=True)
    cfg.pop("defaults", None)  # the file's own defaults list (its schema), not a prompt value
    paraphrases = cfg.get("paraphrases") or []
    if not paraphrases:
        raise ValueError("prompt.paraphrases is empty; list at least one paraphrase "
                         f"(see {PROMPT_CONF})")
    for i, p in enumerate(paraphrases):
        missing = [k for k in ("text", "image", "history", "probs") if k not in p]
        if missing or "{goal}" not in p["text"] or "{inputs}" not in p["text"]:
            raise ValueError(f"prompt.paraphrases[{i}] needs keys text (with {{goal}} and {{inputs}}), "
                             f"image, history, probs; got {p}")
    if "{prompt}" not in cfg.get("wrapper", "{prompt}"):
        raise ValueError(f"prompt.wrapper={cfg['wrapper']!r} must contain {{prompt}}")
    return cfg


def _join(items: list[str]) -> str:
    if len(items) <= 2:
        return " and ".join(items)
    return ", ".join(items[:-1]) + ", and " + items[-1]


class Prompter:
    """Renders prompts; `history` is one of HISTORY_BLOCKS' keys."""

    def __init__(self, cfg=None, history: str = "collector"):
        if history not in HISTORY_BLOCKS:
            raise ValueError(f"unknown model.history {history!r}; expected one of {list(HISTORY_BLOCKS)}")
        self.cfg = load_prompt_config(cfg)
        self.paraphrases = self.cfg["paraphrases"]
        self.wrapper = self.cfg.get("wrapper", "{prompt}")
        self.history = history
        self.blocks = HISTORY_BLOCKS[history]

    def __len__(self) -> int:
        return len(self.paraphrases)

    def sample_index(self, rng: np.random.Generator, n: int | None = None):
        """Training: a seeded draw of paraphrase indices (one int, or (n,) when n is given)."""
        return rng.integers(0, len(self.paraphrases), size=n) if n is not None else \
            int(rng.integers(0, len(self.paraphrases)))

    def render(self, goal: int, probs=None, index: int = 0) -> str:
        """The full LLM input text (wrapper included) with soft placeholders left in place."""
        p = self.paraphrases[int(index)]
        inputs = []
        for block in self.blocks:
            open_tag, placeholder, close_tag = _TAGS[block]
            if block == "probs":
                if probs is None:
                    raise ValueError("the collector prompt needs the history collector's action "
                                     "probabilities (ActionProb); pass probs")
                placeholder = format_distribution(probs)
            inputs.append(f"{p[block]} {open_tag}{placeholder}{close_tag}")
        text = p["text"].format(goal=f"<Goal>{goal_text(goal)}</Goal>", inputs=_join(inputs))
        return self.wrapper.format(prompt=text)

    def render_batch(self, goals, probs=None, indices=None) -> list[str]:
        goals = [int(g) for g in np.asarray(goals).reshape(-1)]
        indices = [0] * len(goals) if indices is None else [int(i) for i in np.asarray(indices).reshape(-1)]
        return [self.render(g, None if probs is None else probs[i], indices[i]) for i, g in enumerate(goals)]


def split_prompt(text: str) -> list[str]:
    """Text parts and soft placeholders in order, e.g. ["... <Img>", "<ImageHere>", "</Img> ..."]."""
    return [part for part in _SPLIT.split(text) if part != ""]


def encode_text(tokenizer, text: str) -> list[int]:
    """The text's token ids, no special tokens. Memoised (a fast tokenizer's call costs ~0.1-0.4
    ms): a prompt's fixed parts are tokenised once, not at every step and every row."""
    if not text:
        return []
    try:
        return list(_token_ids(tokenizer, len(tokenizer), text))
    except TypeError:  # a tokenizer without len() or a hash (a test's stand-in): not memoised
        return tokenizer(text, add_special_tokens=False)["input_ids"]


@functools.lru_cache(maxsize=4096)
def _token_ids(tokenizer, n_tokens: int, text: str) -> tuple[int, ...]:  # n_tokens: a token added, a new key
    return tuple(tokenizer(text, add_special_tokens=False)["input_ids"])


@dataclass
class Spliced:
    inputs_embeds: torch.Tensor    # (B, L, D)
    attention_mask: torch.Tensor   # (B, L) long, 0 on padding
    position_ids: torch.Tensor     # (B, L) cumsum(attention_mask) - 1, 0 on padding
    labels: torch.Tensor           # (B, L) -100 except answer positions
    soft_positions: dict           # name -> (B, n) long: where each soft token landed
    prompt_lengths: torch.Tensor   # (B,) real tokens before the answer
    text_prefixes: list            # B lists of token ids: the text before the first soft token (BOS
                                   # included), the same at every evaluation step (decoding caches it)

    @property
    def llm_mask(self) -> torch.Tensor | None:
        """The attention mask to give the LLM: None (its own causal mask alone) when every row's
        padding follows its real tokens (padding_side="right"), else `attention_mask`. A causal
        LM's real positions never attend to later ones, so right padding changes none of their
        outputs or gradients (bitwise on the CPU: tests/test_prompt.py), and without an explicit
        mask attention skips the blocks above the diagonal (a few % of a fine-tuning step)."""
        mask = self.attention_mask
        right_padded = bool((mask.cummin(dim=1).values == mask).all())
        return None if right_padded else mask


def splice(tokenizer, embed: torch.nn.Module, prompts: list[str], soft: dict[str, torch.Tensor],
           answers: list[list[int]] | None = None, padding_side: str = "right",
           add_bos: bool = True) -> Spliced:
    """Build the LLM input for a batch (see the module docstring).

    prompts: B texts with soft placeholders; soft: name -> (B, n, D) tokens for each
    placeholder present; answers: B lists of answer token ids (training) or None."""
    if padding_side not in ("left", "right"):
        raise ValueError(f"padding_side must be 'left' or 'right', got {padding_side!r}")
    weight = embed.weight
    device, dtype = weight.device, weight.dtype
    bos = [tokenizer.bos_token_id] if add_bos and tokenizer.bos_token_id is not None else []
    rows, label_rows, positions, text_prefixes = [], [], {name: [] for name in soft}, []
    for b, prompt in enumerate(prompts):
        chunks, labels, cursor = [], [], 0
        ids = list(bos)
        text_prefix = None
        for part in split_prompt(prompt):
            name = SOFT_PLACEHOLDERS.get(part)
            if name is None:
                ids += encode_text(tokenizer, part)
                continue
            if name not in soft:
                raise ValueError(f"the prompt has {part} but no {name!r} soft tokens were given")
            if text_prefix is None:
                text_prefix = list(ids)
            if ids:
                chunks.append(embed(torch.tensor(ids, device=device)))
                cursor += len(ids)
                ids = []
            tokens = soft[name][b].to(dtype)
            positions[name].append(torch.arange(cursor, cursor + tokens.shape[0]))
            chunks.append(tokens)
            cursor += tokens.shape[0]
        n_prompt = cursor + len(ids)
        text_prefixes.append(text_prefix if text_prefix is not None else list(ids))
        answer = list(answers[b]) if answers is not None else []
        ids += answer
        if ids:
            chunks.append(embed(torch.tensor(ids, device=device)))
        rows.append(torch.cat(chunks, dim=0))
        label_rows.append([-100] * n_prompt + answer)
        for name in soft:
            if len(positions[name]) != b + 1:
                raise ValueError(f"{name!r} soft tokens were given but prompt {b} has no placeholder for them")
    B, L, D = len(rows), max(r.shape[0] for r in rows), rows[0].shape[1]
    inputs_embeds = torch.zeros(B, L, D, device=device, dtype=dtype)
    attention_mask = torch.zeros(B, L, dtype=torch.long, device=device)
    labels = torch.full((B, L), -100, dtype=torch.long, device=device)
    for b, row in enumerate(rows):
        n = row.shape[0]
        offset = L - n if padding_side == "left" else 0
        inputs_embeds[b, offset:offset + n] = row
        attention_mask[b, offset:offset + n] = 1
        labels[b, offset:offset + n] = torch.tensor(label_rows[b], dtype=torch.long)
        for name in soft:
            positions[name][b] = positions[name][b] + offset
    position_ids = (attention_mask.cumsum(-1) - 1).clamp(min=0) * attention_mask
    prompt_lengths = torch.tensor([len(lr) - len(answers[b]) if answers is not None else len(lr)
                                   for b, lr in enumerate(label_rows)])
    soft_positions = {name: torch.stack(p).to(device) for name, p in positions.items()}
    return Spliced(inputs_embeds, attention_mask, position_ids, labels, soft_positions, prompt_lengths,
                   text_prefixes)
