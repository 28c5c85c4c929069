"""Robots and the PyBullet camera: depth against the analytic distance to a known wall."""

import math

import numpy as np
import pytest

from navcmpo.errors import NavcmpoError
from navcmpo.sim.camera import Renderer
from navcmpo.sim.robots import get_robot
from navcmpo.sim.scenes import SceneSpec

WALL_X = 4.0  # the wall's near face


def _wall(color: list[float]) -> dict:
    """A wall along y whose near face is at x = WALL_X."""
    return {"kind": "box", "center": [WALL_X + 0.1, 5.0], "size": [0.2, 10.0], "yaw": 0.0, "height": 3.0,
            "color": color, "role": "wall"}


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(48, 64, depth_min=0.1, depth_max=5.0)
    r.set_scene(SceneSpec("home", 0, (0.0, 0.0, 10.0, 10.0), [_wall([0.8, 0.3, 0.3])]))
    yield r
    r.close()


def test_depth_matches_wall_distance(renderer):
    robot = get_robot("dingo")
    x = 1.0
    rgb, depth = renderer.render(np.array([x, 5.0, 0.0]), robot)
    assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8 and depth.dtype == np.float32
    expected = WALL_X - (x + robot.camera_forward)  # z-depth of a wall facing a level camera is constant
    upper = depth[: 48 // 2 - 2]  # above the horizon: only the wall (the floor is below)
    np.testing.assert_allclose(upper[upper > 0], expected, atol=0.01)
    assert (upper > 0).mean() > 0.95


def test_depth_of_a_turned_camera(renderer):
    robot = get_robot("dingo")
    yaw = math.radians(20)
    _, depth = renderer.render(np.array([1.0, 5.0, yaw]), robot)
    cam_x = 1.0 + robot.camera_forward * math.cos(yaw)
    k = robot.intrinsics(48, 64)
    u = 40.5  # pixel column centre; the ray's angle to the optical axis gives the z-depth
    ray = math.atan2(u - k[0, 2], k[0, 0])  # to the right of the axis
    dist_along = (WALL_X - cam_x) / math.cos(yaw - ray)
    assert depth[10, 40] == pytest.approx(dist_along * math.cos(ray), abs=0.02)


def test_depth_invalid_beyond_range(renderer):
    _, depth = renderer.render(np.array([1.0, 5.0, math.pi]), get_robot("dingo"))  # facing away: open space
    assert (depth[:20] == 0).all()  # sky and far floor are invalid
    assert depth.max() <= 5.0


def test_embodiments_differ_and_intrinsics():
    dingo, go2 = get_robot("dingo"), get_robot("go2")
    k = dingo.intrinsics(64, 64)
    assert k[0, 2] == 32 and math.degrees(2 * math.atan(32 / k[0, 0])) == pytest.approx(68.0)
    assert go2.camera_height > dingo.camera_height and go2.hfov_deg > dingo.hfov_deg
    t = dingo.base_to_camera()
    np.testing.assert_allclose(t[:3, 2], [1, 0, 0], atol=1e-12)  # optical axis forward
    np.testing.assert_allclose(t[:3, 3], [dingo.camera_forward, 0, 0.3])
    assert go2.base_to_camera()[2, 2] < 0  # go2 looks down
    assert not np.allclose(go2.base_to_camera(0.1), go2.base_to_camera(0.3))  # body sway
    np.testing.assert_allclose(dingo.base_to_camera(0.1), dingo.base_to_camera(0.3))


def test_unknown_robot_lists_valid_ones():
    with pytest.raises(NavcmpoError, match="valid: dingo, go2"):
        get_robot("spot")


def test_textures_leave_no_files_behind(tmp_path, monkeypatch):
    """A renderer that is never closed (a worker killed mid-run) must not leave its textures in the temp dir."""
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    r = Renderer(48, 64)
    r.set_scene(SceneSpec("home", 0, (0.0, 0.0, 10.0, 10.0), [_wall([0.8, 0.8, 0.8])], texture_seed=3))
    rgb, _ = r.render(np.array([1.0, 5.0, 0.0]), get_robot("dingo"))
    assert list(tmp_path.iterdir()) == []  # while the renderer is still open
    upper = rgb[: 48 // 2 - 2].astype(int)
    assert upper.std() > 2  # striped (about 7) where an untextured face renders one value (0): the texture loaded
    r.close()
