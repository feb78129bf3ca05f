"""The CLI and every NavLLM variant end to end on the tiny profile, on real stages."""
import os
import re
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
from mlflow.tracking import MlflowClient

from conftest import store_overrides
from navllm.config import load_config
from navllm.run import run

pytestmark = pytest.mark.slow
METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "collisions", "episodes")
NAVLLM_VARIANTS = ("full", "no_ft", "consecutive_obs", "direct_action", "no_collision_check")
# NavLLM evaluation is the slow part on CPU: short episodes keep the suite within minutes
# while still running every stage for real.
SHORT_EVAL = ["eval.max_steps=40", "eval.episodes=4"]


def eval_runs(store: Path, variant: str):
    client = MlflowClient(f"sqlite:///{store}/mlflow.db")
    exp = client.get_experiment_by_name("navllm-tiny")
    return client, client.search_runs(
        [exp.experiment_id],
        f"tags.`navllm.stage` = 'eval' and tags.`navllm.variant` = '{variant}'")


def test_cli_runs_il_end_to_end_from_another_directory(tiny_store, tmp_path):
    command = [sys.executable, "-m", "navllm.run", "+variant=il", *store_overrides(tiny_store)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    first = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=900)
    assert first.returncode == 0, first.stderr[-3000:]

    client, runs = eval_runs(tiny_store, "il")
    assert len(runs) == 1
    run_ = runs[0]
    assert all(m in run_.data.metrics for m in METRICS)
    assert run_.data.metrics["episodes"] == 8
    artifacts = {a.path for a in client.list_artifacts(run_.info.run_id)}
    assert {"episodes.csv", "trajectories.json", "config.yaml"} <= artifacts
    upstream = client.get_run(run_.data.tags["navllm.upstream.train_il"])
    assert upstream.data.tags["navllm.stage"] == "train_il"
    assert upstream.data.tags["navllm.upstream.demos"]

    # A second run recomputes nothing: every stage is reused, no new eval run appears; the
    # device (auto above) is no part of any stage key.
    second = subprocess.run([*command, "device=cpu"], cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)
    assert second.returncode == 0, second.stderr[-3000:]
    log = second.stdout + second.stderr
    assert log.count("reused") >= 4 and "computing" not in log
    assert len(eval_runs(tiny_store, "il")[1]) == 1


@pytest.mark.parametrize("variant", NAVLLM_VARIANTS)
def test_navllm_variant_end_to_end(tiny_store, variant):
    metrics = run(load_config([f"+variant={variant}", *store_overrides(tiny_store), *SHORT_EVAL]))
    assert metrics["episodes"] == 4
    assert 0.0 <= metrics["parse_failure_rate"] <= 1.0
    cfg = load_config([f"+variant={variant}", "profile=tiny"])
    if cfg.model.history == "collector":  # how often Ours took the IL collector's most likely action
        assert 0.0 <= metrics["suggestion_follow_rate"] <= 1.0
    else:
        assert "suggestion_follow_rate" not in metrics
    client, runs = eval_runs(tiny_store, variant)
    assert runs and runs[0].data.metrics["parse_failure_rate"] == pytest.approx(metrics["parse_failure_rate"])
    tags = runs[0].data.tags
    align = client.get_run(tags["navllm.upstream.align"])  # every variant's model starts from it
    assert align.data.tags["navllm.stage"] == "align"
    captions = [m.value for m in client.get_metric_history(align.info.run_id, "align/caption_loss")]
    assert len(captions) >= 2 and all(v == v for v in captions)
    if variant == "no_ft":
        assert "navllm.upstream.finetune" not in tags  # zero-shot: nothing was fine-tuned
    else:
        finetune = client.get_run(tags["navllm.upstream.finetune"])
        losses = [m.value for m in client.get_metric_history(finetune.info.run_id, "finetune/loss")]
        assert len(losses) >= 2 and all(v == v for v in losses)  # logged and finite
        assert losses[-1] < losses[0], losses
        assert finetune.data.tags["navllm.upstream.align"] == align.info.run_id
        changed = finetune.data.metrics["collision_check_changed"]
        if variant in ("full", "no_collision_check"):  # the check changes targets; off, it changes none
            assert (changed > 0) == (variant == "full"), changed
        # A fine-tuned model writes answers the parser reads: the fallback (the collector's
        # suggestion) must not be what acts.
        assert metrics["parse_failure_rate"] < 0.5, metrics


def stage_runs(client: MlflowClient, stage: str) -> list:
    exp = client.get_experiment_by_name("navllm-tiny")
    return client.search_runs([exp.experiment_id], f"tags.`navllm.stage` = '{stage}'")


def test_changing_the_test_split_recomputes_its_world_and_the_eval_only(tiny_store):
    """Each split's world is its own stage: another test split is a new test world and a new eval,
    on the same demonstrations, IL collector and fine-tuned model (nothing trained again)."""
    client = MlflowClient(f"sqlite:///{tiny_store}/mlflow.db")
    trained = ("world_train", "demos", "train_il", "llm", "obs_encoder", "examples", "finetune")
    before = {s: len(stage_runs(client, s)) for s in (*trained, "world_test", "eval")}
    # 3 episodes: an eval identity of its own, so that this run never becomes a report row below
    overrides = [*store_overrides(tiny_store), "eval.max_steps=40", "eval.episodes=3",
                 "sim.splits.test.scenes=3", "sim.splits.test.episodes=6"]
    metrics = run(load_config(["+variant=full", *overrides]))
    assert metrics["episodes"] == 3
    after = {s: len(stage_runs(client, s)) for s in before}
    assert {s: after[s] for s in trained} == {s: before[s] for s in trained}, (before, after)
    assert after["world_test"] == before["world_test"] + 1 and after["eval"] == before["eval"] + 1
    latest = max(stage_runs(client, "eval"), key=lambda r: r.info.start_time)
    tags = latest.data.tags
    assert tags["navllm.reused.finetune"] == "true" and tags["navllm.eval.split"] == "test"
    world = client.get_run(tags["navllm.upstream.world"])
    assert world.data.tags["navllm.stage"] == "world_test" and world.data.metrics["homes"] == 3
    assert tags["navllm.eval.world"] == world.data.tags["navllm.cache_key"]
    assert (tags["navllm.eval.episodes"], tags["navllm.eval.mode"]) == ("3", "argmax")


def test_a_sweep_trial_whose_eval_is_reused_has_a_run_of_its_own(tiny_store, tmp_path):
    """The w = 0.8 trial of a sweep run after `+variant=full eval.split=val` finds that eval in
    the cache. It still gets a run under the sweep's parent (identity, weight, metrics, episodes),
    or the report's sweep figure and claim would miss the point; the run computed nothing, so the
    report's timing leaves it out."""
    import pandas as pd

    from navllm.report.timing import stage_times

    client = MlflowClient(f"sqlite:///{tiny_store}/mlflow.db")
    exp = client.get_experiment_by_name("navllm-tiny").experiment_id
    overrides = ["+variant=full", *store_overrides(tiny_store), "eval.split=val", "eval.max_steps=40", "eval.episodes=2"]
    computed = run(load_config(overrides))
    timed = stage_times(client, exp).runs
    parent = client.create_run(exp, tags={"navllm.stage": "sweep"}).info.run_id
    reused = run(load_config([*overrides, f"++tracking.parent_run_id={parent}"]))
    assert reused["success"] == computed["success"]
    [trial] = client.search_runs([exp], f"tags.`mlflow.parentRunId` = '{parent}'")
    source = client.get_run(trial.data.tags["navllm.reused_run"])
    assert trial.info.status == "FINISHED" and trial.data.tags["navllm.reused"] == "true"
    assert "mlflow.parentRunId" not in source.data.tags
    for key in ("navllm.stage", "navllm.variant", "navllm.cache_key", "navllm.eval.split", "navllm.eval.world",
                "navllm.eval.episodes", "navllm.eval.max_steps", "navllm.eval.mode"):
        assert trial.data.tags[key] == source.data.tags[key], key
    assert trial.data.params["agent.mix_weight"] == "0.8"
    assert trial.data.metrics["success"] == pytest.approx(computed["success"])
    copies = []
    for r in (trial, source):
        (tmp_path / r.info.run_id).mkdir()
        copies.append(pd.read_csv(client.download_artifacts(r.info.run_id, "episodes.csv", str(tmp_path / r.info.run_id))))
    pd.testing.assert_frame_equal(*copies)
    assert stage_times(client, exp).runs == timed


UPSTREAM_COMPUTED = re.compile(r"stage (world_\w+|demos|train_il|llm|obs_encoder|examples|finetune) +computing")


def test_ablation_through_submitit_local_reuses_the_tiny_store_and_builds_the_report(tiny_store, tmp_path,
                                                                                      monkeypatch, capsys):
    """`navllm.ablate hydra/launcher=submitit_local` end to end on the store the tests above filled:
    the job with work to do (il's eval at SHORT_EVAL) is submitted through submitit (a job folder
    and result), reuses every stage it can and logs its run; the jobs whose stages the tests above
    all computed are done in the ablation's process, submitting nothing; the report is built."""
    from navllm import ablate

    monkeypatch.chdir(tmp_path)  # the report and the jobs' Hydra output dirs land here
    jobs = ["il", "full", "no_ft"]
    # the report's rows: the runs of this ablation's own (short) eval identity
    overrides = [*store_overrides(tiny_store), *SHORT_EVAL, "hydra/launcher=submitit_local",
                 "report.identity.episodes=4", "report.identity.max_steps=40",
                 f"ablate.log_dir={tmp_path}/logs", "ablate.jobs=2", f"ablate.jobs_order=[{','.join(jobs)}]"]
    il_evals = len(eval_runs(tiny_store, "il")[1])
    assert ablate.main(overrides) == 0
    out = capsys.readouterr().out
    for job in jobs:
        if job == "il":  # il's eval at SHORT_EVAL is new
            assert f"{job}: submitted as local job" in out and f"{job}: done" in out, out
        else:  # the NavLLM variants ran it above
            assert f"{job}: nothing to run, every stage cached" in out and f"{job}: submitted" not in out, out
        log = (tmp_path / "logs" / f"{job}.log").read_text()
        assert "hydra/launcher" not in log.splitlines()[0]  # the job itself runs plainly
        assert not UPSTREAM_COMPUTED.search(log), (job, UPSTREAM_COMPUTED.findall(log))
        if job != "il":
            assert f"stage {'eval':<12} reused" in log, job
    assert len(list((tmp_path / "logs" / ".submitit").glob("*_result.pkl"))) == 1
    assert len(eval_runs(tiny_store, "il")[1]) == il_evals + 1  # il at SHORT_EVAL, logged once
    report = (tmp_path / "reports" / "tiny" / "report.md").read_text()
    for row in ("IL (`il`)", "Ours (`full`)", "LLM_no_ft (`no_ft`)"):  # each job's row has its numbers
        line = next(line for line in report.splitlines() if line.startswith(f"| {row} |"))
        # | method | mode | paper success | paper SoftSPL | our success [CI] | ...
        assert re.match(r"\| [^|]+ \| [^|]+ \| [^|]+ \| [^|]+ \| \d\.\d{3} \[", line), line
    assert "not run: `python -m navllm.run +variant=rl " in report  # not in this ablation


def test_a_row_takes_only_the_runs_the_composed_config_makes(tiny_store, tmp_path):
    """Every variant's eval key from the config alone (`stage_keys`) is the one its real run
    has; and a later `no_ft` run at the same eval identity but other settings (decode=expected:
    a new eval, nothing trained) is no row of the report, which by identity alone it would be."""
    from navllm.pipeline import stage_keys
    from navllm.report.paper import ROWS
    from navllm.report.store import ComposedKeys, Expected, select_runs

    overrides = [*store_overrides(tiny_store), *SHORT_EVAL]
    client = MlflowClient(f"sqlite:///{tiny_store}/mlflow.db")
    exp = client.get_experiment_by_name("navllm-tiny").experiment_id
    for variant in NAVLLM_VARIANTS:  # run above, by test_navllm_variant_end_to_end
        key = stage_keys(load_config([f"+variant={variant}", *overrides]))["eval"]
        assert client.search_runs([exp], f"tags.`navllm.cache_key` = '{key}'"), variant

    run(load_config(["+variant=no_ft", *overrides, "model.decode=expected"]))
    expected = Expected(episodes=4, max_steps=40, val_episodes=8, val_max_steps=40, source="this test")
    uri, rows = f"sqlite:///{tiny_store}/mlflow.db", {"no_ft": ROWS["no_ft"]}
    latest = select_runs(uri, "navllm-tiny", "tiny", expected, 0.8, tmp_path / "a", rows=rows).rows["no_ft"]
    composed = select_runs(uri, "navllm-tiny", "tiny", expected, 0.8, tmp_path / "b", rows=rows,
                           composed=ComposedKeys(overrides))
    assert '"decode": "expected"' in latest[0].tags["navllm.agent"]
    assert [r.tags["navllm.cache_key"] for r in composed.rows["no_ft"]] == \
        [stage_keys(load_config(["+variant=no_ft", *overrides]))["eval"]]
    assert any("`no_ft` (argmax): 1 run(s) made under other settings" in n for n in composed.notes), composed.notes
