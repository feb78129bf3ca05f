"""The one protocol every evaluated method implements (see docs/ARCHITECTURE.md).

    agent.reset(num_envs)               # before a run: env slots 0 .. num_envs-1
    agent.start_episode(env, episode)   # slot `env` begins `episode` (a navllm.sim.episodes.Episode)
    actions = agent.act(obs, envs)      # one action per slot in `envs`; obs[key][j] is slot envs[j]'s

An episode's actions must depend only on the agent (its weights, its seed) and the episode:
not on which slot plays it, what the other slots play, or how many slots there are. Then
`eval.num_envs` and `eval.episodes` never change an episode's record. So:
- `start_episode` clears everything the slot remembers (recurrent state, previous action,
  map, observation window) and, in an agent that samples, gives the slot a fresh generator
  seeded by `episode_seed(seed, episode.episode_id)` (navllm.sim.episodes);
- a network's output for one env must not depend on the batch around it: a forward over a
  different number of rows can round differently in the last bits (see ILAgent, NavLLMAgent).
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from navllm.sim.actions import NUM_ACTIONS
from navllm.sim.episodes import Episode, episode_seed


class Agent(Protocol):
    def reset(self, num_envs: int) -> None:
        """Forget everything; env slots 0 .. num_envs-1 are used from now on."""

    def start_episode(self, env: int, episode: Episode) -> None:
        """Slot `env` begins `episode`: clear its memory, seed its randomness from the episode."""

    def act(self, obs: dict[str, np.ndarray], envs: np.ndarray) -> np.ndarray:
        """One int64 action per slot in `envs` (rows of `obs` in the same order)."""


class RandomAgent:
    """Uniformly random actions: the floor every learned policy must beat."""

    def __init__(self, seed: int = 0):
        self.seed = seed

    def reset(self, num_envs: int) -> None:
        self.rngs: list[np.random.Generator | None] = [None] * num_envs

    def start_episode(self, env: int, episode: Episode) -> None:
        self.rngs[env] = np.random.default_rng(episode_seed(self.seed, episode.episode_id))

    def act(self, obs: dict[str, np.ndarray], envs: np.ndarray) -> np.ndarray:
        self.last_action_probs = np.full((len(envs), NUM_ACTIONS), 1.0 / NUM_ACTIONS)
        return np.array([self.rngs[i].integers(0, NUM_ACTIONS) for i in envs], dtype=np.int64)
