"""Scene geometry from a `SceneSpec`: obstacle points, occupancy grid, signed ESDF, geodesics.

Grid convention: `occupancy[row, col]` with row = y, col = x; `origin` is the world
(x, y) of the centre of cell (0, 0); cell (r, c) has centre origin + resolution * (c, r).
Everything outside the scene bounds counts as occupied. The ESDF is metres to the
nearest obstacle surface: positive in free space, negative inside obstacles.
Shapes: H x W grid, P points.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from navcmpo.sim.scenes import SceneSpec

POINT_SPACING = 0.05  # horizontal spacing of surface points, metres
POINT_LAYER = 0.25  # vertical spacing of surface points, metres
CLEAR_RANGE = 0.8  # planning cost grows when clearance beyond the radius is below this, metres
CLEAR_WEIGHT = 3.0
CLEAR_POWER = 1.5


def _footprint_mask(ob: dict, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Boolean (len(ys), len(xs)) mask of cell centres inside the obstacle footprint."""
    cx, cy = ob["center"]
    dx, dy = xs[None, :] - cx, ys[:, None] - cy
    if ob["kind"] == "cylinder":
        return dx * dx + dy * dy <= ob["radius"] ** 2
    c, s = math.cos(ob["yaw"]), math.sin(ob["yaw"])
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    return (np.abs(lx) <= ob["size"][0] / 2) & (np.abs(ly) <= ob["size"][1] / 2)


def _half_extent(ob: dict) -> float:
    if ob["kind"] == "cylinder":
        return ob["radius"]
    return 0.5 * math.hypot(*ob["size"])


def _outline(ob: dict, spacing: float) -> np.ndarray:
    """(M, 2) points along the footprint boundary of one obstacle."""
    cx, cy = ob["center"]
    if ob["kind"] == "cylinder":
        n = max(8, int(math.ceil(2 * math.pi * ob["radius"] / spacing)))
        a = np.arange(n) * 2 * math.pi / n
        return np.stack([cx + ob["radius"] * np.cos(a), cy + ob["radius"] * np.sin(a)], 1)
    hx, hy = ob["size"][0] / 2, ob["size"][1] / 2
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
    pts = []
    for a, b in zip(corners[:-1], corners[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
        t = np.arange(n)[:, None] / n
        pts.append(a + t * (b - a))
    local = np.concatenate(pts)
    c, s = math.cos(ob["yaw"]), math.sin(ob["yaw"])
    return np.stack([cx + c * local[:, 0] - s * local[:, 1], cy + s * local[:, 0] + c * local[:, 1]], 1)


def surface_points(spec: SceneSpec, spacing: float = POINT_SPACING, layer: float = POINT_LAYER) -> np.ndarray:
    """(P, 3) float32 points on the side surfaces of all obstacles (world frame), in layers up to each top."""
    out = []
    for ob in spec.obstacles:
        xy = _outline(ob, spacing)
        zs = np.append(np.arange(layer / 2, ob["height"], layer), ob["height"])
        out.append(np.concatenate([np.column_stack([xy, np.full(len(xy), z)]) for z in zs]))
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 3), np.float32)


# 16-connected moves (dr, dc) with the cells each passes through; knight moves bring the grid
# metric within ~3% of Euclidean (8-connected: up to 8%). Undirected: the reverse moves are implied.
_MOVES = [((0, 1), []), ((1, 0), []), ((1, 1), [(1, 0), (0, 1)]), ((1, -1), [(1, 0), (0, -1)]),
          ((1, 2), [(0, 1), (1, 1)]), ((2, 1), [(1, 0), (1, 1)]), ((1, -2), [(0, -1), (1, -1)]),
          ((2, -1), [(1, 0), (1, -1)])]


@dataclass
class GeodesicField:
    """Shortest-path distances (metres) to one goal on a grid; inf where unreachable.

    Holds the grid's origin and resolution, not the geometry, so no reference cycle keeps
    a finished scene's arrays alive (the geometry caches its fields).
    """

    distance: np.ndarray  # (H, W) float64
    predecessor: np.ndarray  # (H*W,) int, -9999 at the goal and unreachable cells
    origin: tuple[float, float]
    resolution: float
    goal_cell: tuple[int, int]

    def distance_at(self, xy) -> np.ndarray:
        """(..., 2) world points -> (...) distance of the nearest cell (inf if unreachable or outside)."""
        rc = _world_to_cell(xy, self.origin, self.resolution)
        h, w = self.distance.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
        r, c = np.clip(rc[..., 0], 0, h - 1), np.clip(rc[..., 1], 0, w - 1)
        return np.where(inside, self.distance[r, c], np.inf)


def _world_to_cell(xy, origin, resolution) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    col = np.rint((xy[..., 0] - origin[0]) / resolution).astype(np.int64)
    row = np.rint((xy[..., 1] - origin[1]) / resolution).astype(np.int64)
    return np.stack([row, col], -1)


class SceneGeometry:
    """Occupancy, ESDF, points and geodesic fields of one scene."""

    def __init__(self, spec: SceneSpec, occupancy: np.ndarray, origin, resolution: float, points: np.ndarray):
        self.spec = spec
        self.occupancy = occupancy
        self.origin = (float(origin[0]), float(origin[1]))
        self.resolution = float(resolution)
        self.points = points
        self.esdf = self._signed_distance(occupancy, resolution)
        self._graphs: dict = {}
        self._fields: OrderedDict = OrderedDict()

    @classmethod
    def from_spec(cls, spec: SceneSpec, resolution: float = 0.05) -> "SceneGeometry":
        """The geometry of a procedural spec (for any spec, files included: mesh_scenes.scene_geometry)."""
        if spec.source is not None:
            raise ValueError(f"{spec.name} is a scene from a file; use navcmpo.sim.mesh_scenes.scene_geometry")
        xmin, ymin, xmax, ymax = spec.bounds
        pad = 2 * resolution
        # Cell centres on multiples of the resolution from the bounds, so round coordinates hit centres.
        xs = xmin - pad + resolution * np.arange(int(round((xmax - xmin + 2 * pad) / resolution)) + 1)
        ys = ymin - pad + resolution * np.arange(int(round((ymax - ymin + 2 * pad) / resolution)) + 1)
        occ = np.zeros((len(ys), len(xs)), bool)
        for ob in spec.obstacles:
            e = _half_extent(ob) + resolution
            c0, c1 = np.searchsorted(xs, [ob["center"][0] - e, ob["center"][0] + e])
            r0, r1 = np.searchsorted(ys, [ob["center"][1] - e, ob["center"][1] + e])
            occ[r0:r1, c0:c1] |= _footprint_mask(ob, xs[c0:c1], ys[r0:r1])
        outside = (xs[None, :] < xmin) | (xs[None, :] > xmax) | (ys[:, None] < ymin) | (ys[:, None] > ymax)
        occ |= outside
        return cls(spec, occ, (xs[0], ys[0]), resolution, surface_points(spec))

    @staticmethod
    def _signed_distance(occ: np.ndarray, res: float) -> np.ndarray:
        # EDT measures centre to centre; the obstacle surface lies half a cell closer.
        outside = ndimage.distance_transform_edt(~occ) * res - res / 2
        inside = ndimage.distance_transform_edt(occ) * res - res / 2
        return np.where(occ, -inside, outside).astype(np.float32)

    # ------------------------------------------------------------ lookups
    def world_to_cell(self, xy) -> np.ndarray:
        """(..., 2) world xy -> (..., 2) int (row, col) of the nearest cell centre."""
        return _world_to_cell(xy, self.origin, self.resolution)

    def cell_to_world(self, rc) -> np.ndarray:
        """(..., 2) (row, col) -> (..., 2) world xy of the cell centres."""
        rc = np.asarray(rc)
        return np.stack([self.origin[0] + rc[..., 1] * self.resolution, self.origin[1] + rc[..., 0] * self.resolution], -1)

    def start_cells(self, radius: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the cells where episodes of a robot of `radius` may start and end: ESDF >= radius + margin."""
        return np.nonzero(self.esdf >= radius + margin)

    def inside(self, rc) -> np.ndarray:
        h, w = self.occupancy.shape
        return (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)

    def esdf_at(self, xy) -> np.ndarray:
        """(..., 2) world points -> (...) float ESDF, bilinear; points outside the grid read as occupied."""
        xy = np.asarray(xy, dtype=np.float64)
        fx = (xy[..., 0] - self.origin[0]) / self.resolution
        fy = (xy[..., 1] - self.origin[1]) / self.resolution
        h, w = self.esdf.shape
        x0 = np.clip(np.floor(fx).astype(np.int64), 0, w - 2)
        y0 = np.clip(np.floor(fy).astype(np.int64), 0, h - 2)
        tx, ty = np.clip(fx - x0, 0, 1), np.clip(fy - y0, 0, 1)
        e = self.esdf
        v = (e[y0, x0] * (1 - tx) * (1 - ty) + e[y0, x0 + 1] * tx * (1 - ty)
             + e[y0 + 1, x0] * (1 - tx) * ty + e[y0 + 1, x0 + 1] * tx * ty)
        out = (fx < 0) | (fx > w - 1) | (fy < 0) | (fy > h - 1)
        return np.where(out, -self.resolution, v)

    def esdf_point(self, x: float, y: float) -> float:
        """`esdf_at` for one point with plain floats (the kinematics call it every control step)."""
        fx, fy = (x - self.origin[0]) / self.resolution, (y - self.origin[1]) / self.resolution
        h, w = self.esdf.shape
        if fx < 0 or fy < 0 or fx > w - 1 or fy > h - 1:
            return -self.resolution
        x0, y0 = min(int(fx), w - 2), min(int(fy), h - 2)
        tx, ty = fx - x0, fy - y0
        e = self.esdf
        return float(e[y0, x0] * (1 - tx) * (1 - ty) + e[y0, x0 + 1] * tx * (1 - ty)
                     + e[y0 + 1, x0] * (1 - tx) * ty + e[y0 + 1, x0 + 1] * tx * ty)

    # ------------------------------------------------------------ graphs
    def _graph(self, radius: float, clearance_cost: bool) -> csr_matrix:
        """16-connected grid graph over cells with ESDF >= radius; edge weight = metres (x clearance cost)."""
        key = (round(radius, 4), clearance_cost)
        if key in self._graphs:
            return self._graphs[key]
        free = self.esdf >= radius
        h, w = free.shape
        cost = np.ones_like(self.esdf, dtype=np.float64)
        if clearance_cost:
            short = np.clip(1.0 - (self.esdf - radius) / CLEAR_RANGE, 0.0, 1.0)
            cost += CLEAR_WEIGHT * short ** CLEAR_POWER
        idx = np.arange(h * w, dtype=np.int32).reshape(h, w)
        rows, cols, wts = [], [], []
        for (dr, dc), via in _MOVES:
            a = (slice(0, h - dr), slice(max(0, -dc), w - max(0, dc)))
            b = (slice(dr, h), slice(max(0, dc), w - max(0, -dc)))
            ok = free[a] & free[b]
            for vr, vc in via:  # cells the move passes through must be free too
                ok &= free[a[0].start + vr:a[0].stop + vr, a[1].start + vc:a[1].stop + vc]
            length = self.resolution * math.hypot(dr, dc)
            rows.append(idx[a][ok])
            cols.append(idx[b][ok])
            wts.append(length * 0.5 * (cost[a][ok] + cost[b][ok]))
        n = h * w
        src, dst, wts = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
        # Both directions stored once here, so each Dijkstra runs directed without re-symmetrising.
        graph = csr_matrix((np.concatenate([wts, wts]), (np.concatenate([src, dst]), np.concatenate([dst, src]))),
                           shape=(n, n))
        self._graphs[key] = graph
        return graph

    def nearest_free_cell(self, xy, radius: float) -> tuple[int, int] | None:
        """The cell with ESDF >= radius nearest to `xy` (searching 1 m around it), or None."""
        r, c = (int(v) for v in self.world_to_cell(xy))
        if self.inside(np.array([r, c])) and self.esdf[r, c] >= radius:
            return r, c
        k = int(round(1.0 / self.resolution))
        r0, c0 = max(0, r - k), max(0, c - k)
        win = self.esdf[r0:r + k + 1, c0:c + k + 1] >= radius
        if not win.any():
            return None
        rr, cc = np.nonzero(win)
        i = np.argmin((rr + r0 - r) ** 2 + (cc + c0 - c) ** 2)
        return int(rr[i] + r0), int(cc[i] + c0)

    def field(self, goal_xy, radius: float, clearance_cost: bool = False) -> GeodesicField | None:
        """Dijkstra from the goal cell (cached, a few fields per geometry); None if the goal is not free."""
        goal = self.nearest_free_cell(goal_xy, radius)
        if goal is None:
            return None
        key = (goal, round(radius, 4), clearance_cost)
        if key in self._fields:
            self._fields.move_to_end(key)
            return self._fields[key]
        graph = self._graph(radius, clearance_cost)
        h, w = self.occupancy.shape
        dist, pred = dijkstra(graph, directed=True, indices=goal[0] * w + goal[1], return_predecessors=True)
        gf = GeodesicField(dist.reshape(h, w), pred, self.origin, self.resolution, goal)
        self._fields[key] = gf
        while len(self._fields) > 6:
            self._fields.popitem(last=False)
        return gf

    def geodesic(self, goal_xy, radius: float) -> GeodesicField:
        """Geodesic shortest-path distances to `goal_xy` on the grid inflated by `radius`."""
        gf = self.field(goal_xy, radius)
        if gf is None:
            h, w = self.occupancy.shape
            return GeodesicField(np.full((h, w), np.inf), np.full(h * w, -9999), self.origin, self.resolution, (-1, -1))
        return gf

    def to_trimesh(self):
        """The obstacles (and floor) as one trimesh.Trimesh, world frame."""
        return spec_to_trimesh(self.spec)


def spec_to_trimesh(spec: SceneSpec):
    import trimesh

    meshes = []
    for ob in spec.obstacles:
        if ob["kind"] == "cylinder":
            m = trimesh.creation.cylinder(radius=ob["radius"], height=ob["height"], sections=24)
        else:
            m = trimesh.creation.box(extents=[ob["size"][0], ob["size"][1], ob["height"]])
            m.apply_transform(trimesh.transformations.rotation_matrix(ob["yaw"], [0, 0, 1]))
        m.apply_translation([ob["center"][0], ob["center"][1], ob["height"] / 2])
        m.visual.face_colors = np.array([*ob["color"], 1.0]) * 255
        meshes.append(m)
    return trimesh.util.concatenate(meshes)
