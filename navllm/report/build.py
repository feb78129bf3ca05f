"""Build `reports/<profile>/` (report.md, report.tex, figures/*.png) from the MLflow store.

Nothing is recomputed: every number comes from an eval run's `episodes.csv`, every map from
regenerating the run's home from its resolved `config.yaml`. The report itself is logged as
an MLflow run (tag `navllm.stage=report`) with the files as artifacts.
"""
from __future__ import annotations

import json
import logging
import re
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from mlflow.tracking import MlflowClient
from omegaconf import DictConfig, OmegaConf

from navllm.config import CONF_DIR
from navllm.report import figures as figs
from navllm.report import findings as claims
from navllm.report import tables
from navllm.report.paper import MODE_TABLE, OURS, TABLE1, TABLE2
from navllm.report.stats import HierarchicalBootstrap
from navllm.report.store import (SELECTION_RULE, ComposedKeys, Selection, compose_full, default_mix_weight,
                                 expected_identity, open_experiment, select_runs)
from navllm.report.tables import MethodResult
from navllm.report.timing import StageTimes, markdown_stage_times, stage_times
from navllm.tracking.mlflow_store import code_version, get_or_create_experiment

log = logging.getLogger(__name__)

BACKBONE_PREFIXES = ("agent.llm", "agent.trainable", "agent.frozen", "agent.lora", "agent.backbone")


@dataclass
class Report:
    dir: Path
    markdown: Path
    latex: Path
    figures: list[Path]
    run_id: str | None
    selection: Selection
    results: dict[str, MethodResult]
    findings: list[claims.Finding]


def report_settings(cfg: DictConfig) -> DictConfig:
    """`cfg.report`, or conf/report/default.yaml when the root config lacks the group."""
    if cfg.get("report") is not None:
        return cfg.report
    defaults = OmegaConf.load(CONF_DIR / "report" / "default.yaml")
    merged = OmegaConf.merge({"profile": {"name": cfg.profile.name}}, {"report": defaults})
    return merged.report


def _resolve_dir(path: str) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else Path.cwd() / p


# --- what the full variant is built on ----------------------------------------------------


def _find_key(config: Any, key: str) -> tuple[str, Any] | None:
    frontier = [("", config)]
    while frontier:
        nxt = []
        for prefix, node in frontier:
            if isinstance(node, dict):
                if key in node:
                    return prefix + key, node[key]
                nxt += [(f"{prefix}{k}.", v) for k, v in node.items() if isinstance(v, dict)]
        frontier = nxt
    return None


def backbone_lines(res: MethodResult | None) -> list[str]:
    if res is None or not res.ran:
        return ["No `full` eval run: the backbone is unknown."]
    run = res.run
    lines = [f"- `{k}` = `{v}`" for k, v in sorted(run.params.items()) if k.startswith(BACKBONE_PREFIXES)]
    if "agent.kind" in run.params:
        lines.insert(0, f"- `agent.kind` = `{run.params['agent.kind']}`")
    if not any(k.startswith(("agent.llm", "agent.backbone")) for k in run.params):
        for key in ("llm", "trainable"):
            found = _find_key(run.config or {}, key)
            if found is not None:
                lines.append(f"- `{found[0]}` (resolved config) = `{json.dumps(found[1], default=str)}`")
    if len(lines) <= 1 and not any("llm" in line or "trainable" in line for line in lines):
        lines.append(f"- The full variant's run `{run.run_id[:8]}` records no `agent.llm` / "
                     "`agent.trainable` params and no `llm` in its config.")
    return [f"From the Ours (`full`) eval run `{run.run_id}`:", *lines]


# --- report.md ----------------------------------------------------------------------------


def _figure_md(item) -> str:
    if isinstance(item, figs.Figure):
        return f"#### {item.title}\n\n![{item.title}]({item.file})\n\n{item.caption}"
    title, reason = item
    return f"#### {title}\n\n*Figure skipped: {reason}.*"


def identity_line(sel: Selection) -> str:
    e = sel.expected
    return (f"Eval identity of the rows: split `test`, {e.episodes} episodes, max_steps {e.max_steps}, "
            f"world `{sel.world_key or 'none (no row has a run)'}`; of the sweep's points: split `val`, "
            f"{e.val_episodes} episodes, max_steps {e.val_max_steps} ({e.source}).")


def boot_line(boot: HierarchicalBootstrap) -> str:
    return (f"Intervals: {boot.confidence * 100:g}% percentile hierarchical bootstrap, {boot.resamples} "
            f"resamples, seed {boot.seed}: each resample draws the homes (`scene_seed`), then the "
            "episodes within each drawn home, then the training seeds (when a row has several), all "
            "with replacement. Δ = method − Ours: the mean per-episode difference on the episodes "
            "both played (same world key, matched on `episode_id`), with the same home and episode "
            "draws for both methods and each method's seeds drawn on their own; n is the number of "
            "matched episodes. Parse-failure rate: parse failures per step (sum over sum), NavLLM rows only. "
            "Follow rate: steps that took the IL collector's most likely action, per step (sum over "
            "sum), NavLLM rows whose prompt carries the collector's suggestion.")


def interim_line(results: dict[str, MethodResult], expected, cfg: DictConfig) -> str:
    """"interim: N of M test episodes, H of S homes": a round of navllm.ablate, every row on the
    first N test episodes (its first H homes) of the profile's M."""
    sim = cfg.get("sim") or compose_full(str(cfg.profile.name))["sim"]  # a report-only config has no sim
    test = sim["splits"]["test"]
    played = max((r.homes for r in results.values() if r.ran), default=0)
    return (f"interim: {expected.episodes} of {int(test['episodes'])} test episodes, "
            f"{played} of {int(test['scenes'])} homes")


def render_markdown(sel: Selection, results: dict[str, MethodResult], figures: dict[str, Any],
                    profile: str, boot: HierarchicalBootstrap, weight_source: str, run_id: str | None,
                    found: list, times: StageTimes | None = None, interim: str | None = None) -> str:
    ran = sum(r.ran for r in results.values())
    weight = "unknown" if sel.default_mix_weight is None else f"{sel.default_mix_weight:g}"
    parts = [
        *([interim] if interim else []),  # an interim report says so in its first line
        f"# navllm report — profile `{profile}`",
        claims.markdown_findings(found, boot.confidence, interim),
        f"Built {time.strftime('%Y-%m-%d %H:%M:%S')} from the MLflow store `{sel.tracking_uri}`, "
        f"experiment `{sel.experiment}` ({sel.all_eval_runs} eval runs; {ran} of {len(results)} "
        "rows have a run). Nothing was recomputed."
        + (f" This report is MLflow run `{run_id}` (tag `navllm.stage=report`)." if run_id else ""),
        "Paper numbers are the paper's (HM3D ObjectNav val, Tables 1–3), printed beside ours for "
        "reference; ours come from navllm's own procedural pybullet homes, so they are not "
        "directly comparable in absolute terms.",
        "## How runs are chosen and numbers computed",
        f"- {SELECTION_RULE}",
        f"- {identity_line(sel)}",
        f"- Default mixing weight for Ours: **{weight}** ({weight_source}).",
        f"- {boot_line(boot)}",
        "- Mode: how the row's method picked its action (sampled from its distribution, or the "
        "argmax). Collisions: mean number of colliding steps per episode. Each row gives its "
        "episode count, homes, and training seeds.",
    ]
    if sel.notes:
        parts.append("Notes:\n\n" + "\n".join(f"- {n}" for n in sel.notes))
    parts += ["## Backbone", "\n".join(backbone_lines(results.get(OURS)))]
    parts += ["## Tables", tables.markdown_grouped_table(TABLE1, results, profile),
              tables.markdown_grouped_table(TABLE2, results, profile),
              tables.markdown_table3(results, profile),
              tables.markdown_shuffle_table(sel.chosen, profile),
              tables.markdown_grouped_table(MODE_TABLE, results, profile),
              tables.markdown_category_table(results, profile),
              _figure_md(figures["category"])]
    parts += ["## Figures", _figure_md(figures["mix_weight"]), _figure_md(figures["direct_action"]),
              _figure_md(figures["no_collision_check"]), _figure_md(figures["learning_curves"])]
    parts += [_figure_md(figures[f"heldout_{v}"]) for v in tables.FINETUNED_VARIANTS]
    parts += [_figure_md(figures["finetune_data"])]
    parts += ["## Appendix: where every number comes from",
              "Every cell traces to the eval run below (open it with `mlflow ui "
              f"--backend-store-uri {sel.tracking_uri}`).", tables.markdown_appendix(results),
              tables.markdown_seed_table(results)]
    parts += ["## Where the time goes", markdown_stage_times(times)]
    return "\n\n".join(parts) + "\n"


# --- report.tex ---------------------------------------------------------------------------


TEX_CHARS = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#",
             "$": r"\$", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\^{}",
             "|": r"\textbar{}", "Δ": r"$\Delta$", "→": r"$\rightarrow$", "≥": r"$\geq$",
             "−": "$-$", "–": "--", "—": "---", "↑": r"$\uparrow$", "↓": r"$\downarrow$"}


def md_to_tex(text: str) -> str:
    """Captions and notes: `code` to \\texttt, **bold** to \\textbf, special characters escaped."""
    out = []
    for i, piece in enumerate(re.split(r"`([^`]*)`", text)):
        bold = re.split(r"\*\*([^*]+)\*\*", piece)
        escaped = ["".join(TEX_CHARS.get(ch, ch) for ch in b) for b in bold]
        piece = "".join(rf"\textbf{{{b}}}" if j % 2 else b for j, b in enumerate(escaped))
        out.append(rf"\texttt{{{piece}}}" if i % 2 else piece)
    return "".join(out)


def render_latex(sel: Selection, results: dict[str, MethodResult], figures: dict[str, Any],
                 profile: str, boot: HierarchicalBootstrap, weight_source: str, run_id: str | None,
                 found: list, interim: str | None = None) -> str:
    weight = "unknown" if sel.default_mix_weight is None else f"{sel.default_mix_weight:g}"
    body = [
        r"\documentclass{article}",
        r"\usepackage[margin=2cm]{geometry}",
        r"\usepackage{booktabs,graphicx,amsmath,longtable}",
        r"\usepackage[T1]{fontenc}",
        r"\begin{document}",
        *([md_to_tex(interim) + "\n"] if interim else []),
        rf"\section*{{navllm report: profile {md_to_tex(profile)}}}",
        claims.latex_findings(found, boot.confidence, md_to_tex, interim),
        r"\section*{How runs are chosen}",
        md_to_tex(f"From MLflow store `{sel.tracking_uri}`, experiment `{sel.experiment}`"
                  + (f", report run `{run_id}`" if run_id else "") + ". "),
        md_to_tex(SELECTION_RULE) + " " + md_to_tex(identity_line(sel)) + " " + md_to_tex(
            f"Default mixing weight for Ours: {weight} ({weight_source}). {boot_line(boot)} "
            "Paper columns: the paper's HM3D numbers, for reference."),
        "",
        tables.latex_grouped_table(TABLE1, results, profile, "tbl:sota_bc"),
        tables.latex_grouped_table(TABLE2, results, profile, "tbl:variants"),
        tables.latex_table3(results, profile),
        tables.latex_shuffle_table(sel.chosen, profile),
        tables.latex_grouped_table(MODE_TABLE, results, profile, "tbl:modes"),
        tables.latex_category_table(results, profile),
    ]
    for key in ("category", "mix_weight", "direct_action", "no_collision_check", "learning_curves",
                *(f"heldout_{v}" for v in tables.FINETUNED_VARIANTS), "finetune_data"):
        item = figures[key]
        if isinstance(item, figs.Figure):
            body += [r"\begin{figure}[t!]", r"\centering",
                     rf"\includegraphics[width=0.95\linewidth]{{{item.file}}}",
                     rf"\caption{{{md_to_tex(item.title)}. {md_to_tex(item.caption)}}}",
                     r"\end{figure}"]
        else:
            body.append(md_to_tex(f"Figure \"{item[0]}\" skipped: {item[1]}.") + "\n")
    body += [r"\clearpage", r"\section*{Appendix: provenance}", r"\begin{table}[h!]", r"\centering",
             r"\small", r"\begin{tabular}{llllll}", r"\toprule",
             r"Method & Mode & Seed & Eval run id & Git commit & Cache key \\", r"\midrule"]
    for res in results.values():
        for r in res.runs:
            body.append(rf"{res.row.latex} & {res.mode} & {md_to_tex(r.seed)} & \texttt{{{r.run_id}}} & "
                        rf"\texttt{{{r.tags.get('navllm.git_commit', '?')[:12]}}} & "
                        rf"\texttt{{{r.tags.get('navllm.cache_key', '?')}}} \\")
        if not res.ran:
            body.append(rf"{res.row.latex} & {res.mode} & -- & not run & -- & -- \\")
    body += [r"\bottomrule", r"\end{tabular}", r"\end{table}", r"\end{document}"]
    return "\n".join(body) + "\n"


# --- the report run -------------------------------------------------------------------------


def _start_report_run(sel: Selection, profile: str) -> tuple[MlflowClient, str]:
    client = MlflowClient(tracking_uri=sel.tracking_uri)
    experiment_id = get_or_create_experiment(client, sel.experiment)
    tags = {
        "navllm.stage": "report", "navllm.profile": profile, "navllm.variant": "report",
        "mlflow.runName": "report", **code_version(),
        **{f"navllm.report.{v}": r.run_id for v, r in sel.chosen.items() if r is not None},
    }
    run = client.create_run(experiment_id, tags=tags, run_name="report")
    return client, run.info.run_id


def build_report(cfg: DictConfig, interim: bool = False, overrides: Sequence[str] | None = None) -> Report:
    """The report of the runs `cfg.report` selects; `interim`: it is a round's of navllm.ablate
    (rows on their first `report.identity.episodes` test episodes), and says so. `overrides`: the
    command line the runs were launched with (the ablation's), composed with each row's variant
    to learn the eval stage key its runs must have (`report.composed_runs_only`); None:
    `profile=<profile>` alone."""
    profile = str(cfg.profile.name)
    settings = report_settings(cfg)
    out_dir = _resolve_dir(str(settings.dir))
    boot = HierarchicalBootstrap(int(settings.bootstrap_resamples), int(settings.bootstrap_seed),
                                 float(settings.confidence))
    weight, weight_source = default_mix_weight(settings, profile)
    expected = expected_identity(settings, profile)
    scratch = Path(tempfile.mkdtemp(prefix="navllm-report-"))
    try:
        world = settings.get("world")
        composed = ComposedKeys(overrides if overrides is not None else [f"profile={profile}"]) \
            if settings.get("composed_runs_only", True) else None
        sel = select_runs(str(cfg.tracking.uri), str(cfg.tracking.experiment), profile, expected,
                          weight, scratch, world=None if world is None else str(world), composed=composed)
        if weight is None and sel.rows.get(OURS):
            sel.notes.append("The default mixing weight is unknown, so Ours' row takes `full` "
                             "test runs at whatever weight they used.")
        results = tables.compute_results(sel.rows, boot)
        found = claims.findings(results, sel, boot, profile)
        first_line = interim_line(results, expected, cfg) if interim else None
        times = stage_times(*open_experiment(str(cfg.tracking.uri), str(cfg.tracking.experiment), profile),
                            profile=profile)
        if out_dir.exists():
            shutil.rmtree(out_dir / "figures", ignore_errors=True)
        out_dir.mkdir(parents=True, exist_ok=True)

        figures: dict[str, Any] = {}

        def attempt(key: str, title: str, draw):
            try:
                figures[key] = draw()
            except figs.Skipped as exc:
                figures[key] = (title, str(exc))
                log.info("figure %s skipped: %s", key, exc)

        attempt("category", "Success by goal category",
                lambda: figs.category_figure(results, out_dir, profile, boot.confidence))
        attempt("mix_weight", "Success and SoftSPL against the mixing weight",
                lambda: figs.mix_weight_figure(sel.sweep_points, sel.chosen_weight, sel.chosen_test,
                                               results.get("il"), out_dir, profile, boot))
        attempt("direct_action", "Trajectories: Ours vs LLM_direct_action",
                lambda: figs.trajectory_figure(sel.chosen.get(OURS), sel.chosen.get("direct_action"),
                                               "direct_action", "outcome", out_dir, profile))
        attempt("no_collision_check", "Trajectories: Ours vs LLM_no_collision_check",
                lambda: figs.trajectory_figure(sel.chosen.get(OURS),
                                               sel.chosen.get("no_collision_check"),
                                               "no_collision_check", "collisions", out_dir, profile))
        attempt("learning_curves", "Learning curves of the RL baselines",
                lambda: figs.learning_curve_figure(sel.chosen, out_dir, profile))
        for variant in tables.FINETUNED_VARIANTS:  # the held-out learning curve of each fine-tuned variant
            attempt(f"heldout_{variant}", f"Held-out learning curve: {variant}",
                    lambda v=variant: figs.heldout_curve_figure(sel.chosen.get(v), v, out_dir, profile))
        attempt("finetune_data", "Does Ours improve with data?",
                lambda: figs.finetune_data_figure(
                    *figs.finetune_data_runs(*open_experiment(str(cfg.tracking.uri), str(cfg.tracking.experiment),
                                                              profile), scratch, profile, composed, sel.notes),
                    out_dir, profile, boot))

        client = run_id = None
        if bool(settings.get("log_to_mlflow", True)):
            client, run_id = _start_report_run(sel, profile)
        try:
            md = out_dir / "report.md"
            tex = out_dir / "report.tex"
            md.write_text(render_markdown(sel, results, figures, profile, boot, weight_source, run_id, found, times,
                                         first_line))
            tex.write_text(render_latex(sel, results, figures, profile, boot, weight_source, run_id, found,
                                       first_line))
            pngs = sorted((out_dir / "figures").glob("*.png"))
            if client is not None:
                client.log_artifacts(run_id, str(out_dir))
                client.set_terminated(run_id, "FINISHED")
        except BaseException:
            if client is not None:
                client.set_terminated(run_id, "FAILED")
            raise
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    log.info("report written to %s (%d figures)%s", out_dir, len(pngs),
             f", MLflow run {run_id}" if run_id else "")
    return Report(out_dir, md, tex, pngs, run_id, sel, results, found)
