"""RGB-D camera: a scene built into PyBullet (DIRECT, one client per renderer) and rendered with the CPU TinyRenderer.

Only visual shapes are created: the robot is kinematic (navcmpo.sim.control) and
collides with the ESDF, so PyBullet is used as a renderer. Depth is linearised
from the depth buffer to metres along the optical axis and set to 0 outside
[depth_min, depth_max]. Shapes: rgb (H, W, 3) uint8, depth (H, W) float32.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

from navcmpo.sim.robots import Embodiment
from navcmpo.sim.scenes import SceneSpec

NEAR, FAR = 0.05, 12.0
FLOOR_TILE = 4.0  # metres; each floor tile carries the whole texture
TEXTURE_PX = 64


TEXTURE_KINDS = ("floor", "wall", "grain", "checker")


def _texture(seed: int, kind: str) -> np.ndarray:
    """(T, T, 3) uint8 grey texture (tinted by each body's colour): blotches, stripes, grain or checker."""
    rng = np.random.default_rng([seed, TEXTURE_KINDS.index(kind)])
    coarse = rng.uniform(0.55, 1.0, (8, 8, 1))
    img = np.kron(coarse, np.ones((TEXTURE_PX // 8, TEXTURE_PX // 8, 1)))
    img = img * rng.uniform(0.85, 1.0, (TEXTURE_PX, TEXTURE_PX, 1))
    cells = np.arange(TEXTURE_PX) // 8 % 2
    if kind == "wall":
        img *= 0.8 + 0.2 * cells[None, :, None]
    elif kind == "grain":
        img = 0.75 + 0.25 * np.sin(np.arange(TEXTURE_PX) * rng.uniform(0.3, 0.9))[:, None, None] * img
    elif kind == "checker":
        img *= 0.7 + 0.3 * (cells[:, None] ^ cells[None, :])[:, :, None]
    return np.clip(np.repeat(img, 3, axis=2) * 255, 0, 255).astype(np.uint8)


class Renderer:
    """One PyBullet DIRECT client holding the visual scene; `set_scene` rebuilds it."""

    def __init__(self, height: int, width: int, depth_min: float = 0.1, depth_max: float = 5.0):
        import pybullet

        self.p = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        self.h, self.w = int(height), int(width)
        self.depth_min, self.depth_max = float(depth_min), float(depth_max)
        self.spec: SceneSpec | None = None
        self._culler: ViewCuller | None = None

    def close(self) -> None:
        if self.client is not None and self.p.isConnected(self.client):
            self.p.disconnect(self.client)
        self.client = None

    def load_texture(self, img: np.ndarray) -> int:
        """An (H, W, 3) uint8 image as a texture of this client.

        PyBullet loads textures only from files; the file lives for the call alone (TinyRenderer keeps the
        pixels), so a renderer that is never closed, in a killed worker, leaves nothing behind.
        """
        from PIL import Image

        with tempfile.TemporaryDirectory(prefix="navcmpo-tex-") as tmp:
            path = Path(tmp) / "texture.png"
            Image.fromarray(img).save(path)
            return self.p.loadTexture(str(path), physicsClientId=self.client)

    def _add_body(self, shape: int, x: float, y: float, z: float, yaw: float = 0.0) -> int:
        quat = self.p.getQuaternionFromEuler([0, 0, yaw])
        return self.p.createMultiBody(0, -1, shape, [x, y, z], quat, physicsClientId=self.client)

    def set_scene(self, spec: SceneSpec) -> None:
        p, cid = self.p, self.client
        p.resetSimulation(physicsClientId=cid)
        self._culler = None
        if spec.source is not None:  # a scene from a file: its own mesh, colours and textures, in tiles
            from navcmpo.sim.mesh_scenes import add_render_mesh

            self._culler = ViewCuller(add_render_mesh(p, cid, spec, self.load_texture))
            self.spec = spec
            return
        tex = {kind: self.load_texture(_texture(spec.texture_seed, kind)) for kind in TEXTURE_KINDS}
        choice = np.random.default_rng([spec.texture_seed, 99]).integers(0, 3, len(spec.obstacles))
        xmin, ymin, xmax, ymax = spec.bounds
        half = FLOOR_TILE / 2
        tile = p.createVisualShape(p.GEOM_BOX, halfExtents=[half, half, 0.01], rgbaColor=[*spec.floor_color, 1],
                                   physicsClientId=cid)
        for x in np.arange(xmin, xmax, FLOOR_TILE):
            for y in np.arange(ymin, ymax, FLOOR_TILE):
                body = self._add_body(tile, x + half, y + half, -0.01)
                p.changeVisualShape(body, -1, textureUniqueId=tex["floor"], physicsClientId=cid)
        for ob, pick in zip(spec.obstacles, choice):
            rgba = [*ob["color"], 1.0]
            if ob["kind"] == "cylinder":
                vis = p.createVisualShape(p.GEOM_CYLINDER, radius=ob["radius"], length=ob["height"], rgbaColor=rgba,
                                          physicsClientId=cid)
                yaw = 0.0
            else:
                ext = [ob["size"][0] / 2, ob["size"][1] / 2, ob["height"] / 2]
                vis = p.createVisualShape(p.GEOM_BOX, halfExtents=ext, rgbaColor=rgba, physicsClientId=cid)
                yaw = ob["yaw"]
            body = self._add_body(vis, ob["center"][0], ob["center"][1], ob["height"] / 2, yaw)
            # Walls get the striped texture; other obstacles one of three, or plain colour (pick 0).
            kind = "wall" if ob["role"] == "wall" else (None, "grain", "checker")[pick]
            if kind is not None:
                p.changeVisualShape(body, -1, textureUniqueId=tex[kind], physicsClientId=cid)
        self.spec = spec

    def render(self, pose, robot: Embodiment, t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and depth (H, W) float32 metres from the robot at `pose` (x, y, yaw).

        `t` (seconds) adds the embodiment's body sway at that time.
        """
        world_cam = _pose_matrix(pose) @ robot.base_to_camera(t)
        eye = world_cam[:3, 3]
        target = eye + world_cam[:3, 2]
        up = -world_cam[:3, 1]
        p = self.p
        vfov = robot.vfov_deg(self.h, self.w)
        if self._culler is not None:
            self._culler.show_in_view(p, self.client, world_cam, vfov, self.w / self.h)
        view = p.computeViewMatrix(eye.tolist(), target.tolist(), up.tolist(), physicsClientId=self.client)
        proj = p.computeProjectionMatrixFOV(vfov, self.w / self.h, NEAR, FAR, physicsClientId=self.client)
        _, _, rgba, zbuf, _ = p.getCameraImage(
            self.w, self.h, view, proj, renderer=p.ER_TINY_RENDERER, shadow=0,
            lightDirection=[0.4, 0.3, 1.0], flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self.client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(self.h, self.w, 4)[..., :3].copy()
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(self.h, self.w)
        depth = FAR * NEAR / (FAR - (FAR - NEAR) * zbuf)
        depth[(depth < self.depth_min) | (depth > self.depth_max)] = 0.0
        return rgb, depth.astype(np.float32)


class ViewCuller:
    """Hides the bodies whose bounding boxes lie wholly outside the camera's view frustum (NEAR to FAR).

    TinyRenderer transforms and clips every triangle of every visible body, but skips a body whose
    colour has alpha 0; a body out of view draws no pixel, so hiding it leaves the image as it was and
    a frame of a big mesh costs the faces in view. Boxes are tested by their 8 corners against each
    plane of the frustum, widened by MARGIN so that rounding never hides a body that touches the image.
    """

    MARGIN = 0.05

    def __init__(self, bodies: list[tuple[int, np.ndarray, np.ndarray, list]]):
        self.ids = [b[0] for b in bodies]
        self.rgba = [list(b[3]) for b in bodies]
        lo, hi = np.array([b[1] for b in bodies]).reshape(-1, 3), np.array([b[2] for b in bodies]).reshape(-1, 3)
        pick = np.array([[i >> k & 1 for k in range(3)] for i in range(8)], bool)  # (8, 3): corner from lo or hi
        self.corners = np.where(pick[None], hi[:, None], lo[:, None])  # (B, 8, 3)
        self.shown = np.ones(len(bodies), bool)

    def in_view(self, world_cam: np.ndarray, vfov_deg: float, aspect: float) -> np.ndarray:
        """(B,) bool: the boxes that may reach the image of the camera at `world_cam` (x right, y down, z ahead)."""
        c = (self.corners - world_cam[:3, 3]) @ world_cam[:3, :3]  # (B, 8, 3) in the camera frame
        ty = math.tan(math.radians(vfov_deg) / 2) * (1 + self.MARGIN)
        tx = ty * aspect
        x, y, z = c[..., 0], c[..., 1], c[..., 2]
        m = self.MARGIN
        outside = [z < NEAR - m, z > FAR + m, x > tx * z + m, x < -tx * z - m, y > ty * z + m, y < -ty * z - m]
        return ~np.any([o.all(axis=1) for o in outside], axis=0)

    def show_in_view(self, p, client: int, world_cam: np.ndarray, vfov_deg: float, aspect: float) -> None:
        visible = self.in_view(world_cam, vfov_deg, aspect)
        for i in np.flatnonzero(visible != self.shown):
            colour = self.rgba[i] if visible[i] else [*self.rgba[i][:3], 0.0]
            p.changeVisualShape(self.ids[i], -1, rgbaColor=colour, physicsClientId=client)
        self.shown = visible


def _pose_matrix(pose) -> np.ndarray:
    """(4, 4) world transform of a planar pose (x, y, yaw) on the floor."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = pose[0], pose[1]
    return out
