"""The stage cache and its MLflow records, on a real sqlite MLflow store."""
import json

import mlflow
import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from navllm.tracking.stage_cache import NotCached, keys_only, reuse_only, run_stage, stage_key
from navllm.tracking.types import RunContext


@pytest.fixture
def ctx(tmp_path):
    cfg = OmegaConf.create({
        "seed": 3, "cache_dir": str(tmp_path / "cache"),
        "variant": {"name": "unit", "kind": "il"}, "profile": {"name": "tiny"},
        "tracking": {"uri": f"sqlite:///{tmp_path}/mlflow.db", "experiment": "navllm-tiny"},
    })
    return RunContext.from_config(cfg)


def test_stage_computes_once_then_reuses(ctx):
    calls = []

    def compute(workdir):
        calls.append(workdir)
        (workdir / "out.txt").write_text("hello")
        return {"answer": 42}

    first = run_stage(ctx, "world", {"a": 1}, {}, compute)
    second = run_stage(ctx, "world", {"a": 1}, {}, compute)
    assert len(calls) == 1 and not first.reused and second.reused
    assert second.run_id == first.run_id and (second.dir / "out.txt").read_text() == "hello"
    third = run_stage(ctx, "world", {"a": 2}, {}, compute)  # another config, another entry
    assert len(calls) == 2 and third.key != first.key

    run = MlflowClient().get_run(first.run_id)
    assert run.data.metrics["answer"] == 42 and run.data.params["a"] == "1"
    assert run.data.tags["navllm.stage"] == "world" and run.data.tags["navllm.seed"] == "3"
    assert run.data.tags["navllm.git_commit"]
    import torch  # the machine it ran on: trained stages are bit-identical only on one kind of CPU
    assert run.data.tags["navllm.machine.isa"] == torch.backends.cpu.get_cpu_capability()
    assert run.data.tags["navllm.machine.cpu"] and run.data.tags["navllm.machine.torch"] == torch.__version__
    assert "config.yaml" in [a.path for a in MlflowClient().list_artifacts(first.run_id)]


def test_upstream_and_reuse_recorded_on_consumer(ctx):
    world = run_stage(ctx, "world", {"a": 1}, {}, lambda d: None)
    world_again = run_stage(ctx, "world", {"a": 1}, {}, lambda d: None)
    demos = run_stage(ctx, "demos", {"b": 1}, {"world": world_again}, lambda d: None)
    tags = MlflowClient().get_run(demos.run_id).data.tags
    assert tags["navllm.upstream.world"] == world.run_id
    assert tags["navllm.reused.world"] == "true"


def test_keys_only_gives_the_keys_and_touches_nothing(ctx):
    """The report's question (which eval run would this config make?): under keys_only() each
    stage is its key alone, the one a real run gives, and nothing is computed or written."""
    def compute(workdir):
        raise AssertionError("keys_only computed a stage")

    with keys_only() as keys:
        world = run_stage(ctx, "world", {"a": 1}, {}, compute)
        demos = run_stage(ctx, "demos", {"b": 1}, {"world": world}, compute)
    assert keys == {"world": world.key, "demos": demos.key} and demos.keys_only and not demos.run_id
    assert demos.key == stage_key("demos", 1, {"b": 1}, {"world": world})
    assert not ctx.cache_dir.exists() and not MlflowClient(ctx.cfg.tracking.uri).search_experiments(
        filter_string="name = 'navllm-tiny'")
    real = run_stage(ctx, "world", {"a": 1}, {}, lambda d: None)
    assert real.key == world.key and not real.keys_only


def test_reuse_only_reuses_finished_entries_and_computes_nothing(ctx):
    """navllm.ablate's check of whether a job has work: a finished entry is reused; a missing,
    partial or damaged one raises NotCached, and nothing is written (no entry, no MLflow run)."""
    calls = []

    def compute(workdir):
        calls.append(workdir)
        (workdir / "out.txt").write_text("hello")

    done = run_stage(ctx, "world", {"a": 1}, {}, compute)
    (ctx.cache_dir / "world" / "feedbeefcafe0000.partial").mkdir()  # another key's interrupted run
    runs_before = MlflowClient().search_runs([MlflowClient().get_experiment_by_name("navllm-tiny").experiment_id])
    with reuse_only():
        again = run_stage(ctx, "world", {"a": 1}, {}, compute)
        assert again.reused and again.run_id == done.run_id
        with pytest.raises(NotCached) as missing:
            run_stage(ctx, "world", {"a": 2}, {}, compute)
        assert missing.value.name == "world"
        (done.dir / "out.txt").write_text("edited")  # damaged: the process that recomputes moves it aside
        with pytest.raises(NotCached):
            run_stage(ctx, "world", {"a": 1}, {}, compute)
    assert len(calls) == 1 and done.dir.is_dir()
    assert sorted(p.name for p in (ctx.cache_dir / "world").iterdir() if not p.name.endswith(".lock")) == \
        sorted([done.key, "feedbeefcafe0000.partial"])
    exp = MlflowClient().get_experiment_by_name("navllm-tiny").experiment_id
    assert len(MlflowClient().search_runs([exp])) == len(runs_before)
    assert not run_stage(ctx, "world", {"a": 2}, {}, compute).reused  # outside it: computed


def test_killed_stage_leaves_no_entry_and_resumes_in_same_run(ctx):
    def crash(workdir):
        (workdir / "checkpoint.txt").write_text("step 5")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_stage(ctx, "train_il", {"x": 1}, {}, crash)
    stage_dir = ctx.cache_dir / "train_il"
    assert not [p for p in stage_dir.iterdir() if p.is_dir() and not p.name.endswith(".partial")]
    partial = next(stage_dir.glob("*.partial"))
    killed_id = (partial / "mlflow_run_id").read_text()
    assert MlflowClient().get_run(killed_id).info.status == "KILLED"

    seen = {}

    def resume(workdir):
        seen["checkpoint"] = (workdir / "checkpoint.txt").read_text()

    out = run_stage(ctx, "train_il", {"x": 1}, {}, resume)
    assert seen["checkpoint"] == "step 5" and out.run_id == killed_id
    assert MlflowClient().get_run(killed_id).info.status == "FINISHED"
    assert not list(stage_dir.glob("*.partial"))


def test_a_damaged_entry_is_moved_aside_and_computed_again(ctx, caplog):
    calls = []

    def compute(workdir):
        calls.append(workdir)
        (workdir / "weights.bin").write_bytes(bytes(range(256)) * 64)
        return {}

    first = run_stage(ctx, "train_il", {"a": 1}, {}, compute)
    assert first.record["files"]["weights.bin"]["size"] == 256 * 64
    assert run_stage(ctx, "train_il", {"a": 1}, {}, compute).reused  # intact: reused

    path = first.dir / "weights.bin"
    path.write_bytes(path.read_bytes()[: 128 * 64])  # truncated to half its size
    with caplog.at_level("WARNING"):
        again = run_stage(ctx, "train_il", {"a": 1}, {}, compute)
    assert not again.reused and len(calls) == 2
    assert (again.dir / "weights.bin").stat().st_size == 256 * 64
    assert "train_il" in caplog.text and "weights.bin" in caplog.text and "bytes" in caplog.text
    aside = list(first.dir.parent.glob(f"{first.key}.corrupt-*"))
    assert len(aside) == 1 and (aside[0] / "weights.bin").stat().st_size == 128 * 64

    # same size, other bytes: the digest catches it
    data = bytearray(path.read_bytes())
    data[0] ^= 0xFF
    path.write_bytes(bytes(data))
    assert not run_stage(ctx, "train_il", {"a": 1}, {}, compute).reused and len(calls) == 3


def test_stage_keys_hash_resolved_values(ctx):
    from navllm.tracking.stage_cache import stage_key

    cfg = OmegaConf.create({"sim": {"episodes": 8}, "eval": {"episodes": "${sim.episodes}"}})
    plain = {"eval": {"episodes": 8}}
    assert stage_key("eval", 1, {"eval": cfg.eval}, {}) == stage_key("eval", 1, plain, {})
    cfg.sim.episodes = 9  # the interpolation now points elsewhere: another key
    assert stage_key("eval", 1, {"eval": cfg.eval}, {}) != stage_key("eval", 1, plain, {})


def test_a_stage_another_process_holds_is_waited_for_and_the_wait_is_logged(ctx, caplog, tmp_path):
    """Another process (another job, maybe on another machine) holds the stage's lock: the stage
    logs what it waits on and for whom, then goes on once the lock is free."""
    import subprocess
    import sys
    import threading
    import time

    from navllm.tracking.stage_cache import stage_key

    lock = ctx.cache_dir / "world" / f"{stage_key('world', 1, {'a': 1}, {})}.lock"
    go, held = tmp_path / "go", tmp_path / "held"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time, pathlib\n"
        "from navllm.locks import announced_lock\n"
        f"with announced_lock({str(lock)!r}, 'variant other', print):\n"
        f"    pathlib.Path({str(held)!r}).touch()\n"
        f"    while not pathlib.Path({str(go)!r}).exists(): time.sleep(0.05)\n")])
    try:
        deadline = time.time() + 60
        while not held.exists():
            assert holder.poll() is None and time.time() < deadline, "the holder did not take the lock"
            time.sleep(0.05)
        threading.Timer(1.0, go.touch).start()  # the holder lets go a second after we start waiting
        with caplog.at_level("INFO", logger="navllm.tracking.stage_cache"):
            out = run_stage(ctx, "world", {"a": 1}, {}, lambda d: None)
        assert holder.wait(timeout=30) == 0
    finally:
        go.touch()
        holder.wait(timeout=30)
    assert not out.reused  # the holder computed nothing: this process did
    waiting = [r.getMessage() for r in caplog.records if "waiting for" in r.getMessage()]
    assert len(waiting) == 1 and f"pid {holder.pid} (variant other)" in waiting[0], caplog.text
    assert any("after waiting" in r.getMessage() for r in caplog.records)
    assert not lock.with_name(lock.name + ".holder").exists()  # cleared when released


def test_a_steps_metrics_are_written_together_and_none_is_lost(ctx):
    from navllm.tracking.mlflow_store import log_metric

    def train(workdir):
        for step in (1, 2, 3):
            log_metric("train/loss", 1.0 / step, step)
            log_metric("train/lr", 0.1 * step, step)
        log_metric("train/loss", 0.25, 3)  # the same name twice in a step: both kept, in order
        log_metric("final", 7.0)

    def crash(workdir):
        log_metric("train/loss", 2.0, 1)
        log_metric("train/loss", 1.5, 2)
        raise KeyboardInterrupt

    run_id = run_stage(ctx, "train_il", {"x": 1}, {}, train).run_id
    client = MlflowClient()
    history = [(m.step, m.value) for m in client.get_metric_history(run_id, "train/loss")]
    assert sorted(history) == sorted([(1, 1.0), (2, 0.5), (3, 1 / 3), (3, 0.25)])
    assert [m.value for m in sorted(client.get_metric_history(run_id, "train/lr"), key=lambda m: m.step)] == \
        pytest.approx([0.1, 0.2, 0.3])
    assert client.get_run(run_id).data.metrics["final"] == 7.0
    stamps = {name: {m.step: m.timestamp for m in client.get_metric_history(run_id, name)}
              for name in ("train/loss", "train/lr")}
    assert stamps["train/lr"][1] == stamps["train/loss"][1]  # one write per step, not one per metric

    with pytest.raises(KeyboardInterrupt):  # a stopped stage's last step reaches the store too
        run_stage(ctx, "train_il", {"x": 2}, {}, crash)
    partial = next((ctx.cache_dir / "train_il").glob("*.partial"))
    killed = (partial / "mlflow_run_id").read_text()
    assert sorted(m.step for m in client.get_metric_history(killed, "train/loss")) == [1, 2]


def test_a_training_set_of_every_demo_is_keyed_as_null():
    """`training.finetune.episodes` at or above the train split's episodes asks for every
    demonstration, which null says: the data sweep's largest point reuses the default's stages."""
    from navllm.config import load_config
    from navllm.pipeline import stage_keys

    every = int(load_config(["profile=tiny"]).sim.splits.train.episodes)
    keys = {n: stage_keys(load_config(["+variant=full", "profile=tiny", f"training.finetune.episodes={n}"]))
            for n in ("null", every, every * 10, every // 4)}
    assert keys[every] == keys["null"] == keys[every * 10]
    fewer = {stage for stage in keys["null"] if keys["null"][stage] != keys[every // 4][stage]}
    assert fewer == {"examples", "finetune", "eval"}


def test_decoding_keys_the_evaluation_not_the_fine_tune():
    """`model.decode` is how an evaluation reads the answer: each decoding evaluates the one
    fine-tune (keyed as with the default decoding), so trying `expected` trains nothing."""
    from navllm.config import load_config
    from navllm.pipeline import stage_keys

    keys = {decode: stage_keys(load_config(["+variant=full", "profile=tiny", f"model.decode={decode}"]))
            for decode in ("constrained", "expected")}
    changed = {stage for stage in keys["constrained"] if keys["constrained"][stage] != keys["expected"][stage]}
    assert changed == {"eval"}
