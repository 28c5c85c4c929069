"""Triangle-soup geometry for file scenes: floor detection, slab clipping, rasterising, sampling, decimation.

Everything works on triangle soups `tri` (T, 3, 3) in metres, z up. Rasterising
marks every cell that a lattice of points on each triangle touches; the lattice
spacing bounds the distance from any point of a triangle to a lattice point,
so a triangle of any shape (a wall seen edge-on is a segment in the plane)
marks the cells it passes through, up to that spacing. Large triangles are
split first, so memory stays bounded by `budget` points per batch.
"""

from __future__ import annotations

import numpy as np

UP_COS = 0.985  # faces within 10 degrees of horizontal, facing up, can be floor
LEVEL_BIN = 0.02  # metres; heights of horizontal area are histogrammed at this step
FLOOR_SHARE = 0.25  # the floor level has at least this share of the largest level's area
BELOW_SHARE = 0.25  # ... and at most this share of all surface area lies under it
MIN_FLOOR_AREA = 1.0  # m^2; less upward area than this means the mesh has no floor
FLOOR_TOL = 0.05  # metres below the floor height that still count as floor
BUDGET = 2_000_000  # lattice points per batch


def face_normals_areas(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) unit normals (zero for degenerate faces) and (T,) areas."""
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    return cross / np.maximum(norm, 1e-12)[:, None], 0.5 * norm


def detect_floor(tri: np.ndarray, normals: np.ndarray, areas: np.ndarray) -> float | None:
    """The floor height: the lowest large horizontal level with little surface under it; None if there is none."""
    up = normals[:, 2] > UP_COS
    if areas[up].sum() < MIN_FLOOR_AREA:
        return None
    z = tri[up][:, :, 2].mean(axis=1)
    a = areas[up]
    bins = np.floor(z / LEVEL_BIN).astype(np.int64)
    levels, inverse = np.unique(bins, return_inverse=True)
    level_area = np.bincount(inverse, weights=a)
    # a level is its bin and both neighbours, so a floor lying on a bin edge is not split in two
    near = np.searchsorted(levels, levels[:, None] + np.arange(-1, 2)[None, :]).clip(0, len(levels) - 1)
    hit = levels[near] == levels[:, None] + np.arange(-1, 2)[None, :]
    smooth = (level_area[near] * hit).sum(axis=1)
    large = np.nonzero(smooth >= FLOOR_SHARE * smooth.max())[0]
    lowest = levels[large[0]]
    sel = np.abs(bins - lowest) <= 1
    height = float(np.average(z[sel], weights=np.maximum(a[sel], 1e-12)))
    # surface under the level, not counting downward faces (the underside of a floor slab is no sign of a top)
    counted = normals[:, 2] >= -UP_COS
    centre_z = tri[:, :, 2].mean(axis=1)
    below = areas[counted & (centre_z < height - FLOOR_TOL)].sum() / max(areas[counted].sum(), 1e-12)
    if smooth[large[0]] < MIN_FLOOR_AREA or below > BELOW_SHARE:
        return None  # the lowest large level is a top (of walls, a table) with the rest of the mesh under it
    return height


def floor_faces(tri: np.ndarray, normals: np.ndarray, top: float) -> np.ndarray:
    """Mask (T,) of upward faces from FLOOR_TOL below the floor (z = 0) up to `top` (drivable heights)."""
    z = tri[:, :, 2]
    return (normals[:, 2] > UP_COS) & (z.min(axis=1) >= -FLOOR_TOL) & (z.max(axis=1) <= top)


def clip_slab(tri: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The parts of the triangles with lo <= z <= hi, as a triangle soup."""
    from trimesh.intersections import slice_faces_plane

    z = tri[:, :, 2]
    tri = tri[(z.max(axis=1) >= lo) & (z.min(axis=1) <= hi)]
    if not len(tri):
        return tri
    inside = (tri[:, :, 2].min(axis=1) >= lo) & (tri[:, :, 2].max(axis=1) <= hi)
    cut = tri[~inside]
    if len(cut):
        v, f = cut.reshape(-1, 3), np.arange(3 * len(cut)).reshape(-1, 3)
        v, f = slice_faces_plane(v, f, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, lo]))[:2]
        if len(f):
            v, f = slice_faces_plane(v, f, np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, hi]))[:2]
        cut = v[f] if len(f) else np.zeros((0, 3, 3))
    return np.concatenate([tri[inside], cut])


def _edges(tri: np.ndarray) -> np.ndarray:
    """(T, 3) lengths of the edges opposite each vertex."""
    return np.stack([np.linalg.norm(tri[:, (i + 2) % 3] - tri[:, (i + 1) % 3], axis=1) for i in range(3)], 1)


def lattice(tri: np.ndarray, spacing: float, budget: int = BUDGET):
    """Yield (M, D) batches of points on the triangles (T, 3, D): every triangle point lies within
    `spacing` of one of them.

    Rows parallel to each triangle's longest edge, `spacing` apart, with points `spacing` apart along
    each row: about area / spacing^2 + perimeter / spacing points, so slivers and walls seen edge-on
    (segments in the plane) cost what their size needs.
    """
    if not len(tri):
        return
    edges = _edges(tri)
    apex = np.argmax(edges, axis=1)  # the vertex opposite the longest edge
    t_idx = np.arange(len(tri))
    c = tri[t_idx, apex]
    a, b = tri[t_idx, (apex + 1) % 3], tri[t_idx, (apex + 2) % 3]
    base = edges[t_idx, apex]
    ab = b - a
    along = np.einsum("td,td->t", c - a, ab) / np.maximum(base ** 2, 1e-24)
    height = np.linalg.norm(c - a - along[:, None] * ab, axis=1)
    rows = np.maximum(1, np.ceil(height / spacing)).astype(np.int64)  # rows + 1 lines from the base to the apex
    per_tri = (rows + 1) * (np.ceil(base / spacing).astype(np.int64) + 2)  # a bound on the points
    start = 0
    for stop in _batches(per_tri, budget):
        yield _rows(a[start:stop], b[start:stop], c[start:stop], base[start:stop], rows[start:stop], spacing)
        start = stop


def _batches(cost: np.ndarray, budget: int) -> list[int]:
    """End indices of consecutive runs whose summed cost stays near `budget` (at least one item each)."""
    total = np.cumsum(cost)
    out, done = [], 0
    while done < len(cost):
        stop = int(np.searchsorted(total, (total[done - 1] if done else 0) + budget, side="right"))
        done = max(stop, done + 1)
        out.append(done)
    return out


def _rows(a, b, c, base, rows, spacing) -> np.ndarray:
    """Points on lines from edge ab (fraction 0) to the apex c (fraction 1), evenly spaced along each line."""
    tri = np.repeat(np.arange(len(a)), rows + 1)
    k = np.arange(len(tri)) - np.repeat(np.cumsum(rows + 1) - (rows + 1), rows + 1)
    f = k / rows[tri]
    p0 = a[tri] + f[:, None] * (c[tri] - a[tri])
    p1 = b[tri] + f[:, None] * (c[tri] - b[tri])
    count = np.ceil((1 - f) * base[tri] / spacing).astype(np.int64) + 1  # points on the line, ends included
    line = np.repeat(np.arange(len(tri)), count)
    j = np.arange(len(line)) - np.repeat(np.cumsum(count) - count, count)
    g = (j / np.maximum(count[line] - 1, 1))[:, None]
    return p0[line] + g * (p1[line] - p0[line])


def rasterise(tri2: np.ndarray, origin, resolution: float, shape: tuple[int, int], spacing: float | None = None
              ) -> np.ndarray:
    """(H, W) bool: cells touched by the 2D triangles (T, 3, 2) (cell (r, c) centred at origin + res * (c, r)),
    probed at `spacing` (default half a cell)."""
    out = np.zeros(shape, bool)
    h, w = shape
    for pts in lattice(tri2, spacing or resolution / 2):
        col = np.rint((pts[:, 0] - origin[0]) / resolution).astype(np.int64)
        row = np.rint((pts[:, 1] - origin[1]) / resolution).astype(np.int64)
        ok = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        out[row[ok], col[ok]] = True
    return out


def sample_points(tri: np.ndarray, spacing: float, layer: float) -> np.ndarray:
    """(P, 3) float32 points on the triangles, the first of each (spacing, spacing, layer) voxel."""
    if not len(tri):
        return np.zeros((0, 3), np.float32)
    size = np.array([spacing, spacing, layer])
    lo = np.floor(tri.reshape(-1, 3).min(axis=0) / size).astype(np.int64)
    dims = np.floor(tri.reshape(-1, 3).max(axis=0) / size).astype(np.int64) - lo + 1
    keys, pts = [], []
    for batch in lattice(tri, spacing):
        cell = np.clip(np.floor(batch / size).astype(np.int64) - lo, 0, dims - 1)
        key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]  # one int per voxel: a fast unique
        key, first = np.unique(key, return_index=True)
        keys.append(key)
        pts.append(batch[first])
    _, first = np.unique(np.concatenate(keys), return_index=True)
    return np.concatenate(pts)[np.sort(first)].astype(np.float32)


def cluster_vertices(vertices: np.ndarray, faces: np.ndarray, cell: float):
    """Vertex-clustering decimation: vertices merged per `cell` voxel (their mean), collapsed and repeated
    faces dropped. Returns (vertex map (V,) old -> new, new vertices (V', 3), kept face indices (F',))."""
    key = np.floor(vertices / cell).astype(np.int64)
    _, vmap, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    vmap = vmap.reshape(-1)
    merged = np.stack([np.bincount(vmap, weights=vertices[:, d]) for d in range(3)], 1) / counts[:, None]
    f = vmap[faces]
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    idx = np.nonzero(ok)[0]
    _, first = np.unique(np.sort(f[idx], axis=1), axis=0, return_index=True)
    return vmap, merged, np.sort(idx[first])


WELD = 1e-5  # metres: vertices closer than this are one vertex when testing whether a surface is closed


def closed_solids(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The closed, outward-facing surfaces of a triangle soup (T, 3, 3), whose inner side only their inside sees.

    Faces are joined across edges where each directed edge has exactly one opposite edge (a manifold,
    consistently wound surface). Returns (T,) component of each face, (C,) whether the component is
    closed (every edge so joined) with positive signed volume (wound outward), and (C, 2) lo, hi of its
    xy extent.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = len(tri)
    _, vid = np.unique(np.round(tri.reshape(-1, 3) / WELD).astype(np.int64), axis=0, return_inverse=True)
    a = vid.reshape(t, 3)
    b = np.roll(a, -1, axis=1)
    nv = int(a.max()) + 1 if t else 1
    key, rev = (a * nv + b).ravel(), (b * nv + a).ravel()
    face = np.repeat(np.arange(t), 3)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    uniq, counts = np.unique(sorted_key, return_counts=True)
    own = counts[np.searchsorted(uniq, key)]
    at = np.minimum(np.searchsorted(uniq, rev), max(len(uniq) - 1, 0))
    rev_count = np.where(uniq[at] == rev, counts[at], 0) if len(uniq) else np.zeros_like(key)
    joined = (own == 1) & (rev_count == 1) & (a != b).ravel()
    partner = face[order[np.searchsorted(sorted_key, rev[joined])]]
    graph = coo_matrix((np.ones(len(partner)), (face[joined], partner)), shape=(t, t))
    n, comp = connected_components(graph, directed=False)
    open_faces = ~joined.reshape(t, 3).all(axis=1)
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
    closed = (np.bincount(comp, weights=open_faces, minlength=n) == 0) & \
        (np.bincount(comp, weights=volume, minlength=n) > 0)
    lo, hi = np.full((n, 2), np.inf), np.full((n, 2), -np.inf)
    np.minimum.at(lo, comp, tri[:, :, :2].min(axis=1))
    np.maximum.at(hi, comp, tri[:, :, :2].max(axis=1))
    return comp, closed, lo, hi
