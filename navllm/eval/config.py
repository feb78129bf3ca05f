"""The `eval` config's schema: the types and ranges of conf/eval/default.yaml, whose values are the
defaults. That `eval.split` exists and holds `eval.episodes` episodes, and that the method can
play `eval.mode`, are navllm.validate's (rules across groups)."""
from __future__ import annotations

from dataclasses import dataclass

from omegaconf import MISSING

from navllm.eval.modes import EVAL_MODES


@dataclass
class EvalConfig:
    KEY = "eval"

    split: str = MISSING
    episodes: int = MISSING
    num_envs: int = MISSING
    block_size: int = MISSING
    mode: str = MISSING
    max_steps: int = MISSING

    def __post_init__(self) -> None:
        for key in ("num_envs", "block_size", "max_steps"):
            if getattr(self, key) < 1:
                raise ValueError(f"eval.{key}={getattr(self, key)}: must be >= 1; set eval.{key}=1 or more")
        if self.mode not in EVAL_MODES:
            raise ValueError(f"eval.mode={self.mode!r}: not one of {', '.join(EVAL_MODES)}; set eval.mode=default "
                             "(each method's own), sampled or argmax")
