"""The HTTP server: NavDP's endpoints over a PlanningService (a Flask app, as NavDP's servers, run by waitress).

    POST /navigator_reset      JSON {intrinsic, stop_threshold, batch_size} -> {"algo"}
    POST /navigator_reset_env  JSON {env_id} -> {"algo"}
    POST /pointgoal_step       multipart image, depth, goal_data [, pose_data, seed, session]
                               -> {trajectory, all_trajectory, all_values}
    POST /nogoal_step          multipart image, depth [, pose_data, seed, session] -> the same reply; a
                               checkpoint not trained without goals (model.goal_kinds) answers 422
    POST /pixelgoal_step       multipart as /pointgoal_step, goal_data = pixels {goal_x: [u], goal_y: [v]} of the
                               frames: a checkpoint trained for pixel goals reads them (model.goal_kinds has
                               pixel); else each is back-projected with its depth to a point goal (PlanningService)
    POST /imagegoal_step       multipart as /nogoal_step plus file goal (the B goal images stacked as image is):
                               the same reply; a checkpoint not trained for image goals answers 422
    POST /navdp_step_ip_mixgoal -> 501: a point and an image goal at once are not an input of navcmpo's policies
    GET  /health               checkpoint id, method, input size, plan settings, sessions, served config

Every error is a JSON reply {"error": one line}: a 4xx for a request at fault
(400 malformed, 401 token, 403 Host or Origin, 404/405 route, 409 state, 413
too large, 422 a task the checkpoint is not trained for, 429 too many sessions, 431
headers too large) after which the next
good request is served; a 500 only for a fault of the server, whose traceback
goes to the server's log, never to the client. With a token, every request
must carry `Authorization: Bearer TOKEN` (compared in constant time). The
Host header must name the bound address (or an allowed host) and a request
from a web page (an Origin header) is refused unless its origin is allowed:
a page in the user's browser can neither post steps nor read /health of a
loopback server. A session is named by the header X-Navcmpo-Session or the
field `session` (navcmpo.serve.service).

BackgroundServer runs the app in waitress: `workers` threads plan and decode,
idle and half-open connections hold no thread and are dropped after
`timeout` seconds, at most `connection_limit` are open, a body over the limit
is refused from its Content-Length before it is read, and a refused request
(401/403/413/429) closes its connection.
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
import time

import numpy as np

from navcmpo.errors import NavcmpoError
from navcmpo.serve.protocol import (
    MAX_JSON_CHARS,
    MAX_PIXELS,
    SESSION_HEADER,
    ProtocolError,
    decode_frames,
    decode_rgb,
    finite_json,
    load_json,
    parse_goal,
    parse_pose,
    parse_seed,
)
from navcmpo.serve.service import session_name

TOKEN_ENV = "NAVCMPO_SERVE_TOKEN"
UNSUPPORTED = {"navdp_step_ip_mixgoal": "a point and an image goal together"}
# a step route's goal kind: what a 422 calls it, and the training that gives it
GOAL_KIND_NAMES = {"none": "planning without a goal", "image": "image goals"}
GOAL_KIND_FIX = {"none": "[point, none]", "image": "[point, none, image]"}
MAX_BYTES = 32 * 2**20
MAX_HEADER_BYTES = 16 * 1024  # a half-open request's headers buffered per connection at most
INBUF_BYTES = 64 * 1024  # a body beyond this is spooled to a temporary file, not held in memory
WORKERS, CONNECTION_LIMIT, TIMEOUT_S = 4, 1000, 30
CLOSE_KEY = "navcmpo.close"  # set in the WSGI environ: waitress closes the connection after the reply
REFUSED = (401, 403, 413, 429)
log = logging.getLogger("navcmpo.serve")


def _flask():
    try:
        import flask
    except ImportError as exc:
        raise NavcmpoError("serving needs Flask and waitress: pip install -e '.[serve]'") from exc
    return flask


def body_limit(max_bytes: int) -> str:
    return f"request body over the limit of {max_bytes} bytes; send smaller images or restart with a larger --max-mb"


def split_host(value: str) -> tuple[str, int | None] | None:
    """A Host header -> (lower-case name, port or None); None where it is malformed."""
    value = value.strip().lower()
    if value.startswith("["):  # [v6]:port
        end = value.find("]")
        if end < 0:
            return None
        name, rest = value[1:end], value[end + 1:]
        if rest and not rest.startswith(":"):
            return None
        port = rest[1:] or None
    else:
        name, _, port = value.partition(":")
        port = port or None
    if port is not None and not (port.isascii() and port.isdigit() and len(port) <= 5):
        return None
    return (name, None if port is None else int(port)) if name else None


class HostRules:
    """Which Host headers and Origins a server answers (DNS rebinding, pages in a browser)."""

    WILDCARD = ("0.0.0.0", "::", "")

    def __init__(self, allowed_hosts=(), allowed_origins=()):
        self.extra = {h.strip().lower() for h in allowed_hosts if h.strip()}
        self.origins = {o.strip().rstrip("/").lower() for o in allowed_origins if o.strip()}
        self.names: set[str] | None = None  # None: any (not bound yet, or bound to every address)
        self.port: int | None = None

    def bind(self, host: str, port: int) -> None:
        from navcmpo.serve import is_loopback

        self.port = int(port)
        if host in self.WILDCARD:
            self.names = set() if self.extra else None  # a wildcard bind: every Host, unless --allowed-host narrows it
        elif is_loopback(host):
            self.names = {"localhost", "127.0.0.1", "::1", host.lower()}
        else:
            self.names = {host.lower()}

    def host_ok(self, header: str | None) -> bool:
        if self.names is None:
            return True
        parts = split_host(header or "")
        if parts is None:
            return False
        name, port = parts
        return (port is None or port == self.port) and (name in self.names or name in self.extra)

    def origin_ok(self, origin: str | None) -> bool:
        return origin is None or origin.rstrip("/").lower() in self.origins


def create_app(service, token: str | None = None, max_bytes: int = MAX_BYTES, *, max_pixels: int = MAX_PIXELS,
               allowed_hosts=(), allowed_origins=()):
    """The Flask app of `service`; requests over `max_bytes` get 413 before they are read."""
    flask = _flask()
    from werkzeug.exceptions import HTTPException

    app = flask.Flask("navcmpo.serve")
    app.config["MAX_CONTENT_LENGTH"] = int(max_bytes)
    app.config["MAX_FORM_MEMORY_SIZE"] = 4 * MAX_JSON_CHARS  # the form fields of a step (files are apart)
    app.config["MAX_FORM_PARTS"] = 16
    rules = HostRules(allowed_hosts, allowed_origins)
    app.extensions["navcmpo.hosts"] = rules  # BackgroundServer binds it to the address it listens on

    def reply(text: str, status: int = 200):
        if status in REFUSED:
            flask.request.environ[CLOSE_KEY] = True
        return app.response_class(text, status=status, mimetype="application/json")

    def error(message: str, status: int):
        line = message.splitlines()[0][:500] if message else "error"
        return reply(json.dumps({"error": line}), status)

    @app.before_request
    def check_request():
        req = flask.request
        if not rules.host_ok(req.headers.get("Host")):
            return error(f"Host {str(req.headers.get('Host'))[:80]!r} is not this server's address; connect to the "
                         "address it listens on (or restart it with --allowed-host NAME)", 403)
        if not rules.origin_ok(req.headers.get("Origin")):
            return error(f"requests from web pages are refused (Origin {req.headers.get('Origin')[:80]!r}); "
                         "restart the server with --allowed-origin to allow one", 403)
        if token is not None:
            given = req.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Bearer {token}".encode()):
                return error("missing or wrong token: send the header Authorization: Bearer TOKEN", 401)
        return None

    @app.after_request
    def log_failures(response):
        if response.status_code >= 400:  # one line per failed request; the stream of good ones is not logged
            req = flask.request
            log.warning("%s %s %s -> %d", req.remote_addr, req.method, req.path[:100], response.status_code)
        return response

    @app.errorhandler(ProtocolError)
    def protocol_error(exc: ProtocolError):
        return error(str(exc), exc.status)

    @app.errorhandler(HTTPException)
    def http_error(exc: HTTPException):
        req = flask.request
        if exc.code == 413 and (req.content_length or 0) > max_bytes:
            return error(body_limit(max_bytes), 413)
        return error(exc.description or exc.name, exc.code or 400)

    @app.errorhandler(Exception)
    def unexpected(exc: Exception):
        log.error("internal error in %s %s", flask.request.method, flask.request.path[:100], exc_info=exc)
        return error(f"internal error ({type(exc).__name__}); the server logged its traceback", 500)

    def json_body() -> dict:
        req = flask.request
        if (req.content_length or 0) > MAX_JSON_CHARS:
            raise ProtocolError(f"{req.path}: a JSON body of {req.content_length} bytes, over the limit of "
                                f"{MAX_JSON_CHARS}", 413)
        doc = load_json(req.get_data(cache=False), req.path.lstrip("/"))
        if not isinstance(doc, dict):
            raise ProtocolError(f"{req.path}: the body must be a JSON object (Content-Type: application/json)")
        return doc

    def session_of(field) -> str:
        return session_name(flask.request.headers.get(SESSION_HEADER) or field)

    @app.post("/navigator_reset")
    def navigator_reset():
        doc = json_body()
        return reply(json.dumps(service.reset(doc, session_of(doc.get("session")))))

    @app.post("/navigator_reset_env")
    def navigator_reset_env():
        doc = json_body()
        return reply(json.dumps(service.reset_env(doc, session_of(doc.get("session")))))

    def step(goal: bool, pixels: bool = False, image: bool = False):
        t0 = time.perf_counter()
        req = flask.request
        kind = "point" if goal else "image" if image else "none"
        if kind not in service.cfg.model.goal_kinds:
            raise ProtocolError(f"{req.path}: this checkpoint is not trained for {GOAL_KIND_NAMES[kind]} "
                                f"(model.goal_kinds {service.cfg.model.goal_kinds}); serve one trained with "
                                f"--set 'model.goal_kinds={GOAL_KIND_FIX[kind]}', or use /pointgoal_step", 422)
        if image and not service.plans_images:
            raise ProtocolError("/imagegoal_step: the ONNX runtime plans point goals and none; serve image goals "
                                "with --runtime torch", 422)
        session = session_of(req.form.get("session"))
        batch, generation = service.require_reset(session)
        for part in ("image", "depth"):
            if part not in req.files:
                raise ProtocolError(f"{part}: missing; send multipart files image (RGB) and depth")
        rgb, depth = decode_frames(req.files["image"].read(), req.files["depth"].read(), batch, max_pixels)
        goals = parse_goal(req.form.get("goal_data"), batch) if goal else np.full((batch, 2), np.nan)
        goal_images = None
        if image:
            if "goal" not in req.files:
                raise ProtocolError("goal: missing; send the goal images as multipart file goal (JPEG or PNG, the B "
                                    "images stacked vertically as image is)")
            goal_images = decode_rgb(req.files["goal"].read(), batch, max_pixels, what="goal")
        goal_pixels = None
        if pixels and service.plans_pixels:  # the network reads the pixel (a mask), as NavDP's pixel goal
            goal_pixels, goals = goals, np.full((batch, 2), np.nan)
        elif pixels:  # else the point its depth shows
            goals = service.pixel_goals(depth, goals, session)
        poses = parse_pose(req.form.get("pose_data"), batch)
        seed = parse_seed(req.form.get("seed"))
        decode_ms = 1e3 * (time.perf_counter() - t0)
        doc = service.step(rgb, depth, goals, seed=seed, poses=poses, session=session, generation=generation,
                           goal_images=goal_images, goal_pixels=goal_pixels)
        doc["timings_ms"]["decode"] = decode_ms
        return reply(finite_json(doc))

    @app.post("/pointgoal_step")
    def pointgoal_step():
        return step(goal=True)

    @app.post("/nogoal_step")
    def nogoal_step():
        return step(goal=False)

    @app.post("/pixelgoal_step")
    def pixelgoal_step():
        return step(goal=True, pixels=True)

    @app.post("/imagegoal_step")
    def imagegoal_step():
        return step(goal=False, image=True)

    for route, what in UNSUPPORTED.items():
        def unsupported(route=route, what=what):
            return error(f"/{route} is not supported by this policy: it plans to a point goal (a pixel goal as a mask or through "
                         f"its depth), an image goal or none ({what} are not an input of navcmpo's policies); "
                         "use /pointgoal_step, /pixelgoal_step, /imagegoal_step or /nogoal_step", 501)

        app.add_url_rule(f"/{route}", route, unsupported, methods=["POST"])

    @app.get("/health")
    def health():
        return reply(finite_json(service.health()))

    return app


def _channel_class():
    """waitress's connection, with its own errors (bad request line, headers or body too large) as our
    one-line JSON and the connection closed after a reply the app marked (CLOSE_KEY)."""
    from waitress.channel import HTTPChannel
    from waitress.task import ErrorTask, WSGITask

    class JsonErrorTask(ErrorTask):
        def execute(self):
            e = self.request.error
            text = f"{e.reason}: {e.body}"
            if e.code == 413:
                text = body_limit(self.channel.adj.max_request_body_size)
            body = json.dumps({"error": text.splitlines()[0][:500]}).encode()
            self.status = f"{e.code} {e.reason}"
            self.response_headers.append(("Content-Type", "application/json"))
            self.set_close_on_finish()
            self.content_length = len(body)
            self.write(body)

    class ClosingTask(WSGITask):
        def build_response_header(self):
            if self.environ is not None and self.environ.get(CLOSE_KEY):
                self.set_close_on_finish()
            return super().build_response_header()

    class Channel(HTTPChannel):
        error_task_class = JsonErrorTask
        task_class = ClosingTask

    return Channel


class BackgroundServer:
    """The app in waitress on (host, port); port 0 picks a free one (`.port`). `start()` serves from a daemon
    thread, `serve_forever()` from the calling one. The body limit is the app's MAX_CONTENT_LENGTH."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0, *, workers: int = WORKERS,
                 connection_limit: int = CONNECTION_LIMIT, timeout: int = TIMEOUT_S):
        try:
            from waitress.server import create_server
        except ImportError as exc:
            raise NavcmpoError("serving needs waitress: pip install -e '.[serve]'") from exc

        max_bytes = int(app.config.get("MAX_CONTENT_LENGTH") or MAX_BYTES)
        self.server = create_server(
            app, host=host, port=port, threads=int(workers), connection_limit=int(connection_limit),
            channel_timeout=int(timeout), cleanup_interval=max(1, int(timeout) // 2), max_request_body_size=max_bytes,
            max_request_header_size=MAX_HEADER_BYTES, inbuf_overflow=INBUF_BYTES, expose_tracebacks=False,
            asyncore_use_poll=True, ident="navcmpo")
        listen = getattr(self.server, "effective_listen", None)  # several sockets where a name resolves to several
        self.host, self.port = listen[0] if listen else (self.server.effective_host, self.server.effective_port)
        self.host = host if host in HostRules.WILDCARD or host == "localhost" else self.host
        self._map = getattr(self.server, "map", None) or self.server._map
        channel = _channel_class()
        for disp in list(self._map.values()):
            if hasattr(disp, "channel_class"):
                disp.channel_class = channel
        rules = app.extensions.get("navcmpo.hosts")
        if rules is not None:
            rules.bind(host, self.port)
        self.workers, self.connection_limit, self.timeout = int(workers), int(connection_limit), int(timeout)
        self.thread = threading.Thread(target=self.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def serve_forever(self) -> None:
        self.server.run()

    def start(self) -> "BackgroundServer":
        self.thread.start()
        return self

    def stop(self) -> None:
        from waitress import wasyncore

        wasyncore.close_all(self._map)  # the loop ends when its map is empty
        self.server.task_dispatcher.shutdown(timeout=5)
        if self.thread.is_alive():
            self.thread.join(timeout=5)

    def __enter__(self) -> "BackgroundServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
