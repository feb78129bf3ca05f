"""Per-method results (bootstrap estimates, paired differences to Ours) and their tables.

Every table is rendered twice from the same `MethodResult`s: as markdown for report.md and
as booktabs LaTeX (laid out like the paper's tables) for report.tex.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from navllm.report.paper import METHODS, OURS, PAPER, TABLE3
from navllm.report.stats import Estimate, bootstrap_mean, paired_difference
from navllm.report.store import EvalRun
from navllm.sim.categories import CATEGORIES

METRICS = ("success", "soft_spl", "spl", "collisions", "distance_to_goal")
METRIC_LABELS = {"success": "Success", "soft_spl": "SoftSPL", "spl": "SPL",
                 "collisions": "Collisions", "distance_to_goal": "Distance to goal"}
DIGITS = {"collisions": 2, "distance_to_goal": 2}
NOT_RUN = "not run"


@dataclass
class MethodResult:
    variant: str
    run: EvalRun | None
    est: dict[str, Estimate] = field(default_factory=dict)
    diff: dict[str, Estimate] = field(default_factory=dict)  # this method minus Ours, paired
    categories: dict[str, Estimate] = field(default_factory=dict)
    episodes: int = 0
    homes: int = 0
    seed: str = ""
    confidence: float = 0.95

    @property
    def ran(self) -> bool:
        return self.run is not None


def compute_results(chosen: dict[str, EvalRun | None], resamples: int, seed: int,
                    confidence: float) -> dict[str, MethodResult]:
    kw = dict(resamples=resamples, seed=seed, confidence=confidence)
    ours = chosen.get(OURS)
    results = {}
    for variant, run in chosen.items():
        res = MethodResult(variant, run, confidence=confidence)
        if run is not None:
            table = run.episodes
            res.episodes = len(table)
            res.homes = int(table["scene_seed"].nunique()) if "scene_seed" in table else 0
            res.seed = run.tags.get("navllm.seed", "?")
            for m in METRICS:
                if m in table:
                    res.est[m] = bootstrap_mean(table[m], **kw)
            if "goal_category" in table and "success" in table:
                for cat, group in table.groupby("goal_category"):
                    res.categories[str(cat)] = bootstrap_mean(group["success"], **kw)
            if ours is not None and variant != OURS:
                for m in METRICS:
                    res.diff[m] = paired_difference(table, ours.episodes, m, **kw)
        results[variant] = res
    return results


# --- formatting ---------------------------------------------------------------------------


def fmt_est(est: Estimate | None, metric: str, signed: bool = False) -> str:
    if est is None or est.n == 0:
        return "-"
    d = DIGITS.get(metric, 3)
    sign = "+" if signed else ""
    return f"{est.mean:{sign}.{d}f} [{est.low:{sign}.{d}f}, {est.high:{sign}.{d}f}]"


def run_command(variant: str, profile: str) -> str:
    return f"python -m navllm.run +variant={variant} profile={profile}"


def paper_value(variant: str, metric: str) -> str:
    """The paper's number as the paper prints it (4 decimals), or "-" where it has none."""
    value = PAPER.get(variant, {}).get(metric)
    return "-" if value is None else f"{value:.4f}"


def ci_label(results: dict[str, MethodResult], latex: bool = False) -> str:
    """E.g. "95% bootstrap CI", at the confidence the results were computed at."""
    conf = next(iter(results.values())).confidence if results else 0.95
    percent = "\\%" if latex else "%"
    return f"{conf * 100:g}{percent} bootstrap CI"


def short(run_id: str) -> str:
    return run_id[:8]


# --- markdown -----------------------------------------------------------------------------


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _md_method_row(res: MethodResult, profile: str, metrics: list[str]) -> list[str]:
    label = METHODS[res.variant].label + (" (`full`)" if res.variant == OURS else f" (`{res.variant}`)")
    paper = [paper_value(res.variant, "success"), paper_value(res.variant, "soft_spl")]
    if not res.ran:
        cells = [f"{NOT_RUN}: `{run_command(res.variant, profile)}`"] + [NOT_RUN] * len(metrics)
        return [label, *paper, *cells, "-", "-"]
    ours = [fmt_est(res.est.get(m), m) for m in metrics]
    if res.variant == OURS:
        deltas = "reference"
    else:
        d_s, d_ss = res.diff.get("success"), res.diff.get("soft_spl")
        deltas = (f"{fmt_est(d_s, 'success', True)} / {fmt_est(d_ss, 'soft_spl', True)}"
                  f" (n={d_s.n if d_s else 0})") if d_s and d_s.n else "no matched episodes"
    return [label, *paper, *ours, deltas, f"{res.episodes} ({res.homes} homes), seed {res.seed}",
            f"`{short(res.run.run_id)}`"]


def markdown_grouped_table(spec, results: dict[str, MethodResult], profile: str) -> str:
    title, _caption, groups = spec
    metrics = ["success", "soft_spl", "spl", "collisions"]
    header = ["Method", "Success (paper)", "SoftSPL (paper)", *[f"{METRIC_LABELS[m]} (ours)" for m in metrics],
              "Δ Success / Δ SoftSPL vs Ours (paired)", "Episodes, seed", "Eval run"]
    rows = []
    for group, variants in groups:
        rows.append([f"*{group}*"] + [""] * (len(header) - 1))
        rows += [_md_method_row(results[v], profile, metrics) for v in variants]
    return f"### {title}\n\n" + _md_table(header, rows)


def markdown_table3(results: dict[str, MethodResult], profile: str) -> str:
    title, _caption, (other, ours) = TABLE3
    o, u = results[other], results[ours]
    header = ["Metric", f"{METHODS[other].label} (ours)", "Ours (ours)",
              f"Δ {METHODS[other].label} − Ours (paired)", f"{METHODS[other].label} (paper)", "Ours (paper)"]
    rows = []
    for m, label in (("success", "Success (↑)"), ("soft_spl", "SoftSPL (↑)"),
                     ("collisions", "Collision count (↓)")):
        cell_o = fmt_est(o.est.get(m), m) if o.ran else f"{NOT_RUN}: `{run_command(other, profile)}`"
        cell_u = fmt_est(u.est.get(m), m) if u.ran else f"{NOT_RUN}: `{run_command(ours, profile)}`"
        delta = fmt_est(o.diff.get(m), m, signed=True) if o.ran and u.ran else "-"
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
    header = ["Method", *[f"{c} (n={counts[c]})" for c in cats]]
    rows = []
    for v, res in results.items():
        label = METHODS[v].label
        if not res.ran:
            rows.append([label, f"{NOT_RUN}: `{run_command(v, profile)}`"] + [NOT_RUN] * (len(cats) - 1))
        else:
            rows.append([label, *[fmt_est(res.categories.get(c), "success") for c in cats]])
    return "### Success by goal category (beyond the paper)\n\n" + _md_table(header, rows)


def markdown_appendix(results: dict[str, MethodResult]) -> str:
    header = ["Method", "Variant", "Eval run id", "Upstream run ids", "Git commit", "Cache key",
              "Seed", "Mix weight"]
    rows = []
    for v, res in results.items():
        if not res.ran:
            rows.append([METHODS[v].label, f"`{v}`", NOT_RUN, "-", "-", "-", "-", "-"])
            continue
        r = res.run
        upstream = "<br>".join(f"{k}: `{u}`" for k, u in r.upstream.items()) or "-"
        commit = r.tags.get("navllm.git_commit", "?")[:12]
        if r.tags.get("navllm.git_dirty") == "true":
            commit += " (dirty)"
        weight = f"{r.mix_weight:g}" if r.mix_weight is not None else "-"
        rows.append([METHODS[v].label, f"`{v}`", f"`{r.run_id}`", upstream, f"`{commit}`",
                     f"`{r.tags.get('navllm.cache_key', '?')}`", r.tags.get("navllm.seed", "?"), weight])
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
    metrics = ["success", "soft_spl", "spl", "collisions"]
    ncols = 1 + 2 + len(metrics) + 2
    body = [
        r"& \multicolumn{2}{c}{Paper (HM3D val)} & \multicolumn{6}{c}{navllm, profile "
        + tex_escape(profile) + f" ({ci_label(results, True)}; "
        + r"$\Delta$ = method $-$ Ours, paired)} \\",
        r"\cmidrule(lr){2-3}\cmidrule(lr){4-9}",
        r"Methods & Success ($\uparrow$) & Soft SPL ($\uparrow$) & Success ($\uparrow$) & "
        r"Soft SPL ($\uparrow$) & SPL ($\uparrow$) & Collisions ($\downarrow$) & "
        r"$\Delta$ Success & $\Delta$ Soft SPL \\",
    ]
    for group, variants in groups:
        body += [r"\midrule \midrule", rf"\multicolumn{{{ncols}}}{{c}}{{\it \small {group}}} \\",
                 r"\midrule \midrule"]
        for v in variants:
            res = results[v]
            cells = [METHODS[v].latex, paper_value(v, "success"), paper_value(v, "soft_spl")]
            if not res.ran:
                cells += [rf"\multicolumn{{6}}{{c}}{{not run: \texttt{{{tex_escape(run_command(v, profile))}}}}}"]
            else:
                cells += [tex_est(res.est.get(m), m) for m in metrics]
                if v == OURS:
                    cells += ["--", "--"]
                else:
                    cells += [tex_est(res.diff.get("success"), "success", True),
                              tex_est(res.diff.get("soft_spl"), "soft_spl", True)]
            body.append(" & ".join(cells) + r" \\")
    return _tex_table(caption + f" Ours: navllm's numbers on profile {tex_escape(profile)}.",
                      label, "c|cc|cccccc", body)


def latex_table3(results: dict[str, MethodResult], profile: str) -> str:
    _title, caption, (other, ours) = TABLE3
    o, u = results[other], results[ours]
    body = [
        r"& \multicolumn{2}{c}{Paper (HM3D val)} & \multicolumn{3}{c}{navllm, profile "
        + tex_escape(profile) + f" ({ci_label(results, True)})" + r"} \\",
        r"\cmidrule(lr){2-3}\cmidrule(lr){4-6}",
        rf"Methods & {METHODS[other].latex} & Ours & {METHODS[other].latex} & Ours & $\Delta$ (paired) \\",
        r"\midrule",
    ]
    for m, label in (("success", r"Success ($\uparrow$)"), ("soft_spl", r"Soft SPL ($\uparrow$)"),
                     ("collisions", r"Collision Count ($\downarrow$)")):
        cells = [label, paper_value(other, m), paper_value(ours, m)]
        for res, v in ((o, other), (u, ours)):
            cells.append(tex_est(res.est.get(m), m) if res.ran
                         else rf"not run: \texttt{{{tex_escape(run_command(v, profile))}}}")
        cells.append(tex_est(o.diff.get(m), m, True) if o.ran and u.ran else "-")
        body.append(" & ".join(cells) + r" \\")
    return _tex_table(caption, "tbl:collision", "c|cc|ccc", body)


def latex_category_table(results: dict[str, MethodResult], profile: str) -> str:
    cats = category_names(results)
    if not cats:
        return ""
    body = [r"Methods & " + " & ".join(tex_escape(c) for c in cats) + r" \\", r"\midrule"]
    for v, res in results.items():
        if res.ran:
            cells = [tex_est(res.categories.get(c), "success") for c in cats]
        else:
            cells = [rf"\multicolumn{{{len(cats)}}}{{c}}{{not run: \texttt{{{tex_escape(run_command(v, profile))}}}}}"]
        body.append(" & ".join([METHODS[v].latex, *cells]) + r" \\")
    return _tex_table(f"Success by goal category on profile {tex_escape(profile)} (not in the paper; "
                      f"{ci_label(results, True)}).", "tbl:categories", "c|" + "c" * len(cats), body)
