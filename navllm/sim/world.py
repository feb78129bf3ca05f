"""The rendered world: one pybullet DIRECT client holding a home's bodies, and the agent camera.

Bodies are visual-only (no collision shapes: collisions are the agent's own AABB test). One
getCameraImage call (TinyRenderer) gives RGB, the depth buffer and the segmentation mask; a numpy
lookup table maps body uid -> category for the semantic channel.

`shared_world(home, sim_cfg)`: the envs of one process that show the same home render through
one World (its scene is built once, and one client's data stays in the caches: four envs with
four clients of one home step ~2-5% slower than with one).
"""
from __future__ import annotations

import math
import os
import weakref

import numpy as np
import pybullet as pb

from navllm.sim.agent import Pose
from navllm.sim.categories import BACKGROUND
from navllm.sim.config import as_config
from navllm.sim.home import Home

NEAR, FAR = 0.05, 20.0  # clip planes (m); FAR beyond depth_max so the depth clip, not the frustum, bounds depth
FLOOR_MARGIN = 0.06  # m beyond a room's interior (half a 0.1 m wall plus overlap); no full-size ground: fill costs
CEILING_RGBA = (0.93, 0.93, 0.92, 1.0)
SHAPES = {"box": pb.GEOM_BOX, "cylinder": pb.GEOM_CYLINDER, "sphere": pb.GEOM_SPHERE}


def camera_vectors(heading: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward and up unit vectors of a camera yawed by `heading` (about +z, from +x) and pitched by
    `tilt` (positive up): the columns of Rz(heading) @ Ry(-tilt) applied to x (forward) and z (up)."""
    ch, sh, ct, st = math.cos(heading), math.sin(heading), math.cos(tilt), math.sin(tilt)
    forward = np.array([ch * ct, sh * ct, st])
    up = np.array([-ch * st, -sh * st, ct])
    return forward, up


class World:
    def __init__(self, sim_cfg):
        cfg = as_config(sim_cfg)
        self.height, self.width = (int(v) for v in cfg.image_size)
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"sim.image_size={list(cfg.image_size)}: expected [height, width] > 0")
        self.sensor_height = float(cfg.sensor_height)
        self.depth_min, self.depth_max = float(cfg.depth_min), float(cfg.depth_max)
        hfov = math.radians(float(cfg.hfov_deg))
        # pybullet takes the vertical FOV: tan(v/2) = tan(h/2) * H / W
        self.vfov_deg = math.degrees(2 * math.atan(math.tan(hfov / 2) * self.height / self.width))
        self.projection = pb.computeProjectionMatrixFOV(self.vfov_deg, self.width / self.height, NEAR, FAR)
        self.client: int | None = None
        self._pid = None
        self.home: Home | None = None
        self._lut = np.full(1, BACKGROUND, np.int8)

    def _connect(self):
        if self.client is None or self._pid != os.getpid():  # never reuse a client across fork
            self.client = pb.connect(pb.DIRECT)
            self._pid, self.home = os.getpid(), None  # a new client is empty: load() must build

    def load(self, home: Home) -> None:
        """Build `home` (a no-op if it is the one already loaded)."""
        self._connect()
        if home is self.home:
            return
        c = self.client
        pb.resetSimulation(physicsClientId=c)
        shapes: dict = {}

        def body(shape, center, half, rgba):
            key = (shape, tuple(half), tuple(rgba))
            if key not in shapes:
                kw = {"halfExtents": list(half)} if shape == "box" else {"radius": half[0]}
                if shape == "cylinder":
                    kw["length"] = 2 * half[2]
                shapes[key] = pb.createVisualShape(SHAPES[shape], rgbaColor=list(rgba), physicsClientId=c, **kw)
            return pb.createMultiBody(0, -1, shapes[key], list(center), physicsClientId=c)

        x0, y0, x1, y1 = home.bounds
        cx, cy, hx, hy = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
        body("box", (cx, cy, home.wall_height + 0.02), (hx, hy, 0.02), CEILING_RGBA)
        for r in home.rooms:  # floors reach under half the walls, so doorways have a floor too
            rx0, ry0, rx1, ry1 = r.bounds
            body("box", ((rx0 + rx1) / 2, (ry0 + ry1) / 2, -0.005),
                 ((rx1 - rx0) / 2 + FLOOR_MARGIN, (ry1 - ry0) / 2 + FLOOR_MARGIN, 0.005), r.floor_rgba)
        for w in home.walls:
            wx0, wy0, wx1, wy1 = w.bounds
            body("box", ((wx0 + wx1) / 2, (wy0 + wy1) / 2, w.height / 2), ((wx1 - wx0) / 2, (wy1 - wy0) / 2, w.height / 2), w.rgba)
        categories = {}
        for obj in home.objects:
            for part in obj.parts:
                categories[body(part.shape, part.center, part.half_extents, part.rgba)] = obj.category
        lut = np.full(max(categories, default=0) + 2, BACKGROUND, np.int8)  # index = uid + 1 (uid -1 = nothing)
        for uid, cat in categories.items():
            lut[uid + 1] = cat
        self._lut, self.home = lut, home

    def view_matrix(self, pose: Pose):
        eye = np.array([pose.x, pose.y, self.sensor_height])
        forward, up = camera_vectors(pose.heading, pose.tilt)
        return pb.computeViewMatrix(eye.tolist(), (eye + forward).tolist(), up.tolist())

    def raw_image(self, pose: Pose):
        """The bare getCameraImage call (what the benchmark times as raw_render)."""
        return pb.getCameraImage(self.width, self.height, self.view_matrix(pose), self.projection,
                                 shadow=0, lightDirection=[0.4, 0.3, 1.0], renderer=pb.ER_TINY_RENDERER,
                                 physicsClientId=self.client)

    def render(self, pose: Pose, semantic: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(rgb uint8 (H, W, 3), depth float32 (H, W, 1) in [0, 1] over depth_min..depth_max,
        semantic int8 (H, W, 1), or None when `semantic` is False) from the agent camera at `pose`."""
        if self.home is None:
            raise RuntimeError("World.render called before World.load(home)")
        _, _, rgba, zbuf, seg = self.raw_image(pose)
        rgb = np.ascontiguousarray(rgba[..., :3])
        z = FAR * NEAR / (FAR - (FAR - NEAR) * zbuf)  # OpenGL depth buffer -> metres along the optical axis
        depth = (np.clip(z, self.depth_min, self.depth_max) - self.depth_min) / (self.depth_max - self.depth_min)
        depth = depth.astype(np.float32)[..., None]
        if not semantic:
            return rgb, depth, None
        labels = self._lut[np.minimum(seg + 1, len(self._lut) - 1)]
        return rgb, depth, labels[..., None]

    def close(self) -> None:
        if self.client is not None and self._pid == os.getpid():
            try:
                pb.disconnect(physicsClientId=self.client)
            except pb.error:
                pass
        self.client, self.home = None, None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass



# One World per (home, camera) in this process, alive while some env holds it (a World closes its
# client when it is collected). The World holds its Home, so no other Home can take the id in
# the key while the entry lives.
_SHARED: "weakref.WeakValueDictionary[tuple, World]" = weakref.WeakValueDictionary()


def shared_world(home: Home, sim_cfg) -> World:
    """This process's World showing `home` with this camera (built on first use)."""
    cfg = as_config(sim_cfg)
    key = (id(home), tuple(int(v) for v in cfg.image_size), float(cfg.hfov_deg), float(cfg.sensor_height),
           float(cfg.depth_min), float(cfg.depth_max))
    world = _SHARED.get(key)
    if world is None:
        world = _SHARED[key] = World(cfg)
    world.load(home)  # a no-op when built; builds anew in a forked child (a new client)
    return world
