"""Run a demonstrator over episodes (no rendering) and measure what it produced."""

from __future__ import annotations

import math
import zlib
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from omegaconf import DictConfig, OmegaConf

from navllm.demos.demonstrators import SOURCES, ExplorerParams, Imperfection, Perturbation, make_policy
from navllm.demos.mapping import visible_cells
from navllm.demos.storage import Demo
from navllm.demos.world import SimDemoWorld
from navllm.processes import main_not_reimported, spawn_context
from navllm.sim import measures
from navllm.sim.actions import STOP
from navllm.sim.episodes import Episode
from navllm.sim.home import cached_home

_PARAM_KEYS = (
    "initial_spin_turns", "turn_threshold_deg", "waypoint_lookahead", "frontier_min_cells",
    "frontier_min_distance", "frontier_reached_distance", "frontier_choice",
    "promising_size_weight", "promising_heading_weight", "goal_margin", "stop_inside", "settle_steps",
    "replan_every", "recovery_spin_turns",
)


def _plain(cfg) -> dict:
    return OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)


def explorer_params(demos_cfg) -> ExplorerParams:
    """`ExplorerParams` from a `demos` config group (missing keys keep their defaults)."""
    cfg = _plain(demos_cfg)
    kwargs = {k: cfg[k] for k in _PARAM_KEYS if k in cfg}
    imp = dict(cfg.get("imperfection") or {})
    if "extra_look_around_turns" in imp:
        imp["extra_look_around_turns"] = tuple(int(v) for v in imp["extra_look_around_turns"])
    unknown = set(imp) - set(Imperfection.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown demos.imperfection keys {sorted(unknown)}; "
                         f"known: {sorted(Imperfection.__dataclass_fields__)}")
    pert = dict(cfg.get("perturbation") or {})
    unknown = set(pert) - set(Perturbation.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown demos.perturbation keys {sorted(unknown)}; "
                         f"known: {sorted(Perturbation.__dataclass_fields__)}")
    return ExplorerParams(**kwargs, imperfection=Imperfection(**imp),
                          perturbation=Perturbation(**pert))


def episode_rng(seed: int, episode: Episode) -> np.random.Generator:
    """The demonstrator's random stream for one episode: depends on (seed, episode) only, so a
    demo does not change with the worker that makes it or the other episodes in the run."""
    return np.random.default_rng(np.random.SeedSequence(
        [int(seed) & 0xFFFFFFFF, int(episode.scene_seed) & 0xFFFFFFFF,
         zlib.crc32(episode.episode_id.encode())]))


def perturbation_rng(seed: int, episode: Episode) -> np.random.Generator:
    """A stream separate from `episode_rng`, so turning perturbations on or off leaves the
    demonstrator's own random choices as they were."""
    return np.random.default_rng(np.random.SeedSequence(
        [int(seed) & 0xFFFFFFFF, int(episode.scene_seed) & 0xFFFFFFFF,
         zlib.crc32(episode.episode_id.encode()), 0x5EED]))


def demonstrate(episode: Episode, world: SimDemoWorld, source: str, params: ExplorerParams,
                seed: int) -> Demo:
    """One demonstration of `episode`: drives the agent kinematics until stop or max_steps."""
    if source not in SOURCES:
        raise ValueError(f"unknown demos.source {source!r}; expected one of {SOURCES}")
    goal = int(episode.goal_category)
    pose = np.array([*episode.start_position, episode.start_heading, 0.0], dtype=np.float64)
    start_seen = visible_cells(world.occupied, world.frame, pose[:2], pose[2], world.hfov,
                               world.depth_max)
    goal_visible_at_start = bool((start_seen & world.object_cells(goal)).any())
    policy = make_policy(source, world, goal, params, episode_rng(seed, episode))
    pert = params.perturbation
    prng = perturbation_rng(seed, episode) if pert.active else None
    pending: list[int] = []
    overshot = False  # the overshoot is drawn at the first stop only
    actions, masks, poses, train_mask = [], [], [pose], []
    path_length, collisions, perturbed_steps = 0.0, 0, 0
    for t in range(world.max_steps):
        mask = world.collision_mask(pose)
        if prng is not None and not pending and t >= pert.min_step:
            pending = pert.sample(prng, mask)
        action = None if pending else policy.act(pose, mask)
        if action == STOP and prng is not None and not overshot:
            overshot = True
            pending = pert.sample_overshoot(prng)  # walk on instead of stopping (then stop)
        if pending:  # a perturbation step: the demonstrator only looks, then recovers
            action = pending.pop(0)
            if hasattr(policy, "observe"):
                policy.observe(pose)
            perturbed_steps += 1
            train_mask.append(pert.train_on_perturbations)
        else:
            train_mask.append(True)
        actions.append(action)
        masks.append(mask)
        if action == STOP:
            poses.append(pose)
            break
        new_pose, collided = world.step(pose, action)
        collisions += int(collided)
        path_length += float(np.hypot(*(new_pose[:2] - pose[:2])))
        pose = new_pose
        poses.append(pose)
    # Metrics from the simulator's own definitions (navllm.sim.measures, as the env reports).
    d0 = float(episode.geodesic_start)
    d_final = world.distance_to_goal(pose[:2], goal)
    success = measures.success(actions[-1] == STOP, d_final, world.success_distance)
    spl = measures.spl(success, d0, path_length)
    soft_spl = measures.soft_spl(d0, d_final, path_length)
    return Demo(
        episode=episode, source=source, actions=np.array(actions, np.int8),
        collision_masks=np.array(masks, bool), poses=np.array(poses, np.float32),
        success=bool(success), spl=spl, goal_visible_at_start=goal_visible_at_start,
        train_mask=np.array(train_mask, bool),
        extra={"soft_spl": soft_spl, "path_length": path_length, "collisions": float(collisions),
               "perturbed_steps": float(perturbed_steps),
               "distance_to_goal": d_final if math.isfinite(d_final) else -1.0},
    )


def _demonstrate_scene(args) -> list[Demo]:
    episodes, sim_cfg, source, params, seed = args
    world = SimDemoWorld(cached_home(episodes[0].scene_seed, sim_cfg["home"]), sim_cfg)
    return [demonstrate(ep, world, source, params, seed) for ep in episodes]


def generate_demos(episodes: list[Episode], sim_cfg, demos_cfg, num_workers: int | None = None,
                   progress: bool = True) -> list[Demo]:
    """Demonstrations of `episodes` (in their order), successful or not (see `Demo.success`).

    ``demos_cfg`` is the `demos` config group (source, seed, imperfection ...); ``num_workers``
    defaults to ``demos_cfg.num_workers``. Work is split by home so each process builds a
    home's grid once.
    """
    dcfg = _plain(demos_cfg)
    source = dcfg.get("source")
    if source not in SOURCES:
        raise ValueError(f"unknown demos.source {source!r}; expected one of {SOURCES} "
                         "(conf/demos/<source>.yaml)")
    params = explorer_params(dcfg)
    seed = int(dcfg.get("seed", 0))
    workers = int(dcfg.get("num_workers", 1) if num_workers is None else num_workers)
    if workers < 1:
        raise ValueError(f"num_workers={workers}: need at least 1")
    scfg = _plain(sim_cfg)
    by_scene: dict[int, list[int]] = defaultdict(list)
    for i, ep in enumerate(episodes):
        by_scene[int(ep.scene_seed)].append(i)
    # Chunks of at most ~16 episodes keep the progress bar moving and the workers balanced.
    jobs = []
    for idx in by_scene.values():
        for k in range(0, len(idx), 16):
            jobs.append(idx[k:k + 16])
    from tqdm.auto import tqdm

    bar = tqdm(total=len(episodes), desc=f"demos ({source})", disable=not progress, unit="ep")
    results: list[Demo | None] = [None] * len(episodes)
    args = [([episodes[i] for i in job], scfg, source, params, seed) for job in jobs]
    if workers == 1:
        outputs = map(_demonstrate_scene, args)
        pool = None
    else:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=spawn_context())
        with main_not_reimported():  # map submits every job, so every worker starts here
            outputs = pool.map(_demonstrate_scene, args)
    try:
        for job, demos in zip(jobs, outputs):
            for i, demo in zip(job, demos):
                results[i] = demo
            bar.update(len(job))
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown()
    return results  # type: ignore[return-value]


def inflection_rate(demos: list[Demo]) -> float:
    """Fraction of steps whose action differs from the previous one (the first step of a demo
    counts as an inflection, as in PIRLNav's weighting with prev_action = start)."""
    changes = sum(int(1 + np.count_nonzero(d.actions[1:] != d.actions[:-1])) for d in demos)
    steps = sum(d.num_steps for d in demos)
    return changes / steps if steps else float("nan")


def summarize(demos: list[Demo]) -> dict[str, float]:
    """Success, SPL, length and history statistics of a list of demos."""
    if not demos:
        return {"num_demos": 0}
    ok = [d for d in demos if d.success]
    return {
        "num_demos": len(demos),
        "success": float(np.mean([d.success for d in demos])),
        "spl": float(np.mean([d.spl for d in demos])),
        "soft_spl": float(np.mean([d.extra.get("soft_spl", np.nan) for d in demos])),
        "mean_length": float(np.mean([d.num_steps for d in demos])),
        "mean_length_successful": float(np.mean([d.num_steps for d in ok])) if ok else float("nan"),
        "inflection_rate": inflection_rate(demos),
        "goal_out_of_view_at_start": float(np.mean([not d.goal_visible_at_start for d in demos])),
        "collisions_per_demo": float(np.mean([d.extra.get("collisions", 0.0) for d in demos])),
        "perturbed_step_fraction": float(sum(d.extra.get("perturbed_steps", 0.0) for d in demos)
                                         / max(1, sum(d.num_steps for d in demos))),
        "train_mask_fraction": float(sum(int(d.train_mask.sum()) for d in demos)
                                     / max(1, sum(d.num_steps for d in demos))),
    }


def demo_stats(demos: list[Demo]) -> dict[str, float]:
    """`summarize` under the name the pipeline's demos stage logs as metrics."""
    return summarize(demos)


def keep_successful(demos: list[Demo]) -> list[Demo]:
    return [d for d in demos if d.success]


def training_demos(demos: list[Demo], demos_cfg) -> list[Demo]:
    """The demos to train on: without the unsuccessful ones when ``demos.drop_failures`` is
    true (the default), else all of them (each still flagged by ``Demo.success``)."""
    drop = bool(_plain(demos_cfg).get("drop_failures", True))
    kept = keep_successful(demos) if drop else list(demos)
    if not kept:
        raise ValueError(f"none of the {len(demos)} demos succeeded; nothing to train on "
                         "(check the episodes and demos.source)")
    return kept

