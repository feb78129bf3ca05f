"""The answer sentences the LLM writes, and parsing them back.

Two output forms (`model.output`):

- `distribution` (the paper): one sentence with a probability per action, two decimals,
  in the fixed order stop, move forward, turn left, turn right, look up, look down:

      "Stop with probability 0.03, move forward with probability 0.44, turn left with
       probability 0.28, turn right with probability 0.21, look up with probability 0.03,
       and look down with probability 0.01"

  The same sentence serialises the history collector's suggestion inside the prompt.
- `action` (the direct_action variant): the action phrase alone, e.g. "move forward".

Numbers are rounded to hundredths with the largest-remainder rule so the six printed numbers
always sum to exactly 1.00 (as both of the paper's examples do); an exact zero stays 0.00.

Parsing never raises. A malformed answer (a missing action, a number that is not a number,
all six numbers zero, no known action phrase) falls back to `fallback` -- the history
collector's suggested distribution when the caller has one, else a one-hot move_forward
(`FALLBACK_ACTION`) -- and is counted as a parse failure (the eval's `parse_failure_rate`).

The action taken is the most likely one (`choose_actions`). Two decimals make ties common
(0.40 / 0.40); argmax would give them to the lowest id, STOP, which ends the episode for good.
A tie goes instead to the tied action the history collector's (unrounded) suggestion rates
highest -- the information the rounding threw away, and what the model mostly copies -- and
then to the lowest-numbered tied action other than STOP: STOP is taken only when the answer
(or the suggestion, among the tied actions) puts it strictly first.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from navllm.sim.actions import ACTION_NAMES, MOVE_FORWARD, NUM_ACTIONS, STOP

FALLBACK_ACTION = MOVE_FORWARD
OUTPUT_FORMS = ("distribution", "action")

# The fixed text between the numbers: SEGMENTS[i] precedes number i; the sentence ends after
# the last number. Constrained decoding (navllm.models.decoding) forces exactly these pieces.
SEGMENTS = tuple(
    ("" if i == 0 else (", and " if i == NUM_ACTIONS - 1 else ", "))
    + (name.capitalize() if i == 0 else name) + " with probability "
    for i, name in enumerate(ACTION_NAMES)
)

_NUMBER = r"(\d+(?:\s*\.\s*\d+)?|\.\s*\d+)"
_PATTERNS = [re.compile(re.escape(name).replace(r"\ ", r"\s+") + r"\s+with\s+probability\s*:?\s*" + _NUMBER,
                        re.IGNORECASE) for name in ACTION_NAMES]
_ACTION_PATTERN = re.compile(r"\b(" + "|".join(
    sorted({re.escape(n).replace(r"\ ", r"[\s_]+") for n in ACTION_NAMES}, key=len, reverse=True)) + r")\b",
    re.IGNORECASE)


_TEMPLATE = re.compile("".join(re.escape(seg) + r"\d\.\d\d" for seg in SEGMENTS))


def follows_template(text: str) -> bool:
    """True when `text` is exactly a distribution sentence (any digits), as the template forces."""
    return _TEMPLATE.fullmatch(text.strip()) is not None


def round_hundredths(p) -> np.ndarray:
    """Integers in hundredths summing to 100 (largest remainder); zeros stay zero.

    `p` is any non-negative length-6 vector with a positive sum (it is normalised first)."""
    p = np.asarray(p, dtype=np.float64)
    if p.shape != (NUM_ACTIONS,) or not np.all(np.isfinite(p)) or (p < 0).any() or p.sum() <= 0:
        raise ValueError(f"expected a non-negative distribution over {NUM_ACTIONS} actions with a "
                         f"positive sum, got {p!r}")
    scaled = p / p.sum() * 100.0
    cents = np.floor(scaled + 1e-9).astype(np.int64)
    remainder = scaled - cents
    deficit = 100 - int(cents.sum())
    # stable order: larger remainder first, then lower action id
    order = sorted(range(NUM_ACTIONS), key=lambda i: (-remainder[i], i))
    for i in order[:deficit]:
        cents[i] += 1
    return cents


def format_distribution(p) -> str:
    """The paper's sentence for distribution `p` (two decimals, summing to 1.00)."""
    cents = round_hundredths(p)
    return "".join(f"{seg}{c // 100}.{c % 100:02d}" for seg, c in zip(SEGMENTS, cents))


def format_action(action: int) -> str:
    """The direct-action answer: the action's phrase ("move forward")."""
    return ACTION_NAMES[int(action)]


def parse_distribution(text: str) -> np.ndarray | None:
    """The normalised distribution in `text`, or None when it is malformed.

    Tolerates extra whitespace inside numbers ("0 . 4 4", as some tokenizers decode),
    case, and any order of the six clauses; needs all six, finite, not all zero."""
    values = []
    for pattern in _PATTERNS:
        m = pattern.search(text)
        if m is None:
            return None
        try:
            values.append(float(re.sub(r"\s+", "", m.group(1))))
        except ValueError:
            return None
    p = np.clip(np.asarray(values, dtype=np.float64), 0.0, None)
    if not np.all(np.isfinite(p)) or p.sum() <= 0:
        return None
    return p / p.sum()


def parse_action(text: str) -> int | None:
    """The first action phrase in `text` ("move forward", "move_forward", any case), or None."""
    m = _ACTION_PATTERN.search(text)
    if m is None:
        return None
    phrase = re.sub(r"[\s_]+", " ", m.group(1).lower())
    return ACTION_NAMES.index(phrase)


def choose_action(scores, suggested=None) -> int:
    """The action with the highest score (probability or log-probability); ties go to the tied
    action with the highest `suggested` probability (the history collector's suggestion, if
    any), then to the lowest tied id that is not STOP (see the module docstring)."""
    scores = np.asarray(scores, dtype=np.float64)
    tied = np.flatnonzero(scores == scores.max())
    if len(tied) > 1 and suggested is not None:
        s = np.asarray(suggested, dtype=np.float64)[tied]
        tied = tied[s == s.max()]
    if len(tied) > 1:
        tied = tied[tied != STOP]
    return int(tied[0])


def choose_actions(scores, suggested=None) -> np.ndarray:
    """choose_action per row: scores (B, 6), suggested (B, 6) or None -> (B,) int64."""
    return np.array([choose_action(row, None if suggested is None else suggested[i])
                     for i, row in enumerate(np.asarray(scores))], dtype=np.int64)


@dataclass
class ParsedAnswers:
    probs: np.ndarray      # (B, 6) float64; a one-hot for the action form
    actions: np.ndarray    # (B,) int64, the most likely action of probs (choose_actions' tie rule)
    failed: np.ndarray     # (B,) bool: the answer was malformed and the fallback was used

    @property
    def failures(self) -> int:
        return int(self.failed.sum())


def _fallback_probs(fallback, i: int) -> np.ndarray:
    if fallback is not None:
        f = np.asarray(fallback[i], dtype=np.float64)
        if np.all(np.isfinite(f)) and (f >= 0).all() and f.sum() > 0:
            return f / f.sum()
    return np.eye(NUM_ACTIONS)[FALLBACK_ACTION]


def parse_answers(texts, form: str, fallback=None) -> ParsedAnswers:
    """Parse a batch of answers; `fallback` (B, 6) is the history collector's suggestion or None
    (also what breaks ties between the most likely actions)."""
    if form not in OUTPUT_FORMS:
        raise ValueError(f"unknown model.output {form!r}; expected one of {OUTPUT_FORMS}")
    probs = np.zeros((len(texts), NUM_ACTIONS))
    failed = np.zeros(len(texts), dtype=bool)
    for i, text in enumerate(texts):
        if form == "distribution":
            p = parse_distribution(text)
        else:
            a = parse_action(text)
            p = None if a is None else np.eye(NUM_ACTIONS)[a]
        if p is None:
            failed[i] = True
            p = _fallback_probs(fallback, i)
        probs[i] = p
    return ParsedAnswers(probs=probs, actions=choose_actions(probs, fallback), failed=failed)
