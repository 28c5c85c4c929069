"""The planning service behind the HTTP endpoints: one policy, client sessions of B environments each.

It does what NavDP's agent does for its server: keeps each environment's RGB
history (the client sends the current frame only) and, for a policy trained with
sim.odometry, its pose history, resets it on navigator_reset /
navigator_reset_env, fits camera images to the policy's input size, plans all
environments of a request in one batch and turns in place where the best
critic value is below the client's stop threshold.

Sessions: a client may name its session (README "Serving"); NavDP's clients,
which do not, share the default session "" as they share NavDP's server. A
session's reset and histories touch that session only. Named sessions idle
for `session_idle_s` are dropped, at most `max_sessions` are held and their
environments total at most `max_envs`, so memory stays bounded.

Odometry: a client that sends no pose_data gets poses estimated from the
plans this server returned to it (sim.history.PlanOdometry: the robot's
tracker followed in free space for one planning interval); a client that
sends poses gets them used as they are. A policy trained with sim.memory
reads the local grid of each environment's depth frames placed with those
poses (navcmpo.sim.memory), back-projected with the camera matrix the client's
reset sent (else the serving robot's).

Frames (README "Serving"): the goal arrives in the robot base frame (+x
forward, +y left, metres), as NavDP's benchmark sends it, which is ours. The
reply's trajectories are in the frame NavDP's clients apply them in: origin
at the camera, axes of the base; ours start at the base centre, so the
service subtracts the camera's offset ahead of the base (`camera_forward`,
by default that of the robot the checkpoint was trained on) from x.

Shapes: B environments, N history frames, H x W pixels, K candidates, W = 24 waypoints.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from navcmpo.methods import PLAN_SETTINGS
from navcmpo.serve.protocol import ProtocolError, integer, number
from navcmpo.sim.control import turn_side
from navcmpo.sim.history import FrameHistory, PlanOdometry
from navcmpo.sim.memory import DepthCamera, DepthMemory, pixel_rays

MAX_BATCH = 256
MAX_ENVS = 256  # environments of all sessions together
MAX_SESSIONS = 16
PIXEL_WINDOW = 2  # a pixel goal's depth: the median valid reading within this many pixels
SESSION_IDLE_S = 600.0
DEFAULT_SESSION = ""
SESSION_NAME = re.compile(r"[A-Za-z0-9._-]{1,64}")


def fit_image(img: np.ndarray, h: int, w: int, nearest: bool = False) -> np.ndarray:
    """(H0, W0[, 3]) -> (h, w[, 3]): scaled to fit with its aspect kept, centred, zero-padded (as NavDP's agent pads).

    Depth uses nearest neighbour so that no depth between an obstacle and the background is made up.
    """
    if img.shape[:2] == (h, w):
        return img
    from PIL import Image

    s, nh, nw, top, left = fit_geometry(img.shape[:2], h, w)
    resample = Image.NEAREST if nearest else Image.BILINEAR
    small = np.asarray(Image.fromarray(img).resize((nw, nh), resample))
    out = np.zeros((h, w, *img.shape[2:]), dtype=img.dtype)
    out[top:top + nh, left:left + nw] = small
    return out


def fit_geometry(sent_hw: tuple[int, int], h: int, w: int) -> tuple[float, int, int, int, int]:
    """How fit_image places an (H0, W0) image in (h, w): (scale, scaled height, scaled width, top, left)."""
    H0, W0 = sent_hw
    s = min(h / H0, w / W0)
    nh, nw = max(1, round(H0 * s)), max(1, round(W0 * s))
    return s, nh, nw, (h - nh) // 2, (w - nw) // 2


def check_pixels(pixels: np.ndarray, h: int, w: int) -> None:
    """A 400 where a pixel goal (B, 2) (u column, v row) lies outside its h x w frame."""
    for i, (u, v) in enumerate(np.asarray(pixels, dtype=np.float64)):
        if not (0 <= u < w and 0 <= v < h):
            raise ProtocolError(f"goal_data: pixel ({u:g}, {v:g}) of environment {i} lies outside its {w} x {h} "
                                "image; send goal_x in [0, width) and goal_y in [0, height)")


def turn_in_place(traj: np.ndarray) -> np.ndarray:
    """NavDP's server answer when no candidate clears the client's stop threshold: x = 0, y = the sign of the
    mean lateral offset (W, 3). Kept as NavDP answers its clients; in-process planning has its own option,
    `NavPolicy.plan(fallback=...)`, which turns towards the goal's side."""
    out = traj.copy()
    out[:, 0] = 0.0
    out[:, 1] = np.sign(traj[:, 1].mean())
    return out


def session_name(value) -> str:
    """A client's session name (header or field) -> the name; None or "" = the default session."""
    if value is None or value == "":
        return DEFAULT_SESSION
    if not isinstance(value, str) or not SESSION_NAME.fullmatch(value):
        raise ProtocolError(f"session: {str(value)[:70]!r} is not 1-64 characters of A-Z a-z 0-9 . _ -")
    return value


@dataclass
class Session:
    """One client's environments: their histories, stop threshold, last turns."""

    batch: int
    stop_threshold: float
    intrinsic: np.ndarray | None
    histories: list[FrameHistory]
    odometry: list[PlanOdometry]  # empty for a policy without sim.odometry or sim.memory
    turns: np.ndarray  # per env: turn_side of the last reply, for the plan's hold_turn
    generation: int  # a step decoded for an earlier reset of this session is a conflict
    used: float = field(default_factory=time.monotonic)
    estimated_steps: int = 0  # steps planned on estimated odometry (the client sent no pose_data)
    memories: list[DepthMemory] = field(default_factory=list)  # the local grids, for a policy with sim.memory


class PlanningService:
    """Thread-safe: requests are decoded outside, then planned one at a time under `lock`."""

    def __init__(self, policy, cfg, plan: dict | None = None, *, name: str = "navcmpo", ckpt_id: str | None = None,
                 camera_forward: float = 0.0, robot=None, max_sessions: int = MAX_SESSIONS,
                 session_idle_s: float = SESSION_IDLE_S, max_envs: int = MAX_ENVS):
        from navcmpo.methods import resolve_plan
        from navcmpo.sim.robots import get_robot

        self.policy, self.cfg, self.name, self.ckpt_id = policy, cfg, name, ckpt_id
        self.plan_kwargs = {k: v for k, v in (plan or {}).items() if v is not None}
        self.plan = resolve_plan(cfg, **self.plan_kwargs)  # refuses out-of-range settings before serving
        self.camera_forward = float(camera_forward)
        self.robot = robot or get_robot(cfg.data.robot)  # kinematics of the motion estimate
        self.max_sessions, self.session_idle_s, self.max_envs = int(max_sessions), float(session_idle_s), int(max_envs)
        s = cfg.sim
        self.input_hw = (s.image_height, s.image_width)
        self.lock = threading.Lock()
        self.sessions: dict[str, Session] = {}
        self.steps_served = 0
        self._generation = 0
        # PyTorch's planner encodes goal images and pixel goals where trained for them; an ONNX export's graphs
        # take point goals and none (a pixel goal is then back-projected with its depth: pixel_goals)
        self.plans_images = getattr(policy, "image_goal_enc", None) is not None
        self.plans_pixels = getattr(policy, "pixel_goal_enc", None) is not None

    # ---- sessions --------------------------------------------------------
    def _expire(self, now: float) -> None:
        """Drops named sessions idle for session_idle_s (the default session is NavDP's one state: it stays)."""
        for key in [k for k, s in self.sessions.items() if k != DEFAULT_SESSION and now - s.used > self.session_idle_s]:
            del self.sessions[key]

    def _get(self, session: str) -> Session:
        self._expire(time.monotonic())
        s = self.sessions.get(session)
        if s is None:
            which = "" if session == DEFAULT_SESSION else f" of session {session!r} (sessions idle for " \
                f"{self.session_idle_s:g} s are dropped)"
            raise ProtocolError(f"call /navigator_reset (intrinsic, stop_threshold, batch_size){which} before stepping", 409)
        return s

    def reset(self, doc: dict, session: str = DEFAULT_SESSION) -> dict:
        """/navigator_reset {intrinsic 3x3, stop_threshold, batch_size} -> {"algo": name}: (re)starts `session`."""
        if not isinstance(doc, dict):
            raise ProtocolError("navigator_reset: the body must be a JSON object with intrinsic, stop_threshold, batch_size")
        batch = integer(doc.get("batch_size", 1), "batch_size", 1, MAX_BATCH)
        raw = doc.get("stop_threshold")
        # none sent: never turn in place; NavDP's clients send -0.5 or -3.0, ours -1e9 for "never"
        threshold = -np.inf if raw is None else number(raw, "stop_threshold", np.inf)
        intrinsic = None
        if doc.get("intrinsic") is not None:
            rows = doc["intrinsic"]
            if not (isinstance(rows, list) and len(rows) == 3 and all(isinstance(r, list) and len(r) == 3 for r in rows)):
                raise ProtocolError("intrinsic: expected a 3x3 list of numbers (the camera matrix K)")
            intrinsic = np.array([[number(x, "intrinsic") for x in r] for r in rows])
        n, stride, sim = self.cfg.sim.rgb_history, self.cfg.sim.history_stride, self.cfg.sim
        with self.lock:
            now = time.monotonic()
            self._expire(now)
            others = {k: s for k, s in self.sessions.items() if k != session}
            if len(others) >= self.max_sessions:
                raise ProtocolError(f"the server holds its limit of {self.max_sessions} sessions; retry later or "
                                    "reuse a session name", 429)
            envs = sum(s.batch for s in others.values())
            if envs + batch > self.max_envs:
                raise ProtocolError(f"batch_size {batch}: the other sessions hold {envs} of the server's "
                                    f"{self.max_envs} environments", 429)
            self._generation += 1
            self.sessions[session] = Session(
                batch, threshold, intrinsic, [FrameHistory(n, stride) for _ in range(batch)],
                [PlanOdometry(max(sim.odometry, 1), self.robot, sim) for _ in range(batch)]
                if sim.odometry or sim.memory else [],
                np.zeros(batch, np.int8), self._generation, now,
                memories=[DepthMemory(sim, None) for _ in range(batch)] if sim.memory else [])
        return {"algo": self.name}

    def reset_env(self, doc: dict, session: str = DEFAULT_SESSION) -> dict:
        """/navigator_reset_env {env_id}: clears that environment's histories in `session`."""
        if not isinstance(doc, dict) or "env_id" not in doc:
            raise ProtocolError("navigator_reset_env: the body must be JSON {\"env_id\": integer}")
        with self.lock:
            s = self._get(session)
            i = integer(doc["env_id"], "env_id", 0, s.batch - 1)
            s.histories[i].clear()
            if s.odometry:
                s.odometry[i].clear()
            if s.memories:
                s.memories[i].clear()
            s.turns[i] = 0
            s.used = time.monotonic()
        return {"algo": self.name}

    def require_reset(self, session: str = DEFAULT_SESSION) -> tuple[int, int]:
        """(batch size, generation) of `session`, for decoding a step request before planning it."""
        with self.lock:
            s = self._get(session)
            return s.batch, s.generation

    def grid_camera(self, intrinsic: np.ndarray | None, sent_hw: tuple[int, int]) -> DepthCamera:
        """The camera that back-projects the fitted depth into the local grid: the client's K from its reset
        (for the images it sends, moved as fit_image scales and pads them), else the serving robot's; the
        robot's camera mount, `camera_forward` ahead of the base, either way."""
        h, w = self.input_hw
        if intrinsic is None:
            return DepthCamera.of(self.robot, h, w, camera_forward=self.camera_forward)
        scale, _, _, top, left = fit_geometry(sent_hw, h, w)
        K = np.array(intrinsic, dtype=np.float64)
        K[:2] *= scale
        K[0, 2] += left
        K[1, 2] += top
        return DepthCamera.of(self.robot, h, w, K, camera_forward=self.camera_forward)

    def pixel_goals(self, depth: np.ndarray, pixels: np.ndarray, session: str = DEFAULT_SESSION) -> np.ndarray:
        """/pixelgoal_step's goals: pixels (B, 2) (u column, v row) of the sent depth frames (B, H, W) metres ->
        (B, 2) base-frame point goals, each the median valid depth within PIXEL_WINDOW px of its pixel
        back-projected with the client's camera matrix from its reset (else the serving robot's camera for
        frames of that size), the camera `camera_forward` ahead of the base."""
        b, h, w = depth.shape
        check_pixels(pixels, h, w)
        with self.lock:
            intrinsic = self._get(session).intrinsic
        camera = DepthCamera.of(self.robot, h, w, intrinsic, camera_forward=self.camera_forward)
        lo, hi = self.cfg.sim.depth_min, self.cfg.sim.depth_max
        goals = np.zeros((b, 2))
        for i, (u, v) in enumerate(pixels):
            r, c = int(v), int(u)
            patch = depth[i, max(r - PIXEL_WINDOW, 0):r + PIXEL_WINDOW + 1, max(c - PIXEL_WINDOW, 0):c + PIXEL_WINDOW + 1]
            valid = patch[(patch >= lo) & (patch <= hi)]
            if valid.size == 0:
                raise ProtocolError(f"goal_data: no depth reading in [{lo:g}, {hi:g}] m within {PIXEL_WINDOW} px of "
                                    f"pixel ({u:g}, {v:g}) of environment {i}; aim the goal at a surface the depth "
                                    "camera sees", 422)
            point = float(np.median(valid)) * pixel_rays(camera, u, v)[0] + camera.base_to_camera[:3, 3]
            goals[i] = point[:2]
        return goals

    # ---- planning --------------------------------------------------------
    def step(self, rgb: np.ndarray, depth: np.ndarray, goals: np.ndarray, seed: int | None = None,
             poses: np.ndarray | None = None, session: str = DEFAULT_SESSION,
             generation: int | None = None, goal_images: np.ndarray | None = None,
             goal_pixels: np.ndarray | None = None) -> dict:
        """rgb (B, H, W, 3) uint8, depth (B, H, W) metres, goals (B, 2), poses (B, 3) the bases' odometry poses
        (None: estimated from this session's replies; unused without sim.odometry or sim.memory), goal_images
        (B, H', W', 3) uint8 for image goals (goals NaN; fitted to the input size as the frames are),
        goal_pixels (B, 2) pixels (u, v) of the sent frames for a policy trained for pixel goals (goals NaN;
        moved as the frames are fitted) -> the reply document,
        plus timings_ms {fit (resizing), wait (for another request's planning), plan} that NavDP's clients ignore.

        `generation` is that of the reset the request was decoded for: a reset in between is a conflict.
        """
        h, w = self.input_hw
        sent_hw = depth.shape[1:3]
        t_fit = time.perf_counter()
        rgb = np.stack([fit_image(f, h, w) for f in rgb])
        depth = np.stack([fit_image(f, h, w, nearest=True) for f in depth])
        if goal_images is not None:
            goal_images = np.stack([fit_image(f, h, w) for f in goal_images])
        if goal_pixels is not None:  # the pixel's centre (it covers [u, u + 1)) moved as fit_image moves the frame
            check_pixels(goal_pixels, *sent_hw)
            scale, _, _, top, left = fit_geometry(sent_hw, h, w)
            centre = np.floor(np.asarray(goal_pixels, np.float64)) + 0.5  # as pixel_goals reads int(u), int(v)
            goal_pixels = (centre * scale + [left, top]).astype(np.float32)
        t_wait = time.perf_counter()
        fit_ms = 1e3 * (t_wait - t_fit)
        with self.lock:
            wait_ms = 1e3 * (time.perf_counter() - t_wait)
            s = self._get(session)
            B = s.batch
            if (generation is not None and generation != s.generation) or rgb.shape[0] != B:
                raise ProtocolError(f"the request holds {rgb.shape[0]} environments but the session was reset "
                                    f"(batch_size {B}) while it was decoded", 409)
            history = np.stack([hist.push(frame) for hist, frame in zip(s.histories, rgb)])
            obs = {"rgb": history, "depth": depth, "goal": goals.astype(np.float32)}
            if goal_images is not None:
                obs["goal_image"] = goal_images
            if goal_pixels is not None:
                obs["goal_pixel"] = goal_pixels
            if s.odometry:
                given = [None] * B if poses is None else poses
                odom = np.stack([odo.observe(p) for odo, p in zip(s.odometry, given)])
                if self.cfg.sim.odometry:
                    obs["odom"] = odom
                s.estimated_steps += poses is None
            if s.memories:
                camera = self.grid_camera(s.intrinsic, sent_hw)
                for mem in s.memories:
                    mem.camera = camera
                obs["grid"] = np.stack([mem.push(d, odo.pose) for mem, d, odo in zip(s.memories, depth, s.odometry)])
            t0 = time.perf_counter()
            result = self.policy.plan(obs, seed=seed, last_turn=s.turns, radius=self.robot.radius, **self.plan_kwargs)
            plan_ms = 1e3 * (time.perf_counter() - t0)
            best = result.trajectory.astype(np.float64)
            for i in range(B):
                if result.scores[i].max() < s.stop_threshold:
                    best[i] = turn_in_place(best[i])
            cands, scores = result.candidates.astype(np.float64), result.scores.astype(np.float64)
            if not (np.isfinite(best).all() and np.isfinite(cands).all() and np.isfinite(scores).all()):
                raise FloatingPointError("the plan holds NaN or infinite values")  # a server fault: logged, 500
            s.turns = turn_side(best)
            for odo, traj in zip(s.odometry, best):
                odo.executed(traj)
            s.used = time.monotonic()
            self.steps_served += 1
        best[..., 0] -= self.camera_forward
        cands[..., 0] -= self.camera_forward
        return {"trajectory": best.tolist(), "all_trajectory": cands.tolist(), "all_values": scores.tolist(),
                "timings_ms": {"fit": fit_ms, "wait": wait_ms, "plan": plan_ms}}

    # ---- description -----------------------------------------------------
    def health(self) -> dict:
        h, w = self.input_hw
        with self.lock:
            self._expire(time.monotonic())
            default = self.sessions.get(DEFAULT_SESSION)
            sessions, envs = len(self.sessions), sum(s.batch for s in self.sessions.values())
        return {"status": "ok", "algo": self.name, "id": self.ckpt_id, "method": self.cfg.generator.method,
                "input": {"height": h, "width": w, "rgb_history": self.cfg.sim.rgb_history,
                          "history_stride": self.cfg.sim.history_stride, "odometry": self.cfg.sim.odometry,
                          "memory": self.cfg.sim.memory},
                "plan": self.plan, "camera_forward": self.camera_forward, "robot": self.robot.name,
                "goal_kinds": list(self.cfg.model.goal_kinds), "plans_images": self.plans_images,
                "pixel_goals": "network" if self.plans_pixels else "depth",
                "batch_size": default.batch if default else None, "steps_served": self.steps_served,
                "sessions": {"open": sessions, "environments": envs, "max_sessions": self.max_sessions,
                             "max_environments": self.max_envs, "idle_s": self.session_idle_s},
                "config": self.served_config().to_dict()}

    def served_config(self):
        """The checkpoint's config with the plan this server runs written in (what an evaluation over HTTP
        records as its settings)."""
        res = self.plan
        cfg = self.cfg.model_copy(deep=True)
        cfg.generator.steps = res["steps"]
        for key in PLAN_SETTINGS:
            if key != "steps":  # the generator's, above; every other plan setting is cfg.plan's
                setattr(cfg.plan, key, res[key])
        return cfg
