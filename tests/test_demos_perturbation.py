"""DART-style perturbations of the human_like demonstrator: collisions followed by recovery,
the per-step train mask, its storage and replay, and the masked BC loss."""

from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from navllm.demos import explorer_params, generate_demos, load_demos, replay, save_demos, summarize
from navllm.sim.actions import MOVE_FORWARD, STOP
from navllm.sim.config import load_sim_config
from navllm.sim.episodes import make_episodes
from navllm.training.il import weighted_bc_loss

CONF = Path(__file__).resolve().parents[1] / "conf" / "demos"


def cfg(**perturbation):
    base = OmegaConf.load(CONF / "human_like.yaml")
    return OmegaConf.merge(base, {"perturbation": perturbation})


@pytest.fixture(scope="module")
def sim_cfg():
    return load_sim_config("tiny")


@pytest.fixture(scope="module")
def perturbed(sim_cfg):
    eps = make_episodes("train", sim_cfg)[:16]
    # without the demonstrator's own presses (tested below), so that every bump is a perturbation's
    c = OmegaConf.merge(cfg(prob=0.1, bump_prob=0.5), {"imperfection": {"press_blocked_prob": 0.0}})
    return generate_demos(eps, sim_cfg, c, progress=False)


def test_perturbed_demos_collide_recover_and_succeed(perturbed):
    stats = summarize(perturbed)
    assert stats["success"] >= 0.9, stats
    assert stats["collisions_per_demo"] > 0.5, stats
    assert 0.02 < 1 - stats["train_mask_fraction"] < 0.5, stats
    recoveries = 0
    for d in perturbed:
        blocked = d.collision_masks[np.arange(d.num_steps), d.actions.astype(int)]
        bumps = (d.actions == MOVE_FORWARD) & blocked
        assert not d.train_mask[bumps].any()  # a bump is never a BC target by default
        # The demonstrator's own action after a bump (the recovery) is a target and not a bump.
        for t in np.flatnonzero(bumps):
            nxt = t + 1 + np.flatnonzero(d.train_mask[t + 1:])[:1]
            if nxt.size:
                recoveries += 1
                assert not (d.actions[nxt[0]] == MOVE_FORWARD and blocked[nxt[0]])
        assert d.train_mask[-1] and d.actions[-1] == STOP or not d.success


def test_perturbation_off_leaves_demos_unchanged(sim_cfg):
    eps = make_episodes("train", sim_cfg)[:4]
    base = OmegaConf.load(CONF / "human_like.yaml")
    del base["perturbation"]  # the demonstrator as it was before perturbations existed
    plain = generate_demos(eps, sim_cfg, base, progress=False)
    zero = generate_demos(eps, sim_cfg, cfg(prob=0.0, bump_prob=0.0, overshoot_prob=0.0), progress=False)
    on = generate_demos(eps, sim_cfg, cfg(prob=0.2), progress=False)
    assert any(not d.train_mask.all() for d in on)
    for a, b in zip(plain, zero):
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.train_mask.all()


def test_train_mask_round_trip_and_replay(tmp_path, sim_cfg, perturbed):
    demos = perturbed[:3]
    loaded = load_demos(save_demos(tmp_path / "d.npz", demos))
    for a, b in zip(demos, loaded):
        np.testing.assert_array_equal(a.train_mask, b.train_mask)
    for demo, item in zip(demos, replay(loaded, sim_cfg, progress=False)):  # collisions replay
        np.testing.assert_array_equal(item["train_mask"], demo.train_mask.astype(np.float32))


def test_overshoot_walks_past_the_stop_then_stops_as_a_target(sim_cfg):
    eps = make_episodes("train", sim_cfg)[:8]
    plain = generate_demos(eps, sim_cfg, cfg(prob=0.0, bump_prob=0.0, overshoot_prob=0.0), progress=False)
    over = generate_demos(eps, sim_cfg, cfg(prob=0.0, bump_prob=0.0, overshoot_prob=1.0, max_overshoot=2),
                          progress=False)
    for a, b in zip(plain, over):
        assert a.success and b.success
        extra = b.num_steps - a.num_steps  # the same demo, 1-2 forward steps longer before the stop
        assert 1 <= extra <= 2, (a.actions, b.actions)
        np.testing.assert_array_equal(a.actions[:-1], b.actions[:a.num_steps - 1])
        assert (b.actions[a.num_steps - 1:-1] == MOVE_FORWARD).all()
        assert not b.train_mask[a.num_steps - 1:-1].any()  # the walk-on is not a BC target ...
        assert b.actions[-1] == STOP and b.train_mask[-1]   # ... the stop after it is
    # the walk-on ends nearer the goal (or pressed against it) than the demonstrator's own stop
    assert np.mean([b.extra["distance_to_goal"] <= a.extra["distance_to_goal"] for a, b in zip(plain, over)]) == 1.0


def test_keep_perturbations_as_targets(sim_cfg):
    eps = make_episodes("train", sim_cfg)[:4]
    demos = generate_demos(eps, sim_cfg, cfg(prob=0.2, train_on_perturbations=True), progress=False)
    assert all(d.train_mask.all() for d in demos)


def test_bad_perturbation_config():
    with pytest.raises(ValueError, match="probability"):
        explorer_params(cfg(prob=1.5))
    with pytest.raises(ValueError, match="unknown demos.perturbation"):
        explorer_params(cfg(nonsense=1))


def test_masked_steps_do_not_count_in_the_loss():
    logits = torch.randn(4, 2, 6)
    actions = torch.randint(0, 6, (4, 2))
    w = torch.ones(4, 2)
    w[1, 0] = 0.0
    garbage = logits.clone()
    garbage[1, 0] = torch.tensor([50.0, -50, -50, -50, -50, -50])
    assert torch.allclose(weighted_bc_loss(logits, actions, w), weighted_bc_loss(garbage, actions, w))


def test_pressed_forwards_into_obstacles_stay_training_targets(sim_cfg):
    """demos.imperfection.press_blocked_prob: the demonstrator's own bumps are targets (not masked
    like a perturbation), and with the rate at 0 every demo is what it was without the key."""
    eps = make_episodes("train", sim_cfg)[:6]
    no_pert = {"prob": 0.0, "bump_prob": 0.0, "overshoot_prob": 0.0}

    def demos(press):
        c = OmegaConf.merge(cfg(**no_pert), {"imperfection": {"press_blocked_prob": press}})
        return generate_demos(eps, sim_cfg, c, progress=False)

    pressing, still = demos(0.5), demos(0.0)
    pressed = sum(int(((d.actions == MOVE_FORWARD) & d.collision_masks[:, MOVE_FORWARD] & d.train_mask).sum())
                  for d in pressing)
    assert pressed > 0 and all(d.train_mask.all() for d in pressing)  # no perturbation: every step trains
    assert summarize(pressing)["collisions_per_demo"] > summarize(still)["collisions_per_demo"]
    base = OmegaConf.load(CONF / "human_like.yaml")
    del base.imperfection["press_blocked_prob"]
    unset = generate_demos(eps, sim_cfg, OmegaConf.merge(base, {"perturbation": no_pert}), progress=False)
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(still, unset))
    assert all(not (d.actions == MOVE_FORWARD)[d.collision_masks[:, MOVE_FORWARD]].any() for d in still)
