"""Frames and trajectories shared by the simulator, the labels and the policy.

Conventions (DESIGN section 3): metres, radians, right-handed; robot frame +x
forward, +y left, yaw counter-clockwise. A pose is (x, y, yaw) in the world.
A trajectory is W waypoints (x, y, yaw) in the robot frame at the current
pose, spaced `spacing` metres in arc length along the path (config labels.waypoints
and labels.spacing, 24 and 0.1 m; DESIGN section 3).

Shapes: P points, W waypoints. Everything here is numpy and vectorised; a
`pose` is (3,) or, for one pose per batch row, (N, 1, ..., 1, 3) broadcastable
against the points' leading dimensions (see `per_row`).
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def per_row(poses: np.ndarray, ndim: int) -> np.ndarray:
    """(N,3) poses -> (N, 1, ..., 1, 3), one pose per row of points with `ndim` dims (..., 2 or 3)."""
    poses = np.asarray(poses, dtype=np.float64)
    return poses.reshape((len(poses),) + (1,) * (ndim - 2) + (3,))


def world_to_robot(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 2) world points -> robot frame of `pose` (x, y, yaw)."""
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    d = np.asarray(xy, dtype=np.float64)[..., :2] - pose[..., :2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def robot_to_world(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 2) robot-frame points of `pose` -> world frame."""
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    p = np.asarray(xy, dtype=np.float64)[..., :2]
    return np.stack([c * p[..., 0] - s * p[..., 1] + pose[..., 0], s * p[..., 0] + c * p[..., 1] + pose[..., 1]], axis=-1)


def poses_to_robot(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 3) world poses -> (..., 3) poses in the robot frame of `pose`."""
    xy = world_to_robot(poses[..., :2], pose)
    yaw = wrap_angle(poses[..., 2] - np.asarray(pose, dtype=np.float64)[..., 2])
    return np.concatenate([xy, yaw[..., None]], axis=-1)


def poses_to_world(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 3) robot-frame poses of `pose` -> world poses."""
    xy = robot_to_world(poses[..., :2], pose)
    yaw = wrap_angle(poses[..., 2] + np.asarray(pose, dtype=np.float64)[..., 2])
    return np.concatenate([xy, yaw[..., None]], axis=-1)


def arc_length(xy: np.ndarray, episode: np.ndarray | None = None) -> np.ndarray:
    """(N,) XY distance along the points (N, 2+) from the first one. With `episode` (N,), no distance
    is counted between consecutive points of different episodes, so the result stays monotone over all."""
    step = np.linalg.norm(np.diff(np.asarray(xy)[:, :2], axis=0), axis=1)
    if episode is not None:
        step[np.diff(np.asarray(episode)) != 0] = 0.0
    return np.concatenate([[0.0], np.cumsum(step)])


def path_length(xy: np.ndarray) -> float:
    xy = np.asarray(xy)[:, :2]
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0


def resample_arclength(xy: np.ndarray, spacing: float, n: int, start_yaw: float | None = None) -> np.ndarray:
    """Resample a polyline to `n` waypoints at `spacing` metres of arc length after its first point.

    The first waypoint lies `spacing` along the path (the current position is
    not repeated). Where the path is shorter than n * spacing, the remaining
    waypoints stay at its end point with the last heading, so a trajectory
    always has n waypoints and an arrival reads as zero motion.
    Yaw is the path tangent; `start_yaw` is used where the path has no length.
    Returns (n, 3).
    """
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1) if len(xy) > 1 else np.zeros(0)
    keep = np.concatenate([[True], seg > 1e-9])
    xy = xy[keep]
    seg = seg[seg > 1e-9]
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    targets = np.minimum(spacing * np.arange(1, n + 1), total)
    if total <= 0:
        yaw0 = 0.0 if start_yaw is None else float(start_yaw)
        return np.concatenate([np.repeat(xy[:1], n, axis=0), np.full((n, 1), yaw0)], axis=1)
    x = np.interp(targets, s, xy[:, 0])
    y = np.interp(targets, s, xy[:, 1])
    heading = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
    idx = np.clip(np.searchsorted(s, targets, side="left") - 1, 0, len(heading) - 1)
    return np.stack([x, y, heading[idx]], axis=1)


def trajectory_to_deltas(traj: np.ndarray) -> np.ndarray:
    """(..., W, 3) waypoints -> per-step deltas, the first relative to the origin (robot frame)."""
    prev = np.concatenate([np.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], axis=-2)
    d = traj - prev
    d[..., 2] = wrap_angle(d[..., 2])
    return d


def deltas_to_trajectory(deltas):
    """Inverse of `trajectory_to_deltas` (cumulative sum); works on numpy arrays and torch tensors."""
    return deltas.cumsum(-2) if hasattr(deltas, "cumsum") else np.cumsum(deltas, axis=-2)
