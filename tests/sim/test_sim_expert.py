"""Expert planner, trajectories, episode sampling and the tracker."""

import numpy as np
import pytest

from navcmpo.errors import NavcmpoError
from navcmpo.frames import poses_to_world
from navcmpo.sim.control import follow
from navcmpo.sim.episodes import distance_range, perturb_start, sample_start_goal
from navcmpo.sim.expert import expert_trajectory, plan_path
from navcmpo.sim.geometry import SceneGeometry
from navcmpo.sim.robots import get_robot
from navcmpo.sim.scenes import FAMILIES, SceneSpec, generate_scene
from tests.sim.test_sim_geometry import box

RADIUS = get_robot("dingo").radius


def dense(path, step=0.02):
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


@pytest.fixture(scope="module")
def geometries():
    return {f: SceneGeometry.from_spec(generate_scene(f, 1)) for f in FAMILIES}


@pytest.mark.parametrize("family", FAMILIES)
def test_expert_paths_are_collision_free(geometries, family):
    g = geometries[family]
    rng = np.random.default_rng(0)
    for _ in range(2):
        start, goal, geo = sample_start_goal(g, family, rng, RADIUS)
        lo, hi = distance_range(family)
        assert lo <= geo <= hi
        path = plan_path(g, start[:2], goal, RADIUS)
        assert path is not None
        np.testing.assert_allclose(path[0], start[:2]) and np.testing.assert_allclose(path[-1], goal)
        assert g.esdf_at(dense(path)).min() >= RADIUS - 1e-6  # the disc never touches an obstacle
        length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
        assert geo * 0.9 <= length <= geo * 1.3  # near the geodesic, not a wandering path


def test_expert_trajectory_spacing_and_frame():
    g = SceneGeometry.from_spec(SceneSpec("home", 0, (0.0, 0.0, 10.0, 6.0), [box(5.0, 2.25, 0.2, 4.5)]))
    pose = np.array([2.0, 3.0, 0.5])
    path = plan_path(g, pose[:2], (8.0, 3.0), RADIUS)
    traj = expert_trajectory(g, path, pose, 0.1, 24)
    assert traj.shape == (24, 3) and traj.dtype == np.float32
    steps = np.linalg.norm(np.diff(np.concatenate([[[0, 0]], traj[:, :2]]), axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.1, atol=0.01)
    world = poses_to_world(traj.astype(np.float64), pose)
    assert world[-1, 1] > 3.5  # the expert heads for the gap above the wall, not straight at the goal
    near_wall = plan_path(g, pose[:2], (5.0, 1.0), RADIUS)  # a goal inside the wall: the nearest free cell
    assert np.linalg.norm(near_wall[-1] - [5.0, 1.0]) < 0.45 and g.esdf_at(dense(near_wall)).min() >= RADIUS - 1e-6
    block = SceneGeometry.from_spec(SceneSpec("home", 0, (0.0, 0.0, 10.0, 6.0), [box(5.0, 3.0, 3.0, 3.0)]))
    assert plan_path(block, pose[:2], (5.0, 3.0), RADIUS) is None


def test_sampling_fails_with_a_clear_message():
    g = SceneGeometry.from_spec(SceneSpec("home", 7, (0.0, 0.0, 6.0, 6.0), []))
    with pytest.raises(NavcmpoError, match=r"scene home/7: no start/goal pair with geodesic distance in \[20, 30\] m"):
        sample_start_goal(g, "home", np.random.default_rng(0), RADIUS, (20.0, 30.0), max_tries=3)


def test_recovery_start_is_off_the_path_and_free(geometries):
    g = geometries["cluttered-easy"]
    start, goal, _ = sample_start_goal(g, "cluttered-easy", np.random.default_rng(1), RADIUS)
    path = plan_path(g, start[:2], goal, RADIUS)
    pose = perturb_start(g, path, np.random.default_rng(2), RADIUS)
    assert pose is not None and g.esdf_at(pose[:2]) >= RADIUS
    assert np.min(np.linalg.norm(dense(path) - pose[:2], axis=1)) > 0.2


def test_tracker_follows_and_contact_blocks():
    robot = get_robot("dingo")
    g = SceneGeometry.from_spec(SceneSpec("home", 0, (0.0, 0.0, 10.0, 6.0), [box(4.0, 3.0, 0.2, 6.0)]))
    line = np.stack([np.arange(1, 25) * 0.1, np.zeros(24), np.zeros(24)], 1)
    poses, hits = follow(g, robot, line, np.array([1.0, 3.0, 0.0]), steps=10, dt=0.1)
    assert hits == 0 and poses[-1, 0] == pytest.approx(1.0 + 0.5, abs=0.05)  # 1 s at v_max 0.5 m/s
    assert abs(poses[-1, 1] - 3.0) < 0.01
    # Driving at the wall (face at x = 3.9): the disc stops one radius short and collisions count.
    poses, hits = follow(g, robot, line, np.array([3.2, 3.0, 0.0]), steps=10, dt=0.1)
    assert hits > 0 and poses[-1, 0] <= 3.9 - robot.radius + 0.01 and g.esdf_at(poses[-1, :2]) >= robot.radius - 1e-6
    # A trajectory behind the robot: it turns in place first.
    poses, _ = follow(g, robot, line * [-1, 1, 1], np.array([2.0, 3.0, 0.0]), steps=3, dt=0.1)
    assert np.allclose(poses[:, :2], [2.0, 3.0]) and poses[-1, 2] > 0.1


def test_expert_margin_is_the_clearance_kept_around_a_corner():
    # a wall with a 1.5 m gap above it: the path rounds the wall's end, where there is room for any margin here
    g = SceneGeometry.from_spec(SceneSpec("home", 0, (0.0, 0.0, 10.0, 6.0), [box(5.0, 2.25, 0.2, 4.5)]))
    clear = [g.esdf_at(dense(plan_path(g, (2.0, 3.0), (8.0, 3.0), RADIUS, m))).min() - RADIUS for m in (0.0, 0.1, 0.3)]
    assert clear[0] < clear[1] < clear[2]
    assert clear[1] >= 0.1 - 0.01 and clear[2] >= 0.3 - 0.01  # each margin kept, to the grid's resolution
