"""PPO core (GAE, the clipped update), DD-PPO's gloo gradient sync, RL_Ft's schedules."""
import math

import numpy as np
import pytest
import torch
from omegaconf.errors import ConfigKeyError

from navllm.config import base_config, base_values
from navllm.config_values import to_dataclass
from navllm.models.il_policy import ILPolicy
from navllm.training.ppo import RolloutStorage, clipped_surrogate, compute_gae, ppo_update
from navllm.training.rl_ft import RLFtConfig, learning_rates, prepare_policy
from navllm.training.rewards import ObjectNavReward

TINY_POLICY = base_values(  # conf/models/policy/pirlnav.yaml's values, shrunk
    "policy", image_size=[16, 16], hidden_size=32, num_layers=1, embed_size=8,
    visual={"backbone": "resnet10", "base_planes": 8, "groups": 4, "compression_flat_size": 64, "output_size": 32},
    augment={"enabled": False})


def fixed_rollout(policy: ILPolicy, T: int, N: int, seed: int) -> RolloutStorage:
    """A rollout of random observations, with actions sampled from `policy` and random rewards."""
    g = torch.Generator().manual_seed(seed)
    obs = {
        "rgb": torch.randint(0, 256, (T + 1, N, 16, 16, 3), generator=g, dtype=torch.uint8),
        "gps": torch.randn(T + 1, N, 2, generator=g),
        "compass": torch.rand(T + 1, N, 1, generator=g) * 6.28 - 3.14,
        "objectgoal": torch.randint(0, 6, (T + 1, N, 1), generator=g),
    }
    space = {k: (tuple(v.shape[2:]), v.dtype) for k, v in obs.items()}
    s = RolloutStorage(T, N, space, policy.num_recurrent_layers, policy.hidden_size)
    for k in obs:
        s.obs[k].copy_(obs[k])
    s.dones = torch.rand(T, N, generator=g) < 0.1
    s.episode_start[0] = True
    s.episode_start[1:] = s.dones
    with torch.no_grad():
        hidden = policy.initial_hidden(N)
        prev = torch.zeros(N, dtype=torch.long)
        for t in range(T + 1):
            s.hidden[t] = hidden
            s.prev_actions[t] = prev
            out = policy({k: v[t] for k, v in s.obs.items()}, prev, hidden, s.episode_start[t])
            s.values[t] = out.value
            if t < T:
                dist = torch.distributions.Categorical(logits=out.logits)
                a = torch.multinomial(dist.probs, 1, generator=g).view(-1)
                s.actions[t], s.logprobs[t] = a, dist.log_prob(a)
                prev, hidden = a + 1, out.hidden
    s.rewards = torch.randn(T, N, generator=g)
    return s


def test_gae_matches_hand_computation():
    r = torch.tensor([[1.0], [0.0], [2.0]])
    v = torch.tensor([[0.5], [0.2], [0.1], [0.7]])
    d = torch.tensor([[False], [True], [False]])
    g, lam = 0.9, 0.8
    adv, ret = compute_gae(r, v, d, g, lam)
    d2 = 2.0 + g * 0.7 - 0.1
    d1 = 0.0 - 0.2  # episode ends at step 1: no bootstrap
    d0 = 1.0 + g * 0.2 - 0.5
    expected = [d0 + g * lam * d1, d1, d2]
    assert torch.allclose(adv[:, 0], torch.tensor(expected))
    assert torch.allclose(ret, adv + v[:-1])


@pytest.mark.parametrize("N", [4, 1])  # env minibatches, and time-chunk minibatches
def test_ppo_update_improves_clipped_surrogate(N):
    torch.manual_seed(0)
    policy = ILPolicy(TINY_POLICY).eval()
    cfg = base_config("training.ppo", rollout_steps=16, envs_per_worker=N, lr=3e-3, max_grad_norm=1.0, entropy_coef=0.0)
    s = fixed_rollout(policy, 16, N, seed=1)
    s.compute_returns(cfg.gamma, cfg.gae_lambda)
    before = clipped_surrogate(policy, s, cfg)
    opt = torch.optim.Adam([{"params": list(policy.parameters()), "name": "all"}], lr=cfg.lr, eps=cfg.eps)
    stats = ppo_update(policy, opt, s, cfg, torch.Generator().manual_seed(0))
    after = clipped_surrogate(policy, s, cfg)
    assert abs(before) < 1e-4  # ratio 1 on normalised advantages
    assert after > before + 0.01, (before, after)
    for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "grad_norm"):
        assert math.isfinite(stats[k]), k


def test_frozen_group_does_not_move():
    torch.manual_seed(0)
    policy = ILPolicy(TINY_POLICY).eval()
    groups = prepare_policy(policy, seed=0)
    opt = torch.optim.Adam(groups, lr=1e-2)
    actor_before = [p.detach().clone() for p in groups[0]["params"]]
    critic_before = [p.detach().clone() for p in groups[1]["params"]]
    visual_before = [p.detach().clone() for p in policy.visual_encoder.parameters()]
    s = fixed_rollout(policy, 8, 2, seed=2)
    cfg = base_config("training.ppo", rollout_steps=8, envs_per_worker=2)
    s.compute_returns(cfg.gamma, cfg.gae_lambda)
    ppo_update(policy, opt, s, cfg, torch.Generator().manual_seed(0), frozen_groups=["actor"])
    assert all(torch.equal(a, p) for a, p in zip(actor_before, groups[0]["params"]))
    assert all(torch.equal(a, p) for a, p in zip(visual_before, policy.visual_encoder.parameters()))
    assert any(not torch.equal(a, p) for a, p in zip(critic_before, groups[1]["params"]))
    assert not opt.state.get(groups[0]["params"][0])  # no Adam moments for the frozen actor


def test_rl_ft_learning_rate_schedule():
    cfg = base_config("training.rl_ft", critic_lr=2.5e-4, actor_lr=1.5e-5, critic_warmup_updates=4,
                      actor_frozen_updates=50, actor_warmup_updates=10, linear_lr_decay=False)
    lr = [learning_rates(u, cfg) for u in range(70)]
    # critic warm-up: linear over the first 4 updates, then constant
    assert [round(x["critic"] / 2.5e-4, 6) for x in lr[:5]] == [0.25, 0.5, 0.75, 1.0, 1.0]
    assert all(x["critic"] == 2.5e-4 for x in lr[4:])
    # actor frozen (lr 0) for updates 0..49, then linear warm-up to 1.5e-5 over 10 updates
    assert all(x["actor"] == 0.0 for x in lr[:50])
    assert lr[50]["actor"] == pytest.approx(1.5e-6)
    assert lr[54]["actor"] == pytest.approx(7.5e-6)
    assert lr[59]["actor"] == pytest.approx(1.5e-5)
    assert all(x["actor"] == pytest.approx(1.5e-5) for x in lr[59:])
    assert np.all(np.diff([x["actor"] for x in lr]) >= 0)


def test_rl_ft_learning_rates_decay_to_zero_after_their_warm_ups():
    cfg = base_config("training.rl_ft", updates=30, critic_lr=2.5e-4, actor_lr=1.5e-5, critic_warmup_updates=0,
                      actor_frozen_updates=10, actor_warmup_updates=10)
    assert cfg.linear_lr_decay  # PIRLNav's default
    lr = [learning_rates(u, cfg) for u in range(30)]
    assert lr[0]["critic"] == pytest.approx(2.5e-4 * (1 - 1 / 30)) and lr[29]["critic"] == 0.0
    assert all(x["actor"] == 0.0 for x in lr[:10])
    assert lr[19]["actor"] == pytest.approx(1.5e-5)  # warm-up done ...
    assert lr[20]["actor"] == pytest.approx(1.5e-5 * 0.9) and lr[29]["actor"] == 0.0  # ... then decay
    assert np.all(np.diff([x["critic"] for x in lr]) < 0)


def test_a_failed_stop_pays_the_slack_it_skips():
    """Stopping at once must not beat walking: a failed stop is charged the skipped steps' slack."""
    r = ObjectNavReward(base_config("training.ppo.reward"), num_envs=1, max_steps=500)
    r.reset(0, {"distance_to_goal": 3.0})
    assert r(0, {"distance_to_goal": 3.0, "success": 0.0, "steps": 1}, stopped=True) == pytest.approx(-0.01 * 500)
    r.reset(0, {"distance_to_goal": 3.0})
    walked = sum(r(0, {"distance_to_goal": 3.0, "success": 0.0, "steps": t}) for t in range(1, 500))
    walked += r(0, {"distance_to_goal": 3.0, "success": 0.0, "steps": 500}, stopped=True)
    assert walked == pytest.approx(-0.01 * 500)  # every failure costs the same, whenever it ends
    r.reset(0, {"distance_to_goal": 0.05})
    assert r(0, {"distance_to_goal": 0.05, "success": 1.0, "steps": 3}, stopped=True) == pytest.approx(2.5 - 0.01)
    old = ObjectNavReward(base_config("training.ppo.reward", charge_skipped_slack=False), num_envs=1)
    old.reset(0, {"distance_to_goal": 3.0})
    assert old(0, {"distance_to_goal": 3.0, "success": 0.0, "steps": 1}, stopped=True) == pytest.approx(-0.01)


def test_rl_ft_config_defaults_follow_pirlnav():
    c = base_config("training.rl_ft")  # conf/training/rl_ft.yaml over ppo.yaml
    assert (c.clip, c.epochs, c.num_minibatches, c.value_coef, c.entropy_coef, c.max_grad_norm,
            c.rollout_steps, c.gamma, c.gae_lambda) == (0.2, 4, 2, 0.5, 0.01, 0.2, 64, 0.99, 0.95)
    assert c.reward.kind == "success" and c.actor_frozen_updates == 50
    with pytest.raises(ConfigKeyError, match="actor_lr_typo"):
        to_dataclass(RLFtConfig, {"actor_lr_typo": 1.0})
    with pytest.raises(ValueError, match="training.rl_ft.update_obs_norm=true"):
        base_config("training.rl_ft", update_obs_norm=True)


def test_habitat_reward_and_success_reward():
    r = ObjectNavReward(base_config("training.ppo.reward"), num_envs=1)
    r.reset(0, {"distance_to_goal": 3.0})
    assert r(0, {"distance_to_goal": 2.75, "success": 0.0}) == pytest.approx(0.25 - 0.01)
    assert r(0, {"distance_to_goal": 0.0, "success": 1.0}) == pytest.approx(2.75 + 2.5 - 0.01)
    sparse = ObjectNavReward(base_config("training.ppo.reward", kind="success"), num_envs=1)
    sparse.reset(0, {"distance_to_goal": 3.0})
    assert sparse(0, {"distance_to_goal": 2.0, "success": 0.0}) == 0.0
    assert sparse(0, {"distance_to_goal": 0.0, "success": 1.0}) == 2.5
