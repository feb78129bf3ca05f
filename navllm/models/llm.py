"""The LLM backbone: any causal LM, always loaded the same way.

    model = AutoModelForCausalLM.from_pretrained(path); tokenizer = AutoTokenizer.from_pretrained(path)

`models/llm=hf llm.path=DIR` points at any local checkpoint (the paper profile: LLaMA-13B).
`models/llm=tiny` (the default) is a small Llama-architecture model and a byte-level BPE tokenizer
that the project builds itself (`build_tiny_llm`): the tokenizer is trained on the corpus, the
prompts and the answer phrases with digits split one per token (so constrained decoding can
pick digits), the model is randomly initialised from `llm.seed` and, when
`llm.pretrain.steps > 0`, given a short language-model "pretraining" on general text about the
train split's homes (`home_corpus`: which rooms hold which objects, what stands near what, how
rooms connect), the analogue of LLaMA's commonsense. It never reads a navigation answer: the
answer format is learnt in fine-tuning only, as in the paper.
Both are written with save_pretrained and loaded back through the same from_pretrained path.

`llm.trainable` (applied by `set_trainable`): `projections` freezes the LLM (the paper),
`lora` adds low-rank adapters to `llm.lora.targets` (q_proj, v_proj) and freezes the rest,
`all` trains everything. LoRA is implemented here (`LoRALinear`, ~20 lines) rather than
through peft, which is not a project dependency; its tensors save with the model's state dict.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from pathlib import Path

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from omegaconf import MISSING
from torch import nn

from navllm.models.onednn_linear import route_linears

TRAINABLE = ("projections", "lora", "all")
SPECIAL_TOKENS = ["<pad>", "<s>", "</s>", "<unk>"]


# --------------------------------------------------------------------------- schemas
# cfg.llm's types and ranges; conf/models/llm/<name>.yaml holds the values.

@dataclass
class LoRAConfig:
    r: int = MISSING
    alpha: float = MISSING
    dropout: float = MISSING
    targets: list[str] = MISSING


@dataclass
class LLMConfig:
    """What every backbone has; each file's schema adds the rest in its own order."""

    KEY = "llm"

    name: str = MISSING
    path: Optional[str] = MISSING
    trainable: str = MISSING
    dtype: str = MISSING
    autocast: bool = MISSING

    def __post_init__(self) -> None:
        if self.trainable not in TRAINABLE:
            raise ValueError(f"llm.trainable={self.trainable!r}: not one of {', '.join(TRAINABLE)}; "
                             "set llm.trainable=projections (the paper: the LLM frozen)")


@dataclass
class HFLLMConfig(LLMConfig):
    """conf/models/llm/hf.yaml: a local checkpoint (navllm.validate checks llm.path)."""

    lora: LoRAConfig = MISSING


@dataclass
class TinyPretrainConfig:
    steps: int = MISSING
    batch_size: int = MISSING
    lr: float = MISSING


@dataclass
class TinyLLMConfig(LLMConfig):
    """conf/models/llm/tiny.yaml: the embedded backbone `build_tiny_llm` builds."""

    seed: int = MISSING
    vocab_size: int = MISSING
    hidden_size: int = MISSING
    intermediate_size: int = MISSING
    num_layers: int = MISSING
    num_heads: int = MISSING
    max_position_embeddings: int = MISSING
    corpus_size: int = MISSING
    pretrain: TinyPretrainConfig = MISSING
    lora: LoRAConfig = MISSING


def _get(cfg, key, default=None):
    try:
        value = cfg.get(key, default)
    except AttributeError:
        value = getattr(cfg, key, default)
    return default if value is None else value


def _plain(x):
    """Plain Python containers from a DictConfig / dict / list (for hashing)."""
    try:
        from omegaconf import OmegaConf
        if OmegaConf.is_config(x):
            return OmegaConf.to_container(x, resolve=True)
    except ImportError:
        pass
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


# --------------------------------------------------------------------------- corpus

# What LLaMA brings to the paper from its web text, in the small: general knowledge of homes.
# The corpus describes the TRAIN split's homes (which rooms hold which objects, what stands
# near what, how rooms connect) and holds no navigation answer: no distribution sentence, no
# action phrase, no mixing weight (tests/test_llm.py checks it with the answer parser).
NEAR_METRES = 1.6  # two objects of a room whose centres are this close "stand near" each other


def _name(kind: str) -> str:
    return kind.replace("_", " ")


def _list(kinds: list[str]) -> str:
    """"a toilet, a plant and two shelves" (in the order of first appearance)."""
    counts = {k: kinds.count(k) for k in dict.fromkeys(kinds)}
    numbers = {2: "two", 3: "three", 4: "four"}
    items = [f"a {k}" if n == 1 else f"{numbers.get(n, n)} {k[:-1] + 'ves' if k.endswith('f') else k + 's'}"
             for k, n in counts.items()]
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def home_facts(home) -> list[str]:
    """Plain sentences about one home, from what its generator placed (no pixels, no map)."""
    facts = []
    rooms = {r.index: _name(r.kind) for r in home.rooms}
    for room in home.rooms:
        kinds = [_name(o.kind) for o in home.objects if o.room == room.index]
        if kinds:
            facts.append(f"The {rooms[room.index]} has {_list(kinds)}.")
            facts += [f"There is a {k} in the {rooms[room.index]}." for k in sorted(set(kinds))]
        else:
            facts.append(f"The {rooms[room.index]} is empty.")
    for i, a in enumerate(home.objects):
        for b in home.objects[i + 1:]:
            if a.room == b.room and a.kind != b.kind and np.hypot(*np.subtract(a.center, b.center)) < NEAR_METRES:
                facts.append(f"In the {rooms[a.room]}, the {_name(a.kind)} stands near the {_name(b.kind)}.")
    for x0, y0, x1, y1 in home.doors:  # a doorway joins the two rooms whose interiors it touches
        cx, cy, reach = 0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.3
        touching = [r.index for r in home.rooms if r.bounds[0] - reach <= cx <= r.bounds[2] + reach
                    and r.bounds[1] - reach <= cy <= r.bounds[3] + reach]
        if len(touching) == 2:
            a, b = rooms[touching[0]], rooms[touching[1]]
            facts.append(f"A door connects the {a} and the {b}." if a != b else f"A door connects two {a}s.")
            if a != b:
                facts.append(f"From the {a} you can walk into the {b}.")
    return facts


def home_corpus(homes: list, size: int, seed: int) -> list[str]:
    """`size` short paragraphs, each a few shuffled facts about one of `homes`, seeded."""
    if not homes:
        raise ValueError("the tiny LLM's pretraining corpus needs at least one home (the train split's)")
    rng = np.random.default_rng(seed)
    facts = [home_facts(h) for h in homes]
    corpus = []
    for _ in range(int(size)):
        f = facts[int(rng.integers(len(facts)))]
        pick = rng.permutation(len(f))[: int(rng.integers(2, 7))]
        corpus.append("In this home: " + " ".join(f[i] for i in sorted(pick)) if rng.random() < 0.3
                      else " ".join(f[i] for i in pick))
    return corpus


def default_corpus_homes() -> list:
    """The train split's homes of conf/sim/default.yaml: the corpus of a tiny LLM built outside a
    pipeline (tests, benchmarks); the `llm` stage passes its own train homes instead."""
    from omegaconf import OmegaConf
    from navllm.sim.episodes import split_seeds
    from navllm.sim.home import cached_home
    sim = OmegaConf.load(Path(__file__).resolve().parents[2] / "conf" / "sim" / "default.yaml")
    return [cached_home(s, sim.home) for s in split_seeds("train", sim)]


def build_tokenizer(texts: list[str], vocab_size: int):
    """A byte-level BPE tokenizer trained on `texts`, digits always single tokens."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Digits(individual_digits=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=SPECIAL_TOKENS,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(texts, trainer=trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", bos_token="<s>",
                                   eos_token="</s>", unk_token="<unk>")


def tiny_config_key(cfg) -> str:
    keys = ("seed", "vocab_size", "hidden_size", "intermediate_size", "num_layers", "num_heads",
            "max_position_embeddings", "corpus_size", "pretrain")
    sub = {k: _plain(_get(cfg, k)) for k in keys}
    sub["corpus"] = "homes-v1"  # the corpus kind: builds from the old answer corpus are not reused
    return hashlib.sha256(json.dumps(sub, sort_keys=True).encode()).hexdigest()[:16]


CORPUS_FILE = "pretrain_corpus.txt"  # the LM corpus, written beside the weights for inspection


def build_tiny_llm(out_dir, cfg, homes: list | None = None, log=print) -> Path:
    """Build, (optionally) LM-pretrain and save the tiny Llama LLM + tokenizer into out_dir.

    The LM corpus is `home_corpus(homes)` (homes: the train split's; None: `default_corpus_homes`).
    The tokenizer's vocabulary is also trained on the prompt paraphrases and the answer phrases
    (a real LLM's vocabulary covers these words too); the LM never reads an answer."""
    from transformers import LlamaConfig, LlamaForCausalLM
    from navllm.models.answers import SEGMENTS, format_action
    from navllm.models.prompt import HISTORY_BLOCKS, Prompter, encode_text
    out_dir = Path(out_dir)
    seed = int(_get(cfg, "seed", 0))
    homes = default_corpus_homes() if homes is None else homes
    corpus = home_corpus(homes, int(_get(cfg, "corpus_size", 2000)), seed)
    vocab_texts = list(corpus)
    for p in (Prompter(None, h) for h in HISTORY_BLOCKS):  # every paraphrase, block and goal
        vocab_texts += [p.render(g, np.full(6, 1 / 6), i) for i in range(len(p)) for g in range(6)]
    vocab_texts += ["".join(SEGMENTS)] + [format_action(a) for a in range(6)]
    tokenizer = build_tokenizer(vocab_texts, int(_get(cfg, "vocab_size", 512)))
    torch.manual_seed(seed)
    config = LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=int(_get(cfg, "hidden_size", 128)),
        intermediate_size=int(_get(cfg, "intermediate_size", 256)),
        num_hidden_layers=int(_get(cfg, "num_layers", 2)), num_attention_heads=int(_get(cfg, "num_heads", 4)),
        num_key_value_heads=int(_get(cfg, "num_heads", 4)),
        max_position_embeddings=int(_get(cfg, "max_position_embeddings", 512)),
        bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id, tie_word_embeddings=True, attention_dropout=0.0)
    model = route_linears(LlamaForCausalLM(config))
    pre = _get(cfg, "pretrain", {}) or {}
    steps = int(_get(pre, "steps", 0))
    if steps > 0:
        seqs = [[tokenizer.bos_token_id] + encode_text(tokenizer, text) + [tokenizer.eos_token_id]
                for text in corpus]
        lm_pretrain(model, seqs, steps, int(_get(pre, "batch_size", 16)), float(_get(pre, "lr", 3e-3)),
                    seed, tokenizer.pad_token_id, log)
    tmp = out_dir.with_name(out_dir.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp)
    tokenizer.save_pretrained(tmp)
    (tmp / CORPUS_FILE).write_text("\n".join(corpus) + "\n")
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    return out_dir


def lm_pretrain(model, seqs: list[list[int]], steps: int, batch_size: int, lr: float, seed: int,
                pad_id: int, log=print) -> list[float]:
    """Plain next-token training on token sequences (right padded), seeded; returns losses."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    model.train()
    losses = []
    for step in range(steps):
        idx = torch.randint(len(seqs), (batch_size,), generator=g).tolist()
        L = max(len(seqs[i]) for i in idx)
        ids = torch.full((batch_size, L), pad_id, dtype=torch.long)
        mask = torch.zeros(batch_size, L, dtype=torch.long)
        for r, i in enumerate(idx):
            ids[r, :len(seqs[i])] = torch.tensor(seqs[i])
            mask[r, :len(seqs[i])] = 1
        labels = ids.masked_fill(mask == 0, -100)
        lr_t = lr * min(1.0, (step + 1) / 20) * 0.5 * (1 + math.cos(math.pi * step / steps))
        for group in opt.param_groups:
            group["lr"] = lr_t
        loss = model(input_ids=ids, attention_mask=mask, labels=labels).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(loss.item())
        if log and (step % 100 == 0 or step == steps - 1):
            log(f"lm_pretrain step {step} loss {losses[-1]:.4f}")
    model.eval()
    return losses


# --------------------------------------------------------------------------- loading

def resolve_llm_path(cfg, cache_dir=".navllm_cache", log=print) -> Path:
    """The directory from_pretrained reads: llm.path, or for models/llm=tiny with no path a
    content-addressed build under <cache_dir>/llm_tiny/<key> (built on first use)."""
    name = _get(cfg, "name", "tiny")
    path = _get(cfg, "path")
    if path is not None:
        path = Path(path).expanduser()
        if not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"llm.path={str(path)!r} is not a transformers checkpoint directory (no config.json). "
                "Set llm.path to a local directory saved with save_pretrained (e.g. LLaMA-13B), "
                "or use models/llm=tiny to build the small local model.")
        return path
    if name != "tiny":
        raise ValueError(f"models/llm={name} needs llm.path: set llm.path=DIR to a local causal-LM checkpoint "
                         "(a directory with config.json, weights and tokenizer files)")
    out = Path(cache_dir) / "llm_tiny" / tiny_config_key(cfg)
    if not (out / "config.json").is_file():
        if log:
            log(f"building the tiny LLM into {out}")
        build_tiny_llm(out, cfg, log=log)
    return out


def load_llm(cfg, cache_dir=".navllm_cache", log=print):
    """(model, tokenizer) via AutoModelForCausalLM / AutoTokenizer.from_pretrained, eval mode,
    with `llm.trainable` applied and a pad token guaranteed."""
    from transformers import AutoModelForCausalLM, AutoTokenizer
    path = resolve_llm_path(cfg, cache_dir, log)
    dtype = getattr(torch, str(_get(cfg, "dtype", "float32")))
    # safetensors only (a .bin checkpoint would be unpickled) and never a hub download
    try:
        model = AutoModelForCausalLM.from_pretrained(path, dtype=dtype, use_safetensors=True,
                                                     local_files_only=True)
    except OSError as error:
        raise ValueError(f"llm.path={str(path)!r}: no safetensors weights could be loaded ({error}). navllm "
                         "loads safetensors only, never pickled .bin weights: convert the checkpoint "
                         "(save_pretrained(DIR, safe_serialization=True)) and point llm.path at it") from None
    tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
    if tokenizer.pad_token_id is None:
        tokenizer.pad_token = tokenizer.unk_token if tokenizer.unk_token is not None else tokenizer.eos_token
    if tokenizer.eos_token_id is None:
        raise ValueError(f"the tokenizer in llm.path={str(path)!r} has no eos token; answers need one to end")
    route_linears(model).eval()
    set_trainable(model, _get(cfg, "trainable", "projections"), _get(cfg, "lora", {}))
    return model, tokenizer


# --------------------------------------------------------------------------- trainable parts

class LoRALinear(nn.Module):
    """base(x) + (alpha / r) * B(A(dropout(x))); B starts at zero so the model is unchanged."""

    def __init__(self, base: nn.Linear, r: int = 8, alpha: float = 16.0, dropout: float = 0.0):
        super().__init__()
        self.base = base
        self.lora_A = nn.Parameter(torch.empty(r, base.in_features, dtype=base.weight.dtype))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, r, dtype=base.weight.dtype))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        self.scale = alpha / r
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        return self.base(x) + (self.dropout(x) @ self.lora_A.t() @ self.lora_B.t()) * self.scale


def add_lora(model: nn.Module, targets=("q_proj", "v_proj"), r: int = 8, alpha: float = 16.0,
             dropout: float = 0.0) -> int:
    """Wrap every nn.Linear whose name ends in one of `targets`; returns how many were wrapped."""
    found = [(name, m) for name, m in model.named_modules()
             if isinstance(m, nn.Linear) and name.split(".")[-1] in set(targets)]
    if not found:
        raise ValueError(f"llm.lora.targets={list(targets)} matched no Linear layer in the LLM; "
                         "name its attention projections (LLaMA: q_proj, v_proj)")
    for name, m in found:
        parent = model.get_submodule(name.rsplit(".", 1)[0]) if "." in name else model
        setattr(parent, name.split(".")[-1], LoRALinear(m, r, alpha, dropout))
    return len(found)


def set_trainable(model: nn.Module, mode: str, lora_cfg=None) -> nn.Module:
    if mode not in TRAINABLE:
        raise ValueError(f"llm.trainable={mode!r}; expected one of {TRAINABLE} "
                         "(projections: the paper's frozen LLM)")
    for p in model.parameters():
        p.requires_grad_(mode == "all")
    if mode == "lora":
        lora_cfg = lora_cfg or {}
        add_lora(model, tuple(_get(lora_cfg, "targets", ("q_proj", "v_proj"))), int(_get(lora_cfg, "r", 8)),
                 float(_get(lora_cfg, "alpha", 16.0)), float(_get(lora_cfg, "dropout", 0.0)))
        for name, p in model.named_parameters():
            p.requires_grad_("lora_" in name)
    return model


# --------------------------------------------------------------------------- inference: kept positions only

MIN_QUERIES = 8  # the last layer's fewest query positions (CPU attention over 1-3 queries rounds otherwise)


def compute_kept_positions_only(model) -> None:
    """Make a Llama model's last decoder layer compute only the positions whose logits a call
    keeps (`logits_to_keep`), in inference on the CPU. The layer's keys and values are still
    computed at every position (the cache needs them); its queries, attention, output
    projection and MLP run on the kept positions alone (and at least the last MIN_QUERIES), and
    the hidden states of the others are left at zero (the call's logits and cache are all that
    is read; hidden states are not returned). Constrained decoding keeps ~18 of ~220 positions
    per row: the LLM's forward then costs ~40% less.

    Exact on the CPU: every op of the layer is row-wise but the attention, and a CPU GEMM's row
    or a query's attention output does not depend on which other rows or queries are computed
    beside it, except for a single-row GEMM (a matrix-vector kernel) and attention over 1-3
    queries (another kernel), which MIN_QUERIES rules out (tests/test_llm.py compares logits
    and cache with the full layer). Not on CUDA, whose kernels may change with the row count;
    nor with gradients, a causal mask left implicit (no padding), or hidden states asked for.
    Other architectures are left as they are."""
    inner = getattr(model, "model", None)
    layers = getattr(inner, "layers", None)
    if not layers or type(layers[-1]).__name__ != "LlamaDecoderLayer" or getattr(model, "_kept_positions", False):
        return
    from transformers.models.llama.modeling_llama import apply_rotary_pos_emb
    from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS
    last = layers[-1]
    full_forward = last.forward
    state = {"keep": None}

    def before(module, args, kwargs):
        keep = kwargs.get("logits_to_keep", 0)
        state["keep"] = None
        if torch.is_grad_enabled() or kwargs.get("output_hidden_states") or module.device.type != "cpu":
            return
        if torch.is_tensor(keep) and keep.dim() == 1 or isinstance(keep, int) and keep > 0:
            state["keep"] = keep

    def after(module, args, kwargs, output):
        state["keep"] = None

    def forward(hidden_states, attention_mask=None, position_ids=None, cache=None, use_cache=False,
                position_embeddings=None, **kwargs):
        keep, B, L = state["keep"], hidden_states.shape[0], hidden_states.shape[1]
        if keep is not None:  # the kept positions and at least the last MIN_QUERIES, in order
            keep = torch.arange(max(0, L - keep), L) if isinstance(keep, int) else keep.cpu()
            keep = torch.unique(torch.cat([keep, torch.arange(max(0, L - MIN_QUERIES), L)]))
        if keep is None or len(keep) >= L or not torch.is_tensor(attention_mask) or attention_mask.dim() != 4 \
                or attention_mask.shape[2] != L or position_embeddings is None or kwargs.get("past_key_values"):
            return full_forward(hidden_states, attention_mask=attention_mask, position_ids=position_ids, cache=cache,
                                use_cache=use_cache, position_embeddings=position_embeddings, **kwargs)
        attn = last.self_attn
        normed = last.input_layernorm(hidden_states)
        heads = (B, L, -1, attn.head_dim)
        key = attn.k_proj(normed).view(heads).transpose(1, 2)
        value = attn.v_proj(normed).view(heads).transpose(1, 2)
        query = attn.q_proj(normed[:, keep]).view(B, len(keep), -1, attn.head_dim).transpose(1, 2)
        cos, sin = position_embeddings
        query, _ = apply_rotary_pos_emb(query, query, cos[:, keep], sin[:, keep])
        _, key = apply_rotary_pos_emb(key, key, cos, sin)
        if cache is not None:
            key, value = cache.update(key, value, attn.layer_idx, kwargs=kwargs)
        attention = ALL_ATTENTION_FUNCTIONS.get_interface(attn.config._attn_implementation, None)
        if attention is None:
            from transformers.models.llama.modeling_llama import eager_attention_forward as attention
        out, _ = attention(attn, query, key, value, attention_mask[:, :, keep], dropout=0.0, scaling=attn.scaling,
                           **kwargs)
        out = attn.o_proj(out.reshape(B, len(keep), -1).contiguous())
        h = hidden_states[:, keep] + out
        h = h + last.mlp(last.post_attention_layernorm(h))
        full = hidden_states.new_zeros(hidden_states.shape)
        full[:, keep] = h
        return full

    last.forward = forward
    model.register_forward_pre_hook(before, with_kwargs=True)
    model.register_forward_hook(after, with_kwargs=True)
    model._kept_positions = True
