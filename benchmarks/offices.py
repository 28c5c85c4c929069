"""An office floor as a mesh file: a corridor, rooms behind doors, desks, chairs and cabinets. The second
building style of the building chain (docs/tutorials/your-building.md), beside benchmarks/shelves.py.

    python benchmarks/offices.py OUT.obj [--seed S] [--length 24] [--faces N]

One straight corridor (1.6-2.2 m wide) runs along x between two rows of rooms (4-5.5 m deep, 3-4.5 m wide).
Every room opens on the corridor through one door 0.9-1.2 m wide in a 0.12 m partition; nothing else
joins two rooms, so routes between rooms go out, along the corridor and in again. Each room holds desks
(0.75 m high), chairs and a cabinet (1.2-2 m) against its walls, placed at random with the square inside
its door kept clear; the corridor has a few plants and printers along its walls. Every number comes from
`--seed`, so a seed names a building. `--faces N` subdivides the mesh as shelves.py does (a scan's mesh).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from shelves import WALL_H, WALL_T, _boxes, write_mesh

PARTITION = 0.12  # interior walls
DOOR_CLEAR = 1.2  # the square inside each door that furniture leaves free, metres
WOOD, DARK, GREY = (170, 130, 90), (50, 50, 60), (150, 155, 160)
WALL, PARTITION_RGB, FLOOR = (215, 210, 200), (200, 200, 190), (120, 120, 115)


def _overlaps(box, others, gap: float = 0.0) -> bool:
    (x0, y0), (x1, y1) = box
    return any(x0 < b1[0] + gap and b0[0] < x1 + gap and y0 < b1[1] + gap and b0[1] < y1 + gap
               for b0, b1 in others)


def _room(rng, x0: float, x1: float, y0: float, y1: float, door_x: float, door_w: float, door_y: float) -> list:
    """(lo, hi, rgb) of one room's furniture: the room spans [x0, x1] x [y0, y1] inside its walls, its door
    centred at door_x on the wall at y = door_y."""
    inward = 1.0 if door_y == y0 else -1.0
    keep = [((door_x - DOOR_CLEAR / 2, min(door_y, door_y + inward * DOOR_CLEAR)),
             (door_x + DOOR_CLEAR / 2, max(door_y, door_y + inward * DOOR_CLEAR)))]
    out = []
    pieces = [("desk", rng.integers(1, 4)), ("cabinet", 1), ("chair", rng.integers(1, 3))]
    for kind, count in pieces:
        for _ in range(int(count)):
            for _try in range(30):
                if kind == "desk":
                    w, d, h, rgb = rng.uniform(1.2, 1.6), rng.uniform(0.6, 0.8), 0.75, WOOD
                elif kind == "cabinet":
                    w, d, h, rgb = rng.uniform(0.8, 1.2), rng.uniform(0.4, 0.5), rng.uniform(1.2, 2.0), GREY
                else:
                    w, d, h, rgb = 0.5, 0.5, 0.9, DARK
                if rng.random() < 0.5:
                    w, d = d, w
                if kind == "chair":  # chairs stand anywhere; desks and cabinets against a wall
                    x, y = rng.uniform(x0, x1 - w), rng.uniform(y0, y1 - d)
                else:
                    side = rng.integers(4)
                    x = x0 if side == 0 else x1 - w if side == 1 else rng.uniform(x0, x1 - w)
                    y = y0 if side == 2 else y1 - d if side == 3 else rng.uniform(y0, y1 - d)
                box = ((x, y), (x + w, y + d))
                if not _overlaps(box, keep) and not _overlaps(box, [b[:2] for b in out], gap=0.1):
                    out.append(((x, y), (x + w, y + d), h, rgb))
                    break
    return [([a[0], a[1], 0.0], [b[0], b[1], h], rgb) for a, b, h, rgb in out]


def offices_layout(seed: int = 0, length: float = 24.0) -> dict:
    """Where the corridor, rooms and doors of building `seed` are: {"size": (X, Y) interior, "corridor": (y0, y1),
    "rooms": [(x0, x1, y0, y1, door_x, door_w, door_y)] inside their walls, "rng": the layout's generator}."""
    rng = np.random.default_rng([seed, 0x0FF1CE])
    depth_s, depth_n = rng.uniform(4.0, 5.5, 2)
    corridor = (float(depth_s), float(depth_s + rng.uniform(1.6, 2.2)))
    size = (float(length), float(corridor[1] + depth_n))
    rooms = []
    for y0, y1, door_y in ((0.0, corridor[0] - PARTITION, corridor[0] - PARTITION),
                           (corridor[1] + PARTITION, size[1], corridor[1] + PARTITION)):
        x = 0.0
        while length - x >= 3.0:
            w = rng.uniform(3.0, 4.5)
            x1 = length if length - (x + w) < 3.0 else x + w
            rx0 = x + (PARTITION / 2 if x > 0 else 0.0)
            rx1 = x1 - (PARTITION / 2 if x1 < length else 0.0)
            door_w = rng.uniform(0.9, 1.2)
            door_x = rng.uniform(rx0 + 0.3 + door_w / 2, rx1 - 0.3 - door_w / 2)
            rooms.append(tuple(float(v) for v in (rx0, rx1, y0, y1, door_x, door_w, door_y)))
            x = x1
    return {"size": size, "corridor": corridor, "rooms": rooms, "rng": rng}


def offices_mesh(seed: int = 0, length: float = 24.0):
    """The building as one trimesh.Trimesh (floor top at z = 0, interior from (0, 0)) with face colours."""
    import trimesh

    lay = offices_layout(seed, length)
    rng, (sx, sy), (cy0, cy1) = lay["rng"], lay["size"], lay["corridor"]
    boxes = [([-WALL_T, -WALL_T, -0.1], [sx + WALL_T, sy + WALL_T, 0.0], FLOOR),
             ([-WALL_T, -WALL_T, 0], [sx + WALL_T, 0, WALL_H], WALL),
             ([-WALL_T, sy, 0], [sx + WALL_T, sy + WALL_T, WALL_H], WALL),
             ([-WALL_T, 0, 0], [0, sy, WALL_H], WALL),
             ([sx, 0, 0], [sx + WALL_T, sy, WALL_H], WALL)]
    for x0, x1, y0, y1, door_x, door_w, door_y in lay["rooms"]:
        wy0, wy1 = (door_y, door_y + PARTITION) if door_y == y1 else (door_y - PARTITION, door_y)
        a, b = door_x - door_w / 2, door_x + door_w / 2
        edges = [x0 - (PARTITION / 2 if x0 > 0 else 0.0), x1 + (PARTITION / 2 if x1 < sx else 0.0)]
        boxes += [([edges[0], wy0, 0], [a, wy1, WALL_H], PARTITION_RGB),  # the corridor wall, cut by the door
                  ([b, wy0, 0], [edges[1], wy1, WALL_H], PARTITION_RGB)]
        if x1 < sx:  # the partition to the next room
            boxes.append(([x1, min(y0, y1), 0], [x1 + PARTITION, max(y0, y1), WALL_H], PARTITION_RGB))
        boxes += _room(rng, x0, x1, y0, y1, door_x, door_w, door_y)
    for _ in range(rng.integers(2, 5)):  # plants and printers along the corridor walls, 1.2 m left free
        w, d, h = (0.4, 0.4, 1.2) if rng.random() < 0.5 else (0.6, 0.5, 1.0)
        x = rng.uniform(0.5, sx - 0.5 - w)
        y = cy0 if rng.random() < 0.5 else cy1 - d
        if cy1 - cy0 - d >= 1.2:
            boxes.append(([x, y, 0.0], [x + w, y + d, h], (60, 140, 70) if h > 1.1 else GREY))
    lo, hi, rgb = (np.array([b[i] for b in boxes], float) for i in range(3))
    v, f, rgba = _boxes(lo, hi, rgb)
    mesh = trimesh.Trimesh(v, f, process=False)
    mesh.visual.face_colors = rgba
    return mesh


def write_offices(path, seed: int = 0, faces: int | None = None, length: float = 24.0) -> Path:
    """Write building `seed` to `path` (format by suffix: .obj, .ply, .glb ...); returns the path."""
    return write_mesh(offices_mesh(seed, length), path, faces, seed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--length", type=float, default=24.0, help="metres of corridor")
    ap.add_argument("--faces", type=int, default=None, help="subdivide to at least this many faces")
    args = ap.parse_args()
    if args.length < 6.0:
        raise SystemExit(f"--length {args.length}: give at least 6 metres (two rooms a side)")
    path = write_offices(args.out, args.seed, args.faces, args.length)
    lay = offices_layout(args.seed, args.length)
    import trimesh

    n = len(trimesh.load(str(path), force="mesh", process=False).faces)
    doors = [r[5] for r in lay["rooms"]]
    print(f"wrote {path}: {lay['size'][0]:.1f} x {lay['size'][1]:.1f} m, corridor "
          f"{lay['corridor'][1] - lay['corridor'][0]:.2f} m, {len(lay['rooms'])} rooms, doors "
          f"{min(doors):.2f}-{max(doors):.2f} m, {n:,} faces")


if __name__ == "__main__":
    main()
