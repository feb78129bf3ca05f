"""Where the time goes: every stage's compute time, read back from the MLflow store.

Each computed stage is one FINISHED MLflow run (tag `navllm.stage`); a stage reused from the
cache logs no run, so the table sums what was really computed. Runs of parallel jobs overlap, so
the stage times add up to more than the wall time; `span` (first start to last end) is the
store's wall time when one ablation filled it in one piece, `busy` the time some stage computed.
"""
from __future__ import annotations

from dataclasses import dataclass

import pandas as pd
from mlflow.entities import ViewType
from mlflow.tracking import MlflowClient

from navllm.tracking.mlflow_store import REUSED_TAG

STAGE_TAG = "navllm.stage"


@dataclass
class StageTimes:
    table: pd.DataFrame  # one row per stage: runs, minutes (sum), share, longest (min), variant of the longest
    span_min: float      # first start to last end, minutes
    busy_min: float      # minutes in which some stage was computing (the span less its gaps)
    runs: int


def stage_times(client: MlflowClient, experiment_id: str, profile: str | None = None) -> StageTimes | None:
    """The compute time of every stage in the experiment, longest first; None without stage runs."""
    rows = []
    for run in client.search_runs([experiment_id], filter_string="attributes.status = 'FINISHED'",
                                  run_view_type=ViewType.ACTIVE_ONLY, max_results=50000):
        tags, info = run.data.tags, run.info
        stage = tags.get(STAGE_TAG)
        # a sweep's run is the parent of its trials, whose stages are counted on their own
        if stage in (None, "report", "sweep") or info.end_time is None or info.start_time is None:
            continue
        if profile is not None and tags.get("navllm.profile", profile) != profile:
            continue
        if tags.get(REUSED_TAG) == "true":  # records a stage another run computed: no compute time
            continue
        trial = "mlflow.parentRunId" in tags
        rows.append({"stage": stage + (" (sweep trial)" if trial else ""),
                     "variant": tags.get("navllm.variant", "?"),
                     "start": info.start_time, "end": info.end_time,
                     "minutes": (info.end_time - info.start_time) / 60000.0})
    if not rows:
        return None
    runs = pd.DataFrame(rows)
    grouped = runs.groupby("stage")
    table = pd.DataFrame({
        "runs": grouped.size(),
        "minutes": grouped["minutes"].sum(),
        "longest_min": grouped["minutes"].max(),
        "longest_variant": grouped.apply(lambda g: g.loc[g["minutes"].idxmax(), "variant"],
                                         include_groups=False),
    }).sort_values("minutes", ascending=False)
    table["share"] = table["minutes"] / table["minutes"].sum()
    span = (runs["end"].max() - runs["start"].min()) / 60000.0
    return StageTimes(table.reset_index(), float(span), busy_minutes(runs[["start", "end"]].to_numpy()), len(runs))


def busy_minutes(intervals) -> float:
    """The length of the union of (start, end) intervals in ms, in minutes: a store filled in
    pieces, or by ablations days apart, reads its working time without the gaps."""
    total, reach = 0.0, None
    for start, end in sorted(map(tuple, intervals)):
        if reach is None or start > reach:
            total, reach = total + (end - start), end
        elif end > reach:
            total, reach = total + (end - reach), end
    return total / 60000.0


def markdown_stage_times(times: StageTimes | None) -> str:
    if times is None:
        return "No stage runs in this experiment."
    lines = [f"{times.runs} computed stage runs; first start to last end: {times.span_min:.1f} min, of which "
             f"{times.busy_min:.1f} with some stage computing (the rest: gaps between pieces or runs, job "
             "start-up). Stages of parallel jobs overlap, so their minutes add up to more. Stages reused "
             "from the cache log no run and cost nothing here.", "",
             "| stage | runs | minutes | share | longest run (min, variant) |",
             "|---|---:|---:|---:|---|"]
    for row in times.table.itertuples(index=False):
        lines.append(f"| {row.stage} | {row.runs} | {row.minutes:.1f} | {row.share:.0%} | "
                     f"{row.longest_min:.1f} ({row.longest_variant}) |")
    lines.append(f"| **all** | {times.runs} | {times.table['minutes'].sum():.1f} | 100% | |")
    return "\n".join(lines)
