"""The planning service behind the HTTP endpoints: one policy, B client environments.

It does what NavDP's agent does for its server: keeps each environment's RGB
history (the client sends the current frame only) and, for a policy trained with
sim.odometry, its pose history (from the request's pose_data), resets it on
navigator_reset / navigator_reset_env, fits camera images to the policy's
input size, plans all environments in one batch and turns in place where the
best critic value is below the client's stop threshold.

Frames (README "Serving"): the goal arrives in the robot base frame (+x
forward, +y left, metres), as NavDP's benchmark sends it, which is ours. The
reply's trajectories are in the frame NavDP's clients apply them in: origin
at the camera, axes of the base; ours start at the base centre, so the
service subtracts the camera's offset ahead of the base (`camera_forward`,
by default that of the robot the checkpoint was trained on) from x.

Shapes: B environments, N history frames, H x W pixels, K candidates, W = 24 waypoints.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from navcmpo.serve.protocol import ProtocolError, finite_number
from navcmpo.sim.control import turn_side
from navcmpo.sim.history import FrameHistory, PoseHistory

MAX_BATCH = 256


def fit_image(img: np.ndarray, h: int, w: int, nearest: bool = False) -> np.ndarray:
    """(H0, W0[, 3]) -> (h, w[, 3]): scaled to fit with its aspect kept, centred, zero-padded (as NavDP's agent pads).

    Depth uses nearest neighbour so that no depth between an obstacle and the background is made up.
    """
    if img.shape[:2] == (h, w):
        return img
    from PIL import Image

    H0, W0 = img.shape[:2]
    s = min(h / H0, w / W0)
    nh, nw = max(1, round(H0 * s)), max(1, round(W0 * s))
    resample = Image.NEAREST if nearest else Image.BILINEAR
    small = np.asarray(Image.fromarray(img).resize((nw, nh), resample))
    out = np.zeros((h, w, *img.shape[2:]), dtype=img.dtype)
    top, left = (h - nh) // 2, (w - nw) // 2
    out[top:top + nh, left:left + nw] = small
    return out


def turn_in_place(traj: np.ndarray) -> np.ndarray:
    """NavDP's server answer when no candidate clears the client's stop threshold: x = 0, y = the sign of the
    mean lateral offset (W, 3). Kept as NavDP answers its clients; in-process planning has its own option,
    `NavPolicy.plan(fallback=...)`, which turns towards the goal's side."""
    out = traj.copy()
    out[:, 0] = 0.0
    out[:, 1] = np.sign(traj[:, 1].mean())
    return out


class PlanningService:
    """Thread-safe: requests are decoded outside, then planned one at a time under `lock`."""

    def __init__(self, policy, cfg, plan: dict | None = None, *, name: str = "navcmpo", ckpt_id: str | None = None,
                 camera_forward: float = 0.0):
        self.policy, self.cfg, self.name, self.ckpt_id = policy, cfg, name, ckpt_id
        self.plan_kwargs = {k: v for k, v in (plan or {}).items() if v is not None}
        self.camera_forward = float(camera_forward)
        s = cfg.sim
        self.input_hw = (s.image_height, s.image_width)
        self.lock = threading.Lock()
        self.batch_size: int | None = None
        self.stop_threshold: float | None = None
        self.intrinsic: np.ndarray | None = None
        self.histories: list[FrameHistory] = []
        self.odometry: list[PoseHistory] = []
        self.turns = np.zeros(0, np.int8)  # per env: turn_side of the last reply, for the plan's hold_turn
        self.steps_served = 0

    # ---- session ---------------------------------------------------------
    def reset(self, doc: dict) -> dict:
        """/navigator_reset {intrinsic 3x3, stop_threshold, batch_size} -> {"algo": name}."""
        if not isinstance(doc, dict):
            raise ProtocolError("navigator_reset: the body must be a JSON object with intrinsic, stop_threshold, batch_size")
        try:
            batch = int(doc.get("batch_size", 1))
        except (TypeError, ValueError) as exc:
            raise ProtocolError(f"batch_size: {doc.get('batch_size')!r} is not an integer") from exc
        if not 1 <= batch <= MAX_BATCH:
            raise ProtocolError(f"batch_size: {batch} is outside 1..{MAX_BATCH}")
        raw = doc.get("stop_threshold")
        threshold = -np.inf if raw is None else finite_number(raw, "stop_threshold")  # none sent: never turn in place
        intrinsic = None
        if doc.get("intrinsic") is not None:
            try:
                intrinsic = np.asarray(doc["intrinsic"], dtype=np.float64).reshape(3, 3)
            except (TypeError, ValueError) as exc:
                raise ProtocolError("intrinsic: expected a 3x3 list of numbers (the camera matrix K)") from exc
            if not np.isfinite(intrinsic).all():
                raise ProtocolError("intrinsic: not finite")
        n, stride = self.cfg.sim.rgb_history, self.cfg.sim.history_stride
        with self.lock:
            self.batch_size, self.stop_threshold, self.intrinsic = batch, threshold, intrinsic
            self.histories = [FrameHistory(n, stride) for _ in range(batch)]
            self.odometry = [PoseHistory(self.cfg.sim.odometry) for _ in range(batch)]
            self.turns = np.zeros(batch, np.int8)
        return {"algo": self.name}

    def reset_env(self, doc: dict) -> dict:
        """/navigator_reset_env {env_id}: clears that environment's history."""
        self.require_reset()
        try:
            i = int(doc["env_id"])
        except (TypeError, KeyError, ValueError) as exc:
            raise ProtocolError("navigator_reset_env: the body must be JSON {\"env_id\": integer}") from exc
        with self.lock:
            if not 0 <= i < len(self.histories):
                raise ProtocolError(f"env_id {i} is outside 0..{len(self.histories) - 1} (batch_size {len(self.histories)})")
            self.histories[i].clear()
            self.odometry[i].clear()
            self.turns[i] = 0
        return {"algo": self.name}

    def require_reset(self) -> int:
        if self.batch_size is None:
            raise ProtocolError("call /navigator_reset (intrinsic, stop_threshold, batch_size) before stepping", 409)
        return self.batch_size

    # ---- planning --------------------------------------------------------
    def step(self, rgb: np.ndarray, depth: np.ndarray, goals: np.ndarray, seed: int | None = None,
             batch: int | None = None, poses: np.ndarray | None = None) -> dict:
        """rgb (B, H, W, 3) uint8, depth (B, H, W) metres, goals (B, 2), poses (B, 3) the bases' odometry poses
        (required by a policy with sim.odometry, else unused) -> the reply document, plus timings_ms
        {fit (resizing), wait (for another request's planning), plan} that NavDP's clients ignore.

        `batch` is the batch size the request was decoded for: a reset in between is a conflict.
        """
        if self.cfg.sim.odometry and poses is None:
            raise ProtocolError(f"pose_data: missing; this policy reads the last {self.cfg.sim.odometry} odometry poses: "
                                'send the form field pose_data = {"x": [...], "y": [...], "yaw": [...]}')
        h, w = self.input_hw
        t_fit = time.perf_counter()
        rgb = np.stack([fit_image(f, h, w) for f in rgb])
        depth = np.stack([fit_image(f, h, w, nearest=True) for f in depth])
        t_wait = time.perf_counter()
        fit_ms = 1e3 * (t_wait - t_fit)
        with self.lock:
            wait_ms = 1e3 * (time.perf_counter() - t_wait)
            B = self.require_reset()
            if (batch is not None and batch != B) or rgb.shape[0] != B:
                raise ProtocolError(f"the request holds {rgb.shape[0]} environments but batch_size is now {B}", 409)
            history = np.stack([hist.push(frame) for hist, frame in zip(self.histories, rgb)])
            obs = {"rgb": history, "depth": depth, "goal": goals.astype(np.float32)}
            if self.cfg.sim.odometry:
                obs["odom"] = np.stack([odo.push(p) for odo, p in zip(self.odometry, poses)])
            t0 = time.perf_counter()
            result = self.policy.plan(obs, seed=seed, last_turn=self.turns, **self.plan_kwargs)
            plan_ms = 1e3 * (time.perf_counter() - t0)
            self.steps_served += 1
            best = result.trajectory.astype(np.float64)
            for i in range(B):
                if result.scores[i].max() < self.stop_threshold:
                    best[i] = turn_in_place(best[i])
            self.turns = turn_side(best)
        cands = result.candidates.astype(np.float64)
        best[..., 0] -= self.camera_forward
        cands[..., 0] -= self.camera_forward
        return {"trajectory": best.tolist(), "all_trajectory": cands.tolist(),
                "all_values": result.scores.astype(np.float64).tolist(), "timings_ms": {"fit": fit_ms, "wait": wait_ms, "plan": plan_ms}}

    # ---- description -----------------------------------------------------
    def health(self) -> dict:
        from navcmpo.methods import resolve_plan

        h, w = self.input_hw
        served = self.served_config()
        return {"status": "ok", "algo": self.name, "id": self.ckpt_id, "method": self.cfg.generator.method,
                "input": {"height": h, "width": w, "rgb_history": self.cfg.sim.rgb_history,
                          "history_stride": self.cfg.sim.history_stride, "odometry": self.cfg.sim.odometry},
                "plan": resolve_plan(self.cfg, **self.plan_kwargs), "camera_forward": self.camera_forward,
                "batch_size": self.batch_size, "steps_served": self.steps_served, "config": served.to_dict()}

    def served_config(self):
        """The checkpoint's config with the plan this server runs (steps, candidates, CGTR, eta) written in."""
        from navcmpo.methods import resolve_plan

        res = resolve_plan(self.cfg, **self.plan_kwargs)
        cfg = self.cfg.model_copy(deep=True)
        cfg.generator.steps = res["steps"]
        cfg.plan.candidates, cfg.plan.cgtr, cfg.plan.eta = res["candidates"], res["cgtr"], res["eta"]
        return cfg
