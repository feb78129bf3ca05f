"""`SimDemoWorld`: the simulator as the demonstrators see it, without rendering.

Wraps a `Home`, its `NavGrid` and the agent kinematics of `navllm.sim.agent`, so a demo moves
exactly as the environment would move the agent (same collision test, same step sizes).
Poses are float arrays (x, y, heading, tilt).
"""

from __future__ import annotations

import math

import numpy as np

from navllm.demos.mapping import GridFrame
from navllm.sim.agent import AgentKinematics, Pose
from navllm.sim.home import Home
from navllm.sim.navgrid import NavGrid


def _pose(p: np.ndarray) -> Pose:
    return Pose(float(p[0]), float(p[1]), float(p[2]), float(p[3]))


def _array(p: Pose) -> np.ndarray:
    return np.array([p.x, p.y, p.heading, p.tilt], dtype=np.float64)


class SimDemoWorld:
    """One home's geometry and kinematics for the demonstrators (see `DemoWorld`)."""

    def __init__(self, home: Home, sim_cfg):
        self.home = home
        self.grid = NavGrid.from_config(home, sim_cfg)
        self.kinematics = AgentKinematics.from_config(home, sim_cfg)
        g = self.grid
        self.frame = GridFrame((g.x0, g.y0), g.cell_size, g.shape, row_axis=1)  # [iy, ix]
        self.occupied = g.occupied
        self.navigable = g.navigable
        self.hfov = math.radians(float(sim_cfg["hfov_deg"]))
        self.depth_max = float(sim_cfg["depth_max"])
        self.turn_angle = math.radians(float(sim_cfg["turn_deg"]))
        self.forward_step = float(sim_cfg["forward_step"])
        self.success_distance = float(sim_cfg["success_distance"])
        self.max_steps = int(sim_cfg["max_steps"])
        self._object_cells: dict[int, np.ndarray] = {}

    def object_cells(self, category: int) -> np.ndarray:
        if category not in self._object_cells:
            mask = np.zeros(self.grid.shape, bool)
            for obj in self.home.instances(category):
                mask |= self.grid.footprint_mask(obj)
            self._object_cells[category] = mask
        return self._object_cells[category]

    def view_point_cells(self, category: int) -> np.ndarray:
        return self.grid.view_points(category)

    def geodesic_field(self, category: int) -> np.ndarray:
        return self.grid.geodesic_to_goal(category)

    def distance_to_goal(self, position: np.ndarray, category: int) -> float:
        return self.grid.distance_to_goal(float(position[0]), float(position[1]), category)

    def step(self, pose: np.ndarray, action: int) -> tuple[np.ndarray, bool]:
        new, collided = self.kinematics.step(_pose(pose), int(action))
        return _array(new), collided

    def collision_mask(self, pose: np.ndarray) -> np.ndarray:
        return self.kinematics.collision_mask(_pose(pose))
