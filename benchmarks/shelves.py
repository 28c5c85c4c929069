"""A shelf-and-aisle building (a warehouse or a supermarket) as a mesh file: the fixture of bench_build.py's
scene-file figures and of the building chain (docs/tutorials/your-building.md).

    python benchmarks/shelves.py OUT.obj [--seed S] [--rows 6] [--length 20] [--faces N]

Long rows of tall shelving run along x inside four walls: bays of uprights, five boards from 0.1 m up to
the row's height (2.0-2.6 m) and goods of random sizes and colours on every board, from both aisles.
Aisles between rows are 1-2 m wide; a few cross aisles (1.5-2 m) cut every row, and 2 m end aisles run
along the walls, so routes between aisles go round the rows. Every number comes from `--seed`, so
a seed names a building. `--faces N` subdivides the faces (and jitters the vertices by 5 mm, like a
scan) until the mesh has at least N, without changing the layout: a big mesh of the same building.
Per-face colours are written as vertex colours (every box has its own vertices), which OBJ and PLY keep.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

WALL_H, WALL_T = 3.5, 0.2
END_AISLE = 2.0  # between the row ends and the walls at x = 0 and x = length
SIDE_AISLE = 1.5  # between the outer rows and the walls along x
BOARD_T, UPRIGHT_W = 0.04, 0.08
PALETTE = np.array([[200, 60, 50], [230, 170, 40], [60, 120, 200], [70, 160, 80], [150, 90, 170],
                    [230, 230, 220], [120, 80, 50], [40, 40, 40]], float)


def _boxes(lo: np.ndarray, hi: np.ndarray, rgb: np.ndarray):
    """(8B, 3) vertices, (12B, 3) faces and (12B, 4) uint8 face colours of B axis-aligned boxes (outward winding)."""
    import trimesh

    unit = trimesh.creation.box(extents=[1, 1, 1])
    corners, tris = np.asarray(unit.vertices) + 0.5, np.asarray(unit.faces)
    v = lo[:, None, :] + corners[None] * (hi - lo)[:, None, :]
    f = tris[None] + 8 * np.arange(len(lo))[:, None, None]
    rgba = np.concatenate([np.repeat(rgb, 12, axis=0), np.full((12 * len(lo), 1), 255)], axis=1)
    return v.reshape(-1, 3), f.reshape(-1, 3), rgba.astype(np.uint8)


def _row_boxes(rng, x0: float, x1: float, y0: float, depth: float, height: float) -> list:
    """(lo, hi, rgb) of one row segment from x0 to x1: uprights, boards and goods on both faces."""
    out = []
    bays = max(1, int(round((x1 - x0) / rng.uniform(1.8, 2.7))))
    edges = np.linspace(x0, x1, bays + 1)
    frame = PALETTE[rng.choice([2, 1, 0])]
    for x in edges:  # uprights at every bay boundary, the frame's colour
        a = np.clip(x - UPRIGHT_W / 2, x0, x1 - UPRIGHT_W)
        out.append(([a, y0, 0.0], [a + UPRIGHT_W, y0 + depth, height], frame))
    levels = np.linspace(0.1, height - BOARD_T, 5)
    for z in levels:
        out.append(([x0, y0, z], [x1, y0 + depth, z + BOARD_T], (150, 150, 150)))
    gap = np.diff(levels)[0] - BOARD_T
    for z in levels[:-1]:
        for bx0, bx1 in zip(edges[:-1] + UPRIGHT_W / 2, edges[1:] - UPRIGHT_W / 2):
            for side in (0, 1):  # goods facing each aisle, half the depth each
                x = bx0
                while True:
                    w = rng.uniform(0.15, 0.5)
                    if x + w > bx1:
                        break
                    d, h = rng.uniform(0.25, 0.45) * depth, rng.uniform(0.3, 0.9) * gap
                    y = y0 + (0.02 if side == 0 else depth - d - 0.02)
                    rgb = PALETTE[rng.integers(len(PALETTE))] * rng.uniform(0.7, 1.0)
                    out.append(([x, y, z + BOARD_T], [x + w, y + d, z + BOARD_T + h], rgb))
                    x += w + rng.uniform(0.01, 0.08)
    return out


def shelves_layout(seed: int = 0, rows: int = 6, length: float = 20.0, cross_aisles: int = 2) -> dict:
    """Where the rows and aisles of building `seed` are: {"size": (X, Y) interior, "rows": [(y0, depth, height)],
    "aisles": [widths between rows], "cross": [(x0, x1)]}."""
    rng = np.random.default_rng([seed, 0x5E1F])
    depths, heights = rng.uniform(0.8, 1.2, rows), rng.uniform(2.0, 2.6, rows)
    aisles = rng.uniform(1.0, 2.0, rows - 1)
    y, row_list = SIDE_AISLE, []
    for i in range(rows):
        row_list.append((float(y), float(depths[i]), float(heights[i])))
        y += depths[i] + (aisles[i] if i < rows - 1 else 0.0)
    # cross aisles at evenly spread places, shifted at random, 1.5-2 m wide
    cross = []
    for k in range(cross_aisles):
        centre = END_AISLE + (k + 1) / (cross_aisles + 1) * length + rng.uniform(-1.0, 1.0)
        w = rng.uniform(1.5, 2.0)
        cross.append((float(centre - w / 2), float(centre + w / 2)))
    return {"size": (length + 2 * END_AISLE, float(y + SIDE_AISLE)), "rows": row_list,
            "aisles": [float(a) for a in aisles], "cross": cross, "rng": rng}


def shelves_mesh(seed: int = 0, rows: int = 6, length: float = 20.0, cross_aisles: int = 2):
    """The building as one trimesh.Trimesh (floor top at z = 0, interior from (0, 0)) with face colours."""
    import trimesh

    lay = shelves_layout(seed, rows, length, cross_aisles)
    rng, (sx, sy) = lay.pop("rng"), lay["size"]
    boxes = [([-WALL_T, -WALL_T, -0.1], [sx + WALL_T, sy + WALL_T, 0.0], (110, 115, 105)),  # floor slab
             ([-WALL_T, -WALL_T, 0], [sx + WALL_T, 0, WALL_H], (210, 205, 195)),
             ([-WALL_T, sy, 0], [sx + WALL_T, sy + WALL_T, WALL_H], (210, 205, 195)),
             ([-WALL_T, 0, 0], [0, sy, WALL_H], (190, 190, 200)),
             ([sx, 0, 0], [sx + WALL_T, sy, WALL_H], (190, 190, 200))]
    cuts = [END_AISLE, *[v for c in lay["cross"] for v in c], END_AISLE + length]
    for y0, depth, height in lay["rows"]:
        for x0, x1 in zip(cuts[::2], cuts[1::2]):
            boxes += _row_boxes(rng, x0, x1, y0, depth, height)
    lo, hi, rgb = (np.array([b[i] for b in boxes], float) for i in range(3))
    v, f, rgba = _boxes(lo, hi, rgb)
    mesh = trimesh.Trimesh(v, f, process=False)
    mesh.visual.face_colors = rgba
    return mesh


def subdivided(mesh, faces: int, seed: int = 0):
    """`mesh` subdivided to at least `faces` faces, vertices jittered by 5 mm (a scan: nothing exactly flat);
    face colours kept. The face count grows about as 1 / edge^2: the edge is calibrated on it, then shrunk."""
    import trimesh

    if len(mesh.faces) >= faces:
        return mesh
    colours = np.asarray(mesh.visual.face_colors)
    edge = (4 * mesh.area / faces) ** 0.5
    for _ in range(2):
        v, f, idx = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge, return_index=True)
        edge *= (len(f) / faces) ** 0.5
    while True:
        v, f, idx = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge, return_index=True)
        if len(f) >= faces:
            break
        edge *= 0.97
    v = v + np.random.default_rng(seed).normal(0, 0.005, v.shape)
    out = trimesh.Trimesh(v, f, process=False)
    out.visual.face_colors = colours[idx]
    return out


def write_mesh(mesh, path, faces: int | None = None, seed: int = 0) -> Path:
    """Write a building's mesh to `path` (format by suffix: .obj, .ply, .glb ...), subdivided to at least `faces`
    faces where given (its jitter seeded by `seed`); returns the path."""
    if faces:
        mesh = subdivided(mesh, faces, seed)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(path))
    return path


def write_shelves(path, seed: int = 0, faces: int | None = None, **layout) -> Path:
    """Write building `seed` to `path` (format by suffix: .obj, .ply, .glb ...); returns the path."""
    return write_mesh(shelves_mesh(seed, **layout), path, faces, seed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows", type=int, default=6)
    ap.add_argument("--length", type=float, default=20.0, help="metres of shelving along each row, cross aisles included")
    ap.add_argument("--cross-aisles", type=int, default=2)
    ap.add_argument("--faces", type=int, default=None, help="subdivide to at least this many faces")
    args = ap.parse_args()
    path = write_shelves(args.out, args.seed, args.faces, rows=args.rows, length=args.length,
                         cross_aisles=args.cross_aisles)
    lay = shelves_layout(args.seed, args.rows, args.length, args.cross_aisles)
    import trimesh

    n = len(trimesh.load(str(path), force="mesh", process=False).faces)
    print(f"wrote {path}: {lay['size'][0]:.1f} x {lay['size'][1]:.1f} m, {args.rows} rows, aisles "
          f"{', '.join(f'{a:.2f}' for a in lay['aisles'])} m, {len(lay['cross'])} cross aisles, {n:,} faces")


if __name__ == "__main__":
    main()
