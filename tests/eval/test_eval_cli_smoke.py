"""End to end on the tiny preset: eval (expert, a checkpoint, a sweep) and profile."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from navcmpo_cli.main import app

runner = CliRunner()


def _non_timing(summary: dict) -> dict:
    drop = lambda block: {k: v for k, v in block.items() if k != "latency_ms"}  # noqa: E731
    return {**summary, "families": {f: drop(b) for f, b in summary["families"].items()}, "average": drop(summary["average"])}


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A random-weight navcmp checkpoint of the tiny preset (the eval does not care how good it is)."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy

    torch.manual_seed(0)
    cfg = load_config("tiny")
    stats = {"delta_mean": [0.1, 0.0, 0.0], "delta_std": [0.02, 0.02, 0.05]}
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "navcmp", build_policy(cfg, stats), cfg, stats)


def test_eval_expert_writes_both_files_and_prints_the_table(tmp_path):
    from navcmpo.artifacts import read_json
    from navcmpo.eval.results import read_results

    out = tmp_path / "r.h5"
    result = runner.invoke(app, ["eval", "--policy", "straight", "--preset", "tiny", "--episodes", "2",
                                 "--out", str(tmp_path / "straight.h5")])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["eval", "--policy", "expert", "--preset", "tiny", "--episodes", "2", "--out", str(out),
                                 "--plot", str(tmp_path / "maps"), "--plot-with", str(tmp_path / "straight.h5"),
                                 "--table-with", str(tmp_path / "straight.json")])
    assert result.exit_code == 0, result.output
    rows = [line.split()[0] for line in result.output.splitlines() if line.startswith(("straight ", "expert "))]
    assert rows == ["straight", "expert"]  # the other run's row first, as in the paper's table
    assert "Average SR / SPL" in result.output and "expert" in result.output
    summary = read_json(tmp_path / "r.json", "navcmpo.eval_summary")
    assert summary["families"]["cluttered-easy"]["sr"] == 1.0 and summary["method"] is None
    records, attrs = read_results(out)
    assert len(records) == 2 and attrs["policy"] == "expert"
    assert summary["id"] == attrs["id"] and summary["producer"] == attrs["producer"]  # the summary names its results file
    assert len(list((tmp_path / "maps").glob("episode_*.png"))) == 2


def test_eval_checkpoint_twice_gives_the_same_summary(tmp_path, tiny_checkpoint, deterministic):
    from navcmpo.eval.results import read_results

    docs = []
    for name in ("a", "b"):
        args = ["eval", "--policy", str(tiny_checkpoint), "--preset", "tiny", "--episodes", "1", "--seed", "3",
                "--set", "sim.max_episode_s=8", "--out", str(tmp_path / f"{name}.h5")]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        docs.append(json.loads((tmp_path / f"{name}.json").read_text()))
    assert docs[0]["method"] == "navcmp" and docs[0]["settings"]["steps"] == 5 and docs[0]["settings"]["cgtr"] is True
    assert docs[0]["settings"]["threads"] >= 1 and docs[0]["settings"]["workers"] == 1
    assert _non_timing(docs[0]) == _non_timing(docs[1])
    assert docs[0]["average"]["latency_ms"] > 0
    (ra,), _ = read_results(tmp_path / "a.h5")
    (rb,), _ = read_results(tmp_path / "b.h5")
    assert ra["path_length"] > 0.1 and len(ra["path"]) > 10  # the policy drove somewhere
    np.testing.assert_array_equal(ra["path"], rb["path"])


def test_eval_steps_sweep_writes_runs_and_the_plot(tmp_path, tiny_checkpoint):
    args = ["eval", "--policy", str(tiny_checkpoint), "--preset", "tiny", "--episodes", "1", "--sweep", "steps=1,2",
            "--set", "sim.max_episode_s=3", "--out", str(tmp_path / "s.h5"), "--plot", str(tmp_path / "fig")]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in tmp_path.glob("s_*.h5"))
    assert names == ["s_steps1_cgtr.h5", "s_steps1_nocgtr.h5", "s_steps2_cgtr.h5", "s_steps2_nocgtr.h5"]
    assert (tmp_path / "fig" / "sweep_steps.png").stat().st_size > 1000
    assert "with CGTR steps=2" in result.output and "w/o CGTR steps=1" in result.output


def test_profile_methods_on_tiny(tmp_path):
    from navcmpo.artifacts import open_h5, read_json

    out = tmp_path / "p.h5"
    result = runner.invoke(app, ["profile", "--method", "navcmp", "--method", "navdp", "--preset", "tiny",
                                 "--repeats", "3", "--out", str(out)])
    assert result.exit_code == 0, result.output
    doc = read_json(tmp_path / "p.json", "navcmpo.profile")
    assert doc["device"] == "cpu" and doc["threads"] >= 1
    first, second = doc["policies"]
    assert (first["method"], first["steps"], first["cgtr"]) == ("navcmp", 5, True)
    assert (second["method"], second["steps"], second["cgtr"]) == ("navdp", 10, False)
    assert first["ratio_to_first"] == 1.0 and second["ratio_to_first"] > 0
    for p in doc["policies"]:
        assert p["p10_ms"] <= p["median_ms"] <= p["p90_ms"]
        assert set(p["breakdown_ms"]) >= {"encode", "generate", "cgtr", "rank", "generate_per_step"}
    assert second["breakdown_ms"]["cgtr"] == 0.0 and first["breakdown_ms"]["cgtr"] > 0
    with open_h5(out, "navcmpo.profile") as f:
        assert f["policies/0/latency_ms"].shape == (3,) and f["policies/0/generate_steps"].shape == (3, 5)


def test_profile_a_checkpoint(tmp_path, tiny_checkpoint):
    result = runner.invoke(app, ["profile", "--policy", str(tiny_checkpoint), "--preset", "tiny", "--repeats", "2",
                                 "--steps", "2", "--out", str(tmp_path / "p.h5")])
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["policies"][0]["steps"] == 2 and doc["policies"][0]["name"] == str(tiny_checkpoint)
