"""The segmenter: its labels are the sensor's ids, its checkpoint round-trips, its scores are
the textbook ones, its training is deterministic and resumes bit-exactly; on real tiny frames."""
import math

import numpy as np
import pytest
import torch

from navllm.checkpoints import latest_checkpoint, load_weights
from navllm.config import base_values, load_config
from navllm.models.segmenter import (CLASS_NAMES, Segmenter, _max_pool2, _upsample2, load_segmenter, save_segmenter,
                                     segment)
from navllm.training.segmenter import render_views, segmentation_scores, train_segmenter

SMALL = base_values("segmenter", channels=[4, 8], groups=2)


@pytest.fixture(scope="module")
def frames():
    """12 real frames of two tiny train homes (3 episodes x 4 headings) and 8 of a val home."""
    from omegaconf import OmegaConf

    from navllm.sim.episodes import make_episodes

    cfg = load_config(["+variant=semexp", "profile=tiny"])
    sim = OmegaConf.to_container(cfg.sim, resolve=True)
    train = render_views(make_episodes("train", cfg.sim, 0)[:3], sim, 4)
    val = render_views(make_episodes("val", cfg.sim, 0)[:2], sim, 4)
    return train, val


def test_predictions_are_sensor_ids_at_the_frame_size_and_survive_a_checkpoint(frames, tmp_path):
    train, _ = frames
    torch.manual_seed(0)
    net = Segmenter({**SMALL, "predict_batch": 5})  # 12 frames in 3 forwards
    labels = segment(net, train)
    assert labels.shape == (12, 32, 32, 1) and labels.dtype == torch.int8
    assert int(labels.min()) >= -1 and int(labels.max()) <= 6
    odd = {"rgb": train["rgb"][:2, :30, :27], "depth": train["depth"][:2, :30, :27]}  # not powers of 2
    assert segment(net, odd).shape == (2, 30, 27, 1)
    loaded = load_segmenter(save_segmenter(tmp_path / "s.safetensors", net))
    assert not any(p.requires_grad for p in loaded.parameters())
    assert torch.equal(segment(loaded, train), labels)
    with pytest.raises(FileNotFoundError, match="segmenter stage"):
        load_segmenter(tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match="groups"):
        Segmenter(base_values("segmenter", channels=[6, 8], groups=4))


@pytest.mark.parametrize("size", [(64, 64), (30, 27)])
def test_the_forward_without_gradients_gives_the_logits_of_the_one_with(size):
    """Pooling and upsampling by strided views (no gradients) give max_pool2d's and
    interpolate's logits bit for bit; odd sides take those ops themselves."""
    torch.manual_seed(0)
    net = Segmenter(base_values("segmenter", channels=[8, 16, 32], groups=4)).eval()
    x = torch.rand(4, 4, *size)
    with_grad = net(x)
    with torch.inference_mode():
        assert torch.equal(net(x), with_grad)
    small = torch.randn(2, 3, 8, 6)
    assert torch.equal(_max_pool2(small), torch.nn.functional.max_pool2d(small, 2))
    assert torch.equal(_upsample2(small), torch.nn.functional.interpolate(small, scale_factor=2, mode="nearest"))


def test_scores_are_iou_precision_recall_per_class():
    truth = np.array([-1, -1, 0, 0, 0, 6, 6, 2], np.int8)
    pred = np.array([-1, 0, 0, 0, -1, 6, -1, 2], np.int8)
    rows = {r["class"]: r for r in segmentation_scores(pred, truth)}
    assert [r for r in rows] == list(CLASS_NAMES)
    chair = rows["chair"]  # TP 2, FP 1 (a background pixel), FN 1
    assert chair["pixels"] == 3 and chair["iou"] == pytest.approx(2 / 4)
    assert chair["precision"] == pytest.approx(2 / 3) and chair["recall"] == pytest.approx(2 / 3)
    assert rows["plant"]["iou"] == 1.0 and rows["other"]["recall"] == 0.5 and rows["other"]["precision"] == 1.0
    assert math.isnan(rows["sofa"]["iou"]) and rows["sofa"]["pixels"] == 0  # neither there nor predicted


def test_training_is_deterministic_and_resumes_bit_exactly(frames, tmp_path):
    train, val = frames
    tcfg = base_values("training.segmenter", steps=6, batch_size=4, checkpoint_every=3, log_every=1, seed=1)

    def run(workdir, stop_after=None):
        logged = {}

        def log(name, value, step):
            if stop_after is not None and step > stop_after:
                raise KeyboardInterrupt  # the stage is killed after its step-3 checkpoint
            logged[(name, step)] = value

        try:
            path, scores = train_segmenter(train, val, SMALL, tcfg, workdir, log_metric=log, progress=False)
        except KeyboardInterrupt:
            assert latest_checkpoint(workdir).name == "checkpoint_00000003.safetensors"
            return None, None, logged
        return load_weights(path), scores, logged

    straight, scores, logged = run(tmp_path / "straight")
    assert run(tmp_path / "killed", stop_after=3)[0] is None
    resumed, resumed_scores, resumed_logged = run(tmp_path / "killed")
    assert straight.keys() == resumed.keys()
    assert all(torch.equal(straight[k], resumed[k]) for k in straight)
    np.testing.assert_equal([list(r.values()) for r in scores], [list(r.values()) for r in resumed_scores])
    steps = {s for (name, s) in resumed_logged if name == "segmenter/train_loss"}
    assert steps == {4, 5, 6}  # only the steps after the checkpoint ran again
    assert all(resumed_logged[k] == logged[k] for k in resumed_logged if k[0] != "segmenter/seconds_per_step")
    assert latest_checkpoint(tmp_path / "straight") is None  # intermediate checkpoints are removed
