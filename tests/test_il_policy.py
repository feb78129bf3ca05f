"""The GroupNorm ResNet, the PIRLNav policy, its safetensors checkpoints and the ILAgent."""
import numpy as np
import pytest
import torch
from omegaconf.errors import ConfigKeyError

from navllm.config import base_values
from navllm.config_values import to_dataclass
from navllm.models.il_policy import ILAgent, ILPolicy, PolicyConfig, load_policy, save_policy
from navllm.models.resnet import BACKBONES, ColorJitterShift, GroupNormResNet, ResNetEncoder, RunningMeanAndVar


TINY = base_values(  # conf/models/policy/pirlnav.yaml's values, shrunk
    "policy", image_size=[16, 16], hidden_size=32, num_layers=2,
    visual={"backbone": "resnet10", "layers": [1, 1], "base_planes": 8, "groups": 4, "stem_kernel": 3,
            "stem_stride": 2, "stem_pool": False, "compression_flat_size": 64, "output_size": 32})


def _obs(T, B, size=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    lead = (T, B) if T else (B,)
    return {
        "rgb": torch.randint(0, 256, (*lead, size, size, 3), generator=g, dtype=torch.uint8),
        "gps": torch.randn(*lead, 2, generator=g),
        "compass": torch.rand(*lead, 1, generator=g) * 6 - 3,
        "objectgoal": torch.randint(0, 6, (*lead, 1), generator=g),
    }


@pytest.mark.parametrize("backbone,channels", [("resnet10", 8 * 8), ("resnet18", 8 * 8), ("resnet50", 8 * 8 * 4)])
def test_groupnorm_resnet_shapes(backbone, channels):
    block, layers = BACKBONES[backbone]
    net = GroupNormResNet(3, base_planes=8, groups=4, block=block, layers=layers)
    y = net(torch.randn(2, 3, 64, 64))
    assert net.final_channels == channels
    assert y.shape == (2, channels, 2, 2)  # stem /4, then three /2 stages: 64 / 32
    assert any(isinstance(m, torch.nn.GroupNorm) for m in net.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())


def test_paper_encoder_shape():
    # ResNet-50, base planes 32, 16 groups -> 3x3 compression -> Linear 512 (PIRLNav)
    enc = ResNetEncoder([64, 64], backbone="resnet50", base_planes=32, groups=16, output_size=512)
    assert enc.backbone.final_channels == 1024
    c, h, w = enc.feature_map_shape
    assert (h, w) == (2, 2) and c == 512  # 2048 numbers after compression
    out = enc(torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8))
    assert out.shape == (3, 512) and (out >= 0).all()


def test_bad_groups_and_sizes_are_explained():
    with pytest.raises(ValueError, match="not divisible by groups=3"):
        GroupNormResNet(3, base_planes=8, groups=3, block="basic", layers=[1])
    enc = ResNetEncoder([16, 16], backbone="resnet10", layers=[1], base_planes=8, groups=4)
    with pytest.raises(ValueError, match="policy.image_size"):
        enc(torch.zeros(1, 32, 32, 3, dtype=torch.uint8))
    with pytest.raises(ConfigKeyError, match="hiden_size"):
        to_dataclass(PolicyConfig, {**TINY, "hiden_size": 3})


def test_running_mean_and_var_matches_batch_statistics():
    rmv = RunningMeanAndVar(3).train()
    x = torch.randn(40, 3, 5, 5) * torch.tensor([1.0, 2.0, 3.0]).view(1, 3, 1, 1) + 4
    for chunk in x.split(10):
        rmv(chunk)
    flat = x.transpose(0, 1).reshape(3, -1)
    assert torch.allclose(rmv.mean.view(3), flat.mean(1), atol=1e-4)
    assert torch.allclose(rmv.var.view(3), flat.var(1, unbiased=False), atol=1e-3)
    rmv.eval()
    before = rmv.mean.clone()
    rmv(torch.randn(4, 3, 5, 5) + 100)
    assert torch.equal(rmv.mean, before)  # frozen in eval mode


def test_augmentation_changes_pixels_but_keeps_shape_and_range():
    torch.manual_seed(0)
    aug = ColorJitterShift(0.4, 0.4, 0.4, hue=0.1, shift=2)
    x = torch.rand(6, 3, 16, 16)
    y = aug(x)
    assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1
    assert not torch.allclose(x, y)
    shift_only = ColorJitterShift(0.0, 0.0, 0.0, 0.0, shift=0)
    assert torch.equal(shift_only(x), x)


def test_policy_shapes_and_single_step_matches_sequence():
    torch.manual_seed(0)
    policy = ILPolicy(TINY).eval()
    T, B = 7, 3
    obs = _obs(T, B)
    prev = torch.randint(0, 7, (T, B))
    start = torch.zeros(T, B, dtype=torch.bool)
    start[0] = True
    start[4, 1] = True  # env 1 begins a new episode at t = 4
    with torch.no_grad():
        out = policy(obs, prev, None, start)
        assert out.logits.shape == (T, B, 6) and out.value.shape == (T, B)
        assert out.features.shape == (T, B, 32) and out.hidden.shape == (2, B, 32)
        # step by step through act(): same logits and final state
        h = policy.initial_hidden(B)
        for t in range(T):
            logits, h = policy.act({k: v[t] for k, v in obs.items()}, h, prev[t], start[t])
            assert torch.allclose(logits, out.logits[t], atol=1e-5)
        assert torch.allclose(h, out.hidden, atol=1e-5)
        # the reset at t = 4 makes env 1's tail independent of what came before
        tail = policy({k: v[4:, 1:2] for k, v in obs.items()}, prev[4:, 1:2], None, start[4:, 1:2])
        assert torch.allclose(tail.logits[:, 0], out.logits[4:, 1], atol=1e-5)
        # the previous-action index is forced to 0 at an episode start
        prev2 = prev.clone()
        prev2[4, 1] = (prev[4, 1] % 6) + 1
        assert torch.allclose(policy(obs, prev2, None, start).logits, out.logits)


def test_save_load_round_trip_gives_identical_outputs(tmp_path):
    torch.manual_seed(0)
    policy = ILPolicy(TINY).train()
    obs = _obs(5, 2)
    policy(obs, torch.zeros(5, 2, dtype=torch.long))  # move the RunningMeanAndVar statistics
    policy.eval()
    path = save_policy(tmp_path / "p.safetensors", policy)
    assert path.read_bytes()[:8] != b"\x80\x04\x95"  # not a pickle
    loaded = load_policy(path)
    assert loaded.cfg == policy.cfg and not loaded.training
    prev = torch.randint(0, 7, (5, 2))
    with torch.no_grad():
        a, b = policy(obs, prev), loaded(obs, prev)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_il_agent_protocol():
    from navllm.sim.episodes import Episode

    torch.manual_seed(0)
    agent = ILAgent(ILPolicy(TINY), deterministic=True)
    agent.reset(3)
    for env in (0, 2):
        agent.start_episode(env, Episode(f"ep{env}", "val", 0, (0.0, 0.0), 0.0, 0, 1.0))
    envs = np.array([0, 2])  # slot 1 plays nothing
    actions_seen = []
    for t in range(4):
        o = {k: v.numpy() for k, v in _obs(0, 2, seed=t).items()}
        o["depth"] = np.zeros((2, 16, 16, 1), np.float32)  # extra keys are ignored
        actions = agent.act(o, envs)
        assert actions.dtype == np.int64 and actions.shape == (2,)
        assert agent.last_action_probs.shape == (2, 6) and agent.last_features.shape == (2, 32)
        assert np.allclose(agent.last_action_probs.sum(1), 1)
        assert np.array_equal(actions, agent.last_action_probs.argmax(1))
        actions_seen.append(actions)
    assert agent.prev_actions[envs].tolist() == (actions_seen[-1] + 1).tolist()
    assert agent.prev_actions[1] == 0 and not agent.hidden[:, 1].any()  # never acted
    with pytest.raises(ValueError, match="num_envs=3"):
        agent.act(o, np.array([0, 3]))


class FixedLabels(torch.nn.Module):
    """A stand-in segmenter that labels every frame with `labels` (to check the grid arithmetic)."""

    def __init__(self, labels):
        super().__init__()
        self.labels = labels
        self.cfg = type("Cfg", (), {"obs_keys": ("rgb",)})()

    def predict(self, obs):
        return self.labels[: len(obs["rgb"])]


def test_extra_inputs_read_the_segmenters_goal_pixels_and_depth():
    from navllm.models.il_policy import goal_grid

    cfg = {**TINY, "extra_inputs": ["goal_mask", "depth"], "extra_grid": 4}
    with pytest.raises(ValueError, match="segmenter"):  # goal_mask never falls back to the sensor
        ILPolicy(cfg)
    B = 2
    labels = torch.full((B, 16, 16, 1), -1, dtype=torch.int8)
    labels[:, :4, :4] = 2       # the goal in the top-left cell ...
    labels[1, :4, :4] = 3       # ... but for env 1 it is another category there
    torch.manual_seed(0)
    policy = ILPolicy(cfg, FixedLabels(labels)).eval()
    assert policy.obs_keys == ("rgb", "gps", "compass", "objectgoal", "depth")  # no semantic
    obs = _obs(0, B)
    obs["objectgoal"] = torch.tensor([[2], [2]])
    obs["depth"] = torch.full((B, 16, 16, 1), 0.5)
    feats = policy._extra_features(obs, obs["objectgoal"][:, 0], B)
    assert feats.shape == (B, 2 * 16)
    assert feats[0, 0] == 1.0 and feats[0, 1:16].sum() == 0 and feats[1, :16].sum() == 0
    assert torch.allclose(feats[:, 16:], torch.full((B, 16), 0.5))
    # precomputed labels (what IL training passes) give the same features as the segmenter's
    grid = goal_grid(labels, obs["objectgoal"][:, 0], 4)
    assert torch.equal(feats[:, :16], grid.flatten(1))
    assert torch.equal(policy._extra_features({**obs, "segmentation": labels}, obs["objectgoal"][:, 0], B), feats)
    with torch.no_grad():
        out = policy(obs, torch.zeros(B, dtype=torch.long))
    assert not torch.allclose(out.logits[0], out.logits[1])  # only the goal pixels differ
    with pytest.raises(KeyError, match="depth"):
        policy({k: v for k, v in obs.items() if k != "depth"}, torch.zeros(B, dtype=torch.long))
    with pytest.raises(ValueError, match="extra_inputs"):
        ILPolicy({**TINY, "extra_inputs": ["lidar"]})


def test_a_policy_checkpoint_holds_its_frozen_segmenter(tmp_path):
    from navllm.models.segmenter import Segmenter

    cfg = {**TINY, "extra_inputs": ["goal_mask"], "extra_grid": 4}
    torch.manual_seed(0)
    policy = ILPolicy(cfg, Segmenter(base_values("segmenter", channels=[4, 8], groups=2))).eval()
    assert not any(p.requires_grad for p in policy.segmenter.parameters())
    policy.train()
    assert not policy.segmenter.training  # frozen, even when the policy trains
    path = save_policy(tmp_path / "p.safetensors", policy.eval())
    loaded = load_policy(path)
    assert loaded.segmenter.cfg.channels == [4, 8]
    obs = _obs(0, 3)
    obs["depth"] = torch.rand(3, 16, 16, 1)
    with torch.no_grad():
        assert torch.equal(policy(obs, torch.zeros(3, dtype=torch.long)).logits,
                           loaded(obs, torch.zeros(3, dtype=torch.long)).logits)
