"""The privileged expert: a clearance-aware grid planner, shortcutting, smoothing, trajectory extraction.

Planning is Dijkstra from the goal over the grid inflated by the robot radius,
with an edge cost that grows where the clearance beyond the radius is small
(`SceneGeometry.field(..., clearance_cost=True)`). The field is cached per goal,
so replanning from any position is a walk along the predecessors (A* from the
start would give the same path; one field serves every replan of an episode).
Shapes: P path points, W waypoints (cfg.labels.waypoints).
"""

from __future__ import annotations

import numpy as np

from navcmpo.frames import arc_length, poses_to_robot, resample_arclength
from navcmpo.sim.geometry import SceneGeometry

MARGIN = 0.1  # default wanted clearance beyond the radius when shortcutting and smoothing, metres (sim.expert_margin)
DECIMATE = 4  # keep every 4th grid cell of the raw path (0.2 m at 0.05 m cells)
SHORTCUT_MAX = 20  # furthest point (in decimated steps) a shortcut may reach
SAMPLE = 0.05  # spacing of clearance checks along a segment, metres
SMOOTH_HALF = 6  # half window (in 0.05 m samples) of the moving-average smoothing


def _cell_path(field, start_cell, width: int) -> np.ndarray:
    """(P, 2) (row, col) from start to goal following the Dijkstra predecessors."""
    node, goal = start_cell[0] * width + start_cell[1], field.goal_cell[0] * width + field.goal_cell[1]
    pred, out = field.predecessor, [node]
    while node != goal:
        node = int(pred[node])
        if node < 0:
            break
        out.append(node)
    nodes = np.asarray(out)
    return np.stack([nodes // width, nodes % width], 1)


def _shortcut(geometry: SceneGeometry, pts: np.ndarray, radius: float, margin: float) -> np.ndarray:
    """Greedy line-of-sight shortcutting that never lowers clearance below min(radius + margin, the path's own)."""
    clear = geometry.esdf_at(pts)
    keep, i, n = [0], 0, len(pts)
    steps = max(2, int(np.ceil(SHORTCUT_MAX * DECIMATE * geometry.resolution / SAMPLE)) + 1)
    t = np.linspace(0.0, 1.0, steps)
    while i < n - 1:
        js = np.arange(i + 1, min(n, i + SHORTCUT_MAX + 1))
        seg = pts[i] + t[None, :, None] * (pts[js] - pts[i])[:, None, :]  # (J, S, 2)
        seg_clear = geometry.esdf_at(seg).min(axis=1)
        need = np.minimum(radius + margin, np.minimum.accumulate(clear[i + 1:js[-1] + 1])) - 1e-6
        ok = np.nonzero(seg_clear >= np.minimum(need, clear[i]))[0]
        i = int(js[ok[-1]]) if len(ok) else i + 1
        keep.append(i)
    return pts[keep]


def _densify(pts: np.ndarray, spacing: float) -> np.ndarray:
    s = arc_length(pts)
    if s[-1] <= 0:
        return pts[:1]
    q = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], 1)


def _smooth(geometry: SceneGeometry, pts: np.ndarray, radius: float, margin: float) -> np.ndarray:
    """Moving average over the densified path; a smoothed point is kept only where it stays clear."""
    dense = _densify(pts, SAMPLE)
    if len(dense) < 3:
        return dense
    k = SMOOTH_HALF
    pad = np.concatenate([np.repeat(dense[:1], k, 0), dense, np.repeat(dense[-1:], k, 0)])
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    sm = np.stack([np.convolve(pad[:, d], kernel, mode="valid") for d in range(2)], 1)
    sm[0], sm[-1] = dense[0], dense[-1]
    ok = geometry.esdf_at(sm) >= np.minimum(geometry.esdf_at(dense), radius + margin)
    return np.where(ok[:, None], sm, dense)


def plan_path(geometry: SceneGeometry, start_xy, goal_xy, radius: float, margin: float = MARGIN) -> np.ndarray | None:
    """(P, 2) world path from start to goal, collision-free for a disc of `radius`; None if unreachable.

    `margin`: the clearance beyond the radius that shortcutting and smoothing keep where the grid path has it.
    A goal too close to an obstacle is replaced by the nearest free cell within 1 m (None beyond that).
    """
    start_xy, goal_xy = np.asarray(start_xy, float)[:2], np.asarray(goal_xy, float)[:2]
    field = geometry.field(goal_xy, radius, clearance_cost=True)
    start = geometry.nearest_free_cell(start_xy, radius)
    if field is None or start is None or not np.isfinite(field.distance[start]):
        return None
    cells = _cell_path(field, start, geometry.occupancy.shape[1])
    pts = geometry.cell_to_world(cells[::DECIMATE] if len(cells) > DECIMATE else cells)
    ends = [geometry.cell_to_world(cells[-1])[None]]
    if geometry.esdf_at(goal_xy) >= radius:  # else the path ends at the free cell nearest to the goal
        ends.append(goal_xy[None])
    pts = np.concatenate([start_xy[None], pts[1:], *ends])
    pts = _shortcut(geometry, pts, radius, margin)
    return _smooth(geometry, pts, radius, margin)


def expert_trajectory(geometry: SceneGeometry, path_world: np.ndarray, pose, spacing: float, n: int) -> np.ndarray:
    """(n, 3) float32 robot-frame trajectory along `path_world` from its point nearest to `pose`."""
    pose = np.asarray(pose, dtype=np.float64)
    path = np.asarray(path_world, dtype=np.float64)[:, :2]
    rest = path[_nearest_index(path, pose[:2]):]
    rest = np.concatenate([pose[None, :2], rest])
    world = resample_arclength(rest, spacing=spacing, n=n, start_yaw=float(pose[2]))
    return poses_to_robot(world, pose).astype(np.float32)


def _nearest_index(path: np.ndarray, xy: np.ndarray) -> int:
    """Index of the first path point after the projection of `xy` on the nearest segment."""
    if len(path) < 2:
        return 0
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(((xy - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    d = np.linalg.norm(a + t[:, None] * ab - xy, axis=1)
    return int(np.argmin(d)) + 1


def straight_trajectory(goal_robot, spacing: float, n: int) -> np.ndarray:
    """(n, 3) float32 straight line from the robot to a robot-frame goal (the `straight` baseline); without a
    goal (NaN) straight ahead, n waypoints long."""
    goal = np.asarray(goal_robot, dtype=np.float64)[:2]
    if not np.isfinite(goal).all():
        goal = np.array([spacing * n, 0.0])
    line = np.stack([np.zeros(2), goal])
    return resample_arclength(line, spacing=spacing, n=n, start_yaw=0.0).astype(np.float32)


def turn_trajectory(side: int, spacing: float, n: int) -> np.ndarray:
    """(n, 3) float32 waypoints straight out to the left (side 1) or right (-1): the tracker turns on the spot
    for the planning interval (the target is beyond its turn-in-place angle)."""
    y = np.sign(side) * spacing * np.arange(1, n + 1)
    return np.stack([np.zeros(n), y, np.full(n, np.sign(side) * np.pi / 2)], 1).astype(np.float32)
