"""Start/goal sampling with a geodesic distance range per family, and recovery starts.

Ranges follow NavDP's benchmark: 10-30 m in the cluttered families, 4-10 m in
indoor ones. `distance_range(family, cap)` shrinks a range to what a time limit
allows (cap = metres the robot can drive in about half the episode time).
"""

from __future__ import annotations

import math

import numpy as np

from navcmpo.config import check_families
from navcmpo.errors import NavcmpoError
from navcmpo.frames import arc_length, wrap_angle
from navcmpo.sim.geometry import SceneGeometry

DISTANCE_RANGES = {"cluttered-easy": (10.0, 30.0), "cluttered-hard": (10.0, 30.0), "home": (4.0, 10.0),
                   "commercial": (4.0, 10.0)}
START_CLEARANCE = 0.2  # extra free space around start and goal beyond the radius, metres
GOAL_TRIES = 25


def distance_range(family: str, cap: float | None = None) -> tuple[float, float]:
    check_families([family], allow_all=False)
    return _capped(*DISTANCE_RANGES[family], cap)


def scene_distance_range(spec, cap: float | None = None) -> tuple[float, float]:
    """The range of a scene: its family's, or for a scene from a file the range of its options."""
    if spec.source is None:
        return distance_range(spec.family, cap)
    return _capped(*spec.source["options"]["distance_range"], cap)


def _capped(lo: float, hi: float, cap: float | None) -> tuple[float, float]:
    if cap is not None and cap < hi:
        hi = max(cap, 1.0)
        lo = min(lo, 0.5 * hi)
    return lo, hi


def sample_start_goal(geometry: SceneGeometry, family: str, rng: np.random.Generator, radius: float,
                      dist_range: tuple[float, float] | None = None, max_tries: int = GOAL_TRIES):
    """Returns (start_pose (3,), goal_xy (2,), geodesic_length) with the geodesic length in range.

    Goals are drawn from free cells; for each goal one geodesic field gives all
    starts in range. Fails after `max_tries` goals with a NavcmpoError naming
    the scene and the range.
    """
    lo, hi = dist_range or scene_distance_range(geometry.spec)
    free_r, free_c = geometry.start_cells(radius, START_CLEARANCE)
    if len(free_r) == 0:
        raise NavcmpoError(f"scene {geometry.spec.name} has no free space for a robot of radius {radius} m")
    for _ in range(max_tries):
        i = rng.integers(len(free_r))
        goal = geometry.cell_to_world(np.array([free_r[i], free_c[i]]))
        field = geometry.geodesic(goal, radius)
        d = field.distance[free_r, free_c]
        ok = np.nonzero((d >= lo) & (d <= hi))[0]
        if len(ok):
            j = ok[rng.integers(len(ok))]
            start = geometry.cell_to_world(np.array([free_r[j], free_c[j]]))
            yaw = rng.uniform(-math.pi, math.pi)
            return np.array([start[0], start[1], yaw]), np.asarray(goal, float), float(d[j])
    raise NavcmpoError(
        f"scene {geometry.spec.name}: no start/goal pair with geodesic distance in [{lo:g}, {hi:g}] m "
        f"after {max_tries} tries; use another scene or a wider distance range")


def perturb_start(geometry: SceneGeometry, path: np.ndarray, rng: np.random.Generator, radius: float,
                  offset: tuple[float, float] = (0.3, 0.9), max_heading: float = math.pi / 2, tries: int = 20):
    """A recovery start: a point 1-3 m along `path` (P, 2), shifted sideways, with its heading perturbed.

    Returns a pose (3,), or None when no shifted point with clearance exists.
    """
    s = arc_length(path)
    for _ in range(tries):
        at = min(rng.uniform(1.0, 3.0), s[-1] * 0.5)
        k = min(int(np.searchsorted(s, at)), len(path) - 2)
        tangent = path[k + 1] - path[k]
        heading = math.atan2(tangent[1], tangent[0])
        normal = np.array([-math.sin(heading), math.cos(heading)])
        xy = path[k] + normal * rng.uniform(*offset) * rng.choice([-1.0, 1.0])
        if geometry.esdf_at(xy) >= radius + 0.05:
            yaw = float(wrap_angle(heading + rng.uniform(-max_heading, max_heading)))
            return np.array([xy[0], xy[1], yaw])
    return None
