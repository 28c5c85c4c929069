"""What this episode's depth frames showed around the robot: an egocentric local grid (sim.memory).

The RGB-D frames show what is ahead now; a robot pressed against a wall beside it, outside its camera's
view, sees free space. The grid fuses the depth frames of the current and the last `sim.memory` planning
steps, each brought into the current robot frame with the poses of the frames (odometry), into a square
of `memory_cells` x `memory_cells` cells of `memory_cell` metres centred on the robot:

    channel 0  occupied: a depth point between `memory_heights` above the floor fell in the cell
    channel 1  seen floor: a depth point on the floor (below the band's bottom) fell in the cell

Only valid readings (sim.depth_min to sim.depth_max) within `memory_range` metres count. Each frame is placed with the robot's nominal camera and
its base pose (x, y, yaw): a gait's roll and pitch (go2) are not known to the server either, and tilt far floor
points into the band (about 0.1 m at 2 m); the 0.15 m band bottom and the 2 m range keep them out.

Cell [i, j] covers x in [(i - G/2) c, (i - G/2 + 1) c) forward and y in [(j - G/2) c, (j - G/2 + 1) c) to
the left of the robot (c = memory_cell, G = memory_cells): the robot stands at the centre. It is mapless in the paper's sense: no
prior map, only this episode's own sensing, and the server builds it from the frames and poses it is sent
(or estimates). One implementation for NavEnv, NavDataset, eval's agents and the server.

    DepthMemory(cfg.sim, camera).push(depth, pose) -> (2, G, G) float32     per step, env/server/agent
    local_grid(depths, rel_poses, camera, sim) -> (2, G, G) float32            from stored frames (loader)
    back_project(depth, camera, sim) -> (N, 3) base-frame points               what one frame contributes
    pixel_rays(camera, u, v) -> (P, 3) base-frame rays per metre of depth      through given pixels
    pixel_goal(camera, xy, h, w) -> (2,) the pixel (u, v) of a floor point     a pixel goal (off-screen: the edge)
    drives_into(grid, cands, cell, radius) -> (B, K) bool                       plans that push into what it holds
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from navcmpo.frames import poses_to_robot

CHANNELS = 2
PIXEL_STRIDE = 2  # every second row and column of a depth image: a 64 x 64 frame gives 1,024 points


@dataclass(frozen=True)
class DepthCamera:
    """What back-projects a depth image of one size: intrinsics K (3, 3) and the camera pose in the base frame
    T (4, 4), navcmpo.sim.robots' conventions (OpenCV optical frame, base on the floor)."""

    K: np.ndarray
    base_to_camera: np.ndarray

    @classmethod
    def of(cls, robot, height: int, width: int, K: np.ndarray | None = None,
           camera_forward: float | None = None) -> "DepthCamera":
        """The robot's nominal camera for an image of height x width, or its mount with intrinsics K, and its
        offset ahead of the base `camera_forward` where one is given (the server's --camera-forward)."""
        T = robot.base_to_camera()
        if camera_forward is not None:
            T[0, 3] = camera_forward
        return cls(np.asarray(robot.intrinsics(height, width) if K is None else K, dtype=np.float64), T)


def pixel_rays(camera: DepthCamera, u, v) -> np.ndarray:
    """Rays (P, 3) in the base frame, per metre of depth, through pixels (column u, row v) (P,) (pixel i covers
    [i, i + 1)): a depth d at the pixel is the base-frame point d * ray + the camera's position."""
    u, v = np.asarray(u, dtype=np.float64).reshape(-1), np.asarray(v, dtype=np.float64).reshape(-1)
    K = camera.K
    rays_cam = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones(len(u))], 1)
    return rays_cam @ camera.base_to_camera[:3, :3].T


def pixel_goal(camera: DepthCamera, xy, h: int, w: int) -> np.ndarray:
    """The pixel goal (u column, v row) of the floor point `xy` (2,) in the base frame, for an h x w image: where
    the camera sees it, or, off-screen, u = -1 (left of the image) or w (right), v clamped to the rows. A point
    behind the camera is off-screen on the side it lies (NavDP draws an edge strip there). Occlusion is not
    checked: the pixel is where the point would be seen. A NaN point (no goal) gives NaN."""
    if not np.isfinite(np.asarray(xy, dtype=np.float64)).all():
        return np.full(2, np.nan, dtype=np.float32)
    T = camera.base_to_camera
    p = np.array([xy[0], xy[1], 0.0], dtype=np.float64) - T[:3, 3]
    x, y, z = p @ T[:3, :3]  # the camera's optical frame
    if z > 1e-6:
        K = camera.K
        u, v = K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]
    else:
        u, v = (-np.inf if xy[1] > 0 else np.inf), float(h) / 2  # base y > 0 is left
    u = -1.0 if u < 0 else float(w) if u >= w else u
    return np.array([u, min(max(v, 0.0), h - 1e-3)], dtype=np.float32)


def _pixel_rays(camera: DepthCamera, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel indices (P,) of the sampled pixels and their rays (P, 3) in the base frame per metre of depth."""
    v, u = np.mgrid[PIXEL_STRIDE // 2:h:PIXEL_STRIDE, PIXEL_STRIDE // 2:w:PIXEL_STRIDE]
    u, v = u.reshape(-1), v.reshape(-1)
    return v * w + u, pixel_rays(camera, u, v)


def back_project(depth: np.ndarray, camera: DepthCamera, sim) -> np.ndarray:
    """The grid's points of one depth image (H, W): (N, 3) in the base frame of the robot that took it."""
    index, rays = _pixel_rays(camera, *depth.shape)
    d = np.asarray(depth, dtype=np.float64).reshape(-1)[index]
    with np.errstate(invalid="ignore"):
        ok = (d >= sim.depth_min) & (d <= min(sim.memory_range, sim.depth_max))
    return d[ok, None] * rays[ok] + camera.base_to_camera[:3, 3]


def local_grid(depths: np.ndarray, rel_poses: np.ndarray, camera: DepthCamera, sim) -> np.ndarray:
    """depths (M, H, W) metres (0, NaN or out of range = no reading) taken at rel_poses (M, 3), each the base pose of its frame in
    the current robot frame (x, y, yaw) -> the grid (2, G, G) float32 (module docstring)."""
    depths = np.asarray(depths, dtype=np.float64)
    m, h, w = depths.shape
    index, rays = _pixel_rays(camera, h, w)
    d = depths.reshape(m, -1)[:, index]  # (M, P)
    pts = d[..., None] * rays[None] + camera.base_to_camera[:3, 3]  # (M, P, 3) in each frame's base frame
    with np.errstate(invalid="ignore"):  # NaN and inf readings fail both tests
        ok = ((d >= sim.depth_min) & (d <= min(sim.memory_range, sim.depth_max))).reshape(-1)
    c, s = np.cos(rel_poses[:, 2]), np.sin(rel_poses[:, 2])
    x = c[:, None] * pts[..., 0] - s[:, None] * pts[..., 1] + rel_poses[:, 0, None]
    y = s[:, None] * pts[..., 0] + c[:, None] * pts[..., 1] + rel_poses[:, 1, None]
    x, y, z = x.reshape(-1)[ok], y.reshape(-1)[ok], pts[..., 2].reshape(-1)[ok]
    g, cell = sim.memory_cells, sim.memory_cell
    row = np.floor(x / cell + g / 2).astype(np.int64)
    col = np.floor(y / cell + g / 2).astype(np.int64)
    inside = (row >= 0) & (row < g) & (col >= 0) & (col < g)
    low, high = sim.memory_heights
    grid = np.zeros((CHANNELS, g, g), dtype=np.float32)
    obstacle = inside & (z >= low) & (z <= high)
    floor = inside & (z < low)
    grid[0, row[obstacle], col[obstacle]] = 1.0
    grid[1, row[floor], col[floor]] = 1.0
    return grid


class DepthMemory:
    """The grid of one robot's episode, step by step: push the current depth (H, W) and the base pose (3,)
    (world or odometry frame, as PoseHistory) -> (2, G, G). Slots before the episode's first frame are
    empty (the loader repeats the first frame, which adds nothing to a binary grid)."""

    def __init__(self, sim, camera: DepthCamera):
        self.sim, self.camera = sim, camera
        self.clear()

    def clear(self) -> None:
        self._frames: deque = deque(maxlen=self.sim.memory + 1)

    def push(self, depth: np.ndarray, pose: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        self._frames.append((np.asarray(depth, dtype=np.float32), pose))
        depths = np.stack([f[0] for f in self._frames])
        rel = poses_to_robot(np.stack([f[1] for f in self._frames]), pose)
        return local_grid(depths, rel, self.camera, self.sim)


GUARD_REACH = 1.0  # metres of a plan's path checked (about 2 s of driving; the robot replans every 0.5 s)


def drives_into(grid, cands, cell: float, radius, reach: float = GUARD_REACH) -> np.ndarray:
    """(B, K) bool: the candidates (B, K, W, >=2) robot-frame plans whose path, over its first `reach` metres
    from the robot, brings the body disc of `radius` (metres; or (B,), one per row) onto the grid's
    (B, 2, G, G) occupied cells: some
    waypoint lies closer to an occupied cell's centre than the radius and than the robot stands now, by more
    than half a cell (the grid's resolution). A robot already touching something may still leave it; a plan
    that presses on is what is flagged (plan.guard); rows of a grid that holds nothing are all False. The
    measure is to cell centres: a plan is flagged where it brings the body's edge about half a cell into an
    occupied cell (the guard's measured figures, docs/results.md, are with this threshold)."""
    grid = np.asarray(grid)
    xy = np.asarray(cands, dtype=np.float64)[..., :2]
    B, K, W = xy.shape[:3]
    g = grid.shape[-1]
    centres = (np.arange(g) - g / 2 + 0.5) * cell
    path = np.concatenate([np.zeros((B, K, 1, 2)), xy], axis=2)  # (B, K, W + 1, 2), from the robot
    seg = np.linalg.norm(np.diff(path, axis=2), axis=-1)
    within = np.concatenate([np.ones((B, K, 1), bool), np.cumsum(seg, axis=2) <= reach], axis=2)
    out = np.zeros((B, K), dtype=bool)
    radii = np.broadcast_to(np.asarray(radius, dtype=np.float64), (B,))
    for b in range(B):
        radius = float(radii[b])
        rows, cols = np.nonzero(grid[b, 0] > 0.5)
        if not len(rows):
            continue
        occ = np.stack([centres[rows], centres[cols]], axis=1)  # (N, 2)
        occ = occ[(occ ** 2).sum(1) <= (reach + radius + cell) ** 2]  # farther cells are beyond every limit
        if not len(occ):
            continue
        p = path[b].reshape(-1, 2)
        d2 = (p ** 2).sum(1)[:, None] + (occ ** 2).sum(1)[None] - 2.0 * p @ occ.T  # squared distances, one product
        d = np.sqrt(np.maximum(d2.min(1), 0.0)).reshape(K, W + 1)
        limit = min(float(d[0, 0]), radius) - 0.5 * cell
        out[b] = ((d[:, 1:] < limit) & within[b, :, 1:]).any(1)
    return out

