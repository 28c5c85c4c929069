"""`navcmpo train stage2` from the command line; its checkpoint evaluates and profiles as method navcmpo."""

import json

from typer.testing import CliRunner

from navcmpo_cli.main import app

runner = CliRunner()


def test_cli_fine_tunes_resumes_and_the_checkpoint_evaluates_and_profiles(tiny_init, tmp_path):
    out = tmp_path / "s2"
    args = ["train", "stage2", "--init", str(tiny_init), "--robot", "go2", "--out", str(out), "--preset", "tiny",
            "--device", "cpu", "--envs", "2", "--steps-per-env", "4", "--set", "stage2.async_envs=true"]
    res = runner.invoke(app, [*args, "--iters", "1"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, [*args, "--iters", "2", "--resume", "--no-bc", "--no-critic-update"])
    assert res.exit_code == 2 and "other stage2 settings" in res.output  # an ablation is another run
    res = runner.invoke(app, [*args, "--iters", "2", "--resume"])
    assert res.exit_code == 0, res.output
    assert [json.loads(ln)["iter"] for ln in (out / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    res = runner.invoke(app, ["eval", "--policy", str(out), "--preset", "tiny", "--episodes", "1", "--robot", "go2",
                              "--out", str(tmp_path / "e.h5"), "--plot", str(tmp_path / "plots")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "e.json").read_text())["method"] == "navcmpo"
    assert (tmp_path / "plots" / "stage2_curves.png").is_file()
    res = runner.invoke(app, ["profile", "--policy", str(out), "--preset", "tiny", "--out", str(tmp_path / "p.h5")])
    assert res.exit_code == 0 and "navcmpo" in res.output, res.output


def test_cli_stage2_errors_are_one_line(tiny_init, tmp_path):
    res = runner.invoke(app, ["train", "stage2", "--init", str(tiny_init), "--robot", "spot", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "unknown robot 'spot'; valid: dingo, go2" in res.output
    res = runner.invoke(app, ["train", "stage2", "--init", str(tmp_path / "none"), "--out", str(tmp_path / "o"),
                              "--preset", "tiny"])
    assert res.exit_code == 2 and "no such checkpoint directory" in res.output
    res = runner.invoke(app, ["train", "stage2", "--init", str(tiny_init), "--out", str(tmp_path / "o"), "--preset", "tiny",
                              "--no-bc", "--dry-run"])
    assert res.exit_code == 0 and "bc: false" in res.output


def test_cli_fine_tunes_in_a_scene_from_a_file_and_records_it(tiny_init, tmp_path):
    from tests.sim.rooms import write_room

    room = write_room(tmp_path / "room.ply")
    out = tmp_path / "s2f"
    res = runner.invoke(app, ["train", "stage2", "--init", str(tiny_init), "--out", str(out), "--preset", "tiny",
                              "--device", "cpu", "--envs", "1", "--steps-per-env", "3", "--iters", "1",
                              "--set", "stage2.families=[]", "--scene-file", str(room)])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "config.json").read_text())
    assert any(p.get("path", "").endswith("room.ply") for p in doc["parents"]), doc["parents"]
    bad = runner.invoke(app, ["train", "stage2", "--init", str(tiny_init), "--out", str(tmp_path / "x"), "--preset",
                              "tiny", "--scene-file", str(tmp_path / "missing.obj")])
    assert bad.exit_code == 2 and "missing.obj" in bad.output and not (tmp_path / "x").exists()
