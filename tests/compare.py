"""Comparing two computations of the same plan so that another CPU's float32 rounding cannot fail the test.

Positions are compared in metres; yaw (derived from the path's tangent with `scaled_xy`) only where the step
into the waypoint is long enough to define a heading, to the error its positions' rounding allows; the chosen
trajectory only where the best score leads the next by more than the scores' rounding.

Shapes: (..., W, 3) waypoints x, y, yaw; plans as navcmpo.models.policy.PlanResult (trajectory (B, W, 3),
candidates (B, K, W, 3), scores (B, K)).
"""

import numpy as np

# 10 um: 40x float32's spacing at 2.4 m (the 24th waypoint), while a real bug moves a waypoint by cm
POSITION_ATOL = 1e-5
# a tenth of the 0.1 m label spacing: a shorter step's heading is set by rounding, not by the plan
MIN_STEP = 0.01
# critic scores are O(1): 80x float32's spacing at 1, far below the gaps between a trained critic's candidates
SCORE_ATOL = 1e-5


def assert_same_waypoints(actual, desired, atol: float = POSITION_ATOL) -> None:
    """x, y within `atol` metres; yaw where the step into a waypoint is >= MIN_STEP, within 3 * atol / step rad
    (the direction of a step whose two ends each moved by up to atol, with a margin over 2 * sqrt(2))."""
    actual, desired = np.asarray(actual, np.float64), np.asarray(desired, np.float64)
    assert actual.shape == desired.shape, (actual.shape, desired.shape)
    np.testing.assert_allclose(actual[..., :2], desired[..., :2], atol=atol, rtol=0, err_msg="positions (m)")
    xy = desired[..., :2]
    step = np.linalg.norm(np.diff(xy, axis=-2, prepend=np.zeros_like(xy[..., :1, :])), axis=-1)
    dyaw = np.abs(np.angle(np.exp(1j * (actual[..., 2] - desired[..., 2]))))  # wrapped to [0, pi]
    long = step >= MIN_STEP
    bad = long & (dyaw > 3 * atol / np.maximum(step, MIN_STEP))
    assert not bad.any(), (f"yaw differs at {np.argwhere(bad)[:5].tolist()} by {dyaw[bad][:5]} rad "
                           f"(steps {step[bad][:5]} m)")


def assert_same_plan(actual, desired, score_atol: float = SCORE_ATOL) -> None:
    """Candidates by assert_same_waypoints, scores within score_atol, the chosen trajectories where the best
    score leads the next by more than 2 * score_atol (closer, rounding may pick the other one)."""
    assert_same_waypoints(actual.candidates, desired.candidates)
    np.testing.assert_allclose(actual.scores, desired.scores, atol=score_atol, rtol=0, err_msg="scores")
    top = np.sort(np.asarray(desired.scores), axis=1)
    clear = top[:, -1] - top[:, -2] > 2 * score_atol if top.shape[1] > 1 else np.ones(len(top), bool)
    assert clear.any(), "no environment's best score is clear of the next: pick another seed"
    assert_same_waypoints(np.asarray(actual.trajectory)[clear], np.asarray(desired.trajectory)[clear])
