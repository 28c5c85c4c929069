"""An agent that plans through any server of NavDP's protocol: `navcmpo eval --policy http://HOST:PORT`.

It talks to the server as NavDP's benchmark client does (navcmpo.serve.protocol):
one environment (batch_size 1), the current RGB frame only (the server keeps
the history), the camera intrinsics of the eval robot, the goal in the robot
frame, and ours beside it: the robot's pose as odometry (pose_data, which NavDP's
servers ignore and ours read for policies trained with sim.odometry; with
`--odometry estimated` it is not sent, as NavDP's clients do not, and our
server estimates the motion from its own replies); the reply's
trajectory starts at the camera and is moved back to the base. `last_ms` is then
the whole round trip (encode, HTTP, plan, decode).

Options travel in the URL so that worker processes get them with the spec:
`?codec=lossless` sends PNG RGB and float32 depth instead of NavDP's JPEG and
16-bit PNG (so that records can match the in-process run exactly). A token
is read from the environment variable NAVCMPO_SERVE_TOKEN, never from the URL.
A server of ours answers GET /health with its config; the env then renders
at the served checkpoint's input size, and each step sends a seed derived
from (episode seed, step) as the in-process agent uses. Other servers
(NavDP's own) have no /health: the eval config's image size is used.
"""

from __future__ import annotations

import os
import time
from urllib.parse import parse_qs, urlsplit, urlunsplit

import numpy as np

from navcmpo.errors import NavcmpoError
from navcmpo.eval.agents import Agent, step_seed

# NavDP's /pixelgoal_step takes pixels inside the frame; the pixel-goal task's goal leaves it
PIXEL_OVER_HTTP = ("--task pixelgoal: {policy}: a planning server takes pixels inside the frame only, and this "
                   "task's goal leaves the frame; evaluate the served checkpoint's directory (--policy CKPT)")

NO_STOP = -1.0e9  # a stop threshold below any critic value: the server never turns in place


def is_http_spec(spec: str) -> bool:
    return spec.startswith(("http://", "https://"))


def parse_spec(spec: str) -> tuple[str, str]:
    """'http://host:port/?codec=lossless' -> (base URL, codec)."""
    from navcmpo.serve.protocol import CODECS

    parts = urlsplit(spec)
    if not parts.hostname:
        raise NavcmpoError(f"--policy {spec}: no host; write http://HOST:PORT")
    query = parse_qs(parts.query)
    unknown = sorted(set(query) - {"codec"})
    if unknown:
        raise NavcmpoError(f"--policy {spec}: unknown option {unknown[0]!r} in the URL; only ?codec={'|'.join(CODECS)}")
    codec = query.get("codec", ["navdp"])[-1]
    if codec not in CODECS:
        raise NavcmpoError(f"--policy {spec}: codec {codec!r}; valid: {', '.join(CODECS)}")
    return urlunsplit((parts.scheme, parts.netloc, parts.path.rstrip("/"), "", "")), codec


class HttpAgent(Agent):
    def __init__(self, spec: str, robot: str, image_hw: tuple[int, int], timeout: float = 60.0,
                 send_poses: bool = True) -> None:
        super().__init__()
        from navcmpo.sim.robots import get_robot

        self.base, self.codec = parse_spec(spec)
        self.name = spec
        self.robot = get_robot(robot)
        self.intrinsic = self.robot.intrinsics(*image_hw)
        self.timeout, self.send_poses = timeout, send_poses
        self.session = _session()
        self.health = self._health()
        self.method = (self.health or {}).get("method")
        self._started = False
        self.seed, self.step = None, 0

    # ---- HTTP ------------------------------------------------------------
    def _post(self, route: str, **kwargs) -> dict:
        import requests

        try:
            r = self.session.post(f"{self.base}/{route}", timeout=self.timeout, **kwargs)
        except requests.RequestException as exc:
            raise NavcmpoError(f"{self.base}/{route}: {type(exc).__name__}; is `navcmpo serve` (or another "
                               "NavDP-protocol server) running there?") from exc
        return _json_reply(r, f"{self.base}/{route}")

    def _health(self) -> dict | None:
        import requests

        try:
            r = self.session.get(f"{self.base}/health", timeout=self.timeout)
        except requests.RequestException as exc:
            raise NavcmpoError(f"{self.base}: cannot connect ({type(exc).__name__}); start the server first "
                               "(navcmpo serve --policy CKPT --port PORT)") from exc
        if r.status_code == 404:
            return None  # a NavDP server: no health endpoint
        return _json_reply(r, f"{self.base}/health")

    # ---- Agent -----------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        if not self._started:
            self._post("navigator_reset", json={"intrinsic": self.intrinsic.tolist(), "stop_threshold": NO_STOP,
                                                "batch_size": 1})
            self._started = True
        else:
            self._post("navigator_reset_env", json={"env_id": 0})
        self.seed, self.step = seed, 0

    def _plan(self, obs: dict, env) -> np.ndarray:
        from navcmpo.serve.protocol import step_request

        if obs.get("goal_pixel") is not None:  # eval refuses the task first; NaN goal_data would post nogoal_step
            raise NavcmpoError(PIXEL_OVER_HTTP.format(policy=self.base))
        seed = step_seed(self.seed, self.step)
        self.step += 1
        image = obs.get("goal_image")
        files, data = step_request(obs["rgb"][-1][None], obs["depth"][None], np.asarray(obs["goal"])[None],
                                   self.codec, seed=seed, now=time.time(),
                                   poses=np.asarray(env.pose)[None] if self.send_poses else None,
                                   goal_images=None if image is None else np.asarray(image)[None])
        # eval.task imagegoal and nogoal (no point goal): NavDP's image-goal and exploration routes
        route = "imagegoal_step" if image is not None else "pointgoal_step" if "goal_data" in data else "nogoal_step"
        doc = self._post(route, files=files, data=data)
        try:
            traj = np.asarray(doc["trajectory"], dtype=np.float64).reshape(-1, 24, 3)[0].copy()
        except (KeyError, ValueError, TypeError) as exc:
            raise NavcmpoError(f"{self.base}/{route}: the reply holds no (1, 24, 3) trajectory") from exc
        traj[:, 0] += self.robot.camera_forward  # the server's frame starts at the camera
        return traj


def _session():
    """A requests session with the token and a session name of its own: eval workers sharing one server (or a
    robot beside them) keep their histories apart; NavDP's servers ignore the header."""
    try:
        import requests
    except ImportError as exc:
        raise NavcmpoError("evaluating over HTTP needs requests: pip install -e '.[serve]'") from exc
    import secrets

    from navcmpo.serve.protocol import SESSION_HEADER

    s = requests.Session()
    s.headers[SESSION_HEADER] = f"eval-{secrets.token_hex(6)}"
    token = os.environ.get("NAVCMPO_SERVE_TOKEN")
    if token:
        s.headers["Authorization"] = f"Bearer {token}"
    return s


def _json_reply(r, where: str) -> dict:
    try:
        doc = r.json()
    except ValueError:
        doc = None
    if r.status_code != 200:
        reason = doc.get("error") if isinstance(doc, dict) else r.text[:200]
        raise NavcmpoError(f"{where}: HTTP {r.status_code}: {reason}")
    if not isinstance(doc, dict):
        raise NavcmpoError(f"{where}: the reply is not a JSON object")
    return doc


def load_http_agent(spec: str, cfg, plan: dict | None = None) -> tuple[HttpAgent, object | None]:
    """(agent, the served checkpoint's config from /health or None for a server without one)."""
    from navcmpo.config import config_from_dict

    given = [k for k, v in (plan or {}).items() if v is not None]
    if given:
        raise NavcmpoError(f"--{given[0].replace('_', '-')} is decided by the server for --policy {spec}; pass it to `navcmpo serve`")
    if cfg.eval.odometry == "none":
        raise NavcmpoError(f"--odometry none: a server is sent poses (true) or estimates them from its replies "
                           f"(estimated); for --policy {spec} choose one of those")
    probe = HttpAgent(spec, cfg.eval.robot, (cfg.sim.image_height, cfg.sim.image_width),
                      send_poses=cfg.eval.odometry == "true")
    if probe.health is None or "config" not in probe.health:
        return probe, None
    served = config_from_dict(probe.health["config"])
    camera = float(probe.health.get("camera_forward", probe.robot.camera_forward))
    if abs(camera - probe.robot.camera_forward) > 1e-9:
        raise NavcmpoError(f"{spec} returns trajectories from a camera {camera:.3f} m ahead of the base, the eval robot "
                           f"{probe.robot.name} has {probe.robot.camera_forward:.3f} m; restart the server with "
                           f"--camera-forward {probe.robot.camera_forward}")
    # intrinsics of the image size the env will render (the served checkpoint's)
    probe.intrinsic = probe.robot.intrinsics(served.sim.image_height, served.sim.image_width)
    return probe, served
