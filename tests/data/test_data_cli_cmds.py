import zarr
from typer.testing import CliRunner

from navcmpo_cli.main import app
from tests.data.test_data_ingest import make_v01

runner = CliRunner()


def test_ingest_then_label_on_the_command_line(tmp_path):
    src = make_v01(tmp_path / "src")
    out = tmp_path / "cli.zarr"
    result = runner.invoke(app, ["data", "ingest", str(src), "--format", "navdp-v0.1", "--out", str(out),
                                 "--preset", "tiny", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "2 episodes, 11 frames" in result.output and "skipped 1 frames" in result.output
    assert "rgb/2.jpg" in result.output
    strict = runner.invoke(app, ["data", "ingest", str(src), "-f", "navdp-v0.1", "-o", str(tmp_path / "s.zarr"),
                                 "--preset", "tiny", "--strict"])
    assert strict.exit_code == 2 and "rgb/2.jpg" in strict.output
    label = ["data", "label", str(out), "--preset", "tiny", "--augment", "3", "--no-progress"]
    result = runner.invoke(app, label)
    assert result.exit_code == 0, result.output
    assert "labelled 11 frames" in result.output and "A=3" in result.output
    assert zarr.open_group(str(out / "labels"), mode="r")["traj_aug"].shape == (11, 3, 24, 3)
    again = runner.invoke(app, label)
    assert again.exit_code == 2 and "--overwrite" in again.output
    assert runner.invoke(app, [*label, "--overwrite"]).exit_code == 0


def test_label_dry_run_prints_the_config(tmp_path):
    result = runner.invoke(app, ["data", "label", str(tmp_path / "x.zarr"), "--preset", "tiny", "--workers", "2",
                                 "--dry-run"])
    assert result.exit_code == 0 and "workers: 2" in result.output
