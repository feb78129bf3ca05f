"""Procedural homes: rooms on a grid, walls with doorways, furniture made of primitive parts.

`generate_home(seed, home_cfg)` is a pure function of (seed, home_cfg). Everything is axis-aligned
(objects rotate by multiples of 90 deg), so every obstacle footprint is an axis-aligned box and
`Home.obstacles` (walls + object footprints, one AABB per row) is the single source of collision truth
for the agent, the navigation grid and the demonstrators. A `Home` can also be built by hand
(see `box_object` and `walls_around`) for tests with known geometry.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from navllm.sim.categories import BED, CHAIR, OTHER, PLANT, SOFA, TOILET, TV_MONITOR

AABB = tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax) in metres
RGBA = tuple[float, float, float, float]


@dataclass(frozen=True)
class Part:
    """One rendered primitive. `half_extents` is (hx, hy, hz) for a box; a cylinder (z axis) has
    radius hx and length 2*hz; a sphere has radius hx. Positions are world coordinates (z up)."""
    shape: str  # "box" | "cylinder" | "sphere"
    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    rgba: RGBA

    def __post_init__(self):
        if self.shape not in ("box", "cylinder", "sphere"):
            raise ValueError(f"Part.shape={self.shape!r}: expected 'box', 'cylinder' or 'sphere'")


@dataclass
class HomeObject:
    """A piece of furniture: its category (0..5 goal, 6 OTHER), kind ('chair', 'table', ...),
    room index and parts. `footprint` is the xy bounding box of the parts (the obstacle)."""
    category: int
    kind: str
    room: int
    parts: list[Part]
    footprint: AABB = None

    def __post_init__(self):
        if self.footprint is None:
            self.footprint = _parts_footprint(self.parts)

    @property
    def center(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.footprint
        return (0.5 * (x0 + x1), 0.5 * (y0 + y1))


@dataclass
class Room:
    index: int
    kind: str  # "living_room", "bedroom", ...
    bounds: AABB  # interior (inside the walls)
    floor_rgba: RGBA = (0.6, 0.55, 0.5, 1.0)
    wall_rgba: RGBA = (0.85, 0.85, 0.8, 1.0)


@dataclass
class Wall:
    bounds: AABB
    height: float = 2.5
    rgba: RGBA = (0.85, 0.85, 0.8, 1.0)


@dataclass
class Home:
    """A home: rooms, walls and objects. `obstacles` = walls then object footprints, as an (N, 4)
    array of AABBs; `seed` is None for hand-built homes."""
    rooms: list[Room]
    walls: list[Wall]
    objects: list[HomeObject]
    seed: int | None = None
    wall_height: float = 2.5
    doors: list[AABB] = field(default_factory=list)  # the doorway gaps, for plots
    _cache: dict = field(default_factory=dict, repr=False, compare=False)  # NavGrids etc.

    @property
    def obstacles(self) -> np.ndarray:
        if "obstacles" not in self._cache:
            boxes = [w.bounds for w in self.walls] + [o.footprint for o in self.objects]
            self._cache["obstacles"] = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        return self._cache["obstacles"]

    @property
    def bounds(self) -> AABB:
        boxes = [w.bounds for w in self.walls] + [r.bounds for r in self.rooms]
        b = np.asarray(boxes, dtype=np.float64)
        return (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max()))

    def instances(self, category: int) -> list[HomeObject]:
        return [o for o in self.objects if o.category == category]

    def categories(self) -> list[int]:
        """Goal categories (0..5) present in the home, sorted."""
        return sorted({o.category for o in self.objects if 0 <= o.category < OTHER})


# ----------------------------------------------------------------------------- hand-built helpers

def box_object(category: int, footprint: AABB, height: float, rgba: RGBA = (0.5, 0.5, 0.5, 1.0),
               kind: str = "box", room: int = 0) -> HomeObject:
    """A single-box object standing on the floor over `footprint`."""
    x0, y0, x1, y1 = footprint
    part = Part("box", ((x0 + x1) / 2, (y0 + y1) / 2, height / 2), ((x1 - x0) / 2, (y1 - y0) / 2, height / 2), rgba)
    return HomeObject(category, kind, room, [part], footprint=tuple(map(float, footprint)))


def walls_around(bounds: AABB, thickness: float = 0.1, height: float = 2.5,
                 rgba: RGBA = (0.85, 0.85, 0.8, 1.0)) -> list[Wall]:
    """Four walls enclosing the interior `bounds` (their inner faces lie on the bounds)."""
    x0, y0, x1, y1 = bounds
    t = thickness
    return [Wall((x0 - t, y0 - t, x1 + t, y0), height, rgba), Wall((x0 - t, y1, x1 + t, y1 + t), height, rgba),
            Wall((x0 - t, y0, x0, y1), height, rgba), Wall((x1, y0, x1 + t, y1), height, rgba)]


# ----------------------------------------------------------------------------- furniture recipes
# Each recipe returns parts in a local frame: footprint [-W/2, W/2] x [-D/2, D/2], floor at z = 0,
# the object's front facing +y (its back at -y goes against a wall).

def _rgba(rgb, rng, jitter=0.06) -> RGBA:
    c = np.clip(np.asarray(rgb) + rng.uniform(-jitter, jitter, 3), 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]), 1.0)


def _pick(rng, options):
    return options[int(rng.integers(len(options)))]


WOODS = [(0.55, 0.38, 0.22), (0.4, 0.26, 0.15), (0.7, 0.55, 0.38), (0.3, 0.2, 0.12)]
FABRICS = [(0.6, 0.15, 0.15), (0.2, 0.3, 0.6), (0.3, 0.5, 0.3), (0.55, 0.5, 0.45), (0.35, 0.35, 0.38),
           (0.7, 0.6, 0.3), (0.45, 0.25, 0.45)]
WHITES = [(0.95, 0.95, 0.95), (0.92, 0.9, 0.85), (0.85, 0.88, 0.9)]


def _box(x, y, z, hx, hy, hz, rgba) -> Part:
    return Part("box", (x, y, z), (hx, hy, hz), rgba)


def _chair(rng):
    w, d = rng.uniform(0.42, 0.55), rng.uniform(0.42, 0.55)
    seat_h, back_h = rng.uniform(0.42, 0.48), rng.uniform(0.35, 0.5)
    frame, cushion = _rgba(_pick(rng, WOODS), rng), _rgba(_pick(rng, FABRICS), rng)
    leg_h = seat_h - 0.05
    parts = [_box(0, 0, seat_h - 0.025, w / 2, d / 2, 0.025, cushion),
             _box(0, -d / 2 + 0.025, seat_h + back_h / 2, w / 2, 0.025, back_h / 2, frame)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_box(sx * (w / 2 - 0.02), sy * (d / 2 - 0.02), leg_h / 2, 0.02, 0.02, leg_h / 2, frame))
    return parts


def _sofa(rng):
    w, d, arm = rng.uniform(1.5, 2.2), rng.uniform(0.8, 0.95), 0.18
    fabric = _pick(rng, FABRICS)
    body, cushion = _rgba(fabric, rng, 0.03), _rgba(np.asarray(fabric) * 1.15, rng, 0.03)
    sd = (d - 0.2) / 2  # seat half depth (in front of the back)
    return [_box(0, 0.1, 0.19, w / 2 - arm, sd, 0.19, body),
            _box(0, 0.1, 0.42, w / 2 - arm - 0.02, sd - 0.03, 0.05, cushion),
            _box(0, -d / 2 + 0.1, 0.425, w / 2, 0.1, 0.425, body),
            _box(-(w / 2 - arm / 2), 0.1, 0.3, arm / 2, sd, 0.3, body),
            _box(w / 2 - arm / 2, 0.1, 0.3, arm / 2, sd, 0.3, body)]


def _plant(rng):
    r_pot, h_pot = rng.uniform(0.13, 0.22), rng.uniform(0.28, 0.45)
    r_leaf = rng.uniform(max(r_pot + 0.05, 0.22), 0.38)
    pot = _rgba(_pick(rng, [(0.7, 0.35, 0.2), (0.9, 0.9, 0.88), (0.25, 0.25, 0.28), (0.5, 0.4, 0.3)]), rng)
    leaf = _rgba(_pick(rng, [(0.15, 0.5, 0.15), (0.25, 0.6, 0.2), (0.1, 0.4, 0.2)]), rng, 0.05)
    z_leaf = h_pot + 0.8 * r_leaf
    return [Part("cylinder", (0, 0, h_pot / 2), (r_pot, r_pot, h_pot / 2), pot),
            Part("sphere", (0, 0, z_leaf), (r_leaf, r_leaf, r_leaf), leaf),
            Part("sphere", (0, 0, z_leaf + 0.7 * r_leaf), (0.6 * r_leaf,) * 3, _rgba(leaf[:3], rng, 0.04))]


def _bed(rng):
    w, d = _pick(rng, [rng.uniform(0.95, 1.1), rng.uniform(1.4, 1.8)]), rng.uniform(1.95, 2.15)
    head_t, head_h = 0.08, rng.uniform(0.9, 1.2)
    wood = _rgba(_pick(rng, WOODS), rng)
    sheet, blanket = _rgba(_pick(rng, WHITES), rng, 0.03), _rgba(_pick(rng, FABRICS), rng)
    y0 = -d / 2 + head_t  # mattress starts in front of the headboard
    ml = d / 2 - y0
    parts = [_box(0, -d / 2 + head_t / 2, head_h / 2, w / 2, head_t / 2, head_h / 2, wood),
             _box(0, y0 + ml / 2, 0.15, w / 2, ml / 2, 0.15, wood),
             _box(0, y0 + ml / 2, 0.41, w / 2 - 0.03, ml / 2 - 0.03, 0.11, sheet),
             _box(0, y0 + 0.45 + (ml - 0.45) / 2, 0.535, w / 2 - 0.02, (ml - 0.45) / 2 - 0.02, 0.015, blanket)]
    n_pillows = 2 if w > 1.3 else 1
    pw = (w - 0.2) / n_pillows
    for i in range(n_pillows):
        parts.append(_box(-w / 2 + 0.1 + pw * (i + 0.5), y0 + 0.22, 0.57, pw / 2 - 0.04, 0.15, 0.05, sheet))
    return parts


def _toilet(rng):
    w, d = rng.uniform(0.38, 0.45), rng.uniform(0.62, 0.72)
    white = _rgba(_pick(rng, WHITES), rng, 0.03)
    r = min(w / 2, (d - 0.2) / 2)
    yb = -d / 2 + 0.2 + r
    return [_box(0, -d / 2 + 0.1, 0.58, w / 2, 0.1, 0.22, white),  # tank
            _box(0, -d / 2 + 0.2 + 0.05, 0.1, 0.12, 0.15, 0.1, white),  # pedestal
            Part("cylinder", (0, yb, 0.28), (r, r, 0.12), white),  # bowl
            Part("cylinder", (0, yb, 0.415), (r, r, 0.015), _rgba(_pick(rng, WHITES), rng, 0.05))]  # seat


def _tv_monitor(rng):
    w, d, hc = rng.uniform(0.9, 1.6), rng.uniform(0.35, 0.45), rng.uniform(0.4, 0.55)
    sw = w * rng.uniform(0.75, 0.95)
    sh = sw * 0.58
    cab = _rgba(_pick(rng, WOODS + [(0.15, 0.15, 0.15), (0.9, 0.9, 0.9)]), rng)
    frame = _rgba((0.08, 0.08, 0.09), rng, 0.03)
    glow = _rgba(_pick(rng, [(0.15, 0.2, 0.35), (0.2, 0.25, 0.3), (0.1, 0.15, 0.25)]), rng, 0.05)
    ys = -d / 2 + 0.12
    zs = hc + 0.08 + sh / 2
    return [_box(0, 0, hc / 2, w / 2, d / 2, hc / 2, cab),  # cabinet
            _box(0, ys, hc + 0.04, 0.04, 0.03, 0.04, frame),  # neck
            _box(0, ys, zs, sw / 2, 0.025, sh / 2, frame),  # bezel
            _box(0, ys + 0.03, zs, sw / 2 - 0.03, 0.005, sh / 2 - 0.03, glow)]  # screen


def _table(rng):
    w, d, h = rng.uniform(0.8, 1.5), rng.uniform(0.6, 0.95), rng.uniform(0.72, 0.78)
    wood = _rgba(_pick(rng, WOODS + [(0.9, 0.9, 0.88)]), rng)
    parts = [_box(0, 0, h - 0.02, w / 2, d / 2, 0.02, wood)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_box(sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), (h - 0.04) / 2, 0.025, 0.025, (h - 0.04) / 2, wood))
    return parts


def _cabinet(rng):
    w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.6, 1.2)
    body = _rgba(_pick(rng, WOODS + WHITES), rng)
    handle = _rgba((0.6, 0.6, 0.62), rng, 0.03)
    return [_box(0, 0, h / 2, w / 2, d / 2, h / 2, body),
            _box(-0.06, d / 2 + 0.005, h * 0.6, 0.01, 0.005, 0.06, handle),
            _box(0.06, d / 2 + 0.005, h * 0.6, 0.01, 0.005, 0.06, handle)]


def _shelf(rng):
    w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.3, 0.4), rng.uniform(1.2, 1.9)
    wood = _rgba(_pick(rng, WOODS + WHITES), rng)
    parts = [_box(-w / 2 + 0.015, 0, h / 2, 0.015, d / 2, h / 2, wood), _box(w / 2 - 0.015, 0, h / 2, 0.015, d / 2, h / 2, wood),
             _box(0, -d / 2 + 0.01, h / 2, w / 2, 0.01, h / 2, wood)]
    for i in range(4):
        parts.append(_box(0, 0, 0.02 + i * (h - 0.04) / 3, w / 2 - 0.03, d / 2, 0.015, wood))
    book = _rgba(_pick(rng, FABRICS), rng)
    parts.append(_box(-w / 6, 0, 0.04 + (h - 0.04) / 3 + 0.12, w / 5, d / 2 - 0.04, 0.11, book))
    return parts


def _counter(rng):
    w, d = rng.uniform(1.2, 2.0), rng.uniform(0.55, 0.65)
    body, top = _rgba(_pick(rng, WOODS + WHITES), rng), _rgba(_pick(rng, [(0.3, 0.3, 0.3), (0.8, 0.8, 0.78)]), rng)
    return [_box(0, 0, 0.43, w / 2, d / 2, 0.43, body), _box(0, 0.01, 0.885, w / 2, d / 2 + 0.01, 0.025, top)]


# kind -> (category, recipe, placement): "wall" = back flush against a wall, "free" = anywhere
FURNITURE = {
    "chair": (CHAIR, _chair, "free"), "sofa": (SOFA, _sofa, "wall"), "plant": (PLANT, _plant, "any"),
    "bed": (BED, _bed, "wall"), "toilet": (TOILET, _toilet, "wall"), "tv_monitor": (TV_MONITOR, _tv_monitor, "wall"),
    "table": (OTHER, _table, "free"), "cabinet": (OTHER, _cabinet, "wall"), "shelf": (OTHER, _shelf, "wall"),
    "counter": (OTHER, _counter, "wall"),
}

# room kind -> (required goal objects, optional goal objects, distractor kinds)
ROOM_CONTENTS = {
    "living_room": (["sofa", "tv_monitor"], ["plant", "chair", "plant", "chair"], ["table", "shelf", "cabinet"]),
    "bedroom": (["bed"], ["chair", "plant", "tv_monitor"], ["cabinet", "shelf", "table"]),
    "bathroom": (["toilet"], ["plant"], ["cabinet", "shelf"]),
    "kitchen": (["chair"], ["plant", "chair"], ["counter", "table", "cabinet"]),
    "dining_room": (["chair", "chair"], ["plant", "chair", "tv_monitor"], ["table", "cabinet"]),
    "office": (["chair", "tv_monitor"], ["plant", "chair"], ["table", "shelf"]),
}
CORE_ROOMS = ["living_room", "bedroom", "bathroom"]
EXTRA_ROOMS = ["kitchen", "dining_room", "bedroom", "office", "bathroom", "living_room"]

FLOORS = [(0.6, 0.45, 0.3), (0.75, 0.65, 0.5), (0.5, 0.5, 0.52), (0.8, 0.8, 0.78), (0.45, 0.35, 0.3),
          (0.55, 0.6, 0.65), (0.7, 0.6, 0.55)]
WALLS = [(0.9, 0.88, 0.82), (0.8, 0.85, 0.9), (0.88, 0.8, 0.75), (0.8, 0.88, 0.8), (0.92, 0.92, 0.92),
         (0.85, 0.78, 0.85)]

CLEARANCE = 0.55  # free gap kept around every object (> agent diameter 0.36, so nothing gets sealed off)


def _transform(parts: list[Part], k: int, cx: float, cy: float) -> list[Part]:
    """Rotate local parts by k * 90 deg counter-clockwise, then translate to (cx, cy)."""
    out = []
    for p in parts:
        x, y, z = p.center
        hx, hy, hz = p.half_extents
        rx, ry = [(x, y), (-y, x), (-x, -y), (y, -x)][k % 4]
        if k % 2 and p.shape == "box":
            hx, hy = hy, hx
        out.append(Part(p.shape, (cx + rx, cy + ry, z), (hx, hy, hz), p.rgba))
    return out


def _parts_footprint(parts: list[Part]) -> AABB:
    c = np.array([p.center for p in parts])
    h = np.array([p.half_extents for p in parts])
    return (float((c[:, 0] - h[:, 0]).min()), float((c[:, 1] - h[:, 1]).min()),
            float((c[:, 0] + h[:, 0]).max()), float((c[:, 1] + h[:, 1]).max()))


def _overlaps(a: AABB, b: AABB, gap: float = 0.0) -> bool:
    return a[0] < b[2] + gap and b[0] < a[2] + gap and a[1] < b[3] + gap and b[1] < a[3] + gap


def _place(kind: str, room: Room, taken: list[AABB], keep_clear: list[AABB], rng, tries: int) -> HomeObject | None:
    """Rejection-sample a pose for one object in `room`; None if it does not fit."""
    category, recipe, placement = FURNITURE[kind]
    x0, y0, x1, y1 = room.bounds
    for _ in range(tries):
        local = recipe(rng)
        lx0, ly0, lx1, ly1 = _parts_footprint(local)
        w, d = lx1 - lx0, ly1 - ly0  # local footprint sizes (recipes are centred, so -lx0 == lx1)
        mode = placement if placement != "any" else ("wall" if rng.random() < 0.6 else "free")
        if mode == "wall":
            side = int(rng.integers(4))  # 0 south, 1 east, 2 north, 3 west: front faces into the room
            k = [0, 1, 2, 3][side]
            along = (x0 + w / 2, x1 - w / 2) if side in (0, 2) else (y0 + w / 2, y1 - w / 2)
            if along[0] > along[1]:
                continue
            a = rng.uniform(*along)
            # put the back face (local y = ly0) on the wall's inner face
            cx, cy = {0: (a, y0 - ly0), 1: (x1 + ly0, a), 2: (a, y1 + ly0), 3: (x0 - ly0, a)}[side]
        else:
            k = int(rng.integers(4))
            ex, ey = (w, d) if k % 2 == 0 else (d, w)
            lo_x, hi_x = x0 + CLEARANCE + ex / 2, x1 - CLEARANCE - ex / 2
            lo_y, hi_y = y0 + CLEARANCE + ey / 2, y1 - CLEARANCE - ey / 2
            if lo_x > hi_x or lo_y > hi_y:
                continue
            cx, cy = rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y)
        parts = _transform(local, k, cx, cy)
        fp = _parts_footprint(parts)
        inside = fp[0] >= x0 - 1e-9 and fp[1] >= y0 - 1e-9 and fp[2] <= x1 + 1e-9 and fp[3] <= y1 + 1e-9
        if inside and not any(_overlaps(fp, t, CLEARANCE) for t in taken) \
                and not any(_overlaps(fp, z) for z in keep_clear):
            return HomeObject(category, kind, room.index, parts, fp)
    return None


def _layout(n: int, rng) -> tuple[int, int, list[tuple[int, int]], list[tuple]]:
    """Choose a rows x cols grid, a connected set of n cells, and the doorways (a random spanning
    tree of the cells plus a few extra loops)."""
    shapes = [(r, c) for r in range(1, 4) for c in range(1, 5) if r * c >= n > r * c - c and r <= c]
    rows, cols = shapes[int(rng.integers(len(shapes)))]
    if rng.random() < 0.5:
        rows, cols = cols, rows
    cells = [(int(rng.integers(rows)), int(rng.integers(cols)))]
    doors = []
    while len(cells) < n:  # grow a connected set; each new cell gets a door to the cell it grew from
        frontier = [((r + dr, c + dc), (r, c)) for r, c in cells for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                    if 0 <= r + dr < rows and 0 <= c + dc < cols and (r + dr, c + dc) not in cells]
        new, parent = frontier[int(rng.integers(len(frontier)))]
        cells.append(new)
        doors.append(tuple(sorted((new, parent))))
    for a in cells:  # extra doors make loops (several routes between rooms)
        for b in cells:
            if a < b and abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 and (a, b) not in doors and rng.random() < 0.25:
                doors.append((a, b))
    return rows, cols, cells, doors


def generate_home(seed: int, home_cfg) -> Home:
    """A procedural home, a pure function of (seed, home_cfg). home_cfg keys: rooms [lo, hi],
    room_size [lo, hi] (m), wall_height, wall_thickness, door_width, distractors_per_room [lo, hi]."""
    lo, hi = (int(v) for v in home_cfg["rooms"])
    if not 1 <= lo <= hi <= 12:
        raise ValueError(f"sim.home.rooms={[lo, hi]}: expected an inclusive range 1 <= lo <= hi <= 12")
    s_lo, s_hi = (float(v) for v in home_cfg["room_size"])
    door_w, t, wall_h = float(home_cfg["door_width"]), float(home_cfg["wall_thickness"]), float(home_cfg["wall_height"])
    if s_lo < door_w + 1.0 or s_lo > s_hi:
        raise ValueError(f"sim.home.room_size={[s_lo, s_hi]}: need door_width + 1 m ({door_w + 1.0}) <= lo <= hi")
    d_lo, d_hi = (int(v) for v in home_cfg["distractors_per_room"])
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6E61766C]))  # "navl"

    n = int(rng.integers(lo, hi + 1))
    rows, cols, cells, doors = _layout(n, rng)
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(s_lo, s_hi, cols))])  # grid lines
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(s_lo, s_hi, rows))])

    # Room kinds: the core rooms first (the smallest cell gets the bathroom), then extras.
    kinds = list(rng.permutation(CORE_ROOMS))[:n] if n < len(CORE_ROOMS) else list(CORE_ROOMS)
    kinds += [_pick(rng, EXTRA_ROOMS) for _ in range(n - len(kinds))]
    area = {cell: (xs[cell[1] + 1] - xs[cell[1]]) * (ys[cell[0] + 1] - ys[cell[0]]) for cell in cells}
    order = sorted(cells, key=lambda cell: (area[cell], cell))
    kind_of = {}
    if "bathroom" in kinds:
        kind_of[order.pop(0)] = "bathroom"
        kinds.remove("bathroom")
    for cell, kind in zip(rng.permutation(len(order)), rng.permutation(kinds)):
        kind_of[order[int(cell)]] = str(kind)

    rooms, index = [], {}
    for i, (r, c) in enumerate(sorted(cells)):
        index[(r, c)] = i
        bounds = (xs[c] + t / 2, ys[r] + t / 2, xs[c + 1] - t / 2, ys[r + 1] - t / 2)
        rooms.append(Room(i, kind_of[(r, c)], tuple(float(v) for v in bounds),
                          _rgba(_pick(rng, FLOORS), rng, 0.04), _rgba(_pick(rng, WALLS), rng, 0.03)))

    # Walls along every cell edge of a used cell; shared edges with a door get a gap.
    walls, door_boxes = [], []
    for (r, c) in sorted(cells):
        room = rooms[index[(r, c)]]
        for dr, dc in ((0, -1), (0, 1), (-1, 0), (1, 0)):
            nb = (r + dr, c + dc)
            if nb in index and nb < (r, c):
                continue  # the shared edge was emitted from the other cell
            vertical = dc != 0
            if vertical:
                line, a0, a1 = xs[c + (dc > 0)], ys[r], ys[r + 1]
            else:
                line, a0, a1 = ys[r + (dr > 0)], xs[c], xs[c + 1]
            pieces = [(a0 - t / 2, a1 + t / 2)]
            if nb in index and tuple(sorted(((r, c), nb))) in doors:
                mid = rng.uniform(a0 + t / 2 + 0.3 + door_w / 2, a1 - t / 2 - 0.3 - door_w / 2)
                pieces = [(a0 - t / 2, mid - door_w / 2), (mid + door_w / 2, a1 + t / 2)]
                gap = (mid - door_w / 2, mid + door_w / 2)
                door_boxes.append((line - t / 2, gap[0], line + t / 2, gap[1]) if vertical
                                  else (gap[0], line - t / 2, gap[1], line + t / 2))
            for p0, p1 in pieces:
                box = (line - t / 2, p0, line + t / 2, p1) if vertical else (p0, line - t / 2, p1, line + t / 2)
                walls.append(Wall(tuple(float(v) for v in box), wall_h, room.wall_rgba))

    # Keep doorways clear: a zone reaching 0.9 m into both rooms that no furniture may overlap.
    keep_clear = []
    for x0, y0, x1, y1 in door_boxes:
        if x1 - x0 < y1 - y0:  # vertical wall: the doorway spans y, its zone reaches along x
            keep_clear.append((x0 - 0.9, y0 - 0.1, x1 + 0.9, y1 + 0.1))
        else:
            keep_clear.append((x0 - 0.1, y0 - 0.9, x1 + 0.1, y1 + 0.9))
    taken = []

    objects = []
    for room in rooms:
        required, optional, distractors = ROOM_CONTENTS[room.kind]
        extra = [optional[int(i)] for i in rng.permutation(len(optional))[: int(rng.integers(1, 3))]]
        n_dis = int(rng.integers(d_lo, d_hi + 1))
        wanted = [(k, 60) for k in required] + [(k, 15) for k in extra] + \
                 [(_pick(rng, distractors), 10) for _ in range(n_dis)]
        for kind, tries in wanted:
            obj = _place(kind, room, taken, keep_clear, rng, tries)
            if obj is not None:
                objects.append(obj)
                taken.append(obj.footprint)
    return Home(rooms, walls, objects, seed=int(seed), wall_height=wall_h,
                doors=[tuple(float(v) for v in b) for b in door_boxes])


_HOMES: dict = {}


def cached_home(seed: int, home_cfg) -> Home:
    """`generate_home` memoised per process (the env, episode sampler and demonstrators share it,
    and the Home caches its NavGrid)."""
    import json
    from omegaconf import DictConfig, OmegaConf

    plain = OmegaConf.to_container(home_cfg, resolve=True) if isinstance(home_cfg, DictConfig) else dict(home_cfg)
    key = (int(seed), json.dumps(plain, sort_keys=True))
    if key not in _HOMES:
        if len(_HOMES) > 64:  # bound memory in long sweeps
            _HOMES.pop(next(iter(_HOMES)))
        _HOMES[key] = generate_home(seed, home_cfg)
    return _HOMES[key]
