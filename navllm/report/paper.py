"""The methods the report compares, and the numbers the paper reports for them.

Paper numbers are from "Multimodal Large Language Model for Visual Navigation", Tables 1-3
(HM3D ObjectNav val); `None` where the paper reports none ("-"). They are printed beside
ours, labelled as the paper's; nothing here is ever used as one of our numbers.
"""
from __future__ import annotations

from dataclasses import dataclass

OURS = "full"  # the variant that is "Ours" in every table


@dataclass(frozen=True)
class Method:
    variant: str  # navllm.variant tag of its eval runs (and +variant=NAME)
    label: str  # as the paper names it (markdown)
    latex: str  # as the paper typesets it
    group: str  # the paper's grouping heading in the table it first appears in


METHODS = {
    m.variant: m
    for m in (
        Method("rl", "RL", "RL", "Non Behavior Cloning and No Large Language Models"),
        Method("semexp", "SemExp", "SemExp", "Non Behavior Cloning and No Large Language Models"),
        Method("il", "IL", "IL", "Behavior Cloning without Large Language Models"),
        Method("rl_ft", "RL_Ft", r"RL\_Ft", "Behavior Cloning without Large Language Models"),
        Method("no_ft", "LLM_no_ft", r"${\rm LLM_{\rm no\,\,ft}}$",
               "without Large Language Models Fine-tuning"),
        Method("consecutive_obs", "LLM_consecutive_obs", r"${\rm LLM_{\rm consecutive\,\,obs}}$",
               "with Large Language Models Fine-tuning"),
        Method("direct_action", "LLM_direct_action", r"${\rm LLM_{\rm direct\,\,action}}$",
               "with Large Language Models Fine-tuning"),
        Method("no_collision_check", "LLM_no_collision_check",
               r"${\rm LLM_{\rm no\,\,collision\,\,check}}$", "Collision check"),
        Method("full", "Ours", "Ours", "Behavior Cloning with Large Language Models"),
    )
}

# Paper, per variant: success, soft_spl, collisions (collision count per episode).
PAPER = {
    "rl": {"success": 0.3936, "soft_spl": None},
    "semexp": {"success": 0.5560, "soft_spl": None},
    "il": {"success": 0.5980, "soft_spl": 0.3051},
    "rl_ft": {"success": 0.6615, "soft_spl": 0.3604},
    "full": {"success": 0.6790, "soft_spl": 0.3723, "collisions": 27.7615},
    "no_ft": {"success": 0.0000, "soft_spl": 0.0506},
    "consecutive_obs": {"success": 0.0910, "soft_spl": 0.0977},
    "direct_action": {"success": 0.4610, "soft_spl": 0.2616},
    "no_collision_check": {"success": 0.6510, "soft_spl": 0.3641, "collisions": 39.7755},
}

# The paper's tables: (title, caption, rows grouped as in the paper).
TABLE1 = (
    "Table 1: non-behaviour-cloning methods, behaviour cloning without and with LLMs",
    "Quantitative results for the comparisons among non-behavior-cloning methods, "
    "state-of-the-art behavior cloning methods, and our approach.",
    [
        ("Non Behavior Cloning and No Large Language Models", ["rl", "semexp"]),
        ("Behavior Cloning without Large Language Models", ["il", "rl_ft"]),
        ("Behavior Cloning with Large Language Models", ["full"]),
    ],
)
TABLE2 = (
    "Table 2: variants of our approach",
    "Quantitative results for the comparisons among variants of our approach.",
    [
        ("without Large Language Models Fine-tuning", ["no_ft"]),
        ("with Large Language Models Fine-tuning", ["consecutive_obs", "direct_action", "full"]),
    ],
)
TABLE3 = (
    "Table 3: with and without collision check",
    "Quantitative results for the comparisons between our approach with and without "
    "collision check.",
    ["no_collision_check", "full"],
)

# Every variant a report looks for, in the order the category table lists them.
ALL_VARIANTS = ["rl", "semexp", "il", "rl_ft", "no_ft", "consecutive_obs", "direct_action",
                "no_collision_check", "full"]

# The NavLLM variants (the LLM decodes the action; `parse_failure_rate` is one of their columns).
NAVLLM_VARIANTS = ("no_ft", "consecutive_obs", "direct_action", "no_collision_check", "full")

# How each method picks its action at evaluation (tag `navllm.eval.mode`): IL, RL and RL_Ft
# sample (habitat-baselines' practice), the NavLLM variants take the argmax (the paper), SemExp
# is deterministic.
DEFAULT_MODE = {"rl": "sampled", "il": "sampled", "rl_ft": "sampled", "semexp": "argmax",
                **{v: "argmax" for v in NAVLLM_VARIANTS}}


@dataclass(frozen=True)
class Row:
    """One row of the report: a variant evaluated in one mode."""

    key: str  # the variant for a default-mode row, else "<variant>_<mode>"
    variant: str
    mode: str

    @property
    def extra(self) -> bool:
        return self.mode != DEFAULT_MODE[self.variant]

    @property
    def label(self) -> str:
        return METHODS[self.variant].label + (f" ({self.mode})" if self.extra else "")

    @property
    def latex(self) -> str:
        return METHODS[self.variant].latex + (f" ({self.mode})" if self.extra else "")


# Every row: each variant in its default mode, and IL and Ours in the other mode too (the
# "Ours vs IL" comparison at mode parity).
ROWS = {r.key: r for r in [Row(v, v, DEFAULT_MODE[v]) for v in ALL_VARIANTS]
        + [Row("il_argmax", "il", "argmax"), Row("full_sampled", "full", "sampled")]}

MODE_TABLE = (
    "Evaluation mode: IL and Ours in both modes (beyond the paper)",
    "IL and Ours each evaluated sampling its action and taking the most likely one.",
    [("Behavior Cloning without Large Language Models", ["il", "il_argmax"]),
     ("Behavior Cloning with Large Language Models", ["full", "full_sampled"])],
)

PAPER_MIX_WEIGHT = 0.8  # the paper's mixing weight (its ablation's best)
