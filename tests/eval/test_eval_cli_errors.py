import pytest
from typer.testing import CliRunner

from navcmpo_cli.main import app

runner = CliRunner()


def _one_line_error(result, *fragments):
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for f in fragments:
        assert f in lines[0], lines[0]


@pytest.mark.parametrize("args, fragments", [
    (["--scene", "mars"], ["unknown scene family 'mars'", "home"]),
    (["--scene", "home,mars"], ["unknown scene family 'mars'"]),
    (["--episodes", "0"], ["--episodes 0"]),
    (["--sweep", "gamma=1"], ["--sweep"]),
])
def test_eval_bad_input(tmp_path, args, fragments):
    result = runner.invoke(app, ["eval", "--policy", "expert", "--preset", "tiny", "--out", str(tmp_path / "r.h5"), *args])
    _one_line_error(result, *fragments)
    assert not (tmp_path / "r.h5").exists()


def test_eval_checkpoint_dir_without_model(tmp_path):
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "config.json").write_text("{}")
    result = runner.invoke(app, ["eval", "--policy", str(tmp_path / "ckpt"), "--preset", "tiny", "--out", str(tmp_path / "r.h5")])
    _one_line_error(result, "no model.safetensors")
    result = runner.invoke(app, ["eval", "--policy", str(tmp_path / "nowhere"), "--preset", "tiny", "--out", str(tmp_path / "r.h5")])
    _one_line_error(result, "no such checkpoint directory")


def test_eval_refuses_to_overwrite_before_running(tmp_path):
    (tmp_path / "r.h5").write_text("old")
    result = runner.invoke(app, ["eval", "--policy", "expert", "--preset", "tiny", "--out", str(tmp_path / "r.h5")])
    _one_line_error(result, "--overwrite")
    assert (tmp_path / "r.h5").read_text() == "old"


def test_profile_bad_input(tmp_path):
    out = ["--preset", "tiny", "--out", str(tmp_path / "p.h5")]
    _one_line_error(runner.invoke(app, ["profile", *out]), "nothing to profile")
    _one_line_error(runner.invoke(app, ["profile", "--method", "nope", *out]), "unknown method 'nope'")
    _one_line_error(runner.invoke(app, ["profile", "--method", "navcmp", "--device", "tpu", *out]), "unknown device")


def test_dry_run_prints_the_eval_config():
    result = runner.invoke(app, ["eval", "--policy", "expert", "--preset", "tiny", "--episodes", "3", "--seed", "7", "--dry-run"])
    assert result.exit_code == 0, result.output
    assert "episodes: 3" in result.output and "seed: 7" in result.output
    result = runner.invoke(app, ["eval", "--policy", "expert", "--scene", "home,commercial", "--dry-run"])
    assert result.exit_code == 0 and "families:\n  - home\n  - commercial\n" in result.output, result.output


CKPT = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "models" / "fixtures" / "ckpt_tiny_navcmp_v1")


@pytest.mark.parametrize("args, fragments", [
    (["--candidates", "0"], ["--candidates 0: must be a whole number of at least 1"]),
    (["--steps", "-1"], ["--steps -1: must be a whole number of at least 1"]),
    (["--eta", "-1"], ["--eta -1.0: must be at least 0"]),
    (["--fallback", "inf"], ["--fallback inf: must be a finite number"]),
    (["--guard-margin", "-0.1"], ["--guard-margin -0.1: must be at least 0"]),
    (["--set", "plan.eta=nan"], ["plan.eta", "finite"]),
    (["--set", "plan.delta=0"], ["plan.delta"]),
    (["--odometry", "guess"], ["eval.odometry"]),
])
def test_eval_refuses_out_of_range_plan_settings_before_running(tmp_path, args, fragments):
    result = runner.invoke(app, ["eval", "--policy", CKPT, "--preset", "tiny", "--episodes", "1",
                                 "--out", str(tmp_path / "r.h5"), *args])
    _one_line_error(result, *fragments)
    assert not (tmp_path / "r.h5").exists()


def test_profile_and_aggregate_refuse_out_of_range_plan_settings(tmp_path):
    out = ["--preset", "tiny", "--out", str(tmp_path / "p.h5")]
    _one_line_error(runner.invoke(app, ["profile", "--method", "navcmp", "--candidates", "0", *out]), "--candidates 0")
    _one_line_error(runner.invoke(app, ["profile", "--policy", CKPT, "--steps", "-2", *out]), "--steps -2")
    result = runner.invoke(app, ["data", "aggregate", "--data", str(tmp_path / "none.zarr"), "--policy", CKPT,
                                 "--out", str(tmp_path / "a.zarr"), "--preset", "tiny", "--candidates", "0"])
    _one_line_error(result, "aggregate.candidates")
