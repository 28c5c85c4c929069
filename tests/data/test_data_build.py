"""`data build`: the store's contents, determinism, worker independence, resume after a kill, the CLI."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from navcmpo import artifacts as A
from navcmpo.config import load_config
from navcmpo.data.build import build_dataset
from navcmpo.errors import ArtifactError
from navcmpo.sim.geometry import SceneGeometry
from navcmpo.sim.scenes import SceneSpec
from navcmpo_cli.main import app

THREE_SCENES = ["data.families=[cluttered-easy, home, commercial]", "data.episodes_per_scene=1",
                "data.max_frames_per_episode=12"]


def arrays(path) -> dict:
    """Every array (name -> numpy) and every scene's attributes of a store."""
    out = {}

    def walk(group, prefix=""):
        for name, arr in group.arrays():
            out[prefix + name] = arr[:]
        for name, sub in group.groups():
            if prefix == "scenes/":
                out[prefix + name + "@attrs"] = dict(sub.attrs)
            walk(sub, prefix + name + "/")

    walk(zarr.open_group(str(path), mode="r"))
    return out


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if key.endswith("@attrs"):
            assert a[key] == b[key], key
        else:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_tiny_store_contents(tiny_store, tiny_cfg):
    g = A.open_zarr(tiny_store, "navcmpo.episodes")
    n, sim = g["frames/rgb"].shape[0], tiny_cfg.sim
    assert g["frames/rgb"].shape == (n, sim.image_height, sim.image_width, 3) and n > 4
    assert g["frames/depth"].shape == (n, sim.image_height, sim.image_width) and g["frames/expert"].shape == (n, 24, 3)
    episode = g["frames/episode"][:]
    assert np.all(np.diff(episode) >= 0) and episode.max() + 1 == g["episodes/scene"].shape[0]
    starts, counts = g["episodes/frame_start"][:], g["episodes/num_frames"][:]
    np.testing.assert_array_equal(np.repeat(np.arange(len(starts)), counts), episode)
    trace = g["trace/pose"][:]
    np.testing.assert_array_equal(trace[g["frames/trace_index"][:]], g["frames/pose"][:])
    depth = g["frames/depth"][:]
    assert ((depth == 0) | ((depth >= sim.depth_min) & (depth <= sim.depth_max))).all()
    spec = SceneSpec.from_json(g["scenes/0"].attrs["spec"])
    assert g["scenes/0"].attrs["family"] == spec.family == "cluttered-easy"
    geom = SceneGeometry.from_spec(spec)
    assert geom.esdf_at(g["scenes/0/points"][:, :2]).max() < 0.06  # on obstacle surfaces (or inside overlaps)
    assert geom.esdf_at(trace[:, :2]).min() >= 0.3 - 1e-4  # the expert's driven poses never touch obstacles
    assert g["robots/dingo/intrinsics"].shape == (3, 3) and g["robots/dingo/base_to_camera"].shape == (4, 4)
    assert g.attrs["robot"] == "dingo" and g["episodes/success"][:].all()


def test_same_seed_same_arrays_and_workers_do_not_matter(tmp_path, tiny_store):
    again = build_dataset(load_config("tiny"), tmp_path / "again.zarr", progress=False)
    assert_same(arrays(tiny_store), arrays(again))
    cfg = load_config("tiny", overrides=["data.num_scenes=2", "data.episodes_per_scene=1"])
    one = build_dataset(cfg, tmp_path / "one.zarr", progress=False)
    two = build_dataset(load_config("tiny", overrides=[*cfg_sets(cfg), "data.workers=2"]), tmp_path / "two.zarr",
                        progress=False)
    assert_same(arrays(one), arrays(two))
    other = build_dataset(load_config("tiny", overrides=["seed=1"]), tmp_path / "other.zarr", progress=False)
    assert not np.array_equal(arrays(other)["frames/pose"][:5], arrays(tiny_store)["frames/pose"][:5])


def cfg_sets(cfg) -> list[str]:
    return [f"data.num_scenes={cfg.data.num_scenes}", f"data.episodes_per_scene={cfg.data.episodes_per_scene}"]


KILLER = textwrap.dedent("""
    import os, sys
    from navcmpo.config import load_config
    from navcmpo.data import build, episode_store

    original = episode_store.EpisodeWriter._set_progress

    def dying(self, progress):
        if progress["scenes"] == 2:  # the second scene's arrays and group are written, its progress is not: die here
            os._exit(9)
        original(self, progress)

    episode_store.EpisodeWriter._set_progress = dying
    build.build_dataset(load_config("tiny", overrides=sys.argv[2:]), sys.argv[1], progress=False)
""")


def test_resumed_build_equals_uninterrupted(tmp_path):
    path = tmp_path / "killed.zarr"
    proc = subprocess.run([sys.executable, "-c", KILLER, str(path), *THREE_SCENES], capture_output=True, text=True)
    assert proc.returncode == 9, proc.stderr
    partial = A.partial_path(path)
    assert partial.exists() and not path.exists()
    assert zarr.open_group(str(partial), mode="r").attrs["build_progress"]["scenes"] == 1
    cfg = load_config("tiny", overrides=THREE_SCENES)
    with pytest.raises(ArtifactError, match="--resume"):
        build_dataset(cfg, path, progress=False)
    resumed = build_dataset(cfg, path, resume=True, progress=False)
    full = build_dataset(cfg, tmp_path / "full.zarr", progress=False)
    assert_same(arrays(resumed), arrays(full))
    assert A.describe(resumed)["counts"]["scenes"] == 3


runner = CliRunner()


def test_cli_build_and_errors(tmp_path):
    out = tmp_path / "cli.zarr"
    args = ["data", "build", "--preset", "tiny", "--out", str(out), "--no-progress", "--episodes-per-scene", "1"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "1 scenes, 1 episodes" in result.output
    # the command builds what the library builds from the same config
    lib = build_dataset(load_config("tiny", overrides=["data.episodes_per_scene=1"]), tmp_path / "lib.zarr", progress=False)
    assert_same(arrays(out), arrays(lib))
    info = runner.invoke(app, ["data", "info", str(out)])
    assert info.exit_code == 0 and "navcmpo.episodes v1" in info.output and "frames/expert" in info.output
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and "--overwrite" in result.output
    for bad, word in ((["--scenes", "office"], "valid: cluttered-easy"), (["--robot", "spot"], "dingo, go2")):
        result = runner.invoke(app, [*args, "--overwrite", *bad])
        assert result.exit_code == 2 and word in result.output and "Traceback" not in result.output
    result = runner.invoke(app, ["data", "build", "--preset", "tiny", "--scenes", "all", "--dry-run"])
    assert result.exit_code == 0 and "commercial" in result.output


def test_a_build_on_a_base_store_continues_it_and_refuses_other_frames(tmp_path, tiny_store):
    from navcmpo.errors import NavcmpoError

    cfg = load_config("tiny", overrides=["seed=5"])
    out = build_dataset(cfg, tmp_path / "more.zarr", base=tiny_store, progress=False)
    base, more = zarr.open_group(str(tiny_store), mode="r"), zarr.open_group(str(out), mode="r")
    n, e = base["frames/pose"].shape[0], base["episodes/scene"].shape[0]
    assert np.array_equal(more["frames/pose"][:n], base["frames/pose"][:])  # the base's rows, copied
    assert more["episodes/scene"].shape[0] == 2 * e and (more["episodes/scene"][e:] >= len(base["scenes"])).all()
    assert dict(more.attrs)["parents"][0]["path"] == str(tiny_store)
    with pytest.raises(NavcmpoError, match="other sim settings"):
        build_dataset(load_config("tiny", overrides=["sim.image_width=40"]), tmp_path / "x.zarr", base=tiny_store,
                      progress=False)
    assert not (tmp_path / "x.zarr").exists()
