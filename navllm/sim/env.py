"""ObjectNav as a gymnasium environment (registered as `navllm/ObjectNav-v0` by `import navllm.sim`).

    env = gymnasium.make("navllm/ObjectNav-v0", split="val", profile="tiny", seed=0)
    obs, info = env.reset()                                  # next episode in order (cycles)
    obs, info = env.reset(seed=3)                            # episode index 3 (mod count), then 4, ...
    obs, info = env.reset(options={"episode": episode})      # a given Episode
    obs, reward, terminated, truncated, info = env.step(action)

An episode terminates on stop (action 0) and is truncated after `sim.max_steps` steps. The reward
is the success (1.0 on a successful stop, else 0), as in PIRLNav's RL fine-tuning. The pybullet
client, homes and episode list are created lazily on the first reset, in the process that steps
the env (so building the env in a parent process, e.g. for AsyncVectorEnv's spaces, is cheap).
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from omegaconf import OmegaConf

from navllm.sim.actions import MOVE_FORWARD, NUM_ACTIONS, STOP, TURN_LEFT, TURN_RIGHT, check_action
from navllm.sim.agent import AgentKinematics, Pose
from navllm.sim.categories import NUM_CATEGORIES, OTHER
from navllm.sim.config import as_config, load_sim_config
from navllm.sim.episodes import Episode, home_of, make_episodes
from navllm.sim.grid import wrap_angle
from navllm.sim.measures import EpisodeMeasures
from navllm.sim.navgrid import NavGrid
from navllm.sim.world import shared_world


def observation_space(sim_cfg, semantic_sensor: bool = True) -> spaces.Dict:
    """The observation space; without `semantic_sensor` (evaluation) it has no `semantic` key."""
    h, w = (int(v) for v in sim_cfg["image_size"])
    sensors = {
        "rgb": spaces.Box(0, 255, (h, w, 3), np.uint8),
        "depth": spaces.Box(0.0, 1.0, (h, w, 1), np.float32),
        "semantic": spaces.Box(-1, OTHER, (h, w, 1), np.int8),
        "gps": spaces.Box(-np.inf, np.inf, (2,), np.float32),
        "compass": spaces.Box(-np.pi, np.pi, (1,), np.float32),
        "objectgoal": spaces.Box(0, NUM_CATEGORIES - 1, (1,), np.int64),
    }
    if not semantic_sensor:
        del sensors["semantic"]
    return spaces.Dict(sensors)


class ObjectNavEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, split: str = "val", profile: str = "small", seed: int = 0, sim_cfg=None,
                 episodes: list[Episode] | None = None, overrides=(), render_mode: str | None = None,
                 semantic_sensor: bool = True):
        """`semantic_sensor=False` (what evaluation builds, navllm.stages.env_factory) drops the
        ground-truth semantic image from the observations and never renders it: it may train
        models (the segmenter), never feed an agent being evaluated."""
        if sim_cfg is None:
            sim_cfg = load_sim_config(profile, overrides)
        elif overrides:
            sim_cfg = OmegaConf.merge(as_config(sim_cfg), OmegaConf.from_dotlist(list(overrides)))
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}: only None or 'rgb_array' are supported")
        self.sim_cfg = as_config(sim_cfg)
        self.split, self.episode_seed, self.render_mode = split, int(seed), render_mode
        self._episodes = list(episodes) if episodes is not None else None
        if self._episodes is not None and not self._episodes:
            raise ValueError("episodes=[] is empty: pass at least one Episode, or None to sample the split")
        self.semantic_sensor = bool(semantic_sensor)
        self.observation_space = observation_space(self.sim_cfg, self.semantic_sensor)
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self.max_steps = int(self.sim_cfg.max_steps)
        self.success_distance = float(self.sim_cfg.success_distance)
        self._world: World | None = None
        self._next_index = 0
        self.episode: Episode | None = None
        self.pose: Pose | None = None
        self._last_rgb = None

    @property
    def episodes(self) -> list[Episode]:
        if self._episodes is None:
            self._episodes = make_episodes(self.split, self.sim_cfg, self.episode_seed)
        return self._episodes

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        episode = options.get("episode")
        if episode is None and "episode_index" in options:
            episode = self.episodes[int(options["episode_index"]) % len(self.episodes)]
        if episode is None:
            if seed is not None:  # a seeded reset is reproducible: it restarts the order at index seed
                self._next_index = int(seed) % len(self.episodes)
            episode = self.episodes[self._next_index % len(self.episodes)]
            self._next_index += 1
        if not isinstance(episode, Episode):
            raise TypeError(f"options['episode'] must be a navllm.sim.episodes.Episode, got {type(episode).__name__}")
        self.episode = episode
        self.home = home_of(episode, self.sim_cfg)
        self.grid = NavGrid.from_config(self.home, self.sim_cfg)
        self.kinematics = AgentKinematics.from_config(self.home, self.sim_cfg)
        if self._world is None or self._world.home is not self.home:
            self._world = shared_world(self.home, self.sim_cfg)  # with this process's other envs in the home
        self._world.load(self.home)  # a no-op for a built scene; builds it anew in a forked child

        self.pose = Pose(float(episode.start_position[0]), float(episode.start_position[1]),
                         float(episode.start_heading), 0.0)
        self._start = self.pose
        self._cos0, self._sin0 = math.cos(self.pose.heading), math.sin(self.pose.heading)
        self._goal = np.array([episode.goal_category], np.int64)
        d0 = self.grid.distance_to_goal(self.pose.x, self.pose.y, episode.goal_category)
        self.measures = EpisodeMeasures(d0, self.pose.position, self.success_distance)
        self.steps, self._done = 0, False
        self._blocked = self.kinematics.forward_blocked(self.pose)
        mask = np.zeros(NUM_ACTIONS, bool)
        mask[MOVE_FORWARD] = self._blocked
        return self._observe(), self._info(False, mask)

    def step(self, action):
        if self.episode is None or self._done:
            raise RuntimeError("ObjectNavEnv.step called before reset() or after the episode ended; call reset()")
        action = check_action(action)
        mask = np.zeros(NUM_ACTIONS, bool)
        mask[MOVE_FORWARD] = self._blocked  # from the state before the step
        self.pose, collided = self.kinematics.step(self.pose, action, blocked=self._blocked)
        moved = action == MOVE_FORWARD and not collided
        distance = (self.grid.distance_to_goal(self.pose.x, self.pose.y, self.episode.goal_category)
                    if moved else self.measures.distance_to_goal)  # same position, same distance
        if moved or action in (TURN_LEFT, TURN_RIGHT):  # the forward step changed
            self._blocked = self.kinematics.forward_blocked(self.pose)
        terminated = action == STOP
        self.measures.update(self.pose.position, distance, collided, terminated)
        self.steps += 1
        truncated = not terminated and self.steps >= self.max_steps
        self._done = terminated or truncated
        reward = self.measures.success if terminated else 0.0
        return self._observe(), reward, terminated, truncated, self._info(collided, mask)

    def render(self):
        return self._last_rgb

    def close(self):
        self._world = None  # the World closes when no env of this process holds it

    # ------------------------------------------------------------------ helpers
    def _observe(self) -> dict:
        rgb, depth, semantic = self._world.render(self.pose, semantic=self.semantic_sensor)
        self._last_rgb = rgb
        dx, dy = self.pose.x - self._start.x, self.pose.y - self._start.y
        gps = np.array([dx * self._cos0 + dy * self._sin0, -dx * self._sin0 + dy * self._cos0], np.float32)
        compass = np.array([wrap_angle(self.pose.heading - self._start.heading)], np.float32)
        obs = {"rgb": rgb, "depth": depth, "gps": gps, "compass": compass, "objectgoal": self._goal.copy()}
        if self.semantic_sensor:
            obs["semantic"] = semantic
        return obs

    def _info(self, collided: bool, mask: np.ndarray) -> dict:
        m = self.measures
        next_mask = np.zeros(NUM_ACTIONS, bool)
        next_mask[MOVE_FORWARD] = self._blocked
        return {
            "distance_to_goal": m.distance_to_goal, "success": m.success, "spl": m.spl, "soft_spl": m.soft_spl,
            "collisions": m.collisions, "collided": bool(collided), "path_length": m.path_length,
            "position": np.array([self.pose.x, self.pose.y]), "heading": self.pose.heading, "tilt": self.pose.tilt,
            "collision_mask": mask,  # which actions would have collided from the state before this step
            "next_collision_mask": next_mask,  # ... from the state now (for the next action)
            "steps": self.steps, "episode_id": self.episode.episode_id, "scene_seed": self.episode.scene_seed,
            "goal_category": self.episode.goal_category, "geodesic_start": m.d0,
        }
