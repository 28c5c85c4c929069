"""`data aggregate` (DAgger): new episodes driven by a checkpoint, labelled by the expert, resumable."""

import shutil

import numpy as np
import pytest
import zarr

from navcmpo.errors import NavcmpoError


@pytest.fixture(scope="module")
def tiny_ckpt(labelled_tiny, tmp_path_factory):
    from navcmpo.config import load_config
    from navcmpo.train.stage1 import train_stage1

    cfg = load_config("tiny", overrides=["stage1.iters=4"])
    return train_stage1(cfg, labelled_tiny, tmp_path_factory.mktemp("agg_ckpt") / "ck", progress=False)


def _cfg(**agg):
    from navcmpo.config import load_config

    return load_config("tiny", overrides=[f"aggregate.{k}={v}" for k, v in agg.items()])


def _arrays(path):
    root = zarr.open_group(str(path), mode="r")
    return {name: np.asarray(root[name][:]) for name in ("frames/pose", "frames/expert", "frames/episode",
                                                         "episodes/beta", "episodes/scene", "episodes/goal")}


def test_aggregate_appends_policy_episodes_labelled_by_the_expert(labelled_tiny, tiny_ckpt, tmp_path):
    from navcmpo.artifacts import open_zarr
    from navcmpo.train.aggregate import aggregate_store

    out = aggregate_store(_cfg(episodes=2, beta=0.0, max_frames_per_episode=6), labelled_tiny, tiny_ckpt,
                          tmp_path / "agg.zarr", progress=False)
    src, new = _arrays(labelled_tiny), _arrays(out)
    n = len(src["frames/pose"])
    for name in ("frames/pose", "frames/expert", "frames/episode"):  # the source's frames are kept as they were
        np.testing.assert_array_equal(new[name][:n], src[name])
    e0 = len(src["episodes/goal"])
    assert len(new["episodes/goal"]) == e0 + 2
    np.testing.assert_array_equal(new["episodes/beta"], [1.0] * e0 + [0.0, 0.0])
    assert set(np.unique(new["frames/episode"][n:])) == {e0, e0 + 1}
    # every new frame carries the expert's plan from its own pose: 24 waypoints starting near the robot
    assert len(new["frames/pose"]) > n and np.abs(new["frames/expert"][n:, 0, :2]).max() <= 0.15
    root = open_zarr(out, "navcmpo.episodes")
    assert "labels" not in dict(root.groups())  # stale labels are not copied; `data label` redoes them
    kinds = {p["schema"] for p in dict(root.attrs)["parents"]}
    assert kinds == {"navcmpo.episodes", "navcmpo.checkpoint"}


def test_aggregate_is_deterministic_and_resumes_to_the_same_arrays(labelled_tiny, tiny_ckpt, tmp_path, deterministic):
    from navcmpo.artifacts import partial_path
    from navcmpo.data.episode_store import EpisodeWriter
    from navcmpo.train.aggregate import aggregate_store

    cfg = _cfg(episodes=3, beta=0.5, max_frames_per_episode=5)
    whole = aggregate_store(cfg, labelled_tiny, tiny_ckpt, tmp_path / "a.zarr", progress=False)
    # a run killed after its first scene group: simulate by stopping the writer there
    calls = {"n": 0}
    real = EpisodeWriter.flush

    def die_after_first(self):
        real(self)
        calls["n"] += 1
        raise KeyboardInterrupt

    EpisodeWriter.flush = die_after_first
    try:
        with pytest.raises(KeyboardInterrupt):
            aggregate_store(cfg, labelled_tiny, tiny_ckpt, tmp_path / "b.zarr", progress=False)
    finally:
        EpisodeWriter.flush = real
    assert partial_path(tmp_path / "b.zarr").exists() and calls["n"] == 1
    resumed = aggregate_store(cfg, labelled_tiny, tiny_ckpt, tmp_path / "b.zarr", resume=True, progress=False)
    a, b = _arrays(whole), _arrays(resumed)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])


def test_aggregate_refuses_bad_inputs(labelled_tiny, tiny_store, tiny_ckpt, tmp_path):
    from navcmpo.train.aggregate import aggregate_store

    with pytest.raises(NavcmpoError, match=r"--beta 1.5: .*\[0, 1\]"):
        aggregate_store(_cfg(beta=1.5), labelled_tiny, tiny_ckpt, tmp_path / "x.zarr", progress=False)
    with pytest.raises(NavcmpoError, match="has no labels"):
        aggregate_store(_cfg(), tiny_store, tiny_ckpt, tmp_path / "x.zarr", progress=False)
    other = tmp_path / "other_robot"
    shutil.copytree(tiny_ckpt, other)
    doc = (other / "config.json").read_text().replace('"robot": "dingo"', '"robot": "go2"')
    (other / "config.json").write_text(doc)
    with pytest.raises(NavcmpoError, match="trained for robot go2"):
        aggregate_store(_cfg(), labelled_tiny, other, tmp_path / "x.zarr", progress=False)
    assert not (tmp_path / "x.zarr").exists()


def test_aggregated_store_opens_when_its_parents_are_gone(labelled_tiny, tiny_ckpt, tmp_path):
    from navcmpo.artifacts import open_zarr
    from navcmpo.train.aggregate import aggregate_store

    src = tmp_path / "src.zarr"
    shutil.copytree(labelled_tiny, src)
    ck = tmp_path / "ck"
    shutil.copytree(tiny_ckpt, ck)
    out = aggregate_store(_cfg(episodes=1, max_frames_per_episode=3), src, ck, tmp_path / "agg.zarr", progress=False)
    shutil.rmtree(src)
    shutil.rmtree(ck)
    assert len(dict(open_zarr(out, "navcmpo.episodes").attrs)["parents"]) == 2


def test_aggregated_episodes_always_take_their_episode_goal(labelled_tiny, tiny_ckpt, tmp_path):
    from navcmpo.config import load_config
    from navcmpo.data.dataset import NavDataset
    from navcmpo.data.labels import label_store
    from navcmpo.train.aggregate import aggregate_store

    cfg = load_config("tiny")
    out = aggregate_store(_cfg(episodes=1, beta=0.0, max_frames_per_episode=8), labelled_tiny, tiny_ckpt,
                          tmp_path / "agg.zarr", progress=False)
    label_store(out, cfg)
    ds = NavDataset(out, cfg, later_goal_prob=1.0)
    new = np.flatnonzero(ds.episode == ds.episode.max())
    for seed in range(3):
        ds.reseed(seed)
        for it in ds.__getitems__(new.tolist()):
            np.testing.assert_allclose(it["goal_world"].numpy(), ds.goals[ds.episode.max()])


def test_a_checkpoint_that_reads_odometry_drives_on_its_poses(labelled_tiny, tmp_path):
    from navcmpo.config import load_config
    from navcmpo.train.aggregate import aggregate_store
    from navcmpo.train.stage1 import train_stage1

    ck = train_stage1(load_config("tiny", overrides=["stage1.iters=2", "sim.odometry=3"]), labelled_tiny,
                      tmp_path / "ck", progress=False)
    out = aggregate_store(_cfg(episodes=1, beta=0.0, max_frames_per_episode=4), labelled_tiny, ck,
                          tmp_path / "agg.zarr", progress=False)  # beta 0: every step is the policy's plan
    assert len(_arrays(out)["episodes/beta"]) == len(_arrays(labelled_tiny)["episodes/beta"]) + 1


def test_a_file_share_splits_a_round_between_the_file_and_the_procedural_scenes():
    from navcmpo.config import load_config
    from navcmpo.quickstart import _scene_chain_config
    from navcmpo.train.aggregate import _tasks

    def per_scene(tasks):
        assert sorted(t.episode for t in tasks) == list(range(10, 18))  # every episode once, numbered on
        assert tasks == sorted(tasks, key=lambda t: (t.scene, t.episode))  # written scene by scene
        return {k: sum(t.scene == k for t in tasks) for k in range(4)}

    assert per_scene(_tasks([0, 1, 2, 3], 10, 8)) == {0: 2, 1: 2, 2: 2, 3: 2}  # evenly: 1 file scene of 4
    assert per_scene(_tasks([0, 1, 2, 3], 10, 8, [3], 0.5)) == {0: 1, 1: 1, 2: 2, 3: 4}  # half in the file
    assert per_scene(_tasks([0, 1, 2, 3], 10, 8, [3], 1.0)) == {0: 0, 1: 0, 2: 0, 3: 8}
    assert per_scene(_tasks([0, 1, 2, 3], 10, 8, [3], 0.0))[3] == 0
    assert per_scene(_tasks([3], 10, 8, [3], 0.5))[3] == 8  # no procedural scene driven: the share has no say
    cfg = load_config("tiny")
    assert _scene_chain_config(cfg, ["a.obj"]).aggregate.families == ["custom"]  # the files only, by default
    shared = cfg.model_copy(update={"aggregate": cfg.aggregate.model_copy(update={"file_share": 0.5})})
    assert _scene_chain_config(shared, ["a.obj"]).aggregate.families is None  # a share drives in every scene


def test_labels_of_an_aggregated_store_reuse_its_parents_exactly(labelled_tiny, tiny_ckpt, tmp_path):
    """A round labels only its new episodes: the copied frames take the parent's labels, and the store's labels
    are those a full labelling writes (whole chunks reused, the RNG seeded per chunk)."""
    from navcmpo.config import load_config
    from navcmpo.data.labels import label_store
    from navcmpo.train.aggregate import aggregate_store

    cfg = load_config("tiny", overrides=["labels.chunk_frames=8"])
    src = tmp_path / "src.zarr"
    shutil.copytree(labelled_tiny, src)
    label_store(src, cfg, overwrite=True)
    out = aggregate_store(_cfg(episodes=2, beta=0.0, max_frames_per_episode=6), src, tiny_ckpt,
                          tmp_path / "agg.zarr", progress=False)
    copy = tmp_path / "copy" / "agg.zarr"
    shutil.copytree(out, copy)
    parent_frames = zarr.open_group(str(src), mode="r")["labels"].attrs["frames"]
    assert label_store(out, cfg) == parent_frames // 8 * 8 > 0
    assert label_store(out, load_config("tiny", overrides=["labels.chunk_frames=8", "seed=1"]), overwrite=True) == 0
    label_store(out, cfg, overwrite=True)
    shutil.move(src, tmp_path / "moved.zarr")  # the parent gone: the copy is labelled from scratch
    assert label_store(copy, cfg) == 0
    reused, full = (zarr.open_group(str(p), mode="r")["labels"] for p in (out, copy))
    assert reused.attrs["reused"]["frames"] == parent_frames // 8 * 8 and "reused" not in full.attrs
    for name, arr in full.arrays():
        np.testing.assert_array_equal(reused[name][:], arr[:], err_msg=name)
    skip = {"created", "reused", "id", "parents"}
    assert {k: v for k, v in reused.attrs.items() if k not in skip} == {k: v for k, v in full.attrs.items() if k not in skip}
