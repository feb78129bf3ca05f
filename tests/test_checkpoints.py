"""The checkpoint codec: deterministic bytes, an optimizer round trip, pruning, and a truncated
file refused with an error that names it."""
import pytest
import torch

from navllm.checkpoints import (
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    load_weights,
    read_metadata,
    save_checkpoint,
    save_weights,
)


def trained_linear(seed=0):
    torch.manual_seed(seed)
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    model(torch.randn(4, 3)).sum().backward()
    optimizer.step()
    return model, optimizer


def test_equal_tensors_and_metadata_give_equal_bytes(tmp_path):
    model, optimizer = trained_linear()
    metadata = {f"key{i}": str(i) for i in range(20)}  # safetensors alone writes these in hash order
    a = save_checkpoint(tmp_path / "a", 3, model.state_dict(), optimizer, metadata)
    b = save_checkpoint(tmp_path / "b", 3, model.state_dict(), optimizer, dict(reversed(metadata.items())))
    assert a.read_bytes() == b.read_bytes()
    w1 = save_weights(tmp_path / "w1.safetensors", model.state_dict(), metadata)
    w2 = save_weights(tmp_path / "w2.safetensors", {k: v.clone() for k, v in model.state_dict().items()}, metadata)
    assert w1.read_bytes() == w2.read_bytes()
    assert read_metadata(w1) == metadata


def test_checkpoint_restores_the_optimizer_and_keeps_the_newest(tmp_path):
    model, optimizer = trained_linear()
    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, model.state_dict(), optimizer, {"note": "x"}, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint_00000002.safetensors",
                                                         "checkpoint_00000003.safetensors"]
    fresh = torch.nn.Linear(3, 2)
    fresh_optimizer = torch.optim.AdamW(fresh.parameters(), lr=1.0)
    saved = load_checkpoint(latest_checkpoint(tmp_path), fresh_optimizer)
    assert saved.step == 3 and saved.metadata == {"note": "x"}
    assert saved.tensors.keys() == model.state_dict().keys()
    want, got = optimizer.state_dict(), fresh_optimizer.state_dict()
    assert got["param_groups"][0]["lr"] == want["param_groups"][0]["lr"]
    for index, state in want["state"].items():
        for name, value in state.items():
            assert torch.equal(got["state"][index][name], value), (index, name)


def test_a_truncated_checkpoint_is_refused_naming_the_file(tmp_path):
    model, optimizer = trained_linear()
    path = save_checkpoint(tmp_path, 1, model.state_dict(), optimizer)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 10])
    with pytest.raises(CheckpointError, match="checkpoint_00000001.safetensors"):
        load_checkpoint(path, optimizer)
    with pytest.raises(CheckpointError, match="checkpoint_00000001.safetensors"):
        load_weights(path)


def test_reserved_names_are_refused(tmp_path):
    model, optimizer = trained_linear()
    with pytest.raises(ValueError, match="reserved"):
        save_checkpoint(tmp_path, 1, {"optimizer.0.x": torch.zeros(1)}, optimizer)
    with pytest.raises(ValueError, match="reserved"):
        save_checkpoint(tmp_path, 1, model.state_dict(), optimizer, {"step": "1"})
