"""The report's fine-tuning pieces, read from a real MLflow sqlite store written here: the
held-out learning curve figure, the soft-token shuffle table and the data-scale figure."""
import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from navllm.report import figures as figs
from navllm.report import tables
from navllm.report.stats import HierarchicalBootstrap
from navllm.report.store import EvalRun


def _eval_run(client, exp, tmp, variant, split, success, upstream=None, parent=None, start=0):
    tags = {"navllm.stage": "eval", "navllm.variant": variant, "navllm.profile": "tiny", "navllm.seed": "0",
            **{f"navllm.eval.{k}": v for k, v in zip(("split", "world", "episodes", "max_steps", "mode"),
                                                        (split, f"{split}world", "8", "40", "argmax"))}}
    if upstream:
        tags["navllm.upstream.finetune"] = upstream
    if parent:
        tags["mlflow.parentRunId"] = parent
    run_id = client.create_run(exp, start_time=1_000_000_000_000 + start, tags=tags).info.run_id
    n = len(success)
    table = pd.DataFrame({"episode_id": [str(i) for i in range(n)], "scene_seed": np.arange(n) % 2,
                          "success": np.asarray(success, float), "soft_spl": np.asarray(success, float) * 0.5,
                          "collisions": 2, "steps": 30})
    path = tmp / f"ep_{run_id}" / "episodes.csv"
    path.parent.mkdir()
    table.to_csv(path, index=False)
    client.log_artifact(run_id, str(path))
    client.set_terminated(run_id, "FINISHED")
    return run_id


def _finetune_run(client, exp, pairs, curve=True, shuffle=True):
    run_id = client.create_run(exp, tags={"navllm.stage": "finetune"}).info.run_id
    client.log_param(run_id, "pairs_per_epoch", pairs)
    client.log_param(run_id, "epochs", 1.0)
    client.log_param(run_id, "iterations", pairs // 6)
    if curve:
        for i, step in enumerate((0, 300, 600)):
            client.log_metric(run_id, "heldout/nll", 3.0 - i, step=step)
            for key in figs.HELDOUT_RATES:
                client.log_metric(run_id, f"heldout/{key}", 0.1 * (i + 1), step=step)
    if shuffle:
        for key, value in (("obs/changed", 0.25), ("obs/nll_rise", 0.5), ("history/changed", 0.0),
                           ("history/nll_rise", 0.001)):
            client.log_metric(run_id, f"shuffle/{key}", value, step=600)
    client.set_terminated(run_id, "FINISHED")
    return run_id


@pytest.fixture()
def store(tmp_path):
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    exp = client.create_experiment("navllm-tiny", artifact_location=str(tmp_path / "artifacts"))
    return client, exp, tmp_path


def test_heldout_curve_and_shuffle_table_read_the_finetune_run(store):
    client, exp, tmp = store
    full_ft = _finetune_run(client, exp, 600)
    bare_ft = _finetune_run(client, exp, 600, curve=False, shuffle=False)
    chosen = {v: EvalRun(client.get_run(_eval_run(client, exp, tmp, v, "test", [1, 0], upstream=ft)), client, tmp)
              for v, ft in (("full", full_ft), ("direct_action", bare_ft))}
    fig = figs.heldout_curve_figure(chosen["full"], "full", tmp, "tiny")
    assert (tmp / fig.file).stat().st_size > 10_000
    assert "600 pairs per epoch" in fig.caption and "nll 1.000" in fig.caption and "accuracy 0.300" in fig.caption
    with pytest.raises(figs.Skipped, match="heldout_every=0"):
        figs.heldout_curve_figure(chosen["direct_action"], "direct_action", tmp, "tiny")
    with pytest.raises(figs.Skipped, match=r"\+variant=consecutive_obs"):
        figs.heldout_curve_figure(None, "consecutive_obs", tmp, "tiny")

    md = tables.markdown_shuffle_table(chosen, "tiny")
    lines = {line.split(" | ")[0].strip("| "): line for line in md.splitlines() if line.startswith("| ")}
    ours = next(line for name, line in lines.items() if "Ours" in name)
    assert "0.250" in ours and "+0.5000" in ours and "+0.0010" in ours and full_ft[:8] in ours
    assert "no shuffle/* logged" in md and "not run: `python -m navllm.run +variant=consecutive_obs" in md
    assert r"\label{tbl:shuffle}" in tables.latex_shuffle_table(chosen, "tiny")


def test_finetune_data_figure_takes_the_data_sweeps_trials(store):
    client, exp, tmp = store
    data_sweep = client.create_run(exp, tags={"navllm.stage": "sweep", "navllm.sweep": "finetune_data-tiny"})
    other_sweep = client.create_run(exp, tags={"navllm.stage": "sweep", "navllm.sweep": "mixing_weight-tiny"})
    for i, (pairs, success) in enumerate(((100, [0, 0, 0, 1]), (400, [0, 1, 0, 1]), (1600, [1, 1, 0, 1]))):
        _eval_run(client, exp, tmp, "full", "val", success, upstream=_finetune_run(client, exp, pairs),
                  parent=data_sweep.info.run_id, start=i)
    _eval_run(client, exp, tmp, "full", "val", [1, 1, 1, 1], upstream=_finetune_run(client, exp, 50),
              parent=other_sweep.info.run_id, start=9)  # another study's trial: not a data point
    il = _eval_run(client, exp, tmp, "il", "val", [1, 0, 1, 0], start=10)
    points, il_val = figs.finetune_data_runs(client, exp, tmp, "tiny")
    assert [p for p, _ in points] == [100, 400, 1600] and il_val.run_id == il
    boot = HierarchicalBootstrap(200, 0, 0.95)
    fig = figs.finetune_data_figure(points, il_val, tmp, "tiny", boot)
    assert (tmp / fig.file).stat().st_size > 10_000
    assert "1,600 pairs 0.750" in fig.caption and "100 pairs 0.250" in fig.caption
    with pytest.raises(figs.Skipped, match=r"\+sweep=finetune_data"):
        figs.finetune_data_figure(points[:1], il_val, tmp, "tiny", boot)
