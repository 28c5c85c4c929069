"""Per-client sessions (named by a header or a field; NavDP's clients share the default one) and the motion
estimate a client that sends no pose_data gets from an odometry checkpoint."""

import time

import numpy as np
import pytest
import requests

from navcmpo.serve.app import SESSION_HEADER, BackgroundServer, create_app
from navcmpo.serve.protocol import ProtocolError, step_request
from navcmpo.sim.history import FrameHistory, PlanOdometry

from .test_serve_protocol import _frames, navdp_nogoal_step, navdp_pointgoal_step, navdp_reset

TIMEOUT = 30


def _step(url, rgb, depth, goal, seed, session=None, header=False):
    files, data = step_request(rgb, depth, goal, "lossless", seed=seed)
    headers = {}
    if session and header:
        headers[SESSION_HEADER] = session
    elif session:
        data["session"] = session
    r = requests.post(f"{url}/pointgoal_step", files=files, data=data, headers=headers, timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    return np.array(r.json()["trajectory"])


def _reset(url, session=None, batch=1, header=False):
    doc = {"batch_size": batch, "stop_threshold": -1e9}
    headers = {SESSION_HEADER: session} if session and header else {}
    if session and not header:
        doc["session"] = session
    assert requests.post(f"{url}/navigator_reset", json=doc, headers=headers, timeout=TIMEOUT).ok


def test_two_sessions_stepping_env_0_get_the_plans_each_would_get_alone(server, service):
    h, w = service.input_hw
    rng = np.random.default_rng(5)
    shift = np.array([service.camera_forward, 0.0, 0.0])
    clients = {"robot": (True, FrameHistory(service.cfg.sim.rgb_history)), "eval": (False, FrameHistory(service.cfg.sim.rgb_history))}
    for name, (header, _) in clients.items():
        _reset(server.url, name, header=header)
    for step in range(3):
        for k, (name, (header, history)) in enumerate(clients.items()):
            rgb, depth = _frames(rng, 1, h, w)
            goal = np.array([[2.0 + k, -0.5]])
            got = _step(server.url, rgb, depth[..., 0], goal, 20 + step, name, header)
            want = service.policy.plan({"rgb": history.push(rgb[0])[None], "depth": depth[..., 0],
                                        "goal": goal.astype(np.float32)}, seed=20 + step)
            np.testing.assert_allclose(got, want.trajectory - shift, atol=1e-6, err_msg=f"{name} step {step}")


def test_a_session_reset_leaves_the_other_sessions_history(server, service):
    h, w = service.input_hw
    rng = np.random.default_rng(6)
    shift = np.array([service.camera_forward, 0.0, 0.0])
    history = FrameHistory(service.cfg.sim.rgb_history)
    _reset(server.url, "a")
    goal = np.array([[3.0, 0.5]])
    for step in range(3):
        if step == 2:  # everything another client can reset: its own session, its env 0, the default session
            _reset(server.url, "b", batch=2)
            assert requests.post(f"{server.url}/navigator_reset_env", json={"env_id": 0, "session": "b"}, timeout=TIMEOUT).ok
            _reset(server.url)
        rgb, depth = _frames(rng, 1, h, w)
        got = _step(server.url, rgb, depth[..., 0], goal, 40 + step, "a")
        want = service.policy.plan({"rgb": history.push(rgb[0])[None], "depth": depth[..., 0],
                                    "goal": goal.astype(np.float32)}, seed=40 + step)
        np.testing.assert_allclose(got, want.trajectory - shift, atol=1e-6)
    blank = FrameHistory(service.cfg.sim.rgb_history).push(rgb[0])[None]  # what a cleared history would give
    cleared = service.policy.plan({"rgb": blank, "depth": depth[..., 0], "goal": goal.astype(np.float32)}, seed=42)
    assert np.abs(cleared.trajectory - shift - got).max() > 1e-4  # the check above can tell the two apart
    doc = requests.get(f"{server.url}/health", timeout=TIMEOUT).json()
    assert doc["batch_size"] == 1 and doc["sessions"]["open"] >= 3


def test_sessions_are_capped_and_idle_ones_expire():
    from navcmpo.config import load_config
    from navcmpo.models.policy import build_policy
    from navcmpo.serve.service import PlanningService
    from tests.synthetic import STATS

    cfg = load_config("tiny")
    service = PlanningService(build_policy(cfg, STATS).eval(), cfg, max_sessions=2, session_idle_s=0.3, max_envs=10)
    service.reset({"batch_size": 4}, "s1")
    service.reset({"batch_size": 4}, "s2")
    with pytest.raises(ProtocolError, match="limit of 2 sessions") as exc:
        service.reset({"batch_size": 1}, "s3")
    assert exc.value.status == 429
    service.reset({"batch_size": 6}, "s2")  # a session's own reset replaces it: 4 + 6 environments
    with pytest.raises(ProtocolError, match="batch_size 7: the other sessions hold 6 of the server's 10 environments"):
        service.reset({"batch_size": 7}, "s1")
    time.sleep(0.4)
    service.reset({"batch_size": 1}, "s3")  # s1 and s2 idled out
    assert sorted(service.sessions) == ["s3"]
    with pytest.raises(ProtocolError, match="session 's1'") as exc:
        service.require_reset("s1")
    assert exc.value.status == 409


def test_a_navdp_client_without_poses_is_served_by_an_odometry_checkpoint(odometry_ckpt):
    """NavDP's client sends no pose_data: the server estimates the motion from the trajectories it returned
    (PlanOdometry), so the replies are the in-process plans on that estimate."""
    from navcmpo.serve import load_service

    service = load_service(odometry_ckpt)
    B, K = 2, service.plan["candidates"]
    with BackgroundServer(create_app(service), "127.0.0.1", 0) as srv:
        assert navdp_reset(srv.url, np.array([[400.0, 0, 320], [0, 400.0, 180], [0, 0, 1]]), -3.0, B) == "navcmpo-navcmp"
        rng = np.random.default_rng(0)
        goals = np.array([[3.0, 1.0], [5.0, -2.0]])
        for _ in range(3):  # NavDP's encodings, a camera of another size than the checkpoint's
            traj, all_traj, values = navdp_pointgoal_step(srv.url, goals, *_frames(rng, B, 36, 64))
            assert traj.shape == (B, 24, 3) and all_traj.shape == (B, K, 24, 3) and values.shape == (B, K)
            assert np.isfinite(traj).all() and np.isfinite(values).all()

        _reset(srv.url, "exact")
        h, w = service.input_hw
        odo = PlanOdometry(3, service.robot, service.cfg.sim)
        frames = FrameHistory(service.cfg.sim.rgb_history)
        goal = np.array([[2.5, 1.0]])
        shift = np.array([service.camera_forward, 0.0, 0.0])
        odoms = []
        for step in range(4):
            rgb, depth = _frames(rng, 1, h, w)
            got = _step(srv.url, rgb, depth[..., 0], goal, 7 + step, "exact")
            odoms.append(odo.observe())
            want = service.policy.plan({"rgb": frames.push(rgb[0])[None], "depth": depth[..., 0],
                                        "goal": goal.astype(np.float32), "odom": odoms[-1][None]}, seed=7 + step)
            np.testing.assert_allclose(got, want.trajectory - shift, atol=1e-5)
            odo.executed(want.trajectory[0])
        assert np.abs(odoms[-1]).max() > 0.05  # the estimate moved: the robot was seen driving its plans


def test_the_motion_estimate_follows_a_plan_as_the_simulator_does_in_free_space():
    from navcmpo.config import load_config
    from navcmpo.sim.control import control_steps, follow
    from navcmpo.sim.robots import get_robot

    cfg, robot = load_config("tiny"), get_robot("dingo")
    odo = PlanOdometry(2, robot, cfg.sim)
    np.testing.assert_array_equal(odo.observe(), np.zeros((2, 3)))  # at the start: standing still
    arc = np.stack([np.linspace(0.1, 2.4, 24), 0.02 * np.arange(1, 25) ** 1.5, np.zeros(24)], 1)
    odo.executed(arc)
    steps, dt = control_steps(cfg.sim)
    poses, _ = follow(None, robot, arc, np.zeros(3), steps, dt)
    np.testing.assert_allclose(odo.pose, poses[-1])
    assert 0.5 * robot.v_max * cfg.sim.plan_interval_s < np.hypot(*odo.pose[:2]) <= robot.v_max * cfg.sim.plan_interval_s
    past = odo.observe()
    assert past[-1, 0] < -0.1  # the start lies behind the robot now
    odo.observe(np.array([5.0, 5.0, 1.0]))  # a given pose replaces the estimate
    assert odo.pose.tolist() == [5.0, 5.0, 1.0]


def test_a_stage2_checkpoint_is_served_for_the_robot_it_was_adapted_to(tmp_path):
    """A Stage 2 checkpoint (method navcmpo) keeps its data's robot in data.robot: without --robot the server
    estimates motion and offsets the camera with stage2.robot's body, a Stage 1 checkpoint with data.robot's."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from navcmpo.serve import load_service
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=["data.robot=dingo", "stage2.robot=go2"])
    torch.manual_seed(0)
    policy = build_policy(cfg, STATS).eval()
    stage1 = save_checkpoint(tmp_path / "s1", policy, cfg, STATS)
    stage2 = save_checkpoint(tmp_path / "s2", policy, cfg, STATS, method="navcmpo")
    assert load_service(stage1).robot.name == "dingo"
    service = load_service(stage2)
    assert service.robot.name == "go2"
    assert service.camera_forward == service.robot.camera_forward
    assert load_service(stage2, robot="dingo").robot.name == "dingo"


def test_a_memory_policy_is_served_its_local_grid_from_the_frames_and_poses_it_is_sent(tmp_path):
    """The server builds each environment's local grid (sim.memory) from the depth frames it receives, placed
    with the poses sent (else estimated), back-projected with the client's camera matrix moved as the frames
    are fitted to the policy's input (else the robot's)."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from navcmpo.serve import load_service
    from navcmpo.serve.service import fit_image
    from navcmpo.sim.memory import DepthCamera, DepthMemory, back_project
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=["sim.memory=2", "sim.memory_cells=16"])
    torch.manual_seed(0)
    service = load_service(save_checkpoint(tmp_path / "m", build_policy(cfg, STATS).eval(), cfg, STATS))
    robot = service.robot
    np.testing.assert_allclose(service.grid_camera(robot.intrinsics(64, 64), (64, 64)).K, robot.intrinsics(32, 32))
    K_wide = np.array([[320.0, 0, 320], [0, 320.0, 180], [0, 0, 1]])
    wide = service.grid_camera(K_wide, (360, 640))
    np.testing.assert_allclose(wide.K, [[16.0, 0, 16], [0, 16.0, 16], [0, 0, 1]])  # 1/20, centred 7 px down
    # the floor as a 360 x 640 client camera (dingo's level mount) sees it, fitted as the server fits it: with
    # the moved K every fitted point lies on the floor; with the client's K merely scaled (not moved down with
    # the padding) the points would lie 0.2-0.6 m under it
    v = np.arange(360)[:, None] + 0.5 - 180
    floor = np.where(v > 0, robot.camera_height * 320.0 / np.maximum(v, 1e-9), 0.0) * np.ones((1, 640))
    fitted = fit_image(floor.astype(np.float32), 32, 32, nearest=True)
    heights = back_project(fitted, wide, cfg.sim)[:, 2]
    assert len(heights) > 20 and np.abs(heights).max() < 0.03
    unmoved = DepthCamera(K_wide * np.array([[0.05], [0.05], [1]]), wide.base_to_camera)
    assert back_project(fitted, unmoved, cfg.sim)[:, 2].max() < -0.15

    service.reset({"batch_size": 1, "intrinsic": robot.intrinsics(64, 64).tolist()}, "g")
    grids, plan = [], service.policy.plan
    service.policy.plan = lambda obs, **kw: grids.append(obs["grid"].copy()) or plan(obs, **kw)
    rng = np.random.default_rng(0)
    mem = DepthMemory(cfg.sim, DepthCamera.of(robot, 32, 32))
    for k in range(3):  # a wall 1.0, 1.2, 1.4 m ahead of a robot that drives and turns
        depth = np.full((1, 64, 64), 1.0 + 0.2 * k, np.float32)
        pose = np.array([[0.3 * k, 0.0, 0.1 * k]])
        rgb = rng.integers(0, 255, (1, 64, 64, 3), dtype=np.uint8)
        service.step(rgb, depth, np.array([[3.0, 0.0]]), seed=0, poses=pose, session="g")
        want = mem.push(depth[0, ::2, ::2], pose[0])
        assert grids[-1].shape == (1, 2, 16, 16)
        np.testing.assert_array_equal(grids[-1][0], want)
    assert want[0].sum() > 0
    service.reset_env({"env_id": 0}, "g")
    service.step(rgb, np.zeros((1, 64, 64), np.float32), np.array([[3.0, 0.0]]), seed=0, session="g")
    assert grids[-1].sum() == 0  # the reset environment forgot what it saw


def test_a_nogoal_checkpoint_answers_navdps_nogoal_step(tmp_path):
    """NavDP's client posts /nogoal_step with the stacked JPEG frames and the 16-bit depth PNG and no goal_data:
    a checkpoint trained with model.goal_kinds [point, none] answers with trajectories, NavDP's reply keys and
    shapes; its point-goal route keeps working."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from navcmpo.serve import load_service
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=["model.goal_kinds=[point, none]"])
    torch.manual_seed(0)
    service = load_service(save_checkpoint(tmp_path / "n", build_policy(cfg, STATS).eval(), cfg, STATS))
    B, K = 2, service.plan["candidates"]
    rng = np.random.default_rng(0)
    with BackgroundServer(create_app(service), "127.0.0.1", 0) as srv:
        assert navdp_reset(srv.url, np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]), -3.0, B) == "navcmpo-navcmp"
        for _ in range(2):
            traj, all_traj, values = navdp_nogoal_step(srv.url, *_frames(rng, B, 48, 64))
            assert traj.shape == (B, 24, 3) and all_traj.shape == (B, K, 24, 3) and values.shape == (B, K)
            assert np.isfinite(traj).all() and np.isfinite(values).all()
        traj, _, _ = navdp_pointgoal_step(srv.url, np.array([[2.0, 0.0], [3.0, 1.0]]), *_frames(rng, B, 48, 64))
        assert traj.shape == (B, 24, 3)


def test_an_image_goal_checkpoint_answers_navdps_imagegoal_step(tmp_path):
    """NavDP's client's imagegoal_step: the frames plus file goal (the goal images stacked as a JPEG). The reply
    is the in-process plan to the goal image fitted to the checkpoint's input; without the file a 400."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from navcmpo.serve import load_service
    from navcmpo.serve.protocol import step_request
    from navcmpo.serve.service import fit_image
    from navcmpo.sim.history import FrameHistory
    from tests.synthetic import STATS

    from .test_serve_protocol import TIMEOUT, _cv2_imencode, _navdp_files, _navdp_reply

    cfg = load_config("tiny", overrides=["model.goal_kinds=[point, none, image]"])
    torch.manual_seed(0)
    service = load_service(save_checkpoint(tmp_path / "i", build_policy(cfg, STATS).eval(), cfg, STATS))
    h, w = service.input_hw
    rng = np.random.default_rng(0)
    with BackgroundServer(create_app(service), "127.0.0.1", 0) as srv:
        navdp_reset(srv.url, np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]), -1e9, 2)
        rgb, depth = _frames(rng, 2, 48, 64)
        goal = rng.integers(0, 256, (2, 48, 64, 3), dtype=np.uint8)
        files = {**_navdp_files(rgb, depth), "goal": ("goal.jpg", _cv2_imencode(np.concatenate(goal), ".jpg"),
                                                      "image/jpeg")}
        traj, all_traj, values = _navdp_reply(requests.post(f"{srv.url}/imagegoal_step", files=files, timeout=TIMEOUT,
                                                            data={"depth_time": 0, "rgb_time": 0}))
        assert traj.shape == (2, 24, 3) and all_traj.shape[:2] == values.shape == (2, service.plan["candidates"])
        navdp_reset(srv.url, np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]), -1e9, 1)
        rgb, depth = _frames(rng, 1, h, w)
        files, data = step_request(rgb, depth[..., 0], np.full((1, 2), np.nan), "lossless", seed=4,
                                   goal_images=goal[:1])
        reply = requests.post(f"{srv.url}/imagegoal_step", files=files, data=data, timeout=TIMEOUT).json()
        history = FrameHistory(cfg.sim.rgb_history, cfg.sim.history_stride)
        want = service.policy.plan({"rgb": history.push(rgb[0])[None], "depth": depth[..., 0],
                                    "goal": np.full((1, 2), np.nan, np.float32),
                                    "goal_image": fit_image(goal[0], h, w)[None]}, seed=4)
        shift = np.array([service.camera_forward, 0.0, 0.0])
        np.testing.assert_allclose(np.array(reply["trajectory"]), want.trajectory - shift, atol=1e-6)
        health = requests.get(f"{srv.url}/health", timeout=TIMEOUT).json()
        assert health["plans_images"] and health["goal_kinds"] == ["point", "none", "image"]
        files["goal"] = ("goal.jpg", b"not an image", "image/jpeg")
        r = requests.post(f"{srv.url}/imagegoal_step", files=files, data=data, timeout=TIMEOUT)
        assert r.status_code == 400 and r.json()["error"].startswith("goal: not a JPEG or PNG image"), r.text
        files.pop("goal")
        r = requests.post(f"{srv.url}/imagegoal_step", files=files, data=data, timeout=TIMEOUT)
        assert r.status_code == 400 and "goal: missing" in r.json()["error"]
    with pytest.raises(ValueError, match="one request serves one goal kind"):
        step_request(rgb, depth[..., 0], np.array([[1.0, 0.0], [np.nan, np.nan]]))


def test_the_served_config_carries_the_plan_the_server_runs(tmp_path):
    """An evaluation over HTTP records its settings from /health's config: the served plan, not the checkpoint's."""
    from navcmpo.config import load_config
    from navcmpo.models.policy import build_policy
    from navcmpo.serve.service import PlanningService
    from tests.synthetic import STATS

    cfg = load_config("tiny")
    service = PlanningService(build_policy(cfg, STATS).eval(), cfg, {"guard": True, "guard_margin": 0.2, "eta": 0.3,
                                                                      "nogoal_guard_margin": 0.4})
    plan = service.served_config().plan
    assert (plan.guard, plan.guard_margin, plan.nogoal_guard_margin, plan.eta) == (True, 0.2, 0.4, 0.3)
    assert cfg.plan.guard_margin == 0.0  # the checkpoint's own config is left as it was


def test_the_start_line_names_the_no_goal_margin_only_for_a_policy_that_plans_without_a_goal():
    from navcmpo.serve import _guard

    plan = {"guard_margin": 0.0, "nogoal_guard_margin": 0.3}
    assert _guard(plan, True) == ", guard on (+0 m, +0.3 m without a goal)"
    assert _guard(plan, False) == ", guard on"
    assert _guard({"guard_margin": 0.2, "nogoal_guard_margin": 0.2}, True) == ", guard on (+0.2 m)"
