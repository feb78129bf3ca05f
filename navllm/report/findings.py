"""The paper's claims, one line each, with our paired difference, its interval and a verdict.

Every claim says "A is better than B" in one metric. Our evidence is the paired difference
Δ = A − B on the episodes both played (hierarchical bootstrap, navllm.report.stats), and

- holds: the interval excludes 0 in the claimed direction (Δ > 0; Δ < 0 for collisions),
- reversed: the interval excludes 0 the other way,
- inconclusive: the interval contains 0,
- not run: a row the claim needs has no run (the line names the command).

The sweep's claim ("the best mixing weight is 0.8") is tested like the others, on the val
episodes: when 0.8 has the best val success, Δ = success(0.8) − success(the next-best w), which
holds only when its interval excludes 0 (a tie or a one-episode lead is inconclusive, not a
win); otherwise Δ = success(best w) − success(0.8): reversed when its interval excludes 0,
else inconclusive.
"""
from __future__ import annotations

from dataclasses import dataclass

from navllm.report.paper import METHODS, PAPER, PAPER_MIX_WEIGHT, ROWS
from navllm.report.stats import Estimate, HierarchicalBootstrap
from navllm.report.store import Selection, best_point, same_weight
from navllm.report.tables import COLLISION_RATE, DIGITS, METRIC_LABELS, RATES, MethodResult, fmt_est, row_command

HOLDS, REVERSED, INCONCLUSIVE, NOT_RUN = "holds", "reversed", "inconclusive", "not run"
VERDICT_RULE = (
    "Δ = the claimed-better method minus the other, paired on the same episodes (same world, "
    "same episode ids; hierarchical bootstrap). **holds**: the interval excludes 0 in the "
    "claimed direction (Δ > 0; for fewer collisions Δ < 0); **reversed**: it excludes 0 the other way; **inconclusive**: it "
    "contains 0; **not run**: a row the claim needs has no run. Mixing weight, on val: when "
    f"{PAPER_MIX_WEIGHT:g} has the best success, Δ = success({PAPER_MIX_WEIGHT:g}) − success(next-best w): "
    f"holds when its interval excludes 0, else inconclusive; otherwise Δ = success(best w) − "
    f"success({PAPER_MIX_WEIGHT:g}): reversed when its interval excludes 0, else inconclusive."
)

# (source, better row, worse row, metric); collisions: fewer is better.
ORDER_PAIRS = [("rl", "semexp"), ("semexp", "il"), ("il", "rl_ft"), ("rl_ft", "full")]
VARIANT_PAIRS = [("no_ft", "consecutive_obs"), ("consecutive_obs", "direct_action"),
                 ("direct_action", "full")]
CLAIMS = (
    [("Table 1", hi, lo, m) for m in ("success", "soft_spl") for lo, hi in ORDER_PAIRS]
    + [("Table 2", hi, lo, m) for m in ("success", "soft_spl") for lo, hi in VARIANT_PAIRS]
    + [("Table 3", "full", "no_collision_check", m) for m in ("success", "soft_spl", "collisions", COLLISION_RATE)]
    + [("Ours vs IL, default modes", "full", "il", m) for m in ("success", "soft_spl")]
    + [("Ours vs IL, both argmax", "full", "il_argmax", m) for m in ("success", "soft_spl")]
    + [("Ours vs IL, both sampled", "full_sampled", "il", m) for m in ("success", "soft_spl")]
)
LOWER_IS_BETTER = {"collisions", COLLISION_RATE}  # collisions per step: beyond the paper (not reported)


@dataclass
class Finding:
    source: str
    claim: str  # markdown
    paper: str
    delta: Estimate | None
    verdict: str
    note: str = ""  # markdown: the command for a missing row, the sweep's weights


def verdict(delta: Estimate, lower_is_better: bool = False) -> str:
    sign = -1.0 if lower_is_better else 1.0
    low, high = sorted((sign * delta.low, sign * delta.high))
    if not (low == low and high == high):  # nan: no matched episodes
        return INCONCLUSIVE
    if low > 0:
        return HOLDS
    if high < 0:
        return REVERSED
    return INCONCLUSIVE


def _paper_cell(better: str, worse: str, metric: str) -> str:
    """The paper's numbers of the two methods (one evaluation mode each in the paper)."""
    def one(key):
        variant = ROWS[key].variant
        value = PAPER.get(variant, {}).get(metric)
        return f"{METHODS[variant].label} " + ("not reported" if value is None else f"{value:.4f}")

    op = "<" if metric in LOWER_IS_BETTER else ">"
    return f"{one(better)} {op} {one(worse)}"


def pair_findings(results: dict[str, MethodResult], boot: HierarchicalBootstrap,
                  profile: str) -> list[Finding]:
    out = []
    for source, better, worse, metric in CLAIMS:
        b, w = results[better], results[worse]
        fewer = metric in LOWER_IS_BETTER
        word = "fewer" if fewer else "higher"
        claim = (f"{METHODS[b.variant].label} has {word} {METRIC_LABELS[metric]} than "
                 f"{METHODS[w.variant].label} ({b.mode} vs {w.mode})")
        paper = _paper_cell(better, worse, metric)
        missing = [r for r in (b, w) if not r.ran]
        if missing:
            note = "; ".join(f"`{row_command(r, profile)}`" for r in missing)
            out.append(Finding(source, claim, paper, None, NOT_RUN, note))
            continue
        column, denominator = RATES.get(metric, (metric, None))
        delta = boot.difference(b.tables, w.tables, column, better, worse, denominator=denominator)
        out.append(Finding(source, claim, paper, delta, verdict(delta, fewer)))
    return out


def sweep_finding(sel: Selection, boot: HierarchicalBootstrap, profile: str) -> Finding:
    claim = f"The best mixing weight is {PAPER_MIX_WEIGHT:g} (val Success)"
    paper = f"w = {PAPER_MIX_WEIGHT:g}"
    points = sel.sweep_points
    if len(points) < 2:
        return Finding("Mixing-weight sweep", claim, paper, None, NOT_RUN,
                       f"{len(points)} val sweep point(s); `python -m navllm.run -m +sweep=mixing_weight "
                       f"profile={profile}`")
    weights = ", ".join(f"{p.weight:g}" for p in points)
    paper_point = next((p for p in points if same_weight(p.weight, PAPER_MIX_WEIGHT)), None)
    if paper_point is None:
        return Finding("Mixing-weight sweep", claim, paper, None, NOT_RUN,
                       f"no val trial at w = {PAPER_MIX_WEIGHT:g} (weights: {weights})")
    best = next(p for p in points if same_weight(p.weight, sel.chosen_weight))
    note = f"best w = {best.weight:g} of {weights}"
    if sel.chosen_test:
        test = boot.estimate([r.episodes for r in sel.chosen_test], "success", stream=f"test w={best.weight:g}")
        note += f"; test Success at w = {best.weight:g}: {fmt_est(test, 'success')}"
    if best is paper_point:  # 0.8 leads: by more than the noise? (ties: the lowest other weight)
        runner_up = best_point([p for p in points if p is not paper_point], lambda p: p.mean_success,
                               lambda p: False, lambda p: p.weight)
        delta = boot.difference([r.episodes for r in paper_point.runs], [r.episodes for r in runner_up.runs],
                                "success", f"w={paper_point.weight:g}", f"w={runner_up.weight:g}")
        claim = f"Success at w = {PAPER_MIX_WEIGHT:g} (the best) minus at the next-best w ({runner_up.weight:g}), val"
        return Finding("Mixing-weight sweep", claim, paper, delta, verdict(delta), note)
    delta = boot.difference([r.episodes for r in best.runs], [r.episodes for r in paper_point.runs],
                            "success", f"w={best.weight:g}", f"w={paper_point.weight:g}")
    claim = f"Success at the best w ({best.weight:g}) minus at w = {PAPER_MIX_WEIGHT:g}, val"
    return Finding("Mixing-weight sweep", claim, paper, delta,
                   INCONCLUSIVE if delta.contains(0.0) else REVERSED, note)


def findings(results: dict[str, MethodResult], sel: Selection, boot: HierarchicalBootstrap,
             profile: str) -> list[Finding]:
    return pair_findings(results, boot, profile) + [sweep_finding(sel, boot, profile)]


def _delta_md(f: Finding, metric_digits: int = 3) -> str:
    if f.delta is None:
        return "-"
    d = f.delta
    return (f"{d.mean:+.{metric_digits}f} [{d.low:+.{metric_digits}f}, {d.high:+.{metric_digits}f}] "
            f"(n={d.n}, {d.seeds} seed{'s' if d.seeds != 1 else ''})")


def _digits(f: Finding) -> int:
    if METRIC_LABELS[COLLISION_RATE] in f.claim:
        return DIGITS[COLLISION_RATE]
    return DIGITS.get("collisions", 3) if "Collisions" in f.claim else 3


def interim_note(interim: str | None) -> str:
    """What an interim report's verdicts say of themselves (`interim`: its first line)."""
    if interim is None:
        return ""
    return (f" **Interim verdicts** ({interim[len('interim: '):]}): each may change as the "
            "ablation's later rounds add homes.")


def _verdict_cell(f: Finding, interim: str | None) -> str:
    return f"**{f.verdict}**" + (" (interim)" if interim is not None else "")


def markdown_findings(items: list[Finding], confidence: float, interim: str | None = None) -> str:
    """The findings table; `interim` (an interim report's first line) marks every verdict interim."""
    counts = {v: sum(f.verdict == v for f in items) for v in (HOLDS, REVERSED, INCONCLUSIVE, NOT_RUN)}
    summary = ", ".join(f"{n} {v}" for v, n in counts.items())
    lines = ["## Findings: the paper's claims", f"{len(items)} claims: {summary}.{interim_note(interim)} "
             f"{VERDICT_RULE} Intervals: {confidence * 100:g}%.", "",
             "| Source | Claim | Paper | Ours: Δ [CI] | Verdict | Note |", "|---|---|---|---|---|---|"]
    for f in items:
        lines.append(f"| {f.source} | {f.claim} | {f.paper} | {_delta_md(f, _digits(f))} | "
                     f"{_verdict_cell(f, interim)} | {f.note} |")
    return "\n".join(lines)


def latex_findings(items: list[Finding], confidence: float, md_to_tex, interim: str | None = None) -> str:
    rule = (interim_note(interim).strip() + " " if interim else "") + VERDICT_RULE
    body = [r"\section*{Findings: the paper's claims}", md_to_tex(rule)
            + md_to_tex(f" Intervals: {confidence * 100:g}%."), "", r"{\small",
            r"\begin{longtable}{p{0.12\linewidth}p{0.30\linewidth}p{0.17\linewidth}p{0.20\linewidth}l}",
            r"\toprule", r"Source & Claim & Paper & Ours: $\Delta$ [CI] & Verdict \\", r"\midrule"]
    for f in items:
        delta = md_to_tex(_delta_md(f, _digits(f)))
        note = (r"\newline {\scriptsize " + md_to_tex(f.note) + "}") if f.note else ""
        body.append(" & ".join([md_to_tex(f.source), md_to_tex(f.claim) + note, md_to_tex(f.paper),
                                delta, md_to_tex(_verdict_cell(f, interim))]) + r" \\")
    body += [r"\bottomrule", r"\end{longtable}}"]
    return "\n".join(body)

