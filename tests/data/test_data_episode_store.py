"""The one episodes-store writer: columns checked, copy + extend of a built store, resume after a kill."""

import shutil

import numpy as np
import pytest
import zarr

from navcmpo import artifacts as A
from navcmpo.data.episode_store import EXTERNAL, LAYOUT, SIM, EpisodeWriter, column_names
from navcmpo.data.labels import label_store
from navcmpo.errors import ArtifactError


def episode_of(root, e: int) -> tuple[dict, dict, np.ndarray]:
    """Episode `e` of a built store as append_episode arguments (frames, episode row, trace)."""
    lo, n = int(root["episodes/frame_start"][e]), int(root["episodes/num_frames"][e])
    frames = {k: root[f"frames/{k}"][lo : lo + n] for k in ("rgb", "depth", "pose", "expert", "time")}
    rows = np.flatnonzero(root["trace/episode"][:] == e)
    frames["trace_index"] = root["frames/trace_index"][lo : lo + n] - rows[0]
    episode = {k: root[f"episodes/{k}"][e] for k in ("scene", "goal", "start", "success", "recovery", "termination",
                                                      "geodesic", "beta")}
    return frames, episode, root["trace/pose"][rows]


def test_column_sets_follow_the_layout_table():
    sim, ext = set(column_names(SIM)), set(column_names(EXTERNAL))
    core = {n for n, c in LAYOUT.items() if c.origin == "core"}
    assert core <= sim & ext and "frames/expert" in sim - ext and "episodes/source" in ext - sim


def test_extend_copies_a_built_store_and_appends(tmp_path, tiny_store, tiny_cfg):
    src = tmp_path / "src.zarr"
    shutil.copytree(tiny_store, src)
    shutil.rmtree(src / "labels", ignore_errors=True)
    label_store(src, tiny_cfg)
    old = zarr.open_group(str(src), mode="r")
    n, e = old["frames/pose"].shape[0], old["episodes/scene"].shape[0]
    writer = EpisodeWriter.extend(src, tmp_path / "agg.zarr", tiny_cfg)
    assert writer.progress == {"scenes": 1, "frames": n, "episodes": e, "trace": old["trace/pose"].shape[0]}
    frames, episode, trace = episode_of(old, 1)
    assert writer.append_episode(frames, episode, trace) == e  # in the existing scene 0
    k = writer.add_scene(old["scenes/0/points"][:], dict(old["scenes/0"].attrs))
    assert writer.append_episode(frames, {**episode, "scene": k}, trace) == e + 1
    out = writer.commit()

    new = A.open_zarr(out, "navcmpo.episodes")
    assert "labels" not in dict(new.groups())  # the source's labels do not cover the new frames
    assert new.attrs["parents"][0]["id"] == old.attrs["id"] and new.attrs["counts"]["episodes"] == e + 2
    m = len(frames["pose"])
    np.testing.assert_array_equal(new["frames/rgb"][:n], old["frames/rgb"][:])
    np.testing.assert_array_equal(new["frames/rgb"][n:], np.concatenate([frames["rgb"]] * 2))
    np.testing.assert_array_equal(new["frames/episode"][n:], np.repeat([e, e + 1], m))
    np.testing.assert_array_equal(new["episodes/frame_start"][e:], [n, n + m])
    np.testing.assert_array_equal(new["episodes/scene"][e:], [episode["scene"], 1])
    # trace_index still points at each frame's own pose
    np.testing.assert_array_equal(new["trace/pose"][:][new["frames/trace_index"][:]], new["frames/pose"][:])


def test_append_refuses_other_columns_and_unknown_scenes(tmp_path, tiny_store, tiny_cfg):
    old = zarr.open_group(str(tiny_store), mode="r")
    writer = EpisodeWriter.extend(tiny_store, tmp_path / "x.zarr", tiny_cfg)
    frames, episode, trace = episode_of(old, 0)
    with pytest.raises(ValueError, match=r"missing \['expert'\]"):
        writer.append_episode({k: v for k, v in frames.items() if k != "expert"}, episode, trace)
    with pytest.raises(ValueError, match="needs a trace"):
        writer.append_episode(frames, episode)
    with pytest.raises(ValueError, match="add_scene first"):
        writer.append_episode(frames, {**episode, "scene": 5}, trace)
    writer.abort()
    assert not A.partial_path(tmp_path / "x.zarr").exists()


def test_extension_resumes_at_the_last_flush(tmp_path, tiny_store, tiny_cfg):
    old = zarr.open_group(str(tiny_store), mode="r")
    out = tmp_path / "agg.zarr"
    frames, episode, trace = episode_of(old, 0)
    writer = EpisodeWriter.extend(tiny_store, out, tiny_cfg)
    writer.append_episode(frames, episode, trace)
    writer.flush()
    flushed = writer.progress
    writer.add_scene(np.zeros((0, 3)), {"family": "cluttered-easy"})
    writer.append_episode(frames, episode, trace)  # never flushed: a kill here loses this episode only
    with pytest.raises(ArtifactError, match="--resume"):
        EpisodeWriter.extend(tiny_store, out, tiny_cfg)
    again = EpisodeWriter.extend(tiny_store, out, tiny_cfg, resume=True)
    assert again.resumed and again.progress == flushed
    done = zarr.open_group(str(again.commit()), mode="r")
    assert done["frames/pose"].shape[0] == flushed["frames"] and len(list(done["scenes"].groups())) == 1


def test_extending_a_store_older_than_the_beta_column_gives_its_rows_the_default(tiny_store, tiny_cfg, tmp_path):
    old = tmp_path / "old.zarr"
    shutil.copytree(tiny_store, old)
    shutil.rmtree(old / "labels", ignore_errors=True)
    del zarr.open_group(str(old), mode="a")["episodes"]["beta"]  # as a store written before the column
    n = zarr.open_group(str(old), mode="r")["episodes/goal"].shape[0]
    writer = EpisodeWriter.extend(old, tmp_path / "new.zarr", tiny_cfg)
    frames, episode, trace = episode_of(zarr.open_group(str(tiny_store), mode="r"), 0)
    writer.append_episode(frames, {**episode, "beta": 0.25}, trace)
    root = zarr.open_group(str(writer.commit()), mode="r")
    np.testing.assert_array_equal(root["episodes/beta"][:], [1.0] * n + [0.25])
