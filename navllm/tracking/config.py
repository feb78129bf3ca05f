"""The `tracking` config's schema: the types of conf/tracking/default.yaml, whose values are the
defaults."""
from __future__ import annotations

from dataclasses import dataclass

from omegaconf import MISSING


@dataclass
class TrackingConfig:
    KEY = "tracking"

    uri: str = MISSING         # an MLflow tracking URI: sqlite:///FILE or http://HOST:PORT
    experiment: str = MISSING
