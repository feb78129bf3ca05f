"""`python -m navllm.run +variant=NAME [profile=tiny|small|paper] [overrides]`

Runs one variant or baseline end to end (world -> demonstrations -> models -> training ->
evaluation), every stage cached and tracked in MLflow, and returns the eval metrics
so that a sweep can optimise one of them (val success by default).
"""
from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig

from navllm.config import CONF_DIR, register_schemas
from navllm.validate import check_config, exit_on_config_error

log = logging.getLogger("navllm")
register_schemas()  # before @hydra.main composes: conf/ YAML files name them in their defaults lists


def run(cfg: DictConfig) -> dict[str, float]:
    """Check the config (navllm.validate.ConfigError on a value that cannot work), then run the
    variant's pipeline."""
    check_config(cfg)
    from navllm import pipeline

    kind = cfg.variant.kind
    pipelines = pipeline.PIPELINES
    if kind not in pipelines:
        raise SystemExit(f"variant.kind={kind!r} has no pipeline; known kinds: {', '.join(sorted(pipelines))}")
    metrics = pipelines[kind](cfg)
    log.info(
        "%s on %s: success %.3f  spl %.3f  soft_spl %.3f  collisions %.2f  (%d episodes)",
        cfg.variant.name, cfg.profile.name, metrics["success"], metrics["spl"],
        metrics["soft_spl"], metrics["collisions"], metrics["episodes"],
    )
    return metrics


def check_or_exit(cfg: DictConfig) -> None:
    """A config that cannot work: one line on stderr and exit 2, before any stage runs."""
    exit_on_config_error(lambda: check_config(cfg))


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict[str, float]:
    """Returns the eval metrics; a sweep optimises the one its `optuna.objective` names."""
    check_or_exit(cfg)
    return run(cfg)


if __name__ == "__main__":
    main()
