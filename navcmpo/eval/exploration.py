"""The area a no-goal episode explored: the world cells its camera's depth readings fell in.

    ExploredArea(robot, height, width, sim, cell).add(depth, pose); .area_m2

InternNav's no-goal evaluation counts the 0.1 m cells the camera saw; here every depth pixel with a reading in
[sim.depth_min, sim.depth_max] is back-projected with the robot's camera from the true base pose, and the cell
(cfg.eval.explore_cell) its point falls in counts once per episode, floor and obstacles alike.
"""

from __future__ import annotations

import numpy as np

from navcmpo.frames import robot_to_world


class ExploredArea:
    def __init__(self, robot, height: int, width: int, sim, cell: float = 0.1) -> None:
        from navcmpo.sim.memory import DepthCamera, pixel_rays

        cam = DepthCamera.of(robot, height, width)
        v, u = np.mgrid[0:height, 0:width]
        self._rays = pixel_rays(cam, u, v)  # every pixel, row-major as depth.reshape(-1), per metre of depth
        self._origin = cam.base_to_camera[:3, 3]
        self._range = (sim.depth_min, sim.depth_max)
        self.cell = float(cell)
        self._cells: set[tuple[int, int]] = set()

    def add(self, depth: np.ndarray, pose: np.ndarray) -> None:
        """One depth frame (H, W) metres taken at world base pose (x, y, yaw)."""
        d = np.asarray(depth, dtype=np.float64).reshape(-1)
        with np.errstate(invalid="ignore"):
            ok = (d >= self._range[0]) & (d <= self._range[1])
        xy = robot_to_world(d[ok, None] * self._rays[ok, :2] + self._origin[:2], pose)
        cells = np.unique(np.floor(xy / self.cell).astype(np.int64), axis=0)
        self._cells.update(map(tuple, cells.tolist()))

    @property
    def area_m2(self) -> float:
        return len(self._cells) * self.cell ** 2
