"""Inflection-weighted behaviour cloning: weights, learning, checkpoints and resumption."""
import numpy as np
import pytest
import torch
from omegaconf.errors import ConfigKeyError
from safetensors.torch import load_file

from navllm.config import base_values
from navllm.models.il_policy import load_policy
from navllm.checkpoints import latest_checkpoint
from navllm.training.il import EpisodeStreams, inflection_coef, inflection_weights, train_il


COLOURS = np.array([[220, 30, 30], [30, 200, 40], [40, 60, 230]], dtype=np.uint8)


def synthetic_episodes(n=16, size=16, seed=0):
    """The action is a function of the colour of a square in the image and the previous action:
    a_t = (colour_t + a_{t-1}) % 4, a_{-1} = 0, then a final stop."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n):
        T = int(rng.integers(10, 30))
        colours = rng.integers(0, 3, T)
        actions = np.zeros(T, np.int64)
        prev = 0
        for t in range(T - 1):
            actions[t] = prev = (colours[t] + prev) % 4
        actions[-1] = 0
        rgb = np.full((T, size, size, 3), 128, np.int64)  # grey wall with a coloured square
        for t in range(T):
            y, x = rng.integers(0, size // 2, 2)
            rgb[t, y:y + size // 2, x:x + size // 2] = COLOURS[colours[t]]
        rgb = np.clip(rgb + rng.integers(-20, 20, rgb.shape), 0, 255).astype(np.uint8)
        episodes.append({
            "rgb": rgb,
            "gps": rng.normal(size=(T, 2)).astype(np.float32),
            "compass": rng.uniform(-3, 3, (T, 1)).astype(np.float32),
            "objectgoal": np.full(T, i % 6, np.int64),
            "actions": actions,
            "prev_actions": np.concatenate([[0], actions[:-1] + 1]),
            "collision_mask": np.zeros((T, 6), bool),
            "episode_id": f"ep{i}",
        })
    return episodes


def config(updates=150, augment=False, **il):
    return {
        "seed": 0,
        "policy": base_values(
            "policy", image_size=[16, 16], hidden_size=64, num_layers=2, embed_size=16,
            visual={"backbone": "resnet10", "layers": [1, 1], "base_planes": 8, "groups": 4, "stem_kernel": 3,
                    "stem_stride": 2, "stem_pool": False, "compression_flat_size": 64, "output_size": 32},
            augment={"enabled": augment}),
        "training": {"il": base_values("training.il", **{"updates": updates, "batch_episodes": 4, "rollout_length": 16,
                                                         "lr": 1e-2, "checkpoint_every": 50, "seed": 0, **il})},
    }


def test_inflection_weights_on_hand_made_sequence():
    actions = np.array([1, 1, 2, 2, 2, 1, 3, 3, 0])
    #                   -  .  x  .  .  x  x  .  x   (x = a_t != a_{t-1}; t = 0 never)
    w = inflection_weights(actions, 3.0)
    assert w.tolist() == [1, 1, 3, 1, 1, 3, 3, 1, 3]
    assert w.dtype == np.float32
    # c = 1 / inflection rate: 4 inflections + 1 in the second episode over 9 + 3 steps
    assert inflection_coef([actions, np.array([2, 2, 5])]) == pytest.approx(12 / 5)
    assert inflection_coef([np.array([1, 1, 1])]) == 1.0  # no inflections: plain BC


def test_episode_streams_cover_every_step_and_flag_starts():
    lengths = [5, 3, 7]
    streams = EpisodeStreams(lengths, 2, seed=0)
    seen = {e: 0 for e in range(3)}
    for _ in range(30):
        plan = streams.next_rollout(4)
        for segs in plan:
            assert sum(t1 - t0 for _, t0, t1 in segs) == 4
            for e, t0, t1 in segs:
                seen[e] += t1 - t0
    # 2 streams x 120 steps over epochs of 15 steps: every episode got (nearly) equal share
    for e, n in seen.items():
        assert abs(n / lengths[e] - 240 / 15) <= 2


def test_training_learns_a_colour_and_previous_action_rule(tmp_path):
    episodes = synthetic_episodes()
    logs = {}
    final = train_il(episodes, config(updates=150), tmp_path,
                     log_metric=lambda k, v, s: logs.setdefault(k, {}).__setitem__(s, v), progress=False)
    assert final.name == "il_policy.safetensors" and final.exists()
    loss = [logs["train/loss"][s] for s in sorted(logs["train/loss"])]
    acc = [logs["train/accuracy"][s] for s in sorted(logs["train/accuracy"])]
    assert np.mean(loss[-10:]) < 0.3 * np.mean(loss[:10]), (loss[:10], loss[-10:])
    assert np.mean(acc[-10:]) > 0.9, acc[-10:]
    assert logs["train/lr"][1] == pytest.approx(1e-2) and logs["train/lr"][150] == pytest.approx(1e-2 / 150)
    assert logs["train/inflection_coef"][0] > 1

    # the saved policy, run step by step as in evaluation, reproduces the demos' actions
    policy = load_policy(final)
    correct = total = 0
    with torch.no_grad():
        for ep in episodes[:6]:
            obs = {k: torch.as_tensor(ep[k])[:, None] for k in ("rgb", "gps", "compass", "objectgoal")}
            prev = torch.as_tensor(ep["prev_actions"])[:, None]
            start = torch.zeros(len(prev), 1, dtype=torch.bool)
            start[0] = True
            pred = policy(obs, prev, None, start).logits.argmax(-1)[:, 0].numpy()
            correct += int((pred == ep["actions"]).sum())
            total += len(pred)
    assert correct / total > 0.9


class Interrupt(Exception):
    pass


def test_resume_after_interruption_matches_uninterrupted_run(tmp_path):
    episodes = synthetic_episodes(n=8)
    cfg = config(updates=12, augment=True, checkpoint_every=4, keep_checkpoints=2)

    full_logs = {}
    full = train_il(episodes, cfg, tmp_path / "full", progress=False,
                    log_metric=lambda k, v, s: full_logs.__setitem__((k, s), v))

    def crash_at_7(name, value, step):
        if step == 7:
            raise Interrupt
    with pytest.raises(Interrupt):
        train_il(episodes, cfg, tmp_path / "cut", log_metric=crash_at_7, progress=False)
    ckpt = latest_checkpoint(tmp_path / "cut")
    assert ckpt is not None and ckpt.name == "checkpoint_00000004.safetensors"
    assert not (tmp_path / "cut" / "il_policy.safetensors").exists()

    resumed_logs = {}
    resumed = train_il(episodes, cfg, tmp_path / "cut", progress=False,
                       log_metric=lambda k, v, s: resumed_logs.__setitem__((k, s), v))
    assert min(s for k, s in resumed_logs if k == "train/loss") == 5  # continued after update 4
    for s in range(5, 13):
        assert resumed_logs[("train/loss", s)] == full_logs[("train/loss", s)]
    a, b = load_file(str(full)), load_file(str(resumed))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # only the newest checkpoints are kept
    names = sorted(p.name for p in (tmp_path / "cut").glob("checkpoint_*.safetensors"))
    assert names == ["checkpoint_00000008.safetensors", "checkpoint_00000012.safetensors"]

    # a finished workdir returns at once; a changed config refuses to resume, naming the key
    assert train_il(episodes, cfg, tmp_path / "cut", progress=False) == resumed
    cfg["training"]["il"]["lr"] = 1e-4
    with pytest.raises(ValueError, match=r"training\.il\.lr"):
        train_il(episodes, cfg, tmp_path / "cut", progress=False)


def test_bad_inputs_are_explained(tmp_path):
    episodes = synthetic_episodes(n=2)
    with pytest.raises(ValueError, match="no episodes"):
        train_il([], config(), tmp_path)
    with pytest.raises(ValueError, match="policy.image_size"):
        train_il(synthetic_episodes(n=2, size=8), config(), tmp_path)
    with pytest.raises(ConfigKeyError, match="iterations"):
        bad = config()
        bad["training"]["il"]["iterations"] = 3
        train_il(episodes, bad, tmp_path)
    with pytest.raises(ValueError, match=r"training.il.updates=0: must be a positive integer"):
        train_il(episodes, config(updates=0), tmp_path)
