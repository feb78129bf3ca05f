"""Scripted demonstrators (the stand-ins for the paper's human demonstrations).

- `human_like`: does not know the home. Looks around first, keeps a 2-D map of what it has
  seen, explores the most promising frontier of the seen free space (replanning as the map
  grows), heads for the goal once an instance of the goal category has been seen, and stops
  inside the view-point region. Plans only through cells it has seen. Seeded imperfections:
  extra look-around turns, hesitations, detours, look_up/look_down pairs.
- `frontier`: the same map-keeping explorer, pure nearest-frontier exploration until the
  goal is seen, no initial spin and no imperfection (PIRLNav's frontier-exploration demos).
- `shortest_path`: the oracle geodesic follower to the nearest view point (PIRLNav's
  shortest-path demos).

`Perturbation` (``demos.perturbation``) adds DART-style noise on top of any source: with a
per-step probability `generate.demonstrate` executes a random turn / turn-and-forward / bump
into an obstacle instead of the policy's action and lets the policy recover, and once per
episode may walk a step or two past the policy's stop; those steps are flagged in
``Demo.train_mask`` (BC weight 0 for IL and never a NavLLM example, unless
``train_on_perturbations``).

Every policy sees the world through a `DemoWorld` (see `navllm.demos.world`), so the
demonstrators drive the agent's kinematics without rendering a pixel.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
from scipy import ndimage

from navllm.demos.mapping import (
    GridFrame,
    frontier_clusters,
    frontier_mask,
    segment_is_clear,
    visible_cells,
)
from navllm.sim.actions import LOOK_DOWN, LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from navllm.sim.grid import descend, distance_field, wrap_angle

SOURCES = ("human_like", "shortest_path", "frontier")


class DemoWorld(Protocol):
    """What a demonstrator needs from the simulator (no rendering)."""

    frame: GridFrame
    occupied: np.ndarray  # bool (rows, cols): walls, furniture, objects
    navigable: np.ndarray  # bool: cells where the agent's centre may be
    hfov: float  # radians
    depth_max: float  # metres the camera sees
    turn_angle: float  # radians per turn action
    forward_step: float  # metres per move_forward
    success_distance: float
    max_steps: int

    def object_cells(self, category: int) -> np.ndarray: ...  # bool mask of the instances
    def view_point_cells(self, category: int) -> np.ndarray: ...  # bool mask
    def geodesic_field(self, category: int) -> np.ndarray: ...  # metres, inf unreachable
    def distance_to_goal(self, position: np.ndarray, category: int) -> float: ...
    def step(self, pose: np.ndarray, action: int) -> tuple[np.ndarray, bool]: ...
    def collision_mask(self, pose: np.ndarray) -> np.ndarray: ...  # (6,) bool


@dataclass
class Imperfection:
    """Human-like imperfection; every probability is per decision step."""

    extra_look_around_prob: float = 0.0  # turn a few steps one way to look around
    extra_look_around_turns: tuple[int, int] = (2, 4)  # inclusive range of turns
    hesitation_prob: float = 0.0  # turn one way and straight back
    look_pair_prob: float = 0.0  # look_up then look_down (or the reverse)
    detour_prob: float = 0.0  # per frontier choice: pick a random frontier instead of the best
    # per decision step facing an obstacle: press forward into it 1..max_presses times. Unlike a
    # perturbation these are the demonstrator's own steps, so they stay training targets (human
    # demonstrations bump): the collision check then has targets to change, and IL learns them too
    press_blocked_prob: float = 0.0
    max_presses: int = 2

    def __post_init__(self) -> None:
        if int(self.max_presses) < 1:
            raise ValueError(f"demos.imperfection.max_presses={self.max_presses} must be >= 1")
        for name in ("extra_look_around_prob", "hesitation_prob", "look_pair_prob", "detour_prob",
                     "press_blocked_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"demos.imperfection.{name}={p} is not a probability in [0, 1]")
        lo, hi = self.extra_look_around_turns
        if not 1 <= lo <= hi:
            raise ValueError(
                f"demos.imperfection.extra_look_around_turns={list(self.extra_look_around_turns)} "
                "must be [min, max] with 1 <= min <= max"
            )


@dataclass
class Perturbation:
    """DART-style noise injection: with these per-step probabilities the demonstrator executes
    a perturbation instead of its own action, then recovers with its normal policy, so the demos
    hold collisions followed by the right recovery and states off the demonstrator's ideal path.

    - ``bump_prob``: when the forward step is blocked, step forward anyway 1..``max_bumps``
      times (a collision, like a person bumping into furniture);
    - ``prob``: a random perturbation, half the time 1..``max_turns`` turns one way, half the
      time one turn then 1..``max_forwards`` forward steps (which may collide).
    - ``overshoot_prob``: once per episode, when the demonstrator would stop, walk on
      1..``max_overshoot`` forward steps first (a person taking a step too many), then stop.
      The demos then also teach stopping from nearer the goal than the demonstrator's own
      stop: an argmax agent that walks past the stop point still stops instead of pressing
      into the object (NavLLM, which takes the most likely action, did exactly that).
    ``train_on_perturbations`` false gives the perturbation steps BC weight 0
    (``Demo.train_mask``), true keeps them as targets like the rest of a human demo.
    ``min_step``: no perturbation before this step (keeps the initial look-around clean).
    """

    prob: float = 0.0
    bump_prob: float = 0.0
    max_turns: int = 2
    max_forwards: int = 2
    max_bumps: int = 2
    overshoot_prob: float = 0.0
    max_overshoot: int = 2
    min_step: int = 0
    train_on_perturbations: bool = False

    def __post_init__(self) -> None:
        for name in ("prob", "bump_prob", "overshoot_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"demos.perturbation.{name}={p} is not a probability in [0, 1]")
        for name in ("max_turns", "max_forwards", "max_bumps", "max_overshoot"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"demos.perturbation.{name}={getattr(self, name)} must be >= 1")

    @property
    def active(self) -> bool:
        return self.prob > 0.0 or self.bump_prob > 0.0 or self.overshoot_prob > 0.0

    def sample(self, rng: np.random.Generator, collision_mask: np.ndarray) -> list[int]:
        """The perturbation actions to execute now (empty: act normally). Draws a fixed
        number of random numbers per call so the stream does not depend on the branch."""
        u = rng.random(5)
        if collision_mask[MOVE_FORWARD] and u[0] < self.bump_prob:
            return [MOVE_FORWARD] * (1 + int(u[1] * self.max_bumps))
        if u[2] < self.prob:
            turn = TURN_LEFT if u[3] < 0.5 else TURN_RIGHT
            if u[4] < 0.5:
                return [turn] * (1 + int(u[1] * self.max_turns))
            return [turn] + [MOVE_FORWARD] * (1 + int(u[1] * self.max_forwards))
        return []

    def sample_overshoot(self, rng: np.random.Generator) -> list[int]:
        """The forward steps to take instead of the episode's first stop (empty: stop now)."""
        u = rng.random(2)
        return [MOVE_FORWARD] * (1 + int(u[1] * self.max_overshoot)) if u[0] < self.overshoot_prob else []


@dataclass
class ExplorerParams:
    """Knobs of the map-keeping explorer (shared by `human_like` and `frontier`)."""

    initial_spin_turns: int = 11  # 11 x 30 deg turns show all 360 deg with a 79 deg HFOV
    turn_threshold_deg: float = 15.0  # turn toward the waypoint when off by more than this
    waypoint_lookahead: float = 0.75  # metres along the path to aim at
    frontier_min_cells: int = 4  # smaller frontier pieces are ray-casting slivers
    frontier_min_distance: float = 0.3  # ignore frontier cells this close (metres)
    frontier_reached_distance: float = 0.3  # a frontier target counts as reached within this
    frontier_choice: str = "nearest"  # nearest | promising
    promising_size_weight: float = 0.5  # metres of path traded per metre of frontier length
    promising_heading_weight: float = 0.3  # metres of path traded per radian of turning
    goal_margin: float = 0.15  # aim this far inside the view-point region
    stop_inside: bool = False  # stop goal_margin inside it too (else on entering the success zone)
    settle_steps: int = 6  # stop_inside: stop where it stands after this many steps in the zone
    replan_every: int = 4  # steps between routine replans (also replans on events)
    recovery_spin_turns: int = 11  # turns of the look-around when nothing is left to explore
    imperfection: Imperfection = field(default_factory=Imperfection)
    perturbation: Perturbation = field(default_factory=Perturbation)

    def __post_init__(self) -> None:
        if self.frontier_choice not in ("nearest", "promising"):
            raise ValueError(
                f"demos.frontier_choice={self.frontier_choice!r}; expected 'nearest' or 'promising'"
            )
        for key in ("initial_spin_turns", "recovery_spin_turns", "settle_steps"):
            if getattr(self, key) < 0:
                raise ValueError(f"demos.{key}={getattr(self, key)} must be >= 0")
        if self.replan_every < 1:
            raise ValueError(f"demos.replan_every={self.replan_every} must be >= 1")


class PathFollower:
    """Turns toward the next waypoint if off by more than the threshold, else moves forward.

    The waypoint is the furthest point of the planned path within the lookahead that a
    straight segment over passable cells reaches. When the forward step would collide (the
    discrete 30 deg headings do not always fit a path squeezing past furniture), or when the
    remaining path length has not improved for ``patience`` steps, it takes the free heading
    whose forward step lands lowest on the cost-to-go field (``cost_field()``, computed only
    when needed), and keeps that heading until it has stepped forward.
    """

    def __init__(self, world: DemoWorld, turn_threshold: float, lookahead: float,
                 patience: int = 16):
        self.world = world
        self.turn_threshold = turn_threshold
        self.lookahead = lookahead
        self.patience = patience
        self.reset()

    def reset(self) -> None:
        """Forget the progress bookkeeping (call when the target changes)."""
        self._committed_heading: float | None = None
        self._best_cost = math.inf
        self._since_progress = 0

    def act(self, pose: np.ndarray, path_xy: np.ndarray, passable: np.ndarray,
            cost_field: Callable[[], np.ndarray], collision_mask: np.ndarray) -> int:
        pos, heading = pose[:2], float(pose[2])
        cost_here = _remaining_length(path_xy, pos)
        if cost_here < self._best_cost - 1e-6:
            self._best_cost, self._since_progress = cost_here, 0
        else:
            self._since_progress += 1
        if self._committed_heading is not None:
            return self._turn_or_forward(pose, self._committed_heading, collision_mask)
        if self._since_progress <= self.patience:
            waypoint = self._waypoint(pos, path_xy, passable)
            err = wrap_angle(math.atan2(waypoint[1] - pos[1], waypoint[0] - pos[0]) - heading)
            if abs(err) > self.turn_threshold:
                return TURN_LEFT if err > 0 else TURN_RIGHT
            if not collision_mask[MOVE_FORWARD]:
                return MOVE_FORWARD
        best = self._best_free_heading(pose, cost_field())
        if best is None:  # boxed in on every heading (cannot happen on a navigable start)
            return TURN_LEFT
        self._committed_heading = best
        return self._turn_or_forward(pose, best, collision_mask)

    def _turn_or_forward(self, pose: np.ndarray, target_heading: float, collision_mask) -> int:
        err = wrap_angle(target_heading - float(pose[2]))
        if abs(err) < 1e-3:
            self._committed_heading = None
            return TURN_LEFT if collision_mask[MOVE_FORWARD] else MOVE_FORWARD
        return TURN_LEFT if err > 0 else TURN_RIGHT

    def _waypoint(self, pos: np.ndarray, path_xy: np.ndarray, passable: np.ndarray) -> np.ndarray:
        d = np.hypot(*(path_xy - pos).T)
        start = int(np.argmin(d))
        seg = np.hypot(*np.diff(path_xy[start:], axis=0).T)
        along = np.concatenate([[0.0], np.cumsum(seg)])
        candidates = np.flatnonzero(along <= self.lookahead) + start
        for i in candidates[::-1]:
            if i > start and segment_is_clear(passable, self.world.frame, pos, path_xy[i]):
                return path_xy[i]
        return path_xy[min(start + 1, len(path_xy) - 1)]

    def _best_free_heading(self, pose: np.ndarray, cost_field: np.ndarray) -> float | None:
        n_headings = int(round(2 * math.pi / self.world.turn_angle))
        best, best_cost = None, math.inf
        for k in range(n_headings):
            # Fewer turns first among equal costs: 0, +1, -1, +2, -2, ... turns.
            turns = (k + 1) // 2 * (1 if k % 2 else -1)
            h = wrap_angle(float(pose[2]) + turns * self.world.turn_angle)
            probe = np.array([pose[0], pose[1], h, pose[3]])
            if self.world.collision_mask(probe)[MOVE_FORWARD]:
                continue
            nxt = pose[:2] + self.world.forward_step * np.array([math.cos(h), math.sin(h)])
            cost = field_at(cost_field, self.world.frame, nxt)
            if cost < best_cost - 1e-9:
                best, best_cost = h, cost
        return best


def _remaining_length(path_xy: np.ndarray, pos: np.ndarray) -> float:
    """Path length from the path point nearest ``pos`` to the end, plus the hop to it."""
    d = np.hypot(*(path_xy - pos).T)
    i = int(np.argmin(d))
    return float(d[i] + np.hypot(*np.diff(path_xy[i:], axis=0).T).sum())


def field_at(field: np.ndarray, frame: GridFrame, xy: np.ndarray) -> float:
    """A distance field's value at a continuous position: its cell, or when that cell is not
    passable (the agent may stand closer to furniture than a cell centre may) the best
    neighbour within two cells plus the straight hop to it."""
    r, c = frame.to_cell(np.asarray(xy, dtype=np.float64))
    h, w = field.shape
    if 0 <= r < h and 0 <= c < w and np.isfinite(field[r, c]):
        return float(field[r, c])
    r0, r1, c0, c1 = max(r - 2, 0), min(r + 3, h), max(c - 2, 0), min(c + 3, w)
    if r0 >= r1 or c0 >= c1:
        return math.inf
    patch = field[r0:r1, c0:c1]
    if not np.isfinite(patch).any():
        return math.inf
    rr, cc = np.mgrid[r0:r1, c0:c1]
    centres = frame.to_world(np.stack([rr, cc], axis=-1))
    hop = np.hypot(centres[..., 0] - xy[0], centres[..., 1] - xy[1])
    return float((patch + hop).min())


class ShortestPathPolicy:
    """Oracle: follows the geodesic field to the nearest view point and stops inside it."""

    def __init__(self, world: DemoWorld, goal_category: int, params: ExplorerParams):
        self.world = world
        self.goal = goal_category
        self.field = world.geodesic_field(goal_category)
        self.follower = PathFollower(world, math.radians(params.turn_threshold_deg),
                                     params.waypoint_lookahead)
        self.goal_seen = True  # the oracle knows where the goal is

    def act(self, pose: np.ndarray, collision_mask: np.ndarray) -> int:
        if self.world.distance_to_goal(pose[:2], self.goal) < self.world.success_distance:
            return STOP
        cell = _best_cell_near(self.field, self.world.frame, pose[:2])
        if cell is None:
            return STOP  # the goal is unreachable from here (the episode sampler prevents it)
        path_xy = self.world.frame.to_world(np.array(descend(self.field, cell)))
        if len(path_xy) < 2:
            path_xy = np.stack([pose[:2], path_xy[0]])
        return self.follower.act(pose, path_xy, self.world.navigable, lambda: self.field,
                                 collision_mask)


class MapExplorerPolicy:
    """Explores an unseen home from what it has seen (`human_like` and `frontier`)."""

    def __init__(self, world: DemoWorld, goal_category: int, params: ExplorerParams,
                 rng: np.random.Generator, initial_spin: bool, imperfect: bool):
        self.world = world
        self.goal = goal_category
        self.params = params
        self.rng = rng
        self.imperfect = imperfect
        self.imp = params.imperfection
        self.goal_object = world.object_cells(goal_category)
        vp = world.view_point_cells(goal_category)
        if params.stop_inside:  # the inner view points: goal_margin nearer the object than the outer edge
            near = ndimage.distance_transform_edt(~self.goal_object) * world.frame.cell_size
            reach = float(near[vp].max()) if vp.any() else 0.0
            inner = vp & (near <= reach - params.goal_margin)
        else:  # the region eroded by goal_margin: only where to aim (it stops on entering the zone)
            margin_cells = int(round(params.goal_margin / world.frame.cell_size))
            inner = ndimage.binary_erosion(vp, iterations=margin_cells) if margin_cells else vp
        self.view_points, self.inner_view_points = vp, inner
        self.steps_in_zone = 0
        self.presses_left = 0  # forward presses into an obstacle still to make (imperfection)
        self.follower = PathFollower(world, math.radians(params.turn_threshold_deg),
                                     params.waypoint_lookahead)
        self.seen = np.zeros(world.frame.shape, dtype=bool)
        self.goal_seen = False
        self.queue: deque[int] = deque()
        self.blacklist = np.zeros(world.frame.shape, dtype=bool)
        self.mode = "explore"
        self.target: tuple[int, int] | None = None
        self.path_xy: np.ndarray | None = None
        self._cost_field: np.ndarray | None = None  # distance to the current target, lazily
        self._passable_at_plan: np.ndarray | None = None
        self.steps = 0
        self.steps_since_plan = 0
        self.recovery_spins = 0
        self.gave_up = False
        if initial_spin and params.initial_spin_turns:
            turn = TURN_LEFT if rng.random() < 0.5 else TURN_RIGHT
            self.queue.extend([turn] * params.initial_spin_turns)

    # -- perception -------------------------------------------------------------------------
    def observe(self, pose: np.ndarray) -> None:
        w = self.world
        self.seen |= visible_cells(w.occupied, w.frame, (pose[0], pose[1]), float(pose[2]),
                                   w.hfov, w.depth_max)
        if not self.goal_seen and (self.seen & self.goal_object).any():
            self.goal_seen = True
            self.queue.clear()  # like a person: stop looking around once the goal is spotted
            self.path_xy = None

    def passable(self, pose: np.ndarray) -> np.ndarray:
        passable = self.seen & self.world.navigable
        r, c = self.world.frame.to_cell(pose[:2])
        passable[r, c] = True  # the agent stands on its own cell
        return passable

    # -- decisions --------------------------------------------------------------------------
    def act(self, pose: np.ndarray, collision_mask: np.ndarray) -> int:
        self.observe(pose)
        self.steps += 1
        if self.goal_seen and self._stop_here(pose):
            return STOP
        if self.queue:
            action = self.queue.popleft()
            if not (action == MOVE_FORWARD and collision_mask[MOVE_FORWARD]):
                return action
        if self.presses_left and collision_mask[MOVE_FORWARD]:  # pressing on into the obstacle
            self.presses_left -= 1
            return MOVE_FORWARD
        self.presses_left = 0
        if self.imperfect:
            self._maybe_queue_imperfection(collision_mask)
            if self.presses_left:
                self.presses_left -= 1
                return MOVE_FORWARD
            if self.queue:
                return self.queue.popleft()
        passable = self.passable(pose)
        if self._needs_plan(pose):
            self._plan(pose, passable)
        if self.path_xy is None:
            if self.recovery_spins < 2:  # nothing left to explore: look around once more
                self.recovery_spins += 1
                self.blacklist[:] = False
                self.queue.extend([TURN_LEFT] * self.params.recovery_spin_turns)
                return self.queue.popleft()
            self.gave_up = True
            return STOP
        self.steps_since_plan += 1
        return self.follower.act(pose, self.path_xy, passable, self._target_field, collision_mask)

    def _stop_here(self, pose: np.ndarray) -> bool:
        """Stop on entering the success zone, or with `stop_inside` once inside the inner view
        points (a learner that stops a step early then still succeeds), stopping where it stands
        after `settle_steps` steps in the zone without reaching them."""
        in_zone = self.world.distance_to_goal(pose[:2], self.goal) < self.world.success_distance
        if not (in_zone and self.params.stop_inside):
            self.steps_in_zone = 0
            return in_zone
        self.steps_in_zone += 1
        iy, ix = (int(v) for v in self.world.frame.to_cell(pose[:2]))
        return bool(self.inner_view_points[iy, ix]) or self.steps_in_zone > self.params.settle_steps

    def _target_field(self) -> np.ndarray:
        """Geodesic distance to the current target over the cells seen when it was planned."""
        if self._cost_field is None:
            target_mask = _one_hot(self._passable_at_plan.shape, self.target)
            # in cells, then metres: how the demonstrators always rounded (navllm.sim.grid)
            self._cost_field = distance_field(self._passable_at_plan, target_mask) \
                * self.world.frame.cell_size
        return self._cost_field

    def _maybe_queue_imperfection(self, collision_mask: np.ndarray) -> None:
        imp, rng = self.imp, self.rng
        u = rng.random(4)
        if collision_mask[MOVE_FORWARD] and u[3] < imp.press_blocked_prob:
            # 1..max_presses from the same uniform (u[3] / p is uniform on [0, 1) given the draw),
            # so the stream, and with press_blocked_prob 0 every demo, stays as it was
            self.presses_left = 1 + int(u[3] / imp.press_blocked_prob * imp.max_presses)
            return
        if u[0] < imp.look_pair_prob:
            self.queue.extend([LOOK_UP, LOOK_DOWN] if rng.random() < 0.5 else [LOOK_DOWN, LOOK_UP])
        elif u[1] < imp.hesitation_prob:
            self.queue.extend([TURN_LEFT, TURN_RIGHT] if rng.random() < 0.5
                              else [TURN_RIGHT, TURN_LEFT])
        elif u[2] < imp.extra_look_around_prob and not self.goal_seen:
            lo, hi = imp.extra_look_around_turns
            n = int(rng.integers(lo, hi + 1))
            self.queue.extend([TURN_LEFT if rng.random() < 0.5 else TURN_RIGHT] * n)

    def _needs_plan(self, pose: np.ndarray) -> bool:
        if self.path_xy is None or self.steps_since_plan >= self.params.replan_every:
            return True
        if self.mode == "goal":
            return False
        if self.target is None:
            return True
        reached = np.hypot(*(self.world.frame.to_world(np.array(self.target)) - pose[:2]))
        if reached <= self.params.frontier_reached_distance:
            self._blacklist_around(self.target)
            return True
        return not self._frontier()[self.target]

    def _frontier(self) -> np.ndarray:
        return frontier_mask(self.seen, self.world.navigable & self.seen,
                             self.params.frontier_min_cells) & ~self.blacklist

    def _blacklist_around(self, cell: tuple[int, int], radius: float = 0.5) -> None:
        rr, cc = np.ogrid[: self.blacklist.shape[0], : self.blacklist.shape[1]]
        r = radius / self.world.frame.cell_size
        self.blacklist |= (rr - cell[0]) ** 2 + (cc - cell[1]) ** 2 <= r * r

    def _plan(self, pose: np.ndarray, passable: np.ndarray) -> None:
        self.steps_since_plan = 0
        previous_target, previous_mode = self.target, self.mode
        frame = self.world.frame
        agent_cell = tuple(frame.to_cell(pose[:2]))
        # in cells, then metres: how the demonstrators always rounded (navllm.sim.grid)
        from_agent = distance_field(passable, _one_hot(passable.shape, agent_cell)) * frame.cell_size
        target = None
        if self.goal_seen:
            target = self._goal_target(from_agent)
            self.mode = "goal" if target is not None else "explore"
        if target is None:
            target = self._frontier_target(pose, from_agent)
        self.target = target
        if target is None:
            self.path_xy = None
            return
        moved = previous_target is None or np.hypot(*np.subtract(target, previous_target)) \
            * frame.cell_size > 0.5
        if moved or self.mode != previous_mode:
            self.follower.reset()
        path = descend(from_agent, target)[::-1]
        self.path_xy = frame.to_world(np.array(path)) if len(path) >= 2 else None
        if self.path_xy is None:
            if self.mode == "explore":
                self._blacklist_around(target)
            return
        self._cost_field, self._passable_at_plan = None, passable

    def _goal_target(self, from_agent: np.ndarray) -> tuple[int, int] | None:
        for region in (self.inner_view_points, self.view_points):
            reachable = region & self.seen & np.isfinite(from_agent)
            if reachable.any():
                d = np.where(reachable, from_agent, np.inf)
                return tuple(int(i) for i in np.unravel_index(np.argmin(d), d.shape))
        return None

    def _frontier_target(self, pose: np.ndarray, from_agent: np.ndarray) -> tuple[int, int] | None:
        p = self.params
        frontier = self._frontier() & np.isfinite(from_agent) & (from_agent >= p.frontier_min_distance)
        if not frontier.any():
            return None
        labels, n = frontier_clusters(frontier)
        idx = np.arange(1, n + 1)
        # Nearest cell of every cluster, and its distance.
        d = np.where(frontier, from_agent, np.inf)
        nearest_d = ndimage.minimum(d, labels, idx)
        nearest_pos = ndimage.minimum_position(d, labels, idx)
        cost = np.asarray(nearest_d, dtype=np.float64)
        if p.frontier_choice == "promising":
            sizes = ndimage.sum(frontier, labels, idx) * self.world.frame.cell_size
            centres = self.world.frame.to_world(np.array(nearest_pos))
            bearing = np.arctan2(centres[:, 1] - pose[1], centres[:, 0] - pose[0])
            turn = np.abs(wrap_angle(bearing - pose[2]))
            cost = cost - p.promising_size_weight * np.minimum(sizes, 2.0) \
                + p.promising_heading_weight * turn
            if self.goal_seen:  # the goal was spotted but is not reachable yet: head its way
                goal_xy = self.world.frame.to_world(np.argwhere(self.goal_object & self.seen)).mean(0)
                cost = cost + np.hypot(centres[:, 0] - goal_xy[0], centres[:, 1] - goal_xy[1])
        choice = int(np.argmin(cost))
        if self.imperfect and n > 1 and self.rng.random() < self.imp.detour_prob:
            choice = int(self.rng.integers(n))
        return tuple(int(i) for i in nearest_pos[choice])


def _best_cell_near(field: np.ndarray, frame: GridFrame, xy: np.ndarray) -> tuple[int, int] | None:
    """The agent's cell, or if the field is inf there, the lowest finite cell within two."""
    r, c = (int(v) for v in frame.to_cell(np.asarray(xy, dtype=np.float64)))
    h, w = field.shape
    if 0 <= r < h and 0 <= c < w and np.isfinite(field[r, c]):
        return r, c
    r0, r1, c0, c1 = max(r - 2, 0), min(r + 3, h), max(c - 2, 0), min(c + 3, w)
    patch = field[r0:r1, c0:c1]
    if patch.size == 0 or not np.isfinite(patch).any():
        return None
    i, j = np.unravel_index(np.argmin(patch), patch.shape)
    return r0 + int(i), c0 + int(j)


def _one_hot(shape: tuple[int, int], cell: tuple[int, int]) -> np.ndarray:
    mask = np.zeros(shape, dtype=bool)
    mask[cell] = True
    return mask


def make_policy(source: str, world: DemoWorld, goal_category: int, params: ExplorerParams,
                rng: np.random.Generator):
    if source == "shortest_path":
        return ShortestPathPolicy(world, goal_category, params)
    if source == "frontier":
        return MapExplorerPolicy(world, goal_category, params, rng, initial_spin=False,
                                 imperfect=False)
    if source == "human_like":
        return MapExplorerPolicy(world, goal_category, params, rng, initial_spin=True,
                                 imperfect=True)
    raise ValueError(f"unknown demos.source {source!r}; expected one of {SOURCES}")
