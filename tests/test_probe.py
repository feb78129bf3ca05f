"""`python -m navllm.probe`: what each NavLLM input carries about the demonstrated action."""
import json

import pytest
import torch

from conftest import store_overrides
from navllm.config import load_config
from navllm.probe import INPUTS, TRUTH_INPUTS, main, probe, probe_features


def synthetic(n: int, seed: int) -> dict:
    """Steps whose action the history features give away; the observation tokens are noise."""
    g = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, 6, (n,), generator=g)
    history = torch.randn(n, 16, generator=g) * 0.1
    history[torch.arange(n), actions] += 1.0
    return {"goal": torch.randint(0, 6, (n,), generator=g), "actions": actions, "history_features": history,
            "obs_features": torch.randn(n, 4, 8, generator=g), "p_sota": torch.full((n, 6), 1 / 6),
            "train_mask": torch.ones(n, dtype=torch.bool)}


def test_a_probe_finds_the_input_that_carries_the_action_and_not_the_noise():
    result = probe_features(synthetic(600, 0), synthetic(300, 1), components=8, steps=150)
    scores = {name: s["val_accuracy"] for name, s in result["probes"].items()}
    assert set(scores) == set(INPUTS) and result["val_steps"] == 300
    assert scores["history"] > 0.95 and scores["observation+history"] > 0.9
    for floor in ("goal", "observation", "suggestion"):  # six balanced actions: chance is 1/6
        assert scores[floor] < 0.3, scores
    assert result["probes"]["history"]["val_nll"] < result["marginal_val_nll"] < result["probes"]["observation"]["val_nll"] + 0.5


def test_the_probe_reads_the_stores_features_and_names_them(tiny_store, tmp_path, capsys):
    out = tmp_path / "probe.json"
    assert main(["+variant=full", *store_overrides(tiny_store), "--components", "8", "--truth", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert "val acc" in capsys.readouterr().out
    # --truth replays the demonstrations behind both examples entries, row for row
    assert set(result["probes"]) == {*INPUTS, *TRUTH_INPUTS} and result["train_steps"] > 0 and result["val_steps"] > 0
    for key in ("obs_encoder", "examples", "heldout_examples"):  # the stage entries it read
        assert (tiny_store / "cache" / key / result[key] / "stage.json").is_file()
    for s in result["probes"].values():
        assert 0 <= s["val_accuracy"] <= 1 and s["val_nll"] > 0
    # logged as a run of its own, tied to the stages it read
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{tiny_store}/mlflow.db")
    experiment = client.get_experiment_by_name("navllm-tiny")
    (run,) = client.search_runs([experiment.experiment_id], "tags.`navllm.tool` = 'navllm.probe'")
    assert run.data.tags["navllm.upstream.examples"] == result["upstream"]["examples"]
    assert run.data.metrics["probes/observation_history/val_accuracy"] == pytest.approx(
        result["probes"]["observation+history"]["val_accuracy"])


def test_the_probe_needs_the_collectors_history(tiny_store):
    with pytest.raises(ValueError, match="needs the collector's history"):
        probe(load_config(["+variant=consecutive_obs", *store_overrides(tiny_store)]))
    with pytest.raises(ValueError, match=r"\+variant=full"):
        probe(load_config(["+variant=il", *store_overrides(tiny_store)]))
