"""The histories of an observation: the last n RGB frames at a stride (oldest -> newest), the last n poses.

One implementation for `NavEnv` and for the planning server (which keeps each
client environment's history itself, as NavDP's agent does), so that a policy
served over HTTP sees the frames it sees in process. Slots before the first
frame are zeros (as NavDP's loader and NavDataset). `PlanOdometry` is the
odometry of a client that sends no poses: dead reckoning along the plans
it was given (the server and `navcmpo eval --odometry estimated` alike).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from navcmpo.frames import poses_to_robot
from navcmpo.sim.control import control_steps, follow


class FrameHistory:
    def __init__(self, n: int, stride: int = 1):
        self.n, self.stride = int(n), int(stride)
        self.clear()

    def clear(self) -> None:
        self._frames: deque = deque(maxlen=self.stride * (self.n - 1) + 1)
        self._count = 0

    @property
    def latest(self) -> np.ndarray:
        return self._frames[-1]

    def push(self, frame: np.ndarray) -> np.ndarray:
        """Add the current frame (H, W, C); returns the history (n, H, W, C)."""
        self._frames.append(frame)
        self._count += 1
        first = self._count - len(self._frames)  # frame number of self._frames[0]
        blank = np.zeros_like(frame)
        out = []
        for k in range(self.n):
            g = self._count - 1 - self.stride * (self.n - 1 - k)
            out.append(self._frames[g - first] if g >= 0 else blank)
        return np.stack(out)


class PoseHistory:
    """The odometry of an observation: the robot's poses at the last n planning steps before the current one,
    oldest -> newest, in the current robot frame (x, y, yaw). Slots before the first pose repeat it: the robot
    stood at its start (as NavDataset).
    """

    def __init__(self, n: int):
        self.n = int(n)
        self.clear()

    def clear(self) -> None:
        self._poses: deque = deque(maxlen=self.n + 1)

    def push(self, pose: np.ndarray) -> np.ndarray:
        """Add the current world (or odometry-frame) pose (3,); returns (n, 3) float32."""
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        self._poses.append(pose)
        past = list(self._poses)[:-1]
        past = [past[0] if past else pose] * (self.n - len(past)) + past
        return poses_to_robot(np.asarray(past).reshape(self.n, 3), pose).astype(np.float32)


class PlanOdometry:
    """The pose history of one robot from its poses where they are given, else estimated: each executed plan
    is followed by the robot's tracker in free space for one planning interval (dead reckoning; obstacles
    that block the robot, wheel slip and a tracker other than ours make the estimate drift).

        odo.observe(pose or None) -> (n, 3)   # before planning: the given pose, else the estimate
        odo.executed(traj)                    # after: the (W, 3) robot-frame plan the robot follows
    """

    def __init__(self, n: int, robot, sim):
        self.history, self.robot = PoseHistory(n), robot
        self.ctrl_steps, self.dt = control_steps(sim)
        self.clear()

    def clear(self) -> None:
        self.history.clear()
        self.pose = np.zeros(3)  # the estimate's frame: the episode's first pose (or the last given pose)

    def observe(self, pose: np.ndarray | None = None) -> np.ndarray:
        if pose is not None:
            self.pose = np.asarray(pose, dtype=np.float64).reshape(3).copy()
        return self.history.push(self.pose)

    def executed(self, traj_robot: np.ndarray) -> None:
        poses, _ = follow(None, self.robot, np.asarray(traj_robot, dtype=np.float64), self.pose, self.ctrl_steps,
                          self.dt)
        self.pose = poses[-1].copy()
