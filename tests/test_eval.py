"""Evaluation: an episode's record depends only on (agent, episode, seed) -- not on
eval.num_envs, nor on which other episodes are evaluated.

Real pybullet episodes of the tiny profile (its 8 val episodes, cut short), real but untrained
agents (determinism needs no training): IL sampling its actions, a tiny NavLLM with the IL
policy as history collector (and one with a window of observations), SemExp. Each plays the 8 episodes with 1, 3 and 8 envs, and the
first 5 alone; all four runs must give identical records. The step limits keep the test short
(NavLLM: ~30 ms per env step); IL's sampled STOPs end episodes at different steps, so envs
finish their queues at different times.
"""
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from transformers.utils import logging

from navllm.config import load_config
from navllm.eval.agent import RandomAgent
from navllm.eval.evaluate import evaluate
from navllm.models.il_policy import ILAgent, ILPolicy
from navllm.models.segmenter import Segmenter
from navllm.sim.episodes import Episode, episode_seed, make_episodes

logging.disable_progress_bar()
logging.set_verbosity_error()
TINY_LLM = {"name": "tiny", "seed": 0, "vocab_size": 400, "hidden_size": 64, "intermediate_size": 128,
            "num_layers": 2, "num_heads": 4, "corpus_size": 100, "pretrain": {"steps": 0}}
SMALL_QFORMER = {"hidden_size": 16, "num_layers": 1, "num_heads": 2, "intermediate_size": 32}


@pytest.fixture(scope="module")
def cfg():
    torch.set_num_threads(1)
    return load_config(["+variant=il", "profile=tiny"])


@pytest.fixture(scope="module")
def episodes(cfg):
    return make_episodes("val", cfg.sim, seed=0)


@pytest.fixture(scope="module")
def policy(cfg):
    """The tiny profile's IL policy, untrained; STOP made unlikely so that most episodes run
    to the step limit and a few stop on a sample."""
    policy_cfg = OmegaConf.to_container(cfg.policy, resolve=True)
    policy_cfg["image_size"] = list(cfg.sim.image_size)
    torch.manual_seed(0)
    policy = ILPolicy(policy_cfg, Segmenter(OmegaConf.to_container(cfg.segmenter, resolve=True))).eval()
    with torch.no_grad():
        policy.actor.bias[0] = -2.0
    return policy


def make_il(cfg, policy, tmp_path_factory):
    return ILAgent(policy, deterministic=False, seed=3)


def make_navllm(cfg, policy, tmp_path_factory, model_cfg=None):
    from navllm.models.llm import build_tiny_llm, load_llm
    from navllm.models.navllm_agent import NavLLMAgent
    from navllm.models.navllm_model import NavLLM
    from navllm.models.obs_encoder import build_sim_encoder

    llm, tok = load_llm({**TINY_LLM, "path": str(build_tiny_llm(tmp_path_factory.mktemp("llm"), TINY_LLM, log=None))})
    small = {"hidden_size": 32, "intermediate_size": 64, "num_layers": 1, "num_heads": 2}
    encoder = build_sim_encoder({"image_size": 32, "patch_size": 8, "vision": small, "qformer": small})
    model_cfg = model_cfg or {"history": "collector"}  # the full variant
    model = NavLLM({**model_cfg, "history_qformer": SMALL_QFORMER}, llm, tok, obs_encoder=encoder,
                   history_dim=policy.hidden_size)
    return NavLLMAgent(model, policy)


def make_navllm_window(cfg, policy, tmp_path_factory):
    """The consecutive_obs variant: each env's window of its last 15 observations."""
    return make_navllm(cfg, policy, tmp_path_factory, {"history": "consecutive_obs", "output": "action"})


def make_semexp(cfg, policy, tmp_path_factory):
    from navllm.models.semexp import SemExpAgent

    from navllm.models.semexp_goal import GoalNet, GoalNetConfig, LearnedGoalPolicy

    torch.manual_seed(0)  # an untrained global policy and segmenter: what matters here is that it is per-episode pure
    net_cfg = GoalNetConfig(**cfg.semexp.goal_net)
    return SemExpAgent(OmegaConf.to_container(cfg.semexp, resolve=True),
                       OmegaConf.to_container(cfg.sim, resolve=True),
                       Segmenter(OmegaConf.to_container(cfg.segmenter, resolve=True)),
                       goal_policy=LearnedGoalPolicy(GoalNet(net_cfg), net_cfg))


@pytest.mark.parametrize("make_agent,max_steps",
                         [(make_il, 40), (make_navllm, 12), (make_navllm_window, 8), (make_semexp, 24)],
                         ids=["il_sampled", "navllm", "navllm_window", "semexp"])
def test_records_do_not_depend_on_num_envs_or_the_other_episodes(cfg, episodes, policy, make_agent, max_steps,
                                                                  tmp_path_factory):
    from navllm.stages import env_factory

    cfg = OmegaConf.merge(cfg, {"eval": {"max_steps": max_steps}})
    agent = make_agent(cfg, policy, tmp_path_factory)  # one agent for every run: reset() must forget
    runs = {n: evaluate(agent, episodes, env_factory(cfg, "val"), num_envs=n, progress=False) for n in (8, 3, 1)}
    assert [r["episode_id"] for r in runs[1]] == [e.episode_id for e in episodes]
    for n in (3, 8):
        for one, other in zip(runs[1], runs[n]):
            assert one == other, f"episode {one['episode_id']}: num_envs=1 and num_envs={n} differ"
    alone = evaluate(agent, episodes[:5], env_factory(cfg, "val"), num_envs=8, progress=False)  # 5 envs
    assert alone == runs[1][:5]
    if make_agent is make_il:
        steps = [r["steps"] for r in runs[1]]
        assert max(steps) == max_steps and len(set(steps)) > 3, steps
    # NavLLM with a collector counts the steps that took the collector's most likely action
    followed = [r["followed_suggestion"] for r in runs[1]]
    if make_agent is make_navllm:
        assert all(0 <= f <= r["steps"] for f, r in zip(followed, runs[1])), followed
    else:
        assert followed == [None] * len(followed)


def test_suggestion_follow_rate_counts_steps_and_is_absent_without_a_collector():
    from navllm.eval.evaluate import summarize

    base = {"success": 1.0, "spl": 0.5, "soft_spl": 0.5, "distance_to_goal": 0.2, "collisions": 0,
            "parse_failures": 0, "goal_category": "bed"}
    records = [{**base, "steps": 10, "followed_suggestion": 9}, {**base, "steps": 30, "followed_suggestion": 3}]
    assert summarize(records)["suggestion_follow_rate"] == pytest.approx(12 / 40)
    assert "suggestion_follow_rate" not in summarize([{**r, "followed_suggestion": None} for r in records])
    # an episodes.csv written before the column existed, or by an agent without a collector (NaN)
    assert "suggestion_follow_rate" not in summarize([{k: v for k, v in r.items() if k != "followed_suggestion"}
                                                      for r in records])
    assert "suggestion_follow_rate" not in summarize([{**r, "followed_suggestion": float("nan")} for r in records])


@pytest.mark.parametrize("make_agent", [make_il, make_navllm, make_navllm_window, make_semexp],
                         ids=["il_rl_rl_ft", "navllm", "navllm_window", "semexp"])
def test_no_method_can_read_the_semantic_sensor_at_evaluation(cfg, episodes, policy, make_agent, monkeypatch,
                                                              tmp_path_factory):
    """Every agent kind (IL, RL and RL_Ft are ILAgents) plays on the eval env factory's envs,
    whose observations have no `semantic` key and whose simulator raises if asked for it."""
    from navllm.sim.world import World
    from navllm.stages import env_factory

    render = World.render

    def no_semantics(self, pose, semantic=True):
        if semantic:
            raise AssertionError("an evaluation env asked the simulator for the semantic image")
        return render(self, pose, semantic=False)

    monkeypatch.setattr(World, "render", no_semantics)  # num_envs=1: the env steps in this process
    cfg = OmegaConf.merge(cfg, {"eval": {"max_steps": 6}})
    env = env_factory(cfg, "val")(episodes=episodes[:1])
    assert "semantic" not in env.observation_space.spaces
    obs, _ = env.reset()
    assert "semantic" not in obs and "semantic" not in env.step(1)[0]
    env.close()
    agent = make_agent(cfg, policy, tmp_path_factory)
    records = evaluate(agent, episodes[:2], env_factory(cfg, "val"), num_envs=1, progress=False)
    assert [r["steps"] for r in records] and all(0 < r["steps"] <= 6 for r in records)


def test_fixed_forward_batch_makes_a_row_independent_of_its_company(policy):
    """ILAgent's forward for one env gives the same bits alone, among 8, or among 10 (two chunks)."""
    g = np.random.default_rng(0)
    obs = {"rgb": g.integers(0, 256, (10, 32, 32, 3), dtype=np.uint8),
           "gps": g.standard_normal((10, 2)).astype(np.float32),
           "compass": g.standard_normal((10, 1)).astype(np.float32), "objectgoal": g.integers(0, 6, (10, 1)),
           "semantic": g.integers(-1, 7, (10, 32, 32, 1)).astype(np.int8),
           "depth": g.random((10, 32, 32, 1)).astype(np.float32)}
    features = {}
    for envs in (np.arange(10), np.arange(8), np.array([7]), np.array([9, 7, 2])):
        agent = ILAgent(policy)
        agent.reset(10)
        for env in envs:
            agent.start_episode(env, Episode(f"e{env}", "val", 0, (0.0, 0.0), 0.0, 0, 1.0))
        for _ in range(2):  # the second step runs on the GRU state of the first
            agent.act({k: v[envs] for k, v in obs.items()}, envs)
        features[tuple(envs)] = dict(zip(envs.tolist(), agent.last_features))
    for company, rows in features.items():
        assert np.array_equal(rows[7], features[(7,)][7]), company
    assert np.array_equal(features[tuple(range(10))][2], features[(9, 7, 2)][2])


@pytest.mark.parametrize("profile", ["tiny", "small"])
def test_ilagents_channels_last_weights_give_the_policys_own_bits(profile):
    """ILAgent keeps the ResNet's weights channels-last (the frames' own layout): its logits and
    features are those of the channels-first policy it was given, bit for bit, at 4 and 8 rows."""
    cfg = load_config(["+variant=il", f"profile={profile}"])
    policy_cfg = OmegaConf.to_container(cfg.policy, resolve=True)
    policy_cfg["image_size"] = list(cfg.sim.image_size)
    torch.manual_seed(0)
    policy = ILPolicy(policy_cfg, Segmenter(OmegaConf.to_container(cfg.segmenter, resolve=True))).eval()
    g = np.random.default_rng(0)
    h, w = cfg.sim.image_size
    for rows in (4, 8):
        obs = {"rgb": torch.as_tensor(g.integers(0, 256, (rows, h, w, 3), dtype=np.uint8)),
               "gps": torch.randn(rows, 2), "compass": torch.randn(rows, 1),
               "objectgoal": torch.as_tensor(g.integers(0, 6, (rows, 1))), "depth": torch.rand(rows, h, w, 1)}
        args = (obs, torch.zeros(rows, dtype=torch.long), policy.initial_hidden(rows), torch.ones(rows, dtype=torch.bool))
        policy.visual_encoder.to(memory_format=torch.contiguous_format)
        with torch.inference_mode():
            before = policy(*args)
            ILAgent(policy)
            assert policy.visual_encoder.backbone.stem[0].weight.is_contiguous(memory_format=torch.channels_last)
            after = policy(*args)
        assert torch.equal(before.logits, after.logits) and torch.equal(before.features, after.features), rows


def random_obs(g: np.random.Generator, n: int) -> dict:
    """A batch of `n` random 32x32 observations, every sensor."""
    return {"rgb": g.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
            "gps": g.standard_normal((n, 2)).astype(np.float32),
            "compass": g.standard_normal((n, 1)).astype(np.float32), "objectgoal": g.integers(0, 6, (n, 1)),
            "semantic": g.integers(-1, 7, (n, 32, 32, 1)).astype(np.int8),
            "depth": g.random((n, 32, 32, 1)).astype(np.float32)}


def test_navllm_batched_and_sampled_actions_do_not_depend_on_the_company(cfg, policy, tmp_path_factory):
    """NavLLMAgent batches envs (fixed shapes): an env's probabilities and, with sample=True, its
    draws (from its episode's generator) are the same alone, among 3, or among 10 (three chunks);
    the draws follow the decoded distribution, and another seed draws otherwise."""
    from navllm.models.navllm_agent import NavLLMAgent

    model = make_navllm(cfg, policy, tmp_path_factory).model
    obs = random_obs(np.random.default_rng(1), 10)
    runs = {}
    for seed, envs in ((5, np.arange(10)), (5, np.array([7])), (5, np.array([9, 7, 2])), (6, np.arange(10))):
        agent = NavLLMAgent(model, policy, sample=True, seed=seed)
        agent.reset(10)
        for env in envs:
            agent.start_episode(env, Episode(f"e{env}", "val", 0, (0.0, 0.0), 0.0, 0, 1.0))
        steps = []
        for _ in range(3):
            actions = agent.act({k: v[envs] for k, v in obs.items()}, envs)
            assert (agent.last_action_probs[np.arange(len(envs)), actions] > 0).all()
            steps.append({int(e): (int(a), p.tolist()) for e, a, p in zip(envs, actions, agent.last_action_probs)})
        runs[(seed, tuple(envs))] = steps
    everyone = runs[(5, tuple(range(10)))]
    for (seed, envs), steps in runs.items():
        if seed == 5:
            for env in envs:
                assert [s[env] for s in steps] == [s[env] for s in everyone], (envs, env)
    assert [s[e][0] for s in everyone for e in range(10)] != [s[e][0] for s in runs[(6, tuple(range(10)))]
                                                              for e in range(10)]


def test_episode_seed_is_stable_and_separates_episodes():
    # a literal: Python's hash() of a string would change from one process to the next
    assert episode_seed(0, "val_00000") == episode_seed(0, "val_00000") == 8434260739389989991
    assert len({episode_seed(s, e) for s in (0, 1) for e in ("val_00000", "val_00001")}) == 4
    agent = RandomAgent(seed=0)
    agent.reset(2)
    ep = Episode("val_00000", "val", 0, (0.0, 0.0), 0.0, 0, 1.0)
    agent.start_episode(1, ep)
    first = [int(agent.act({}, np.array([1]))[0]) for _ in range(20)]
    agent.start_episode(0, ep)  # the same episode in another slot draws the same actions
    assert [int(agent.act({}, np.array([0]))[0]) for _ in range(20)] == first


def test_navllm_first_guess_is_episode_state_and_leaves_the_answers_alone(cfg, policy, tmp_path_factory,
                                                                          monkeypatch):
    """Decoding guesses each env's previous answer of its episode, or the suggestion (at the
    episode's first step and after an answer that was the suggestion): the answers are those of
    guessing the suggestion every step, and a new episode forgets the last one's answers."""
    from navllm.models.navllm_agent import NavLLMAgent

    model = make_navllm(cfg, policy, tmp_path_factory).model
    obs = random_obs(np.random.default_rng(2), 4)
    envs = np.arange(4)

    def play(agent):
        agent.reset(4)
        for env in envs:
            agent.start_episode(env, Episode(f"e{env}", "val", 0, (0.0, 0.0), 0.0, 0, 1.0))
        return [(agent.act(obs, envs).tolist(), agent.last_action_probs.tolist()) for _ in range(3)]

    agent = NavLLMAgent(model, policy)
    got = play(agent)
    suggestion_only = NavLLMAgent(model, policy)
    monkeypatch.setattr(suggestion_only, "_first_guess", lambda envs, suggested: suggested)
    assert got == play(suggestion_only)

    suggested = np.array([[10, 20, 30, 40, 0, 0]] * 4)
    agent.last_cents[:] = [[0, 0, 0, 0, 1, 1]] * 4
    agent.last_suggested[:] = suggested
    agent.last_suggested[1] = agent.last_cents[1]           # env 1's last answer was its suggestion
    agent.start_episode(2, Episode("e9", "val", 0, (0.0, 0.0), 0.0, 0, 1.0))  # env 2 starts afresh
    guess = agent._first_guess(envs, suggested)
    assert guess.tolist() == [[0, 0, 0, 0, 1, 1], suggested[1].tolist(), suggested[2].tolist(), [0, 0, 0, 0, 1, 1]]
