"""Labelling and loading a store made by `data build` (the tiny_store fixture of tests/conftest.py)."""

import shutil

import numpy as np
import pytest
import zarr

from navcmpo.data.dataset import NavDataset
from navcmpo.data.labels import label_store, to_world
from navcmpo.frames import resample_arclength
from navcmpo.sim.robots import get_robot


@pytest.fixture
def built_copy(tiny_store, tmp_path):
    path = tmp_path / "built.zarr"
    shutil.copytree(tiny_store, path)  # the session fixture is shared: label a copy
    shutil.rmtree(path / "labels", ignore_errors=True)  # in case another test labelled the shared store
    return path


def test_built_store_labels_are_the_planner_answer_at_each_frame(built_copy, tiny_cfg):
    label_store(built_copy, tiny_cfg)
    root = zarr.open_group(str(built_copy), mode="r")
    np.testing.assert_array_equal(root["labels/traj_expert"][:], root["frames/expert"][:])
    assert root["labels"].attrs["trajectory"] == "plan"


def test_built_store_trace_labels_follow_the_dense_trace_and_load(built_copy, tiny_cfg):
    tiny_cfg.labels.trajectory = "trace"
    label_store(built_copy, tiny_cfg)
    root = zarr.open_group(str(built_copy), mode="r")
    lab = root["labels"]
    n = root["frames/pose"].shape[0]
    assert lab["opp"].shape == (n, 12) and lab["traj_aug"].shape == (n, tiny_cfg.labels.num_aug, 24, 3)
    assert lab.attrs["d_safe"] == pytest.approx(get_robot(root.attrs["robot"]).radius + tiny_cfg.labels.safety_margin)
    trace, ti = root["trace/pose"][:].astype(float), root["frames/trace_index"][:]
    trace_ep, poses = root["trace/episode"][:], root["frames/pose"][:].astype(float)
    f = 3
    rest = trace[ti[f] : np.flatnonzero(trace_ep == trace_ep[ti[f]])[-1] + 1]
    want = resample_arclength(rest[:, :2], 0.1, 24, start_yaw=poses[f, 2])
    got = to_world(lab["traj_expert"][f : f + 1], poses[f : f + 1])[0]
    np.testing.assert_allclose(got[:, :2], want[:, :2], atol=1e-4)
    ds = NavDataset(built_copy, tiny_cfg)
    batch = ds.__getitems__([0, 1, n - 1])
    assert batch[0]["rgb"].shape == (tiny_cfg.sim.rgb_history, tiny_cfg.sim.image_height, tiny_cfg.sim.image_width, 3)
    assert all(np.isfinite(b["critic_aug"].numpy()).all() for b in batch)
