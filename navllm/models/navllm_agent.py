"""NavLLM as an evaluation agent (the protocol of navllm.eval.agent).

Every step, for each environment: the frozen observation encoder turns the frame into query
features; the history source supplies the history (the frozen IL policy's GRU features and
its suggested distribution, or a window of the last 15 observations); the LLM answers,
decoded with the forced template; the agent takes the most likely action (ties:
navllm.models.answers.choose_action). Nothing is sampled.

The encoder and the LLM run one env at a time: batched over envs, an env's numbers would
depend on its neighbours (a forward over more rows, prompts left-padded to the longest in the
batch, guess-and-verify decoding re-feeding from the row that is furthest behind all round
differently in the last bits: measured ~2e-7 in the LLM's logits), and a greedy digit or a
tie could then flip with num_envs. The collector is an ILAgent, exact per env by its fixed
forward batch.
"""
from __future__ import annotations

import numpy as np
import torch

from navllm.models.il_policy import ILAgent, ILPolicy
from navllm.models.navllm_model import NavLLM, ObsWindow


class NavLLMAgent:
    def __init__(self, model: NavLLM, history_collector: ILPolicy | None = None):
        if model.history == "collector" and history_collector is None:
            raise ValueError("model.history=collector needs the IL policy (the train_il stage's checkpoint)")
        self.model = model.eval()
        self.collector = ILAgent(history_collector) if model.history == "collector" else None

    def reset(self, num_envs: int) -> None:
        self.num_envs = num_envs
        if self.collector is not None:
            self.collector.reset(num_envs)
        self.window = ObsWindow(num_envs, self.model.window) if self.model.history == "consecutive_obs" else None

    def start_episode(self, env: int, episode) -> None:
        if self.collector is not None:
            self.collector.start_episode(env, episode)
        if self.window is not None:
            self.window.start(env)
        # the model's PrefixCache is no episode state: it holds keys/values of fixed prompt text

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], envs) -> np.ndarray:
        envs = np.asarray(envs, dtype=np.int64).reshape(-1)
        if self.collector is not None:
            self.collector.act(obs, envs)  # advances the GRUs; we keep their features and suggestions
        actions, probs, failed = [], [], []
        for j, env in enumerate(envs):
            one = slice(j, j + 1)
            features = self.model.obs_features(obs["rgb"][one]).float()
            batch = {"goal": np.asarray(obs["objectgoal"][one]).reshape(-1), "obs_features": features}
            if self.collector is not None:
                batch["history_features"] = torch.as_tensor(self.collector.last_features[one])
                batch["suggested_probs"] = self.collector.last_action_probs[one]
            if self.window is not None:
                batch.update(self.window.push([env], features, obs["gps"][one], obs["compass"][one]))
            out = self.model.act(batch)
            actions.append(out.actions[0])
            probs.append(out.probs[0])
            failed.append(out.failed[0])
        actions = np.array(actions, dtype=np.int64)
        if self.collector is not None:  # the collector must see the action actually taken
            self.collector.prev_actions[torch.as_tensor(envs)] = torch.as_tensor(actions).to(self.collector.device) + 1
        if self.window is not None:
            self.window.record(envs, actions)
        self.last_action_probs = np.array(probs)
        self.last_parse_failures = np.array(failed, dtype=np.int64)
        return actions
