"""Agent kinematics: pose, the six actions, exact collision of the forward step. No rendering.

A forward step moves the agent circle (radius 0.18 m) 0.25 m along its heading. If the swept circle
touches any obstacle box (distance < radius) the agent stays where it is and the step counts as
a collision (Habitat's no-sliding rule). Turns change the heading by +-30 deg (left is +), tilts
change the camera pitch by +-30 deg (up is +, no clamp); they never collide.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from navllm.sim.actions import LOOK_DOWN, LOOK_UP, MOVE_FORWARD, NUM_ACTIONS, STOP, TURN_LEFT, TURN_RIGHT, check_action
from navllm.sim.grid import wrap_angle


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    heading: float = 0.0  # radians from +x, counter-clockwise
    tilt: float = 0.0  # radians, positive looks up

    @property
    def position(self) -> tuple[float, float]:
        return (self.x, self.y)


def segment_hits_boxes(p, q, boxes: np.ndarray, radius: float) -> np.ndarray:
    """For each AABB row (xmin, ymin, xmax, ymax): does a circle of `radius` swept from p to q come
    closer than `radius` to the box? Exact: the segment against the box grown by the radius with
    rounded corners (two slab-tested rectangles plus four corner circles)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    p, q = np.asarray(p, float), np.asarray(q, float)
    d = q - p
    x0, y0, x1, y1 = boxes.T

    def seg_rect(rx0, ry0, rx1, ry1):  # open rectangles (touching is not a hit)
        tmin, tmax = np.zeros(len(boxes)), np.ones(len(boxes))
        hit = np.ones(len(boxes), bool)
        for k, lo, hi in ((0, rx0, rx1), (1, ry0, ry1)):
            if abs(d[k]) < 1e-12:
                hit &= (p[k] > lo) & (p[k] < hi)
            else:
                t0, t1 = (lo - p[k]) / d[k], (hi - p[k]) / d[k]
                tmin = np.maximum(tmin, np.minimum(t0, t1))
                tmax = np.minimum(tmax, np.maximum(t0, t1))
        return hit & (tmin < tmax)

    hit = seg_rect(x0 - radius, y0, x1 + radius, y1) | seg_rect(x0, y0 - radius, x1, y1 + radius)
    # corner circles: closest point of the segment to each corner
    dd = float(d @ d)
    for cx, cy in ((x0, y0), (x0, y1), (x1, y0), (x1, y1)):
        if dd > 0:
            t = np.clip(((cx - p[0]) * d[0] + (cy - p[1]) * d[1]) / dd, 0.0, 1.0)
        else:
            t = np.zeros(len(boxes))
        ex, ey = p[0] + t * d[0] - cx, p[1] + t * d[1] - cy
        hit |= ex * ex + ey * ey < radius * radius
    return hit


def _point_box_dist2(x, y, box) -> float:
    dx = max(box[0] - x, 0.0, x - box[2])
    dy = max(box[1] - y, 0.0, y - box[3])
    return dx * dx + dy * dy


def _point_segment_dist2(x, y, px, py, dx, dy, dd) -> float:
    t = 0.0 if dd <= 0 else min(max(((x - px) * dx + (y - py) * dy) / dd, 0.0), 1.0)
    ex, ey = px + t * dx - x, py + t * dy - y
    return ex * ex + ey * ey


def segment_blocked(p, q, boxes: np.ndarray, radius: float) -> bool:
    """Same answer as segment_hits_boxes(...).any(), faster for the per-step check: a vectorised
    bounding-box prefilter, then an exact test per nearby box. (Two disjoint convex sets in 2-D are
    closest at a vertex of one of them, so segment-to-box distance = min over the segment's endpoints
    and the box's corners, or 0 if they intersect.)"""
    px, py, qx, qy = float(p[0]), float(p[1]), float(q[0]), float(q[1])
    lo_x, hi_x = min(px, qx) - radius, max(px, qx) + radius
    lo_y, hi_y = min(py, qy) - radius, max(py, qy) + radius
    near = boxes[(boxes[:, 0] < hi_x) & (boxes[:, 2] > lo_x) & (boxes[:, 1] < hi_y) & (boxes[:, 3] > lo_y)]
    if not len(near):
        return False
    dx, dy = qx - px, qy - py
    dd = dx * dx + dy * dy
    r2 = radius * radius
    for box in near.tolist():
        if _segment_intersects_box(px, py, dx, dy, box):
            return True
        if _point_box_dist2(px, py, box) < r2 or _point_box_dist2(qx, qy, box) < r2:
            return True
        for cx, cy in ((box[0], box[1]), (box[0], box[3]), (box[2], box[1]), (box[2], box[3])):
            if _point_segment_dist2(cx, cy, px, py, dx, dy, dd) < r2:
                return True
    return False


def _segment_intersects_box(px, py, dx, dy, box) -> bool:
    t0, t1 = 0.0, 1.0
    for p0, d, lo, hi in ((px, dx, box[0], box[2]), (py, dy, box[1], box[3])):
        if abs(d) < 1e-12:
            if p0 < lo or p0 > hi:
                return False
        else:
            a, b = (lo - p0) / d, (hi - p0) / d
            t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
            if t0 > t1:
                return False
    return True


class AgentKinematics:
    """Steps poses through a home's obstacle boxes. `step` and `collision_mask` are pure functions
    of (pose, action); the object only holds the geometry and the step sizes."""

    def __init__(self, obstacles: np.ndarray, radius: float = 0.18, forward_step: float = 0.25,
                 turn_deg: float = 30.0, tilt_deg: float = 30.0):
        self.obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 4)
        self.radius, self.forward_step = float(radius), float(forward_step)
        self.turn, self.tilt = math.radians(turn_deg), math.radians(tilt_deg)

    @classmethod
    def from_config(cls, home, sim_cfg) -> "AgentKinematics":
        return cls(home.obstacles, sim_cfg["agent_radius"], sim_cfg["forward_step"],
                   sim_cfg["turn_deg"], sim_cfg["tilt_deg"])

    def forward_target(self, pose: Pose) -> tuple[float, float]:
        return (pose.x + self.forward_step * math.cos(pose.heading),
                pose.y + self.forward_step * math.sin(pose.heading))

    def forward_blocked(self, pose: Pose) -> bool:
        return segment_blocked(pose.position, self.forward_target(pose), self.obstacles, self.radius)

    def is_free(self, x: float, y: float) -> bool:
        """The agent circle at (x, y) touches no obstacle."""
        return not segment_blocked((x, y), (x, y), self.obstacles, self.radius)

    def collision_mask(self, pose: Pose) -> np.ndarray:
        """6 bools: which actions would collide from `pose` (only move_forward can)."""
        mask = np.zeros(NUM_ACTIONS, bool)
        mask[MOVE_FORWARD] = self.forward_blocked(pose)
        return mask

    def step(self, pose: Pose, action: int, blocked: bool | None = None) -> tuple[Pose, bool]:
        """Apply `action`; returns (new pose, collided). `blocked` may pass a precomputed
        forward_blocked(pose) to save the test."""
        action = check_action(action)
        if action == MOVE_FORWARD:
            if self.forward_blocked(pose) if blocked is None else blocked:
                return pose, True
            x, y = self.forward_target(pose)
            return replace(pose, x=x, y=y), False
        if action == TURN_LEFT:
            return replace(pose, heading=wrap_angle(pose.heading + self.turn)), False
        if action == TURN_RIGHT:
            return replace(pose, heading=wrap_angle(pose.heading - self.turn)), False
        if action == LOOK_UP:
            return replace(pose, tilt=pose.tilt + self.tilt), False
        if action == LOOK_DOWN:
            return replace(pose, tilt=pose.tilt - self.tilt), False
        assert action == STOP
        return pose, False
