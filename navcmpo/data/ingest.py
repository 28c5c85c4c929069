"""`navcmpo data ingest`: NavDP-style datasets -> a `navcmpo.episodes` store.

Formats (REFERENCES.md):
- `navdp-v0.1`: every directory below SRC holding a `data.json` is one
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
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navcmpo.data.episode_store import EXTERNAL, EpisodeWriter
from navcmpo.errors import ArtifactError, NavcmpoError

FORMATS = ("navdp-v0.1", "navdp-lerobot")
DEPTH_UNITS_PER_M = 10000.0
OBSTACLE_COLOUR = np.array([0.0, 0.0, 0.5])
_COLOUR_TOL = 0.02


class Damaged(Exception):
    """A frame or file that cannot be read; `path` names it."""

    def __init__(self, path, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = str(path), reason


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


def quat_pose_to_matrix(v) -> np.ndarray:
    """(7,) x, y, z, qx, qy, qz, qw -> (4,4)."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat(np.asarray(v[3:7], dtype=np.float64)).as_matrix()
    out[:3, 3] = v[:3]
    return out


def as_matrices(values, what: str, path) -> np.ndarray:
    """Poses as (T,4,4) from nested lists of 4x4, flat 16-vectors or 7-vectors."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise Damaged(path, f"{what} is not numeric ({exc})") from exc
    if arr.ndim >= 2 and arr.shape[-2:] == (4, 4):
        arr = arr.reshape(-1, 4, 4)
    elif arr.ndim == 2 and arr.shape[1] == 16:
        arr = arr.reshape(-1, 4, 4)
    elif arr.ndim == 2 and arr.shape[1] == 7:
        arr = np.stack([quat_pose_to_matrix(v) for v in arr])
    else:
        raise Damaged(path, f"{what} has shape {arr.shape}; expected (T,4,4), (T,16) or (T,7)")
    if not np.isfinite(arr).all():
        raise Damaged(path, f"{what} holds NaN or inf")
    return arr


def intrinsics_matrix(values, path) -> np.ndarray:
    """(3,3) from a 3x3 matrix or 9 values (the first of several per-frame matrices)."""
    try:
        K = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise Damaged(path, f"intrinsics are not numeric ({exc})") from exc
    if K.size == 0 or K.size % 9 or not np.isfinite(K[:9]).all():
        raise Damaged(path, f"intrinsics have {K.size} values; expected a 3x3 matrix")
    return K[:9].reshape(3, 3)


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


# ---------------------------------------------------------------- files


def read_image(path: Path, depth: bool = False) -> np.ndarray:
    """RGB (H,W,3) uint8, or with `depth` a 16-bit depth PNG as (H,W) uint16; Damaged when unreadable."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise Damaged(path, "missing file")
    try:
        with Image.open(path) as im:
            im.load()
            if not depth:
                return np.asarray(im.convert("RGB"))
            arr = np.asarray(im)
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise Damaged(path, f"unreadable image ({exc})") from exc
    if arr.ndim != 2 or arr.dtype.itemsize < 2:
        raise Damaged(path, f"depth image is {arr.dtype} with shape {arr.shape}; expected 16-bit single-channel")
    return arr.astype(np.uint16)


def read_points(path: Path, obstacle_colour: bool) -> np.ndarray:
    """(P,3) float32 obstacle points of a .ply/.pcd cloud; with `obstacle_colour` only points coloured (0,0,0.5)."""
    if not path.is_file():
        raise Damaged(path, "missing point cloud")
    if path.suffix.lower() == ".pcd":
        xyz, rgb = _read_pcd(path)
    else:
        xyz, rgb = _read_ply(path)
    if obstacle_colour and rgb is not None:
        xyz = xyz[np.all(np.abs(rgb[:, :3] - OBSTACLE_COLOUR) < _COLOUR_TOL, axis=1)]
    return xyz[np.isfinite(xyz).all(axis=1)].astype(np.float32)


def _read_ply(path: Path):
    import trimesh

    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many types on damaged files
        raise Damaged(path, f"unreadable PLY ({type(exc).__name__}: {exc})") from exc
    xyz = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    colours = getattr(geom, "colors", None)
    if colours is None and hasattr(geom, "visual"):
        colours = getattr(geom.visual, "vertex_colors", None)
    rgb = None
    if colours is not None and len(colours) == len(xyz) and len(xyz):
        rgb = np.asarray(colours, dtype=np.float64)[:, :3] / 255.0
    return xyz, rgb


def _read_pcd(path: Path):
    try:
        import open3d as o3d
    except ImportError:
        raise NavcmpoError(f"{path}: reading .pcd point clouds needs open3d; pip install 'navcmpo[open3d]'") from None
    cloud = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(cloud.points, dtype=np.float64)
    if len(xyz) == 0 and path.stat().st_size > 0:
        raise Damaged(path, "unreadable PCD (no points parsed)")
    rgb = np.asarray(cloud.colors, dtype=np.float64) if cloud.has_colors() else None
    return xyz, rgb


def source_id(files: list[Path], root: Path) -> str:
    """A content id of the source: names and sizes of its files."""
    h = hashlib.sha256()
    for p in sorted(files):
        h.update(f"{p.relative_to(root)}:{p.stat().st_size}\n".encode())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------- readers yield these


@dataclass
class SourceEpisode:
    """An episode as a reader sees it; `frames()` yields (t, rgb or Damaged, depth uint16 or Damaged) for every t."""

    source: str
    camera_to_world: np.ndarray  # (T,4,4)
    intrinsics: np.ndarray  # (3,3) for the source image size
    base_to_camera: np.ndarray | None  # (4,4); None = the config robot's
    frames: object  # Callable[[], Iterator[tuple[int, ndarray | Damaged, ndarray | Damaged]]]


@dataclass
class SourceScene:
    source: str
    points: object  # Callable[[], (P,3)] raising Damaged
    episodes: list  # Callables [] -> SourceEpisode, raising Damaged


def _json_field(doc: dict, key: str, path: Path):
    if key not in doc:
        raise Damaged(path, f"no '{key}' field")
    return doc[key]


def _v01_episode(traj: Path):
    def load() -> SourceEpisode:
        path = traj / "data.json"
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise Damaged(path, f"unreadable JSON ({exc})") from exc
        if not isinstance(doc, dict):
            raise Damaged(path, "not a JSON object")
        poses = as_matrices(_json_field(doc, "camera_trajectory", path), "camera_trajectory", path)
        K = intrinsics_matrix(_json_field(doc, "camera_intrinsic", path), path)
        ext = doc.get("camera_extrinsic")
        ext = None if ext is None else as_matrices(ext, "camera_extrinsic", path)[0]

        def frames():
            for t in range(len(poses)):
                rgb = try_read(read_image, traj / "rgb" / f"{t}.jpg")
                depth = try_read(read_image, traj / "depth" / f"{t}.png", depth=True)
                yield t, rgb, depth

        return SourceEpisode(str(traj), poses, K, ext, frames)

    return load


def try_read(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except Damaged as err:
        return err


def cloud_file(folder: Path, stem: str) -> Path:
    for suffix in (".ply", ".pcd"):
        if (folder / f"{stem}{suffix}").is_file():
            return folder / f"{stem}{suffix}"
    return folder / f"{stem}.ply"


def read_navdp_v01(src: Path) -> list[SourceScene]:
    """One scene per trajectory directory (a directory with data.json)."""
    scenes = []
    for traj in sorted(p.parent for p in src.rglob("data.json")):
        cloud = cloud_file(traj, "path")
        scenes.append(SourceScene(str(traj), lambda c=cloud: read_points(c, obstacle_colour=True), [_v01_episode(traj)]))
    return scenes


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


def _scenes(fmt: str, src: Path) -> list[SourceScene]:
    if fmt == "navdp-v0.1":
        return read_navdp_v01(src)
    from navcmpo.data.lerobot import read_navdp_lerobot

    return read_navdp_lerobot(src)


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
    scenes = _scenes(fmt, src)
    if not scenes:
        what = "data.json" if fmt == "navdp-v0.1" else "meta/ and data/ folders"
        raise NavcmpoError(f"{src}: no {fmt} dataset found (no directory with {what}); check --format and SRC")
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
