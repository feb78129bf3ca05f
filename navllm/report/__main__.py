"""`python -m navllm.report [profile=tiny|small|paper] [report.dir=...] [tracking.uri=...]`

Builds reports/<profile>/ (report.md, report.tex, figures/) from the MLflow store alone.
"""
from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig

from navllm.config import CONF_DIR, register_schemas

log = logging.getLogger("navllm.report")
register_schemas()  # before @hydra.main composes: conf/ YAML files name them in their defaults lists


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from navllm.report import ReportError, build_report

    try:  # the command line's overrides: a row's runs are the ones they compose (report.composed_runs_only)
        report = build_report(cfg, overrides=list(HydraConfig.get().overrides.task))
    except ReportError as exc:
        raise SystemExit(f"navllm.report: {exc}") from None
    ran = [v for v, r in report.results.items() if r.ran]
    missing = [v for v, r in report.results.items() if not r.ran]
    print(f"report: {report.markdown}")
    print(f"        {report.latex}")
    print(f"        {len(report.figures)} figures in {report.dir / 'figures'}")
    print(f"methods with runs: {', '.join(ran) or 'none'}; not run: {', '.join(missing) or 'none'}")
    if report.run_id:
        print(f"MLflow report run: {report.run_id}")


if __name__ == "__main__":
    main()
