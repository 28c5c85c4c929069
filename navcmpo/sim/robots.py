"""Embodiments: body radius, speed limits and camera of `dingo` and `go2`.

Camera frame: OpenCV optical (x right, y down, z forward). `base_to_camera()` is
the camera pose in the base frame (p_base = T @ p_cam); the base frame sits on
the floor under the robot centre (+x forward, +y left, +z up). `camera_pitch`
tilts the camera down for positive values. Body sway (go2) oscillates the
camera around its nominal pose while walking; the recorded pose is the base.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from navcmpo.config import ROBOTS
from navcmpo.errors import NavcmpoError


@dataclass(frozen=True)
class Embodiment:
    name: str
    radius: float  # body disc used for contact and planning inflation, metres
    v_max: float  # forward speed limit (no reversing), m/s
    w_max: float  # yaw rate limit, rad/s
    camera_height: float
    camera_pitch: float  # radians, positive = looking down
    hfov_deg: float
    camera_forward: float = 0.0  # camera offset ahead of the base centre, metres
    sway_roll: float = 0.0  # amplitudes of the gait oscillation (rad, rad, m)
    sway_pitch: float = 0.0
    sway_height: float = 0.0
    sway_hz: float = 0.0

    def intrinsics(self, h: int, w: int) -> np.ndarray:
        """(3, 3) pinhole K for an h x w image, square pixels, principal point at the centre."""
        f = (w / 2) / math.tan(math.radians(self.hfov_deg) / 2)
        return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], dtype=np.float64)

    def vfov_deg(self, h: int, w: int) -> float:
        f = self.intrinsics(h, w)[0, 0]
        return math.degrees(2 * math.atan((h / 2) / f))

    def base_to_camera(self, t: float | None = None) -> np.ndarray:
        """(4, 4) camera pose in the base frame; with `t` (seconds) the swaying pose at that time."""
        roll, pitch, dz = 0.0, self.camera_pitch, 0.0
        if t is not None and self.sway_hz > 0:
            phase = 2 * math.pi * self.sway_hz * t
            roll += self.sway_roll * math.sin(phase)
            pitch += self.sway_pitch * math.sin(2 * phase + 0.5)
            dz = self.sway_height * math.sin(2 * phase)
        # Base axes of the optical frame before tilting: z_cam = +x, x_cam = -y, y_cam = -z.
        optical = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)
        rot = _rot_x(roll) @ _rot_y(pitch) @ optical
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = [self.camera_forward, 0.0, self.camera_height + dz]
        return out

    def to_dict(self) -> dict:
        return asdict(self)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# dingo follows NavDP's benchmark robot; go2 is a quadruped with a higher, tilted, wider camera.
_ROBOTS = {
    "dingo": Embodiment("dingo", radius=0.3, v_max=0.5, w_max=0.5, camera_height=0.3, camera_pitch=0.0,
                        hfov_deg=68.0, camera_forward=0.15),
    "go2": Embodiment("go2", radius=0.35, v_max=0.6, w_max=0.8, camera_height=0.42, camera_pitch=0.2,
                      hfov_deg=86.0, camera_forward=0.28, sway_roll=0.035, sway_pitch=0.03,
                      sway_height=0.012, sway_hz=1.8),
}
assert tuple(_ROBOTS) == ROBOTS


def get_robot(name: str) -> Embodiment:
    if name not in _ROBOTS:
        raise NavcmpoError(f"unknown robot {name!r}; valid: {', '.join(_ROBOTS)}")
    return _ROBOTS[name]
