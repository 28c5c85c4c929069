import numpy as np
import pytest
import zarr

from navcmpo.data import labels as L
from navcmpo.data.augment import AUG_KINDS, augment_trajectories
from navcmpo.errors import ArtifactError
from navcmpo.frames import resample_arclength


def brute_opp(points, poses, sectors=12, max_dist=5.0):
    out = np.full((len(poses), sectors), max_dist)
    for n, (x, y, yaw) in enumerate(poses):
        for px, py, _ in points:
            d = np.hypot(px - x, py - y)
            b = (np.arctan2(py - y, px - x) - yaw + np.pi / sectors) % (2 * np.pi)
            k = min(int(b // (2 * np.pi / sectors)), sectors - 1)
            out[n, k] = min(out[n, k], d)
    return out


def brute_critic(traj, points, goal, d_safe, lc=5.0, lg=0.1):
    d = np.array([[np.hypot(*(w[:2] - p[:2])) for p in points] for w in traj]).min(axis=1)
    return -lc * np.mean(d < d_safe) + lg * (np.hypot(*(goal - traj[0, :2])) - np.hypot(*(goal - traj[-1, :2])))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_opp_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-6, 6, (300, 3))
    poses = np.c_[rng.uniform(-4, 4, (40, 2)), rng.uniform(-np.pi, np.pi, 40)]
    np.testing.assert_allclose(L.opp_labels(points, poses), brute_opp(points, poses), rtol=1e-9, atol=1e-9)


def test_opp_empty_scene_gives_clipped_maximum():
    poses = np.zeros((3, 3))
    assert np.all(L.opp_labels(np.zeros((0, 3)), poses) == 5.0)
    assert np.all(L.opp_labels(None, poses, max_dist=4.0) == 4.0)


def test_opp_sector_zero_is_the_heading_and_ccw():
    pose = np.array([[1.0, 1.0, np.pi / 2]])
    ahead, left = np.array([[1.0, 3.0, 0.0]]), np.array([[-1.0, 1.0, 0.0]])
    assert L.opp_labels(ahead, pose)[0, 0] == pytest.approx(2.0)
    assert L.opp_labels(left, pose)[0, 3] == pytest.approx(2.0)  # 90 degrees CCW = sector 3


@pytest.mark.parametrize("seed", [0, 1])
def test_critic_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-3, 3, (200, 3))
    tree = L.obstacle_tree(points)
    trajs = np.cumsum(rng.normal(0, 0.1, (10, 24, 3)), axis=1)
    goals = rng.uniform(-3, 3, (10, 2))
    got = L.critic_scores(trajs, tree, goals, d_safe=0.3)
    want = [brute_critic(t, points, g, 0.3) for t, g in zip(trajs, goals)]
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert np.all(L.critic_scores(trajs, None, goals, 0.3) >= -1.0)  # no obstacles: never unsafe


@pytest.mark.parametrize("seed", range(4))
def test_augmented_trajectories_keep_waypoints_and_spacing(seed):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 3.0, 200)
    path = np.c_[t, 0.4 * np.sin(t)]
    expert = resample_arclength(path, 0.1, 24)
    short = resample_arclength(path[:20], 0.1, 24)  # an episode that ends within the horizon
    obstacles = np.array([[1.2, 0.3], [0.5, -2.0]])
    for traj in (expert, short):
        aug = augment_trajectories(traj, rng, 8, kinds=AUG_KINDS, obstacles=obstacles)
        assert aug.shape == (8, 24, 3)
        steps = np.linalg.norm(np.diff(np.concatenate([np.zeros((8, 1, 2)), aug[..., :2]], axis=1), axis=1), axis=-1)
        np.testing.assert_allclose(steps, 0.1, atol=2e-3)
        assert np.all(np.isfinite(aug))


def test_rotation_angle_is_bounded():
    rng = np.random.default_rng(0)
    straight = resample_arclength(np.c_[np.linspace(0, 3, 50), np.zeros(50)], 0.1, 24)
    aug = augment_trajectories(straight, rng, 50, kinds=("rotate",))
    heading = np.arctan2(aug[:, -1, 1], aug[:, -1, 0])
    assert np.all(np.abs(heading) <= np.pi / 3 + 1e-6) and np.ptp(heading) > 1.0


def test_label_store_values(synthetic_store, tiny_cfg):
    cfg = _cfg(tiny_cfg, num_aug=4)
    L.label_store(synthetic_store, cfg)
    root = zarr.open_group(str(synthetic_store), mode="r")
    lab = root["labels"]
    n = root["frames/pose"].shape[0]
    assert lab["traj_expert"].shape == (n, 24, 3) and lab["traj_aug"].shape == (n, 4, 24, 3)
    assert lab.attrs["d_safe"] == pytest.approx(0.4) and len(lab.attrs["delta_std"]) == 3
    poses, episode = root["frames/pose"][:].astype(float), root["frames/episode"][:]
    points = root["scenes/0/points"][:]
    goal = root["episodes/goal"][:]
    for f in (0, 7, 29, 45):  # frame 29 is the last of its episode: zero motion
        np.testing.assert_allclose(lab["opp"][f], brute_opp(points, poses[f : f + 1])[0], atol=1e-4)
        e = episode[f]
        rest = poses[f : np.flatnonzero(episode == e)[-1] + 1]
        want = resample_arclength(rest[:, :2], 0.1, 24, start_yaw=poses[f, 2])
        got_world = L.to_world(lab["traj_expert"][f : f + 1], poses[f : f + 1])[0]
        np.testing.assert_allclose(got_world[:, :2], want[:, :2], atol=1e-4)
        crit = brute_critic(got_world, points, goal[e], 0.4)
        assert lab["critic_expert"][f] == pytest.approx(crit, abs=1e-4)
    assert np.all(lab["traj_expert"][29] == pytest.approx(0.0, abs=1e-6))
    assert lab["unsafe_aug"][:].mean() > lab["unsafe_expert"][:].mean()  # augmentations give unsafe examples


def test_label_twice_refuses_without_overwrite(synthetic_store, tiny_cfg):
    cfg = _cfg(tiny_cfg)
    L.label_store(synthetic_store, cfg)
    with pytest.raises(ArtifactError, match="--overwrite"):
        L.label_store(synthetic_store, cfg)
    L.label_store(synthetic_store, cfg, overwrite=True)


def _cfg(tiny_cfg, **labels):
    return tiny_cfg.model_copy(update={"labels": tiny_cfg.labels.model_copy(update={"robot_radius": 0.3, **labels})})


def test_workers_give_identical_labels(make_store, tiny_cfg):
    one, two = make_store("one.zarr", empty_scene=True), make_store("two.zarr", empty_scene=True)
    L.label_store(one, _cfg(tiny_cfg, chunk_frames=32))
    L.label_store(two, _cfg(tiny_cfg, chunk_frames=32, workers=2))
    a, b = zarr.open_group(str(one / "labels"), mode="r"), zarr.open_group(str(two / "labels"), mode="r")
    for name in ("opp", "traj_expert", "traj_aug", "critic_expert", "critic_aug", "unsafe_aug"):
        np.testing.assert_array_equal(a[name][:], b[name][:])
    assert np.all(a["opp"][60:] == 5.0)  # the last episode's scene has no obstacle points


def test_no_augmentation_and_missing_scene(make_store, tiny_cfg):
    from navcmpo.data.dataset import NavDataset

    path = make_store("a0.zarr")
    L.label_store(path, _cfg(tiny_cfg, num_aug=0))
    item = NavDataset(path, _cfg(tiny_cfg, num_aug=0))[3]
    assert item["traj_aug"].shape == (0, 24, 3) and item["critic_aug"].shape == (0,)
    bad = make_store("bad.zarr")
    del zarr.open_group(str(bad), mode="a")["scenes/0"]
    with pytest.raises(ArtifactError, match=r"scenes \[0\] have no scenes/<k>/points"):
        L.label_store(bad, _cfg(tiny_cfg))
