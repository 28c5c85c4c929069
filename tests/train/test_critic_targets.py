"""TrueScorer gives the labels' critic score to the labelled trajectory, for any sampled goal."""

import numpy as np
import zarr

from navcmpo.config import load_config
from navcmpo.data.dataset import NavDataset
from navcmpo.train.critic_targets import TrueScorer


def test_scorer_matches_the_labels_and_sees_obstacles(labelled_tiny):
    cfg = load_config("tiny")
    ds = NavDataset(labelled_tiny, cfg)  # later goals included: the loader rescored them
    items = ds.__getitems__(list(range(0, len(ds), max(1, len(ds) // 8))))
    scorer = TrueScorer(labelled_tiny, ds.labels_attrs)
    traj = np.stack([it["traj"].numpy() for it in items])[:, None]
    pose = np.stack([it["pose"].numpy() for it in items])
    scene = np.array([int(it["scene"]) for it in items])
    goal = np.stack([it["goal_world"].numpy() for it in items])
    got = scorer(traj, pose, scene, goal)[:, 0]
    want = np.array([float(it["critic_expert"]) for it in items])
    np.testing.assert_allclose(got, want, atol=1e-4)
    # a trajectory driven straight through the nearest obstacle point scores lower than standing still
    root = zarr.open_group(str(labelled_tiny), mode="r")
    pts = root[f"scenes/{scene[0]}/points"][:, :2].astype(float)
    p = pose[0]
    near = pts[np.argmin(np.linalg.norm(pts - p[:2], axis=1))]
    c, s = np.cos(p[2]), np.sin(p[2])
    local = np.array([c * (near[0] - p[0]) + s * (near[1] - p[1]), -s * (near[0] - p[0]) + c * (near[1] - p[1])])
    line = np.linspace(0, 1, 24)[:, None] * local[None]
    hit = np.concatenate([line, np.zeros((24, 1))], 1)[None, None]
    still = np.zeros((1, 1, 24, 3))
    assert scorer(hit, pose[:1], scene[:1], goal[:1])[0, 0] < scorer(still, pose[:1], scene[:1], goal[:1])[0, 0]


def test_scorer_gives_no_goal_items_the_loaders_progress_term(labelled_tiny):
    """stage1.nogoal_explore: the scorer, given the items' odometry, scores no-goal items' labelled trajectories
    as the loader labels them, progress term included."""
    cfg = load_config("tiny", overrides=["model.goal_kinds=[point, none]", "stage1.nogoal_share=0.9",
                                         "stage1.nogoal_explore=0.5", "sim.odometry=4"])
    ds = NavDataset(labelled_tiny, cfg)
    items = [it for it in ds.__getitems__(list(range(0, len(ds), max(1, len(ds) // 12))))
             if not np.isfinite(it["goal_world"].numpy()).all()]
    assert len(items) >= 5
    stack = {k: np.stack([it[k].numpy() for it in items]) for k in ("traj", "pose", "goal_world", "odom")}
    scene = np.array([int(it["scene"]) for it in items])
    args = (stack["traj"][:, None], stack["pose"], scene, stack["goal_world"])
    got = TrueScorer(labelled_tiny, ds.labels_attrs, 0.5)(*args, stack["odom"])[:, 0]
    want = np.array([float(it["critic_expert"]) for it in items])
    np.testing.assert_allclose(got, want, atol=1e-4)
    alone = TrueScorer(labelled_tiny, ds.labels_attrs)(*args)[:, 0]  # safety alone
    assert (got > alone + 1e-3).sum() >= len(items) // 2
