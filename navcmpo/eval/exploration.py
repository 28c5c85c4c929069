"""The area a no-goal episode explored: the world cells its camera's depth readings fell in.

    ExploredArea(robot, height, width, sim, cell).add(depth, pose); .area_m2

InternNav's no-goal evaluation counts the 0.1 m cells the camera saw; here every depth pixel with a reading in
[sim.depth_min, sim.depth_max] is back-projected with the robot's camera from the true base pose, and the cell
(cfg.eval.explore_cell) its point falls in counts once per episode, floor and obstacles alike.
"""

from __future__ import annotations

import numpy as np


class ExploredArea:
    def __init__(self, robot, height: int, width: int, sim, cell: float = 0.1) -> None:
        from navcmpo.sim.memory import DepthCamera

        cam = DepthCamera.of(robot, height, width)
        v, u = np.mgrid[0:height, 0:width]
        K = cam.K
        rays = np.stack([(u.reshape(-1) + 0.5 - K[0, 2]) / K[0, 0], (v.reshape(-1) + 0.5 - K[1, 2]) / K[1, 1],
                         np.ones(height * width)], 1)
        self._rays = rays @ cam.base_to_camera[:3, :3].T  # base frame, per metre of depth
        self._origin = cam.base_to_camera[:3, 3]
        self._range = (sim.depth_min, sim.depth_max)
        self.cell = float(cell)
        self._cells: set[tuple[int, int]] = set()

    def add(self, depth: np.ndarray, pose: np.ndarray) -> None:
        """One depth frame (H, W) metres taken at world base pose (x, y, yaw)."""
        d = np.asarray(depth, dtype=np.float64).reshape(-1)
        with np.errstate(invalid="ignore"):
            ok = (d >= self._range[0]) & (d <= self._range[1])
        pts = d[ok, None] * self._rays[ok] + self._origin
        c, s = np.cos(pose[2]), np.sin(pose[2])
        x = pose[0] + c * pts[:, 0] - s * pts[:, 1]
        y = pose[1] + s * pts[:, 0] + c * pts[:, 1]
        cells = np.unique(np.stack([np.floor(x / self.cell), np.floor(y / self.cell)], 1).astype(np.int64), axis=0)
        self._cells.update(map(tuple, cells.tolist()))

    @property
    def area_m2(self) -> float:
        return len(self._cells) * self.cell ** 2
