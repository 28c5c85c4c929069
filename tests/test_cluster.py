"""The Ray backend (navcmpo.cluster): `data build`, `data aggregate` and `eval` on Ray tasks give the local run's
arrays and records; killed workers are retried; files reach the workers through the object store.

One local Ray of 2 CPUs serves every test of this module (its start-up costs seconds).
"""

import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from navcmpo.config import load_config
from navcmpo.data.build import SceneBuilder, build_dataset
from navcmpo.errors import NavcmpoError
from navcmpo_cli.main import app
from tests.data.test_data_build import arrays, assert_same

runner = CliRunner()
RAY = {"cluster": {"backend": "ray"}}


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[test]' has it)")
    from navcmpo.cluster import connect
    from navcmpo.config import ClusterConfig

    connect(ClusterConfig(backend="ray", local_cpus=2))  # what the runs below then use
    # the helpers below run on the workers: send them by value (the workers need not import this file)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.shutdown()


def _tiny(values: dict | None = None, ray: bool = False, **cluster):
    values = dict(values or {})
    if ray:
        values["cluster"] = {"backend": "ray", **cluster}
    return load_config("tiny", values=values)


@pytest.mark.parametrize("command", [["data", "build", "--out", "{tmp}/o.zarr"],
                                     ["eval", "--policy", "expert", "--out", "{tmp}/e.h5"]])
def test_without_ray_the_backend_is_a_one_line_error_with_the_install_hint(tmp_path, monkeypatch, command):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, as without the extra
    args = [a.format(tmp=tmp_path) for a in command]
    result = runner.invoke(app, [*args, "--preset", "tiny", "--backend", "ray"])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "pip install 'navcmpo[ray]'" in lines[0] and "-e '.[ray]'" in lines[0], result.output
    assert not list(tmp_path.iterdir())  # nothing was written


def test_address_means_ray_and_needs_it():
    result = runner.invoke(app, ["data", "build", "--preset", "tiny", "--address", "10.0.0.1:6379", "--dry-run"])
    assert result.exit_code == 0 and "backend: ray" in result.output and "10.0.0.1:6379" in result.output
    result = runner.invoke(app, ["data", "build", "--preset", "tiny", "--address", "x:1", "--backend", "local",
                                 "--dry-run"])
    assert result.exit_code == 2 and "set backend ray" in result.output


@dataclass(frozen=True)
class _Item:
    spec: str
    path: str
    other: str


def test_relocation_rewrites_asset_paths_and_back(tmp_path):
    from navcmpo.cluster import Relocation

    ckpt = tmp_path / "ckpt"
    paths = Relocation([(str(ckpt), str(ckpt), "/node/tmp/abc/ckpt"), ("rel/dir", "/driver/rel/dir", "/node/tmp/def/dir")])
    item = _Item(spec=f'{{"cache": "{ckpt}", "more": "{ckpt}/meta.json"}}', path="rel/dir",
                 other=f"{ckpt}_2/x")  # another folder that only starts with the same characters
    moved = paths.apply([item, {"k": (str(ckpt),)}])
    assert moved[0].spec == '{"cache": "/node/tmp/abc/ckpt", "more": "/node/tmp/abc/ckpt/meta.json"}'
    assert moved[0].path == "/node/tmp/def/dir" and moved[0].other == item.other
    assert moved[1] == {"k": ("/node/tmp/abc/ckpt",)}
    assert paths.undo(moved[0]).spec == item.spec  # results name the driver's paths again


def test_build_on_ray_gives_the_local_arrays(ray_session, tmp_path, tiny_store):
    from navcmpo.artifacts import describe

    two = build_dataset(_tiny({"data": {"workers": 2}}, ray=True), tmp_path / "ray.zarr", progress=False)
    assert_same(arrays(tiny_store), arrays(two))
    assert describe(two)["id"] == describe(tiny_store)["id"]  # where it ran is no part of the recipe
    one = build_dataset(_tiny(ray=True), tmp_path / "ray1.zarr", progress=False)  # one task at a time
    assert_same(arrays(tiny_store), arrays(one))


def test_a_scene_file_reaches_the_workers_and_the_store_names_the_driver_cache(ray_session, tmp_path):
    from tests.sim.rooms import write_room

    room = write_room(tmp_path / "room.ply")
    sets = {"data": {"families": [], "workers": 2, "max_frames_per_episode": 8},
            "scene_files": {"paths": [str(room)], "episodes": 3}}
    local = build_dataset(_tiny(sets), tmp_path / "local.zarr", progress=False)
    ray = build_dataset(_tiny(sets, ray=True), tmp_path / "ray.zarr", progress=False)
    a, b = arrays(local), arrays(ray)
    assert_same(a, b)  # the scene's attrs too: its spec and source name the driver's cache, not a node's copy
    assert str(tmp_path) in a["scenes/0@attrs"]["source"]["cache"]


class _DyingBuilder(SceneBuilder):
    """Kills its worker process after recording episode 1, the first time (marker: a file of the test's)."""

    marker = ""

    def run(self, task):
        out = super().run(task)
        if task.episode == 1 and not os.path.exists(self.marker):
            Path(self.marker).write_text(str(os.getpid()))
            os._exit(1)  # what a segfault in the simulator looks like to Ray
        return out


def test_a_killed_task_is_retried_and_the_arrays_are_the_same(ray_session, tmp_path, monkeypatch, tiny_store):
    from navcmpo.data import build

    _DyingBuilder.marker = str(tmp_path / "died")
    monkeypatch.setattr(build, "SceneBuilder", _DyingBuilder)
    out = build_dataset(_tiny({"data": {"workers": 2}}, ray=True), tmp_path / "ray.zarr", progress=False)
    assert (tmp_path / "died").is_file()  # a worker did die mid-run
    assert_same(arrays(tiny_store), arrays(out))


def test_a_task_that_raises_fails_the_run_naming_the_scene_seed(ray_session, tmp_path):
    from navcmpo.data.build import EpisodeTask, SceneTask
    from navcmpo.data.parallel import ordered_episodes

    cfg = _tiny(ray=True)
    bad = SceneTask(0, "custom", 0, 1234567, 1, spec="{not a scene spec")
    with pytest.raises(NavcmpoError, match=r"scene seed 1234567\).*JSONDecodeError"):
        list(ordered_episodes(SceneBuilder, (cfg.to_dict(),), [EpisodeTask(bad, 0)], 2, tmp_path, [],
                              cluster=cfg.cluster))


def _remember(path: str) -> None:
    # the process's environment: these functions travel by value, each with its own copy of module globals
    os.environ["NAVCMPO_TEST_ASSET"] = path


def _read(name: str) -> tuple[str, str]:
    path = os.environ["NAVCMPO_TEST_ASSET"]
    return path, (Path(path) / name).read_text()


def test_assets_travel_through_the_object_store(ray_session, tmp_path):
    from navcmpo.cluster import RayPool

    folder = tmp_path / "ckpt"
    folder.mkdir()
    (folder / "config.json").write_text("weights")
    pool = RayPool(_tiny(ray=True).cluster, 2, _remember, (str(folder),), [folder])
    shutil.rmtree(folder)  # the workers can only have what was shipped
    out = list(pool.imap(_read, ["config.json"] * 3))
    assert [error for _, _, error in out] == [None] * 3
    # read from a node's copy; the path a result names is the driver's again
    assert [result for _, result, _ in out] == [(str(folder.resolve()), "weights")] * 3


def _crash(chunk):
    os._exit(3)


def test_eval_on_ray_gives_the_local_records(ray_session, tiny_cfg):
    from navcmpo.eval.benchmark import _record, map_chunks, run_specs
    from navcmpo.eval.episodes import benchmark_episodes

    cfg = tiny_cfg.model_copy(update={"eval": tiny_cfg.eval.model_copy(update={"scenes_per_family": 2})})
    specs = benchmark_episodes(cfg, ["cluttered-easy"], 0, 3, "dingo")
    one = run_specs(tiny_cfg, specs, "expert", {}, "dingo", workers=1)
    two = run_specs(_tiny(ray=True), specs, "expert", {}, "dingo", workers=2)
    _same_records(one, two)
    # a chunk whose worker dies on every try is recorded as errors, the run goes on
    records = []
    map_chunks(_crash, [specs[:1]], 1, (tiny_cfg, "dingo", "expert", {}, None), records.append,
               cluster=_tiny(ray=True, max_retries=0).cluster)
    assert records[0]["termination"] == "error" and "Ray worker died" in records[0]["reason"]
    assert set(records[0]) == set(_record(specs[0], {}, 0, [], None, "error", ""))


def test_eval_of_a_checkpoint_on_ray_gives_the_local_records(ray_session, odometry_ckpt):
    from navcmpo.eval.benchmark import run_benchmark

    cfg = load_config("tiny", overrides=["sim.max_episode_s=4"])
    kw = {"families": ["cluttered-easy"], "episodes": 2, "robot": "dingo"}
    local = run_benchmark(cfg, str(odometry_ckpt), workers=1, **kw)
    ray = run_benchmark(cfg.model_copy(update={"cluster": _tiny(ray=True).cluster}), str(odometry_ckpt), workers=2, **kw)
    _same_records(local.records, ray.records)
    assert ray.meta["settings"]["backend"] == "ray" and ray.meta["settings"]["threads"] == 1


def _same_records(a: list[dict], b: list[dict]) -> None:
    assert [r["index"] for r in a] == [r["index"] for r in b]
    for x, y in zip(a, b):
        for key in x.keys() - {"step_ms", "planning_ms"}:  # timings are the machine's
            if isinstance(x[key], np.ndarray):
                np.testing.assert_array_equal(x[key], y[key], err_msg=key)
            else:
                assert x[key] == y[key], key


def test_aggregate_on_ray_gives_the_local_arrays(ray_session, tiny_store, tmp_path):
    import torch
    import zarr

    from navcmpo.data.labels import label_store
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from navcmpo.train.aggregate import aggregate_store
    from tests.synthetic import STATS

    store = tmp_path / "labelled.zarr"
    shutil.copytree(tiny_store, store)
    label_store(store, load_config("tiny"), progress=False)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "ckpt", build_policy(load_config("tiny"), STATS).eval(), load_config("tiny"),
                           STATS)
    agg = {"aggregate": {"episodes": 3, "beta": 0.3, "max_frames_per_episode": 5, "workers": 2}}
    local = aggregate_store(_tiny(agg), store, ckpt, tmp_path / "local.zarr", progress=False)
    ray = aggregate_store(_tiny(agg, ray=True), store, ckpt, tmp_path / "ray.zarr", progress=False)
    a, b = arrays(local), arrays(ray)
    assert_same(a, b)
    assert zarr.open_group(str(ray), mode="r")["episodes/beta"].shape[0] == 2 + 3  # the new episodes are there
