"""Kill -9 in the middle of every trainer of a NavLLM run, of its eval and of one of its other
stages, then the same command again: each run resumes (trainers from their last checkpoint in
the `.partial` entry, the eval from its finished episodes, the others from the start of the
stage) and the finished entries are byte-identical to an uninterrupted run's.

The stage record lists every file's size and BLAKE2b digest (`stage.json`), so "identical" is
a comparison of those lists. A sweep trial's kill is tests/test_sweep.py's."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

# The segmenter (every policy's goal_mask reads it) on a few frames, scored on a few val views
FEW_VAL_AND_SEGMENTER = [
    "sim.splits.val.episodes=2", "training.segmenter.episodes=2", "training.segmenter.steps=4",
    "training.segmenter.checkpoint_every=2", "training.segmenter.val_views=1",
]
# A NavLLM full run small enough to be killed nine times: every stage has checkpoints to
# resume from every 2 steps.
FAST = [
    "+variant=full", "profile=tiny", "sim.splits.train.scenes=2", "sim.splits.train.episodes=8",
    "sim.splits.test.episodes=3", "sim.max_steps=40", "training.il.updates=6",
    "training.il.checkpoint_every=2", "llm.pretrain.steps=8", "obs_encoder.pretrain.steps=6",
    "obs_encoder.pretrain.checkpoint_every=2", "obs_encoder.pretrain.episodes=4",
    "training.finetune.episodes=4", "training.finetune.iterations=6",
    "training.finetune.checkpoint_every=2", "training.finetune.warmup=2", *FEW_VAL_AND_SEGMENTER,
    "training.align.episodes=2", "training.align.steps=4", "training.align.checkpoint_every=2",
    "training.align.warmup=1",
    # one env: the 3 episodes end one by one (untrained, all at max_steps together on 3 envs),
    # so the kill lands between two of them; the resumed eval runs the other 2 on 8 envs
    "eval.num_envs=1",
]
# run_navllm's stage order. Trainers are killed once their first checkpoint is written, the eval
# once its first episode is finished: each resumes by its own code. Every other stage restarts
# through run_stage's one path, so `examples` stands for demos, llm and world (a launch each saved)
STAGES = ["obs_encoder", "align", "segmenter", "train_il", "examples", "finetune", "eval"]
TRAINERS = {"obs_encoder", "align", "segmenter", "train_il", "finetune", "train_rl"}


# RL from scratch: PPO checkpoints its rollout (the envs mid-episode) every 2 updates
FAST_RL = [
    "+variant=rl", "profile=tiny", "sim.splits.test.episodes=3", "eval.max_steps=12",
    "training.ppo.updates=4", "training.ppo.checkpoint_every=2", "training.ppo.num_workers=1",
    "training.ppo.envs_per_worker=2", "training.ppo.rollout_steps=8", *FEW_VAL_AND_SEGMENTER,
    "sim.splits.train.scenes=2", "sim.splits.train.episodes=8",
]


def command(root: Path, overrides: list[str]) -> list[str]:
    return [sys.executable, "-m", "navllm.run", *overrides, f"cache_dir={root}/cache",
            f"tracking.uri=sqlite:///{root}/mlflow.db"]


def partial_of(root: Path, stage: str) -> Path | None:
    found = list((root / "cache" / stage).glob("*.partial"))
    return found[0] if found else None


def resumable(stage: str, partial: Path) -> bool:
    """A trainer has written its first checkpoint, the eval its first finished episode; any
    other stage has started (its `.partial` entry exists)."""
    if stage in TRAINERS:
        return any(partial.glob("checkpoint_*.safetensors"))
    if stage == "eval":
        finished = partial / "finished_episodes.jsonl"
        return finished.exists() and finished.read_text().count("\n") >= 1
    return True


def run(root: Path, kill_in: str | None = None, overrides: list[str] = FAST) -> int:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with open(root / "log.txt", "a") as log:
        proc = subprocess.Popen(command(root, overrides), cwd=root, env=env, stdout=log,
                                stderr=subprocess.STDOUT)
        if kill_in is not None:
            # the kill lands inside the stage, once it has something to resume from
            while proc.poll() is None:
                partial = partial_of(root, kill_in)
                if partial is not None and resumable(kill_in, partial):
                    proc.send_signal(signal.SIGKILL)
                    break
                time.sleep(0.01)
        return proc.wait(timeout=900)


def entries(root: Path) -> dict[str, dict]:
    """stage name -> {key: the files its record lists} of every finished entry."""
    out: dict[str, dict] = {}
    for record in (root / "cache").glob("*/*/stage.json"):
        data = json.loads(record.read_text())
        out.setdefault(data["name"], {})[data["key"]] = data["files"]
    return out


@pytest.mark.slow
def test_kill_9_in_every_long_stage_resumes_to_identical_entries(tmp_path):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    straight.mkdir(), killed.mkdir()
    assert run(straight) == 0, (straight / "log.txt").read_text()[-3000:]

    for stage in STAGES:
        code = run(killed, kill_in=stage)
        log = (killed / "log.txt").read_text()[-3000:]
        assert code == -signal.SIGKILL, f"the run was to be killed in {stage}:\n{log}"
        assert partial_of(killed, stage) is not None, f"{stage} finished before the kill landed"
    assert run(killed, overrides=[*FAST, "eval.num_envs=8"]) == 0, (killed / "log.txt").read_text()[-3000:]
    log = (killed / "log.txt").read_text()
    assert "resuming" in log and "episodes finished before the interruption" in log

    want, got = entries(straight), entries(killed)
    assert set(want) >= set(STAGES) and want == got
    assert not any((killed / "cache").glob("*/*.partial"))


@pytest.mark.slow
def test_kill_9_in_rl_training_resumes_to_identical_entries(tmp_path):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    straight.mkdir(), killed.mkdir()
    assert run(straight, overrides=FAST_RL) == 0, (straight / "log.txt").read_text()[-3000:]
    assert run(killed, kill_in="train_rl", overrides=FAST_RL) == -signal.SIGKILL
    assert partial_of(killed, "train_rl") is not None, "train_rl finished before the kill landed"
    assert run(killed, overrides=FAST_RL) == 0, (killed / "log.txt").read_text()[-3000:]
    want, got = entries(straight), entries(killed)
    assert {"train_rl", "eval"} <= set(want) and want == got
