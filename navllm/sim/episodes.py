"""ObjectNav episodes: a home (by seed), a navigable start pose and a reachable goal category.

Homes of a split use seeds `splits.<split>.seed_offset + 0 .. scenes-1` (train and val offsets are
disjoint); `make_episodes(split, sim_cfg, seed)` is a pure function of its arguments. Episodes come
grouped by home (so an env keeps its scene between consecutive episodes), goals cycle through the
home's reachable categories, and most starts see no goal instance (no wall-free line of sight
within depth range), at least `episode_sampling.min_geodesic` from the goal, so memory matters.
"""
from __future__ import annotations

import hashlib
import json
import math
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from navllm.sim.home import Home, cached_home
from navllm.sim.navgrid import NavGrid

FORMAT = "navllm.episodes/1"


@dataclass(frozen=True)
class Episode:
    episode_id: str
    split: str
    scene_seed: int
    start_position: tuple[float, float]
    start_heading: float
    goal_category: int
    geodesic_start: float  # DistanceToGoal at the start (m)


def episode_seed(seed: int, episode_id: str) -> int:
    """A 63-bit seed for an agent's randomness in one episode (navllm.eval.agent), from (seed,
    episode id): the same in every process and run (Python's hash() of a string is salted)."""
    digest = hashlib.blake2b(f"{int(seed)}/{episode_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


def home_of(episode: Episode, sim_cfg) -> Home:
    return cached_home(episode.scene_seed, sim_cfg["home"])


def split_seeds(split: str, sim_cfg) -> list[int]:
    """Home seeds of a split."""
    splits = sim_cfg["splits"]
    if split not in splits:
        raise ValueError(f"unknown split {split!r}: sim.splits defines {list(splits.keys())}")
    s = splits[split]
    return [int(s["seed_offset"]) + i for i in range(int(s["scenes"]))]


def visible_from(grid: NavGrid, xy, objects, max_range: float) -> bool:
    """Could an agent at xy see any of `objects` by turning (a wall-free ray within range to the
    centre or a corner of its footprint)?"""
    for o in objects:
        x0, y0, x1, y1 = o.footprint
        sx, sy = 0.1 * (x1 - x0), 0.1 * (y1 - y0)
        for q in (o.center, (x0 + sx, y0 + sy), (x0 + sx, y1 - sy), (x1 - sx, y0 + sy), (x1 - sx, y1 - sy)):
            if math.dist(xy, q) <= max_range and grid.line_of_sight(xy, q):
                return True
    return False


def _scene_episodes(split, scene_seed, count, sim_cfg, seed, first_index) -> list[Episode]:
    home = cached_home(scene_seed, sim_cfg["home"])
    grid = NavGrid.from_config(home, sim_cfg)
    samp = sim_cfg["episode_sampling"]
    comp = grid.components()
    labels, sizes = np.unique(comp[comp >= 0], return_counts=True)
    main = comp == labels[np.argmax(sizes)]  # the house's connected free space
    goals = [c for c in home.categories() if np.isfinite(grid.geodesic_to_goal(c)[main]).any()]
    if not goals:
        raise RuntimeError(f"home seed {scene_seed} has no reachable goal category; change sim.home or the split seeds")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(scene_seed), zlib.crc32(split.encode())]))
    order = []
    while len(order) < count:  # balanced goal categories
        order += [int(c) for c in rng.permutation(goals)]
    episodes = []
    for k, goal in enumerate(order[:count]):
        field = grid.anyangle_to_goal(goal)  # what d0 measures (any angle)
        want_hidden = rng.random() < float(samp["out_of_view_fraction"])
        min_geo = float(samp["min_geodesic"])
        cand = np.argwhere(main & np.isfinite(field) & (field >= min_geo))
        if len(cand) == 0:  # small home: take the farther half of the reachable cells
            reach = main & np.isfinite(field)
            cand = np.argwhere(reach & (field >= np.median(field[reach])))
        picks = rng.choice(len(cand), size=min(int(samp["max_tries"]), len(cand)), replace=False)
        chosen = cand[picks[0]]
        if want_hidden:
            instances = home.instances(goal)
            for i in picks:
                if not visible_from(grid, grid.cell_to_world(*cand[i]), instances, float(sim_cfg["depth_max"])):
                    chosen = cand[i]
                    break
        x, y = grid.cell_to_world(*chosen)
        episodes.append(Episode(
            episode_id=f"{split}_{first_index + k:05d}", split=split, scene_seed=int(scene_seed),
            start_position=(x, y), start_heading=float(rng.uniform(-math.pi, math.pi)),
            goal_category=goal, geodesic_start=grid.distance_to_goal(x, y, goal)))
    return episodes


def home_episode_counts(split: str, sim_cfg, count: int | None = None) -> list[int]:
    """How many of `count` (default `sim.splits.<split>.episodes`) episodes each home of the split
    holds, in the order they come: spread evenly, the first homes one more."""
    homes = int(sim_cfg["splits"][split]["scenes"])
    count = int(sim_cfg["splits"][split]["episodes"]) if count is None else int(count)
    if count < 0 or homes < 1:
        raise ValueError(f"split {split!r}: need scenes >= 1 and episodes >= 0, got {homes} scenes, {count} episodes")
    return [count // homes + (i < count % homes) for i in range(homes)]


def make_episodes(split: str, sim_cfg, seed: int = 0, count: int | None = None) -> list[Episode]:
    """`count` (default `sim.splits.<split>.episodes`) episodes spread evenly over the split's homes."""
    episodes = []
    for scene_seed, n in zip(split_seeds(split, sim_cfg), home_episode_counts(split, sim_cfg, count)):
        episodes += _scene_episodes(split, scene_seed, n, sim_cfg, seed, len(episodes))
    return episodes


def save_episodes(path, episodes: list[Episode]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"format": FORMAT, "episodes": [asdict(e) for e in episodes]}, indent=1))


def load_episodes(path) -> list[Episode]:
    data = json.loads(Path(path).read_text())
    if data.get("format") != FORMAT:
        raise ValueError(f"{path}: format {data.get('format')!r} is not {FORMAT!r}; write it with save_episodes")
    return [Episode(**{**e, "start_position": tuple(e["start_position"])}) for e in data["episodes"]]
