"""What the tracking modules pass each other: a run's shared context and a finished stage.

Both `stage_cache` (which makes them) and `mlflow_store` (which tags runs from them) import
these from here, so neither tracking module needs the other's types."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig


@dataclass
class StageOutput:
    """A finished stage: where its files are and which MLflow run made them (`keys_only`: the
    key alone, from `stage_cache.keys_only()`, with no files and no run)."""

    name: str
    key: str
    dir: Path
    run_id: str
    reused: bool
    record: dict = field(default_factory=dict)
    keys_only: bool = False

    def path(self, *parts: str) -> Path:
        return self.dir.joinpath(*parts)


@dataclass
class RunContext:
    """What every stage of one `navllm.run` invocation shares."""

    cfg: DictConfig
    cache_dir: Path
    variant: str
    profile: str

    @classmethod
    def from_config(cls, cfg: DictConfig) -> "RunContext":
        variant = cfg.variant.name if cfg.get("variant") else "none"
        cache_dir = Path(cfg.cache_dir).expanduser()
        if not cache_dir.is_absolute():
            cache_dir = Path.cwd() / cache_dir
        return cls(cfg=cfg, cache_dir=cache_dir, variant=variant, profile=cfg.profile.name)
