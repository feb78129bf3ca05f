"""`python -m navllm.teacher_forced`: a fine-tuned NavLLM scored on its own fine-tuning
examples (the tiny store's direct_action model, built by the end-to-end tests or here)."""
import json

import numpy as np
import pytest

from navllm.config import load_config
from navllm.teacher_forced import entropy, main, teacher_forced
from navllm.sim.actions import STOP
from conftest import store_overrides


def test_direct_action_answers_are_scored_against_their_targets(tiny_store, tmp_path, capsys):
    out = tmp_path / "tf.json"
    assert main(["+variant=direct_action", *store_overrides(tiny_store), "--steps", "16", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert "chosen=target" in capsys.readouterr().out

    r = result["random"]
    confusion = np.array(r["confusion"])
    assert r["n"] == 16 and confusion.sum() == 16
    assert np.allclose(confusion.sum(1) / 16, r["target_shares"], atol=1e-4)
    assert np.allclose(confusion.sum(0) / 16, r["chosen_shares"], atol=1e-4)
    assert r["chosen_is_target"] == pytest.approx(np.trace(confusion) / 16)
    assert r["chose_stop"] == pytest.approx(confusion[:, STOP].sum() / 16)
    assert r["target_nll"] > 0 and r["marginal_entropy"] == pytest.approx(entropy(r["target_shares"]))
    # the demonstrated action is the direct target, and STOP is never blocked by an obstacle
    s = result["stop_steps"]
    assert s["n"] == min(16, result["pool_stop_steps"]) > 0
    assert s["target_shares"][STOP] == 1.0
    # the val homes' demonstrations (tiny: heldout_every > 0), scored as the finetune run's curve
    held = result["heldout"]
    assert held["pairs"] == 48 and 0 <= held["greedy"]["accuracy"] <= 1 and held["greedy"]["nll"] > 0
    assert set(held["shuffle"]) == {"obs/changed", "obs/nll_rise", "history/changed", "history/nll_rise"}
    assert held["stop_decoding"] == {} and "expected" not in held  # the action form writes no digits

    # logged as a run of its own, tied to the fine-tuned model it scored
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{tiny_store}/mlflow.db")
    experiment = client.get_experiment_by_name("navllm-tiny")
    (run,) = client.search_runs([experiment.experiment_id], "tags.`navllm.tool` = 'navllm.teacher_forced'")
    finetune = client.get_run(run.data.tags["navllm.upstream.finetune"])
    assert finetune.data.tags["navllm.stage"] == "finetune" and result["upstream"]["finetune"] == finetune.info.run_id
    assert run.data.tags["navllm.variant"] == "direct_action" and run.data.tags["navllm.git_commit"]
    assert run.data.metrics["random/chosen_is_target"] == pytest.approx(r["chosen_is_target"])
    assert {"config.yaml", "result.json"} <= {a.path for a in client.list_artifacts(run.info.run_id)}


def test_only_navllm_variants_and_at_least_one_step(tiny_store):
    with pytest.raises(ValueError, match=r"\+variant=il is a baseline"):
        teacher_forced(load_config(["+variant=il", *store_overrides(tiny_store)]))
    with pytest.raises(ValueError, match="--steps 0"):
        teacher_forced(load_config(["+variant=full", *store_overrides(tiny_store)]), steps=0)
