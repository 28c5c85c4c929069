"""What the ingest readers share: the episodes and scenes they yield, and the file and pose readers.

A reader of an external format (`navcmpo.data.navdp_v01`, `navcmpo.data.lerobot`)
turns a dataset folder into `SourceScene`s whose episodes load lazily as
`SourceEpisode`s; `navcmpo.data.ingest` converts them into an episodes store.
Anything that cannot be read raises (or yields) `Damaged`, naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navcmpo.errors import NavcmpoError

OBSTACLE_COLOUR = np.array([0.0, 0.0, 0.5])
_COLOUR_TOL = 0.02


class Damaged(Exception):
    """A frame or file that cannot be read; `path` names it."""

    def __init__(self, path, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = str(path), reason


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


# ---------------------------------------------------------------- poses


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
