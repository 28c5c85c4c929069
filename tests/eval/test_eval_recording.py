"""Rerun recordings: `navcmpo eval --record`, `navcmpo view` of a store and of a results file, read back with
rerun's own reader (rerun.chunk.RrdReader), and the one-line error without the `view` extra."""

import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from navcmpo_cli.main import app

runner = CliRunner()
EVAL = ["--preset", "tiny", "--episodes", "2", "--seed", "3", "--set", "sim.max_episode_s=5"]
# what every evaluated step shows (a navcmp checkpoint: candidates, CGTR, OPP)
STEP_LAYERS = ("/camera/rgb", "/camera/depth", "/map/candidates", "/map/chosen", "/map/cgtr/before",
               "/map/cgtr/shift", "/map/opp/predicted", "/map/opp/label", "/opp/predicted", "/opp/label",
               "/plan/scores", "/plan/score/chosen", "/plan/cgtr_shift_m", "/episode/goal_distance_m")
STATIC_LAYERS = ("/map/occupancy", "/map/start", "/map/goal")


def read_rrd(path) -> tuple[dict, set, dict]:
    """{entity: [step of each row]}, static entities, {entity: the row at the last step} of a .rrd file."""
    from rerun.chunk import RrdReader

    steps, static, last = {}, set(), {}
    for chunk in RrdReader(path).store().stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
            continue
        rows = chunk.to_record_batch().to_pydict()
        for i, step in enumerate(rows["step"]):
            steps.setdefault(chunk.entity_path, []).append(step)
            if step >= max(steps[chunk.entity_path]):
                last[chunk.entity_path] = {k: v[i] for k, v in rows.items()}
    return {k: sorted(v) for k, v in steps.items()}, static, last


def viewer_verifies(path) -> bool:
    """`rerun rrd verify`: the viewer's own loader reads every message and knows every component logged."""
    exe = Path(sys.executable).with_name("rerun")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "rerun"]
    done = subprocess.run([*cmd, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    return done.returncode == 0 and "1 file verified without error" in done.stdout + done.stderr


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A random-weight tiny navcmp checkpoint (OPP head, critic, CGTR on)."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS

    torch.manual_seed(0)
    cfg = load_config("tiny")
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "navcmp", build_policy(cfg, STATS), cfg, STATS)


@pytest.fixture(scope="module")
def evals(checkpoint, tmp_path_factory):
    """The same tiny evaluation without and with --record 1."""
    import torch

    torch.use_deterministic_algorithms(True)
    root = tmp_path_factory.mktemp("evals")
    try:
        for name, extra in (("plain", []), ("rec", ["--record", "1"])):
            result = runner.invoke(app, ["eval", "--policy", str(checkpoint), *EVAL, "--out", str(root / f"{name}.h5"),
                                         *extra])
            assert result.exit_code == 0, result.output
    finally:
        torch.use_deterministic_algorithms(False)
    return root


def test_recording_leaves_the_evaluation_unchanged(evals):
    from navcmpo.eval.results import read_results

    plain, _ = read_results(evals / "plain.h5")
    rec, _ = read_results(evals / "rec.h5")
    assert len(plain) == len(rec) == 2
    for a, b in zip(plain, rec):
        np.testing.assert_array_equal(a["goal"], b["goal"])  # the same episodes
        assert (a["termination"], a["steps"], a["collisions"]) == (b["termination"], b["steps"], b["collisions"])
        np.testing.assert_array_equal(a["path"], b["path"])
    assert plain[0]["steps"] > 3 and plain[0]["path_length"] > 0.1  # the policy drove: steps to compare


def test_eval_record_writes_every_layer_per_step(evals):
    from navcmpo.eval.results import read_results

    (first, _), _ = read_results(evals / "rec.h5")
    files = sorted((evals / "rec_rrd").glob("*.rrd"))
    assert [f.name for f in files] == ["episode_0000_cluttered-easy.rrd"]  # the first episode only
    steps, static, last = read_rrd(files[0])
    n = first["steps"]
    for entity in STEP_LAYERS:
        assert steps.get(entity) == list(range(n)), entity  # one row per planning step, at that step
    assert steps["/map/robot/footprint"] == list(range(n + 1))  # and the pose after the last step
    assert steps["/map/path"] == list(range(1, n + 1))  # the path drawn once it has two poses
    assert set(STATIC_LAYERS) <= static
    K = 4  # the tiny preset's plan.candidates
    assert len(last["/map/candidates"]["LineStrips2D:strips"]) == K
    assert len(last["/map/candidates"]["LineStrips2D:labels"]) == K  # each candidate labelled with its score
    assert len(last["/plan/scores"]["BarChart:values"][0]["buffer"]) == K
    assert len(last["/opp/predicted"]["BarChart:values"][0]["buffer"]) == 12  # the OPP sectors
    assert np.isfinite(last["/plan/cgtr_shift_m"]["Scalars:scalars"][0])
    assert viewer_verifies(files[0])


def test_view_replays_an_evaluated_episode(evals, tmp_path):
    out = tmp_path / "replay.rrd"
    result = runner.invoke(app, ["view", str(evals / "plain.h5"), "--episode", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "the same path" in result.output
    from navcmpo.eval.results import read_results

    records, _ = read_results(evals / "plain.h5")
    steps, _, _ = read_rrd(out)
    assert steps["/map/candidates"] == list(range(records[1]["steps"]))
    result = runner.invoke(app, ["view", str(evals / "plain.h5"), "--episode", "5", "--out", str(tmp_path / "x.rrd")])
    assert result.exit_code == 2 and "holds episodes 0..1" in result.output


def test_view_of_a_labelled_store_episode(labelled_tiny, tmp_path):
    from navcmpo.artifacts import open_zarr

    root = open_zarr(labelled_tiny, "navcmpo.episodes")
    n = int(root["episodes/num_frames"][1])
    out = tmp_path / "ep1.rrd"
    result = runner.invoke(app, ["view", str(labelled_tiny), "--episode", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    steps, static, last = read_rrd(out)
    for entity in ("/camera/rgb", "/camera/depth", "/map/robot/footprint", "/map/expert", "/map/augmented",
                   "/map/opp/label", "/opp/label", "/labels/critic_expert"):
        assert steps.get(entity) == list(range(n)), entity
    assert {"/map/occupancy", "/map/goal", "/map/start", "/map/trace"} <= static
    assert len(last["/map/augmented"]["LineStrips2D:strips"]) == 2  # the tiny preset's labels.num_aug
    rgb = last["/camera/rgb"]
    pixels = np.frombuffer(bytes(rgb["Image:buffer"][0]), np.uint8)
    np.testing.assert_array_equal(pixels, np.asarray(root["frames/rgb"][int(root["episodes/frame_start"][1]) + n - 1]).ravel())
    again = runner.invoke(app, ["view", str(labelled_tiny), "--episode", "1", "--out", str(out)])
    assert again.exit_code == 2 and "--overwrite" in again.output


def test_view_of_a_store_without_scene_specs_draws_its_points(tmp_path, tiny_cfg):
    from tests.data.conftest import write_synthetic_store

    store = write_synthetic_store(tmp_path / "s.zarr", tiny_cfg, episodes=2, frames=12)
    result = runner.invoke(app, ["view", str(store), "--episode", "1"])
    assert result.exit_code == 0, result.output
    steps, static, _ = read_rrd(tmp_path / "s_episode_0001.rrd")  # the default name, beside the store
    assert steps["/camera/rgb"] == list(range(12)) and "/map/occupancy" in static
    assert "/map/expert" not in steps  # nothing a store does not hold


def test_without_rerun_view_and_record_say_how_to_install_it(monkeypatch, checkpoint, labelled_tiny, tmp_path):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    result = runner.invoke(app, ["view", str(labelled_tiny), "--out", str(tmp_path / "a.rrd")])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == ["error: recordings need rerun-sdk, which is not installed: "
                                                  "pip install -e '.[view]'"]
    result = runner.invoke(app, ["eval", "--policy", str(checkpoint), *EVAL, "--out", str(tmp_path / "e.h5"),
                                 "--record", "1"])
    assert result.exit_code == 2 and "pip install -e '.[view]'" in result.output
    assert not list(tmp_path.iterdir())  # refused before the run


def test_record_refuses_bad_counts_and_old_recordings(checkpoint, evals, tmp_path):
    result = runner.invoke(app, ["eval", "--policy", str(checkpoint), *EVAL, "--out", str(tmp_path / "e.h5"),
                                 "--record", "-1"])
    assert result.exit_code == 2 and "--record -1" in result.output
    result = runner.invoke(app, ["eval", "--policy", str(checkpoint), *EVAL, "--out", str(tmp_path / "e.h5"),
                                 "--record", "1", "--record-dir", str(evals / "rec_rrd")])
    assert result.exit_code == 2 and "already holds recordings" in result.output
    assert Counter(p.suffix for p in tmp_path.iterdir()) == Counter()


def test_a_failing_recording_stops_without_changing_the_episode(evals, tmp_path, monkeypatch):
    from navcmpo.eval import recording
    from navcmpo.eval.replay import replay_eval_episode

    def broken(self, rgb, depth):
        raise RuntimeError("disk full")

    monkeypatch.setattr(recording.Recording, "images", broken)
    out = tmp_path / "broken.rrd"
    with pytest.warns(UserWarning, match="stopped at step 0: RuntimeError: disk full"):
        res = replay_eval_episode(evals / "plain.h5", 1, out)
    assert res["same"] and "recording" not in res["record"]  # the episode ran on as evaluated
    assert not list(tmp_path.iterdir())  # neither the file nor its .partial
