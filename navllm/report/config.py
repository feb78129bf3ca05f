"""The `report` config's schema: the types and ranges of conf/report/default.yaml, whose values are
the defaults (null: taken from the profile's composed config or the MLflow store)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from omegaconf import MISSING


@dataclass
class ReportIdentityConfig:
    episodes: Optional[int] = MISSING
    max_steps: Optional[int] = MISSING
    val_episodes: Optional[int] = MISSING
    val_max_steps: Optional[int] = MISSING


@dataclass
class ReportConfig:
    KEY = "report"

    dir: str = MISSING
    bootstrap_resamples: int = MISSING
    bootstrap_seed: int = MISSING
    confidence: float = MISSING
    default_mix_weight: Optional[float] = MISSING
    identity: ReportIdentityConfig = MISSING
    world: Optional[str] = MISSING
    log_to_mlflow: bool = MISSING

    def __post_init__(self) -> None:
        if self.bootstrap_resamples < 1:
            raise ValueError(f"report.bootstrap_resamples={self.bootstrap_resamples}: must be >= 1; "
                             "set report.bootstrap_resamples=10000")
        if not 0 < self.confidence < 1:
            raise ValueError(f"report.confidence={self.confidence}: must be in (0, 1); set report.confidence=0.95")
