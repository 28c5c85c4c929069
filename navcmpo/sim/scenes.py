"""Procedural scene families, each a JSON-serialisable `SceneSpec` made from (family, seed).

Every obstacle stands on the floor, so its 2D footprint is its occupancy:
- box:      {"kind": "box", "center": [x, y], "size": [sx, sy], "yaw": a, "height": h, "color": [r, g, b], "role": ...}
- cylinder: {"kind": "cylinder", "center": [x, y], "radius": r, "height": h, "color": [r, g, b], "role": ...}

Families (DESIGN section 4), all enclosed by perimeter walls:
- cluttered-easy: a ~24 m square, sparse boxes, cylinders and L-shapes.
- cluttered-hard: the same area, dense clutter plus short wall segments.
- home:           a grid of rooms joined by doors (a spanning tree plus extra doors), furniture along walls.
- commercial:     a hall with blocks of long shelving aisles, pillars and counters.

Scenes from mesh / URDF / SDF files have the family `custom`: their spec has no obstacles but a
`source` (file, path, sha256, options, cache folder; navcmpo.sim.mesh_scenes builds their geometry).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from navcmpo.config import CUSTOM, FAMILIES, check_families

WALL_T = 0.2  # wall thickness, metres
WALL_H = 1.6
DOOR_W = (1.0, 1.3)
FAMILY_CODES = {**{name: i for i, name in enumerate(FAMILIES)}, CUSTOM: len(FAMILIES)}


@dataclass
class SceneSpec:
    family: str
    seed: int
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
    obstacles: list[dict] = field(default_factory=list)
    floor_color: tuple[float, float, float] = (0.6, 0.6, 0.6)
    texture_seed: int = 0
    source: dict | None = None  # a file scene's origin (family custom); None for generated scenes

    @property
    def name(self) -> str:
        """The file name of a file scene, family/seed of a generated one (for messages and results)."""
        return self.source["file"] if self.source else f"{self.family}/{self.seed}"

    def to_json(self) -> str:
        d = asdict(self)
        if d["source"] is None:
            del d["source"]  # generated specs serialise as they always did
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "SceneSpec":
        d = json.loads(text)
        d["bounds"] = tuple(d["bounds"])
        d["floor_color"] = tuple(d["floor_color"])
        return cls(**d)


def generate_scene(family: str, seed: int) -> SceneSpec:
    """The scene of `family` for `seed` (deterministic)."""
    check_families([family], allow_all=False)
    rng = np.random.default_rng([int(seed), FAMILY_CODES[family], 7])
    maker = {"cluttered-easy": _cluttered_easy, "cluttered-hard": _cluttered_hard,
             "home": _home, "commercial": _commercial}[family]
    bounds, obstacles = maker(rng)
    floor = tuple(float(c) for c in rng.uniform(0.35, 0.75, 3))
    return SceneSpec(family, int(seed), tuple(float(b) for b in bounds), obstacles, floor, int(rng.integers(2**31)))


# ---------------------------------------------------------------- primitives
def _color(rng) -> list[float]:
    return [round(float(c), 3) for c in rng.uniform(0.1, 0.95, 3)]


def _box(rng, cx, cy, sx, sy, h, yaw=0.0, role="clutter", color=None) -> dict:
    return {"kind": "box", "center": [float(cx), float(cy)], "size": [float(sx), float(sy)], "yaw": float(yaw),
            "height": float(h), "color": color or _color(rng), "role": role}


def _cyl(rng, cx, cy, r, h, role="clutter") -> dict:
    return {"kind": "cylinder", "center": [float(cx), float(cy)], "radius": float(r), "height": float(h),
            "color": _color(rng), "role": role}


def _wall(rng, x0, y0, x1, y1, color=None) -> dict:
    """An axis-aligned wall segment from (x0, y0) to (x1, y1)."""
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    sx = abs(x1 - x0) + WALL_T if x1 != x0 else WALL_T
    sy = abs(y1 - y0) + WALL_T if y1 != y0 else WALL_T
    return _box(rng, cx, cy, sx, sy, WALL_H, role="wall", color=color)


def _perimeter(rng, w, h) -> list[dict]:
    c = _color(rng)
    return [_wall(rng, 0, 0, w, 0, c), _wall(rng, 0, h, w, h, c), _wall(rng, 0, 0, 0, h, c), _wall(rng, w, 0, w, h, c)]


def _clutter_piece(rng, x, y) -> list[dict]:
    """One random obstacle: box, cylinder or an L-shaped compound of two boxes."""
    kind = rng.choice(3, p=[0.5, 0.3, 0.2])
    h = rng.uniform(0.4, 1.5)
    if kind == 0:
        return [_box(rng, x, y, rng.uniform(0.3, 1.4), rng.uniform(0.3, 1.4), h, rng.uniform(0, math.pi))]
    if kind == 1:
        return [_cyl(rng, x, y, rng.uniform(0.15, 0.55), h)]
    yaw, a, b, t = rng.uniform(0, 2 * math.pi), rng.uniform(0.8, 1.8), rng.uniform(0.8, 1.8), rng.uniform(0.2, 0.4)
    c, s, col = math.cos(yaw), math.sin(yaw), _color(rng)
    # Two arms sharing the corner at (x, y), rotated by yaw.
    return [_box(rng, x + c * a / 2, y + s * a / 2, a, t, h, yaw, role="compound", color=col),
            _box(rng, x - s * b / 2, y + c * b / 2, t, b, h, yaw, role="compound", color=col)]


def _scatter(rng, w, h, count, margin=0.8) -> list[dict]:
    out = []
    for _ in range(count):
        out += _clutter_piece(rng, rng.uniform(margin, w - margin), rng.uniform(margin, h - margin))
    return out


# ---------------------------------------------------------------- families
def _cluttered_easy(rng):
    w, h = rng.uniform(22, 26, 2)
    obstacles = _perimeter(rng, w, h) + _scatter(rng, w, h, int(w * h * 0.045))
    obstacles += _free_walls(rng, w, h, int(rng.integers(2, 4)))
    return (0.0, 0.0, w, h), obstacles


def _cluttered_hard(rng):
    w, h = rng.uniform(22, 26, 2)
    obstacles = _perimeter(rng, w, h) + _scatter(rng, w, h, int(w * h * 0.085))
    obstacles += _free_walls(rng, w, h, int(rng.integers(5, 9)))
    return (0.0, 0.0, w, h), obstacles


def _free_walls(rng, w, h, count) -> list[dict]:
    """Free-standing wall segments (2.5-5 m) that block straight lines to the goal."""
    out = []
    for _ in range(count):
        x, y, length = rng.uniform(3, w - 3), rng.uniform(3, h - 3), rng.uniform(2.5, 5.0)
        if rng.random() < 0.5:
            out.append(_wall(rng, x - length / 2, y, x + length / 2, y))
        else:
            out.append(_wall(rng, x, y - length / 2, x, y + length / 2))
    return out


def _wall_with_doors(rng, x0, y0, x1, y1, doors: int, color, door_xy: list) -> list[dict]:
    """A straight wall, split by an opening (appended to `door_xy`) when `doors` is 1."""
    length = abs(x1 - x0) + abs(y1 - y0)
    if doors == 0:
        return [_wall(rng, x0, y0, x1, y1, color)]
    width = rng.uniform(*DOOR_W)
    centre = rng.uniform(0.5 + width, length - 0.5 - width)
    cuts = [(0.0, centre - width / 2), (centre + width / 2, length)]
    ux, uy = (x1 - x0) / length, (y1 - y0) / length
    door_xy.append((x0 + ux * centre, y0 + uy * centre))
    return [_wall(rng, x0 + ux * a, y0 + uy * a, x0 + ux * b, y0 + uy * b, color) for a, b in cuts if b - a > 0.05]


def _room_walls(rng, xs, ys, door_xy: list) -> list[dict]:
    """Interior walls of a room grid with doors on a random spanning tree plus a few extra."""
    nx, ny = len(xs) - 1, len(ys) - 1
    edges = [((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)]
    edges += [((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)]
    order = rng.permutation(len(edges))
    parent = {(i, j): (i, j) for i in range(nx) for j in range(ny)}

    def root(a):
        while parent[a] != a:
            a = parent[a]
        return a

    door = set()
    for k in order:  # Kruskal on random order = random spanning tree
        a, b = edges[k]
        if root(a) != root(b):
            parent[root(a)] = root(b)
            door.add(k)
        elif rng.random() < 0.35:
            door.add(k)
    color, out = _color(rng), []
    for k, (a, b) in enumerate(edges):
        if a[0] != b[0]:  # rooms side by side in x: vertical wall at xs[a0+1]
            x = xs[a[0] + 1]
            out += _wall_with_doors(rng, x, ys[a[1]], x, ys[a[1] + 1], int(k in door), color, door_xy)
        else:
            y = ys[a[1] + 1]
            out += _wall_with_doors(rng, xs[a[0]], y, xs[a[0] + 1], y, int(k in door), color, door_xy)
    return out


def _furniture(rng, x0, y0, x1, y1) -> list[dict]:
    """Two to four pieces against the walls of one room, leaving its middle free."""
    out = []
    for _ in range(int(rng.integers(2, 5))):
        sx, sy, h = rng.uniform(0.5, 1.8), rng.uniform(0.4, 0.9), rng.uniform(0.4, 1.2)
        side = rng.integers(4)
        gap = WALL_T / 2 + 0.05
        if side < 2:  # along a horizontal wall
            x = rng.uniform(x0 + gap + sx / 2, max(x0 + gap + sx / 2, x1 - gap - sx / 2))
            y = y0 + gap + sy / 2 if side == 0 else y1 - gap - sy / 2
            out.append(_box(rng, x, y, sx, sy, h, role="furniture"))
        else:
            y = rng.uniform(y0 + gap + sx / 2, max(y0 + gap + sx / 2, y1 - gap - sx / 2))
            x = x0 + gap + sy / 2 if side == 2 else x1 - gap - sy / 2
            out.append(_box(rng, x, y, sy, sx, h, role="furniture"))
    if rng.random() < 0.5:  # a table or plant somewhere inside
        cx, cy = rng.uniform(x0 + 1.5, x1 - 1.5), rng.uniform(y0 + 1.5, y1 - 1.5)
        out.append(_cyl(rng, cx, cy, rng.uniform(0.2, 0.45), rng.uniform(0.5, 0.9), role="furniture"))
    return out


def _clear_of(ob: dict, places: list, gap: float) -> bool:
    reach = ob["radius"] if ob["kind"] == "cylinder" else 0.5 * math.hypot(*ob["size"])
    return all(math.hypot(ob["center"][0] - x, ob["center"][1] - y) > reach + gap for x, y in places)


def _home(rng):
    nx, ny = int(rng.integers(2, 4)), int(rng.integers(2, 4))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(3.8, 5.5, nx))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(3.8, 5.5, ny))])
    doors: list = []
    obstacles = _perimeter(rng, xs[-1], ys[-1]) + _room_walls(rng, xs, ys, doors)
    for i in range(nx):
        for j in range(ny):
            for piece in _furniture(rng, xs[i], ys[j], xs[i + 1], ys[j + 1]):
                if _clear_of(piece, doors, 1.0):  # furniture never blocks a doorway
                    obstacles.append(piece)
    return (0.0, 0.0, float(xs[-1]), float(ys[-1])), obstacles


def _commercial(rng):
    w, h = rng.uniform(20, 28), rng.uniform(14, 18)
    obstacles = _perimeter(rng, w, h)
    aisle, depth = rng.uniform(1.6, 2.4), rng.uniform(0.6, 0.9)
    # Shelving blocks on the left part of the hall; the right part stays open with pillars.
    x_end = w * rng.uniform(0.55, 0.7)
    y_mid = h / 2 + rng.uniform(-1.5, 1.5)
    for ya, yb in [(2.2, y_mid - 1.2), (y_mid + 1.2, h - 2.2)]:  # a cross aisle between the blocks
        x = 2.0
        while x + depth < x_end:
            if yb - ya > 1.0:
                obstacles.append(_box(rng, x + depth / 2, (ya + yb) / 2, depth, yb - ya, 1.8, role="shelf"))
            x += depth + aisle
    step = rng.uniform(3.5, 5.0)
    for px in np.arange(x_end + 2.0, w - 1.5, step):
        for py in np.arange(2.5, h - 1.5, step):
            if rng.random() < 0.5:
                obstacles.append(_box(rng, px, py, 0.5, 0.5, WALL_H, role="pillar"))
            else:
                obstacles.append(_cyl(rng, px, py, 0.3, WALL_H, role="pillar"))
    for _ in range(int(rng.integers(1, 3))):  # counters along the right wall
        length = rng.uniform(2.0, 4.0)
        obstacles.append(_box(rng, w - 1.6, rng.uniform(1.5 + length / 2, h - 1.5 - length / 2), 0.7, length, 1.0,
                              role="counter"))
    return (0.0, 0.0, float(w), float(h)), obstacles
