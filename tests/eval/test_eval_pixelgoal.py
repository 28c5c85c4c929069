"""Pixel goals (`navcmpo eval --task pixelgoal`): where a floor point lies in the frame, its mask, the loader's
pixel items, the policy's pixel token, the evaluation, the server's route and what is refused."""

import json

import numpy as np
import pytest
import requests
from typer.testing import CliRunner

from navcmpo.config import load_config
from navcmpo.errors import NavcmpoError
from navcmpo_cli.main import app

runner = CliRunner()
KINDS = "model.goal_kinds=[point, none, pixel]"


@pytest.fixture(scope="module")
def pixel_ckpt(tmp_path_factory):
    """A random-weight tiny navcmp checkpoint trained (in its config) for point, no and pixel goals."""
    import torch

    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=[KINDS])
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("pixelgoal") / "ckpt", build_policy(cfg, STATS).eval(), cfg, STATS)


def test_a_floor_point_lies_where_the_camera_sees_it_and_off_screen_at_its_edge():
    from navcmpo.sim.memory import DepthCamera, pixel_goal, pixel_rays
    from navcmpo.sim.robots import get_robot

    h, w = 48, 64
    camera = DepthCamera.of(get_robot("dingo"), h, w)
    ahead = pixel_goal(camera, (3.0, 0.0), h, w)
    assert ahead[0] == pytest.approx(w / 2, abs=1e-3) and h / 2 < ahead[1] < h  # on the axis, below the horizon
    # back-projected, the pixel's ray meets the floor at the point
    u, v = ahead - 0.5  # pixel_rays takes the pixel whose centre is (u + 0.5, v + 0.5)
    ray = pixel_rays(camera, u, v)[0]
    floor = camera.base_to_camera[:3, 3] + ray * (-camera.base_to_camera[2, 3] / ray[2])
    assert floor[:2] == pytest.approx([3.0, 0.0], abs=1e-4)  # 0.1 mm: the pixel is float32
    assert pixel_goal(camera, (3.0, 0.5), h, w)[0] < w / 2  # left of the axis: left in the image
    assert pixel_goal(camera, (0.5, 3.0), h, w)[0] == -1  # far to the left: the left edge
    assert pixel_goal(camera, (0.5, -3.0), h, w)[0] == w  # far to the right: the right edge
    assert pixel_goal(camera, (-2.0, 0.3), h, w)[0] == -1 and pixel_goal(camera, (-2.0, -0.3), h, w)[0] == w
    assert np.floor(pixel_goal(camera, (0.3, 0.0), h, w)[1]) == h - 1  # below the view: the bottom row
    assert np.isnan(pixel_goal(camera, (np.nan, np.nan), h, w)).all()  # no goal: no pixel


@pytest.mark.parametrize("robot", ["dingo", "go2"])
def test_the_pixel_is_where_the_renderer_draws_a_pole_standing_on_the_point(robot):
    """pixel_goal against PyBullet's camera: a thin pole on the floor point appears in the columns around u."""
    from navcmpo.sim.camera import Renderer
    from navcmpo.sim.memory import DepthCamera, pixel_goal
    from navcmpo.sim.robots import get_robot
    from navcmpo.sim.scenes import SceneSpec

    side = 0.06

    def pole(x, y):
        return {"kind": "box", "center": [x, y], "size": [side, side], "yaw": 0.0, "height": 1.0,
                "color": [0.9, 0.1, 0.1], "role": "obstacle"}

    h, w = 120, 160
    body = get_robot(robot)
    camera = DepthCamera.of(body, h, w)
    renderer = Renderer(h, w, 0.05, 60.0)
    try:
        renderer.set_scene(SceneSpec("home", 1, (-1.0, -5.0, 9.0, 5.0), [pole(50.0, 50.0)]))
        _, empty = renderer.render(np.zeros(3), body, None)
        for x, y in [(2.0, 0.0), (2.5, 0.6), (3.0, -0.8), (1.5, 0.3)]:
            renderer.set_scene(SceneSpec("home", 1, (-1.0, -5.0, 9.0, 5.0), [pole(x, y)]))
            _, depth = renderer.render(np.zeros(3), body, None)
            drawn = np.abs(depth - empty) > 0.02
            bottom = np.flatnonzero(drawn.any(1)).max()
            cols = np.flatnonzero(drawn[bottom - 2])  # the pole's foot, seen from above its base
            # where its base's corners lie (the camera sees a side face too, off the axis)
            corners = np.array([pixel_goal(camera, (x + dx, y + dy), h, w) for dx in (-side / 2, side / 2)
                                for dy in (-side / 2, side / 2)])
            assert abs((cols.min() + cols.max() + 1) / 2 - (corners[:, 0].min() + corners[:, 0].max()) / 2) < 1.0
            assert abs(bottom + 1 - corners[:, 1].max()) < 1.5  # its foot's lowest pixel row
            u, v = pixel_goal(camera, (x, y), h, w)
            assert corners[:, 0].min() < u < corners[:, 0].max() and 0 < v < h
    finally:
        renderer.close()


def test_the_mask_is_a_patch_or_the_edge_strip_of_an_off_screen_goal():
    import torch

    from navcmpo.models.heads import pixel_goal_mask

    h, w = 48, 64
    m = pixel_goal_mask(torch.tensor([[10.7, 20.2], [-1.0, 5.0], [64.0, 5.0], [np.nan, np.nan]]), h, w)
    r = w // 32
    patch = m[0].nonzero()
    assert patch[:, 0].min() == 20 - r and patch[:, 0].max() == 20 + r and patch[:, 1].min() == 10 - r
    assert m[0].sum() == (2 * r + 1) ** 2
    assert m[1][:, : r + 1].all() and m[1].sum() == h * (r + 1)  # the left strip
    assert m[2][:, w - 1 - r:].all() and m[2].sum() == h * (r + 1)  # the right strip
    assert m[3].sum() == 0


def test_pixel_items_mark_a_later_position_and_hide_its_point(labelled_tiny):
    import zarr

    from navcmpo.data.dataset import NavDataset
    from navcmpo.frames import world_to_robot
    from navcmpo.sim.memory import DepthCamera, pixel_goal
    from navcmpo.sim.robots import get_robot

    cfg = load_config("tiny", overrides=[KINDS, "stage1.pixel_share=0.9", "stage1.nogoal_share=0.2"])
    ds = NavDataset(labelled_tiny, cfg)
    ds.reseed(0)
    items = ds.__getitems__(list(range(len(ds))))
    taken = np.array([np.isfinite(it["goal_pixel"].numpy()).all() for it in items])
    # 0.9 of the items not drawn without a goal (0.2), those without a later frame (an episode's last metres) too
    assert 0.6 * len(items) < taken.sum() < 0.85 * len(items)
    assert (taken & (ds.later_lo >= ds.later_hi)).any()
    root = zarr.open_group(str(labelled_tiny), mode="r")
    h, w = root["frames/depth"].shape[1:]
    camera = DepthCamera.of(get_robot(cfg.data.robot), h, w)
    for it in (it for it, t in zip(items, taken) if t):
        where = it["goal_world"].numpy()
        xy = world_to_robot(where, it["pose"].numpy())
        assert np.isnan(it["goal"].numpy()).all()
        assert it["goal_pixel_xy"].numpy() == pytest.approx(xy, abs=1e-4)
        assert it["goal_pixel"].numpy() == pytest.approx(pixel_goal(camera, xy, h, w), abs=1e-3)
    others = [it for it, t in zip(items, taken) if not t]
    assert all(np.isnan(it["goal_pixel"].numpy()).all() and np.isnan(it["goal_pixel_xy"].numpy()).all()
               for it in others)
    plain = NavDataset(labelled_tiny, load_config("tiny"))
    plain.reseed(0)
    assert "goal_pixel" not in plain[0]


def test_the_policy_plans_to_its_pixel(pixel_ckpt, odometry_ckpt):
    import torch

    from navcmpo.models.checkpoint import load_policy
    from navcmpo.models.policy import NOGOAL_SHORT_PENALTY

    policy, cfg = load_policy(pixel_ckpt)
    h, w = cfg.sim.image_height, cfg.sim.image_width
    rng = np.random.default_rng(0)
    obs = {"rgb": rng.integers(0, 255, (2, cfg.sim.rgb_history, h, w, 3), dtype=np.uint8),
           "depth": np.full((2, h, w), 2.0, np.float32), "goal": np.full((2, 2), np.nan, np.float32),
           "goal_pixel": np.array([[5.0, h - 3.0], [w - 5.0, h - 3.0]], np.float32)}
    a = policy.plan(obs, seed=0)
    b = policy.plan(dict(obs, goal_pixel=obs["goal_pixel"][::-1].copy()), seed=0)
    assert not np.allclose(a.trajectory[0], b.trajectory[0], atol=1e-4)  # the pixel is what it plans to
    none = policy.plan({k: v for k, v in obs.items() if k != "goal_pixel"}, seed=0)
    assert (none.scores < NOGOAL_SHORT_PENALTY / 2).any() and (a.scores > NOGOAL_SHORT_PENALTY / 2).all()
    mixed = dict(obs, goal=np.array([[np.nan, np.nan], [2.0, 0.5]], np.float32),
                 goal_pixel=np.array([obs["goal_pixel"][0], [np.nan, np.nan]], np.float32))
    with torch.no_grad():
        cond = policy.encode_obs(mixed)
        alone = policy.encode_obs({k: v[:1] for k, v in obs.items()})
        point = policy.encode_obs({k: v[1:] for k, v in mixed.items() if k != "goal_pixel"})
    assert torch.allclose(cond.goal[:1], alone.goal, atol=1e-4) and torch.allclose(cond.goal[1:], point.goal, atol=1e-4)
    both = dict(obs, goal_image=rng.integers(0, 255, (2, h, w, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="both a goal image and a pixel goal"):
        policy.plan(both, seed=0)
    old, _ = load_policy(odometry_ckpt)  # trained for point goals only
    with pytest.raises(ValueError, match=r"a pixel goal is given, .*goal_kinds=\[point, none, pixel\]"):
        old.plan({**obs, "odom": np.zeros((2, old.cfg.sim.odometry, 3), np.float32)}, seed=0)


def test_the_env_gives_the_goals_pixel_every_step(tiny_cfg):
    from navcmpo.frames import world_to_robot
    from navcmpo.sim.env import NavEnv
    from navcmpo.sim.memory import DepthCamera, pixel_goal
    from tests.eval.test_eval_episodes_runner import _wall_scene

    spec = _wall_scene()
    env = NavEnv(tiny_cfg, robot="dingo", family=spec.family, scene_seed=spec.seed)
    try:
        obs, _ = env.reset(options={"spec": spec, "start": np.array([3.0, 2.0, 0.0]), "goal": np.array([5.0, 2.4]),
                                    "task": "pixelgoal"})
        first = obs["goal_pixel"].copy()
        camera = DepthCamera.of(env.robot, env.h, env.w)
        W = tiny_cfg.labels.waypoints
        obs, *_ = env.step(np.stack([np.linspace(0.1, 0.8, W), np.zeros(W), np.zeros(W)], 1))
        want = pixel_goal(camera, world_to_robot(env.goal, env.pose), env.h, env.w)
    finally:
        env.close()
    assert np.isnan(obs["goal"]).all() and "goal_image" not in obs
    assert 0 <= first[0] < env.w / 2  # the goal lies ahead and to the left
    assert obs["goal_pixel"] == pytest.approx(want, abs=1e-3) and not np.allclose(obs["goal_pixel"], first)


def test_eval_pixelgoal_runs_and_refuses_what_cannot_plan_to_pixels(tmp_path, pixel_ckpt, odometry_ckpt):
    from navcmpo.artifacts import read_json
    from navcmpo.eval.benchmark import check_task, prepare_benchmark
    from navcmpo.eval.results import read_results

    out = tmp_path / "pixel.h5"
    result = runner.invoke(app, ["eval", "--task", "pixelgoal", "--policy", str(pixel_ckpt), "--preset", "tiny",
                                 "--scene", "cluttered-easy", "--episodes", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    summary = read_json(tmp_path / "pixel.json", "navcmpo.eval_summary")
    records, attrs = read_results(out)
    assert summary["task"] == attrs["task"] == "pixelgoal" and len(records) == 2
    assert all(r["termination"] in ("success", "stuck", "timeout") for r in records)
    # the same episodes' goals given as points: the two runs compare, paired
    point = runner.invoke(app, ["eval", "--policy", str(pixel_ckpt), "--preset", "tiny", "--scene", "cluttered-easy",
                                "--episodes", "2", "--out", str(tmp_path / "point.h5")])
    assert point.exit_code == 0, point.output
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "compare_runs.py"
    cmp = subprocess.run([sys.executable, str(script), str(out), str(tmp_path / "point.h5")], capture_output=True,
                         text=True)
    assert cmp.returncode == 0 and "paired: only" in cmp.stdout, cmp.stderr
    cfg = load_config("tiny", overrides=["eval.task=pixelgoal"])
    with pytest.raises(NavcmpoError, match=r"not trained for pixel goals .*goal_kinds=\[point, none, pixel\]"):
        prepare_benchmark(cfg, str(odometry_ckpt))
    onnx = cfg.model_copy(update={"eval": cfg.eval.model_copy(update={"runtime": "onnx"})})
    with pytest.raises(NavcmpoError, match="--task pixelgoal: the ONNX export plans point goals and none"):
        prepare_benchmark(onnx, str(pixel_ckpt))
    with pytest.raises(NavcmpoError, match="takes pixels inside the frame only"):
        check_task("pixelgoal", "http://robot:8888", None, {"plans_images": True})
    with pytest.raises(NavcmpoError, match="takes pixels inside the frame only"):  # before it connects
        prepare_benchmark(cfg, "http://127.0.0.1:9")
    keys = {prepare_benchmark(load_config("tiny", overrides=[f"eval.task={t}"]), "expert").meta["evaluation_key"]
            for t in ("pointgoal", "imagegoal", "pixelgoal")}
    assert len(keys) == 3  # its episodes are their own evaluation


def test_a_pixel_goal_checkpoint_reads_navdps_pixel_as_its_mask(pixel_ckpt):
    """NavDP's client's pixelgoal_step to a checkpoint trained for pixel goals: the reply is the in-process plan
    to the pixel moved as the frame is fitted to the input, not the back-projected point; outside the frame a 400."""
    from navcmpo.serve import load_service
    from navcmpo.serve.app import BackgroundServer, create_app
    from navcmpo.serve.protocol import step_request
    from navcmpo.sim.history import FrameHistory
    from tests.serve.test_serve_protocol import TIMEOUT, _frames, _navdp_files, _navdp_reply, navdp_reset

    service = load_service(pixel_ckpt)
    h, w = service.input_hw
    rng = np.random.default_rng(0)
    rgb, depth = _frames(rng, 1, 2 * h, 2 * w)  # twice the input: the pixel's centre halves
    with BackgroundServer(create_app(service), "127.0.0.1", 0) as srv:
        replies = []
        for pixel in ([9.0, 2 * h - 7.0], [9.7, 2 * h - 6.2]):  # a fractional pixel is the pixel it falls in
            navdp_reset(srv.url, np.array([[60.0, 0, w], [0, 60.0, h], [0, 0, 1]]), -1e9, 1)
            files, data = step_request(rgb, depth[..., 0], np.array([pixel]), "lossless", seed=4)
            replies.append(requests.post(f"{srv.url}/pixelgoal_step", files=files, data=data, timeout=TIMEOUT))
        reply = replies[0]
        assert reply.status_code == 200, reply.text
        np.testing.assert_allclose(replies[1].json()["trajectory"], reply.json()["trajectory"], atol=1e-6)
        history = FrameHistory(service.cfg.sim.rgb_history, service.cfg.sim.history_stride)
        from navcmpo.serve.service import fit_image

        want = service.policy.plan({"rgb": history.push(fit_image(rgb[0], h, w))[None],
                                    "depth": fit_image(depth[0, ..., 0], h, w, nearest=True)[None],
                                    "goal": np.full((1, 2), np.nan, np.float32),
                                    "goal_pixel": np.array([[4.75, h - 3.25]], np.float32)}, seed=4)
        shift = np.array([service.camera_forward, 0.0, 0.0])
        # 0.1 mm: the same plan whatever a CPU's float32 rounding; another pixel moves it by far more
        np.testing.assert_allclose(np.array(reply.json()["trajectory"]), want.trajectory - shift, atol=1e-4)
        assert requests.get(f"{srv.url}/health", timeout=TIMEOUT).json()["pixel_goals"] == "network"
        # NavDP's own encoding gets trajectories; a pixel outside the frame is a 400 that changes nothing
        served = service.steps_served
        body = {"goal_data": json.dumps({"goal_x": [2 * w], "goal_y": [3]})}
        r = requests.post(f"{srv.url}/pixelgoal_step", data=body, timeout=TIMEOUT, files=_navdp_files(rgb, depth))
        assert r.status_code == 400 and "lies outside its" in r.json()["error"] and service.steps_served == served
        body = {"goal_data": json.dumps({"goal_x": [10], "goal_y": [30]})}
        traj, all_traj, values = _navdp_reply(requests.post(f"{srv.url}/pixelgoal_step", data=body, timeout=TIMEOUT,
                                                            files=_navdp_files(rgb, depth)))
        assert traj.shape == (1, 24, 3) and all_traj.shape[:2] == values.shape
