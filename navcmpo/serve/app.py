"""The HTTP server: NavDP's endpoints over a PlanningService (Flask, as NavDP's servers).

    POST /navigator_reset      JSON {intrinsic, stop_threshold, batch_size} -> {"algo"}
    POST /navigator_reset_env  JSON {env_id} -> {"algo"}
    POST /pointgoal_step       multipart image, depth, goal_data [, pose_data, seed] -> {trajectory, all_trajectory, all_values}
    POST /nogoal_step, /imagegoal_step, /pixelgoal_step  -> 501: this policy plans to point goals only
    GET  /health               checkpoint id, method, input size, plan settings, served config

Every error is a JSON reply {"error": one line} with a 4xx code for a bad
request (400 malformed, 401 token, 409 state, 413 too large) and the next
good request is served; an unexpected exception inside planning is a 500
with its one-line reason, never a dead server. With a token, every request
must carry `Authorization: Bearer TOKEN` (compared in constant time).
"""

from __future__ import annotations

import hmac
import json
import threading
import time

from navcmpo.errors import NavcmpoError
from navcmpo.serve.protocol import ProtocolError, decode_depth, decode_rgb, parse_goal, parse_pose, parse_seed

TOKEN_ENV = "NAVCMPO_SERVE_TOKEN"
UNSUPPORTED = {"nogoal_step": "no-goal exploration", "imagegoal_step": "image goals", "pixelgoal_step": "pixel goals"}


def _flask():
    try:
        import flask
    except ImportError as exc:
        raise NavcmpoError("serving needs Flask: pip install -e '.[serve]'") from exc
    return flask


def create_app(service, token: str | None = None, max_bytes: int = 32 * 2**20):
    """The Flask app of `service`; requests over `max_bytes` get 413 before they are read."""
    flask = _flask()
    from werkzeug.exceptions import HTTPException

    app = flask.Flask("navcmpo.serve")
    app.config["MAX_CONTENT_LENGTH"] = int(max_bytes)
    app.config["MAX_FORM_MEMORY_SIZE"] = int(max_bytes)

    def reply(doc: dict, status: int = 200):
        return app.response_class(json.dumps(doc), status=status, mimetype="application/json")

    def error(message: str, status: int):
        return reply({"error": message.splitlines()[0][:500] if message else "error"}, status)

    @app.before_request
    def check_token():
        if token is None:
            return None
        given = flask.request.headers.get("Authorization", "")
        expected = f"Bearer {token}"
        if not hmac.compare_digest(given.encode(), expected.encode()):
            return error("missing or wrong token: send the header Authorization: Bearer TOKEN", 401)
        return None

    @app.errorhandler(ProtocolError)
    def protocol_error(exc: ProtocolError):
        return error(str(exc), exc.status)

    @app.errorhandler(HTTPException)
    def http_error(exc: HTTPException):
        text = {413: f"request body over the limit of {max_bytes} bytes; send smaller images or restart with a larger --max-mb"}
        return error(text.get(exc.code, exc.description or exc.name), exc.code or 400)

    @app.errorhandler(Exception)
    def unexpected(exc: Exception):
        return error(f"internal error: {type(exc).__name__}: {exc}", 500)

    def json_body() -> dict:
        doc = flask.request.get_json(silent=True)
        if not isinstance(doc, dict):
            raise ProtocolError(f"{flask.request.path}: the body must be a JSON object (Content-Type: application/json)")
        return doc

    @app.post("/navigator_reset")
    def navigator_reset():
        return reply(service.reset(json_body()))

    @app.post("/navigator_reset_env")
    def navigator_reset_env():
        return reply(service.reset_env(json_body()))

    @app.post("/pointgoal_step")
    def pointgoal_step():
        t0 = time.perf_counter()
        req = flask.request
        batch = service.require_reset()
        for part in ("image", "depth"):
            if part not in req.files:
                raise ProtocolError(f"{part}: missing; send multipart files image (RGB) and depth")
        rgb = decode_rgb(req.files["image"].read(), batch)
        depth = decode_depth(req.files["depth"].read(), batch)
        if rgb.shape[:3] != depth.shape[:3]:
            raise ProtocolError(f"image {rgb.shape[1]}x{rgb.shape[2]} and depth {depth.shape[1]}x{depth.shape[2]} "
                                "frames differ in size; send registered RGB and depth of one camera")
        goals = parse_goal(req.form.get("goal_data"), batch)
        poses = parse_pose(req.form.get("pose_data"), batch)
        seed = parse_seed(req.form.get("seed"))
        decode_ms = 1e3 * (time.perf_counter() - t0)
        doc = service.step(rgb, depth, goals, seed=seed, batch=batch, poses=poses)
        doc["timings_ms"]["decode"] = decode_ms
        return reply(doc)

    for route, what in UNSUPPORTED.items():
        def unsupported(route=route, what=what):
            return error(f"/{route} is not supported by this policy: it plans to point goals ({what} are not "
                         "an input of NavCMPO); use /pointgoal_step", 501)

        app.add_url_rule(f"/{route}", route, unsupported, methods=["POST"])

    @app.get("/health")
    def health():
        return reply(service.health())

    return app


def _handler():
    from werkzeug.serving import WSGIRequestHandler

    class ErrorsOnly(WSGIRequestHandler):
        """Logs the requests that failed (one line each on stderr), not the 10 Hz stream of good ones."""

        def log_request(self, code="-", size="-"):
            if str(code).isdigit() and int(code) >= 400:
                super().log_request(code, size)

    return ErrorsOnly


class BackgroundServer:
    """A threaded WSGI server on (host, port) in a daemon thread; port 0 picks a free one (`.port`)."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0):
        from werkzeug.serving import make_server

        self.server = make_server(host, port, app, threaded=True, request_handler=_handler())
        self.host, self.port = host, self.server.server_port
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def start(self) -> "BackgroundServer":
        self.thread.start()
        return self

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5)

    def __enter__(self) -> "BackgroundServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
