"""The ablation runner: jobs as parallel `navllm.run` processes sharing stages through the
cache, a failing job reported with its log and the others finished, a rerun computing nothing."""
import pytest
from mlflow.tracking import MlflowClient

from navllm import ablate

FAST = ["eval.episodes=2", "sim.max_steps=40", "ablate.report=false"]


def _overrides(tmp, jobs_order, jobs=2):
    return ["profile=tiny", f"cache_dir={tmp}/cache", f"tracking.uri=sqlite:///{tmp}/mlflow.db",
            f"ablate.log_dir={tmp}/logs", f"ablate.jobs={jobs}", f"ablate.jobs_order=[{','.join(jobs_order)}]",
            *FAST]


def _eval_runs(tmp):
    client = MlflowClient(f"sqlite:///{tmp}/mlflow.db")
    exp = client.get_experiment_by_name("navllm-tiny")
    return client.search_runs([exp.experiment_id], "tags.`navllm.stage` = 'eval'")


def test_parallel_jobs_share_stages_and_a_failing_job_does_not_stop_the_rest(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the jobs' Hydra output dirs land here
    # semexp and rl both need the test world stage: two processes at once, one computes it. rl fails
    # while it runs (its train_rl cache directory is taken by a file), after the checks passed
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "train_rl").write_text("in the way")
    code = ablate.main(_overrides(tmp_path, ["semexp", "rl"]))
    assert code == 1
    out = capsys.readouterr().out
    assert "rl: FAILED" in out and "semexp: done" in out
    assert "train_rl" in (tmp_path / "logs" / "rl.log").read_text()
    logs = [(tmp_path / "logs" / f"{job}.log").read_text() for job in ("semexp", "rl")]
    assert sum(log.count("stage world_test   computing") for log in logs) == 1
    assert sum(log.count("stage world_test   reused") for log in logs) == 1
    assert [r.data.tags["navllm.variant"] for r in _eval_runs(tmp_path)] == ["semexp"]

    # an unknown job fails the ablation before any job starts, in one line
    with pytest.raises(SystemExit) as stopped:
        ablate.main(_overrides(tmp_path, ["semexp", "no_such_variant"]))
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and "job no_such_variant" in err and "Fix:" in err
    assert not (tmp_path / "logs" / "no_such_variant.log").exists()

    # with the way cleared rl runs; once finished, a rerun (one job at a time) computes nothing
    (tmp_path / "cache" / "train_rl").unlink()
    assert ablate.main(_overrides(tmp_path, ["semexp", "rl"], jobs=1)) == 0
    assert ablate.main(_overrides(tmp_path, ["semexp", "rl"], jobs=1)) == 0
    for job in ("semexp", "rl"):
        assert "computing" not in (tmp_path / "logs" / f"{job}.log").read_text()
    assert len(_eval_runs(tmp_path)) == 2
