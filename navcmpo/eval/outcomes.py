"""How an episode ended, in the benchmark's failure taxonomy (every evaluation's records and summaries).

    end_outcome(termination, geometry, robot, pose) -> one of OUTCOMES

A stuck episode is told apart at its final pose: `stuck_ahead` where 5 cm straight ahead is blocked by the
contact rule (navcmpo.sim.control.step_unicycle) and the heading line meets an obstacle within 1 m (the
ESDF drops below 5 cm along it); `stuck_side` where it is blocked with no obstacle on the heading line
within 1 m: what holds the robot is beside its body, outside a forward camera's view; `stuck_free` where
nothing blocks it (it stopped or dithered in free space). Other endings keep their termination (collision:
the no-goal task's end at the first contact).
"""

from __future__ import annotations

import numpy as np

OUTCOMES = ("success", "stuck_side", "stuck_ahead", "stuck_free", "timeout", "collision", "error")
AHEAD_M = 1.0  # how far the heading line is searched for what blocks the robot
TOUCH_M = 0.05  # an ESDF below this on the line: an obstacle there


def end_outcome(termination: str, geometry, robot, pose) -> str:
    """The outcome of an episode that ended with `termination` at world pose (x, y, yaw)."""
    from navcmpo.sim.control import step_unicycle

    if termination != "stuck":
        return termination if termination in OUTCOMES else "error"
    pose = np.asarray(pose, dtype=np.float64)
    _, blocked = step_unicycle(geometry, robot, pose, 0.5, 0.0, 0.1)
    if not blocked:
        return "stuck_free"
    line = [float(geometry.esdf_point(pose[0] + s * np.cos(pose[2]), pose[1] + s * np.sin(pose[2])))
            for s in np.linspace(0.0, AHEAD_M, 21)]
    return "stuck_ahead" if min(line) < TOUCH_M else "stuck_side"


def outcome_counts(records) -> dict | None:
    """{outcome: episodes} of records that carry one; None where none does (files from before the taxonomy)."""
    known = [r["outcome"] for r in records if r.get("outcome")]
    if not known:
        return None
    return {o: sum(k == o for k in known) for o in OUTCOMES}
