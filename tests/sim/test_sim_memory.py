"""The local grid (navcmpo.sim.memory): depth points land in the cells where they are, in the current robot
frame, from frames taken elsewhere too; NavEnv's grid marks only cells at obstacles."""

import math

import numpy as np
import pytest

from navcmpo.config import load_config
from navcmpo.sim.memory import DepthCamera, DepthMemory, local_grid
from navcmpo.sim.robots import get_robot

SIM = load_config("tiny", overrides=["sim.memory=2", "sim.memory_cells=32", "sim.memory_cell=0.1"]).sim


def _wall(distance: float, h: int = 32, w: int = 32) -> tuple[np.ndarray, DepthCamera]:
    """dingo's level camera facing a wall `distance` m ahead of the lens: depth along the axis is constant."""
    return np.full((h, w), distance, np.float32), DepthCamera.of(get_robot("dingo"), h, w)


def _cells(grid: np.ndarray, channel: int) -> set:
    return set(zip(*map(list, np.nonzero(grid[channel]))))


def test_a_wall_ahead_fills_the_row_at_its_distance():
    depth, cam = _wall(1.0)
    grid = local_grid(depth[None], np.zeros((1, 3)), cam, SIM)
    assert grid.shape == (2, 32, 32) and grid.dtype == np.float32
    x = get_robot("dingo").camera_forward + 1.0  # 1.15 m ahead of the base: cell row 16 + 11
    rows = {i for i, _ in _cells(grid, 0)}
    assert rows == {int(math.floor(x / 0.1 + 16))}
    cols = sorted(j for _, j in _cells(grid, 0))
    assert cols[0] < 16 <= cols[-1]  # the wall spans both sides of the heading
    assert {i for i, _ in _cells(grid, 1)} <= rows  # the floor seen is the wall's foot, below the band


def test_a_frame_from_elsewhere_is_placed_with_its_pose():
    depth, cam = _wall(1.0)
    now = local_grid(depth[None], np.zeros((1, 3)), cam, SIM)
    # the same view taken 0.5 m behind the robot's current pose: the wall is 0.5 m nearer now
    behind = local_grid(depth[None], np.array([[-0.5, 0.0, 0.0]]), cam, SIM)
    assert {i for i, _ in _cells(behind, 0)} == {i - 5 for i, _ in _cells(now, 0)}
    # taken facing left (yaw +90 degrees): the wall is beside the robot now, on its left (+y, high columns)
    left = local_grid(depth[None], np.array([[0.0, 0.0, math.pi / 2]]), cam, SIM)
    assert {j for _, j in _cells(left, 0)} == {i for i, _ in _cells(now, 0)}
    assert {i for i, _ in _cells(left, 0)} == {31 - j for _, j in _cells(now, 0)}


def test_readings_out_of_range_or_invalid_are_left_out():
    depth, cam = _wall(SIM.memory_range + 0.5)
    depth[:4] = 0.0
    assert local_grid(depth[None], np.zeros((1, 3)), cam, SIM).sum() == 0


def test_the_memory_keeps_its_frames_and_forgets_the_older_ones():
    depth, cam = _wall(1.0)
    mem = DepthMemory(SIM, cam)  # memory 2: the current frame and the last two
    first = mem.push(depth, np.array([0.0, 0.0, 0.0]))
    assert _cells(first, 0)
    for k in range(1, 3):  # the robot turned away: the walls seen now lie elsewhere
        grid = mem.push(np.zeros_like(depth), np.array([0.0, 0.0, k * 0.1]))
        assert _cells(grid, 0)  # the first wall is still remembered, rotated into the current frame
    assert not mem.push(np.zeros_like(depth), np.array([0.0, 0.0, 0.3])).any()  # three frames later it is gone
    mem.clear()
    assert not mem.push(np.zeros_like(depth), np.zeros(3)).any()


@pytest.mark.parametrize("robot", ["dingo", "go2"])
def test_the_env_grid_marks_only_cells_at_obstacles(robot):
    """Every occupied cell's centre lies within a cell's half diagonal (and a margin for go2's swaying camera,
    which the grid does not know) of an obstacle, over a drive in a cluttered scene, for both robots."""
    from navcmpo.frames import robot_to_world
    from navcmpo.sim.env import NavEnv

    cfg = load_config("default", overrides=["sim.memory=4"])
    env = NavEnv(cfg, robot=robot, family="cluttered-hard", scene_seed=3)
    obs, _ = env.reset(seed=1)
    G, c = cfg.sim.memory_cells, cfg.sim.memory_cell
    occupied = 0
    for k in range(8):
        a = np.zeros((24, 3), np.float32)
        a[:, 0] = 0.1 * np.arange(1, 25)
        a[:, 1] = 0.02 * np.arange(1, 25) * (1 if k < 4 else -1)
        obs, *_ = env.step(a)
        assert obs["grid"].shape == (2, G, G) and env.observation_space["grid"].contains(obs["grid"])
        i, j = np.nonzero(obs["grid"][0])
        xy = np.stack([(i - G / 2 + 0.5) * c, (j - G / 2 + 0.5) * c], 1)
        assert (env.geometry.esdf_at(robot_to_world(xy, env.pose)) < 0.1).all()  # half diagonal 0.071
        occupied += len(i)
    assert occupied > 0  # the drive saw obstacles


def test_eval_agents_place_the_grid_with_the_odometry_they_are_given():
    """--odometry true: the env's grid; estimated: the frames placed with the dead-reckoned poses (what the
    server does for a client without poses); none: every frame where the robot stands now."""
    from navcmpo.eval.agents import PolicyAgent
    from navcmpo.models.policy import build_policy
    from navcmpo.sim.env import NavEnv
    from navcmpo.sim.history import PlanOdometry
    from tests.synthetic import STATS

    cfg = load_config("default", overrides=["sim.memory=3"])
    env = NavEnv(cfg, robot="dingo", family="cluttered-hard", scene_seed=3)
    policy = build_policy(cfg, STATS)
    agents = {mode: PolicyAgent(policy, odometry=mode) for mode in ("true", "estimated", "none")}
    cam = DepthCamera.of(env.robot, 64, 64)
    est, odo, still = DepthMemory(cfg.sim, cam), PlanOdometry(1, env.robot, cfg.sim), DepthMemory(cfg.sim, cam)
    obs, _ = env.reset(seed=1)
    plan = np.zeros((24, 3), np.float32)
    plan[:, 0], plan[:, 1] = 0.1 * np.arange(1, 25), 0.03 * np.arange(1, 25)
    for _ in range(4):
        seen = {mode: a._odom(obs, env)["grid"] for mode, a in agents.items()}
        odo.observe()
        np.testing.assert_array_equal(seen["true"], obs["grid"])
        np.testing.assert_array_equal(seen["estimated"], est.push(obs["depth"], odo.pose))
        np.testing.assert_array_equal(seen["none"], still.push(obs["depth"], np.zeros(3)))
        for a in agents.values():
            if a.odo is not None:
                a.odo.executed(plan)
        odo.executed(plan)
        obs, *_ = env.step(plan)
    assert not np.array_equal(seen["estimated"], seen["none"])

