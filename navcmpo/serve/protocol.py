"""NavDP's policy-server protocol: the encodings of requests and replies, both sides.

A point-goal step is a multipart POST (NavDP's policy-server protocol, as its `utils_tasks/client_utils.py` sends it):

    file  image      the B current RGB frames stacked vertically (B*H, W, 3), JPEG
    file  depth      the B depth frames stacked the same way, 16-bit PNG, metres x 10000
                     clipped to 65535 (units of 0.1 mm)
    field goal_data  JSON {"goal_x": [B floats], "goal_y": [B floats]}
    field pose_data  (ours, optional) JSON {"x": [B], "y": [B], "yaw": [B]}: each robot's base pose from
                     odometry (metres, radians, within +-1e6) in any fixed frame, read by policies trained
                     with sim.odometry or sim.memory (without it the server estimates the motion from its own
                     replies);
                     the server keeps one pose per step, so a client steps once per planning interval
                     (sim.plan_interval_s) as the policy was trained
    fields depth_time, rgb_time (seconds; read by no server)
    field session    (ours, optional; or the header X-Navcmpo-Session) the client's session name, 1-64 of
                     A-Z a-z 0-9 . _ -; none = the default session NavDP's clients share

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
SESSION_HEADER = "X-Navcmpo-Session"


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
                 seed: int | None = None, now: float = 0.0, poses: np.ndarray | None = None,
                 goal_images: np.ndarray | None = None) -> tuple[dict, dict]:
    """(files, form fields) of a /pointgoal_step request for B environments, as NavDP's client builds it,
    with our pose_data where `poses` (B, 3) are given (NavDP's servers ignore the field); with `goal_images`
    (B, H, W, 3) those of an /imagegoal_step request (the file goal, encoded as image is; no goal_data)."""
    if codec not in CODECS:
        raise ValueError(f"unknown codec {codec!r}; valid: {', '.join(CODECS)}")
    ext, mime = ("jpg", "image/jpeg") if codec == "navdp" else ("png", "image/png")
    dext, dmime = ("png", "image/png") if codec == "navdp" else ("tiff", "image/tiff")
    files = {"image": (f"image.{ext}", encode_rgb(rgb, codec), mime),
             "depth": (f"depth.{dext}", encode_depth(depth, codec), dmime)}
    data = {"depth_time": str(now), "rgb_time": str(now)}
    if goal_images is not None:
        files["goal"] = (f"goal.{ext}", encode_rgb(goal_images, codec), mime)
    elif not np.isnan(goals).all():  # a point goal per environment (NaN in all of them: /nogoal_step)
        if np.isnan(goals).any():
            raise ValueError("goals: some environments have a point goal and some none (NaN); one request serves "
                             "one goal kind")
        data["goal_data"] = goal_field(goals)
    if seed is not None:
        data["seed"] = str(int(seed))
    if poses is not None:
        data["pose_data"] = pose_field(poses)
    return files, data


# ---- server side ----------------------------------------------------------
# Limits that keep one request's cost bounded (docs/how-to/serving.md).
MAX_PIXELS = 4_000_000  # per image file (all B frames): 17 of NavDP's 640x360 frames, 4 at 1280x720
MAX_JSON_CHARS = 256 * 1024  # a JSON body or field; 256 goals take about 13 KB
MAX_JSON_DEPTH = 4  # the protocol's deepest document is 3 ({"intrinsic": [[...]]})
MAX_DIGITS = 18  # an integer literal with more digits is refused before it becomes a Python int
COORD_LIMIT = 1.0e6  # metres (and radians): a goal or pose beyond it is a 400, not a NaN plan
FORMATS = {"image": ("JPEG", "PNG"), "goal": ("JPEG", "PNG"), "depth": ("PNG", "TIFF")}  # NavDP's encodings and our lossless ones
DEPTH_MODES = {"PNG": ("I;16", "I;16B", "I;16L", "I"), "TIFF": ("F",)}
_WANT = {"image": "a JPEG or PNG of the RGB frames stacked vertically",
         "goal": "a JPEG or PNG of the goal images stacked vertically",
         "depth": "a 16-bit PNG (0.1 mm units) or a float32 TIFF (metres) of the depth frames stacked vertically"}


def _open(data: bytes, what: str, max_pixels: int):
    """The image's header only (Image.open reads no pixels): format and size are checked before decoding."""
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise ProtocolError(f"{what}: the file is empty; send the {what} image as a multipart file")
    try:
        img = Image.open(io.BytesIO(data), formats=FORMATS[what])
    except Image.DecompressionBombError as exc:
        raise ProtocolError(f"{what}: the header claims over {Image.MAX_IMAGE_PIXELS} pixels; the limit is "
                            f"{max_pixels}", 413) from exc
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise ProtocolError(f"{what}: not a {' or '.join(FORMATS[what])} image ({type(exc).__name__}); "
                            f"send {_WANT[what]}") from exc
    w, h = img.size
    if w * h > max_pixels:
        raise ProtocolError(f"{what}: {w}x{h} pixels is over the limit of {max_pixels} per request; send smaller "
                            "images (or restart the server with a larger --max-pixels)", 413)
    return img


def _load(img, what: str) -> None:
    try:
        img.load()
    except Exception as exc:  # truncated or corrupt data inside a valid header
        raise ProtocolError(f"{what}: the image data is damaged ({type(exc).__name__}); send {_WANT[what]}") from exc


def _unstack(a: np.ndarray, batch: int, what: str) -> np.ndarray:
    if a.shape[0] % batch:
        raise ProtocolError(f"{what}: {a.shape[0]} rows do not split into batch_size {batch} frames; "
                            f"stack exactly {batch} frames vertically or call /navigator_reset with the right batch_size")
    return a.reshape(batch, a.shape[0] // batch, *a.shape[1:])


def _rgb_array(img, batch: int, what: str = "image") -> np.ndarray:
    _load(img, what)
    rgb = np.asarray(img.convert("RGB"))[..., ::-1]
    return np.ascontiguousarray(_unstack(rgb, batch, what))


def _depth_array(img, batch: int) -> np.ndarray:
    if img.mode not in DEPTH_MODES[img.format]:
        raise ProtocolError(f"depth: a {img.format} of mode {img.mode} holds no depth; send {_WANT['depth']}")
    _load(img, "depth")
    if img.mode == "F":
        d = np.asarray(img, dtype=np.float32)
    else:
        d = np.asarray(img).astype(np.float32) / DEPTH_SCALE
    d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)  # NavDP's agent zeroes inf; NaN likewise
    return _unstack(d, batch, "depth")


def decode_rgb(data: bytes, batch: int, max_pixels: int = MAX_PIXELS, what: str = "image") -> np.ndarray:
    """A JPEG or PNG -> (B, H, W, 3) uint8 in the client's array order (the file's channels swapped back);
    `what` names the multipart file in errors (image, or goal for goal images)."""
    return _rgb_array(_open(data, what, max_pixels), batch, what)


def decode_depth(data: bytes, batch: int, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """A depth file -> (B, H, W) float32 metres: 16-bit PNG integers / 10000, or float32 TIFF values as they are."""
    return _depth_array(_open(data, "depth", max_pixels), batch)


def decode_frames(image: bytes, depth: bytes, batch: int, max_pixels: int = MAX_PIXELS) -> tuple[np.ndarray, np.ndarray]:
    """Both files of a step -> (rgb (B, H, W, 3) uint8, depth (B, H, W) float32): both headers are read and
    their sizes compared before either is decoded, so a mismatched pair costs no decoding."""
    rgb_img, depth_img = _open(image, "image", max_pixels), _open(depth, "depth", max_pixels)
    if rgb_img.size != depth_img.size:
        (w1, h1), (w2, h2) = rgb_img.size, depth_img.size
        raise ProtocolError(f"image {w1}x{h1} and depth {w2}x{h2} differ in size; send registered RGB and depth "
                            "frames of one camera, stacked the same way")
    return _rgb_array(rgb_img, batch), _depth_array(depth_img, batch)


def _no_constant(name: str):
    raise ProtocolError(f"{name} is not a number JSON allows; send finite numbers")


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_DIGITS:
        raise ProtocolError(f"an integer of {len(text.lstrip('-'))} digits; numbers of this protocol have at most "
                            f"{MAX_DIGITS}")
    return int(text)


def load_json(text, what: str):
    """A JSON text (str or UTF-8 bytes) of at most MAX_JSON_CHARS characters and MAX_JSON_DEPTH levels ->
    its value; NaN, Infinity and over-long integers are refused while parsing."""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"{what}: not UTF-8 text") from exc
    if len(text) > MAX_JSON_CHARS:
        raise ProtocolError(f"{what}: {len(text)} characters of JSON, over the limit of {MAX_JSON_CHARS}", 413)
    # brackets counted (in strings too: no document of this protocol holds strings with brackets)
    b = np.frombuffer(text.encode("utf-8"), np.uint8)
    depth = np.cumsum((b == 91) | (b == 123), dtype=np.int64) - np.cumsum((b == 93) | (b == 125), dtype=np.int64)
    if len(depth) and depth.max() > MAX_JSON_DEPTH:
        raise ProtocolError(f"{what}: JSON nested {int(depth.max())} levels deep; this protocol uses at most "
                            f"{MAX_JSON_DEPTH}")
    try:
        return json.loads(text, parse_constant=_no_constant, parse_int=_bounded_int)
    except ProtocolError as exc:
        raise ProtocolError(f"{what}: {exc}") from exc
    except (ValueError, RecursionError) as exc:
        raise ProtocolError(f"{what}: not valid JSON ({type(exc).__name__})") from exc


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def number(value, what: str, limit: float = COORD_LIMIT) -> float:
    """A JSON number -> float, finite and within [-limit, limit]."""
    if not _is_number(value):
        raise ProtocolError(f"{what}: {str(value)[:40]!r} is not a number")
    x = float(value)
    if not math.isfinite(x):
        raise ProtocolError(f"{what}: {value!r} is NaN or infinite; send finite numbers")
    if abs(x) > limit:
        raise ProtocolError(f"{what}: {x:g} is outside [-{limit:g}, {limit:g}]")
    return x


def integer(value, what: str, lo: int, hi: int) -> int:
    """A JSON integer (an integral float too, as some clients write 1.0) -> int in [lo, hi]."""
    if isinstance(value, float) and math.isfinite(value) and value.is_integer() and abs(value) < 2**62:
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool):
        raise ProtocolError(f"{what}: {str(value)[:40]!r} is not an integer")
    if not lo <= value <= hi:
        raise ProtocolError(f"{what}: {value} is outside {lo}..{hi}")
    return value


def numbers(value, what: str, n: int, limit: float = COORD_LIMIT) -> np.ndarray:
    """A number or a flat JSON list of n numbers -> (n,) float64, each checked by `number`."""
    items = value if isinstance(value, list) else [value]
    if len(items) != n:
        raise ProtocolError(f"{what}: {len(items)} values for batch_size {n}; send one per environment")
    return np.array([number(x, what, limit) for x in items], dtype=np.float64)


def parse_goal(text: str | None, batch: int) -> np.ndarray:
    """The goal_data field -> (B, 2) float64; missing keys, wrong lengths and non-finite values are errors."""
    if text is None:
        raise ProtocolError('goal_data: missing; send the form field goal_data = {"goal_x": [...], "goal_y": [...]}')
    doc = load_json(text, "goal_data")
    if not isinstance(doc, dict) or "goal_x" not in doc or "goal_y" not in doc:
        raise ProtocolError('goal_data: not JSON {"goal_x": [B numbers], "goal_y": [B numbers]}')
    return np.stack([numbers(doc["goal_x"], "goal_data: goal_x", batch),
                     numbers(doc["goal_y"], "goal_data: goal_y", batch)], 1)


def parse_pose(text: str | None, batch: int) -> np.ndarray | None:
    """The pose_data field -> (B, 3) float64, None where it is not sent; malformed or out of range is an error."""
    if text is None:
        return None
    doc = load_json(text, "pose_data")
    if not isinstance(doc, dict) or any(k not in doc for k in ("x", "y", "yaw")):
        raise ProtocolError('pose_data: not JSON {"x": [B numbers], "y": [B numbers], "yaw": [B numbers]} '
                            "(each robot's odometry pose)")
    return np.stack([numbers(doc[k], f"pose_data: {k}", batch) for k in ("x", "y", "yaw")], 1)


def parse_seed(text: str | None) -> int | None:
    if text is None or text == "":
        return None
    if len(text) > 20 or not (text.isascii() and text.isdigit()):
        raise ProtocolError(f"seed: {text[:40]!r} is not an integer in [0, 2^63)")
    seed = int(text)
    if seed >= 2**63:
        raise ProtocolError(f"seed: {seed} is outside [0, 2^63)")
    return seed


def finite_json(doc) -> str:
    """The reply's JSON text; a NaN or infinity anywhere is a server fault (ValueError), never sent."""
    return json.dumps(doc, allow_nan=False)
