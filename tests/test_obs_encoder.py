"""Observation encoder: the BLIP-2 path on a tiny random BLIP-2, and sim pretraining with resume."""
import shutil

import numpy as np
import pytest
import torch
from transformers import Blip2Config, Blip2Model
from transformers.utils import logging

from navllm.models.obs_encoder import (build_obs_encoder, load_obs_encoder, pretrain_obs_encoder,
                                       pretrain_targets, save_obs_encoder)
from navllm.checkpoints import latest_checkpoint

logging.disable_progress_bar()
logging.set_verbosity_error()
SMALL = {"name": "sim_pretrained", "image_size": 16, "patch_size": 8, "num_query_tokens": 32,
         "vision": {"hidden_size": 16, "intermediate_size": 32, "num_layers": 1, "num_heads": 2},
         "qformer": {"hidden_size": 16, "intermediate_size": 32, "num_layers": 1, "num_heads": 2},
         "pretrain": {"seed": 3, "steps": 4, "batch_size": 4, "lr": 1e-3, "grid": 2, "checkpoint_every": 2,
                      "log_every": 1, "val_fraction": 0.2}}


def tiny_blip2(path):
    torch.manual_seed(0)
    cfg = Blip2Config(
        vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                           image_size=16, patch_size=8),
        qformer_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=2, num_attention_heads=2,
                            encoder_hidden_size=16, vocab_size=50),
        text_config=dict(model_type="opt", hidden_size=16, ffn_dim=32, num_hidden_layers=1, num_attention_heads=2,
                         vocab_size=50, word_embed_proj_dim=16, max_position_embeddings=32),
        num_query_tokens=32)
    model = Blip2Model(cfg).eval()
    model.save_pretrained(path)
    return model


def test_blip2_path_loads_vision_qformer_and_queries(tmp_path):
    ref = tiny_blip2(tmp_path / "blip2")
    enc = build_obs_encoder({"name": "blip2", "path": str(tmp_path / "blip2")})
    rgb = np.random.default_rng(0).integers(0, 256, (3, 24, 20, 3), dtype=np.uint8)
    feats = enc.encode(rgb)
    assert feats.shape == (3, 32, 16)
    with torch.no_grad():
        expected = ref.get_qformer_features(pixel_values=enc.preprocess(rgb))
    assert torch.allclose(feats, expected, atol=1e-6)
    assert not any(p.requires_grad for p in enc.parameters())  # frozen
    assert not hasattr(enc, "language_model")


def test_blip2_missing_path_names_the_key(tmp_path):
    with pytest.raises(FileNotFoundError, match="obs_encoder.path"):
        build_obs_encoder({"name": "blip2", "path": str(tmp_path / "missing")})
    with pytest.raises(FileNotFoundError, match="obs_encoder.path"):
        build_obs_encoder({"name": "blip2", "path": None})


def fake_frames(n=20, size=16):
    rng = np.random.default_rng(0)
    sem = np.full((n, size, size, 1), -1, np.int8)
    frames = rng.integers(0, 40, (n, size, size, 3), dtype=np.uint8)
    for i in range(n):  # a coloured box of category i % 7 in a random quadrant
        c, r0, c0 = i % 7, rng.integers(0, size // 2), rng.integers(0, size // 2)
        sem[i, r0:r0 + 6, c0:c0 + 6] = c
        frames[i, r0:r0 + 6, c0:c0 + 6] = (30 * c, 255 - 30 * c, 100)
    depth = rng.random((n, size, size, 1)).astype(np.float32)
    return frames, sem, depth


def test_pretrain_targets():
    frames, sem, depth = fake_frames(4)
    presence, cells, cell_depth = pretrain_targets(sem, depth, 2)
    assert presence.shape == (4, 7) and cells.shape == (4, 2 * 2 * 7) and cell_depth.shape == (4, 4)
    assert presence[3].tolist() == [0, 0, 0, 1, 0, 0, 0]
    np.testing.assert_allclose(cell_depth[0, 0], depth[0, :8, :8].mean(), rtol=1e-5)


def test_pretrain_resumes_exactly(tmp_path):
    torch.set_num_threads(1)
    frames, sem, depth = fake_frames()
    logged = []
    straight = pretrain_obs_encoder(frames, sem, depth, SMALL, tmp_path / "a",
                                    lambda k, v, s: logged.append((k, s, v)))
    assert {"obs_encoder/loss", "obs_encoder/val_loss", "obs_encoder/presence_acc"} <= {k for k, _, _ in logged}
    assert all(np.isfinite(v) for _, _, v in logged)
    # a second run interrupted after its step-2 checkpoint (the final encoder never written), then resumed
    run = tmp_path / "b"
    pretrain_obs_encoder(frames, sem, depth, SMALL, run)
    shutil.rmtree(run / "obs_encoder")
    assert latest_checkpoint(run).name == "checkpoint_00000002.safetensors"
    resumed = pretrain_obs_encoder(frames, sem, depth, SMALL, run)
    a, b = load_obs_encoder(straight).state_dict(), load_obs_encoder(resumed).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # save / load round trip
    enc = load_obs_encoder(straight)
    again = load_obs_encoder(save_obs_encoder(enc, tmp_path / "copy"))
    x = frames[:2]
    assert torch.equal(enc.encode(x), again.encode(x))
    assert build_obs_encoder(SMALL, straight).encode(x).shape == (2, 32, 16)
