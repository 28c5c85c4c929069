"""NavDP's protocol through `navcmpo serve`: a client written the way NavDP's client_utils.py encodes requests."""

import io
import json
import time

import numpy as np
import pytest
import requests
from PIL import Image

from navcmpo.serve.protocol import decode_depth, decode_rgb, encode_depth, encode_rgb, step_request
from navcmpo.serve.service import fit_image, turn_in_place
from navcmpo.sim.history import FrameHistory, PoseHistory

TIMEOUT = 30


def _cv2_imencode(array: np.ndarray, ext: str) -> bytes:
    """What cv2.imencode writes: a 3-channel array is taken as BGR, a uint16 one as 16-bit grey."""
    buf = io.BytesIO()
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    img = Image.fromarray(np.ascontiguousarray(array[..., ::-1]) if array.ndim == 3 else array)
    img.save(buf, format="JPEG" if ext == ".jpg" else "PNG", **({"quality": 95} if ext == ".jpg" else {}))
    return buf.getvalue()


def _navdp_files(rgb_images, depth_images) -> dict:
    """NavDP's client: frames stacked along rows, RGB JPEG, depth x 10000 as uint16 PNG."""
    concat_images = np.concatenate([img for img in rgb_images], axis=0)
    concat_depths = np.concatenate([img for img in depth_images], axis=0)
    depth_image = np.clip(concat_depths * 10000.0, 0, 65535.0).astype(np.uint16)
    return {"image": ("image.jpg", _cv2_imencode(concat_images, ".jpg"), "image/jpeg"),
            "depth": ("depth.png", _cv2_imencode(depth_image, ".png"), "image/png")}


def _navdp_reply(response):
    assert response.status_code == 200, response.text
    reply = json.loads(response.text)
    return np.array(reply["trajectory"]), np.array(reply["all_trajectory"]), np.array(reply["all_values"])


def navdp_pointgoal_step(url, point_goals, rgb_images, depth_images):
    """NavDP's client's pointgoal_step: the frames and goal_data JSON."""
    data = {"goal_data": json.dumps({"goal_x": point_goals[:, 0].tolist(), "goal_y": point_goals[:, 1].tolist()}),
            "depth_time": time.time(), "rgb_time": time.time()}
    return _navdp_reply(requests.post(f"{url}/pointgoal_step", files=_navdp_files(rgb_images, depth_images),
                                      data=data, timeout=TIMEOUT))


def navdp_nogoal_step(url, rgb_images, depth_images):
    """NavDP's client's nogoal_step: the frames only."""
    data = {"depth_time": time.time(), "rgb_time": time.time()}
    return _navdp_reply(requests.post(f"{url}/nogoal_step", files=_navdp_files(rgb_images, depth_images),
                                      data=data, timeout=TIMEOUT))


def navdp_reset(url, intrinsic, stop_threshold=-0.5, batch_size=1):
    response = requests.post(f"{url}/navigator_reset", json={"intrinsic": intrinsic.tolist(),
                                                             "stop_threshold": stop_threshold, "batch_size": batch_size},
                             timeout=TIMEOUT)
    return json.loads(response.text)["algo"]


def _frames(rng, B, h, w):
    rgb = rng.integers(0, 256, (B, h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 4.0, (B, h, w, 1)).astype(np.float32)  # NavDP's client sends (H, W, 1) depth
    return rgb, depth


def test_a_navdp_client_plans_through_the_server(server, service):
    B, K = 2, service.health()["plan"]["candidates"]
    assert navdp_reset(server.url, np.array([[400.0, 0, 320], [0, 400.0, 180], [0, 0, 1]]), -3.0, B) == "navcmpo-navcmp"
    rng = np.random.default_rng(0)
    goals = np.array([[3.0, 1.0], [5.0, -2.0]])
    for _ in range(3):  # a camera of another size than the checkpoint's 32x32: the server fits it
        traj, all_traj, values = navdp_pointgoal_step(server.url, goals, *_frames(rng, B, 36, 64))
        assert traj.shape == (B, 24, 3) and all_traj.shape == (B, K, 24, 3) and values.shape == (B, K)
        assert np.isfinite(traj).all() and np.isfinite(all_traj).all() and np.isfinite(values).all()


def test_the_reply_is_the_in_process_plan_from_the_camera(server, service):
    """Lossless frames and a seed: the server's answer is policy.plan on the history it kept, shifted to the camera."""
    B = 1
    requests.post(f"{server.url}/navigator_reset", json={"batch_size": B, "stop_threshold": -1e9}, timeout=TIMEOUT)
    h, w = service.input_hw
    rng = np.random.default_rng(1)
    history = FrameHistory(service.cfg.sim.rgb_history, service.cfg.sim.history_stride)
    for step in range(3):
        if step == 2:  # a new episode in environment 0: its history starts again from zeros
            assert requests.post(f"{server.url}/navigator_reset_env", json={"env_id": 0}, timeout=TIMEOUT).ok
            history.clear()
        rgb, depth = _frames(rng, B, h, w)
        goal = np.array([[2.5, -0.5]])
        files, data = step_request(rgb, depth[..., 0], goal, "lossless", seed=11 + step)
        reply = requests.post(f"{server.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT).json()
        want = service.policy.plan({"rgb": history.push(rgb[0])[None], "depth": depth[..., 0], "goal": goal.astype(np.float32)},
                                   seed=11 + step)
        shift = np.array([service.camera_forward, 0.0, 0.0])
        np.testing.assert_allclose(np.array(reply["trajectory"]), want.trajectory - shift, atol=1e-6)
        np.testing.assert_allclose(np.array(reply["all_trajectory"]), want.candidates - shift, atol=1e-6)
        np.testing.assert_allclose(np.array(reply["all_values"]), want.scores, atol=1e-6)


def test_rgb_and_depth_codecs_round_trip():
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (3, 8, 10, 3), dtype=np.uint8)
    depth = rng.uniform(0, 6, (3, 8, 10)).astype(np.float32)
    np.testing.assert_array_equal(decode_rgb(encode_rgb(rgb, "lossless"), 3), rgb)
    np.testing.assert_array_equal(decode_depth(encode_depth(depth, "lossless"), 3), depth)
    np.testing.assert_allclose(decode_depth(encode_depth(depth, "navdp"), 3), depth, atol=1.01e-4)  # truncated to 0.1 mm, as NavDP's client does
    smooth = np.repeat(np.repeat(rgb[:, ::4, ::5], 4, 1), 5, 2)  # JPEG is lossy but keeps the channel order
    back = decode_rgb(encode_rgb(smooth, "navdp"), 3).astype(int)
    assert np.abs(back - smooth).mean() < np.abs(back - smooth[..., ::-1]).mean()


def test_fit_image_keeps_the_aspect_and_pads():
    img = np.full((36, 64, 3), 200, np.uint8)
    out = fit_image(img, 32, 32)
    assert out.shape == (32, 32, 3)
    assert (out[:7] == 0).all() and (out[-7:] == 0).all() and (out[10:22] == 200).all()  # 18 rows of image, centred
    depth = np.where(np.arange(64) < 32, 1.0, 4.0).astype(np.float32)[None].repeat(36, 0)
    assert set(np.unique(fit_image(depth, 32, 32, nearest=True))) <= {0.0, 1.0, 4.0}  # no depth made up at the edge
    assert fit_image(img, 36, 64) is img


def test_turn_in_place_is_navdps_fallback():
    traj = np.stack([np.linspace(0.1, 2.4, 24), np.linspace(0, -0.5, 24), np.zeros(24)], 1)
    out = turn_in_place(traj)
    assert (out[:, 0] == 0).all() and (out[:, 1] == -1).all()


def test_unsupported_goal_kinds_say_so(server):
    r = requests.post(f"{server.url}/navdp_step_ip_mixgoal", timeout=TIMEOUT)
    assert r.status_code == 501 and "not supported by this policy" in r.json()["error"]
    r = requests.post(f"{server.url}/nogoal_step", timeout=TIMEOUT)  # a checkpoint trained for point goals only
    assert r.status_code == 422 and "model.goal_kinds=[point, none]" in r.json()["error"]
    r = requests.post(f"{server.url}/imagegoal_step", timeout=TIMEOUT)
    assert r.status_code == 422 and "model.goal_kinds=[point, none, image]" in r.json()["error"]


def test_health_names_the_checkpoint(server, service):
    doc = requests.get(f"{server.url}/health", timeout=TIMEOUT).json()
    assert doc["id"] == service.ckpt_id and doc["method"] == "navcmp"
    assert doc["input"] == {"height": 32, "width": 32, "rgb_history": 2, "history_stride": 1, "odometry": 0,
                            "memory": 0}
    assert doc["plan"]["steps"] == 5 and doc["camera_forward"] == pytest.approx(0.15)


def test_an_odometry_policy_is_served_with_the_poses_it_was_trained_on():
    """A policy with sim.odometry and a client that sends pose_data: the reply is the in-process plan on the
    pose history the server kept."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.policy import build_policy
    from navcmpo.serve.app import BackgroundServer, create_app
    from navcmpo.serve.service import PlanningService
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=["sim.odometry=3"])
    torch.manual_seed(0)
    policy = build_policy(cfg, STATS).eval()
    torch.nn.init.normal_(policy.goal_embed.odom[-1].weight)  # make the poses matter
    service = PlanningService(policy, cfg, name="navcmpo-navcmp")
    h, w = service.input_hw
    rng = np.random.default_rng(2)
    frames, odometry = FrameHistory(cfg.sim.rgb_history), PoseHistory(3)
    with BackgroundServer(create_app(service), "127.0.0.1", 0) as server:
        requests.post(f"{server.url}/navigator_reset", json={"batch_size": 1, "stop_threshold": -1e9}, timeout=TIMEOUT)
        rgb, depth = _frames(rng, 1, h, w)
        goal = np.array([[2.0, 1.0]])
        for step in range(5):
            if step == 3:  # a new episode: the pose history starts again from its first pose
                assert requests.post(f"{server.url}/navigator_reset_env", json={"env_id": 0}, timeout=TIMEOUT).ok
                frames.clear()
                odometry.clear()
            pose = np.array([[0.2 * step, 0.05 * step, 0.1 * step]])
            files, data = step_request(rgb, depth[..., 0], goal, "lossless", seed=3 + step, poses=pose)
            reply = requests.post(f"{server.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT).json()
            want = policy.plan({"rgb": frames.push(rgb[0])[None], "depth": depth[..., 0], "goal": goal.astype(np.float32),
                                "odom": odometry.push(pose[0])[None]}, seed=3 + step)
            np.testing.assert_allclose(np.array(reply["trajectory"]), want.trajectory, atol=1e-6)
        files, data = step_request(rgb, depth[..., 0], goal, "lossless", poses=np.array([[0.0, np.nan, 0.0]]))
        r = requests.post(f"{server.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT)
        assert r.status_code == 400 and "pose_data" in r.json()["error"] and "NaN" in r.json()["error"]


def test_a_pixel_goal_is_the_point_its_depth_shows(server, service):
    """NavDP's client's pixelgoal_step (goal_data = pixel u, v): the reply is the point-goal plan to the pixel
    back-projected with its depth and the client's camera matrix."""
    from navcmpo.sim.memory import DepthCamera

    K = np.array([[40.0, 0, 32], [0, 40.0, 18], [0, 0, 1]])  # 64 x 36 frames
    rng = np.random.default_rng(3)
    rgb, _ = _frames(rng, 1, 36, 64)
    depth = np.full((1, 36, 64, 1), 2.0, np.float32)
    pixel = np.array([[31.5, 17.5]])  # the principal point: the optical axis, 2 m out

    def plan(route, goal):
        navdp_reset(server.url, K, -1e9, 1)
        files, data = step_request(rgb, depth[..., 0], goal, "lossless", seed=5)
        r = requests.post(f"{server.url}/{route}", files=files, data=data, timeout=TIMEOUT)
        assert r.status_code == 200, r.text
        return np.array(r.json()["trajectory"])

    T = DepthCamera.of(service.robot, 36, 64, K, camera_forward=service.camera_forward).base_to_camera
    point = T[:2, 3] + 2.0 * T[:2, 2]
    assert point[0] > 1.0 and abs(point[1]) < 1e-9
    # the same plan (0.1 mm: float32 rounding of the goal on another CPU cannot break it; another goal would)
    np.testing.assert_allclose(plan("pixelgoal_step", pixel), plan("pointgoal_step", point[None]), atol=1e-4)
    # NavDP's own encoding (JPEG, 16-bit depth PNG) gets trajectories too
    navdp_reset(server.url, K, -0.5, 1)
    data = {"goal_data": json.dumps({"goal_x": [10], "goal_y": [30]}), "depth_time": time.time(), "rgb_time": time.time()}
    traj, all_traj, values = _navdp_reply(requests.post(f"{server.url}/pixelgoal_step", data=data, timeout=TIMEOUT,
                                                        files=_navdp_files(rgb, depth)))
    assert traj.shape == (1, 24, 3) and all_traj.shape[:2] == values.shape == (1, service.health()["plan"]["candidates"])


@pytest.mark.parametrize("goal_data, depth_value, status, fragment", [
    ({"goal_x": [64], "goal_y": [3]}, 2.0, 400, "lies outside its 64 x 36 image"),
    ({"goal_x": [5], "goal_y": [-1]}, 2.0, 400, "lies outside"),
    ({"goal_x": [5, 6], "goal_y": [3, 4]}, 2.0, 400, "2 values for batch_size 1"),
    ({"goal_x": [5], "goal_y": [3]}, 0.0, 422, "no depth reading"),
])
def test_bad_pixel_goals_get_a_4xx_and_change_nothing(server, service, goal_data, depth_value, status, fragment):
    navdp_reset(server.url, np.array([[40.0, 0, 32], [0, 40.0, 18], [0, 0, 1]]), -0.5, 1)
    served = service.steps_served
    rgb, _ = _frames(np.random.default_rng(0), 1, 36, 64)
    data = {"goal_data": json.dumps(goal_data)}
    r = requests.post(f"{server.url}/pixelgoal_step", data=data, timeout=TIMEOUT,
                      files=_navdp_files(rgb, np.full((1, 36, 64, 1), depth_value, np.float32)))
    assert r.status_code == status and fragment in r.json()["error"], r.text
    assert service.steps_served == served
