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


def test_one_scene_file_uses_every_worker_and_gives_the_same_arrays(tmp_path):
    from tests.data.test_data_build import arrays, assert_same

    room = write_room(tmp_path / "room.ply")
    # one file, no families: the episodes of the one scene are the unit of work, spread over both workers
    sets = {"data": {"families": [], "episodes_per_scene": 1, "max_frames_per_episode": 8},
            "scene_files": {"paths": [str(room)], "episodes": 5}}
    one = build_dataset(load_config("tiny", values=sets), tmp_path / "one.zarr", progress=False)
    two = build_dataset(load_config("tiny", values={**sets, "data": {**sets["data"], "workers": 2}}),
                        tmp_path / "two.zarr", progress=False)
    assert_same(arrays(one), arrays(two))
    g = zarr.open_group(str(two), mode="r")
    assert g["episodes/scene"][:].tolist() == [0] * 5  # scene_files.episodes, not data.episodes_per_scene
    assert len({tuple(s) for s in g["episodes/start"][:].round(2).tolist()}) == 5  # each episode its own seed


KILL_MID_SCENE = """
import os, sys
from navcmpo.config import load_config
from navcmpo.data import build, episode_store

build.FLUSH_EVERY = 2
original = episode_store.EpisodeWriter._set_progress

def dying(self, progress):
    if progress["episodes"] == 4:  # the second flush inside the scene: its episodes are written, not counted
        os._exit(9)
    original(self, progress)

episode_store.EpisodeWriter._set_progress = dying
build.build_dataset(load_config("tiny", values={"data": {"families": [], "max_frames_per_episode": 6},
                                                "scene_files": {"paths": [sys.argv[2]], "episodes": 5}}),
                    sys.argv[1], progress=False)
"""


def test_a_build_killed_inside_a_scene_resumes_to_the_same_arrays(tmp_path):
    import subprocess
    import sys

    from navcmpo import artifacts as A
    from tests.data.test_data_build import arrays, assert_same

    room = write_room(tmp_path / "room.ply")
    path = tmp_path / "killed.zarr"
    proc = subprocess.run([sys.executable, "-c", KILL_MID_SCENE, str(path), str(room)], capture_output=True, text=True)
    assert proc.returncode == 9, proc.stderr
    progress = zarr.open_group(str(A.partial_path(path)), mode="r").attrs["build_progress"]
    assert (progress["scenes"], progress["episodes"]) == (1, 2)  # the scene is recorded, 2 of its 5 episodes
    cfg = load_config("tiny", values={"data": {"families": [], "max_frames_per_episode": 6},
                                      "scene_files": {"paths": [str(room)], "episodes": 5}})
    resumed = build_dataset(cfg, path, resume=True, progress=False)
    assert_same(arrays(resumed), arrays(build_dataset(cfg, tmp_path / "full.zarr", progress=False)))
