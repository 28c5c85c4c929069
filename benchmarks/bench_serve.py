"""Throughput and round trip of `navcmpo serve` (issue 11). Prints figures only.

    python benchmarks/bench_serve.py [--policy CKPT] [--preset default] [--requests 40] [--camera 360x640]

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


def start_server(policy: Path, threads: int) -> tuple[subprocess.Popen, str, str]:
    proc = subprocess.Popen([sys.executable, "-m", "navcmpo_cli.main", "serve", "--policy", str(policy), "--port", "0",
                             "--threads", str(threads)], stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    found = re.search(r"http://127\.0\.0\.1:\d+", line)
    if not found:
        proc.kill()
        raise SystemExit(f"the server did not start: {line.strip()}")
    return proc, found.group(0), line.strip()


def client(url: str, n: int, hw: tuple[int, int], seed: int) -> list[dict]:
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
        t1 = time.perf_counter()
        reply = s.post(f"{url}/pointgoal_step", files=files, data=data, timeout=120).json()
        t2 = time.perf_counter()
        rows.append({"encode": 1e3 * (t1 - t0), "round_trip": 1e3 * (t2 - t0), **reply["timings_ms"]})
    return rows


def run(url: str, clients: int, n: int, hw: tuple[int, int]) -> tuple[list[dict], float]:
    import requests

    requests.post(f"{url}/navigator_reset", json={"batch_size": 1, "stop_threshold": -1e9}, timeout=60)
    client(url, 3, hw, 99)  # warm-up
    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        rows = [r for part in pool.map(lambda i: client(url, n, hw, i), range(clients)) for r in part]
    return rows, time.perf_counter() - t0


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
    args = ap.parse_args()
    hw = tuple(int(x) for x in args.camera.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        policy = args.policy or random_checkpoint(args.preset, Path(tmp) / "ckpt")
        proc, url, line = start_server(policy, args.threads)
        try:
            print(line)
            print(f"camera {hw[0]}x{hw[1]}, NavDP encodings (JPEG + 16-bit PNG), one environment per request")
            for clients in (1, 4):
                rows, secs = run(url, clients, args.requests, hw)
                print(report(clients, rows, secs))
        finally:
            proc.terminate()
            proc.wait(timeout=30)


if __name__ == "__main__":
    main()
