"""Simulator throughput: `python -m navllm.bench sim [--profile small] [--steps 1000]`.

Prints one JSON line:
- raw_render_per_s: bare pybullet getCameraImage calls (same home, resolution and poses as the env);
- env_steps_per_s: ObjectNavEnv via gymnasium.make, random non-stop actions, one process;
- vector_steps_per_s: make_vector_env(num_envs, num_processes): num_envs envs in num_processes
  processes, the caller's and its workers' (default 8 envs, as eval.num_envs, in 2 processes;
  env steps summed over envs).
The three are timed in alternating chunks of 100 steps so that background load hits them alike.
`--same-walk`: every vector env takes the single env's actions, so all render the same views
in equal time; the gap to the default (8 different walks) is what waiting for the process
with the costlier views costs, the gap to 2x what the pipes, shared memory and the VM cost.
The one env's rate swings with its one walk's views (240-400 steps/s from one 100-step chunk to
the next), so take the ratio over a few thousand steps or several seeds.
"""
from __future__ import annotations

import argparse
import json
import time

import gymnasium
import numpy as np

import navllm.sim
from navllm.sim.config import load_sim_config


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m navllm.bench sim", description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="small", help="sizes the image and homes (default small: 64x64)")
    ap.add_argument("--split", default="val")
    ap.add_argument("--steps", type=int, default=1000, help="timed steps per measurement")
    ap.add_argument("--num-envs", type=int, default=8, help="envs in the vector env (eval.num_envs is 8)")
    ap.add_argument("--num-processes", type=int, default=2, help="processes that step them (the caller and workers)")
    ap.add_argument("--spin-s", type=float, default=0.002, help="make_vector_env(spin_s=...)")
    ap.add_argument("--same-walk", action="store_true", help="every vector env takes the single env's actions")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg = load_sim_config(args.profile)
    rng = np.random.default_rng(args.seed)

    from navllm.sim.vector import make_vector_env

    env = gymnasium.make(navllm.sim.ENV_ID, split=args.split, sim_cfg=cfg, seed=args.seed)
    env.reset(seed=0)
    inner = env.unwrapped
    venv = make_vector_env(args.num_envs, num_processes=args.num_processes, spin_s=args.spin_s, split=args.split,
                           sim_cfg=cfg, seed=args.seed)
    # every env of the vector env starts the single env's episode (seeded reset: the same index),
    # so both time the same homes; the views differ only by the random actions (not at all
    # with --same-walk)
    venv.reset(seed=[0] * args.num_envs)

    def vector_actions(single: np.ndarray) -> np.ndarray:  # (n,) single-env actions -> (n, num_envs)
        if args.same_walk:
            return np.repeat(single[:, None], args.num_envs, axis=1)
        return rng.integers(1, 6, (len(single), args.num_envs))

    warmup = rng.integers(1, 6, 20)
    for a, va in zip(warmup, vector_actions(warmup)):
        env.step(int(a))
        venv.step(va)
    # Alternate chunks of the three measurements so that background load hits them alike.
    env_time = raw_time = vec_time = 0.0
    chunk, done = 100, 0
    while done < args.steps:
        n = min(chunk, args.steps - done)
        poses, single = [], rng.integers(1, 6, n)
        actions = vector_actions(single)
        t = time.perf_counter()
        for a in single:
            _, _, terminated, truncated, _ = env.step(int(a))
            poses.append(inner.pose)
            if terminated or truncated:
                env.reset()
        env_time += time.perf_counter() - t
        world = inner._world
        t = time.perf_counter()
        for pose in poses:
            world.raw_image(pose)
        raw_time += time.perf_counter() - t
        t = time.perf_counter()
        for a in actions:
            venv.step(a)
        vec_time += time.perf_counter() - t
        done += n
    env.close()
    venv.close()

    env_sps, raw_sps = args.steps / env_time, args.steps / raw_time
    vec_sps = args.steps * args.num_envs / vec_time
    h, w = (int(v) for v in cfg.image_size)
    print(json.dumps({
        "env_steps_per_s": round(env_sps, 1), "raw_render_per_s": round(raw_sps, 1),
        "vector_steps_per_s": round(vec_sps, 1), "env_over_raw": round(env_sps / raw_sps, 3),
        "vector_over_env": round(vec_sps / env_sps, 3), "num_envs": args.num_envs, "num_processes": args.num_processes,
        "same_walk": args.same_walk, "profile": args.profile, "image_size": [h, w], "steps": args.steps}))
    return 0
