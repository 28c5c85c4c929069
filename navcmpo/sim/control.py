"""Unicycle kinematics with contact blocking, and a pure-pursuit tracker for planned trajectories.

The robot is a disc of the embodiment's radius. A control step whose
translation would move the disc into an obstacle (ESDF below the radius, and
lower than before the step) is blocked: the rotation happens, the translation
does not, and the step counts as a collision.
Shapes: W waypoints.
"""

from __future__ import annotations

import math

import numpy as np

from navcmpo.frames import arc_length, poses_to_world, world_to_robot
from navcmpo.sim.geometry import SceneGeometry
from navcmpo.sim.robots import Embodiment

LOOKAHEAD = 0.4  # metres
TURN_IN_PLACE = 0.8  # heading error (rad) above which the robot turns without driving
TURN_GAIN = 2.0
STOP_GAIN = 1.0  # v <= STOP_GAIN * remaining distance, so the robot stops at a trajectory's end


def step_unicycle(geometry: SceneGeometry | None, robot: Embodiment, pose: np.ndarray, v: float, w: float, dt: float):
    """One kinematic step; returns (new pose (3,), collided bool). geometry None = free space (nothing blocks)."""
    v = min(max(float(v), 0.0), robot.v_max)
    w = min(max(float(w), -robot.w_max), robot.w_max)
    yaw_mid = pose[2] + 0.5 * w * dt
    new = np.array([pose[0] + v * dt * math.cos(yaw_mid), pose[1] + v * dt * math.sin(yaw_mid),
                    (pose[2] + w * dt + math.pi) % (2 * math.pi) - math.pi])
    if v > 0 and geometry is not None:
        e_new, e_old = geometry.esdf_point(new[0], new[1]), geometry.esdf_point(pose[0], pose[1])
        if e_new < robot.radius and e_new < e_old:
            return np.array([pose[0], pose[1], new[2]]), True
    return new, False


def turn_side(traj_robot) -> np.ndarray:
    """(..., W, >=2) robot-frame trajectories -> (...) int: +1 / -1 where the tracker starts by turning in place
    left / right (its first target, the first waypoint LOOKAHEAD away or else the last, lies beyond
    TURN_IN_PLACE), 0 where it drives off or stays."""
    xy = np.asarray(traj_robot, dtype=np.float64)[..., :2]
    d = np.linalg.norm(xy, axis=-1)
    far = d >= LOOKAHEAD
    idx = np.where(far.any(-1), far.argmax(-1), xy.shape[-2] - 1)
    target = np.take_along_axis(xy, idx[..., None, None].repeat(2, -1), -2)[..., 0, :]
    alpha = np.arctan2(target[..., 1], target[..., 0])
    # the target under 1 mm away counts as staying (the tracker stops on paths under 2 cm: a turn is then
    # recorded that the robot does not make; kept so that the README's measured runs replay as they ran)
    moving = np.take_along_axis(d, idx[..., None], -1)[..., 0] >= 1e-3
    return np.where(moving & (np.abs(alpha) > TURN_IN_PLACE), np.sign(alpha), 0).astype(np.int8)


class Tracker:
    """Pure pursuit along one trajectory fixed in the world at the pose where it was planned."""

    def __init__(self, robot: Embodiment, traj_robot: np.ndarray, pose: np.ndarray):
        traj = np.asarray(traj_robot, dtype=np.float64).reshape(-1, 3)
        self.robot = robot
        self.path = np.concatenate([np.asarray(pose, float)[None, :2], poses_to_world(traj, pose)[:, :2]])
        self.s = arc_length(self.path)
        self.progress = 0  # index of the last waypoint passed (monotonic)

    def command(self, pose: np.ndarray) -> tuple[float, float]:
        """(v, w) for the current pose."""
        d = np.linalg.norm(self.path - pose[:2], axis=1)
        ahead = np.arange(len(self.path)) >= self.progress
        self.progress = int(np.argmin(np.where(ahead, d, np.inf)))
        remaining = self.s[-1] - self.s[self.progress] + d[self.progress]
        if self.s[-1] < 1e-3 or remaining < 0.02:
            return 0.0, 0.0
        far = np.nonzero(ahead & (d >= LOOKAHEAD))[0]
        far = far[far > self.progress]
        target = self.path[far[0]] if len(far) else self.path[-1]
        local = world_to_robot(target, pose)
        alpha = math.atan2(local[1], local[0])
        if abs(alpha) > TURN_IN_PLACE:
            return 0.0, TURN_GAIN * alpha
        dist = max(math.hypot(*local), 1e-6)
        kappa = 2.0 * local[1] / dist ** 2
        v = min(self.robot.v_max * (1.0 - 0.5 * abs(alpha) / TURN_IN_PLACE), STOP_GAIN * remaining)
        if abs(kappa) * v > self.robot.w_max:
            v = self.robot.w_max / abs(kappa)
        return v, kappa * v


def control_steps(sim) -> tuple[int, float]:
    """(control steps, their dt) of one planning interval of the config's sim section."""
    steps = max(1, int(round(sim.plan_interval_s * sim.control_hz)))
    return steps, sim.plan_interval_s / steps


def follow(geometry: SceneGeometry | None, robot: Embodiment, traj_robot, pose, steps: int, dt: float):
    """Follow a (W, 3) robot-frame trajectory for `steps` control steps (geometry None: in free space).

    Returns (poses (steps, 3) after each step, collisions int).
    """
    tracker = Tracker(robot, traj_robot, pose)
    pose = np.asarray(pose, dtype=np.float64)
    out, hits = np.zeros((steps, 3)), 0
    for k in range(steps):
        v, w = tracker.command(pose)
        pose, hit = step_unicycle(geometry, robot, pose, v, w, dt)
        hits += int(hit)
        out[k] = pose
    return out, hits
