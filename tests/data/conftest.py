"""Small synthetic episodes stores for the data tests (written with navcmpo.artifacts)."""

import numpy as np
import pytest

from navcmpo import artifacts as A


def ring_points(center, radius, n=64, heights=(0.1, 0.5)):
    """(n*len(heights),3) points on a vertical cylinder surface (an obstacle)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    xy = np.stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)], axis=1)
    return np.concatenate([np.c_[xy, np.full(n, h)] for h in heights]).astype(np.float32)


def write_synthetic_store(path, cfg, *, episodes=3, frames=30, hw=(16, 16), robot="dingo", seed=0, empty_scene=False):
    """An episodes store: `episodes` episodes of `frames` frames driving gentle curves past cylinders.

    Scene 0 has obstacles; with `empty_scene` the last episode uses scene 1 with no points.
    """
    rng = np.random.default_rng(seed)
    g, _ = A.create_zarr(path, "navcmpo.episodes", cfg.to_dict(), attrs={"robot": robot})
    poses, eps, goals, scenes = [], [], [], []
    for e in range(episodes):
        yaw0 = rng.uniform(-np.pi, np.pi)
        curv = rng.uniform(-0.3, 0.3)
        s = np.cumsum(rng.uniform(0.05, 0.25, frames)) - 0.1
        s[: rng.integers(1, 4)] = s[0]  # the robot stands still for a few frames at the start
        yaw = yaw0 + curv * s
        x = np.cumsum(np.r_[0, np.diff(s)] * np.cos(yaw)) + rng.uniform(-1, 1)
        y = np.cumsum(np.r_[0, np.diff(s)] * np.sin(yaw)) + rng.uniform(-1, 1)
        poses.append(np.c_[x, y, yaw])
        eps.append(np.full(frames, e))
        goals.append([x[-1] + 0.3, y[-1] - 0.2])
        scenes.append(1 if empty_scene and e == episodes - 1 else 0)
    poses = np.concatenate(poses).astype(np.float32)
    n = len(poses)
    f = g.create_group("frames")
    f.create_array("rgb", data=rng.integers(0, 255, (n, *hw, 3), dtype=np.uint8), chunks=(8, *hw, 3))
    depth = rng.uniform(0.2, 4.0, (n, *hw)).astype(np.float32)
    depth[0, 0, 0], depth[1, 0, 1] = np.nan, np.inf  # invalid values the loader must zero and count
    f.create_array("depth", data=depth, chunks=(8, *hw))
    f.create_array("pose", data=poses)
    f.create_array("episode", data=np.concatenate(eps).astype(np.int64))
    e = g.create_group("episodes")
    e.create_array("scene", data=np.array(scenes, np.int64))
    e.create_array("goal", data=np.array(goals, np.float32))
    pts = np.concatenate([ring_points(c, r) for c, r in [((0.5, 0.5), 0.3), ((-1.0, 1.5), 0.5), ((2.0, -1.0), 0.4)]])
    g.create_group("scenes/0").create_array("points", data=pts)
    if empty_scene:
        g.create_group("scenes/1").create_array("points", data=np.zeros((0, 3), np.float32))
    A.commit_zarr(g, path)
    return path


@pytest.fixture
def make_store(tmp_path, tiny_cfg):
    """make_store(name, **kw) -> path of a new synthetic store under tmp_path."""
    return lambda name, **kw: write_synthetic_store(tmp_path / name, tiny_cfg, **kw)


@pytest.fixture
def synthetic_store(make_store):
    return make_store("synth.zarr")
