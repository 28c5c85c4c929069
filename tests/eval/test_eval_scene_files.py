"""`navcmpo eval --scene-file`: the benchmark in a mesh scene (family custom), its records, table and maps."""

import json

from typer.testing import CliRunner

from navcmpo.config import load_config
from navcmpo.eval.benchmark import run_benchmark
from navcmpo.eval.results import read_results
from navcmpo_cli.main import app
from tests.sim.rooms import write_room

runner = CliRunner()


def test_eval_expert_on_a_mesh_scene(tmp_path):
    room = write_room(tmp_path / "room.ply")
    out = tmp_path / "ev.h5"
    result = runner.invoke(app, ["eval", "--policy", "expert", "--preset", "tiny", "--scene-file", str(room),
                                 "--episodes", "3", "--out", str(out), "--plot", str(tmp_path / "maps")])
    assert result.exit_code == 0, result.output
    assert "custom SR / SPL" in result.output and "100.0 / " in result.output
    records, attrs = read_results(out)
    assert attrs["families"] == ["custom"] and len(records) == 3
    assert {r["scene_name"] for r in records} == {"room.ply"} and all(r["success"] for r in records)
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["families"]["custom"]["episodes"] == 3
    assert any(p["schema"] == "navcmpo.scene_file" for p in summary["parents"])
    assert len(list((tmp_path / "maps").glob("episode_*_custom.png"))) == 3


def test_episode_sets_of_files_are_deterministic_and_span_the_room(tmp_path):
    room = write_room(tmp_path / "room.ply")
    cfg = load_config("tiny", values={"eval": {"families": [], "episodes": 6},
                                      "scene_files": {"paths": [str(room)]}})
    a = run_benchmark(cfg, "straight", scene_cache=tmp_path / "cache")
    b = run_benchmark(cfg, "straight", scene_cache=tmp_path / "cache")
    assert [r["start"].tolist() for r in a.records] == [r["start"].tolist() for r in b.records]
    assert [r["success"] for r in a.records] == [r["success"] for r in b.records]
    assert all(r["family"] == "custom" and r["termination"] != "error" for r in a.records)


def test_eval_bad_scene_file_is_one_line(tmp_path):
    result = runner.invoke(app, ["eval", "--policy", "expert", "--preset", "tiny", "--scene-file",
                                 str(tmp_path / "gone.glb"), "--out", str(tmp_path / "r.h5")])
    assert result.exit_code == 2 and "gone.glb does not exist" in result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "r.h5").exists()
