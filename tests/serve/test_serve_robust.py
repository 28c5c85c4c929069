"""Bad requests get a 4xx with a one-line JSON reason and never wedge the server; limits on images, numbers,
JSON, bodies, headers and connections; Host, Origin and token rules; concurrent clients; `navcmpo serve`."""

import io
import json
import os
import re
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import requests
from PIL import Image

from navcmpo.serve import is_loopback
from navcmpo.serve.app import BackgroundServer, HostRules, create_app, split_host
from navcmpo.serve.protocol import encode_depth, encode_rgb, step_request

from .conftest import CKPT

TIMEOUT = 30
BIG_INT = "1" + "0" * 400
JSON = {"Content-Type": "application/json"}


def _good(rng, B=1, h=32, w=32):
    rgb = rng.integers(0, 256, (B, h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 4.0, (B, h, w)).astype(np.float32)
    return step_request(rgb, depth, np.tile([[3.0, 0.5]], (B, 1)))


def _png8(h, w):
    buf = io.BytesIO()
    Image.fromarray(np.zeros((h, w), np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _png_header(w, h, bits=8, colour=2):
    """A PNG whose header claims w x h pixels, with a few bytes of image data: what a decompression bomb's
    header looks like to a server (a real 8000x8000 zero PNG is about 200 KB)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, bits, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def _jpeg_claiming(w, h):
    """A real JPEG whose frame header (SOF0) is rewritten to claim w x h."""
    buf = io.BytesIO()
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(buf, format="JPEG")
    data = bytearray(buf.getvalue())
    sof = data.find(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", h, w)
    return bytes(data)


def _other_format(fmt):
    buf = io.BytesIO()
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(buf, format=fmt)
    return buf.getvalue()


EPS = b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 32 32\nshowpage\n"


def _bad_requests(rng):
    """(name, method, route, kwargs, expected status, words of the reason) - one request each."""
    files, data = _good(rng)
    no_image = {k: v for k, v in files.items() if k != "image"}

    def image(blob, part="image"):
        return {"files": {**files, part: (f"{part}.png", blob, "image/png")}, "data": data}

    def form(**fields):
        return {"files": files, "data": {**data, **fields}}

    def body(text):
        return {"data": text, "headers": JSON}

    deep = "[" * 5000 + "]" * 5000
    return [
        ("missing image", "post", "pointgoal_step", {"files": no_image, "data": data}, 400, "image: missing"),
        ("missing goal", "post", "pointgoal_step", {"files": files, "data": {}}, 400, "goal_data: missing"),
        ("not an image", "post", "pointgoal_step", image(b"\xff\xd8 not a jpeg"), 400, "not a JPEG or PNG image"),
        ("an EPS file", "post", "pointgoal_step", image(EPS), 400, "not a JPEG or PNG image"),
        ("a GIF", "post", "pointgoal_step", image(_other_format("GIF")), 400, "not a JPEG or PNG image"),
        ("a JPEG as depth", "post", "pointgoal_step", image(_other_format("JPEG"), "depth"), 400, "not a PNG or TIFF"),
        ("truncated png", "post", "pointgoal_step", image(files["depth"][1][:60], "depth"), 400, "depth"),
        ("8-bit depth", "post", "pointgoal_step", image(_png8(32, 32), "depth"), 400, "holds no depth"),
        ("PNG bomb 60000 x 60000", "post", "pointgoal_step", image(_png_header(60000, 60000)), 413, "pixels"),
        ("JPEG bomb 60000 x 60000", "post", "pointgoal_step",
         {"files": {**files, "image": ("i.jpg", _jpeg_claiming(60000, 60000), "image/jpeg")}, "data": data}, 413, "pixels"),
        ("8000 x 8000 PNG", "post", "pointgoal_step", image(_png_header(8000, 8000)), 413, "over the limit of 4000000"),
        ("rgb and depth sizes differ", "post", "pointgoal_step", image(encode_depth(np.ones((1, 16, 16))), "depth"),
         400, "differ in size"),
        # a depth header of 2 Mpx whose data is damaged: refused for its size before anything is decoded
        ("sizes differ, depth damaged", "post", "pointgoal_step", image(_png_header(2000, 1000, 16, 0), "depth"), 400,
         "differ in size"),
        ("goal NaN", "post", "pointgoal_step", form(goal_data='{"goal_x": [NaN], "goal_y": [0]}'), 400, "NaN"),
        ("goal 1e999", "post", "pointgoal_step", form(goal_data='{"goal_x": [1e999], "goal_y": [0]}'), 400, "infinite"),
        ("goal a 400-digit integer", "post", "pointgoal_step",
         form(goal_data=f'{{"goal_x": [{BIG_INT}], "goal_y": [0]}}'), 400, "401 digits"),
        ("goal 1e7 m away", "post", "pointgoal_step", form(goal_data='{"goal_x": [1e7], "goal_y": [0]}'), 400, "outside"),
        ("goal nested 5000 deep", "post", "pointgoal_step", form(goal_data=deep), 400, "nested"),
        ("goal a string", "post", "pointgoal_step", form(goal_data='{"goal_x": ["3"], "goal_y": [0]}'), 400, "not a number"),
        ("goal not JSON", "post", "pointgoal_step", form(goal_data="3,4"), 400, "goal_data"),
        ("two goals for one env", "post", "pointgoal_step", form(goal_data='{"goal_x": [1, 2], "goal_y": [0, 0]}'),
         400, "2 values for batch_size 1"),
        ("pose 1e308", "post", "pointgoal_step", form(pose_data='{"x": [1e308], "y": [0], "yaw": [0]}'), 400, "outside"),
        ("pose a 400-digit integer", "post", "pointgoal_step",
         form(pose_data=f'{{"x": [0], "y": [{BIG_INT}], "yaw": [0]}}'), 400, "digits"),
        ("pose without yaw", "post", "pointgoal_step", form(pose_data='{"x": [0], "y": [0]}'), 400, "pose_data"),
        ("seed not a number", "post", "pointgoal_step", form(seed="abc"), 400, "seed"),
        ("seed 400 digits", "post", "pointgoal_step", form(seed=BIG_INT), 400, "seed"),
        ("session name with a slash", "post", "pointgoal_step", form(session="a/b"), 400, "session"),
        ("session never reset", "post", "pointgoal_step", form(session="nobody"), 409, "session 'nobody'"),
        ("reset body not JSON", "post", "navigator_reset", {"data": "batch_size=2"}, 400, "not valid JSON"),
        ("reset body a list", "post", "navigator_reset", body("[1]"), 400, "JSON object"),
        ("reset body nested 5000 deep", "post", "navigator_reset", body('{"a": ' + deep + "}"), 400, "nested"),
        ("reset body of 300 KB", "post", "navigator_reset", body('{"a": "' + "x" * 300_000 + '"}'), 413, "limit"),
        ("batch size 0", "post", "navigator_reset", {"json": {"batch_size": 0}}, 400, "batch_size"),
        ("batch size 1e999", "post", "navigator_reset", body('{"batch_size": 1e999}'), 400, "batch_size"),
        ("batch size 400 digits", "post", "navigator_reset", body(f'{{"batch_size": {BIG_INT}}}'), 400, "digits"),
        ("batch size true", "post", "navigator_reset", {"json": {"batch_size": True}}, 400, "not an integer"),
        ("stop threshold 1e999", "post", "navigator_reset", body('{"batch_size": 1, "stop_threshold": 1e999}'), 400,
         "stop_threshold"),
        ("stop threshold Infinity", "post", "navigator_reset", body('{"batch_size": 1, "stop_threshold": -Infinity}'),
         400, "-Infinity"),
        ("intrinsic not 3x3", "post", "navigator_reset", {"json": {"batch_size": 1, "intrinsic": [1, 2]}}, 400, "intrinsic"),
        ("intrinsic 1e999", "post", "navigator_reset",
         body('{"batch_size": 1, "intrinsic": [[1e999, 0, 0], [0, 1, 0], [0, 0, 1]]}'), 400, "intrinsic"),
        ("env id out of range", "post", "navigator_reset_env", {"json": {"env_id": 5}}, 400, "env_id: 5"),
        ("env id 1e999", "post", "navigator_reset_env", body('{"env_id": 1e999}'), 400, "env_id"),
        ("env id 400 digits", "post", "navigator_reset_env", body(f'{{"env_id": {BIG_INT}}}'), 400, "digits"),
        ("no such route", "post", "plan", {}, 404, ""),
        ("GET on a POST route", "get", "pointgoal_step", {}, 405, ""),
        ("a Host of another name (DNS rebinding)", "get", "health", {"headers": {"Host": "evil.example:80"}}, 403, "Host"),
        ("an Origin (a web page)", "post", "pointgoal_step", {**form(), "headers": {"Origin": "http://evil.example"}},
         403, "web pages"),
        ("headers of 20 KB", "get", "health", {"headers": {"X-Junk": "x" * 20_000}}, 431, "Header"),
    ]


def test_each_bad_request_gets_its_4xx_and_the_server_answers_after(server):
    rng = np.random.default_rng(0)
    assert requests.post(f"{server.url}/navigator_reset", json={"batch_size": 1}, timeout=TIMEOUT).ok
    for name, method, route, kwargs, status, words in _bad_requests(rng):
        r = getattr(requests, method)(f"{server.url}/{route}", timeout=TIMEOUT, **kwargs)
        assert r.status_code == status, (name, r.status_code, r.text[:300])
        assert r.headers["Content-Type"].startswith("application/json"), name
        reason = r.json()["error"]
        assert words in reason and "\n" not in reason, (name, reason)
        assert requests.get(f"{server.url}/health", timeout=TIMEOUT).status_code == 200, name
        files, data = _good(rng)
        ok = requests.post(f"{server.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT)
        assert ok.status_code == 200 and len(ok.json()["trajectory"]) == 1, name


def test_a_nan_producing_pose_is_a_400_and_no_reply_holds_nan(odometry_ckpt):
    """Finite but huge poses once made the robot-frame transform NaN; the range check refuses them, and the
    replies that are served are strict JSON."""
    from navcmpo.serve import load_service

    rng = np.random.default_rng(4)
    with BackgroundServer(create_app(load_service(odometry_ckpt)), "127.0.0.1", 0) as srv:
        requests.post(f"{srv.url}/navigator_reset", json={"batch_size": 1}, timeout=TIMEOUT)
        rgb, depth = rng.integers(0, 256, (1, 32, 32, 3), np.uint8), rng.uniform(0.2, 4, (1, 32, 32))
        for x, status in ((1e308, 400), (-1e308, 400), (1e5, 200), (-1e5, 200)):
            files, data = step_request(rgb, depth, np.array([[2.0, 0.0]]), poses=np.array([[x, 0.0, 0.0]]))
            r = requests.post(f"{srv.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT)
            assert r.status_code == status, (x, r.text[:200])
            if status == 200:
                json.loads(r.text, parse_constant=lambda c: pytest.fail(f"{c} in the reply"))
            else:
                assert "pose_data: x" in r.json()["error"] and "outside" in r.json()["error"]


def test_a_server_fault_is_a_logged_500_without_its_traceback(service, caplog):
    class Broken:
        def __getattr__(self, name):
            return getattr(service, name)

        def health(self):
            raise RuntimeError("secret detail /home/robot")

    with BackgroundServer(create_app(Broken()), "127.0.0.1", 0) as srv, caplog.at_level("ERROR", "navcmpo.serve"):
        r = requests.get(f"{srv.url}/health", timeout=TIMEOUT)
    assert r.status_code == 500 and r.json()["error"] == "internal error (RuntimeError); the server logged its traceback"
    assert "secret" not in r.text
    assert any(rec.exc_info and "secret detail" in str(rec.exc_info[1]) for rec in caplog.records)


def test_a_batch_that_disagrees_with_the_reset_is_refused(server):
    s = requests.Session()
    s.post(f"{server.url}/navigator_reset", json={"batch_size": 2}, timeout=TIMEOUT)
    files = {"image": ("i.png", encode_rgb(np.zeros((1, 33, 32, 3), np.uint8), "lossless"), "image/png"),
             "depth": ("d.png", encode_depth(np.ones((1, 33, 32))), "image/png")}
    r = s.post(f"{server.url}/pointgoal_step", files=files, data={"goal_data": '{"goal_x": [1, 2], "goal_y": [0, 0]}'},
               timeout=TIMEOUT)
    assert r.status_code == 400 and "33 rows do not split into batch_size 2" in r.json()["error"]
    files, data = _good(np.random.default_rng(3), B=1)  # one environment's frames: 32 rows split in 2, one goal
    r = s.post(f"{server.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT)
    assert r.status_code == 400 and "1 values for batch_size 2" in r.json()["error"]
    files, data = _good(np.random.default_rng(3), B=2)
    assert s.post(f"{server.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT).status_code == 200


def _raw(url: str, request: bytes, wait: float = 5.0) -> tuple[bytes, bool]:
    """Send raw bytes; returns (everything the server sent, whether it then closed the connection)."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=wait) as sock:
        sock.sendall(request)
        got = b""
        try:
            while chunk := sock.recv(65536):
                got += chunk
            return got, True
        except socket.timeout:
            return got, False


def test_a_body_over_the_limit_is_refused_unread_and_its_connection_closed(service):
    rng = np.random.default_rng(1)
    with BackgroundServer(create_app(service, max_bytes=20_000), "127.0.0.1", 0) as srv:
        requests.post(f"{srv.url}/navigator_reset", json={"batch_size": 1}, timeout=TIMEOUT)
        big = {"image": ("i.png", encode_rgb(rng.integers(0, 256, (1, 96, 96, 3), dtype=np.uint8), "lossless"), "image/png")}
        r = requests.post(f"{srv.url}/pointgoal_step", files=big, data={"goal_data": "{}"}, timeout=TIMEOUT)
        assert r.status_code == 413 and "over the limit of 20000 bytes" in r.json()["error"]
        # 10 MB announced, none of it sent: the reply comes from the header alone, then the connection closes
        got, closed = _raw(srv.url, b"POST /pointgoal_step HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 10000000\r\n\r\n")
        assert got.startswith(b"HTTP/1.1 413") and b'"error"' in got and closed
        files, data = _good(rng)
        assert requests.post(f"{srv.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT).status_code == 200


def test_half_open_connections_hold_no_thread_and_are_dropped_after_the_timeout(service):
    with BackgroundServer(create_app(service), "127.0.0.1", 0, workers=2, timeout=1) as srv:
        host, port = srv.url.removeprefix("http://").split(":")
        threads = threading.active_count()
        socks = []
        for _ in range(40):  # headers that never end
            sock = socket.create_connection((host, int(port)), timeout=10)
            sock.sendall(b"POST /pointgoal_step HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
            socks.append(sock)
        time.sleep(0.3)
        assert threading.active_count() <= threads  # waitress's fixed workers; a connection is no thread
        assert requests.get(f"{srv.url}/health", timeout=TIMEOUT).status_code == 200  # good clients still served
        t0 = time.monotonic()
        assert socks[0].recv(100) == b""  # closed by the server
        assert time.monotonic() - t0 < 5
        for sock in socks:
            sock.close()


def test_a_refused_request_closes_its_connection(service):
    with BackgroundServer(create_app(service, token="s3cret"), "127.0.0.1", 0) as srv:
        got, closed = _raw(srv.url, b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert got.startswith(b"HTTP/1.1 401") and b"Connection: close" in got and closed
        got, closed = _raw(srv.url, b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer s3cret\r\n\r\n",
                           wait=1.0)
        assert got.startswith(b"HTTP/1.1 200") and not closed  # a served request keeps its connection alive


def test_concurrent_clients_are_all_served(server):
    requests.post(f"{server.url}/navigator_reset", json={"batch_size": 2, "stop_threshold": -3.0}, timeout=TIMEOUT)
    before = requests.get(f"{server.url}/health", timeout=TIMEOUT).json()["steps_served"]

    def client(i):
        rng, s = np.random.default_rng(10 + i), requests.Session()
        shapes = []
        for _ in range(4):
            files, data = _good(rng, B=2, h=24, w=40)
            r = s.post(f"{server.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT)
            shapes.append((r.status_code, np.array(r.json()["all_trajectory"]).shape))
            assert s.get(f"{server.url}/health", timeout=TIMEOUT).status_code == 200
        return shapes

    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(client, range(4), timeout=120))
    assert all(shape == (200, (2, 4, 24, 3)) for shapes in results for shape in shapes)
    assert requests.get(f"{server.url}/health", timeout=TIMEOUT).json()["steps_served"] == before + 16


def test_a_token_guards_every_request(service):
    with BackgroundServer(create_app(service, token="s3cret"), "127.0.0.1", 0) as srv:
        assert requests.get(f"{srv.url}/health", timeout=TIMEOUT).status_code == 401
        r = requests.post(f"{srv.url}/navigator_reset", json={"batch_size": 1}, headers={"Authorization": "Bearer nope"},
                          timeout=TIMEOUT)
        assert r.status_code == 401 and "token" in r.json()["error"]
        assert requests.get(f"{srv.url}/health", headers={"Authorization": "Bearer s3cret"}, timeout=TIMEOUT).ok


def test_host_and_origin_rules():
    assert split_host("127.0.0.1:8888") == ("127.0.0.1", 8888) and split_host("[::1]:80") == ("::1", 80)
    assert split_host("Robot.LAN") == ("robot.lan", None) and split_host("a:b") is None and split_host("") is None
    loop = HostRules()
    loop.bind("127.0.0.1", 8888)
    assert loop.host_ok("localhost:8888") and loop.host_ok("127.0.0.1") and loop.host_ok("[::1]:8888")
    assert not loop.host_ok("evil.example:8888") and not loop.host_ok("localhost:9999") and not loop.host_ok(None)
    lan = HostRules(allowed_hosts=["robot.lan"], allowed_origins=["http://ui.lan:3000/"])
    lan.bind("0.0.0.0", 8888)  # a wildcard bind narrowed to the names given
    assert lan.host_ok("robot.lan:8888") and not lan.host_ok("10.0.0.5:8888")
    assert lan.origin_ok(None) and lan.origin_ok("http://ui.lan:3000") and not lan.origin_ok("http://evil.example")
    anywhere = HostRules()
    anywhere.bind("0.0.0.0", 8888)
    assert anywhere.host_ok("10.0.0.5:8888")


def test_loopback_addresses():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20")


def test_the_serve_command_says_where_it_listens_and_serves(tmp_path):
    env = {**os.environ, "NAVCMPO_SERVE_TOKEN": "tok"}
    proc = subprocess.Popen([sys.executable, "-m", "navcmpo_cli.main", "serve", "--policy", str(CKPT), "--port", "0",
                             "--threads", "1", "--workers", "2", "--timeout", "5"], stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stderr.readline()
        assert "loopback only" in line and "a token guards every request" in line, line
        assert "2 workers, 1000 connections, 5 s timeout" in line, line
        url = re.search(r"http://127\.0\.0\.1:\d+", line).group(0)
        r = requests.get(f"{url}/health", headers={"Authorization": "Bearer tok"}, timeout=TIMEOUT)
        assert r.status_code == 200 and r.json()["method"] == "navcmp"
        assert r.headers["Server"] == "navcmpo"  # waitress (ident navcmpo), not Werkzeug's development server
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _cli(*args):
    from typer.testing import CliRunner

    from navcmpo_cli.main import app

    return CliRunner().invoke(app, ["serve", "--policy", str(CKPT), *args])


def test_a_non_loopback_host_without_a_token_refuses_to_start():
    result = _cli("--host", "0.0.0.0", "--port", "0")
    assert result.exit_code == 2 and "--host 0.0.0.0 reaches other machines: pass --token" in result.output
    assert "--insecure" in result.output


@pytest.mark.parametrize("args, words", [
    (["--candidates", "0"], "--candidates 0: must be a whole number of at least 1"),
    (["--steps", "-1"], "--steps -1: must be a whole number of at least 1"),
    (["--eta", "-0.5"], "--eta -0.5: must be at least 0"),
    (["--eta", "nan"], "--eta nan: must be a finite number"),
    (["--max-pixels", "0"], "--max-pixels 0: must be at least 1"),
    (["--timeout", "0"], "--timeout 0: must be at least 1"),
    (["--workers", "0"], "--workers 0: must be at least 1"),
    (["--session-idle-s", "inf"], "--session-idle-s inf: must be a positive number"),
    (["--robot", "tank"], "unknown robot 'tank'"),
])
def test_the_serve_command_refuses_bad_settings(args, words):
    result = _cli("--port", "0", *args)
    assert result.exit_code == 2 and words in result.output, result.output


def test_the_serve_command_refuses_a_missing_checkpoint(tmp_path):
    from typer.testing import CliRunner

    from navcmpo_cli.main import app

    result = CliRunner().invoke(app, ["serve", "--policy", str(tmp_path / "nope")])
    assert result.exit_code == 2 and "no such checkpoint directory" in result.output


@pytest.mark.parametrize("token", ["", "   "])
def test_an_empty_token_is_refused(token):
    result = _cli("--token", token)
    assert result.exit_code == 2 and "--token is empty" in result.output
