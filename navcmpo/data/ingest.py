"""`navcmpo data ingest`: NavDP-style datasets -> a `navcmpo.episodes` store.

Formats (REFERENCES.md), each a reader in `FORMATS` yielding the
`navcmpo.data.sources` types:
- `navdp-v0.1` (`navcmpo.data.navdp_v01`): every directory below SRC holding a `data.json` is one
  trajectory (= one episode with its own scene): `rgb/<t>.jpg`, `depth/<t>.png`
  (uint16, 10000 units per metre, 0 invalid), `data.json` with
  `camera_trajectory` (T camera poses), `camera_intrinsic` (3,3) and
  `camera_extrinsic` (4,4), and `path.ply` (or `path.pcd`) whose points
  coloured (0, 0, 0.5) are the obstacles (black points are the path).
- `navdp-lerobot` (LeRobot v2.1-like, `navcmpo.data.lerobot`): every directory
  below SRC with `meta/` and `data/` is one scene; each
  `data/chunk-*/episode_*.parquet` is one episode.

Conventions assumed (the same as `navcmpo.sim.robots`):
- World frame z up; a camera pose is the 4x4 camera-to-world transform T_wc
  (p_world = T_wc @ p_cam). A 7-vector (x, y, z, qx, qy, qz, qw) is accepted too.
- Camera frame OpenCV optical (x right, y down, z forward).
- `camera_extrinsic` is T_bc, the camera pose in the robot base frame (base
  on the floor under the robot centre, +x forward, +y left, +z up). Without
  one, the config robot's `base_to_camera()` is used.
- Base pose T_wb = T_wc @ inv(T_bc); the stored pose is (x, y, yaw) with yaw
  the heading of the base +x axis in the world XY plane.
- The episode goal is the last base position of the episode.
Images are resized to (sim.image_height, sim.image_width) (RGB bilinear,
depth nearest) and the intrinsics scaled to match; depth outside
[sim.depth_min, sim.depth_max] becomes 0 (counted).

A damaged frame or file is reported with its path; with `strict` the first
one fails the run, otherwise it is skipped and counted in the summary. A
scene without obstacle points is kept (its OPP labels are all `opp_max`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from navcmpo.data.episode_store import EXTERNAL, EpisodeWriter
from navcmpo.data.lerobot import read_navdp_lerobot
from navcmpo.data.navdp_v01 import read_navdp_v01
from navcmpo.data.sources import Damaged, SourceEpisode, SourceScene
from navcmpo.errors import ArtifactError, NavcmpoError

DEPTH_UNITS_PER_M = 10000.0


@dataclass(frozen=True)
class Format:
    read: Callable[[Path], list[SourceScene]]  # dataset root -> scenes
    marker: str  # what a dataset of the format has, for the error when SRC holds none


FORMATS = {
    "navdp-v0.1": Format(read_navdp_v01, "data.json"),
    "navdp-lerobot": Format(read_navdp_lerobot, "meta/ and data/ folders"),
}


@dataclass
class Problems:
    """Collects damaged inputs; in strict mode the first one is fatal."""

    strict: bool
    damaged: list[str] = field(default_factory=list)
    skipped_frames: int = 0
    skipped_episodes: int = 0

    def report(self, err: Damaged, frames: int = 0, episodes: int = 0) -> None:
        if self.strict:
            raise NavcmpoError(f"damaged input {err.path}: {err.reason} (without --strict it is skipped and counted)")
        self.damaged.append(f"{err.path}: {err.reason}")
        self.skipped_frames += frames
        self.skipped_episodes += episodes


@dataclass
class Episode:
    """One converted episode. T frames."""

    source: str
    rgb: np.ndarray  # (T,H,W,3) uint8
    depth: np.ndarray  # (T,H,W) float32 metres, 0 invalid
    pose: np.ndarray  # (T,3) base x, y, yaw
    camera_to_world: np.ndarray  # (T,4,4)
    intrinsics: np.ndarray  # (3,3) for the stored image size
    base_to_camera: np.ndarray  # (4,4)
    scene: int


# ---------------------------------------------------------------- conversions


def base_poses(camera_to_world: np.ndarray, base_to_camera: np.ndarray) -> np.ndarray:
    """(T,4,4) T_wc and (4,4) or (T,4,4) T_bc -> (T,3) base x, y, yaw (T_wb = T_wc inv(T_bc))."""
    wb = camera_to_world @ np.linalg.inv(base_to_camera)
    return np.stack([wb[:, 0, 3], wb[:, 1, 3], np.arctan2(wb[:, 1, 0], wb[:, 0, 0])], axis=1)


def depth_to_metres(raw: np.ndarray, sim) -> tuple[np.ndarray, int]:
    """uint16 depth at 10000 units/m -> float32 metres, 0 outside [depth_min, depth_max]; and that count."""
    depth = raw.astype(np.float32) / DEPTH_UNITS_PER_M
    bad = (depth < sim.depth_min) | (depth > sim.depth_max)
    dropped = int(np.count_nonzero(bad & (raw != 0)))
    depth[bad] = 0.0
    return depth, dropped


def resize_rgb(img: np.ndarray, h: int, w: int) -> np.ndarray:
    from PIL import Image

    if img.shape[:2] == (h, w):
        return img
    return np.asarray(Image.fromarray(img).resize((w, h), Image.BILINEAR))


def resize_nearest(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Nearest-neighbour resize that never mixes valid and invalid depth."""
    rows = np.minimum(((np.arange(h) + 0.5) * img.shape[0] / h).astype(np.int64), img.shape[0] - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * img.shape[1] / w).astype(np.int64), img.shape[1] - 1)
    return img[rows][:, cols]


def scale_intrinsics(K: np.ndarray, src_hw, dst_hw) -> np.ndarray:
    K = np.array(K, dtype=np.float64).reshape(3, 3)
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    K[0] *= sx
    K[1] *= sy
    return K


def source_id(files: list[Path], root: Path) -> str:
    """A content id of the source: names and sizes of its files."""
    h = hashlib.sha256()
    for p in sorted(files):
        h.update(f"{p.relative_to(root)}:{p.stat().st_size}\n".encode())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------- conversion and the store


@dataclass
class Counters:
    depth_dropped: int = 0  # depth pixels outside [depth_min, depth_max] set to 0


def convert_episode(se: SourceEpisode, cfg, robot, scene: int, problems: Problems, counters: Counters) -> Episode | None:
    """Read, resize and convert the frames of one episode; None when fewer than 2 frames survive."""
    h, w = cfg.sim.image_height, cfg.sim.image_width
    rgbs, depths, keep, src_hw = [], [], [], None
    for t, rgb, depth in se.frames():
        bad = next((x for x in (rgb, depth) if isinstance(x, Damaged)), None)
        if bad is None and t >= len(se.camera_to_world):
            bad = Damaged(se.source, f"frame {t} has no camera pose")
        if bad is not None:
            problems.report(bad, frames=1)
            continue
        src_hw = src_hw or rgb.shape[:2]
        rgbs.append(resize_rgb(rgb, h, w))
        d, dropped = depth_to_metres(resize_nearest(depth, h, w), cfg.sim)
        depths.append(d)
        counters.depth_dropped += dropped
        keep.append(t)
    if len(keep) < 2:
        problems.report(Damaged(se.source, f"only {len(keep)} readable frame(s); an episode needs 2"), episodes=1)
        return None
    T_bc = se.base_to_camera if se.base_to_camera is not None else robot.base_to_camera()
    T_wc = se.camera_to_world[keep]
    return Episode(
        source=se.source, rgb=np.stack(rgbs), depth=np.stack(depths), pose=base_poses(T_wc, T_bc),
        camera_to_world=T_wc, intrinsics=scale_intrinsics(se.intrinsics, src_hw, (h, w)),
        base_to_camera=np.asarray(T_bc, dtype=np.float64), scene=scene,
    )


def ingest_dataset(src, out, fmt: str, cfg, *, strict: bool = False, overwrite: bool = False,
                   progress: bool = False) -> dict:
    """Convert the dataset at `src` (format `fmt`) into the episodes store `out`; returns a summary dict."""
    from navcmpo.sim.robots import get_robot

    src = Path(src)
    if fmt not in FORMATS:
        raise NavcmpoError(f"unknown format {fmt!r}; valid: {', '.join(FORMATS)}")
    if not src.is_dir():
        raise NavcmpoError(f"{src} is not a directory; pass the root folder of a {fmt} dataset")
    if Path(out).exists() and not overwrite:
        raise ArtifactError(f"{out} already exists; pass --overwrite to replace it")
    scenes = FORMATS[fmt].read(src)
    if not scenes:
        raise NavcmpoError(f"{src}: no {fmt} dataset found (no directory with {FORMATS[fmt].marker}); "
                           "check --format and SRC")
    robot = get_robot(cfg.data.robot)
    files = [p for p in src.rglob("*") if p.is_file()]
    parents = [{"path": str(src), "schema": f"external.{fmt}", "id": source_id(files, src)}]
    writer = EpisodeWriter.create(out, cfg, EXTERNAL, parents=parents, overwrite=overwrite,
                                  attrs={"robot": robot.name, "source": str(src), "source_format": fmt})
    problems, counters = Problems(strict), Counters()
    try:
        first = _convert_all(scenes, writer, cfg, robot, problems, counters, progress)
        if first is None:
            raise NavcmpoError(f"{src}: no readable episode ({len(problems.damaged)} damaged inputs, first: "
                               f"{problems.damaged[0] if problems.damaged else 'none'})")
        # the store's robot record: the camera of the first episode (ingested episodes each keep their own)
        writer.add_robot(robot.name, first.intrinsics, first.base_to_camera)
        writer.commit()
    except BaseException:
        writer.abort()
        raise
    done = writer.progress
    return {
        "out": str(out), "format": fmt, "scenes": done["scenes"], "episodes": done["episodes"],
        "frames": done["frames"], "skipped_frames": problems.skipped_frames,
        "skipped_episodes": problems.skipped_episodes, "depth_out_of_range": counters.depth_dropped,
        "damaged": problems.damaged,
    }


def _convert_all(scenes, writer, cfg, robot, problems, counters, progress) -> Episode | None:
    """Convert and append every readable episode, one scene per source scene with one; returns the first episode."""
    bar, first = None, None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(len(s.episodes) for s in scenes), desc="ingest", unit="episode")
    try:
        for scene in scenes:
            try:
                points = scene.points()
            except Damaged as err:
                problems.report(err, episodes=len(scene.episodes))
                _tick(bar, len(scene.episodes))
                continue
            k = None
            for load in scene.episodes:
                try:
                    ep = convert_episode(load(), cfg, robot, -1, problems, counters)
                except Damaged as err:
                    problems.report(err, episodes=1)
                    ep = None
                if ep is not None:
                    k = writer.add_scene(points, {"family": "external", "source": scene.source}) if k is None else k
                    ep.scene = k
                    _append(writer, ep)
                    first = first or ep
                _tick(bar, 1)
    finally:
        if bar is not None:
            bar.close()
    return first


def _append(writer, ep: Episode) -> None:
    frames = {"rgb": ep.rgb, "depth": ep.depth, "pose": ep.pose, "camera_to_world": ep.camera_to_world}
    episode = {"scene": ep.scene, "goal": ep.pose[-1, :2], "source": ep.source, "intrinsics": ep.intrinsics,
               "base_to_camera": ep.base_to_camera}
    writer.append_episode(frames, episode)


def _tick(bar, n: int) -> None:
    if bar is not None:
        bar.update(n)
