"""`data build --scene-file`: a store from a mesh scene that labels and trains like a procedural one."""

import json

import numpy as np
import zarr
from typer.testing import CliRunner

from navcmpo.config import load_config
from navcmpo.data.build import build_dataset
from navcmpo.data.labels import label_store
from navcmpo.sim.scenes import SceneSpec
from navcmpo.train.stage1 import train_stage1
from navcmpo_cli.main import app
from tests.sim.rooms import write_room

runner = CliRunner()


def test_build_label_train_on_a_mesh_scene(tmp_path):
    room = write_room(tmp_path / "room.ply")
    out = tmp_path / "ep.zarr"
    result = runner.invoke(app, ["data", "build", "--preset", "tiny", "--scene-file", str(room), "--out", str(out),
                                 "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "1 scenes, 2 episodes" in result.output
    g = zarr.open_group(str(out), mode="r")
    attrs = dict(g["scenes/0"].attrs)
    assert attrs["family"] == "custom" and attrs["source"]["file"] == "room.ply"
    assert attrs["source"]["options"]["up"] == "z" and len(attrs["source"]["sha256"]) == 64
    assert SceneSpec.from_json(attrs["spec"]).source == attrs["source"]
    assert g["episodes/success"][:].all() and g["scenes/0/points"].shape[0] > 1000
    assert (tmp_path / "navcmpo-scene-cache").is_dir()  # the prepared geometry, next to the store
    info = runner.invoke(app, ["data", "info", str(out)])
    assert "scene 0: custom, file room.ply" in info.output and "navcmpo.scene_file" in info.output
    doc = json.loads(runner.invoke(app, ["data", "info", str(out), "--json"]).output)
    assert doc["scene_files"][0]["sha256"] == attrs["source"]["sha256"]
    cfg = load_config("tiny", overrides=["stage1.iters=1", "stage1.threads=1"])
    label_store(out, cfg, progress=False)
    labels = zarr.open_group(str(out / "labels"), mode="r")
    assert labels["opp"].shape[0] == g["frames/rgb"].shape[0] and np.isfinite(labels["critic_aug"][:]).all()
    assert labels["opp"][:].min() < 2.0  # walls and furniture are near: the points came from the mesh
    ckpt = train_stage1(cfg, out, tmp_path / "ckpt", progress=False)
    assert (ckpt / "model.safetensors").is_file()


def test_build_mixes_families_and_files_and_is_deterministic(tmp_path):
    room = write_room(tmp_path / "room.ply")
    cfg = load_config("tiny", values={"scene_files": {"paths": [str(room)]}})
    a = build_dataset(cfg, tmp_path / "a.zarr", progress=False)
    b = build_dataset(cfg, tmp_path / "b.zarr", progress=False)
    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    assert [dict(ga[f"scenes/{k}"].attrs)["family"] for k in range(2)] == ["cluttered-easy", "custom"]
    assert np.array_equal(ga["frames/rgb"][:], gb["frames/rgb"][:])
    assert np.array_equal(ga["frames/pose"][:], gb["frames/pose"][:])


def test_bad_scene_files_leave_nothing(tmp_path):
    for args, fragment in [(["--scene-file", str(tmp_path / "none.obj")], "none.obj does not exist"),
                           (["--scene-file", str(write_room(tmp_path / "r.ply")), "--scale", "0.05"], "--scale"),
                           (["--scene-file", str(tmp_path / "r.ply"), "--up", "x"], "scene_files.up"),
                           (["--scene-file", str(tmp_path / "r.ply"), "--obstacle-band", "0.1"], "--obstacle-band")]:
        result = runner.invoke(app, ["data", "build", "--preset", "tiny", "--out", str(tmp_path / "o.zarr"), *args])
        assert result.exit_code == 2, result.output
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], result.output
        assert not (tmp_path / "o.zarr").exists() and not (tmp_path / "o.zarr.partial").exists()
