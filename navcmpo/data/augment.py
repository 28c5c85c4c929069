"""Augmented trajectories for the critic (DESIGN section 3).

Every augmentation starts from the expert trajectory in the robot frame,
builds a new path from the robot's position and resamples it with
`frames.resample_arclength`, so each result has W waypoints 0.1 m apart in
arc length. Unlike the expert (which stops where its episode ends), an
augmented path always runs the full horizon W * spacing: a short expert path
is first extended straight along its last heading.

Kinds (cycled over the A slots, in the order given):
- "rotate": rotate the path about the robot by U(-rotate_max, rotate_max),
  then re-interpolate with a cubic spline through the rotated waypoints (NavDP).
- "lateral": shift the path sideways along its normal by +-U(lateral_max/4,
  lateral_max), ramped in smoothly over the first metre.
- "obstacle": drive straight at the nearest obstacle point within
  +-rotate_max of the heading (unsafe by construction); "arc" without one.
- "arc": a constant-curvature arc with |curvature| <= 1.25 /m.

Shapes: W waypoints, A augmentations, M obstacle points.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from navcmpo.frames import path_length, resample_arclength

AUG_KINDS = ("rotate", "lateral", "obstacle", "arc")
_DENSE = 0.01  # metres between the points of a dense intermediate polyline
_MAX_CURVATURE = 1.25


def _polyline(traj: np.ndarray) -> np.ndarray:
    """(W,3) robot-frame waypoints -> (P,2) polyline from the origin, repeated points dropped."""
    pts = np.concatenate([np.zeros((1, 2)), np.asarray(traj, np.float64)[:, :2]])
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return pts[np.concatenate([[True], step > 1e-9])]


def extended_path(traj: np.ndarray, length: float, spacing: float) -> np.ndarray:
    """The expert polyline, continued straight along its last heading to at least `length` metres."""
    pts = _polyline(traj)
    missing = length + spacing - path_length(pts)
    if missing <= 0:
        return pts
    yaw = float(traj[-1, 2])
    steps = spacing * np.arange(1, int(np.ceil(missing / spacing)) + 1)
    tail = pts[-1] + steps[:, None] * np.array([np.cos(yaw), np.sin(yaw)])
    return np.concatenate([pts, tail])


def _densify(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P,2) polyline -> (Q,2) points every _DENSE metres and their arc lengths (Q,)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    t = np.arange(0.0, s[-1] + 1e-12, _DENSE)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1), t


def rotated(path: np.ndarray, theta: float) -> np.ndarray:
    """Rotate (P,2) about the origin by theta and re-interpolate with a cubic spline; (Q,2) dense."""
    c, s = np.cos(theta), np.sin(theta)
    pts = path @ np.array([[c, s], [-s, c]])
    knots = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    spline = CubicSpline(knots, pts, axis=0, bc_type="natural")
    return spline(np.arange(0.0, knots[-1] + 1e-12, _DENSE))


def lateral(path: np.ndarray, offset: float, ramp: float = 1.0) -> np.ndarray:
    """Shift (P,2) along its left normal by `offset`, smoothstep-ramped over `ramp` metres; (Q,2)."""
    dense, s = _densify(path)
    tangent = np.gradient(dense, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    u = np.clip(s / ramp, 0.0, 1.0)
    return dense + (offset * u * u * (3 - 2 * u))[:, None] * normal


def arc(curvature: float, length: float) -> np.ndarray:
    """A constant-curvature arc from the origin along +x; (Q,2)."""
    s = np.arange(0.0, length + 1e-12, _DENSE)
    if abs(curvature) < 1e-6:
        return np.stack([s, np.zeros_like(s)], axis=1)
    return np.stack([np.sin(curvature * s) / curvature, (1 - np.cos(curvature * s)) / curvature], axis=1)


def toward(target: np.ndarray, length: float) -> np.ndarray:
    """A straight line from the origin through `target` (2,), `length` metres long; (2,2)."""
    direction = target / max(float(np.linalg.norm(target)), 1e-9)
    return np.stack([np.zeros(2), direction * length])


def nearest_ahead(obstacles: np.ndarray | None, cone: float, reach: float) -> np.ndarray | None:
    """The nearest (M,2) robot-frame point within +-cone of +x and `reach` metres, or None."""
    if obstacles is None or len(obstacles) == 0:
        return None
    d = np.linalg.norm(obstacles, axis=1)
    ok = (np.abs(np.arctan2(obstacles[:, 1], obstacles[:, 0])) <= cone) & (d <= reach) & (d > 1e-6)
    if not ok.any():
        return None
    return obstacles[np.flatnonzero(ok)[np.argmin(d[ok])]]


def augment_trajectories(
    traj: np.ndarray,
    rng: np.random.Generator,
    A: int,
    *,
    kinds=AUG_KINDS,
    rotate_max: float = np.pi / 3,
    lateral_max: float = 0.6,
    spacing: float = 0.1,
    obstacles: np.ndarray | None = None,
) -> np.ndarray:
    """(W,3) expert trajectory (robot frame) -> (A,W,3) augmented ones, kinds cycled over A.

    `obstacles` (M,2) are obstacle points in the robot frame near the robot,
    used by the "obstacle" kind.
    """
    W = len(traj)
    length = W * spacing
    out = np.empty((A, W, 3))
    path = None
    for a in range(A):
        kind = kinds[a % len(kinds)]
        target = nearest_ahead(obstacles, rotate_max, length) if kind == "obstacle" else None
        if kind in ("rotate", "lateral") and path is None:
            path = extended_path(traj, 2 * length + lateral_max, spacing)  # slack for inward shifts
        if kind == "rotate":
            curve = rotated(path, rng.uniform(-rotate_max, rotate_max))
        elif kind == "lateral":
            curve = lateral(path, rng.choice([-1.0, 1.0]) * rng.uniform(lateral_max / 4, lateral_max))
        elif target is not None:
            curve = toward(target + rng.normal(0.0, 0.05, 2), length + spacing)
        else:
            curve = arc(rng.uniform(-_MAX_CURVATURE, _MAX_CURVATURE), length + spacing)
        out[a] = resample_arclength(curve, spacing, W, start_yaw=0.0)
    return out
