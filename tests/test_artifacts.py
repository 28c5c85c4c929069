import json
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest
import zarr

from navcmpo import artifacts as A
from navcmpo.errors import ArtifactError


def write_episodes(path, cfg, n=5, commit=True):
    g, _ = A.create_zarr(path, "navcmpo.episodes", cfg)
    f = g.create_group("frames")
    f.create_array("rgb", data=np.zeros((n, 8, 8, 3), np.uint8))
    f.create_array("depth", data=np.ones((n, 8, 8), np.float32))
    f.create_array("pose", data=np.zeros((n, 3), np.float32))
    f.create_array("episode", data=np.zeros((n,), np.int64))
    e = g.create_group("episodes")
    e.create_array("scene", data=np.zeros((1,), np.int64))
    e.create_array("goal", data=np.zeros((1, 2), np.float32))
    s = g.create_group("scenes/0")
    s.create_array("points", data=np.zeros((4, 3), np.float32))
    if commit:
        A.commit_zarr(g, path)
    return g


def test_episodes_round_trip(tmp_path, tiny_cfg):
    path = tmp_path / "ep.zarr"
    write_episodes(path, tiny_cfg.to_dict())
    g = A.open_zarr(path, "navcmpo.episodes")
    assert g.attrs["config"]["preset"] == "tiny"
    assert g["frames/rgb"].shape == (5, 8, 8, 3)
    d = A.describe(path)
    assert d["counts"] == {"frames": 5, "episodes": 1, "scenes": 1}
    assert d["id"] == A.recipe_id("navcmpo.episodes", tiny_cfg.to_dict(), [])


def test_labels_group_round_trip(tmp_path, tiny_cfg):
    path = tmp_path / "ep.zarr"
    write_episodes(path, tiny_cfg.to_dict())
    with pytest.raises(ArtifactError, match="no labels group"):
        A.open_subgroup(path, "labels", "navcmpo.labels", hint="run `navcmpo data label`")
    sub = A.create_subgroup(path, "labels", "navcmpo.labels", tiny_cfg.to_dict(), [])
    sub.attrs.update(opp_max=5.0, d_safe=0.4)
    for name, shape in [("opp", (5, 12)), ("traj_expert", (5, 24, 3)), ("traj_aug", (5, 2, 24, 3)),
                        ("critic_expert", (5,)), ("critic_aug", (5, 2))]:
        sub.create_array(name, data=np.zeros(shape, np.float32))
    A.commit_subgroup(sub, path, "labels")
    assert A.open_subgroup(path, "labels", "navcmpo.labels")["opp"].shape == (5, 12)
    with pytest.raises(ArtifactError, match="already exists"):
        A.create_subgroup(path, "labels", "navcmpo.labels", tiny_cfg.to_dict(), [])


def test_missing_array_fails_validation(tmp_path, tiny_cfg):
    path = tmp_path / "ep.zarr"
    g = write_episodes(path, tiny_cfg.to_dict(), commit=False)
    del g["frames"]["rgb"]
    with pytest.raises(ArtifactError, match="frames/rgb"):
        A.commit_zarr(g, path)


def test_kind_and_version_mismatch(tmp_path, tiny_cfg):
    path = tmp_path / "ep.zarr"
    write_episodes(path, tiny_cfg.to_dict())
    with pytest.raises(ArtifactError, match="expected a navcmpo.labels artifact, found navcmpo.episodes"):
        A.open_zarr(path, "navcmpo.labels")
    zarr.open_group(str(path), mode="a").attrs["schema_version"] = 99
    with pytest.raises(ArtifactError, match="schema_version 99 is newer"):
        A.open_zarr(path, "navcmpo.episodes")


def test_never_overwrites_without_flag(tmp_path, tiny_cfg):
    path = tmp_path / "ep.zarr"
    write_episodes(path, tiny_cfg.to_dict())
    with pytest.raises(ArtifactError, match="--overwrite"):
        A.create_zarr(path, "navcmpo.episodes", tiny_cfg.to_dict())
    g, _ = A.create_zarr(path, "navcmpo.episodes", tiny_cfg.to_dict(), overwrite=True)
    assert A.open_zarr(path, "navcmpo.episodes")["frames/rgb"].shape[0] == 5  # old store intact until commit


def test_partial_store_is_refused_and_resumable(tmp_path, tiny_cfg):
    path = tmp_path / "ep.zarr"
    cfg = tiny_cfg.to_dict()
    write_episodes(path, cfg, commit=False)
    with pytest.raises(ArtifactError, match="--resume"):
        A.open_zarr(path, "navcmpo.episodes")
    with pytest.raises(ArtifactError, match="partial"):
        A.open_zarr(A.partial_path(path), "navcmpo.episodes")
    with pytest.raises(ArtifactError, match="--resume to finish it"):
        A.create_zarr(path, "navcmpo.episodes", cfg)
    other = dict(cfg, seed=123)
    with pytest.raises(ArtifactError, match="another config"):
        A.create_zarr(path, "navcmpo.episodes", other, resume=True)
    faster = {**cfg, "data": {**cfg["data"], "workers": 2}}  # execution settings may change on resume
    g, resumed = A.create_zarr(path, "navcmpo.episodes", faster, resume=True)
    assert resumed and g["frames/rgb"].shape[0] == 5
    assert A.recipe_id("navcmpo.episodes", faster, []) == A.recipe_id("navcmpo.episodes", cfg, [])
    A.commit_zarr(g, path)
    A.open_zarr(path, "navcmpo.episodes")


@pytest.mark.parametrize("section, key, value", [("stage1", "nogoal_explore", 0.5),
                                                 ("plan", "nogoal_guard_margin", 0.3)])
def test_a_no_goal_setting_of_0_or_without_no_goal_keeps_the_recipe_it_was(tiny_cfg, section, key, value):
    """stage1.nogoal_explore or plan.nogoal_guard_margin at 0, or set on a model without no-goal planning, is the
    recipe before the key existed; a value on a model that plans without a goal is another recipe."""
    def ckpt_id(kinds, v=None):
        cfg = tiny_cfg.to_dict()
        cfg["model"]["goal_kinds"] = kinds
        if v is None:
            cfg[section].pop(key)
        else:
            cfg[section][key] = v
        return A.recipe_id("navcmpo.checkpoint", cfg, [])

    for kinds in (["point"], ["point", "none"]):
        assert ckpt_id(kinds, 0.0) == ckpt_id(kinds)
    assert ckpt_id(["point"], value) == ckpt_id(["point"])
    assert ckpt_id(["point", "none"], value) != ckpt_id(["point", "none"])


def test_killed_writer_leaves_no_complete_store(tmp_path, tiny_cfg):
    path = tmp_path / "ep.zarr"
    script = textwrap.dedent(f"""
        import os, signal, numpy as np
        from navcmpo import artifacts as A
        from navcmpo.config import load_config
        g, _ = A.create_zarr({str(path)!r}, "navcmpo.episodes", load_config("tiny").to_dict())
        f = g.create_group("frames")
        f.create_array("rgb", data=np.zeros((5, 8, 8, 3), np.uint8))
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script])
    assert proc.returncode != 0
    assert not path.exists() and A.partial_path(path).exists()
    with pytest.raises(ArtifactError, match="does not exist.*--resume"):
        A.describe(path)


def test_hdf5_round_trip_and_partial_cleanup(tmp_path, tiny_cfg):
    path = tmp_path / "p.h5"
    with A.write_h5(path, "navcmpo.profile", tiny_cfg.to_dict(), attrs={"device": "cpu", "threads": 2}) as f:
        f["x"] = np.arange(3)
    with A.open_h5(path, "navcmpo.profile") as f:
        assert A.read_attrs(f)["config"]["preset"] == "tiny"
    with pytest.raises(ArtifactError, match="expected a navcmpo.eval artifact, found navcmpo.profile"):
        A.open_h5(path, "navcmpo.eval")
    bad = tmp_path / "q.h5"
    with pytest.raises(RuntimeError):
        with A.write_h5(bad, "navcmpo.profile", tiny_cfg.to_dict(), attrs={"device": "cpu", "threads": 2}):
            raise RuntimeError("boom")
    assert not bad.exists() and not A.partial_path(bad).exists()
    with h5py.File(tmp_path / "plain.h5", "w") as f:
        f["a"] = 1
    with pytest.raises(ArtifactError, match="not a navcmpo artifact"):
        A.describe(tmp_path / "plain.h5")


def test_json_artifact(tmp_path):
    doc = {"schema": "navcmpo.profile", "schema_version": 1, "device": "cpu", "threads": 2, "policies": []}
    A.write_json(tmp_path / "p.json", doc)
    assert A.read_json(tmp_path / "p.json", "navcmpo.profile")["threads"] == 2
    (tmp_path / "bad.json").write_text(json.dumps({"schema": "navcmpo.profile", "schema_version": 1}))
    with pytest.raises(ArtifactError, match="device"):
        A.read_json(tmp_path / "bad.json", "navcmpo.profile")
    (tmp_path / "junk.txt").write_text("hello")
    with pytest.raises(ArtifactError, match="not a navcmpo artifact"):
        A.describe(tmp_path / "junk.txt")
