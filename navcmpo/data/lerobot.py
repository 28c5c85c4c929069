"""Reader of NavDP's LeRobot v2.1-like layout for `navcmpo data ingest --format navdp-lerobot`.

A scene directory holds:
- `data/chunk-*/episode_<i>.parquet`, one row per frame, with columns
  (first match wins) pose: `observation.camera_pose` | `camera_pose` |
  `observation.pose` | `pose` (4x4 camera-to-world, as 16 values, nested
  lists or a 7-vector x y z qx qy qz qw); intrinsics: `observation.camera_intrinsic`
  | `camera_intrinsic` | `intrinsic` (3x3 or 9 values); extrinsic (optional):
  `observation.camera_extrinsic` | `camera_extrinsic` | `extrinsic` (4x4 camera
  pose in the base frame); `frame_index` orders the rows when present.
- images per camera key (keys from `meta/info.json` features of dtype video
  or image; the depth key is the one whose name contains "depth"; defaults
  `observation.images.rgb` and `observation.images.depth`), either videos
  `videos/chunk-*/<key>/episode_<i>.<ext>` (depth 16-bit, e.g. FFV1 gray16le),
  image folders `images/<key>/episode_<i>/<n>.png|jpg`, or image structs
  ({"bytes", "path"}) in the parquet column `<key>`.
- `meta/pointcloud.ply` (or `.pcd`): the scene's obstacle points (all of them).
Reading parquet needs pyarrow and video needs PyAV: `pip install 'navcmpo[lerobot]'`.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np

from navcmpo.data.sources import (
    Damaged,
    SourceEpisode,
    SourceScene,
    as_matrices,
    cloud_file,
    intrinsics_matrix,
    read_image,
    read_points,
    try_read,
)
from navcmpo.errors import NavcmpoError

POSE_COLUMNS = ("observation.camera_pose", "camera_pose", "observation.pose", "pose")
INTRINSIC_COLUMNS = ("observation.camera_intrinsic", "camera_intrinsic", "intrinsic", "observation.intrinsic")
EXTRINSIC_COLUMNS = ("observation.camera_extrinsic", "camera_extrinsic", "extrinsic", "observation.extrinsic")
DEFAULT_KEYS = ("observation.images.rgb", "observation.images.depth")
_EXTRA = "install the optional extra: pip install 'navcmpo[lerobot]'"


def _require(module: str, what: str):
    try:
        return __import__(module)
    except ImportError:
        raise NavcmpoError(f"reading {what} needs {module}; {_EXTRA}") from None


def camera_keys(scene: Path) -> tuple[str, str]:
    """(rgb key, depth key) from meta/info.json, else the defaults."""
    try:
        features = json.loads((scene / "meta" / "info.json").read_text()).get("features", {})
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return DEFAULT_KEYS
    keys = [k for k, v in features.items() if isinstance(v, dict) and v.get("dtype") in ("video", "image")]
    depth = [k for k in keys if "depth" in k.lower()]
    rgb = [k for k in keys if "depth" not in k.lower()]
    return (rgb[0] if rgb else DEFAULT_KEYS[0]), (depth[0] if depth else DEFAULT_KEYS[1])


def _column(table: dict, names, path: Path, required: bool = True):
    for name in names:
        if name in table:
            return table[name]
    if required:
        raise Damaged(path, f"no column {' | '.join(names)}")
    return None


def _number(name: str) -> int:
    found = re.findall(r"\d+", name)
    return int(found[-1]) if found else -1


def _video_frames(path: Path, depth: bool):
    """Yield (H,W,3) uint8 or, with `depth`, (H,W) uint16 frames; a Damaged on the first decode error."""
    av = _require("av", "videos")
    try:
        with av.open(str(path)) as container:
            for frame in container.decode(video=0):
                if not depth:
                    yield frame.to_ndarray(format="rgb24")
                elif "16" not in frame.format.name:
                    yield Damaged(path, f"depth video has pixel format {frame.format.name}; expected 16-bit (gray16le)")
                    return
                else:
                    yield frame.to_ndarray(format="gray16le")
    except av.error.FFmpegError as exc:
        yield Damaged(path, f"video decode error ({exc})")


def _image_source(scene: Path, key: str, episode: int, table: dict, depth: bool):
    """An iterator over the frames of one camera key, or a Damaged when none exists."""
    videos = sorted(scene.glob(f"videos/*/{key}/episode_{episode:06d}.*"))
    if videos:
        return _video_frames(videos[0], depth)
    folder = scene / "images" / key / f"episode_{episode:06d}"
    if folder.is_dir():
        files = sorted((p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg")), key=lambda p: _number(p.stem))
        return (try_read(read_image, p, depth=depth) for p in files)
    if key in table:
        return (_struct_image(cell, scene, depth) for cell in table[key])
    return Damaged(scene, f"no video, image folder or column for {key} of episode {episode}")


def _struct_image(cell, scene: Path, depth: bool):
    from PIL import Image

    if isinstance(cell, dict) and cell.get("bytes"):
        try:
            with Image.open(io.BytesIO(cell["bytes"])) as im:
                arr = np.asarray(im if depth else im.convert("RGB"))
        except OSError as exc:
            return Damaged(scene / str(cell.get("path", "?")), f"unreadable embedded image ({exc})")
        return arr.astype(np.uint16) if depth else arr
    if isinstance(cell, dict) and cell.get("path"):
        return try_read(read_image, scene / cell["path"], depth=depth)
    return Damaged(scene, "an image cell has neither bytes nor path")


def _frames(scene: Path, keys, episode: int, table: dict, n: int):
    def gen():
        sources = [_image_source(scene, key, episode, table, key == keys[1]) for key in keys]
        for t in range(n):
            pair = []
            for src in sources:
                item = src if isinstance(src, Damaged) else next(src, None)
                pair.append(Damaged(scene, f"frame {t} of episode {episode} missing") if item is None else item)
            yield t, pair[0], pair[1]

    return gen


def _episode_loader(scene: Path, parquet: Path, keys):
    def load() -> SourceEpisode:
        pa = _require("pyarrow", "parquet files")
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(str(parquet)).to_pydict()
        except (OSError, pa.ArrowException) as exc:
            raise Damaged(parquet, f"unreadable parquet ({exc})") from exc
        order = np.argsort(table["frame_index"], kind="stable") if "frame_index" in table else None
        if order is not None:
            table = {k: [v[i] for i in order] for k, v in table.items()}
        poses = as_matrices(_column(table, POSE_COLUMNS, parquet), "camera pose", parquet)
        K = intrinsics_matrix(_column(table, INTRINSIC_COLUMNS, parquet)[0], parquet)
        ext = _column(table, EXTRINSIC_COLUMNS, parquet, required=False)
        ext = None if ext is None else as_matrices(ext[:1], "camera extrinsic", parquet)[0]
        index = int(table["episode_index"][0]) if table.get("episode_index") else _number(parquet.stem)
        frames = _frames(scene, keys, index, table, len(poses))
        return SourceEpisode(str(parquet), poses, K, ext, frames)

    return load


def read_navdp_lerobot(src: Path) -> list[SourceScene]:
    """One scene per directory with meta/ and data/ below `src`."""
    roots = sorted({p.parent for p in src.rglob("meta") if p.is_dir() and (p.parent / "data").is_dir()})
    scenes = []
    for scene in roots:
        keys = camera_keys(scene)
        parquets = sorted(scene.glob("data/chunk-*/*.parquet"))
        cloud = cloud_file(scene / "meta", "pointcloud")
        episodes = [_episode_loader(scene, p, keys) for p in parquets]
        scenes.append(SourceScene(str(scene), lambda c=cloud: read_points(c, obstacle_colour=False), episodes))
    return scenes
