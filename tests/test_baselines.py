"""The rl, rl_ft and semexp baselines end to end on the tiny profile, tracked like every variant."""
import math

import pytest
import torch
from omegaconf import OmegaConf
from mlflow.tracking import MlflowClient

from navllm.pipeline import PIPELINES
from navllm.config import load_config
from navllm.models.il_policy import read_metadata
from navllm.checkpoints import latest_checkpoint
from navllm.training.ddppo import train_rl

# Quick settings for CI: 2 val episodes of at most 60 steps, a 3-update IL checkpoint.
FAST = ["eval.episodes=2", "sim.max_steps=60", "training.il.updates=3"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("baselines")
    return tmp


def run_variant(variant, tmp, *extra):
    from navllm.run import run

    cfg = load_config([f"+variant={variant}", "profile=tiny", f"cache_dir={tmp}/cache",
                       f"tracking.uri=sqlite:///{tmp}/mlflow.db", *FAST, *extra])
    return cfg, run(cfg)["success"]


def eval_run(variant):
    client = MlflowClient()
    exp = client.get_experiment_by_name("navllm-tiny")
    runs = client.search_runs([exp.experiment_id],
                              f"tags.`navllm.stage` = 'eval' and tags.`navllm.variant` = '{variant}'")
    assert len(runs) == 1
    return runs[0]


def stage_run(stage, variant):
    client = MlflowClient()
    exp = client.get_experiment_by_name("navllm-tiny")
    runs = client.search_runs([exp.experiment_id],
                              f"tags.`navllm.stage` = '{stage}' and tags.`navllm.variant` = '{variant}'")
    assert len(runs) == 1
    return runs[0]


def check_eval(variant, objective):
    run = eval_run(variant)
    for name in ("success", "spl", "soft_spl", "collisions", "distance_to_goal", "episodes"):
        assert math.isfinite(run.data.metrics[name]), name
    assert run.data.metrics["episodes"] == 2
    assert run.data.metrics["success"] == objective
    return run


def check_curves(run_id, steps):
    client = MlflowClient()
    for name in ("train/episode_return", "train/success", "train/policy_loss", "train/value_loss",
                 "train/entropy", "train/frames"):
        history = client.get_metric_history(run_id, name)
        assert [m.step for m in history] == list(range(steps)), name


def test_every_variant_kind_has_a_pipeline():
    from navllm.config import available_variants

    kinds = {load_config([f"+variant={v}"]).variant.kind for v in available_variants()}
    assert kinds == set(PIPELINES) == {"il", "rl", "rl_ft", "semexp", "navllm"}


@pytest.mark.slow
def test_rl_end_to_end(store):
    cfg, objective = run_variant("rl", store)
    run = check_eval("rl", objective)
    train = stage_run("train_rl", "rl")
    assert run.data.tags["navllm.upstream.train_rl"] == train.info.run_id
    check_curves(train.info.run_id, int(cfg.training.ppo.updates))
    assert train.data.params["ppo.num_workers"] == "2"  # two gloo DD-PPO workers
    ppo = cfg.training.ppo
    frames = ppo.updates * ppo.rollout_steps * ppo.envs_per_worker * ppo.num_workers
    assert train.data.metrics["frames"] == frames
    assert MlflowClient().get_metric_history(train.info.run_id, "train/frames")[-1].value == frames


@pytest.mark.slow
def test_rl_ft_end_to_end(store):
    cfg, objective = run_variant("rl_ft", store)
    check_eval("rl_ft", objective)
    train = stage_run("train_rl_ft", "rl_ft")
    assert train.data.tags["navllm.upstream.train_il"] == stage_run("train_il", "rl_ft").info.run_id
    check_curves(train.info.run_id, int(cfg.training.rl_ft.updates))
    lrs = [m.value for m in MlflowClient().get_metric_history(train.info.run_id, "train/lr_actor")]
    # frozen, warmed up, then decayed to 0 at the last update
    assert lrs[0] == 0.0 and max(lrs) == pytest.approx(cfg.training.rl_ft.actor_lr) and lrs[-1] == 0.0
    ft = cfg.training.rl_ft
    assert train.data.metrics["frames"] == ft.updates * ft.rollout_steps * ft.envs_per_worker * ft.num_workers


@pytest.mark.slow
def test_semexp_end_to_end(store):
    _, objective = run_variant("semexp", store)
    check_eval("semexp", objective)
    # a second run reuses the cached eval stage
    _, again = run_variant("semexp", store)
    assert again == objective and len(MlflowClient().search_runs(
        [MlflowClient().get_experiment_by_name("navllm-tiny").experiment_id],
        "tags.`navllm.stage` = 'eval' and tags.`navllm.variant` = 'semexp'")) == 1


def untrained_segmenter(cfg, directory):
    """A freshly initialised segmenter checkpoint (the tiny policy's goal_mask reads one)."""
    from navllm.models.segmenter import Segmenter, save_segmenter

    path = directory / "segmenter.safetensors"
    if not path.exists():
        torch.manual_seed(0)
        save_segmenter(path, Segmenter(OmegaConf.to_container(cfg.segmenter, resolve=True)))
    return path


def test_rl_training_resumes_from_its_checkpoint(tmp_path):
    from navllm.sim.episodes import make_episodes

    small_policy = ["policy.hidden_size=32", "policy.visual.output_size=32",
                    "policy.visual.compression_flat_size=64"]
    base = ["+variant=rl", "profile=tiny", "training.ppo.num_workers=1", "training.ppo.envs_per_worker=2",
            "training.ppo.rollout_steps=8", "training.ppo.checkpoint_every=1", *small_policy]
    cfg = load_config([*base, "training.ppo.updates=2"])
    episodes = make_episodes("train", cfg.sim, 0)[:4]
    steps = []
    segmenter = untrained_segmenter(cfg, tmp_path.parent)
    first = train_rl(cfg, episodes, tmp_path, log_metric=lambda k, v, s: steps.append(s), segmenter=segmenter)
    assert read_metadata(first)["update"] == "2"
    assert latest_checkpoint(tmp_path).name == "checkpoint_00000002.safetensors"
    cfg = load_config([*base, "training.ppo.updates=3"])  # e.g. the stage was killed after update 2
    steps.clear()
    out = train_rl(cfg, episodes, tmp_path, log_metric=lambda k, v, s: steps.append(s), segmenter=segmenter)
    assert set(steps) == {2} and read_metadata(out)["update"] == "3"


# --- bit-exact resume: a run stopped after a checkpoint and resumed ends like a straight run ----

SMALL_POLICY = ["policy.hidden_size=32", "policy.visual.output_size=32", "policy.visual.compression_flat_size=64"]


def _train_logged(train, cfg, workdir):
    """Run `train(cfg, workdir, log_metric)`; return (final policy tensors, {(name, step): value})."""
    from navllm.checkpoints import load_weights

    metrics = {}
    out = train(cfg, workdir, lambda k, v, s: metrics.__setitem__((k, s), v))
    return load_weights(out), metrics


def _assert_resume_is_exact(train, overrides, tmp_path, updates=4, stop=2):
    """Straight `updates` updates vs `stop` updates (the checkpoint after update `stop`, as if
    killed right after it) then a resume to `updates` in the same workdir."""
    straight, straight_metrics = _train_logged(train, load_config([*overrides, f"{KEY[train]}.updates={updates}"]),
                                               tmp_path / "straight")
    _train_logged(train, load_config([*overrides, f"{KEY[train]}.updates={stop}"]), tmp_path / "resumed")
    resumed, resumed_metrics = _train_logged(train, load_config([*overrides, f"{KEY[train]}.updates={updates}"]),
                                             tmp_path / "resumed")
    assert straight.keys() == resumed.keys()
    different = [k for k in straight if not torch.equal(straight[k], resumed[k])]
    assert not different, f"final policy tensors differ after a resume: {different[:5]}"
    wall_clock = {"train/fps"}
    after = {k: v for k, v in straight_metrics.items() if k[1] >= stop and k[0] not in wall_clock}
    assert after and after == {k: v for k, v in resumed_metrics.items() if k[0] not in wall_clock}


def _train_rl(cfg, workdir, log_metric):
    from navllm.sim.episodes import make_episodes

    return train_rl(cfg, make_episodes("train", cfg.sim, 0)[:4], workdir, log_metric=log_metric,
                    segmenter=untrained_segmenter(cfg, workdir.parent))


def _train_rl_ft(cfg, workdir, log_metric):
    from navllm.models.il_policy import ILPolicy, save_policy
    from navllm.sim.episodes import make_episodes
    from navllm.training.rl_ft import train_rl_ft

    il = workdir.parent / "il_policy.safetensors"
    if not il.exists():  # a freshly initialised policy stands in for the IL checkpoint
        torch.manual_seed(0)
        from navllm.models.segmenter import load_segmenter

        segmenter = load_segmenter(untrained_segmenter(cfg, workdir.parent))
        torch.manual_seed(0)
        save_policy(il, ILPolicy(OmegaConf.to_container(cfg.policy, resolve=True), segmenter))
    return train_rl_ft(cfg, il, make_episodes("train", cfg.sim, 0)[:4], workdir, log_metric=log_metric)


KEY = {_train_rl: "training.ppo", _train_rl_ft: "training.rl_ft"}


@pytest.mark.parametrize("workers,envs", [(1, 2), (2, 1)])
def test_rl_resume_is_bit_exact(tmp_path, workers, envs):
    # short episodes (max_steps 10 < 2 rollouts of 8): the checkpoint falls mid-episode, after resets
    overrides = ["+variant=rl", "profile=tiny", "sim.max_steps=10", f"training.ppo.num_workers={workers}",
                 f"training.ppo.envs_per_worker={envs}", "training.ppo.rollout_steps=8",
                 "training.ppo.checkpoint_every=2", *SMALL_POLICY]
    _assert_resume_is_exact(_train_rl, overrides, tmp_path)


def test_rl_ft_resume_is_bit_exact(tmp_path):
    overrides = ["+variant=rl_ft", "profile=tiny", "sim.max_steps=10", "training.rl_ft.num_workers=1",
                 "training.rl_ft.envs_per_worker=2", "training.rl_ft.rollout_steps=8",
                 "training.rl_ft.checkpoint_every=2", "training.rl_ft.actor_frozen_updates=1",
                 "training.rl_ft.actor_warmup_updates=2",
                 # the 2-update run stands in for a run killed after update 2 only if the learning
                 # rates do not depend on the total: PIRLNav's linear decay to 0 does
                 "training.rl_ft.linear_lr_decay=false", *SMALL_POLICY]
    _assert_resume_is_exact(_train_rl_ft, overrides, tmp_path)
