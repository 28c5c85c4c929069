"""`navcmpo eval --policy http://...`: the benchmark through a planning server reproduces the in-process run."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from navcmpo.config import load_config
from navcmpo.errors import NavcmpoError
from navcmpo.eval.benchmark import run_benchmark
from navcmpo_cli.main import app

CKPT = Path(__file__).resolve().parents[1] / "models" / "fixtures" / "ckpt_tiny_navcmp_v1"
SHORT = {"eval": {"families": ["cluttered-easy"], "episodes": 2, "workers": 1}, "sim": {"max_episode_s": 5.0}}


@pytest.fixture(scope="module")
def server():
    from navcmpo.serve import load_service
    from navcmpo.serve.app import BackgroundServer, create_app

    with BackgroundServer(create_app(load_service(CKPT)), "127.0.0.1", 0) as srv:
        yield srv


def _comparable(r: dict) -> dict:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items() if k not in ("step_ms", "planning_ms")}


def _wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    p = successes / n
    centre, half = (p + z * z / (2 * n)) / (1 + z * z / n), z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def test_http_eval_reproduces_the_in_process_records(server):
    cfg = load_config("tiny", values=SHORT)
    ref = run_benchmark(cfg, str(CKPT))
    lossless = run_benchmark(cfg, f"{server.url}/?codec=lossless")
    assert [_comparable(r) for r in lossless.records] == [_comparable(r) for r in ref.records]
    assert lossless.meta["settings"]["latency"] == "http_round_trip"
    assert lossless.meta["settings"]["steps"] == ref.meta["settings"]["steps"]
    jpeg = run_benchmark(cfg, server.url)  # NavDP's encodings: lossy RGB, depth in 0.1 mm
    assert all(r["termination"] != "error" for r in jpeg.records)
    n = len(ref.records)
    lo, hi = _wilson(sum(r["success"] for r in ref.records), n)
    assert lo <= sum(r["success"] for r in jpeg.records) / n <= hi


def test_eval_cli_over_http_reports_the_round_trip(server, tmp_path):
    out = tmp_path / "http.h5"
    result = CliRunner().invoke(app, ["eval", "--policy", f"{server.url}/?codec=lossless", "--preset", "tiny",
                                      "--episodes", "1", "--set", "sim.max_episode_s=3", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "(HTTP round trip)" in result.output
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["method"] == "navcmp" and summary["settings"]["latency"] == "http_round_trip"
    assert summary["settings"]["served_checkpoint"] and summary["average"]["latency_ms"] > 0


def test_planner_options_belong_to_the_server(server, tmp_path):
    result = CliRunner().invoke(app, ["eval", "--policy", server.url, "--preset", "tiny", "--steps", "2",
                                      "--out", str(tmp_path / "x.h5")])
    assert result.exit_code == 2 and "pass it to `navcmpo serve`" in result.output


def test_bad_server_urls_are_one_line_errors(tmp_path):
    from navcmpo.eval.http_agent import parse_spec

    with pytest.raises(NavcmpoError, match="codec 'webp'"):
        parse_spec("http://127.0.0.1:9/?codec=webp")
    result = CliRunner().invoke(app, ["eval", "--policy", "http://127.0.0.1:9", "--preset", "tiny",
                                      "--out", str(tmp_path / "x.h5")])
    assert result.exit_code == 2 and "cannot connect" in result.output


@pytest.mark.parametrize("reads", ["odometry", "memory"])
def test_a_server_given_no_poses_plans_as_eval_odometry_estimated(reads, request, monkeypatch):
    """--odometry estimated is what the server does for a client that sends no pose_data: over HTTP
    without poses the records equal the in-process run on the estimate; none (zeros) differs from it. (Where
    nothing blocks the robot the estimate is the true odometry: the same tracker in free space.) For a
    checkpoint that reads the local grid, every grid the server built from the frames it was sent is the one
    the in-process run planned on."""
    from navcmpo.models.policy import NavPolicy
    from navcmpo.serve import load_service
    from navcmpo.serve.app import BackgroundServer, create_app

    ckpt = request.getfixturevalue(f"{reads}_ckpt")
    seen, plan = [], NavPolicy.plan

    def recording_plan(self, obs, *args, **kw):
        if "grid" in obs:
            seen[-1].append(np.asarray(obs["grid"]).copy())
        return plan(self, obs, *args, **kw)

    monkeypatch.setattr(NavPolicy, "plan", recording_plan)
    runs = {}
    for mode in ("estimated", "none"):
        seen.append([])
        runs[mode] = run_benchmark(load_config("tiny", values={**SHORT, "eval": {**SHORT["eval"], "odometry": mode}}),
                                   str(ckpt))
    cfg = load_config("tiny", values={**SHORT, "eval": {**SHORT["eval"], "odometry": "estimated"}})
    seen.append([])
    with BackgroundServer(create_app(load_service(ckpt)), "127.0.0.1", 0) as srv:
        http = run_benchmark(cfg, f"{srv.url}/?codec=lossless")
    est = [_comparable(r) for r in runs["estimated"].records]
    assert [_comparable(r) for r in http.records] == est
    assert runs["estimated"].meta["settings"]["odometry"] == "estimated"
    if reads == "odometry":
        assert [_comparable(r) for r in runs["none"].records] != est
    else:  # (this checkpoint's random plans turn in place whatever its grid: compare the grids themselves)
        in_process, none, served = seen
        assert len(served) == len(in_process) > 2 and any(g.sum() > 0 for g in served)
        assert all(np.array_equal(a, b) for a, b in zip(served, in_process))
        assert not all(np.array_equal(a, b) for a, b in zip(none, in_process))
    none_cfg = load_config("tiny", values={**SHORT, "eval": {**SHORT["eval"], "odometry": "none"}})
    with pytest.raises(NavcmpoError, match="--odometry none"):
        run_benchmark(none_cfg, "http://127.0.0.1:9")
