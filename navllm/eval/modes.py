"""Evaluation modes: whether an agent samples its actions or takes the most likely one.

`eval.mode: default` gives each method its own paper's mode: habitat-baselines (PIRLNav)
samples the IL / RL policies' actions; the NavLLM paper takes the most likely action; SemExp
plans deterministically."""
from __future__ import annotations

DEFAULT_EVAL_MODE = {"il": "sampled", "rl": "sampled", "rl_ft": "sampled", "navllm": "argmax", "semexp": "argmax"}
EVAL_MODES = ("default", "sampled", "argmax")


def eval_mode(mode: str, kind: str) -> str:
    """`sampled` or `argmax`: the mode an agent of `kind` is evaluated in, given `eval.mode`
    (navllm/validate.py refuses a mode the agent cannot play)."""
    return DEFAULT_EVAL_MODE[kind] if str(mode) == "default" else str(mode)
