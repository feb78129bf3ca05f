"""Per-method results (bootstrap estimates, paired differences to Ours) and their tables.

Every table is rendered twice from the same `MethodResult`s: as markdown for report.md and
as booktabs LaTeX (laid out like the paper's tables) for report.tex.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from navllm.report.paper import DEFAULT_MODE, METHODS, NAVLLM_VARIANTS, OURS, PAPER, ROWS, TABLE3, Row
from navllm.report.stats import NAN, Estimate, HierarchicalBootstrap
from navllm.report.store import EvalRun, machine_of
from navllm.sim.categories import CATEGORIES

METRICS = ("success", "soft_spl", "spl", "collisions", "distance_to_goal")
PARSE_RATE = "parse_failure_rate"  # parse failures per step (NavLLM rows): a ratio of sums
# steps that took the IL collector's most likely action, per step (NavLLM rows with the
# collector: full, direct_action, no_collision_check, sweep trials): a ratio of sums
FOLLOW_RATE = "suggestion_follow_rate"
# collisions per step (every row; beyond the paper, which counts per episode): a ratio of sums,
# so that an agent that never stops and plays every step is not charged for its episode length
COLLISION_RATE = "collisions_per_step"
RATES = {PARSE_RATE: ("parse_failures", "steps"), FOLLOW_RATE: ("followed_suggestion", "steps"),
         COLLISION_RATE: ("collisions", "steps")}  # rate -> (numerator, denominator) columns
METRIC_LABELS = {"success": "Success", "soft_spl": "SoftSPL", "spl": "SPL",
                 "collisions": "Collisions", "distance_to_goal": "Distance to goal",
                 PARSE_RATE: "Parse-failure rate", FOLLOW_RATE: "Follow rate",
                 COLLISION_RATE: "Collisions per step"}
DIGITS = {"collisions": 2, "distance_to_goal": 2, PARSE_RATE: 4, FOLLOW_RATE: 3, COLLISION_RATE: 4}
NOT_RUN = "not run"


@dataclass
class MethodResult:
    """One row: its runs (one per training seed) and their hierarchical-bootstrap estimates."""

    key: str
    row: Row
    runs: list[EvalRun] = field(default_factory=list)
    est: dict[str, Estimate] = field(default_factory=dict)
    diff: dict[str, Estimate] = field(default_factory=dict)  # this row minus Ours, paired
    categories: dict[str, Estimate] = field(default_factory=dict)
    per_seed: dict[str, dict[str, float]] = field(default_factory=dict)  # seed -> metric -> mean
    episodes: int = 0
    homes: int = 0
    confidence: float = 0.95

    @property
    def ran(self) -> bool:
        return bool(self.runs)

    @property
    def run(self) -> EvalRun | None:
        """The latest-started run (trajectories, backbone, provenance)."""
        return max(self.runs, key=lambda r: r.start_time) if self.runs else None

    @property
    def variant(self) -> str:
        return self.row.variant

    @property
    def mode(self) -> str:
        return self.row.mode

    @property
    def seeds(self) -> list[str]:
        return [r.seed for r in self.runs]

    @property
    def tables(self) -> list:
        return [r.episodes for r in self.runs]

    @property
    def is_navllm(self) -> bool:
        return self.variant in NAVLLM_VARIANTS


def compute_results(rows: dict[str, list[EvalRun]], boot: HierarchicalBootstrap
                    ) -> dict[str, MethodResult]:
    """Every row's estimates, and its paired difference to Ours (the `full` row)."""
    results = {}
    for key, runs in rows.items():
        res = MethodResult(key, ROWS[key], list(runs), confidence=boot.confidence)
        if runs:
            tables = res.tables
            for m in METRICS:
                res.est[m] = boot.estimate(tables, m, stream=key)
            if all("steps" in t for t in tables):
                res.est[COLLISION_RATE] = boot.estimate(tables, "collisions", stream=key, denominator="steps")
            if res.is_navllm:
                res.est[PARSE_RATE] = boot.estimate(tables, "parse_failures", stream=key,
                                                    denominator="steps")
                if all(has_follow_counts(t) for t in tables):
                    res.est[FOLLOW_RATE] = boot.estimate(tables, "followed_suggestion", stream=key,
                                                         denominator="steps")
            first = res.est.get("success") or next(iter(res.est.values()), NAN)
            res.episodes, res.homes = first.n, first.homes
            if all("goal_category" in t and "success" in t for t in tables):
                cats = sorted(set().union(*(set(t["goal_category"].astype(str)) for t in tables)))
                for cat in cats:
                    subset = [t[t["goal_category"].astype(str) == cat] for t in tables]
                    res.categories[cat] = boot.estimate(subset, "success", stream=key)
            for r in runs:
                table = r.episodes
                res.per_seed[r.seed] = {m: float(table[m].mean()) for m in ("success", "soft_spl") if m in table}
        results[key] = res
    ours = results.get(OURS)
    for key, res in results.items():
        if key != OURS and res.ran and ours is not None and ours.ran:
            for m in METRICS:
                res.diff[m] = boot.difference(res.tables, ours.tables, m, key, OURS)
            res.diff[COLLISION_RATE] = boot.difference(res.tables, ours.tables, "collisions", key, OURS,
                                                       denominator="steps")
    return results


def has_follow_counts(table) -> bool:
    """Whether an eval's episodes.csv counts followed suggestions (an agent with the collector
    writes a count per episode; one without leaves the column empty)."""
    return "followed_suggestion" in table and bool(table["followed_suggestion"].notna().all())


def fmt_est(est: Estimate | None, metric: str, signed: bool = False) -> str:
    if est is None or est.n == 0:
        return "-"
    d = DIGITS.get(metric, 3)
    sign = "+" if signed else ""
    return f"{est.mean:{sign}.{d}f} [{est.low:{sign}.{d}f}, {est.high:{sign}.{d}f}]"


def run_command(variant: str, profile: str, mode: str | None = None) -> str:
    extra = f" eval.mode={mode}" if mode is not None and mode != DEFAULT_MODE.get(variant) else ""
    return f"python -m navllm.run +variant={variant} profile={profile}{extra}"


def row_command(res: "MethodResult", profile: str) -> str:
    return run_command(res.variant, profile, res.mode)


def seeds_cell(res: "MethodResult") -> str:
    return ("seed " if len(res.seeds) == 1 else "seeds ") + ",".join(res.seeds)


def parse_cell(res: "MethodResult", latex: bool = False) -> str:
    if not res.is_navllm:
        return "n/a"
    return (tex_est if latex else fmt_est)(res.est.get(PARSE_RATE), PARSE_RATE)


def follow_cell(res: "MethodResult", latex: bool = False) -> str:
    """n/a for agents without the collector's suggestion (IL itself, no_ft, consecutive_obs, ...)."""
    if FOLLOW_RATE not in res.est:
        return "n/a"
    return (tex_est if latex else fmt_est)(res.est[FOLLOW_RATE], FOLLOW_RATE)


def paper_value(variant: str, metric: str) -> str:
    """The paper's number as the paper prints it (4 decimals), or "-" where it has none."""
    value = PAPER.get(variant, {}).get(metric)
    return "-" if value is None else f"{value:.4f}"


def ci_label(results: dict[str, MethodResult], latex: bool = False) -> str:
    """E.g. "95% bootstrap CI", at the confidence the results were computed at."""
    conf = next(iter(results.values())).confidence if results else 0.95
    percent = "\\%" if latex else "%"
    return f"{conf * 100:g}{percent} hierarchical-bootstrap CI"


def short(run_id: str) -> str:
    return run_id[:8]


# --- markdown -----------------------------------------------------------------------------


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _md_method_row(res: MethodResult, profile: str, metrics: list[str]) -> list[str]:
    label = res.row.label + f" (`{res.variant}`)"
    paper = ["-", "-"] if res.row.extra else [paper_value(res.variant, "success"),
                                               paper_value(res.variant, "soft_spl")]
    if not res.ran:
        cells = [f"{NOT_RUN}: `{row_command(res, profile)}`"] + [NOT_RUN] * (len(metrics) - 1)
        return [label, res.mode, *paper, *cells, "-", "-", "-", "-", "-"]
    ours = [fmt_est(res.est.get(m), m) for m in metrics]
    if res.key == OURS:
        deltas = "reference"
    else:
        d_s, d_ss = res.diff.get("success"), res.diff.get("soft_spl")
        deltas = (f"{fmt_est(d_s, 'success', True)} / {fmt_est(d_ss, 'soft_spl', True)}"
                  f" (n={d_s.n if d_s else 0})") if d_s and d_s.n else "no matched episodes"
    runs = ", ".join(f"`{short(r.run_id)}`" for r in res.runs)
    return [label, res.mode, *paper, *ours, parse_cell(res), follow_cell(res), deltas,
            f"{res.episodes} ({res.homes} homes), {seeds_cell(res)}", runs]


TABLE_METRICS = ["success", "soft_spl", "spl", "collisions"]


def markdown_grouped_table(spec, results: dict[str, MethodResult], profile: str) -> str:
    title, _caption, groups = spec
    header = ["Method", "Mode", "Success (paper)", "SoftSPL (paper)",
              *[f"{METRIC_LABELS[m]} (ours)" for m in TABLE_METRICS], "Parse-failure rate",
              "Follow rate", "Δ Success / Δ SoftSPL vs Ours (paired)", "Episodes, seeds", "Eval runs"]
    rows = []
    for group, keys in groups:
        rows.append([f"*{group}*"] + [""] * (len(header) - 1))
        rows += [_md_method_row(results[k], profile, TABLE_METRICS) for k in keys]
    return f"### {title}\n\n" + _md_table(header, rows)


def markdown_table3(results: dict[str, MethodResult], profile: str) -> str:
    title, _caption, (other, ours) = TABLE3
    o, u = results[other], results[ours]
    name = METHODS[other].label
    header = ["Metric", f"{name} (ours)", "Ours (ours)", f"Δ {name} − Ours (paired)",
              f"{name} (paper)", "Ours (paper)"]
    rows = [["Mode", o.mode, u.mode, "", "", ""]]
    for m, label in (("success", "Success (↑)"), ("soft_spl", "SoftSPL (↑)"),
                     ("collisions", "Collision count (↓)"),
                     (COLLISION_RATE, "Collisions per step (↓; beyond the paper)"), (PARSE_RATE, "Parse-failure rate"),
                     (FOLLOW_RATE, "Follow rate")):
        cell_o = fmt_est(o.est.get(m), m) if o.ran else f"{NOT_RUN}: `{row_command(o, profile)}`"
        cell_u = fmt_est(u.est.get(m), m) if u.ran else f"{NOT_RUN}: `{row_command(u, profile)}`"
        delta = fmt_est(o.diff.get(m), m, signed=True) if o.ran and u.ran and m in o.diff else "-"
        rows.append([label, cell_o, cell_u, delta, paper_value(other, m), paper_value(ours, m)])
    return f"### {title}\n\n" + _md_table(header, rows)


def category_names(results: dict[str, MethodResult]) -> list[str]:
    seen = {c for r in results.values() for c in r.categories}
    ordered = [c for c in CATEGORIES if c in seen]
    return ordered + sorted(seen - set(ordered))


def markdown_category_table(results: dict[str, MethodResult], profile: str) -> str:
    cats = category_names(results)
    if not cats:
        return "### Success by goal category\n\nNo eval run has per-episode goal categories."
    counts = {c: max((r.categories[c].n for r in results.values() if c in r.categories), default=0)
              for c in cats}
    header = ["Method", "Mode", *[f"{c} (n={counts[c]})" for c in cats]]
    rows = []
    for res in results.values():
        if not res.ran:
            rows.append([res.row.label, res.mode, f"{NOT_RUN}: `{row_command(res, profile)}`"]
                        + [NOT_RUN] * (len(cats) - 1))
        else:
            rows.append([res.row.label, res.mode, *[fmt_est(res.categories.get(c), "success") for c in cats]])
    return "### Success by goal category (beyond the paper)\n\n" + _md_table(header, rows)


def markdown_seed_table(results: dict[str, MethodResult]) -> str:
    """Between-seed spread: each training seed's mean, their min-max and std (rows with 2+ seeds)."""
    several = [r for r in results.values() if len(r.runs) > 1]
    if not several:
        return ("### Between-seed spread\n\nEvery row has one training seed: no between-seed spread "
                "to show (run the ablation with `seed=0,1,2` for several).")
    header = ["Method", "Mode", "Seeds", "Success per seed", "Success min–max (std)",
              "SoftSPL per seed", "SoftSPL min–max (std)"]
    rows = []
    for res in several:
        cells = [res.row.label, res.mode, ",".join(res.seeds)]
        for m in ("success", "soft_spl"):
            vals = [res.per_seed[s][m] for s in res.seeds if m in res.per_seed.get(s, {})]
            cells.append(", ".join(f"{v:.3f}" for v in vals))
            cells.append(f"{min(vals):.3f}–{max(vals):.3f} ({_std(vals):.3f})" if vals else "-")
        rows.append(cells)
    return ("### Between-seed spread\n\nPer training seed, the mean over that seed's episodes; the "
            "tables' intervals already include the seeds (resampled in the bootstrap).\n\n"
            + _md_table(header, rows))


def _std(vals: list[float]) -> float:
    n = len(vals)
    mean = sum(vals) / n
    return (sum((v - mean) ** 2 for v in vals) / (n - 1)) ** 0.5 if n > 1 else 0.0


def markdown_appendix(results: dict[str, MethodResult]) -> str:
    header = ["Method", "Variant", "Mode", "Eval run id", "Upstream run ids", "Git commit",
              "Machine", "Cache key", "Seed", "Mix weight", "World key"]
    rows = []
    for res in results.values():
        if not res.ran:
            rows.append([res.row.label, f"`{res.variant}`", res.mode, NOT_RUN] + ["-"] * 7)
            continue
        for r in res.runs:
            upstream = "<br>".join(f"{k}: `{u}`" for k, u in r.upstream.items()) or "-"
            commit = r.tags.get("navllm.git_commit", "?")[:12]
            if r.tags.get("navllm.git_dirty") == "true":
                commit += " (dirty)"
            weight = f"{r.mix_weight:g}" if r.mix_weight is not None else "-"
            rows.append([res.row.label, f"`{res.variant}`", res.mode, f"`{r.run_id}`", upstream,
                         f"`{commit}`", machine_of(r) or "-", f"`{r.tags.get('navllm.cache_key', '?')}`",
                         r.seed, weight,
                         f"`{r.world_key}`"])
    return _md_table(header, rows)


# --- LaTeX (booktabs, as in the paper) ----------------------------------------------------


def tex_escape(text: str) -> str:
    if text.startswith("$") or "\\" in text:
        return text  # already LaTeX (method names typeset as in the paper)
    for a, b in (("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#")):
        text = text.replace(a, b)
    return text


def tex_est(est: Estimate | None, metric: str, signed: bool = False) -> str:
    if est is None or est.n == 0:
        return "-"
    d = DIGITS.get(metric, 3)
    sign = "+" if signed else ""
    return (f"{est.mean:{sign}.{d}f}\\,{{\\scriptsize[{est.low:{sign}.{d}f}, "
            f"{est.high:{sign}.{d}f}]}}")


def _tex_table(caption: str, label: str, colspec: str, body: list[str]) -> str:
    return "\n".join([
        r"\begin{table*}[t!]", r"\centering", rf"\caption{{{caption}}}", r"\vspace{-2mm}",
        r"\resizebox{\linewidth}{!}{%", rf"\begin{{tabular}}{{{colspec}}}", r"\toprule",
        *body, r"\bottomrule", r"\end{tabular}}", rf"\label{{{label}}}", r"\end{table*}",
    ])


def latex_grouped_table(spec, results: dict[str, MethodResult], profile: str, label: str) -> str:
    title, caption, groups = spec
    ncols = 2 + 2 + len(TABLE_METRICS) + 4
    body = [
        r"& & \multicolumn{2}{c}{Paper (HM3D val)} & \multicolumn{8}{c}{navllm, profile "
        + tex_escape(profile) + f" ({ci_label(results, True)}; "
        + r"$\Delta$ = method $-$ Ours, paired)} \\",
        r"\cmidrule(lr){3-4}\cmidrule(lr){5-12}",
        r"Methods & Mode & Success ($\uparrow$) & Soft SPL ($\uparrow$) & Success ($\uparrow$) & "
        r"Soft SPL ($\uparrow$) & SPL ($\uparrow$) & Collisions ($\downarrow$) & Parse fail. & Follow & "
        r"$\Delta$ Success & $\Delta$ Soft SPL \\",
    ]
    for group, keys in groups:
        body += [r"\midrule \midrule", rf"\multicolumn{{{ncols}}}{{c}}{{\it \small {group}}} \\",
                 r"\midrule \midrule"]
        for k in keys:
            res = results[k]
            paper = ["-", "-"] if res.row.extra else [paper_value(res.variant, "success"),
                                                       paper_value(res.variant, "soft_spl")]
            cells = [res.row.latex, res.mode, *paper]
            if not res.ran:
                cells += [rf"\multicolumn{{8}}{{c}}{{not run: \texttt{{{tex_escape(row_command(res, profile))}}}}}"]
            else:
                cells += [tex_est(res.est.get(m), m) for m in TABLE_METRICS]
                cells += [parse_cell(res, True), follow_cell(res, True)]
                if k == OURS:
                    cells += ["--", "--"]
                else:
                    cells += [tex_est(res.diff.get("success"), "success", True),
                              tex_est(res.diff.get("soft_spl"), "soft_spl", True)]
            body.append(" & ".join(cells) + r" \\")
    return _tex_table(caption + f" Ours: navllm's numbers on profile {tex_escape(profile)}.",
                      label, "c|c|cc|cccccccc", body)


def latex_table3(results: dict[str, MethodResult], profile: str) -> str:
    _title, caption, (other, ours) = TABLE3
    o, u = results[other], results[ours]
    body = [
        r"& \multicolumn{2}{c}{Paper (HM3D val)} & \multicolumn{3}{c}{navllm, profile "
        + tex_escape(profile) + f" ({ci_label(results, True)})" + r"} \\",
        r"\cmidrule(lr){2-3}\cmidrule(lr){4-6}",
        rf"Methods & {METHODS[other].latex} & Ours & {METHODS[other].latex} & Ours & $\Delta$ (paired) \\",
        r"\midrule",
        rf"Mode & & & {o.mode} & {u.mode} & \\",
    ]
    for m, label in (("success", r"Success ($\uparrow$)"), ("soft_spl", r"Soft SPL ($\uparrow$)"),
                     ("collisions", r"Collision Count ($\downarrow$)"),
                     (COLLISION_RATE, r"Collisions per step ($\downarrow$; beyond the paper)"),
                     (PARSE_RATE, "Parse-failure rate"),
                     (FOLLOW_RATE, "Follow rate")):
        cells = [label, paper_value(other, m), paper_value(ours, m)]
        for res in (o, u):
            cells.append(tex_est(res.est.get(m), m) if res.ran
                         else rf"not run: \texttt{{{tex_escape(row_command(res, profile))}}}")
        cells.append(tex_est(o.diff.get(m), m, True) if o.ran and u.ran and m in o.diff else "-")
        body.append(" & ".join(cells) + r" \\")
    return _tex_table(caption, "tbl:collision", "c|cc|ccc", body)


def latex_category_table(results: dict[str, MethodResult], profile: str) -> str:
    cats = category_names(results)
    if not cats:
        return ""
    body = [r"Methods & Mode & " + " & ".join(tex_escape(c) for c in cats) + r" \\", r"\midrule"]
    for res in results.values():
        if res.ran:
            cells = [tex_est(res.categories.get(c), "success") for c in cats]
        else:
            cells = [rf"\multicolumn{{{len(cats)}}}{{c}}{{not run: \texttt{{{tex_escape(row_command(res, profile))}}}}}"]
        body.append(" & ".join([res.row.latex, res.mode, *cells]) + r" \\")
    return _tex_table(f"Success by goal category on profile {tex_escape(profile)} (not in the paper; "
                      f"{ci_label(results, True)}).", "tbl:categories", "c|c|" + "c" * len(cats), body)


# --- the soft-token shuffle (teacher-forced, logged by fine-tuning) ------------------------

FINETUNED_VARIANTS = tuple(v for v in NAVLLM_VARIANTS if v != "no_ft")
SHUFFLE_COLUMNS = [("obs/changed", "Obs shuffled: action changed"), ("obs/nll_rise", "Obs shuffled: NLL rise"),
                   ("history/changed", "History shuffled: action changed"),
                   ("history/nll_rise", "History shuffled: NLL rise")]
SHUFFLE_NOTE = ("Teacher-forced on the val homes' demonstrations at the end of fine-tuning "
                "(navllm/training/heldout.py): the observation tokens, then the history tokens, are permuted "
                "across the scored steps (the text prompt stays); *action changed*: the share of steps whose "
                "chosen action changes; *NLL rise*: the target answer's NLL per token, shuffled minus not. "
                "Near 0 for both: the answer does not read those tokens.")


def finetune_run_metrics(run: EvalRun | None) -> tuple[str, dict[str, float]] | None:
    """(run id, metrics) of the fine-tuning run upstream of an eval run, or None."""
    train_id = run.upstream.get("finetune") if run is not None else None
    if train_id is None:
        return None
    return train_id, run.client.get_run(train_id).data.metrics


def shuffle_rows(chosen: dict[str, EvalRun | None]) -> list[tuple[str, str, dict[str, float] | None]]:
    """(variant, fine-tuning run id or "", its shuffle/* metrics or None) per fine-tuned variant."""
    rows = []
    for variant in FINETUNED_VARIANTS:
        found = finetune_run_metrics(chosen.get(variant))
        if found is None:
            rows.append((variant, "", None))
            continue
        train_id, metrics = found
        values = {k: metrics[f"shuffle/{k}"] for k, _ in SHUFFLE_COLUMNS if f"shuffle/{k}" in metrics}
        rows.append((variant, train_id, values or None))
    return rows


def _shuffle_cell(values: dict[str, float] | None, key: str) -> str:
    if values is None or key not in values:
        return "-"
    return f"{values[key]:+.4f}" if key.endswith("nll_rise") else f"{values[key]:.3f}"


def markdown_shuffle_table(chosen: dict[str, EvalRun | None], profile: str) -> str:
    header = ["Variant"] + [label for _, label in SHUFFLE_COLUMNS] + ["Fine-tuning run"]
    rows = []
    for variant, train_id, values in shuffle_rows(chosen):
        name = METHODS[variant].label
        if not train_id:
            rows.append([name] + ["-"] * len(SHUFFLE_COLUMNS) + [f"{NOT_RUN}: `{run_command(variant, profile)}`"])
            continue
        rows.append([name] + [_shuffle_cell(values, k) for k, _ in SHUFFLE_COLUMNS]
                    + [f"`{short(train_id)}`" + ("" if values else " (no shuffle/* logged)")])
    return "### Soft-token shuffle\n\n" + SHUFFLE_NOTE + "\n\n" + _md_table(header, rows)


def latex_shuffle_table(chosen: dict[str, EvalRun | None], profile: str) -> str:
    body = ["Variant & " + " & ".join(tex_escape(label) for _, label in SHUFFLE_COLUMNS) + r" \\", r"\midrule"]
    for variant, _train_id, values in shuffle_rows(chosen):
        body.append(" & ".join([METHODS[variant].latex] + [tex_escape(_shuffle_cell(values, k))
                                                           for k, _ in SHUFFLE_COLUMNS]) + r" \\")
    return _tex_table(tex_escape(SHUFFLE_NOTE), "tbl:shuffle", "l" + "c" * len(SHUFFLE_COLUMNS), body)
