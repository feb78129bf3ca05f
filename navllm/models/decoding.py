"""Decoding the answer: constrained (fast, exact) and naive (transformers' generate).

The distribution answer has a fixed template in which only the digits vary:

    [SEG0] d . d d [SEG1] d . d d ... [SEG5] d . d d </s>

`AnswerTemplate` tokenises the fixed pieces once (SEGMENTS from navllm.models.answers, the
".", the eos) and is also what encodes training targets (`encode_*`), so training and
decoding agree on the token sequence by construction (for any tokenizer).

Evaluation decodes `fixed_batches` with `fixed_shape=True`: every forward's shape depends only
on the batch size and each row's own prompt lengths, so a row's digits are the same bits
whatever rows it is decoded with (the NavLLM agent's results then do not depend on num_envs).

`decode_distribution` never generates the fixed text: it guesses the 18 digits (the history
collector's suggestion when given -- the model mostly copies it -- else zeros), feeds the
prompt and the whole guessed answer in one forward, and reads the greedy digit (argmax over
the ten digit tokens) at every digit position. Per row, the digits are exact up to and
including the first position where the guess was wrong (everything before it was right);
the rest is re-guessed with the predictions just made (Jacobi iteration) and re-verified
from the first changed token on, reusing the KV cache (a DynamicCache, passed as `cache=`,
formerly `past_key_values`, cropped back to the last token still right). Each forward fixes
at least one more digit, so at most 18 forwards; typically 2-4 (and 1 when the guess is
right) instead of ~60 single-token steps, batched over envs.
Exactness: this is greedy decoding restricted to digits at digit positions with the template
forced elsewhere; whenever greedy `generate` follows the template on a prompt (every forced
token is the argmax at its step, every digit position's argmax is a digit), both select the
same tokens, hence the same numbers and action (`same_actions` in navllm.bench.decode).
Position ids follow generate's rule (cumsum(attention_mask) - 1). Floating-point sums differ
between one-token and many-token forwards in the last bits, so an exact tie could in
principle break differently.

`decode=expected` reads what the model means rather than its greedy digits: two decimals
written greedily digit by digit can say "0.0x" for STOP while most of the model's mass on the
tenths digit lies on 3 and above (spread over several digits, none beating 0). After the
greedy digits, one more forward (`digit_distributions`) gives every digit position's
distribution, and each number becomes its expected value (`expected_hundredths`), renormalised
as parsing normalises the six printed numbers.

`score_actions` (direct-action form) scores the six phrases exactly: log p(phrase + eos |
prompt) summed over tokens, from one prefill and one forward over all 6 candidates per env
(the cache repeated 6x); the answer is the best-scoring phrase (ties: answers.choose_action).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import torch

from navllm.models.answers import SEGMENTS, round_hundredths
from navllm.models.prompt import encode_text
from navllm.sim.actions import ACTION_NAMES, NUM_ACTIONS

DIGITS_PER_NUMBER = 3  # d.dd


class AnswerTemplate:
    """Token-level answer template for one tokenizer."""

    def __init__(self, tokenizer):
        self.tokenizer = tokenizer
        self.eos_id = tokenizer.eos_token_id
        self.digit_ids = []
        for d in "0123456789":
            ids = encode_text(tokenizer, d)
            if len(ids) != 1:
                raise ValueError(f"the tokenizer splits the digit {d!r} into {ids}; constrained decoding needs "
                                 "one token per digit (LLaMA's and the tiny tokenizer do this)")
            self.digit_ids.append(ids[0])
        dot = encode_text(tokenizer, ".")
        # pieces: list of fixed token-id lists; a digit slot sits between consecutive pieces
        # following this layout: SEG_i | d | "." | d | d | SEG_i+1 ... | d | eos
        self.pieces: list[list[int]] = []
        for seg in SEGMENTS:
            self.pieces += [encode_text(tokenizer, seg), dot, []]  # SEG d "." d (nothing) d
        self.pieces.append([self.eos_id])
        self.n_digits = len(self.pieces) - 1  # 18
        self.action_ids = [encode_text(tokenizer, name) + [self.eos_id] for name in ACTION_NAMES]
        # answer index of each digit token
        self.digit_positions, at = [], len(self.pieces[0])
        for piece in self.pieces[1:]:
            self.digit_positions.append(at)
            at += 1 + len(piece)
        if self.digit_positions[0] == 0:
            raise ValueError("the answer template must start with fixed text before the first digit")

    # ------------------------------------------------------------------ encoding targets
    def encode_cents(self, cents) -> list[int]:
        """Answer ids for six numbers in hundredths (each 0..100 -> d.dd)."""
        digits = []
        for c in np.asarray(cents, dtype=np.int64):
            digits += [int(c) // 100, (int(c) // 10) % 10, int(c) % 10]
        ids = list(self.pieces[0])
        for k, d in enumerate(digits):
            ids += [self.digit_ids[d]] + self.pieces[k + 1]
        return ids

    def encode_distribution(self, p) -> list[int]:
        return self.encode_cents(round_hundredths(p))

    def encode_action(self, action: int) -> list[int]:
        return list(self.action_ids[int(action)])

    def encode_text(self, text: str) -> list[int]:
        """Answer ids for an answer string: the template for a distribution sentence, the
        phrase ids for an action phrase, else plain tokenisation; always ends with eos."""
        if text in ACTION_NAMES:
            return self.encode_action(ACTION_NAMES.index(text))
        numbers = re.findall(r"(\d)\.(\d)(\d)", text)
        if len(numbers) == NUM_ACTIONS and text.startswith(SEGMENTS[0]):
            return self.encode_cents([int(a) * 100 + int(b) * 10 + int(c) for a, b, c in numbers])
        return encode_text(self.tokenizer, text) + [self.eos_id]

    def digits_from_cents(self, cents: torch.Tensor) -> torch.Tensor:
        """(B, 6) hundredths (0..999) -> (B, 18) digit values."""
        return torch.stack([cents // 100, (cents // 10) % 10, cents % 10], dim=-1).flatten(1)

    def cents_from_digits(self, digits: torch.Tensor) -> torch.Tensor:
        """(B, 18) digit values -> (B, 6) hundredths."""
        d = digits.view(digits.shape[0], NUM_ACTIONS, DIGITS_PER_NUMBER)
        return d[..., 0] * 100 + d[..., 1] * 10 + d[..., 2]


def _positions(attention_mask: torch.Tensor) -> torch.Tensor:
    return (attention_mask.cumsum(-1) - 1).clamp(min=0) * attention_mask


def _cache(model):
    from transformers import DynamicCache
    return DynamicCache(config=model.config)


def _crop(cache, length: int) -> None:
    extra = cache.get_seq_length() - length
    if extra > 0:
        cache.crop(-extra)


@dataclass
class FixedBatch:
    """Rows `index` of a spliced batch, laid out at a shape that depends on nothing but `rows` and
    the rows' own lengths (see fixed_batches)."""
    index: np.ndarray              # (n,) rows of the spliced batch, n <= rows
    inputs_embeds: torch.Tensor    # (rows, P + R, D): rows n.. repeat row 0 (padding rows)
    attention_mask: torch.Tensor   # (rows, P + R)
    text_prefixes: list            # rows lists of token ids
    prefix_end: int                # P: every row's text prefix ends at this column


def fixed_batches(inputs_embeds, attention_mask, text_prefixes, rows: int, step: int = 16) -> list[FixedBatch]:
    """A left-padded spliced batch regrouped so that each row computes the same numbers whatever
    the other rows are (evaluation: an episode's answers must not depend on num_envs or on the
    episodes beside it).

    A forward over another shape can round differently in the last bits (a GEMM over more rows,
    attention over more padding columns), enough to flip a greedy digit now and then. So each
    row is laid out by its own lengths only: its text prefix (the text before the first soft
    token, which the PrefixCache holds) right-aligned in P columns and the rest of its prompt
    right-aligned in R columns after them, P and R its own lengths rounded up to `step`; rows
    with the same (P, R) go together, `rows` at a time, the missing rows filled with copies of
    the first. Padding columns are masked out, and position ids count real tokens only."""
    L = inputs_embeds.shape[1]
    n_real = attention_mask.sum(1).tolist()
    groups: dict[tuple, list] = {}
    for b, (n, prefix) in enumerate(zip(n_real, text_prefixes)):
        p, r = len(prefix), n - len(prefix)
        key = (-(-max(p, 1) // step) * step, -(-r // step) * step)
        groups.setdefault(key, []).append(b)
    out = []
    for (P, R), members in sorted(groups.items()):
        for lo in range(0, len(members), rows):
            index = members[lo:lo + rows]
            embeds = inputs_embeds.new_zeros(rows, P + R, inputs_embeds.shape[2])
            mask = attention_mask.new_zeros(rows, P + R)
            for j, b in enumerate(index + [index[0]] * (rows - len(index))):
                p, n = len(text_prefixes[b]), n_real[b]
                real = inputs_embeds[b, L - n:]
                embeds[j, P - p:P], mask[j, P - p:P] = real[:p], 1
                embeds[j, P + R - (n - p):], mask[j, P + R - (n - p):] = real[p:], 1
            prefixes = [text_prefixes[b] for b in index] + [text_prefixes[index[0]]] * (rows - len(index))
            out.append(FixedBatch(np.array(index), embeds, mask, prefixes, P))
    return out


class PrefixCache:
    """Keys and values of prompt prefixes, computed once per distinct prefix, then reused.

    Every prompt begins with text up to its first soft token ("###Human: Imagine you are a
    robot, ... to find <Goal>chair</Goal>. With current observation <Img>"); in evaluation
    (fixed paraphrase) that text is the same at every step, one per goal category. Its keys and
    values depend only on those tokens and their positions (0, 1, ...: position ids count real
    tokens), so they are computed once, alone, and copied into each batch's cache instead of
    being recomputed: exact up to the last bits of float sums. Entries go stale when the LLM's
    weights change: NavLLM clears its cache whenever train()/eval() switches mode or weights load.
    """

    def __init__(self, model, max_entries: int = 64):
        self.model, self.max_entries, self.entries = model, max_entries, {}

    def clear(self) -> None:
        self.entries.clear()

    def _kv(self, ids: tuple) -> list:
        kv = self.entries.get(ids)
        if kv is None:
            if len(self.entries) >= self.max_entries:
                self.entries.pop(next(iter(self.entries)))  # oldest first
            device = self.model.get_input_embeddings().weight.device
            cache = _cache(self.model)
            embeds = self.model.get_input_embeddings()(torch.tensor([ids], device=device))
            self.model(inputs_embeds=embeds, position_ids=torch.arange(len(ids), device=device)[None],
                       cache=cache, use_cache=True, logits_to_keep=1)
            kv = self.entries[ids] = [(layer.keys, layer.values) for layer in cache.layers]
        return kv

    @torch.no_grad()
    def batch(self, text_prefixes: list, attention_mask: torch.Tensor, prefix_end: int | None = None):
        """(cache, K): a cache holding columns [0, K) of a left-padded batch, where K is the first
        column that is not prefix text in every row (each row: leading padding, then its prefix);
        with `prefix_end` (a FixedBatch's), K = prefix_end and every row's prefix ends there."""
        if prefix_end is None:
            offsets = (attention_mask.shape[1] - attention_mask.sum(1)).tolist()   # left padding per row
            K = min(off + len(ids) for off, ids in zip(offsets, text_prefixes))
        else:
            K = int(prefix_end)
            offsets = [K - len(ids) for ids in text_prefixes]
        if K <= 0 or K >= attention_mask.shape[1]:
            return _cache(self.model), 0
        rows = [self._kv(tuple(ids)) if K > off else None for off, ids in zip(offsets, text_prefixes)]
        template = next(r for r in rows if r is not None)
        cache = _cache(self.model)
        for layer, (k0, v0) in enumerate(template):
            keys = k0.new_zeros(len(rows), k0.shape[1], K, k0.shape[3])   # padding columns: masked out
            values = v0.new_zeros(len(rows), v0.shape[1], K, v0.shape[3])
            for b, (row, off) in enumerate(zip(rows, offsets)):
                if row is not None:
                    keys[b, :, off:] = row[layer][0][0, :, :K - off]
                    values[b, :, off:] = row[layer][1][0, :, :K - off]
            cache.update(keys, values, layer)
        return cache, K


@torch.no_grad()
def decode_distribution(model, inputs_embeds, attention_mask, template: AnswerTemplate, proposal=None,
                        prefix_cache: PrefixCache | None = None, text_prefixes=None, prefix_end: int | None = None,
                        fixed_shape: bool = False) -> dict:
    """Greedy digits in the forced template, exactly, by guess-and-verify (left-padded batch).

    proposal: (B, 6) hundredths to guess first (e.g. the history collector's suggestion,
    which the model mostly copies), default all zeros. Returns a dict with `cents` (B, 6),
    `probs` (B, 6) (cents renormalised), `valid` (B,) (cents not all zero), `digits` (B, 18),
    `ids` (B lists of answer ids incl. eos) and `forwards` (LLM calls made). With prefix_cache and
    text_prefixes (Spliced.text_prefixes) the prompts' leading text comes from the cache.
    fixed_shape (with a FixedBatch's rows, prefix_end): every forward feeds every row and the
    whole guessed answer, so that no forward's shape depends on how the other rows fare (a row's
    digits then do not depend on its company; the cost: longer verify forwards)."""
    embed = model.get_input_embeddings()
    B, L, device = inputs_embeds.shape[0], inputs_embeds.shape[1], inputs_embeds.device
    digit_ids = torch.tensor(template.digit_ids, device=device)
    dpos = torch.tensor(template.digit_positions, device=device)          # (18,) answer index of each digit
    base = torch.tensor(template.encode_cents([0] * NUM_ACTIONS)[:-1], device=device)  # answer ids, no eos
    end = int(dpos[-1])                      # tokens [0, end) predict every digit; the last digit is never fed
    if proposal is None:
        digits = torch.zeros(B, template.n_digits, dtype=torch.long, device=device)
    else:
        digits = template.digits_from_cents(torch.as_tensor(proposal, device=device).long().clamp(0, 999))
    accepted = torch.zeros(B, dtype=torch.long, device=device)
    n_real = attention_mask.sum(1)                                        # real prompt tokens per row
    mask = torch.cat([attention_mask, attention_mask.new_ones(B, end)], dim=1)
    rows = torch.arange(B, device=device)      # the rows still decoding (finished rows leave the batch)
    final = digits.clone()
    cache, K = prefix_cache.batch(text_prefixes, attention_mask, prefix_end) if prefix_cache is not None else \
        (_cache(model), 0)
    cached, fed, forwards = None, 0, 0
    k_idx = torch.arange(template.n_digits, device=device)
    while True:
        ids = base.expand(len(rows), -1).clone()
        ids[:, dpos] = digit_ids[digits]
        # re-feed from the first token that differs from what the cache holds, and at least from
        # the token that predicts the first digit not yet accepted in some row
        start = min(fed, int(dpos[accepted.min()]) - 1)
        if cached is not None and fed > 0:
            differs = (cached[:, :fed] != ids[:, :fed]).any(0).nonzero()
            if len(differs):
                start = min(start, int(differs[0]))
        if fixed_shape:
            start = 0
        chunk = embed(ids[:, start:end])
        pos = n_real[:, None] + start + torch.arange(end - start, device=device)[None]
        seen = dpos - 1 >= start                                          # digits predicted by this chunk
        keep = (dpos[seen] - 1 - start)                                   # ... from these chunk positions
        if forwards == 0:  # first call: the prompt (past the cached prefix) and the guessed answer together
            chunk = torch.cat([inputs_embeds[:, K:], chunk.to(inputs_embeds.dtype)], dim=1)
            pos = torch.cat([_positions(attention_mask)[:, K:], pos], dim=1)
            keep = keep + L - K
        else:
            _crop(cache, L + start)
        # lm_head only where a digit is predicted (logits_to_keep takes indices)
        logits = model(inputs_embeds=chunk, attention_mask=mask[:, :L + end], position_ids=pos, cache=cache,
                       use_cache=True, logits_to_keep=keep).logits
        forwards += 1
        pred = digits.clone()
        pred[:, seen] = logits[..., digit_ids].argmax(-1)                 # unseen digits are accepted already
        cached, fed = ids[:, :end], end
        # row b: digits before `accepted` are final; walk on while the guess matched the greedy digit
        open_ = k_idx[None] >= accepted[:, None]
        miss = open_ & (pred != digits)
        first_miss = torch.where(miss.any(1), miss.float().argmax(1), torch.full_like(accepted, template.n_digits))
        digits = torch.where(open_, pred, digits)                         # Jacobi guess for the rest
        accepted = (first_miss + 1).clamp(max=template.n_digits)
        done = accepted == template.n_digits
        final[rows[done]] = digits[done]
        if bool(done.all()):
            break
        if bool(done.any()) and not fixed_shape:                          # drop finished rows
            live = (~done).nonzero()[:, 0]
            cache.batch_select_indices(live)
            rows, digits, accepted, n_real, mask, cached = (t[live] for t in (rows, digits, accepted, n_real, mask,
                                                                               cached))
    cents = template.cents_from_digits(final)
    total = cents.sum(dim=1, keepdim=True)
    return {"cents": cents, "probs": cents.float() / total.clamp(min=1), "valid": total[:, 0] > 0,
            "digits": final, "ids": [template.encode_cents(c.tolist()) for c in cents], "forwards": forwards}


@torch.no_grad()
def digit_distributions(model, inputs_embeds, attention_mask, template: AnswerTemplate,
                        digits: torch.Tensor) -> torch.Tensor:
    """(B, 18, 10): at each digit position of the answer written with `digits` (B, 18), the
    model's distribution over the ten digits (its logits restricted to them), teacher-forced on
    `digits` before it. One forward over the left-padded prompt and the answer."""
    embed = model.get_input_embeddings()
    B, L, device = inputs_embeds.shape[0], inputs_embeds.shape[1], inputs_embeds.device
    digit_ids = torch.tensor(template.digit_ids, device=device)
    dpos = torch.tensor(template.digit_positions, device=device)
    ids = torch.tensor(template.encode_cents([0] * NUM_ACTIONS)[:-1], device=device).expand(B, -1).clone()
    ids[:, dpos] = digit_ids[digits.to(device)]
    end = int(dpos[-1])
    chunk = torch.cat([inputs_embeds, embed(ids[:, :end]).to(inputs_embeds.dtype)], dim=1)
    mask = torch.cat([attention_mask, attention_mask.new_ones(B, end)], dim=1)
    pos = torch.cat([_positions(attention_mask),
                     attention_mask.sum(1)[:, None] + torch.arange(end, device=device)[None]], dim=1)
    logits = model(inputs_embeds=chunk, attention_mask=mask, position_ids=pos, logits_to_keep=dpos - 1 + L).logits
    return logits[..., digit_ids].float().softmax(-1)


def expected_hundredths(digit_probs: torch.Tensor) -> torch.Tensor:
    """(B, 18, 10) digit distributions -> (B, 6) each number's expected value in hundredths
    (d.dd: 100 x E[units] + 10 x E[tenths] + E[hundredths]), each digit's expectation taken
    given the greedy digits before it (`digit_distributions`)."""
    mean = (digit_probs * torch.arange(10, dtype=digit_probs.dtype, device=digit_probs.device)).sum(-1)
    place = torch.tensor([100.0, 10.0, 1.0], dtype=mean.dtype, device=mean.device)
    return (mean.view(-1, NUM_ACTIONS, DIGITS_PER_NUMBER) * place).sum(-1)


@torch.no_grad()
def score_actions(model, inputs_embeds, attention_mask, template: AnswerTemplate,
                  prefix_cache: PrefixCache | None = None, text_prefixes=None,
                  prefix_end: int | None = None) -> torch.Tensor:
    """(B, 6) log p(phrase_k + eos | prompt) for the six action phrases (left-padded batch);
    prefix_cache / text_prefixes / prefix_end as in decode_distribution (its shapes never depend
    on the rows' answers: a FixedBatch's rows are exact as they are)."""
    embed = model.get_input_embeddings()
    B, device = inputs_embeds.shape[0], inputs_embeds.device
    cache, K = prefix_cache.batch(text_prefixes, attention_mask, prefix_end) if prefix_cache is not None else \
        (_cache(model), 0)
    pos = _positions(attention_mask)
    out = model(inputs_embeds=inputs_embeds[:, K:], attention_mask=attention_mask, position_ids=pos[:, K:],
                cache=cache, use_cache=True, logits_to_keep=1)
    first_logp = out.logits[:, -1].float().log_softmax(-1)  # (B, V)
    cands = template.action_ids
    n = max(len(c) for c in cands)
    cand = torch.full((NUM_ACTIONS, n), template.eos_id, dtype=torch.long, device=device)
    cmask = torch.zeros(NUM_ACTIONS, n, dtype=torch.long, device=device)
    for k, c in enumerate(cands):
        cand[k, :len(c)] = torch.tensor(c, device=device)
        cmask[k, :len(c)] = 1
    score = first_logp[:, cand[:, 0]]  # (B, 6)
    if n > 1:
        cache.batch_repeat_interleave(NUM_ACTIONS)
        ids = cand.repeat(B, 1)                       # row b*6 + k = candidate k
        m = torch.cat([attention_mask.repeat_interleave(NUM_ACTIONS, 0), cmask.repeat(B, 1)], dim=1)
        p = (pos[:, -1] + 1).repeat_interleave(NUM_ACTIONS)[:, None] + torch.arange(n, device=device)[None]
        logits = model(inputs_embeds=embed(ids), attention_mask=m, position_ids=p, cache=cache,
                       use_cache=True).logits.float()
        logp = logits[:, :-1].log_softmax(-1).gather(-1, ids[:, 1:, None])[..., 0]  # (B*6, n-1)
        logp = (logp * cmask.repeat(B, 1)[:, 1:]).sum(-1).view(B, NUM_ACTIONS)
        score = score + logp
    return score


@torch.no_grad()
def generate_answers(model, tokenizer, inputs_embeds, attention_mask, max_new_tokens: int) -> list[str]:
    """Naive decoding: transformers' greedy `generate` of the whole answer (left-padded batch)."""
    out = model.generate(inputs_embeds=inputs_embeds, attention_mask=attention_mask, do_sample=False,
                         max_new_tokens=max_new_tokens, eos_token_id=tokenizer.eos_token_id,
                         pad_token_id=tokenizer.pad_token_id, num_beams=1, top_k=None, top_p=None,
                         temperature=None)
    return tokenizer.batch_decode(out, skip_special_tokens=True)


def answer_length(template: AnswerTemplate) -> int:
    """Tokens in a distribution answer, eos included (generate's max_new_tokens budget)."""
    return len(template.encode_cents([0] * NUM_ACTIONS))
