"""NavDP's policy-server protocol: the encodings of requests and replies, both sides.

A point-goal step is a multipart POST (REFERENCES.md, "NavDP's policy-server protocol"):

    file  image      the B current RGB frames stacked vertically (B*H, W, 3), JPEG
    file  depth      the B depth frames stacked the same way, 16-bit PNG, metres x 10000
                     clipped to 65535 (units of 0.1 mm)
    field goal_data  JSON {"goal_x": [B floats], "goal_y": [B floats]}
    field pose_data  (ours, optional) JSON {"x": [B], "y": [B], "yaw": [B]}: each robot's base pose from
                     odometry (metres, radians) in any fixed frame, needed by policies trained with
                     sim.odometry; the server keeps one pose per step, so a client steps once per
                     planning interval (sim.plan_interval_s) as the policy was trained
    fields depth_time, rgb_time (seconds; read by no server)

and the reply is JSON {"trajectory": (B, W, 3), "all_trajectory": (B, K, W, 3),
"all_values": (B, K)}. NavDP's clients write the image with OpenCV's
`imencode` from the simulator's RGB array, so the file holds that array in
OpenCV's BGR byte order; its server decodes with PIL and swaps the channels
back. `encode_rgb` and `decode_rgb` do the same, so an array goes through
unchanged with either side from NavDP.

Ours beside NavDP's: `codec="lossless"` sends the RGB as PNG (same byte order)
and the depth as a 32-bit float TIFF in metres; the server tells the formats
apart by their content, so one server reads both. A `seed` field fixes the
sampling noise of that step.

Shapes: B environments, H x W pixels, K candidates, W = 24 waypoints.
"""

from __future__ import annotations

import io
import json
import math

import numpy as np

DEPTH_SCALE = 10000.0  # 16-bit depth units per metre (0.1 mm)
CODECS = ("navdp", "lossless")
MAX_PIXELS = 64_000_000  # a decoded image larger than this is refused before it is decoded


class ProtocolError(ValueError):
    """A request the server cannot serve: `status` is the HTTP code of the reply."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


def _stack(frames: np.ndarray, what: str) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim < 3:
        raise ValueError(f"{what}: expected (B, H, W{', 3' if what == 'rgb' else ''}) frames, got shape {frames.shape}")
    return frames.reshape(-1, *frames.shape[2:])  # (B, H, W, ...) -> (B*H, W, ...)


def encode_rgb(rgb: np.ndarray, codec: str = "navdp", quality: int = 95) -> bytes:
    """(B, H, W, 3) uint8 RGB -> JPEG (navdp; OpenCV's default quality 95) or PNG (lossless) bytes in BGR byte order."""
    from PIL import Image

    bgr = np.ascontiguousarray(_stack(np.asarray(rgb, dtype=np.uint8), "rgb")[..., ::-1])
    buf = io.BytesIO()
    if codec == "navdp":
        Image.fromarray(bgr).save(buf, format="JPEG", quality=quality)
    else:
        Image.fromarray(bgr).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def encode_depth(depth: np.ndarray, codec: str = "navdp") -> bytes:
    """(B, H, W) metres -> 16-bit PNG in 0.1 mm (navdp) or 32-bit float TIFF in metres (lossless)."""
    from PIL import Image

    d = _stack(np.asarray(depth, dtype=np.float32), "depth")
    if d.ndim == 3:
        d = d[..., 0]
    buf = io.BytesIO()
    if codec == "navdp":
        Image.fromarray(np.clip(d * DEPTH_SCALE, 0, 65535).astype(np.uint16)).save(buf, format="PNG", compress_level=1)
    else:
        Image.fromarray(np.ascontiguousarray(d, dtype=np.float32)).save(buf, format="TIFF")
    return buf.getvalue()


def goal_field(goals: np.ndarray) -> str:
    """(B, 2) robot-frame goals -> the goal_data JSON."""
    g = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
    return json.dumps({"goal_x": g[:, 0].tolist(), "goal_y": g[:, 1].tolist()})


def pose_field(poses: np.ndarray) -> str:
    """(B, 3) odometry poses (x, y, yaw) -> the pose_data JSON."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    return json.dumps({"x": p[:, 0].tolist(), "y": p[:, 1].tolist(), "yaw": p[:, 2].tolist()})


def step_request(rgb: np.ndarray, depth: np.ndarray, goals: np.ndarray, codec: str = "navdp",
                 seed: int | None = None, now: float = 0.0, poses: np.ndarray | None = None) -> tuple[dict, dict]:
    """(files, form fields) of a /pointgoal_step request for B environments, as NavDP's client builds it,
    with our pose_data where `poses` (B, 3) are given (NavDP's servers ignore the field)."""
    if codec not in CODECS:
        raise ValueError(f"unknown codec {codec!r}; valid: {', '.join(CODECS)}")
    ext, mime = ("jpg", "image/jpeg") if codec == "navdp" else ("png", "image/png")
    dext, dmime = ("png", "image/png") if codec == "navdp" else ("tiff", "image/tiff")
    files = {"image": (f"image.{ext}", encode_rgb(rgb, codec), mime),
             "depth": (f"depth.{dext}", encode_depth(depth, codec), dmime)}
    data = {"goal_data": goal_field(goals), "depth_time": str(now), "rgb_time": str(now)}
    if seed is not None:
        data["seed"] = str(int(seed))
    if poses is not None:
        data["pose_data"] = pose_field(poses)
    return files, data


# ---- server side ----------------------------------------------------------
def _open(data: bytes, what: str):
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise ProtocolError(f"{what}: the file is empty; send the {what} image as a multipart file")
    try:
        img = Image.open(io.BytesIO(data))
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ProtocolError(f"{what}: not a decodable image ({type(exc).__name__}); send {_WANT[what]}") from exc
    w, h = img.size
    if w * h > MAX_PIXELS:
        raise ProtocolError(f"{what}: {w}x{h} pixels is over the limit of {MAX_PIXELS}; send smaller images", 413)
    try:
        img.load()
    except Exception as exc:  # truncated or corrupt data inside a valid header
        raise ProtocolError(f"{what}: the image data is damaged ({type(exc).__name__}); send {_WANT[what]}") from exc
    return img


_WANT = {"image": "a JPEG or PNG of the RGB frames stacked vertically",
         "depth": "a 16-bit PNG (0.1 mm units) or a float32 TIFF (metres) of the depth frames stacked vertically"}


def _unstack(a: np.ndarray, batch: int, what: str) -> np.ndarray:
    if a.shape[0] % batch:
        raise ProtocolError(f"{what}: {a.shape[0]} rows do not split into batch_size {batch} frames; "
                            f"stack exactly {batch} frames vertically or call /navigator_reset with the right batch_size")
    return a.reshape(batch, a.shape[0] // batch, *a.shape[1:])


def decode_rgb(data: bytes, batch: int) -> np.ndarray:
    """An image file -> (B, H, W, 3) uint8 in the client's array order (the file's channels swapped back)."""
    img = _open(data, "image")
    rgb = np.asarray(img.convert("RGB"))[..., ::-1]
    return np.ascontiguousarray(_unstack(rgb, batch, "image"))


def decode_depth(data: bytes, batch: int) -> np.ndarray:
    """A depth file -> (B, H, W) float32 metres: 16-bit integers / 10000, or float32 values as they are."""
    img = _open(data, "depth")
    if img.mode == "F":
        d = np.asarray(img, dtype=np.float32)
    elif img.mode in ("I;16", "I;16B", "I;16L", "I"):
        d = np.asarray(img).astype(np.float32) / DEPTH_SCALE
    else:
        raise ProtocolError(f"depth: image mode {img.mode} holds no depth; send {_WANT['depth']}")
    d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)  # NavDP's agent zeroes inf; NaN likewise
    return _unstack(d, batch, "depth")


def parse_goal(text: str | None, batch: int) -> np.ndarray:
    """The goal_data field -> (B, 2) float64; missing keys, wrong lengths and non-finite values are errors."""
    if text is None:
        raise ProtocolError('goal_data: missing; send the form field goal_data = {"goal_x": [...], "goal_y": [...]}')
    try:
        doc = json.loads(text)
        xs, ys = doc["goal_x"], doc["goal_y"]
        goals = np.stack([np.asarray(xs, dtype=np.float64).reshape(-1), np.asarray(ys, dtype=np.float64).reshape(-1)], 1)
    except (ValueError, TypeError, KeyError) as exc:
        raise ProtocolError('goal_data: not JSON {"goal_x": [B numbers], "goal_y": [B numbers]} '
                            f"({type(exc).__name__})") from exc
    if goals.shape[0] != batch:
        raise ProtocolError(f"goal_data: {goals.shape[0]} goals for batch_size {batch}; send one goal per environment")
    if not np.isfinite(goals).all():
        raise ProtocolError("goal_data: a goal coordinate is NaN or infinite; send finite metres in the robot frame")
    return goals


def parse_pose(text: str | None, batch: int) -> np.ndarray | None:
    """The pose_data field -> (B, 3) float64, None where it is not sent; malformed or non-finite is an error."""
    if text is None:
        return None
    try:
        doc = json.loads(text)
        poses = np.stack([np.asarray(doc[k], dtype=np.float64).reshape(-1) for k in ("x", "y", "yaw")], 1)
    except (ValueError, TypeError, KeyError) as exc:
        raise ProtocolError('pose_data: not JSON {"x": [B numbers], "y": [B numbers], "yaw": [B numbers]} '
                            "(each robot's odometry pose)") from exc
    if poses.shape[0] != batch:
        raise ProtocolError(f"pose_data: {poses.shape[0]} poses for batch_size {batch}; send one pose per environment")
    if not np.isfinite(poses).all():
        raise ProtocolError("pose_data: a pose is NaN or infinite; send finite metres and radians")
    return poses


def parse_seed(text: str | None) -> int | None:
    if text is None or text == "":
        return None
    try:
        seed = int(text)
    except ValueError as exc:
        raise ProtocolError(f"seed: {text[:40]!r} is not an integer") from exc
    if not 0 <= seed < 2**63:
        raise ProtocolError(f"seed: {seed} is outside [0, 2^63)")
    return seed


def finite_number(value, what: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"{what}: {value!r} is not a number") from exc
    if not math.isfinite(x):
        raise ProtocolError(f"{what}: {value!r} is not finite")
    return x
