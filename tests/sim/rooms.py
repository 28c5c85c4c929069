"""Meshes built in the tests (no downloads): a walled room with a pillar, a doorway, a table and a beam.

Room interior x in [0, 10], y in [0, 6], floor top at z = 0, walls 0.2 m thick and 2.5 m high
outside the interior. A dividing wall at x in [4.9, 5.1] with a doorway at y in [2.5, 3.5].
A square pillar [7, 8] x [2.5, 3.5]; a table top [1, 2] x [4, 5] at z 0.7-0.75 on four thin legs
(an overhang: occupied); a beam across the room at z 1.8-2.0 (above the obstacle band: free under it).
"""

from __future__ import annotations

import numpy as np
import trimesh

WALL_H = 2.5


def _box(lo, hi, colour) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(extents=hi - lo)
    m.apply_translation((lo + hi) / 2)
    m.visual.face_colors = np.array([*colour, 255])
    return m


def room_boxes(floor: bool = True) -> list[trimesh.Trimesh]:
    grey, red, brown = (150, 150, 150), (200, 40, 40), (120, 80, 40)
    boxes = [
        _box([-0.2, -0.2, 0], [10.2, 0, WALL_H], grey), _box([-0.2, 6, 0], [10.2, 6.2, WALL_H], grey),
        _box([-0.2, 0, 0], [0, 6, WALL_H], grey), _box([10, 0, 0], [10.2, 6, WALL_H], grey),
        _box([4.9, 0, 0], [5.1, 2.5, WALL_H], grey), _box([4.9, 3.5, 0], [5.1, 6, WALL_H], grey),
        _box([7, 2.5, 0], [8, 3.5, WALL_H], red),
        _box([1, 4, 0.7], [2, 5, 0.75], brown),
        _box([0, 0.9, 1.8], [4.9, 1.1, 2.0], brown),
    ]
    boxes += [_box([x, y, 0], [x + 0.04, y + 0.04, 0.7], brown) for x in (1.0, 1.96) for y in (4.0, 4.96)]
    if floor:
        boxes.append(_box([-0.2, -0.2, -0.1], [10.2, 6.2, 0], (90, 110, 90)))
    return boxes


def room_mesh(floor: bool = True) -> trimesh.Trimesh:
    return trimesh.util.concatenate(room_boxes(floor))


def write_room(path, floor: bool = True, up: str = "z", scale: float = 1.0, offset=(0.0, 0.0, 0.0)):
    """Export the room (Y-up when up='y', in file units of 1/scale metres, shifted by `offset` metres)."""
    m = room_mesh(floor)
    m.apply_translation(offset)
    if up == "y":  # world (x, y, z) -> file (x, z, -y): the inverse of the loader's Y-up turn
        m.apply_transform(np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float))
    m.apply_scale(1.0 / scale)
    m.export(str(path))
    return path
