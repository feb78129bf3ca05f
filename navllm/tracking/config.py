"""The `tracking` config's schema: the types of conf/tracking/default.yaml, whose values are the
defaults."""
from __future__ import annotations

from dataclasses import dataclass

from omegaconf import MISSING


@dataclass
class TrackingConfig:
    """Its stored node takes extra keys (navllm.config): the sweeper adds
    `++tracking.parent_run_id=RUN_ID` to each trial (navllm/sweep/__init__.py)."""

    KEY = "tracking"

    uri: str = MISSING         # an MLflow tracking URI: sqlite:///FILE or http://HOST:PORT
    experiment: str = MISSING
