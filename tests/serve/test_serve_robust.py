"""Bad requests get a 4xx with a one-line reason and never wedge the server; concurrent clients; the token;
the `navcmpo serve` command itself."""

import io
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import requests
from PIL import Image

from navcmpo.serve import is_loopback
from navcmpo.serve.app import BackgroundServer, create_app
from navcmpo.serve.protocol import encode_depth, encode_rgb, step_request

from .conftest import CKPT

TIMEOUT = 30


def _good(rng, B=1, h=32, w=32):
    rgb = rng.integers(0, 256, (B, h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 4.0, (B, h, w)).astype(np.float32)
    return step_request(rgb, depth, np.tile([[3.0, 0.5]], (B, 1)))


def _png8(h, w):
    buf = io.BytesIO()
    Image.fromarray(np.zeros((h, w), np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _bad_requests(rng):
    """(name, method, route, kwargs, expected status, words of the reason) - one request each."""
    files, data = _good(rng)
    no_image = {k: v for k, v in files.items() if k != "image"}
    return [
        ("missing image", "post", "pointgoal_step", {"files": no_image, "data": data}, 400, "image: missing"),
        ("missing goal", "post", "pointgoal_step", {"files": files, "data": {}}, 400, "goal_data: missing"),
        ("not an image", "post", "pointgoal_step", {"files": {**files, "image": ("i.jpg", b"\xff\xd8 not a jpeg", "image/jpeg")}, "data": data}, 400, "not a decodable image"),
        ("truncated png", "post", "pointgoal_step", {"files": {**files, "depth": ("d.png", files["depth"][1][:60], "image/png")}, "data": data}, 400, "depth"),
        ("8-bit depth", "post", "pointgoal_step", {"files": {**files, "depth": ("d.png", _png8(32, 32), "image/png")}, "data": data}, 400, "holds no depth"),
        ("rgb and depth sizes differ", "post", "pointgoal_step", {"files": {**files, "depth": ("d.png", encode_depth(np.ones((1, 16, 16))), "image/png")}, "data": data}, 400, "differ in size"),
        ("goal NaN", "post", "pointgoal_step", {"files": files, "data": {**data, "goal_data": '{"goal_x": [NaN], "goal_y": [0]}'}}, 400, "NaN"),
        ("goal not JSON", "post", "pointgoal_step", {"files": files, "data": {**data, "goal_data": "3,4"}}, 400, "goal_data"),
        ("two goals for one env", "post", "pointgoal_step", {"files": files, "data": {**data, "goal_data": '{"goal_x": [1, 2], "goal_y": [0, 0]}'}}, 400, "2 goals for batch_size 1"),
        ("seed not a number", "post", "pointgoal_step", {"files": files, "data": {**data, "seed": "abc"}}, 400, "seed"),
        ("reset body not JSON", "post", "navigator_reset", {"data": "batch_size=2"}, 400, "JSON object"),
        ("batch size 0", "post", "navigator_reset", {"json": {"batch_size": 0}}, 400, "batch_size"),
        ("intrinsic not 3x3", "post", "navigator_reset", {"json": {"batch_size": 1, "intrinsic": [1, 2]}}, 400, "intrinsic"),
        ("env id out of range", "post", "navigator_reset_env", {"json": {"env_id": 5}}, 400, "env_id 5"),
        ("no such route", "post", "plan", {}, 404, ""),
        ("GET on a POST route", "get", "pointgoal_step", {}, 405, ""),
    ]


def test_malformed_requests_get_4xx_and_the_next_good_request_is_served(server):
    rng = np.random.default_rng(0)
    s = requests.Session()
    assert s.post(f"{server.url}/navigator_reset", json={"batch_size": 1}, timeout=TIMEOUT).ok
    for name, method, route, kwargs, status, words in _bad_requests(rng):
        r = getattr(s, method)(f"{server.url}/{route}", timeout=TIMEOUT, **kwargs)
        assert r.status_code == status, (name, r.status_code, r.text)
        reason = r.json()["error"]
        assert words in reason and "\n" not in reason, (name, reason)
        files, data = _good(rng)
        ok = s.post(f"{server.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT)
        assert ok.status_code == 200 and len(ok.json()["trajectory"]) == 1, name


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
    assert r.status_code == 400 and "1 goals for batch_size 2" in r.json()["error"]
    files, data = _good(np.random.default_rng(3), B=2)
    assert s.post(f"{server.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT).status_code == 200


def test_a_body_over_the_limit_is_413_and_the_server_goes_on(service):
    rng = np.random.default_rng(1)
    with BackgroundServer(create_app(service, max_bytes=20_000), "127.0.0.1", 0) as srv:
        s = requests.Session()
        s.post(f"{srv.url}/navigator_reset", json={"batch_size": 1}, timeout=TIMEOUT)
        big = {"image": ("i.png", encode_rgb(rng.integers(0, 256, (1, 96, 96, 3), dtype=np.uint8), "lossless"), "image/png")}
        r = s.post(f"{srv.url}/pointgoal_step", files=big, data={"goal_data": "{}"}, timeout=TIMEOUT)
        assert r.status_code == 413 and "over the limit" in r.json()["error"]
        files, data = _good(rng)
        assert s.post(f"{srv.url}/pointgoal_step", files=files, data=data, timeout=TIMEOUT).status_code == 200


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


def test_loopback_addresses():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20")


def test_the_serve_command_says_where_it_listens_and_serves(tmp_path):
    env = {**os.environ, "NAVCMPO_SERVE_TOKEN": "tok"}
    proc = subprocess.Popen([sys.executable, "-m", "navcmpo_cli.main", "serve", "--policy", str(CKPT), "--port", "0",
                             "--threads", "1"], stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stderr.readline()
        assert "loopback only" in line and "a token guards every request" in line, line
        url = re.search(r"http://127\.0\.0\.1:\d+", line).group(0)
        r = requests.get(f"{url}/health", headers={"Authorization": "Bearer tok"}, timeout=TIMEOUT)
        assert r.status_code == 200 and r.json()["method"] == "navcmp"
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_the_serve_command_refuses_a_missing_checkpoint(tmp_path):
    from typer.testing import CliRunner

    from navcmpo_cli.main import app

    result = CliRunner().invoke(app, ["serve", "--policy", str(tmp_path / "nope")])
    assert result.exit_code == 2 and "no such checkpoint directory" in result.output


@pytest.mark.parametrize("token", ["", "   "])
def test_an_empty_token_is_refused(token):
    from typer.testing import CliRunner

    from navcmpo_cli.main import app

    result = CliRunner().invoke(app, ["serve", "--policy", str(CKPT), "--token", token])
    assert result.exit_code == 2 and "--token is empty" in result.output
