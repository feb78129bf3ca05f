"""Tracking on a real database: two navllm jobs at once write to one PostgreSQL-backed MLflow
store, one through MLflow's own SQL store (tracking.uri=postgresql+psycopg2://...), the other
through an MLflow tracking server in front of the same database (tracking.uri=http://...).
Every run and every metric must arrive exactly once. Real PostgreSQL (tests/conftest.py's
throw-away cluster on 127.0.0.1), real `mlflow server`, real tiny SemExp jobs with the frontier
rule on a few homes (the cheapest that run every part of a stage: the worlds, a few demonstrations,
a few segmenter steps, an eval)."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from conftest import create_database, fast_dir, running_mlflow_server

JOB = ["+variant=semexp", "semexp.goal_policy=frontier", "profile=tiny", "eval.episodes=2", "eval.max_steps=20",
       "sim.splits.train.scenes=2", "sim.splits.train.episodes=2", "training.segmenter.episodes=1",
       "training.segmenter.steps=2", "training.segmenter.val_views=1"]
STAGES = sorted(["world_train", "demos", "segmenter", "world_val", "segmenter_scores", "world_test", "eval"])


def _env() -> dict:
    e = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    return {**e, "MLFLOW_DISABLE_TELEMETRY": "true", "DO_NOT_TRACK": "1", "PYTHONUNBUFFERED": "1"}


@pytest.mark.slow
def test_two_jobs_write_at_once_to_postgres_directly_and_through_a_server(postgres_url):
    work = fast_dir("navllm-pg-tracking-")
    try:
        _two_jobs_at_once(postgres_url, work)
    finally:  # on tmpfs: memory until removed
        shutil.rmtree(work, ignore_errors=True)


def _two_jobs_at_once(postgres_url: str, work: Path) -> None:
    database = create_database(postgres_url, "tracking")
    with running_mlflow_server(database, work, _env()) as server:  # creates the schema first
        uris = {"sql": database, "server": server}
        jobs = {}
        for seed, (name, uri) in enumerate(uris.items()):  # two seeds: two sets of stages
            command = [sys.executable, "-m", "navllm.run", *JOB, f"seed={seed}", f"tracking.uri={uri}",
                       f"cache_dir={work / name / 'cache'}"]
            (work / name).mkdir()
            jobs[name] = subprocess.Popen(command, cwd=work / name, env=_env(), text=True,
                                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        outs = {name: job.communicate(timeout=600)[0] for name, job in jobs.items()}
        for name, job in jobs.items():
            assert job.returncode == 0, f"{name} job failed:\n{outs[name][-3000:]}"

        # both clients see the same store; nothing is in any sqlite file
        assert not list(work.rglob("mlflow.db"))
        for uri in uris.values():
            client = MlflowClient(uri)
            exp = client.get_experiment_by_name("navllm-tiny")
            runs = client.search_runs([exp.experiment_id], max_results=100)
            by_seed = sorted((r.data.tags["navllm.seed"], r.data.tags["navllm.stage"]) for r in runs)
            assert by_seed == [(seed, stage) for seed in ("0", "1") for stage in STAGES], by_seed
            assert all(r.info.status == "FINISHED" for r in runs)
            for run in runs:
                for key in run.data.metrics:
                    history = client.get_metric_history(run.info.run_id, key)
                    steps = [m.step for m in history]
                    assert len(steps) == len(set(steps)), f"{key} of {run.data.tags['navllm.stage']} logged twice"
                    if key != "success_running":  # the final metrics: one value each
                        assert len(history) == 1, (key, history)
            # each eval run holds its own job's numbers: those its cache entry's table gives
            for name, seed in (("sql", "0"), ("server", "1")):
                run = next(r for r in runs if r.data.tags["navllm.seed"] == seed and r.data.tags["navllm.stage"] == "eval")
                entry = next((work / name / "cache" / "eval").glob("*/stage.json")).parent
                assert json.loads((entry / "stage.json").read_text())["run_id"] == run.info.run_id
                table = pd.read_csv(entry / "episodes.csv")
                assert run.data.metrics["episodes"] == len(table) == 2
                assert run.data.metrics["success"] == pytest.approx(table["success"].mean())
                assert {a.path for a in client.list_artifacts(run.info.run_id)} >= {"episodes.csv", "config.yaml"}
        print(f"postgres tracking: 2 jobs at once, {len(runs)} runs, "
              f"{sum(len(r.data.metrics) for r in runs)} metrics, each once; "
              f"eval success {[r.data.metrics['success'] for r in runs if 'success' in r.data.metrics]}")
