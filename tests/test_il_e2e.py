"""End to end: the real tiny IL pipeline (world -> demos -> train_il -> eval) must learn.

IL's val SoftSPL has to beat, by a margin, a uniformly random agent and the same policy
untrained on the same val episodes, and the behaviour-cloning loss logged to MLflow
(`train/loss` of the train_il run) has to go down. Not success: at the tiny budget IL's success
on these 40 episodes swings between 0.000 and 0.175 with the training seed and with the CPU's
convolution kernels (README, "GPUs and clusters"), while its SoftSPL stays at 0.21-0.32 against
0.014 (random) and 0.018 (untrained, sampled): SoftSPL tells a policy that learnt to head for
the goal from one that did not on every machine.
Shares the session's tiny store with tests/test_e2e_tiny.py (same stages, computed once).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import store_overrides

pytestmark = pytest.mark.slow


def _loss_history(tracking_uri: str) -> list[float]:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    runs = [r for exp in client.search_experiments()
            for r in client.search_runs([exp.experiment_id],
                                        filter_string="tags.`navllm.stage` = 'train_il'")]
    assert len(runs) == 1, f"expected one train_il run, found {len(runs)}"
    history = client.get_metric_history(runs[0].info.run_id, "train/loss")
    return [m.value for m in sorted(history, key=lambda m: m.step)]


# 8 val episodes (the tiny profile's) cannot tell a weak policy from a random one; the agents
# play the same 40 val episodes of the tiny val homes here (about 30 s).
COMPARE_EPISODES = 40
SOFT_SPL_MARGIN = 0.1  # trained 0.21-0.32, random and untrained <= 0.02 (module docstring)


def test_tiny_il_pipeline_beats_random(tiny_store):
    from navllm.config import load_config
    from navllm.eval.agent import RandomAgent
    from navllm.eval.evaluate import evaluate, summarize
    from navllm.models.il_policy import ILAgent, ILPolicy, load_policy
    from navllm.pipeline import setup_run
    from navllm.stages import demos_stage, env_factory, il_stage, policy_checkpoint, world_stage
    from navllm.pipeline import segmenter_of
    from navllm.run import run
    from navllm.sim.episodes import make_episodes

    # The session's tiny store: the CLI test's stages are reused, not trained again.
    uri = f"sqlite:///{tiny_store}/mlflow.db"
    cfg = load_config(["+variant=il", *store_overrides(tiny_store)])
    il = run(cfg)
    assert il["episodes"] == int(cfg.eval.episodes)

    loss = _loss_history(uri)
    k = max(1, len(loss) // 10)
    assert np.mean(loss[-k:]) < 0.8 * np.mean(loss[:k]), (loss[:k], loss[-k:])

    ctx = setup_run(cfg)
    world = world_stage(ctx, "train")
    demos = demos_stage(ctx, world)
    il_stage_out = il_stage(ctx, world, demos, segmenter_of(ctx, world, demos))  # reused
    policy = load_policy(policy_checkpoint(il_stage_out))
    episodes = make_episodes("val", cfg.sim, seed=int(cfg.sim.episodes_seed), count=COMPARE_EPISODES)
    torch.manual_seed(0)
    untrained = ILPolicy(policy.cfg, policy.segmenter).eval()
    scores = {}
    for name, agent in (("il", ILAgent(policy, deterministic=False, seed=int(cfg.seed))),
                        ("random", RandomAgent(seed=0)),
                        ("untrained", ILAgent(untrained, deterministic=False, seed=int(cfg.seed)))):
        records = evaluate(agent, episodes, env_factory(cfg, "val"), num_envs=int(cfg.eval.num_envs),
                           progress=False)
        summary = summarize(records)
        scores[name] = {"soft_spl": round(summary["soft_spl"], 3), "success": round(summary["success"], 3)}
    baseline = max(scores["random"]["soft_spl"], scores["untrained"]["soft_spl"])
    assert scores["il"]["soft_spl"] > baseline + SOFT_SPL_MARGIN, scores
