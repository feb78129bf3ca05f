"""Where the configs live, and composing them outside of `@hydra.main`.

The configs ship beside the package (`<repo>/conf`, with `sweeps/` linked in as the
`sweep` group), located from this file rather than the working directory, so every entry
point works from anywhere.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
VARIANT_DIR = CONF_DIR / "variant"
PROFILES = ("tiny", "small", "paper")


def available_variants() -> list[str]:
    return sorted(p.stem for p in VARIANT_DIR.glob("*.yaml"))


def load_config(overrides: Sequence[str] = ()) -> DictConfig:
    """Compose the root config with Hydra overrides, e.g. ["+variant=il", "profile=tiny"]."""
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def to_plain(config: Any) -> Any:
    """OmegaConf nodes -> plain Python containers with every interpolation resolved, also where
    they sit inside plain dicts and lists (a stage key must hash values, not `${...}` text)."""
    if OmegaConf.is_config(config):
        return OmegaConf.to_container(config, resolve=True)
    if isinstance(config, dict):
        return {k: to_plain(v) for k, v in config.items()}
    if isinstance(config, (list, tuple)):
        return [to_plain(v) for v in config]
    return config
