"""`navcmpo train stage1` from the command line on the tiny store."""

import json

from typer.testing import CliRunner

from navcmpo_cli.main import app


def test_cli_trains_and_resumes(labelled_tiny, tmp_path):
    runner = CliRunner()
    out = tmp_path / "ckpt"
    args = ["train", "stage1", "--data", str(labelled_tiny), "--method", "mp1", "--out", str(out), "--preset", "tiny",
            "--device", "cpu", "--batch-size", "4"]
    res = runner.invoke(app, [*args, "--iters", "2"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "config.json").read_text())["method"] == "mp1"
    res = runner.invoke(app, [*args, "--iters", "3", "--resume"])
    assert res.exit_code == 0, res.output
    assert [json.loads(ln)["iter"] for ln in (out / "metrics.jsonl").read_text().splitlines()][-1] == 3


def test_cli_errors_are_one_line(labelled_tiny, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["train", "stage1", "--data", str(tmp_path / "none.zarr"), "--method", "navcmp",
                              "--out", str(tmp_path / "o"), "--preset", "tiny"])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = runner.invoke(app, ["train", "stage1", "--data", str(labelled_tiny), "--method", "bogus", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "unknown method" in res.output
    res = runner.invoke(app, ["train", "stage1", "--data", str(labelled_tiny), "--method", "navcmp", "--out",
                              str(tmp_path / "o"), "--preset", "tiny", "--no-opp", "--dry-run"])
    assert res.exit_code == 0 and "opp: false" in res.output
