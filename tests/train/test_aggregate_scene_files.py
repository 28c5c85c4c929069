"""`data aggregate` on stores built from scene files: the recorded files, checked by content; moved ones found
with --scene-file; missing or edited ones refused in one line with nothing written."""

import shutil

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from navcmpo.config import load_config
from navcmpo_cli.main import app
from tests.sim.rooms import write_room

runner = CliRunner()


@pytest.fixture(scope="module")
def room_chain(tmp_path_factory):
    """(folder, room file, labelled store of the room and a procedural scene, checkpoint trained on it)."""
    from navcmpo.data.build import build_dataset
    from navcmpo.data.labels import label_store
    from navcmpo.train.stage1 import train_stage1

    tmp = tmp_path_factory.mktemp("agg_files")
    room = write_room(tmp / "room.ply")
    cfg = load_config("tiny", values={"scene_files": {"paths": [str(room)]}, "stage1": {"iters": 2}})
    store = build_dataset(cfg, tmp / "ep.zarr", progress=False)
    label_store(store, cfg, progress=False)
    return tmp, room, store, train_stage1(cfg, store, tmp / "ck", progress=False)


def _aggregate(store, ck, out, *extra):
    return runner.invoke(app, ["data", "aggregate", "--preset", "tiny", "--data", str(store), "--policy", str(ck),
                               "--out", str(out), "--episodes", "3", "--beta", "0", "--no-progress", *extra])


def _arrays(path):
    g = zarr.open_group(str(path), mode="r")
    return {k: g[k][:] for k in ("frames/rgb", "frames/pose", "frames/expert", "episodes/scene", "episodes/goal")}


def test_aggregation_drives_in_the_file_scene_alike_for_any_worker_count(room_chain, tmp_path):
    _, _, store, ck = room_chain
    runs = {}
    for w in (1, 2):
        result = _aggregate(store, ck, tmp_path / f"w{w}.zarr", "--workers", str(w),
                            "--set", "aggregate.families=[custom]")
        assert result.exit_code == 0, result.output
        runs[w] = _arrays(tmp_path / f"w{w}.zarr")
    for key in runs[1]:
        np.testing.assert_array_equal(runs[1][key], runs[2][key], err_msg=key)
    scenes = runs[1]["episodes/scene"]
    assert scenes[-3:].tolist() == [1, 1, 1]  # aggregate.families=[custom]: all three in the room (scene 1)
    assert len(runs[1]["frames/pose"]) > zarr.open_group(str(store), mode="r")["frames/pose"].shape[0]


def test_a_moved_file_is_refused_then_found_by_its_content(room_chain, tmp_path):
    tmp, room, store, ck = room_chain
    copy = tmp_path / "ep.zarr"
    shutil.copytree(store, copy)
    moved = tmp_path / "elsewhere" / "renamed.ply"
    moved.parent.mkdir()
    shutil.move(room, moved)
    try:
        result = _aggregate(copy, ck, tmp_path / "a.zarr")
        assert result.exit_code == 2, result.output
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and "room.ply is missing" in lines[0] and "--scene-file" in lines[0], result.output
        assert not (tmp_path / "a.zarr").exists() and not (tmp_path / "a.zarr.partial").exists()
        result = _aggregate(copy, ck, tmp_path / "a.zarr", "--scene-file", str(moved.parent))  # a folder is searched
        assert result.exit_code == 0, result.output
        source = dict(zarr.open_group(str(tmp_path / "a.zarr"), mode="r")["scenes/1"].attrs)["source"]
        assert source["path"] == str(moved.resolve())  # the next round finds it without the option
    finally:
        shutil.move(moved, room)


def test_an_edited_file_is_refused_with_nothing_written(room_chain, tmp_path):
    tmp, room, store, ck = room_chain
    edited = tmp_path / "room.ply"
    write_room(edited, offset=(0.5, 0.0, 0.0))  # same name, other content
    original = room.read_bytes()
    room.write_bytes(edited.read_bytes())
    try:
        for extra, fragment in (((), "room.ply was changed since the store was built"),
                                (("--scene-file", str(edited)), "no --scene-file given has its content")):
            result = _aggregate(store, ck, tmp_path / "b.zarr", *extra)
            assert result.exit_code == 2 and fragment in result.output, result.output
            assert len(result.output.strip().splitlines()) == 1
    finally:
        room.write_bytes(original)
    assert not (tmp_path / "b.zarr").exists() and not (tmp_path / "b.zarr.partial").exists()
    result = _aggregate(store, ck, tmp_path / "b.zarr", "--set", "aggregate.families=[home]")
    assert result.exit_code == 2 and "no scene of aggregate.families home" in result.output
