"""Throughput and round trip of `navcmpo serve` (issue 11), and under attack (issue 27). Prints figures only.

    python benchmarks/bench_serve.py [--policy CKPT] [--preset default] [--requests 40] [--camera 360x640]
    python benchmarks/bench_serve.py --adversarial [--slow 200] ...

Starts `navcmpo serve` in its own process on 127.0.0.1 (1 torch thread), then
drives it with 1 and with 4 concurrent clients, each sending `--requests`
point-goal steps encoded as NavDP's client does (JPEG RGB + 16-bit PNG depth
of a `--camera` sized frame, NavDP's Dingo camera by default, which the server
fits to the checkpoint's input). Prints requests per second, p50 / p99 round
trip, and where the time of a request goes: encoding (client), decoding and
resizing, waiting for another client's plan, planning (server, from the
reply's timings_ms), and the rest (HTTP, JSON, scheduling). Without
--policy it serves a random-weight navcmp checkpoint of --preset (latency
does not depend on the weights).

--adversarial: 4 well-behaved clients (a session each) step as fast as they
are answered, first alone, then while a fifth client sends bad requests
back to back (decompression-bomb headers, over-long numbers, deep JSON,
NaN-producing poses, other image formats, an announced 100 MB body, a
foreign Host, a browser Origin) and `--slow` connections stay half-open
(a header line every 5 s). Prints the good clients' p50 / p99 and
requests per second in both runs, what the attacker got back, how many slow
connections the server dropped, and the server's peak RSS (VmHWM) and
largest thread count (sampled every 0.2 s).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np


def random_checkpoint(preset: str, out: Path) -> Path:
    import torch

    from navcmpo.config import load_config
    from navcmpo.eval.profile import RANDOM_STATS
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy

    torch.manual_seed(0)
    cfg = load_config(preset)
    return save_checkpoint(out, build_policy(cfg, RANDOM_STATS), cfg, RANDOM_STATS)


def start_server(policy: Path, threads: int, extra: tuple = ()) -> tuple[subprocess.Popen, str, str]:
    proc = subprocess.Popen([sys.executable, "-m", "navcmpo_cli.main", "serve", "--policy", str(policy), "--port", "0",
                             "--threads", str(threads), *extra], stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    found = re.search(r"http://127\.0\.0\.1:\d+", line)
    if not found:
        proc.kill()
        raise SystemExit(f"the server did not start: {line.strip()}")
    return proc, found.group(0), line.strip()


def client(url: str, n: int, hw: tuple[int, int], seed: int, session: str = "") -> list[dict]:
    import requests

    from navcmpo.serve.protocol import step_request

    rng, s = np.random.default_rng(seed), requests.Session()
    h, w = hw
    # a smooth image (JPEG of noise is not what a camera sends) and a plausible depth ramp
    yy, xx = np.mgrid[0:h, 0:w]
    rows = []
    for i in range(n):
        rgb = np.stack([(xx * 255 // w + i) % 256, yy * 255 // h, rng.integers(0, 256, (h, w)) // 8], -1).astype(np.uint8)
        depth = (0.5 + 4.0 * yy / h + 0.01 * rng.random((h, w))).astype(np.float32)
        t0 = time.perf_counter()
        files, data = step_request(rgb[None], depth[None], np.array([[4.0, 0.5]]), "navdp", now=time.time())
        data["session"] = session
        t1 = time.perf_counter()
        reply = s.post(f"{url}/pointgoal_step", files=files, data=data, timeout=120).json()
        t2 = time.perf_counter()
        rows.append({"encode": 1e3 * (t1 - t0), "round_trip": 1e3 * (t2 - t0), **reply["timings_ms"]})
    return rows


def run(url: str, clients: int, n: int, hw: tuple[int, int]) -> tuple[list[dict], float]:
    import requests

    for i in range(clients):
        requests.post(f"{url}/navigator_reset", json={"batch_size": 1, "stop_threshold": -1e9, "session": f"good-{i}"},
                      timeout=60)
    client(url, 3, hw, 99, "good-0")  # warm-up
    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        rows = [r for part in pool.map(lambda i: client(url, n, hw, i, f"good-{i}"), range(clients)) for r in part]
    return rows, time.perf_counter() - t0


# ---- the attacker (--adversarial) ------------------------------------------
def bad_requests(hw: tuple[int, int]) -> list[tuple[str, str, dict]]:
    """(method, route, requests kwargs): the requests that once got 500s, NaN or gigabytes (issue 27)."""
    import io
    import struct
    import zlib

    from PIL import Image

    from navcmpo.serve.protocol import step_request

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    def png_claiming(w, h):
        ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
        return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")

    h, w = hw
    files, data = step_request(np.zeros((1, h, w, 3), np.uint8), np.ones((1, h, w), np.float32), np.array([[3.0, 0.0]]))
    gif = io.BytesIO()
    Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(gif, format="GIF")
    big = "1" + "0" * 400
    deep = "[" * 5000 + "]" * 5000
    eps = b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 32 32\n"

    def step(**fields):
        return ("post", "pointgoal_step", {"files": files, "data": {**data, "session": "attacker", **fields}})

    def image(blob):
        return ("post", "pointgoal_step", {"files": {**files, "image": ("i.png", blob, "image/png")},
                                           "data": {**data, "session": "attacker"}})

    json_h = {"Content-Type": "application/json"}
    return [
        image(png_claiming(60000, 60000)), image(png_claiming(8000, 8000)), image(gif.getvalue()), image(eps),
        step(goal_data=f'{{"goal_x": [{big}], "goal_y": [0]}}'), step(goal_data='{"goal_x": [1e999], "goal_y": [0]}'),
        step(goal_data=deep), step(pose_data='{"x": [1e308], "y": [0], "yaw": [0]}'), step(seed=big),
        ("post", "navigator_reset", {"data": f'{{"batch_size": {big}}}', "headers": json_h}),
        ("post", "navigator_reset", {"data": '{"batch_size": 1e999}', "headers": json_h}),
        ("post", "navigator_reset", {"data": '{"a": ' + deep + "}", "headers": json_h}),
        ("post", "navigator_reset_env", {"data": '{"env_id": 1e999}', "headers": json_h}),
        ("get", "health", {"headers": {"Host": "evil.example"}}),
        ("post", "pointgoal_step", {**step()[2], "headers": {"Origin": "http://evil.example"}}),
        ("raw", "pointgoal_step", {"data": b"Content-Length: 100000000\r\n"}),  # announced, never sent
    ]


def raw_request(url: str, route: str, headers: bytes) -> int:
    """POST the request line and headers only; returns the reply's status code."""
    import socket

    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=30) as sock:
        sock.sendall(f"POST /{route} HTTP/1.1\r\nHost: {host}\r\n".encode() + headers + b"\r\n")
        return int(sock.recv(64).split()[1])


def attacker(url: str, hw: tuple[int, int], stop, counts: dict) -> None:
    import requests

    reqs, s = bad_requests(hw), requests.Session()
    requests.post(f"{url}/navigator_reset", json={"batch_size": 1, "session": "attacker"}, timeout=60)
    while not stop.is_set():
        for method, route, kwargs in reqs:
            try:
                if method == "raw":
                    code = raw_request(url, route, kwargs["data"])
                else:
                    code = getattr(s, method)(f"{url}/{route}", timeout=60, **kwargs).status_code
            except (OSError, requests.RequestException) as exc:
                code = type(exc).__name__
            counts[code] = counts.get(code, 0) + 1
            if stop.is_set():
                break


def slow_connections(url: str, n: int, stop, dropped: list, period: float = 5.0) -> None:
    """n connections whose headers never end: one more header line every `period` seconds."""
    import socket

    host, port = url.removeprefix("http://").split(":")
    socks = []
    for _ in range(n):
        sock = socket.create_connection((host, int(port)), timeout=10)
        sock.sendall(b"POST /pointgoal_step HTTP/1.1\r\nHost: " + host.encode() + b"\r\n")
        socks.append(sock)
    alive = set(range(n))
    while not stop.wait(period):
        for i in sorted(alive):
            try:
                socks[i].sendall(b"X-Slow: 1\r\n")
            except OSError:
                alive.discard(i)
    dropped.append(n - len(alive))
    for sock in socks:
        sock.close()


def proc_status(pid: int, key: str) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return 0


def adversarial(url: str, pid: int, n: int, hw: tuple[int, int], slow: int) -> None:
    import threading

    rows, secs = run(url, 4, n, hw)
    print("without attacker: " + report(4, rows, secs))
    stop, counts, dropped, threads = threading.Event(), {}, [], []
    workers = [threading.Thread(target=attacker, args=(url, hw, stop, counts)),
               threading.Thread(target=slow_connections, args=(url, slow, stop, dropped))]
    for t in workers:
        t.start()

    def sample():
        while not stop.wait(0.2):
            threads.append(proc_status(pid, "Threads"))

    sampler = threading.Thread(target=sample)
    sampler.start()
    time.sleep(1.0)  # the slow connections are open, the attack under way
    try:
        rows, secs = run(url, 4, n, hw)
    finally:
        stop.set()
        for t in (*workers, sampler):
            t.join()
    print("with attacker:    " + report(4, rows, secs))
    codes = ", ".join(f"{k}: {v}" for k, v in sorted(counts.items(), key=lambda kv: str(kv[0])))
    print(f"attacker: {sum(counts.values())} bad requests ({codes}); {slow} slow connections, {dropped[0]} dropped")
    print(f"server: peak RSS {proc_status(pid, 'VmHWM') / 1024:.0f} MiB, threads at most {max(threads)} "
          f"(at rest {proc_status(pid, 'Threads')})")


def report(clients: int, rows: list[dict], secs: float) -> str:
    rt = np.array([r["round_trip"] for r in rows])
    total = rt.sum()
    share = {k: sum(r[k] for r in rows) / total for k in ("encode", "decode", "fit", "wait", "plan")}
    rest = 1.0 - sum(share.values())
    return (f"clients={clients}: {len(rows)} requests in {secs:.1f} s = {len(rows) / secs:.1f} req/s; round trip p50 "
            f"{np.percentile(rt, 50):.1f} ms, p99 {np.percentile(rt, 99):.1f} ms; time: encode {100 * share['encode']:.0f}%, "
            f"decode {100 * share['decode']:.0f}% + resize {100 * share['fit']:.0f}%, wait {100 * share['wait']:.0f}%, "
            f"plan {100 * share['plan']:.0f}%, HTTP/JSON/other {100 * rest:.0f}%")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=Path, default=None)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--requests", type=int, default=40, help="requests per client")
    ap.add_argument("--camera", default="360x640", help="HxW of the client's frames")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the server")
    ap.add_argument("--adversarial", action="store_true", help="4 good clients with and without an attacker")
    ap.add_argument("--slow", type=int, default=200, help="--adversarial: half-open connections")
    args = ap.parse_args()
    hw = tuple(int(x) for x in args.camera.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        policy = args.policy or random_checkpoint(args.preset, Path(tmp) / "ckpt")
        proc, url, line = start_server(policy, args.threads)
        try:
            print(line)
            print(f"camera {hw[0]}x{hw[1]}, NavDP encodings (JPEG + 16-bit PNG), one environment per request")
            if args.adversarial:
                adversarial(url, proc.pid, args.requests, hw, args.slow)
                return
            for clients in (1, 4):
                rows, secs = run(url, clients, args.requests, hw)
                print(report(clients, rows, secs))
        finally:
            proc.terminate()
            proc.wait(timeout=30)


if __name__ == "__main__":
    main()
