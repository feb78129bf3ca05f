"""SemExp (Chaplot et al. 2020), the modular ObjectNav baseline, on the observation contract.

    depth (H, W, 1) ─> point cloud in the agent frame (pinhole camera, hfov, sensor height, tilt)
      ─> allocentric top-down map in the episode-start frame (the gps / compass frame), cells of
         `map_cell_size` (5 cm), [iy, ix] indexed like navllm.sim.navgrid:
           obstacle   points between obstacle_min_height and obstacle_max_height
           explored   free rays from the agent to the first obstacle of every image column
           semantic   one channel per goal category (0..5), from the segmenter's labels: a
                      cell joins it once `goal_min_frames` frames have labelled it so
           collision  cells in front of the agent after a forward step that did not move it
    long-term goal (every `goal_interval` = 25 steps, or when reached / unreachable):
      - the goal category's cells, as soon as it is on the map;
      - else SemExp's global policy, learned with PPO over the map (`goal_policy: learned`,
        navllm/models/semexp_goal.py), picks a block of the map around the agent; or, with
        `goal_policy: frontier`, a frontier rule: the `nearest` (geodesic) or `largest`
        cluster of explored free cells next to unknown ones;
    local planner (deterministic): Dijkstra (8-connected, no corner cutting; navllm.sim.grid) on
      the obstacle + collision map inflated by the agent radius, unknown cells optimistic; a waypoint
      `lookahead_m` down the distance field; turn if it is off by more than 15 deg, else forward.
    stop: when the agent's cell is within `stop_distance` (below the sim's 1 m view-point
      radius) of a goal-category cell, measured around the other obstacles on the map (so never
      through a wall); before that, the planner heads for the cells where this holds.

The semantic channel comes from the segmenter's labels (navllm/models/segmenter.py, a tiny U-Net
trained on train-home frames with the semantic sensor's labels): it stands in for SemExp's Mask
R-CNN. The agent never reads the semantic sensor; its recognition errors (missed or phantom goal
pixels) are part of its failures, as Mask R-CNN's are in the paper.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
from omegaconf import MISSING
from scipy import ndimage

from navllm.config_values import to_dataclass, to_plain
from navllm.models.semexp_goal import GoalNetConfig
from navllm.models.segmenter import segment
from navllm.sim.actions import MOVE_FORWARD, NUM_ACTIONS, STOP, TURN_LEFT, TURN_RIGHT
from navllm.sim.categories import NUM_CATEGORIES
from navllm.sim.grid import descend, distance_field, wrap_angle

GOAL_POLICIES = ("learned", "frontier")  # SemExp's PPO-trained global policy | a frontier rule
FRONTIER_MODES = ("nearest", "largest")


# --- configuration (the schema of conf/models/semexp/default.yaml, cfg.semexp) ---------------


@dataclass
class Inflation:
    """One obstacle inflation the planner and the frontier choice try (see `inflations`)."""

    scale: float = MISSING    # of the inflation radius (sim.agent_radius + inflate_m)
    collisions: bool = MISSING  # also block the cells marked by forward steps that did not move


@dataclass
class SemExpConfig:
    """The schema of conf/models/semexp/default.yaml (cfg.semexp), which holds the values."""

    goal_policy: str = MISSING          # learned (SemExp's global policy, PPO: the train_semexp stage) | frontier
    frontier: str = MISSING             # nearest (geodesic) | largest cluster
    goal_interval: int = MISSING        # steps between long-term goal choices (SemExp: 25)
    map_cell_size: float = MISSING      # m per map cell (SemExp: 5 cm)
    map_size_m: float = MISSING         # side of the square map centred on the episode start
    obstacle_min_height: float = MISSING  # m above the floor: lower points are floor (far floor reads ~0.1 m high)
    obstacle_max_height: float = MISSING  # m: higher points (ceiling) are ignored
    explore_range_m: float = MISSING    # free-space rays are trusted up to this range
    inflate_m: float = MISSING          # obstacle inflation beyond the agent radius
    # Inflations tried in turn when no goal cell is reachable: map noise or a collision mark can
    # close a doorway at full inflation (SemExp does the same).
    inflations: list[Inflation] = MISSING
    stop_distance: float = MISSING      # m to the nearest goal cell to call stop (< view_point_radius)
    # Evidence before a cell counts as the goal: the number of frames whose segmenter labels put
    # the category on it (1: the first glimpse). Mask R-CNN's score threshold in SemExp keeps
    # phantom detections off its map; this is the same filter for the segmenter's noise.
    goal_min_frames: int = MISSING     # chosen on val (README: what stands in for what)
    turn_threshold_deg: float = MISSING  # turn if the waypoint is off by more, else forward
    lookahead_m: float = MISSING        # waypoint distance along the planned path
    min_frontier_cells: int = MISSING   # smaller frontier clusters are noise
    frontier_reached_m: float = MISSING  # a frontier goal this close counts as reached
    initial_spin: bool = MISSING        # look around (360 deg) at the start of an episode
    plan_margin_m: float = MISSING      # planning window = known map bbox + this margin
    goal_net: GoalNetConfig = MISSING                               # the learned policy's input and network

    def __post_init__(self) -> None:
        if self.goal_policy not in GOAL_POLICIES:
            raise ValueError(f"semexp.goal_policy={self.goal_policy!r}: expected one of {GOAL_POLICIES}")
        if self.frontier not in FRONTIER_MODES:
            raise ValueError(f"semexp.frontier={self.frontier!r}: expected one of {FRONTIER_MODES}")
        if self.goal_interval < 1:
            raise ValueError(f"semexp.goal_interval={self.goal_interval}: must be a positive integer")
        if not 1 <= self.goal_min_frames <= 255:
            raise ValueError(f"semexp.goal_min_frames={self.goal_min_frames}: must be a whole number "
                             f"of frames from 1 to 255; set semexp.goal_min_frames=1 to trust every frame")
        for key in ("map_cell_size", "map_size_m"):
            if not getattr(self, key) > 0:
                raise ValueError(f"semexp.{key}={getattr(self, key)}: must be > 0")
        if not self.inflations:
            raise ValueError("semexp.inflations=[]: list at least one, e.g. [{scale: 1.0, collisions: true}]")


@dataclass
class Camera:
    """The agent camera, from the sim config (navllm.sim.world renders z-depth, row 0 at the top)."""

    height: int
    width: int
    hfov_deg: float
    sensor_height: float
    depth_min: float
    depth_max: float
    agent_radius: float
    turn_deg: float
    forward_step: float
    tilt_deg: float

    @classmethod
    def from_sim(cls, sim: Mapping[str, Any]) -> "Camera":
        sim = to_plain(sim)
        try:
            h, w = (int(v) for v in sim["image_size"])
            return cls(h, w, float(sim["hfov_deg"]), float(sim["sensor_height"]), float(sim["depth_min"]),
                       float(sim["depth_max"]), float(sim["agent_radius"]), float(sim["turn_deg"]),
                       float(sim["forward_step"]), float(sim["tilt_deg"]))
        except KeyError as e:
            raise KeyError(f"SemExp needs sim.{e.args[0]} (conf/sim/default.yaml) to model the camera") from None

    @property
    def focal(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)


# --- perception: depth -> points ------------------------------------------------------------


def depth_to_points(depth: np.ndarray, cam: Camera, tilt: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Normalised depth (H, W[, 1]) -> points (H, W, 3) in the agent frame (forward, left, height
    above the floor) and a validity mask (False where depth saturates at depth_max: no return)."""
    d = np.asarray(depth, np.float32).reshape(cam.height, cam.width)
    z = cam.depth_min + d * (cam.depth_max - cam.depth_min)  # metres along the optical axis
    f = cam.focal
    u = np.arange(cam.width) + 0.5
    v = np.arange(cam.height) + 0.5
    x_right = (u[None, :] - cam.width / 2) * z / f
    y_up = (cam.height / 2 - v[:, None]) * z / f
    ct, st = math.cos(tilt), math.sin(tilt)
    forward = z * ct - y_up * st
    height = cam.sensor_height + z * st + y_up * ct
    pts = np.stack([forward, -x_right, height], axis=-1)
    return pts, d < 1.0 - 1e-4


# --- the map --------------------------------------------------------------------------------


def _disk(radius_cells: float) -> np.ndarray:
    r = int(math.ceil(radius_cells))
    yy, xx = np.mgrid[-r: r + 1, -r: r + 1]
    return (xx * xx + yy * yy) <= radius_cells * radius_cells + 1e-9


class SemanticMap:
    """The allocentric map of one episode, in the episode-start frame (x forward, y left)."""

    def __init__(self, cfg: SemExpConfig, cam: Camera):
        self.cfg, self.cam = cfg, cam
        self.cs = cfg.map_cell_size
        self.n = int(math.ceil(cfg.map_size_m / self.cs))
        self.origin = -self.n * self.cs / 2  # world coordinate of the map's lower-left corner
        shape = (self.n, self.n)
        self.obstacle = np.zeros(shape, bool)
        self.explored = np.zeros(shape, bool)
        self.collision = np.zeros(shape, bool)
        self.visited = np.zeros(shape, bool)
        self.semantic = np.zeros((NUM_CATEGORIES, *shape), bool)  # the goal cells: enough evidence
        self.semantic_frames = np.zeros((NUM_CATEGORIES, *shape), np.uint8)  # frames that labelled it so
        self.touched = np.array([self.n, self.n, -1, -1])  # bbox (iy0, ix0, iy1, ix1) of known cells
        # (scale, collisions) -> inflated obstacles over `touched` (blocked); every write goes
        # through _mark, update or mark_collision, which clear it
        self._inflated: dict = {}

    def to_cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World (..., 2) -> (iy, ix, inside) integer cell indices."""
        ix = np.floor((xy[..., 0] - self.origin) / self.cs).astype(np.int64)
        iy = np.floor((xy[..., 1] - self.origin) / self.cs).astype(np.int64)
        inside = (ix >= 0) & (ix < self.n) & (iy >= 0) & (iy < self.n)
        return iy, ix, inside

    def cell_center(self, iy, ix) -> np.ndarray:
        return np.stack([self.origin + (np.asarray(ix) + 0.5) * self.cs,
                         self.origin + (np.asarray(iy) + 0.5) * self.cs], axis=-1)

    def cell_of(self, pose) -> tuple[int, int]:
        iy, ix, _ = self.to_cells(np.asarray(pose[:2], np.float64))
        return int(np.clip(iy, 0, self.n - 1)), int(np.clip(ix, 0, self.n - 1))

    def _mark(self, layer: np.ndarray, xy: np.ndarray) -> None:
        if xy.size == 0:
            return
        self._inflated.clear()
        iy, ix, inside = self.to_cells(xy)
        iy, ix = iy[inside], ix[inside]
        layer[iy, ix] = True
        if iy.size:
            t = self.touched
            t[0], t[1] = min(t[0], iy.min()), min(t[1], ix.min())
            t[2], t[3] = max(t[2], iy.max()), max(t[3], ix.max())

    def _mark_evidence(self, category: int, xy: np.ndarray) -> None:
        """One frame labelled the cells under `xy` as `category`: count it once per cell; cells
        with `goal_min_frames` such frames join the semantic channel."""
        if self.cfg.goal_min_frames == 1:  # the first glimpse counts: no need to count
            self._mark(self.semantic[category], xy)
            return
        iy, ix, inside = self.to_cells(xy)
        flat = np.unique(iy[inside] * self.n + ix[inside])
        iy, ix = flat // self.n, flat % self.n
        frames = self.semantic_frames[category]
        frames[iy, ix] = np.minimum(frames[iy, ix], 254) + 1
        enough = frames[iy, ix] >= self.cfg.goal_min_frames
        if enough.any():
            self._mark(self.semantic[category], self.cell_center(iy[enough], ix[enough]))

    @staticmethod
    def _to_world(pts: np.ndarray, pose) -> np.ndarray:
        x, y, th = pose
        c, s = math.cos(th), math.sin(th)
        fwd, left = pts[..., 0], pts[..., 1]
        return np.stack([x + fwd * c - left * s, y + fwd * s + left * c], axis=-1)

    def update(self, depth: np.ndarray, semantic: np.ndarray, pose, tilt: float = 0.0) -> None:
        """Integrate one frame taken at pose (x, y, heading) in the start frame."""
        cfg, cam = self.cfg, self.cam
        pts, valid = depth_to_points(depth, cam, tilt)
        world = self._to_world(pts, pose)
        h = pts[..., 2]
        obstacle = valid & (h >= cfg.obstacle_min_height) & (h <= cfg.obstacle_max_height)
        self._mark(self.obstacle, world[obstacle])
        sem = np.asarray(semantic).reshape(cam.height, cam.width)
        for c in np.unique(sem[valid]):
            if 0 <= c < NUM_CATEGORIES:
                self._mark_evidence(int(c), world[valid & (sem == c)])
        # free space: along each image column, from the agent to its nearest obstacle point
        rng = np.hypot(pts[..., 0], pts[..., 1])
        col_obstacle = np.where(obstacle, rng, np.inf).min(axis=0)  # (W,)
        reach = np.minimum(col_obstacle - self.cs, cfg.explore_range_m)
        angle = np.arctan2(pts[0, :, 1], pts[0, :, 0])  # horizontal bearing of every column
        steps = np.arange(0.0, cfg.explore_range_m, self.cs / 2)
        keep = steps[None, :] <= reach[:, None]
        fwd = (steps[None, :] * np.cos(angle)[:, None])[keep]
        left = (steps[None, :] * np.sin(angle)[:, None])[keep]
        self._mark(self.explored, self._to_world(np.stack([fwd, left], -1), pose))
        # the agent stands here: its footprint is free
        iy, ix = self.cell_of(pose)
        r = _disk(cam.agent_radius / self.cs)
        k = r.shape[0] // 2
        sl = (slice(max(iy - k, 0), min(iy + k + 1, self.n)), slice(max(ix - k, 0), min(ix + k + 1, self.n)))
        sub = r[k - (iy - sl[0].start): k + (sl[0].stop - iy), k - (ix - sl[1].start): k + (sl[1].stop - ix)]
        self.explored[sl] |= sub
        self.obstacle[sl] &= ~sub
        self.collision[sl] &= ~sub
        self.visited[iy, ix] = True
        self._inflated.clear()

    def mark_collision(self, pose) -> None:
        """A forward step from `pose` did not move the agent: something is just ahead."""
        cam = self.cam
        r = cam.agent_radius
        fwd, left = np.meshgrid(np.arange(r, r + 0.15 + 1e-9, self.cs / 2),
                                np.arange(-r, r + 1e-9, self.cs / 2), indexing="ij")
        self._mark(self.collision, self._to_world(np.stack([fwd.ravel(), left.ravel()], -1), pose))

    # -- derived maps --

    def window(self, pose, extra_cells: np.ndarray | None = None) -> tuple[slice, slice]:
        """The planning window: bbox of everything known + the agent + `extra_cells`, + margin."""
        iy, ix = self.cell_of(pose)
        y0, x0, y1, x1 = self.touched
        y0, x0, y1, x1 = min(y0, iy), min(x0, ix), max(y1, iy), max(x1, ix)
        if extra_cells is not None and len(extra_cells):
            y0, x0 = min(y0, extra_cells[:, 0].min()), min(x0, extra_cells[:, 1].min())
            y1, x1 = max(y1, extra_cells[:, 0].max()), max(x1, extra_cells[:, 1].max())
        m = int(math.ceil(self.cfg.plan_margin_m / self.cs))
        return (slice(max(y0 - m, 0), min(y1 + m + 1, self.n)), slice(max(x0 - m, 0), min(x1 + m + 1, self.n)))

    def blocked(self, win: tuple[slice, slice], scale: float = 1.0, collisions: bool = True) -> np.ndarray:
        """Obstacle (+ collision) cells inflated by `scale` x (agent radius + inflate_m), in `win`.

        Every obstacle and collision cell lies in `touched`, so the inflation is computed once
        per map state over `touched` plus the radius and cut to each window: the same cells as
        inflating inside the window itself (a planning window always holds `touched`), for the
        several windows a step plans in."""
        key = (scale, collisions)
        if key not in self._inflated:
            self._inflated[key] = self._inflate(scale, collisions)
        inflated, (y0, x0) = self._inflated[key]
        out = np.zeros((win[0].stop - win[0].start, win[1].stop - win[1].start), bool)
        ys = slice(max(win[0].start, y0), min(win[0].stop, y0 + inflated.shape[0]))
        xs = slice(max(win[1].start, x0), min(win[1].stop, x0 + inflated.shape[1]))
        if ys.start < ys.stop and xs.start < xs.stop:
            out[ys.start - win[0].start: ys.stop - win[0].start, xs.start - win[1].start: xs.stop - win[1].start] = \
                inflated[ys.start - y0: ys.stop - y0, xs.start - x0: xs.stop - x0]
        return out

    def _inflate(self, scale: float, collisions: bool) -> tuple[np.ndarray, tuple[int, int]]:
        """(inflated obstacles over `touched` + the radius, that region's corner cell)."""
        radius = scale * (self.cam.agent_radius + self.cfg.inflate_m) / self.cs
        y0, x0, y1, x1 = self.touched
        if y1 < y0:  # nothing known yet
            return np.zeros((0, 0), bool), (0, 0)
        r = int(math.ceil(max(radius, 0.0)))
        region = (slice(max(y0 - r, 0), min(y1 + r + 1, self.n)), slice(max(x0 - r, 0), min(x1 + r + 1, self.n)))
        occ = self.obstacle[region] | self.collision[region] if collisions else self.obstacle[region].copy()
        if occ.any() and radius > 0:
            occ = ndimage.binary_dilation(occ, structure=_disk(radius))
        return occ, (region[0].start, region[1].start)

    def frontier(self, win: tuple[slice, slice], blocked: np.ndarray) -> np.ndarray:
        """Explored free cells 4-adjacent to unknown cells, not blocked, in `win`."""
        explored = self.explored[win]
        unknown = ~explored & ~self.obstacle[win]
        near_unknown = ndimage.binary_dilation(unknown, structure=ndimage.generate_binary_structure(2, 1))
        return explored & near_unknown & ~blocked & ~self.obstacle[win]


# --- planning -------------------------------------------------------------------------------


def steer(pose, waypoint_xy: np.ndarray, turn_threshold_deg: float) -> int:
    """Turn towards the waypoint if it is off by more than the threshold, else move forward."""
    dx, dy = waypoint_xy[0] - pose[0], waypoint_xy[1] - pose[1]
    err = wrap_angle(math.atan2(dy, dx) - pose[2])
    if abs(err) <= math.radians(turn_threshold_deg):
        return MOVE_FORWARD
    return TURN_LEFT if err > 0 else TURN_RIGHT


class LocalPlanner:
    """Deterministic: Dijkstra to the goal cells on the inflated map, then steer to a waypoint."""

    def __init__(self, cfg: SemExpConfig):
        self.cfg = cfg

    def plan(self, m: SemanticMap, pose, goal_cells: np.ndarray) -> tuple[int | None, np.ndarray | None]:
        """(action, distance field over the window) towards `goal_cells` (K, 2) [iy, ix] of the
        full map; (None, None) when no goal cell is reachable, even with a thinner inflation."""
        for inflation in self.cfg.inflations:
            action, field_ = self._plan(m, pose, goal_cells, inflation.scale, inflation.collisions)
            if action is not None:
                return action, field_
        return None, None

    def _plan(self, m: SemanticMap, pose, goal_cells: np.ndarray, scale: float, collisions: bool):
        if len(goal_cells) == 0:
            return None, None
        win = m.window(pose, goal_cells)
        blocked = m.blocked(win, scale, collisions)
        free = ~blocked
        ay, ax = m.cell_of(pose)
        ly, lx = ay - win[0].start, ax - win[1].start
        free[max(ly - 1, 0): ly + 2, max(lx - 1, 0): lx + 2] = True  # the agent's own cell is free
        goals = np.zeros_like(free)
        gy, gx = goal_cells[:, 0] - win[0].start, goal_cells[:, 1] - win[1].start
        ok = (gy >= 0) & (gy < free.shape[0]) & (gx >= 0) & (gx < free.shape[1])
        goals[gy[ok], gx[ok]] = True
        # Most plans that fail do so because no goal cell shares the agent's component (e.g. the
        # agent stands inside an inflated obstacle): a labelling says so without the Dijkstra.
        # The no-corner-cutting 8-neighbour graph connects exactly the 4-connected cells (a
        # diagonal step needs both orthogonal cells free), ndimage.label's default structure.
        components, _ = ndimage.label(free)
        if not goals[components == components[ly, lx]].any():
            return None, None
        field_ = distance_field(free, goals, m.cs)
        if field_[ly, lx] <= 0:
            return TURN_LEFT, field_  # on the goal already: caller decides (look around)
        wy, wx = descend(field_, (ly, lx), max(1, int(round(self.cfg.lookahead_m / m.cs))))[-1]
        waypoint = m.cell_center(wy + win[0].start, wx + win[1].start)
        return steer(pose, waypoint, self.cfg.turn_threshold_deg), field_


def goal_reach(m: SemanticMap, category: int, stop_distance: float):
    """Where the goal is within reach: the geodesic distance (m) from the goal category's map
    cells over cells that are not other obstacles, in a window around them. Walls stop it, so
    a goal seen through a wall or a doorway is not "within reach" from the wrong side.
    Returns (window, field) or (None, None) when the category is not on the map."""
    goal = m.semantic[category]
    if not goal.any():
        return None, None
    ys, xs = np.nonzero(goal)
    r = int(math.ceil(stop_distance / m.cs)) + 2
    win = (slice(max(ys.min() - r, 0), min(ys.max() + r + 1, m.n)),
           slice(max(xs.min() - r, 0), min(xs.max() + r + 1, m.n)))
    g = goal[win]
    free = ~(m.obstacle[win] | m.collision[win]) | g
    return win, distance_field(free, g, m.cs)


def within_reach(m: SemanticMap, pose, win, reach: np.ndarray, stop_distance: float) -> bool:
    """Is the agent's cell within `stop_distance` of the goal (by `goal_reach`)?"""
    if win is None:
        return False
    ay, ax = m.cell_of(pose)
    ly, lx = ay - win[0].start, ax - win[1].start
    if not (0 <= ly < reach.shape[0] and 0 <= lx < reach.shape[1]):
        return False
    return bool(reach[ly, lx] <= stop_distance)


# --- long-term goals ------------------------------------------------------------------------


class FrontierGoalPolicy:
    """SemExp's long-term goal from the frontier: the nearest (geodesic) or largest cluster."""

    def __init__(self, cfg: SemExpConfig):
        self.cfg = cfg

    def choose(self, m: SemanticMap, pose, avoid: list[np.ndarray] = (), category: int | None = None) -> np.ndarray:
        """Goal cells (K, 2) [iy, ix] of the chosen frontier cluster; empty if none is reachable."""
        for inflation in self.cfg.inflations:
            cells = self._choose(m, pose, avoid, inflation.scale, inflation.collisions)
            if len(cells):
                return cells
        return cells

    def _choose(self, m: SemanticMap, pose, avoid, scale: float, collisions: bool) -> np.ndarray:
        win = m.window(pose)
        blocked = m.blocked(win, scale, collisions)
        frontier = m.frontier(win, blocked)
        for cells in avoid:  # frontiers that proved unreachable
            gy, gx = cells[:, 0] - win[0].start, cells[:, 1] - win[1].start
            ok = (gy >= 0) & (gy < frontier.shape[0]) & (gx >= 0) & (gx < frontier.shape[1])
            frontier[gy[ok], gx[ok]] = False
        labels, count = ndimage.label(frontier, structure=np.ones((3, 3)))
        if count == 0:
            return np.zeros((0, 2), np.int64)
        sizes = ndimage.sum(frontier, labels, index=np.arange(1, count + 1))
        free = ~blocked
        ay, ax = m.cell_of(pose)
        ly, lx = ay - win[0].start, ax - win[1].start
        free[max(ly - 1, 0): ly + 2, max(lx - 1, 0): lx + 2] = True
        start = np.zeros_like(free)
        start[ly, lx] = True
        dist = distance_field(free, start, m.cs)
        best, best_key = None, None
        reached = self.cfg.frontier_reached_m
        for k in range(1, count + 1):
            if sizes[k - 1] < self.cfg.min_frontier_cells:
                continue
            d = dist[labels == k]
            dmin = float(d.min())
            if not math.isfinite(dmin) or dmin < reached:
                continue
            key = dmin if self.cfg.frontier == "nearest" else -float(sizes[k - 1])
            if best_key is None or key < best_key:
                best, best_key = k, key
        if best is None:
            return np.zeros((0, 2), np.int64)
        ys, xs = np.nonzero(labels == best)
        return np.stack([ys + win[0].start, xs + win[1].start], axis=1)


# --- the agent (navllm.eval.agent.Agent protocol) -------------------------------------------


@dataclass
class _EnvState:
    map: SemanticMap
    steps: int = 0
    spin_left: int = 0
    goal_cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    goal_kind: str = "none"   # none | frontier | object
    goal_age: int = 0
    category: int | None = None
    last_pose: tuple | None = None
    last_action: int | None = None
    unreachable: list = field(default_factory=list)
    tilt: float = 0.0


class SemExpAgent:
    """Keeps one map per env; needs `depth`, `gps`, `compass`, `objectgoal` and what its
    `segmenter` reads (rgb, depth): the map's semantic channels are the segmenter's labels
    (`navllm.models.segmenter.segment`; a `Segmenter`, or any object with `cfg.obs_keys` and
    `predict(obs) -> labels (N, H, W, 1)` in the sensor's ids).

    `goal_policy` is an object with `choose(map, pose, avoid, category) -> cells`: the learned
    policy (navllm.models.semexp_goal.LearnedGoalPolicy, which `goal_policy: learned` needs) or,
    by default with `goal_policy: frontier`, the frontier rule."""

    def __init__(self, cfg: SemExpConfig | Mapping[str, Any], sim_cfg: Mapping[str, Any],
                 segmenter, goal_policy=None):
        self.cfg = to_dataclass(SemExpConfig, cfg)
        self.segmenter = segmenter
        self.cam = Camera.from_sim(sim_cfg)
        self.planner = LocalPlanner(self.cfg)
        if goal_policy is None:
            if self.cfg.goal_policy == "learned":
                raise ValueError("semexp.goal_policy=learned needs the trained global policy (the train_semexp "
                                 "stage's checkpoint); pass goal_policy=LearnedGoalPolicy(...) or set "
                                 "semexp.goal_policy=frontier")
            goal_policy = FrontierGoalPolicy(self.cfg)
        self.goal_policy = goal_policy
        self.num_envs = 0
        self.states: list[_EnvState] = []

    def reset(self, num_envs: int) -> None:
        self.num_envs = num_envs
        self.states = [None] * num_envs

    def start_episode(self, env: int, episode) -> None:
        self.states[env] = self._new_state()  # a new map; SemExp samples nothing

    def _new_state(self) -> _EnvState:
        spins = int(round(360.0 / self.cam.turn_deg)) if self.cfg.initial_spin else 0
        return _EnvState(map=SemanticMap(self.cfg, self.cam), spin_left=spins)

    def act(self, obs: Mapping[str, np.ndarray], envs) -> np.ndarray:
        for key in ("depth", "gps", "compass", "objectgoal", *self.segmenter.cfg.obs_keys):
            if key not in obs:
                raise KeyError(f"SemExpAgent needs obs[{key!r}]; the observation dict has {sorted(obs)}")
        labels = np.asarray(segment(self.segmenter, obs).cpu())  # one batched forward for all envs
        actions = np.zeros(len(envs), np.int64)
        for j, env in enumerate(envs):
            actions[j] = self.step_env(self.states[env], {k: np.asarray(v[j]) for k, v in obs.items()}, labels[j])
        self.last_action_probs = np.eye(NUM_ACTIONS)[actions]
        return actions

    def step_env(self, s: _EnvState, o: Mapping[str, np.ndarray], labels: np.ndarray) -> int:
        """One step of one env: `o` its observation, `labels` (H, W, 1) the segmenter's labels."""
        cfg = self.cfg
        pose = (float(o["gps"][0]), float(o["gps"][1]), float(o["compass"][0]))
        m = s.map
        if s.last_action == MOVE_FORWARD and s.last_pose is not None and \
                math.hypot(pose[0] - s.last_pose[0], pose[1] - s.last_pose[1]) < 0.5 * self.cam.forward_step:
            m.mark_collision(s.last_pose)
        m.update(o["depth"], labels, pose, s.tilt)
        category = int(o["objectgoal"].reshape(-1)[0])
        s.category = category
        action = self._decide(s, pose, category)
        s.steps += 1
        s.last_pose, s.last_action = pose, action
        return action

    def _decide(self, s: _EnvState, pose, category: int) -> int:
        cfg, m = self.cfg, s.map
        win, reach = goal_reach(m, category, cfg.stop_distance)
        if win is not None:
            if within_reach(m, pose, win, reach, cfg.stop_distance):
                return STOP
            # plan to the cells from which the goal is (with a margin) within reach
            zy, zx = np.nonzero(reach <= cfg.stop_distance - 2 * m.cs)
            targets = np.stack([zy + win[0].start, zx + win[1].start], axis=1)
            action, _ = self.planner.plan(m, pose, targets)
            if action is not None:
                s.goal_kind, s.goal_cells = "object", targets
                return action
            if s.goal_kind == "object":  # seen but not reachable on the map yet: keep exploring
                s.goal_kind = "none"
        if s.spin_left > 0:
            s.spin_left -= 1
            return TURN_LEFT
        s.goal_age += 1
        if s.goal_kind != "frontier" or s.goal_age > cfg.goal_interval or self._reached(s, pose):
            self._new_frontier(s, pose)
        for _ in range(3):
            if len(s.goal_cells) == 0:
                break
            action, _ = self.planner.plan(m, pose, s.goal_cells)
            if action is not None:
                return action
            s.unreachable.append(s.goal_cells)
            self._new_frontier(s, pose)
        # nothing reachable to explore: wander (forward unless that just collided, else turn)
        collided = s.last_action == MOVE_FORWARD and s.last_pose is not None and \
            math.hypot(pose[0] - s.last_pose[0], pose[1] - s.last_pose[1]) < 0.5 * self.cam.forward_step
        return TURN_LEFT if collided or s.steps % 6 < 3 else MOVE_FORWARD

    def _new_frontier(self, s: _EnvState, pose) -> None:
        s.goal_cells = self.goal_policy.choose(s.map, pose, s.unreachable[-10:], category=s.category)
        s.goal_kind, s.goal_age = "frontier", 0

    def _reached(self, s: _EnvState, pose) -> bool:
        if len(s.goal_cells) == 0:
            return True
        c = s.map.cell_center(s.goal_cells[:, 0], s.goal_cells[:, 1])
        return float(np.hypot(c[:, 0] - pose[0], c[:, 1] - pose[1]).min()) < self.cfg.frontier_reached_m
