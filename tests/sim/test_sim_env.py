"""NavEnv: gymnasium API, the expert reaches goals, straight fails behind a wall, vector envs."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from navcmpo.sim.env import REWARD_TERMS, NavEnv
from navcmpo.sim.expert import straight_trajectory
from navcmpo.sim.scenes import SceneSpec
from tests.sim.test_sim_geometry import box

INFO_KEYS = {"pose", "goal", "distance_to_goal", "geodesic_to_goal", "collisions", "collided", "path_length",
             "reward_terms", "termination", "geodesic_length", "scene"}


@pytest.fixture
def env(tiny_cfg):
    e = NavEnv(tiny_cfg, robot="dingo", family="cluttered-easy", scene_seed=0, render_mode="rgb_array")
    yield e
    e.close()


def wall_spec():
    """A wall across a 10 x 6 m room with a gap at the top; start left, goal right of it."""
    return SceneSpec("home", 0, (0.0, 0.0, 10.0, 6.0), [box(5.0, 2.25, 0.2, 4.5, role="wall")])


def run(env, policy, options, max_steps=80):
    obs, info = env.reset(options=options)
    for _ in range(max_steps):
        obs, reward, term, trunc, info = env.step(policy(obs))
        if term or trunc:
            break
    return info


def test_env_checker_passes(env):
    check_env(env, skip_render_check=False)


def test_observation_and_info(env, tiny_cfg):
    obs, info = env.reset(seed=3)
    sim = tiny_cfg.sim
    assert obs["rgb"].shape == (sim.rgb_history, sim.image_height, sim.image_width, 3)
    assert not obs["rgb"][:-1].any() and obs["rgb"][-1].any()  # slots before the episode start are zeros
    assert INFO_KEYS <= set(info) and info["scene"] == ("cluttered-easy", 0)
    obs2, info2 = env.reset(seed=3)
    assert np.array_equal(info["pose"], info2["pose"]) and np.array_equal(obs["depth"], obs2["depth"])
    progress = 0.0
    for _ in range(14):  # the expert may turn in place first (up to ~6 s), then drives to the goal
        obs, _, _, _, info = env.step(env.expert_action())
        progress += info["reward_terms"]["progress"]
    assert obs["rgb"][0].any() and not np.array_equal(obs["rgb"][0], obs["rgb"][-1])  # the previous frame by now
    assert info["path_length"] > 0 and set(info["reward_terms"]) == set(REWARD_TERMS)
    assert progress > 0.3 and info["geodesic_to_goal"] < info["geodesic_length"]
    assert len(env.path) == 1 + 14 * env.ctrl_steps


def test_expert_succeeds_and_straight_fails_behind_a_wall(env):
    options = {"spec": wall_spec(), "start": np.array([2.0, 2.0, 0.0]), "goal": np.array([8.0, 2.0])}
    info = run(env, lambda obs: env.expert_action(), options)
    assert info["termination"] == "success" and info["collisions"] == 0
    assert info["path_length"] >= info["geodesic_length"] - 1.2  # success 1 m before the goal
    info = run(env, lambda obs: straight_trajectory(obs["goal"], 0.1, 24), options)
    assert info["termination"] in ("stuck", "timeout") and info["collisions"] > 0


def test_random_family_scene_via_options(env):
    obs, info = env.reset(seed=1, options={"scene": ("commercial", 2)})
    assert info["scene"] == ("commercial", 2) and env.geometry.spec.family == "commercial"
    assert np.isfinite(info["geodesic_length"]) and info["geodesic_length"] > 0


def test_vector_env(tiny_cfg):
    venv = gym.vector.SyncVectorEnv([lambda s=s: NavEnv(tiny_cfg, scene_seed=s) for s in range(2)])
    obs, _ = venv.reset(seed=0)
    assert obs["rgb"].shape[0] == 2 and obs["goal"].shape == (2, 2)
    obs, reward, term, trunc, info = venv.step(venv.action_space.sample())
    assert reward.shape == (2,) and "collisions" in info
    venv.close()


def test_history_stride_and_zero_padding():
    from navcmpo.config import load_config

    cfg = load_config("tiny", overrides=["sim.rgb_history=3", "sim.history_stride=2"])
    env = NavEnv(cfg, family="home", scene_seed=1)
    obs, _ = env.reset(seed=0)
    newest = [obs["rgb"][-1]]
    for step in range(5):
        obs, *_ = env.step(env.expert_action())
        newest.append(obs["rgb"][-1])
        want = [newest[i] if i >= 0 else np.zeros_like(newest[0]) for i in (step + 1 - 4, step + 1 - 2, step + 1)]
        np.testing.assert_array_equal(obs["rgb"], np.stack(want))
    env.close()


def test_odometry_is_the_last_poses_in_the_robot_frame():
    from navcmpo.config import load_config
    from navcmpo.frames import poses_to_robot

    env = NavEnv(load_config("tiny", overrides=["sim.odometry=3"]), family="home", scene_seed=1)
    check_env(env)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["odom"], np.zeros((3, 3), np.float32))  # it stood at its start
    poses = [env.pose.copy()]
    for step in range(5):
        obs, *_ = env.step(env.expert_action())
        poses.append(env.pose.copy())
        past = [poses[max(i, 0)] for i in range(len(poses) - 4, len(poses) - 1)]
        np.testing.assert_allclose(obs["odom"], poses_to_robot(np.array(past), poses[-1]), atol=1e-6)
    assert np.linalg.norm(obs["odom"][0, :2]) > 0.1  # the expert drove: the oldest pose lies behind
    env.close()
    assert "odom" not in NavEnv(load_config("tiny"), family="home", scene_seed=1).reset(seed=0)[0]


def test_async_vector_env(tiny_cfg):
    venv = gym.vector.AsyncVectorEnv([lambda s=s: NavEnv(tiny_cfg, family="home", scene_seed=s) for s in range(2)])
    try:
        obs, _ = venv.reset(seed=0)
        for _ in range(3):
            obs, reward, term, trunc, info = venv.step(venv.action_space.sample())
        assert obs["depth"].shape == (2, tiny_cfg.sim.image_height, tiny_cfg.sim.image_width)
        assert np.isfinite(reward).all() and info["collisions"].shape == (2,)
    finally:
        venv.close()


def test_turn_side_is_where_the_tracker_turns_in_place():
    from navcmpo.sim.control import turn_side

    s = 0.1 * np.arange(1, 25)[:, None]
    ahead, left = np.concatenate([s, 0 * s, 0 * s], 1), np.concatenate([0 * s, s, 0 * s], 1)
    slight = np.concatenate([s, 0.3 * s, 0 * s], 1)  # 17 degrees: the tracker drives and steers
    assert turn_side(np.stack([ahead, left, left * [1, -1, 1], slight, np.zeros((24, 3))])).tolist() == [0, 1, -1, 0, 0]


def test_reward_weights_come_from_the_stage2_config(tiny_cfg):
    rewards = {}
    for w in (1.0, 3.0):
        cfg = tiny_cfg.model_copy(update={"stage2": tiny_cfg.stage2.model_copy(update={"reward_progress": w})})
        env = NavEnv(cfg)
        obs, _ = env.reset(seed=4)
        traj = straight_trajectory(np.asarray(obs["goal"], np.float64), cfg.labels.spacing, cfg.labels.waypoints)
        _, reward, _, _, info = env.step(traj.astype(np.float32))
        t = info["reward_terms"]
        assert t["progress"] > 0
        s2 = cfg.stage2
        rewards[w] = (reward + s2.reward_clearance * t["clearance"] + s2.reward_collision * t["collision"]
                      - s2.reward_success * t["success"] + s2.reward_stuck * t["stuck"])
        env.close()
    assert rewards[3.0] == pytest.approx(3.0 * rewards[1.0])


def test_the_reward_pays_success_and_charges_stuck_and_clearance_by_distance(tiny_cfg):
    """A success from a state returns more than a failure from it: success pays once, stuck costs once, and the
    clearance penalty grows from 0 at d_safe to its weight at contact."""
    from navcmpo.sim.scenes import SceneSpec

    s2 = tiny_cfg.stage2
    env = NavEnv(tiny_cfg)
    spec = SceneSpec("cluttered-easy", 0, (0.0, 0.0, 8.0, 4.0), [])
    obs, _ = env.reset(options={"spec": spec, "start": np.array([2.0, 2.0, 0.0]), "goal": np.array([2.6, 2.0])})
    _, reward, term, _, info = env.step(straight_trajectory(obs["goal"], 0.1, 24).astype(np.float32))
    assert term and info["termination"] == "success" and info["reward_terms"]["success"] == 1.0
    assert reward == pytest.approx(s2.reward_progress * info["reward_terms"]["progress"] + s2.reward_success)
    # parked beside the room's wall until the stuck window ends: the clearance term, then the stuck penalty
    d_safe = env.d_safe
    obs, _ = env.reset(options={"spec": spec, "start": np.array([env.robot.radius + 0.02, 2.0, np.pi]),
                                "goal": np.array([6.0, 2.0])})
    total, steps = 0.0, 0
    while True:
        _, reward, term, trunc, info = env.step(np.zeros((24, 3), np.float32))
        total, steps = total + reward, steps + 1
        if term or trunc:
            break
    t = info["reward_terms"]
    assert info["termination"] == "stuck" and t["stuck"] == 1.0
    assert 0.5 < t["clearance"] <= 1.0 and d_safe > env.robot.radius
    assert total == pytest.approx(-steps * s2.reward_clearance * t["clearance"] - s2.reward_stuck, rel=1e-6)
    env.close()
