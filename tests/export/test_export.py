"""`navcmpo export` (ONNX) and the ONNX Runtime planner: verification, plans equal to PyTorch's, the refusals."""

import json
import shutil

import numpy as np
import pytest
import torch

from navcmpo.config import load_config
from navcmpo.errors import NavcmpoError

# a small chain keeps the export quick: 2 MeanFlow steps (CGTR before the second), 4 candidates; the policy
# reads odometry and the local grid and plans without a goal too, so every input of the encoder graph is exported
SETS = ["generator.method_steps={navcmp: 2}", "plan.candidates=4", "sim.odometry=2", "sim.memory=2",
        "sim.memory_cells=16", "model.goal_kinds=[point, none]"]
STATS = {"delta_mean": [0.1, 0.0, 0.0], "delta_std": [0.02, 0.02, 0.05]}


def _checkpoint(path, seed=0, sets=SETS):
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy

    cfg = load_config("tiny", overrides=list(sets))
    torch.manual_seed(seed)
    return save_checkpoint(path, build_policy(cfg, STATS).eval(), cfg, STATS)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from navcmpo.export.onnx_export import export_onnx

    root = tmp_path_factory.mktemp("onnx")
    ckpt = _checkpoint(root / "ckpt")
    manifest = export_onnx(ckpt, root / "export", verify_observations=4)
    return ckpt, root / "export", manifest


def _obs(n, seed=0):
    rng = np.random.default_rng(seed)
    return {"rgb": rng.integers(0, 255, (n, 2, 32, 32, 3), dtype=np.uint8),
            "depth": rng.uniform(0.2, 4.0, (n, 32, 32)).astype(np.float32),
            "goal": rng.uniform(-4, 4, (n, 2)).astype(np.float32),
            "odom": rng.uniform(-1, 1, (n, 2, 3)).astype(np.float32),
            "grid": (rng.random((n, 2, 16, 16)) < 0.2).astype(np.float32)}


def test_the_export_is_verified_and_its_manifest_says_what_each_graph_takes(exported):
    ckpt, out, manifest = exported
    assert sorted(p.name for p in out.iterdir()) == ["chain.onnx", "encode.onnx", "export.json"]
    doc = json.loads((out / "export.json").read_text())
    assert doc == manifest and doc["schema"] == "navcmpo.export" and doc["plan"]["steps"] == 2
    assert doc["plan"]["candidates"] == 4 and doc["plan"]["cgtr"] and doc["chain"] == "unrolled"
    v = doc["verify"]
    assert v["observations"] == 4 and v["max_waypoint_m"] <= 1e-4 and v["same_choice"] == 4
    noise = doc["graphs"]["chain"]["inputs"][-1]
    assert noise["name"] == "noise" and noise["shape"] == ["B", 4, 24, 2]
    assert doc["graphs"]["encode"]["inputs"][1]["units"].startswith("metres")
    assert [i["name"] for i in doc["graphs"]["encode"]["inputs"]] == ["rgb", "depth", "goal", "odom", "grid"]
    assert doc["graphs"]["encode"]["inputs"][-1]["shape"] == ["B", 2, 16, 16]


def test_a_batch_planned_by_onnx_runtime_is_pytorchs_plan(exported):
    from navcmpo.export.runtime import load_onnx_planner
    from navcmpo.models.checkpoint import load_policy

    ckpt, out, _ = exported
    policy, _ = load_policy(ckpt)
    onnx_planner = load_onnx_planner(ckpt, out)
    obs, turn = _obs(3, seed=4), np.array([1, 0, -1])
    a = policy.plan(obs, seed=9, last_turn=turn)
    b = onnx_planner.plan(obs, seed=9, last_turn=turn, profile=True)
    np.testing.assert_allclose(b.candidates[..., :2], a.candidates[..., :2], atol=1e-4, rtol=0)
    np.testing.assert_allclose(b.scores, a.scores, atol=1e-4, rtol=0)
    assert np.array_equal(b.index, a.index) and b.trajectory.shape == (3, 24, 3)
    assert set(b.timings_ms) >= {"encode", "generate", "rank"}
    with pytest.raises(NavcmpoError, match="plans with steps 2, asked for 3"):
        onnx_planner.plan(obs, steps=3)
    obs["goal"][1] = np.nan  # no goal for the second environment: the learned token, NavDP's short-plan rule
    a, b = policy.plan(obs, seed=9), onnx_planner.plan(obs, seed=9)
    np.testing.assert_allclose(b.candidates[..., :2], a.candidates[..., :2], atol=1e-4, rtol=0)
    np.testing.assert_allclose(b.scores, a.scores, atol=1e-4, rtol=0)


def test_eval_with_onnx_runtime_drives_the_same_episodes_as_pytorch(exported, tmp_path):
    from navcmpo.eval.benchmark import run_benchmark

    ckpt, out, _ = exported
    cfg = load_config("tiny")
    torch_run = run_benchmark(cfg, str(ckpt), families=["cluttered-easy"], episodes=2, workers=1)
    onnx_cfg = load_config("tiny", values={"eval": {"runtime": "onnx", "export": str(out)}})
    onnx_run = run_benchmark(onnx_cfg, str(ckpt), families=["cluttered-easy"], episodes=2, workers=1)
    assert [r["termination"] for r in onnx_run.records] == [r["termination"] for r in torch_run.records]
    for a, b in zip(torch_run.records, onnx_run.records):
        np.testing.assert_allclose(b["path"][:, :2], a["path"][:, :2], atol=1e-3)
    assert onnx_run.meta["settings"]["runtime"] == "onnx" and torch_run.meta["settings"]["runtime"] == "torch"
    assert onnx_run.meta["evaluation_key"] != torch_run.meta["evaluation_key"]
    with pytest.raises(NavcmpoError, match="plans with steps 2, asked for 3"):  # refused before any episode
        run_benchmark(onnx_cfg, str(ckpt), families=["cluttered-easy"], episodes=1, workers=1, plan={"steps": 3})


def test_the_server_plans_with_onnx_runtime(exported):
    from navcmpo.serve import load_service

    ckpt, out, _ = exported
    service = load_service(ckpt, export=out, threads=1)
    service.reset({"batch_size": 2})
    obs = _obs(2, seed=1)
    reply = service.step(obs["rgb"][:, -1], obs["depth"], obs["goal"])  # odometry estimated, grid built
    assert np.asarray(reply["all_trajectory"]).shape == (2, 4, 24, 3) and np.asarray(reply["all_values"]).shape == (2, 4)


def test_a_foreign_incomplete_or_mixed_export_is_refused_in_one_line(exported, tmp_path):
    from navcmpo.export.runtime import load_onnx_planner

    ckpt, out, _ = exported
    other = _checkpoint(tmp_path / "other", seed=1)
    with pytest.raises(NavcmpoError, match="exported from another checkpoint"):
        load_onnx_planner(other, out)
    with pytest.raises(NavcmpoError, match="no export.json"):
        load_onnx_planner(ckpt, tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(out, broken)
    (broken / "chain.onnx").unlink()
    with pytest.raises(NavcmpoError, match="chain.onnx is missing"):
        load_onnx_planner(ckpt, broken)
    mixed = tmp_path / "mixed"
    shutil.copytree(out, mixed)
    doc = json.loads((mixed / "export.json").read_text())
    doc["opset"] = 17
    (mixed / "export.json").write_text(json.dumps(doc))
    with pytest.raises(NavcmpoError, match="opset 18, the manifest says 17"):
        load_onnx_planner(ckpt, mixed)
    with pytest.raises(NavcmpoError, match="has no int8 encoder"):
        load_onnx_planner(ckpt, out, int8=True)


def test_export_refuses_bad_input_and_keeps_what_is_there(exported, tmp_path):
    from typer.testing import CliRunner

    from navcmpo_cli.main import app

    ckpt, out, _ = exported
    runner = CliRunner()
    before = sorted(p.name for p in out.iterdir())
    result = runner.invoke(app, ["export", "--policy", str(ckpt), "--out", str(out)])
    assert result.exit_code == 2 and "is not empty; pass --overwrite" in result.output
    assert sorted(p.name for p in out.iterdir()) == before
    ddpm = _checkpoint(tmp_path / "navdp", sets=["generator.method=navdp"])
    result = runner.invoke(app, ["export", "--policy", str(ddpm), "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and "DDPM chain" in result.output and not (tmp_path / "x").exists()
    result = runner.invoke(app, ["eval", "--policy", str(ckpt), "--runtime", "onnx", "--out", str(tmp_path / "e.h5")])
    assert result.exit_code == 2 and "--export DIR" in result.output


def test_without_the_extra_the_install_line_is_named(monkeypatch, tmp_path):
    import builtins

    from navcmpo.export.manifest import require_onnx

    real = builtins.__import__

    def no_ort(name, *args, **kwargs):
        if name.startswith("onnxruntime"):
            raise ImportError("no onnxruntime", name="onnxruntime")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ort)
    with pytest.raises(NavcmpoError, match=r"pip install 'navcmpo\[onnx\]'"):
        require_onnx()
