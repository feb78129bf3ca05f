"""DistanceToGoal against a finer reference: `python -m navllm.bench geodesic [--profile small]`.

For every episode of a split (the world stage's d0 sampling, as `make_episodes` does it) prints
one JSON line with the relative error, median and max over the episodes, of d0 measured
- any-angle (what the metrics use: `NavGrid.distance_to_goal`, reach-5 stencil, 0.05 m), and
- 8-connected (the demonstrators' planning grid, what the metrics used before),
against an independent reference: the same home on a 0.025 m grid with the 32-direction stencil
(reach 3), so a different inflated free space and view-point set. Plus the seconds per
any-angle field (graph built once per home, then one Dijkstra per goal category).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from navllm.sim.config import load_sim_config
from navllm.sim.episodes import home_of, make_episodes
from navllm.sim.navgrid import NavGrid


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m navllm.bench geodesic", description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="small")
    ap.add_argument("--split", default="val")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    sim = load_sim_config(args.profile)
    episodes = make_episodes(args.split, sim, seed=args.seed)
    grids, references, field_s = {}, {}, []
    anyangle, eight = [], []
    for ep in episodes:
        home = home_of(ep, sim)
        if ep.scene_seed not in grids:
            grids[ep.scene_seed] = NavGrid(home, sim.cell_size, sim.agent_radius, sim.view_point_radius)
            references[ep.scene_seed] = NavGrid(home, sim.cell_size / 2, sim.agent_radius, sim.view_point_radius,
                                                geodesic_reach=3)
        grid, reference = grids[ep.scene_seed], references[ep.scene_seed]
        if ep.goal_category not in grid._anyangle_fields:
            t = time.perf_counter()
            grid.anyangle_to_goal(ep.goal_category)
            field_s.append(time.perf_counter() - t)
        ref = reference.distance(ep.start_position, ep.goal_category)
        anyangle.append(grid.distance(ep.start_position, ep.goal_category) / ref - 1)
        eight.append(grid.geodesic_to_goal(ep.goal_category)[grid.world_to_cell(*ep.start_position)] / ref - 1)

    def stats(errors):
        e = np.asarray(errors)
        return {"median": round(float(np.median(e)), 4), "max": round(float(np.abs(e).max()), 4),
                "median_abs": round(float(np.median(np.abs(e))), 4)}

    print(json.dumps({"profile": args.profile, "split": args.split, "episodes": len(episodes),
                      "anyangle_vs_reference": stats(anyangle), "8_connected_vs_reference": stats(eight),
                      "field_s_median": round(float(np.median(field_s)), 3),
                      "field_s_max": round(float(np.max(field_s)), 3)}))
    return 0
