import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

import navcmpo

from navcmpo_cli.main import app
from tests.test_artifacts import write_episodes

runner = CliRunner()

COMMANDS = [[], ["data"], ["data", "build"], ["data", "ingest"], ["data", "label"], ["data", "info"],
            ["train"], ["train", "stage1"], ["train", "stage2"], ["eval"], ["profile"], ["quickstart"], ["view"],
            ["reproduce"]]


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: " ".join(c) or "root")
def test_help_on_every_level(cmd):
    result = runner.invoke(app, [*cmd, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and f"navcmpo {navcmpo.__version__}" in result.output


def test_help_does_not_import_heavy_modules():
    code = ("import sys; from navcmpo_cli.main import app\n"
            "heavy = [m for m in ('torch', 'pybullet', 'transformers', 'zarr', 'h5py', 'rerun') if m in sys.modules]\n"
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""


def test_info_describes_a_store(tmp_path, tiny_cfg):
    path = tmp_path / "ep.zarr"
    write_episodes(path, tiny_cfg.to_dict())
    result = runner.invoke(app, ["data", "info", str(path)])
    assert result.exit_code == 0, result.output
    assert "navcmpo.episodes v1" in result.output and "frames/rgb" in result.output
    result = runner.invoke(app, ["data", "info", str(path), "--json"])
    assert json.loads(result.output)["counts"]["frames"] == 5


@pytest.mark.parametrize("make", ["missing", "textfile", "emptydir", "partial"])
def test_info_refuses_bad_input(tmp_path, tiny_cfg, make):
    path = tmp_path / "x.zarr"
    if make == "textfile":
        path.write_text("not an artifact")
    elif make == "emptydir":
        path.mkdir()
    elif make == "partial":
        write_episodes(path, tiny_cfg.to_dict(), commit=False)
    result = runner.invoke(app, ["data", "info", str(path)])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0]
    assert "Traceback" not in result.output


def test_info_folds_numbered_arrays():
    from navcmpo_cli.data import _array_rows

    arrays = {f"scenes/{k}/points": {"dtype": "float32", "ndim": 2, "shape": [10 * (k + 1), 3]} for k in range(3)}
    arrays["frames/rgb"] = {"dtype": "uint8", "ndim": 4, "shape": [5, 8, 8, 3]}
    assert _array_rows(arrays) == [("frames/rgb", "uint8", "5x8x8x3"),
                                   ("scenes/*/points", "float32", "3 arrays, 10..30x3")]
