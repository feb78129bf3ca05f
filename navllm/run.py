"""`python -m navllm.run +variant=NAME [profile=tiny|small|paper] [overrides]`

Runs one variant or baseline end to end (world -> demonstrations -> models -> training ->
evaluation), every stage cached and tracked in MLflow, and returns the eval metrics
so that a sweep can optimise one of them (val success by default).
"""
from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig

from navllm.config import CONF_DIR, available_variants, check_model_groups, register_schemas, typed_configs

log = logging.getLogger("navllm")
register_schemas()  # before @hydra.main composes: conf/ YAML files name them in their defaults lists


def run(cfg: DictConfig) -> dict[str, float]:
    from navllm import pipeline

    if cfg.get("variant") is None:
        raise SystemExit(
            "No variant chosen: add +variant=NAME to the command, with NAME one of "
            f"{', '.join(available_variants())} (e.g. python -m navllm.run +variant=il profile=tiny)"
        )
    kind = cfg.variant.kind
    pipelines = pipeline.all_pipelines()
    if kind not in pipelines:
        raise SystemExit(f"variant.kind={kind!r} has no pipeline; known kinds: {', '.join(sorted(pipelines))}")
    check_model_groups(cfg)
    typed_configs(cfg)  # a value out of range fails here, naming its key, before any stage runs
    metrics = pipelines[kind](cfg)
    log.info(
        "%s on %s: success %.3f  spl %.3f  soft_spl %.3f  collisions %.2f  (%d episodes)",
        cfg.variant.name, cfg.profile.name, metrics["success"], metrics["spl"],
        metrics["soft_spl"], metrics["collisions"], metrics["episodes"],
    )
    return metrics


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict[str, float]:
    """Returns the eval metrics; a sweep optimises the one its `optuna.objective` names."""
    return run(cfg)


if __name__ == "__main__":
    main()
