"""An evaluation run already stands for a new one only when the policy, the episodes and the settings are the same."""

import shutil
from pathlib import Path

import pytest

from navcmpo.config import load_config
from navcmpo.eval.benchmark import evaluate, prepare_benchmark
from navcmpo.eval.results import read_results
from navcmpo.quickstart import evaluate_step

SHORT = {"eval": {"families": ["cluttered-easy"], "episodes": 2, "workers": 1}, "sim": {"max_episode_s": 5.0}}


def _cfg(**eval_update):
    return load_config("tiny", values={**SHORT, "eval": {**SHORT["eval"], **eval_update}})


def _key(cfg, policy, tmp_path, plan=None):
    return prepare_benchmark(cfg, str(policy), plan=plan, scene_cache=tmp_path / "cache").meta["evaluation_key"]


@pytest.fixture(scope="module")
def earlier(odometry_ckpt, tmp_path_factory):
    """The folder of a run that evaluated the checkpoint (as the procedural quickstart evaluates its last one)."""
    folder = tmp_path_factory.mktemp("earlier_run")
    evaluate(_cfg(), str(odometry_ckpt), out=folder / "eval_navcmp.h5")
    return folder


def test_the_same_evaluation_is_copied_not_run(earlier, odometry_ckpt, tmp_path, monkeypatch):
    import navcmpo.eval.benchmark as benchmark

    def no_episodes(*a, **k):
        raise AssertionError("the evaluation ran its episodes instead of being copied")

    monkeypatch.setattr(benchmark, "run_specs", no_episodes)
    lines = []
    # other workers: the episodes are seeded per spec, so the worker layout decides nothing
    summary = evaluate_step(_cfg(workers=2), str(odometry_ckpt), "init", tmp_path, lines.append, None,
                            reuse=(earlier,))
    assert "same evaluation" in lines[-1] and str(earlier / "eval_navcmp.json") in lines[-1]
    assert summary["evaluation_key"] == _key(_cfg(), odometry_ckpt, tmp_path)
    copied, _ = read_results(tmp_path / "eval_init.h5")
    original, _ = read_results(earlier / "eval_navcmp.h5")
    assert [r["success"] for r in copied] == [r["success"] for r in original]
    assert (tmp_path / "eval_init.h5").read_bytes() == (earlier / "eval_navcmp.h5").read_bytes()


def test_another_policy_episode_set_or_plan_is_run(earlier, odometry_ckpt, tmp_path):
    from navcmpo.eval.reuse import reusable_evaluation

    base = _key(_cfg(), odometry_ckpt, tmp_path)
    assert reusable_evaluation(base, (earlier,)) == \
        earlier / "eval_navcmp.json"
    assert _key(_cfg(seed=1), odometry_ckpt, tmp_path) != base  # other episodes
    assert _key(_cfg(episodes=3), odometry_ckpt, tmp_path) != base
    assert _key(_cfg(), odometry_ckpt, tmp_path, plan={"steps": 3}) != base
    assert _key(_cfg(odometry="none"), odometry_ckpt, tmp_path) != base
    assert _key(_cfg(), "expert", tmp_path) != base
    assert _key(_cfg(), odometry_ckpt, tmp_path, plan={"delta": 0.5}) != base
    assert _key(_cfg(robot="go2"), odometry_ckpt, tmp_path) != base
    assert _key(_cfg(families=["home"]), odometry_ckpt, tmp_path) != base
    assert _key(_cfg(scenes_per_family=2), odometry_ckpt, tmp_path) != base
    for section, update in (("sim", {"max_episode_s": 6.0}), ("labels", {"safety_margin": 0.2})):
        other_cfg = load_config("tiny", values={**SHORT, section: {**SHORT.get(section, {}), **update}})
        assert _key(other_cfg, odometry_ckpt, tmp_path) != base, section
    # what only the training reads does not count: a scene chain's config, its files taken off for the benchmark
    from navcmpo.quickstart import _with_files

    chain = load_config("tiny", values={**SHORT, "scene_files": {"paths": ["building.obj"], "episodes": 16},
                                        "data": {"families": []}, "aggregate": {"file_share": 0.5},
                                        "stage1": {"iters": 7}})
    assert _key(_with_files(chain, []), odometry_ckpt, tmp_path) == base
    # the same recipe with other weights (a retrained copy): the key reads the weights' content
    other = tmp_path / "retrained"
    shutil.copytree(odometry_ckpt, other)
    weights = other / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1  # the last byte of the last tensor
    weights.write_bytes(bytes(data))
    assert _key(_cfg(), other, tmp_path) != base
    assert reusable_evaluation(_key(_cfg(seed=1), odometry_ckpt, tmp_path), (earlier,)) is None


def test_a_summary_without_its_own_results_file_stands_for_nothing(earlier, odometry_ckpt, tmp_path):
    from navcmpo.eval.reuse import reusable_evaluation

    key = _key(_cfg(), odometry_ckpt, tmp_path)
    _, attrs = read_results(earlier / "eval_navcmp.h5")
    assert attrs["evaluation_key"] == key  # the results file carries it too
    folder = tmp_path / "half"
    folder.mkdir()
    shutil.copyfile(earlier / "eval_navcmp.json", folder / "eval_navcmp.json")
    assert reusable_evaluation(key, (folder,)) is None
    (folder / "eval_navcmp.h5").write_bytes(b"not hdf5")
    assert reusable_evaluation(key, (folder,)) is None
    # a complete results file of another evaluation beside the summary (an interrupted --overwrite leaves that)
    evaluate(_cfg(seed=1), str(odometry_ckpt), out=folder / "other.h5")
    (folder / "other.h5").replace(folder / "eval_navcmp.h5")
    assert reusable_evaluation(key, (folder, Path(earlier))) == Path(earlier) / "eval_navcmp.json"
