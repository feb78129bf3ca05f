"""NavLLM as an evaluation agent (the protocol of navllm.eval.agent).

Every step, for the envs that act: the frozen observation encoder turns the frames into query
features; the history source supplies the history (the frozen IL policy's GRU features and
its suggested distribution, or a window of the last 15 observations); the LLM answers,
decoded with the forced template; the agent takes the most likely action (ties:
navllm.models.answers.choose_action), or, with `sample=True`, draws it from the decoded
distribution with the episode's own generator (seeded by episode_seed(seed, episode id), as
ILAgent samples).

All of it runs batched over the acting envs, at shapes that depend on nothing but
FORWARD_BATCH and each env's own prompt: a forward over another number of rows, prompts padded
to the longest in the batch, or guess-and-verify decoding re-feeding from the row that is
furthest behind all round differently in the last bits (measured ~2e-7 in the LLM's logits),
and a greedy digit or a tie could then flip with num_envs. So the encoders run on
FORWARD_BATCH rows (the envs' rows, then copies of the first), and the LLM on
decoding.fixed_batches of FORWARD_BATCH rows (each prompt laid out by its own lengths, decoded
with fixed_shape=True). The collector is an ILAgent, exact per env by its fixed forward batch,
here FORWARD_BATCH rows too (ILAgent's own 8 would pad every 4-env call with 4 zero rows,
segmenter and ResNet included: ~15% of a step).
tests/test_eval.py checks that records do not change with num_envs or the other episodes.

Guess-and-verify decoding (navllm.models.decoding) is exact whatever it guesses first; a good
first guess saves forwards (one when it is right, ~3 when wrong). Each env's first guess comes
from its own episode: the collector's suggestion at the episode's first step and after a step
whose answer was the suggestion, else the env's previous answer (a model that does not copy
the suggestion tends to repeat itself). It is episode state, like the GRU's.
"""
from __future__ import annotations

import numpy as np
import torch

from navllm.models.answers import round_hundredths
from navllm.models.il_policy import ILAgent, ILPolicy
from navllm.models.navllm_model import NavLLM, ObsWindow
from navllm.sim.actions import NUM_ACTIONS
from navllm.sim.episodes import episode_seed


def _pad_rows(x, rows: int):
    """`x` (numpy or tensor) with copies of its first row appended up to `rows` rows (copies of a
    real row, not zeros: a row of zeros would be an all-padding prompt for the LLM)."""
    extra = rows - len(x)
    if extra == 0:
        return x
    if torch.is_tensor(x):
        return torch.cat([x, x[:1].expand(extra, *x.shape[1:])])
    x = np.asarray(x)
    return np.concatenate([x, np.repeat(x[:1], extra, axis=0)])


class NavLLMAgent:
    FORWARD_BATCH = 4  # evaluate acts for one worker's envs at a time: eval.num_envs=8 -> 4, no padding rows
    pipelined = True   # evaluate: compute one worker's envs while the other steps (navllm.eval.evaluate)

    def __init__(self, model: NavLLM, history_collector: ILPolicy | None = None, sample: bool = False,
                 seed: int = 0):
        if model.history == "collector" and history_collector is None:
            raise ValueError("model.history=collector needs the IL policy (the train_il stage's checkpoint)")
        self.model = model.eval()
        self.collector = ILAgent(history_collector) if model.history == "collector" else None
        if self.collector is not None:  # the collector acts for the same envs: same rows, no zero padding
            self.collector.FORWARD_BATCH = self.FORWARD_BATCH
        self.sample, self.seed = bool(sample), int(seed)

    def reset(self, num_envs: int) -> None:
        self.num_envs = num_envs
        if self.collector is not None:
            self.collector.reset(num_envs)
        self.window = ObsWindow(num_envs, self.model.window) if self.model.history == "consecutive_obs" else None
        self.generators: list[torch.Generator | None] = [None] * num_envs
        # per env, this episode's last decoded answer and the suggestion beside it (hundredths; -1: none yet)
        self.last_cents = np.full((num_envs, NUM_ACTIONS), -1, np.int64)
        self.last_suggested = np.full((num_envs, NUM_ACTIONS), -1, np.int64)

    def start_episode(self, env: int, episode) -> None:
        if self.collector is not None:
            self.collector.start_episode(env, episode)
        if self.window is not None:
            self.window.start(env)
        self.generators[env] = torch.Generator(device="cpu").manual_seed(episode_seed(self.seed, episode.episode_id))
        self.last_cents[env] = self.last_suggested[env] = -1
        # the model's PrefixCache is no episode state: it holds keys/values of fixed prompt text

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], envs) -> np.ndarray:
        envs = np.asarray(envs, dtype=np.int64).reshape(-1)
        if self.collector is not None:
            self.collector.act(obs, envs)  # advances the GRUs; we keep their features and suggestions
        B = self.FORWARD_BATCH
        actions, probs, failed = [], [], []
        for lo in range(0, len(envs), B):
            chunk, n = envs[lo:lo + B], len(envs[lo:lo + B])
            part = slice(lo, lo + n)
            features = self.model.obs_features(_pad_rows(np.asarray(obs["rgb"][part]), B)).float()
            batch = {"goal": _pad_rows(np.asarray(obs["objectgoal"][part]).reshape(-1), B), "obs_features": features}
            if self.collector is not None:
                batch["history_features"] = _pad_rows(torch.as_tensor(self.collector.last_features[part]), B)
                batch["suggested_probs"] = _pad_rows(self.collector.last_action_probs[part], B)
            if self.window is not None:
                window = self.window.push(chunk, features[:n], obs["gps"][part], obs["compass"][part])
                batch.update({k: _pad_rows(v, B) for k, v in window.items()})
            suggested = None if self.collector is None else \
                np.stack([round_hundredths(p) for p in self.collector.last_action_probs[part]])
            proposal = self._first_guess(chunk, suggested)
            out = self.model.act(batch, rows=B, proposal=_pad_rows(proposal, B))
            if out.cents is not None:
                self.last_cents[chunk] = out.cents[:n]
                if suggested is not None:
                    self.last_suggested[chunk] = suggested
            actions.append(self._choose(out.actions[:n], out.probs[:n], chunk))
            probs.append(out.probs[:n])
            failed.append(out.failed[:n])
        actions = np.concatenate(actions).astype(np.int64)
        if self.collector is not None:  # the collector must see the action actually taken
            self.collector.prev_actions[torch.as_tensor(envs)] = torch.as_tensor(actions).to(self.collector.device) + 1
        if self.window is not None:
            self.window.record(envs, actions)
        self.last_action_probs = np.concatenate(probs)
        self.last_parse_failures = np.concatenate(failed).astype(np.int64)
        # the eval's suggestion_follow_rate: the action taken is the collector's most likely one
        self.last_followed_suggestion = None if self.collector is None else \
            actions == np.asarray(self.collector.last_action_probs).argmax(axis=1)
        return actions

    def _first_guess(self, envs: np.ndarray, suggested: np.ndarray | None) -> np.ndarray:
        """(n, 6) hundredths for decoding to guess first (see the module docstring)."""
        last = self.last_cents[envs]
        if suggested is None:
            return np.where(last >= 0, last, 0)
        follow = (last < 0).any(1) | (last == self.last_suggested[envs]).all(1)
        return np.where(follow[:, None], suggested, last)

    def _choose(self, most_likely: np.ndarray, probs: np.ndarray, envs: np.ndarray) -> np.ndarray:
        """The most likely actions, or (sample=True) draws from `probs`, each env's from its own
        episode's generator."""
        if not self.sample:
            return most_likely
        p = torch.as_tensor(probs, dtype=torch.float64)
        return np.array([int(torch.multinomial(p[j], 1, generator=self.generators[env])[0])
                         for j, env in enumerate(envs)], dtype=np.int64)
