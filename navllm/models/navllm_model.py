"""NavLLM: frozen observation encoder + history tokens + text prompt + LLM (paper Fig. 2).

    obs rgb --ObsEncoder (frozen)--> (B, 32, Dq) --Linear--> 32 observation tokens
    history --HistoryProjector (Q-Former, 32 queries) + Linear--> 32 history tokens
    prompt text (goal, suggested probabilities) + soft tokens --splice--> LLM --> answer

History sources (`model.history`):
  collector        the frozen IL policy's GRU features (B, Dh) (or a sequence (B, T, Dh)) and
                   its action distribution (printed in the prompt as ActionProb) -- the paper.
  consecutive_obs  the last `model.window` (15) observations, `model.consecutive_tokens_per_frame`
                   (K, default 4) tokens each: the frame's 32 query features average-pooled
                   into K groups, each with the step's GPS, compass (cos, sin), previous action
                   (one-hot, 0 = episode start), its slot k (one-hot) and its age in the window,
                   (B, W*K, Dq + 11 + K + 1) -> the same Q-Former projector. No ActionProb.
  none             image tokens only (the no_ft variant).
Output forms (`model.output`): `distribution` (the paper's sentence) or `action` (a phrase).

Batch (dict; tensors or numpy, leading axis B):
  goal (B,) int                      objectgoal category
  rgb (B, H, W, 3) uint8 | obs_features (B, 32, Dq)   current frame or its encoder features
  collector:        history_features (B, Dh) | (B, T, Dh) [+ history_mask (B, T)],
                    suggested_probs (B, 6)  (softmax of the IL policy's logits, P_SOTA)
                    -- from navllm.models.il_policy: PolicyOutput.features / ILAgent.last_features
                    and softmax(PolicyOutput.logits); the IL policy stays frozen (caller's module)
  consecutive_obs:  window_features (B, W, 32, Dq) | window_rgb (B, W, H, W, 3),
                    window_gps (B, W, 2), window_compass (B, W, 1),
                    window_prev_action (B, W) int (0 = start, a + 1 after action a),
                    window_mask (B, W) bool (False = padding before the episode start)
  training:         target_probs (B, 6) (navllm.models.targets.mix_targets) [+ target_action (B,)
                    for the action form; default argmax of target_probs]
  optional:         paraphrase (B,) int; default: sampled by the module's seeded RNG when
                    training, 0 (the paper's prompt) in evaluation (`act`).

API:
  NavLLM(cfg_model, llm, tokenizer, obs_encoder=None, obs_dim=None, history_dim=None, prompt_cfg=None)
  .forward(batch) -> scalar loss (cross-entropy on the answer tokens only)
  .act(batch, decode=None) -> NavLLMOutput(actions (B,), probs (B, 6), parse_failures, failed, texts)
       decode: `constrained` (default; forced template + greedy digits, or exact phrase scoring),
       `expected` (the distribution form: each number's expected value under the model's digit
       distributions, navllm.models.decoding; the action form scores phrases as constrained)
       or `generate` (transformers' generate + the text parser)
  .soft_tokens(batch), .prompts(batch, training), .splice(batch, answers, padding_side)  building blocks
  .trainable_state_dict() / .load_trainable(state); save_trainable(model, path) / load_trainable(model, path)
  ObsWindow: the per-env rolling buffer the evaluation agent feeds consecutive_obs with.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

from omegaconf import MISSING

import numpy as np
import torch
from torch import nn

from navllm.models.answers import (choose_actions, format_action, format_distribution, parse_answers,
                                   round_hundredths)
from navllm.models.decoding import (AnswerTemplate, FixedBatch, PrefixCache, answer_length, decode_distribution,
                                    digit_distributions, expected_hundredths, fixed_batches, generate_answers,
                                    score_actions)
from navllm.models.llm import compute_kept_positions_only
from navllm.models.onednn_linear import route_linears
from navllm.models.prompt import HISTORY_BLOCKS, Prompter, splice
from navllm.models.targets import DIRECT_TARGETS, check_mix_weight
from navllm.sim.actions import NUM_ACTIONS
from navllm.checkpoints import load_weights, save_weights
from navllm.devices import autocast

OUTPUTS = ("distribution", "action")
DECODES = ("constrained", "expected", "generate")
STEP_EXTRA = 2 + 2 + NUM_ACTIONS + 1  # gps, compass cos/sin, previous action one-hot (0 = start)


@dataclass
class HistoryQFormerConfig:
    hidden_size: int = MISSING
    num_layers: int = MISSING
    num_heads: int = MISSING
    intermediate_size: int = MISSING


@dataclass
class NavLLMConfig:
    """cfg.model's types and ranges (conf/models/navllm/default.yaml holds the values)."""

    KEY = "model"

    name: str = MISSING
    history: str = MISSING
    output: str = MISSING
    decode: str = MISSING
    mix_weight: float = MISSING
    collision_check: bool = MISSING
    direct_target: str = MISSING
    finetune: bool = MISSING
    num_query_tokens: int = MISSING
    window: int = MISSING
    consecutive_tokens_per_frame: int = MISSING
    seed: int = MISSING
    history_qformer: HistoryQFormerConfig = MISSING

    def __post_init__(self) -> None:
        try:
            check_mix_weight(self.mix_weight)  # the rule the targets apply
        except ValueError as error:
            raise ValueError(f"model.mix_weight={self.mix_weight}: must be a weight in [0, 1]. Fix: "
                             f"{str(error).split('; ', 1)[-1]}") from None
        for key, allowed in (("history", tuple(HISTORY_BLOCKS)), ("output", OUTPUTS), ("decode", DECODES),
                             ("direct_target", DIRECT_TARGETS)):
            if getattr(self, key) not in allowed:
                raise ValueError(f"model.{key}={getattr(self, key)!r}: not one of {', '.join(allowed)}; "
                                 f"set model.{key}={allowed[0]}")
        for key in ("num_query_tokens", "window", "consecutive_tokens_per_frame"):
            if getattr(self, key) < 1:
                raise ValueError(f"model.{key}={getattr(self, key)}: must be >= 1")


def _get(cfg, key, default=None):
    value = cfg.get(key, default) if hasattr(cfg, "get") else getattr(cfg, key, default)
    return default if value is None else value


def _t(x, device, dtype=None):
    x = x if torch.is_tensor(x) else torch.as_tensor(np.asarray(x))
    return x.to(device=device, dtype=dtype) if dtype is not None else x.to(device)


class HistoryProjector(nn.Module):
    """History features (B, Dh) or (B, T, Dh) -> Q-Former (32 queries, cross-attending the
    features) -> Linear -> (B, 32, out_dim) tokens."""

    def __init__(self, in_dim: int, out_dim: int, num_queries: int = 32, hidden_size: int = 128,
                 num_layers: int = 2, num_heads: int = 4, intermediate_size: int = 256):
        super().__init__()
        from transformers import Blip2QFormerConfig, Blip2QFormerModel
        cfg = Blip2QFormerConfig(hidden_size=hidden_size, num_hidden_layers=num_layers,
                                 num_attention_heads=num_heads, intermediate_size=intermediate_size,
                                 encoder_hidden_size=in_dim, cross_attention_frequency=1,
                                 hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0)
        self.qformer = Blip2QFormerModel(cfg)
        self.queries = nn.Parameter(torch.randn(1, num_queries, hidden_size) * 0.02)
        self.proj = nn.Linear(hidden_size, out_dim)

    def forward(self, features, mask=None):
        if features.dim() == 2:
            features = features[:, None]
        if mask is None:
            mask = torch.ones(features.shape[:2], dtype=torch.long, device=features.device)
        q = self.queries.expand(features.shape[0], -1, -1)
        out = self.qformer(query_embeds=q, encoder_hidden_states=features.float(),
                           encoder_attention_mask=mask.long()).last_hidden_state
        return self.proj(out)


@dataclass
class NavLLMOutput:
    actions: np.ndarray      # (B,) int64
    probs: np.ndarray        # (B, 6) the distribution the action is the most likely of (ties: answers.py)
    failed: np.ndarray       # (B,) bool: malformed answer, fallback used
    texts: list              # the answers as text
    parse_failures: int = 0
    cents: np.ndarray | None = None  # (B, 6) the greedy digits' hundredths (distribution form, constrained/expected)
    digit_probs: np.ndarray | None = None  # (B, 18, 10) each digit position's distribution (decode=expected)


def _llm_autocast(method):
    """Run `method` under bf16 autocast on CUDA when `llm_autocast` (the `llm.autocast` key)."""
    @functools.wraps(method)
    def wrapped(self, *args, **kwargs):
        with autocast(self.device, self.llm_autocast):
            return method(self, *args, **kwargs)
    return wrapped


class NavLLM(nn.Module):
    llm_autocast = True  # bf16 autocast on CUDA (set from llm.autocast); nothing changes on the CPU
    def __init__(self, cfg, llm, tokenizer, obs_encoder=None, obs_dim: int | None = None,
                 history_dim: int | None = None, prompt_cfg=None):
        super().__init__()
        self.history = _get(cfg, "history", "collector")
        self.output = _get(cfg, "output", "distribution")
        self.decode = _get(cfg, "decode", "constrained")
        self.direct_target = _get(cfg, "direct_target", "demo")  # what the action form learns (finetune)
        for key, value, allowed in (("model.history", self.history, tuple(HISTORY_BLOCKS)),
                                    ("model.output", self.output, OUTPUTS), ("model.decode", self.decode, DECODES),
                                    ("model.direct_target", self.direct_target, DIRECT_TARGETS)):
            if value not in allowed:
                raise ValueError(f"{key}={value!r}; expected one of {allowed}")
        self.llm, self.tokenizer = llm, tokenizer
        compute_kept_positions_only(llm)  # decoding reads ~18 positions' logits: exact, ~40% less LLM time
        self.obs_encoder = obs_encoder.freeze() if obs_encoder is not None else None
        obs_dim = obs_encoder.dim if obs_encoder is not None else obs_dim
        if obs_dim is None:
            raise ValueError("NavLLM needs the observation feature width: pass obs_encoder or obs_dim")
        self.obs_dim, self.window = int(obs_dim), int(_get(cfg, "window", 15))
        n_q = int(_get(cfg, "num_query_tokens", 32))
        self.frame_tokens = int(_get(cfg, "consecutive_tokens_per_frame", 4))
        if not 1 <= self.frame_tokens <= n_q:
            raise ValueError(f"model.consecutive_tokens_per_frame={self.frame_tokens}: must be in 1..{n_q} "
                             "(tokens pooled from a frame's query features; the paper's reading: 4 or more)")
        d_llm = llm.get_input_embeddings().weight.shape[1]
        q = _get(cfg, "history_qformer", {})
        qkw = dict(num_queries=n_q, hidden_size=int(_get(q, "hidden_size", 128)),
                   num_layers=int(_get(q, "num_layers", 2)), num_heads=int(_get(q, "num_heads", 4)),
                   intermediate_size=int(_get(q, "intermediate_size", 256)))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(_get(cfg, "seed", 0)))
            self.obs_proj = nn.Linear(self.obs_dim, d_llm)
            self.hist_proj = None
            if self.history == "collector":
                if history_dim is None:
                    raise ValueError("model.history=collector needs history_dim (the IL policy's feature width)")
                self.hist_proj = HistoryProjector(int(history_dim), d_llm, **qkw)
            elif self.history == "consecutive_obs":
                self.hist_proj = HistoryProjector(self.obs_dim + STEP_EXTRA + self.frame_tokens + 1, d_llm, **qkw)
        self.prompter = Prompter(prompt_cfg, self.history)
        self.template = AnswerTemplate(tokenizer)
        self.prefix_cache = PrefixCache(llm)  # the prompts' leading text, computed once (act, constrained)
        self.rng = np.random.default_rng(int(_get(cfg, "seed", 0)))
        route_linears(self)  # its projections (the LLM and encoder route themselves): navllm.models.onednn_linear

    # ------------------------------------------------------------------ building blocks
    @property
    def device(self):
        return self.obs_proj.weight.device

    def train(self, mode: bool = True):
        super().train(mode)
        if hasattr(self, "prefix_cache"):
            self.prefix_cache.clear()  # training changes the weights the cached keys/values came from
        if self.obs_encoder is not None:
            self.obs_encoder.eval()  # frozen, always
        return self

    @torch.no_grad()
    def obs_features(self, rgb) -> torch.Tensor:
        if self.obs_encoder is None:
            raise ValueError("the batch has rgb but NavLLM was built without an obs_encoder; pass obs_features")
        return self.obs_encoder(rgb)

    def _current_features(self, batch):
        if "obs_features" in batch:
            return _t(batch["obs_features"], self.device, torch.float32)
        return self.obs_features(batch["rgb"]).float()

    def _window_tokens(self, batch):
        dev = self.device
        if "window_features" in batch:
            feats = _t(batch["window_features"], dev, torch.float32)
        else:
            rgb = _t(batch["window_rgb"], dev)
            B, W = rgb.shape[:2]
            feats = self.obs_features(rgb.flatten(0, 1)).float().view(B, W, *self.obs_encoder.query_tokens.shape[1:])
        B, W, Q, D = feats.shape
        K = self.frame_tokens
        compass = _t(batch["window_compass"], dev, torch.float32).view(B, W, 1)
        prev = _t(batch["window_prev_action"], dev, torch.long).view(B, W)
        step = torch.cat([_t(batch["window_gps"], dev, torch.float32).view(B, W, 2), torch.cos(compass),
                          torch.sin(compass), nn.functional.one_hot(prev.clamp(0, NUM_ACTIONS), NUM_ACTIONS + 1).float(),
                          (W - 1 - torch.arange(W, device=dev, dtype=torch.float32)).div(W).expand(B, W)[..., None]],
                         dim=-1)                                                          # (B, W, 12): age last
        # K tokens per frame: its Q query features average-pooled into K contiguous groups
        pooled = nn.functional.adaptive_avg_pool1d(feats.reshape(B * W, Q, D).transpose(1, 2), K)
        pooled = pooled.transpose(1, 2).reshape(B, W, K, D)
        slot = torch.eye(K, device=dev).expand(B, W, K, K)                                # which of the K tokens
        tokens = torch.cat([pooled, step[:, :, None].expand(B, W, K, step.shape[-1]), slot], dim=-1)
        mask = _t(batch["window_mask"], dev).bool() if "window_mask" in batch else torch.ones(B, W, dtype=torch.bool,
                                                                                               device=dev)
        mask = mask.clone()
        mask[mask.sum(1) == 0, -1] = True  # never an empty window
        mask = mask[:, :, None].expand(B, W, K).reshape(B, W * K)
        return self.hist_proj(tokens.reshape(B, W * K, -1), mask.long())

    def soft_tokens(self, batch) -> dict[str, torch.Tensor]:
        dtype = self.llm.get_input_embeddings().weight.dtype
        soft = {"image": self.obs_proj(self._current_features(batch)).to(dtype)}
        if self.history == "collector":
            feats = _t(batch["history_features"], self.device, torch.float32)
            mask = batch.get("history_mask")
            soft["history"] = self.hist_proj(feats, None if mask is None else _t(mask, self.device)).to(dtype)
        elif self.history == "consecutive_obs":
            soft["history"] = self._window_tokens(batch).to(dtype)
        return soft

    def prompts(self, batch, training: bool) -> list[str]:
        goals = np.asarray(batch["goal"].cpu() if torch.is_tensor(batch["goal"]) else batch["goal"]).reshape(-1)
        if "paraphrase" in batch:
            idx = np.asarray(batch["paraphrase"]).reshape(-1)
        else:
            idx = self.prompter.sample_index(self.rng, len(goals)) if training else np.zeros(len(goals), int)
        probs = None
        if self.history == "collector":
            probs = batch["suggested_probs"]
            probs = np.asarray(probs.detach().cpu() if torch.is_tensor(probs) else probs, dtype=np.float64)
        return self.prompter.render_batch(goals, probs, idx)

    def splice(self, batch, answers=None, padding_side="right", training=False):
        return splice(self.tokenizer, self.llm.get_input_embeddings(), self.prompts(batch, training),
                      self.soft_tokens(batch), answers, padding_side)

    def answer_ids(self, batch) -> list[list[int]]:
        probs = np.asarray(_t(batch["target_probs"], "cpu", torch.float64))
        if self.output == "distribution":
            return [self.template.encode_distribution(p) for p in probs]
        actions = np.asarray(batch["target_action"]).reshape(-1) if "target_action" in batch else probs.argmax(1)
        return [self.template.encode_action(int(a)) for a in actions]

    # ------------------------------------------------------------------ training / acting
    @_llm_autocast
    def forward(self, batch) -> torch.Tensor:
        """The mean cross-entropy of the answer tokens (the LLM's own causal-LM loss). The output
        head runs on the answer positions only: the prompt's 2/3 of the positions need no logits."""
        sp = self.splice(batch, self.answer_ids(batch), "right", training=True)
        hidden = self.llm.get_decoder()(inputs_embeds=sp.inputs_embeds, attention_mask=sp.llm_mask,
                                        position_ids=sp.position_ids).last_hidden_state
        labels = sp.labels[:, 1:]                  # position t predicts token t + 1
        answer = labels != -100
        logits = self.llm.get_output_embeddings()(hidden[:, :-1][answer])
        return nn.functional.cross_entropy(logits.float(), labels[answer])

    @torch.no_grad()
    @_llm_autocast
    def act(self, batch, decode: str | None = None, rows: int | None = None,
            proposal: np.ndarray | None = None) -> NavLLMOutput:
        """rows (constrained decoding): the LLM runs on fixed_batches of `rows` rows, so that a
        row's answer does not depend on the other rows (the evaluation agent's setting; the
        caller pads the batch itself for the encoders' sake, see NavLLMAgent).
        proposal: (B, 6) hundredths that constrained decoding guesses first (it changes how many
        forwards the exact digits take, not the digits); default the suggestion, else zeros."""
        decode = decode or self.decode
        if decode not in DECODES:
            raise ValueError(f"model.decode={decode!r}; expected one of {DECODES}")
        fallback = batch.get("suggested_probs")
        fallback = None if fallback is None else np.asarray(_t(fallback, "cpu", torch.float64))
        sp = self.splice(batch, None, "left")
        tok = self.tokenizer
        if decode == "generate":
            n = answer_length(self.template) + 2 if self.output == "distribution" else \
                max(len(a) for a in self.template.action_ids) + 2
            texts = generate_answers(self.llm, tok, sp.inputs_embeds, sp.attention_mask, n)
            parsed = parse_answers(texts, self.output, fallback)
            return NavLLMOutput(parsed.actions, parsed.probs, parsed.failed, texts, parsed.failures)
        B = len(sp.text_prefixes)
        if rows is None:  # one batch as spliced
            parts = [FixedBatch(np.arange(B), sp.inputs_embeds, sp.attention_mask, sp.text_prefixes, None)]
        else:
            parts = fixed_batches(sp.inputs_embeds, sp.attention_mask, sp.text_prefixes, rows)
        if self.output == "distribution":
            if proposal is None and fallback is not None:
                proposal = np.stack([round_hundredths(p) for p in fallback])
            texts, cents = [""] * B, np.zeros((B, NUM_ACTIONS), np.int64)
            digit_probs = np.zeros((B, self.template.n_digits, 10)) if decode == "expected" else None
            for part in parts:
                pad = part.inputs_embeds.shape[0] - len(part.index)
                rows_of = np.concatenate([part.index, np.repeat(part.index[:1], pad)])  # as FixedBatch pads
                res = decode_distribution(self.llm, part.inputs_embeds, part.attention_mask, self.template,
                                          None if proposal is None else proposal[rows_of], self.prefix_cache,
                                          part.text_prefixes, part.prefix_end, fixed_shape=rows is not None)
                n = len(part.index)
                if decode == "expected":
                    probs = digit_distributions(self.llm, part.inputs_embeds, part.attention_mask, self.template,
                                                res["digits"])
                    digit_probs[part.index] = probs[:n].double().cpu().numpy()
                    for j, b in enumerate(part.index):  # the expected numbers, renormalised, as a sentence
                        texts[b] = format_distribution(expected_hundredths(probs[j:j + 1])[0].double().cpu().numpy())
                else:
                    for j, b in enumerate(part.index):
                        texts[b] = tok.decode(res["ids"][j], skip_special_tokens=True)
                cents[part.index] = res["cents"][:n].cpu().numpy()
            parsed = parse_answers(texts, "distribution", fallback)  # same numbers, same fallback rule
            return NavLLMOutput(parsed.actions, parsed.probs, parsed.failed, texts, parsed.failures, cents,
                                digit_probs)
        scores = torch.zeros(B, NUM_ACTIONS)
        for part in parts:
            scores[torch.as_tensor(part.index)] = score_actions(
                self.llm, part.inputs_embeds, part.attention_mask, self.template, self.prefix_cache,
                part.text_prefixes, part.prefix_end)[:len(part.index)].float().cpu()
        probs = scores.softmax(-1).double().cpu().numpy()
        actions = choose_actions(scores.double().cpu().numpy(), fallback)  # the same tie rule
        texts = [format_action(int(a)) for a in actions]
        return NavLLMOutput(actions, probs, np.zeros(len(actions), bool), texts, 0)

    # ------------------------------------------------------------------ persistence
    def projection_parameters(self) -> list[nn.Parameter]:
        return list(self.obs_proj.parameters()) + (list(self.hist_proj.parameters()) if self.hist_proj else [])

    def trainable_parameters(self) -> list[nn.Parameter]:
        """What fine-tuning optimises: the projections plus whatever llm.trainable unfroze."""
        return self.projection_parameters() + [p for p in self.llm.parameters() if p.requires_grad]

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """Projections + the LLM tensors llm.trainable unfroze (LoRA adapters, or all)."""
        llm_names = {f"llm.{n}" for n, p in self.llm.named_parameters() if p.requires_grad}
        return {k: v.detach().contiguous() for k, v in self.state_dict().items()
                if k.startswith(("obs_proj.", "hist_proj.")) or k in llm_names}

    def load_trainable(self, state: dict[str, torch.Tensor]):
        missing = [k for k in state if k not in self.state_dict()]
        if missing:
            raise ValueError(f"checkpoint has tensors this NavLLM lacks (different model/llm config?): {missing[:5]}")
        self.load_state_dict(state, strict=False)
        self.prefix_cache.clear()
        return self


def save_trainable(model: NavLLM, path) -> None:
    save_weights(path, model.trainable_state_dict())


def load_trainable(model: NavLLM, path) -> NavLLM:
    return model.load_trainable(load_weights(path))


class ObsWindow:
    """Rolling per-env buffer of the last `window` steps for model.history=consecutive_obs.

    start(env) empties env's window (an episode begins); push(envs, features (n, 32, Dq), gps
    (n, 2), compass (n, 1)) appends a step for each env in `envs` and returns the batch entries
    window_* of those envs; record(envs, actions) after acting stores their previous action."""

    def __init__(self, num_envs: int, window: int = 15):
        self.n, self.w = num_envs, window
        self.feats = None
        self.gps = np.zeros((num_envs, window, 2), np.float32)
        self.compass = np.zeros((num_envs, window, 1), np.float32)
        self.prev = np.zeros((num_envs, window), np.int64)
        self.mask = np.zeros((num_envs, window), bool)
        self.last_action = np.zeros(num_envs, np.int64)  # 0 = episode start, else a + 1

    def start(self, env: int) -> None:
        self.gps[env], self.compass[env], self.prev[env], self.mask[env] = 0.0, 0.0, 0, False
        if self.feats is not None:
            self.feats[env] = 0.0
        self.last_action[env] = 0

    def push(self, envs, features, gps, compass) -> dict:
        envs = np.asarray(envs, np.int64).reshape(-1)
        f = features.detach().cpu() if torch.is_tensor(features) else torch.as_tensor(features)
        if self.feats is None:
            self.feats = torch.zeros((self.n, self.w, *f.shape[1:]))
        rows = torch.as_tensor(envs)
        for arr in (self.gps, self.compass, self.prev, self.mask):
            arr[envs] = np.roll(arr[envs], -1, axis=1)
        self.feats[rows] = torch.roll(self.feats[rows], -1, dims=1)
        self.feats[rows, -1] = f
        self.gps[envs, -1], self.compass[envs, -1] = np.asarray(gps), np.asarray(compass)
        self.prev[envs, -1], self.mask[envs, -1] = self.last_action[envs], True
        return {"window_features": self.feats[rows].clone(), "window_gps": self.gps[envs],
                "window_compass": self.compass[envs], "window_prev_action": self.prev[envs],
                "window_mask": self.mask[envs]}

    def record(self, envs, actions) -> None:
        self.last_action[np.asarray(envs, np.int64).reshape(-1)] = np.asarray(actions, np.int64) + 1
