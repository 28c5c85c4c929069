import numpy as np
import pytest
import torch
import zarr

from navcmpo.data.dataset import NavDataset, split_episodes
from navcmpo.data.labels import label_store
from navcmpo.errors import NavcmpoError
from navcmpo.frames import robot_to_world, world_to_robot


def _labelled(make_store, tiny_cfg, name="l.zarr"):
    cfg = tiny_cfg.model_copy(update={"labels": tiny_cfg.labels.model_copy(update={"robot_radius": 0.3})})
    path = make_store(name)
    label_store(path, cfg)
    return path, cfg


def test_store_without_labels_says_run_label(synthetic_store, tiny_cfg):
    with pytest.raises(NavcmpoError, match="run `navcmpo data label"):
        NavDataset(synthetic_store, tiny_cfg)


def test_item_shapes_and_episode_goal_in_robot_frame(make_store, tiny_cfg):
    path, cfg = _labelled(make_store, tiny_cfg)
    ds = NavDataset(path, cfg, later_goal_prob=0.0)
    root = zarr.open_group(str(path), mode="r")
    A, N = cfg.labels.num_aug, cfg.sim.rgb_history
    item = ds[5]
    assert item["rgb"].shape == (N, 16, 16, 3) and item["rgb"].dtype == torch.uint8
    assert item["depth"].shape == (16, 16) and item["depth"].dtype == torch.float32
    assert item["traj"].shape == (24, 3) and item["traj_aug"].shape == (A, 24, 3)
    assert item["opp"].shape == (12,) and item["critic_aug"].shape == (A,) and item["critic_expert"].shape == ()
    pose = root["frames/pose"][5].astype(float)
    goal = root["episodes/goal"][0].astype(float)
    np.testing.assert_allclose(item["goal"].numpy(), world_to_robot(goal, pose), atol=1e-5)
    # with the episode goal the recomputed critic equals the one stored by `data label`
    assert float(item["critic_expert"]) == pytest.approx(float(root["labels/critic_expert"][5]), abs=1e-4)
    np.testing.assert_allclose(item["critic_aug"].numpy(), root["labels/critic_aug"][5], atol=1e-4)
    assert ds.stats.keys() == {"delta_mean", "delta_std"}


def test_history_is_zero_padded_and_depth_sanitised(make_store, tiny_cfg):
    path, cfg = _labelled(make_store, tiny_cfg)
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"rgb_history": 3, "history_stride": 2})})
    ds = NavDataset(path, cfg)
    rgb = zarr.open_group(str(path), mode="r")["frames/rgb"]
    item = ds[2]  # frames 0 (pad: -2), 0 and 2 -> slot 0 is padding
    assert item["rgb"][0].sum() == 0
    np.testing.assert_array_equal(item["rgb"][1].numpy(), rgb[0])
    np.testing.assert_array_equal(item["rgb"][2].numpy(), rgb[2])
    assert int(ds[0]["depth_invalid"]) == 1 and float(ds[0]["depth"][0, 0]) == 0.0  # NaN
    assert int(ds[1]["depth_invalid"]) == 1 and float(ds[1]["depth"][0, 1]) == 0.0  # inf
    first = ds.history[np.flatnonzero(ds.index == 30)[0]]  # first frame of episode 1 never reads episode 0
    assert np.all(first[:-1] == -1) and first[-1] == 30


def test_odometry_items_are_what_the_env_would_have_given(make_store, tiny_cfg):
    from navcmpo.sim.history import PoseHistory

    path, cfg = _labelled(make_store, tiny_cfg)
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"odometry": 4})})
    ds = NavDataset(path, cfg, later_goal_prob=0.0)
    poses = zarr.open_group(str(path), mode="r")["frames/pose"][:].astype(np.float64)
    history = PoseHistory(4)
    for f in range(30, 40):  # episode 1's first frames: its padding repeats frame 30, never episode 0's
        want = history.push(poses[f])
        item = ds[int(np.flatnonzero(ds.index == f)[0])]
        assert item["odom"].shape == (4, 3)
        np.testing.assert_allclose(item["odom"].numpy(), want, atol=1e-5)
    assert "odom" not in NavDataset(path, tiny_cfg.model_copy(update={"labels": cfg.labels}))[0]


def test_grid_items_are_what_the_env_would_have_given(make_store, tiny_cfg):
    """The loader's local grid of frame f is DepthMemory's after pushing the episode's frames up to f (the same
    sanitised depth, poses and camera): a policy trains on the grid NavEnv and the server give it."""
    from navcmpo.sim.memory import DepthCamera, DepthMemory
    from navcmpo.sim.robots import get_robot

    path, cfg = _labelled(make_store, tiny_cfg)
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"memory": 3, "memory_cells": 16})})
    ds = NavDataset(path, cfg, later_goal_prob=0.0)
    root = zarr.open_group(str(path), mode="r")
    poses = root["frames/pose"][:].astype(np.float64)
    memory = DepthMemory(cfg.sim, DepthCamera.of(get_robot("dingo"), 16, 16))  # the store records no camera
    marked = 0
    for f in range(30, 40):  # episode 1: its first frames never read episode 0's
        item = ds[int(np.flatnonzero(ds.index == f)[0])]
        depth = np.nan_to_num(root["frames/depth"][f], nan=0.0, posinf=0.0)
        want = memory.push(np.where((depth >= cfg.sim.depth_min) & (depth <= cfg.sim.depth_max), depth, 0), poses[f])
        assert item["grid"].shape == (2, 16, 16)
        np.testing.assert_array_equal(item["grid"].numpy(), want)
        marked += int(want.sum())
    assert marked > 0
    assert "grid" not in NavDataset(path, tiny_cfg.model_copy(update={"labels": cfg.labels}))[0]


def test_a_built_stores_grid_is_back_projected_with_the_camera_it_records(labelled_tiny):
    """`data build` records robots/dingo's camera: the loader's grid over the stored frames is the env's (the
    robot's camera model on the same depth and poses); a camera other than the record gives another grid."""
    from navcmpo.config import load_config
    from navcmpo.sim.memory import DepthCamera, DepthMemory
    from navcmpo.sim.robots import get_robot

    cfg = load_config("tiny", overrides=["sim.memory=3", "sim.memory_cells=16"])
    ds = NavDataset(labelled_tiny, cfg, later_goal_prob=0.0)
    root = zarr.open_group(str(labelled_tiny), mode="r")
    first = np.flatnonzero(root["frames/episode"][:] == 0)
    right = DepthMemory(cfg.sim, DepthCamera.of(get_robot("dingo"), 32, 32))
    wrong = DepthMemory(cfg.sim, DepthCamera.of(get_robot("go2"), 32, 32))
    differs = False
    for f in first[:12]:
        item = ds[int(np.flatnonzero(ds.index == f)[0])]
        depth, pose = root["frames/depth"][f], root["frames/pose"][f].astype(np.float64)[:3]
        np.testing.assert_array_equal(item["grid"].numpy(), right.push(depth, pose))
        differs |= not np.array_equal(item["grid"].numpy(), wrong.push(depth, pose))
    assert differs


def test_a_share_of_the_items_has_no_goal_where_the_policy_trains_without_one(make_store, tiny_cfg):
    """model.goal_kinds [point, none]: about stage1.nogoal_share of the items have a NaN goal and critic labels
    of safety alone; a point-goal config gives every item a goal."""
    from navcmpo.data.labels import critic_from_unsafe

    path, cfg = _labelled(make_store, tiny_cfg)
    nogoal = cfg.model_copy(update={"model": cfg.model.model_copy(update={"goal_kinds": ["point", "none"]}),
                                    "stage1": cfg.stage1.model_copy(update={"nogoal_share": 0.5})})
    ds, ref = NavDataset(path, nogoal), NavDataset(path, cfg)
    ds.reseed(3)
    ref.reseed(3)
    items, plain = ds.__getitems__(list(range(60))), ref.__getitems__(list(range(60)))
    none = [it for it in items if not torch.isfinite(it["goal"]).all()]
    assert 15 <= len(none) <= 45
    for it in none:
        assert not torch.isfinite(it["goal_world"]).any()
        f = int(it["frame"])
        want = -ds.lambda_c * ds.unsafe_expert[f]
        assert float(it["critic_expert"]) == pytest.approx(want, abs=1e-5)
        np.testing.assert_allclose(it["critic_aug"].numpy(), -ds.lambda_c * ds.unsafe_aug[f], atol=1e-5)
    assert all(torch.isfinite(it["goal"]).all() for it in plain)
    assert critic_from_unsafe(0.25, np.zeros((24, 2)), [np.nan, np.nan], 5.0, 0.1) == pytest.approx(-1.25)


def test_nogoal_critic_labels_reward_moving_on_from_the_odometry_trail(make_store, tiny_cfg):
    """stage1.nogoal_explore w: a no-goal item's critic labels add w x the distance from each trajectory's last
    waypoint to the nearest of the odometry window's positions and the robot's own; items with a goal keep
    theirs, and a trajectory that turns back along the trail scores below one that moves on."""
    from navcmpo.data.labels import trail_distance

    path, cfg = _labelled(make_store, tiny_cfg)
    sim = cfg.sim.model_copy(update={"odometry": 4})
    base = cfg.model_copy(update={"sim": sim, "model": cfg.model.model_copy(update={"goal_kinds": ["point", "none"]}),
                                  "stage1": cfg.stage1.model_copy(update={"nogoal_share": 0.5})})
    explore = base.model_copy(update={"stage1": base.stage1.model_copy(update={"nogoal_explore": 0.5})})
    ds, ref = NavDataset(path, explore), NavDataset(path, base)
    ds.reseed(3)
    ref.reseed(3)
    picked = list(range(30, 90))
    items, plain = ds.__getitems__(picked), ref.__getitems__(picked)
    moved = 0
    for it, p in zip(items, plain):
        if torch.isfinite(it["goal"]).all():  # a goal: the labels do not change
            assert float(it["critic_expert"]) == float(p["critic_expert"])
            continue
        trail = np.concatenate([it["odom"].numpy()[None, :, :2].astype(np.float64), np.zeros((1, 1, 2))], axis=1)
        want_e = float(p["critic_expert"]) + 0.5 * trail_distance(it["traj"].numpy()[None].astype(np.float64), trail)[0]
        want_a = p["critic_aug"].numpy() + 0.5 * trail_distance(it["traj_aug"].numpy()[None].astype(np.float64), trail)[0]
        assert float(it["critic_expert"]) == pytest.approx(want_e, abs=1e-5)
        np.testing.assert_allclose(it["critic_aug"].numpy(), want_a, atol=1e-5)
        moved += float(it["critic_expert"]) > float(p["critic_expert"]) + 1e-3
    assert moved >= 5  # the expert moves on: its labels gain
    # a trail that passes where a trajectory ends: put the oldest odometry pose of a no-goal item there
    for i, (it, p) in enumerate(zip(items, plain)):
        if not torch.isfinite(it["goal"]).all():
            break
    item = picked[i]
    end = robot_to_world(it["traj"].numpy()[-1, :2].astype(np.float64), it["pose"].numpy())
    ds.poses = ds.poses.copy()
    ds.poses[ds.odom_frames[item, 0], :2] = end
    ds.reseed(3)
    again = ds.__getitems__(picked)[i]
    assert float(again["critic_expert"]) == pytest.approx(float(p["critic_expert"]), abs=1e-4)  # no progress left
    # image and pixel goals are goals: their labels are those of the position they show
    kinds = {"goal_kinds": ["point", "none", "image", "pixel"]}
    every = [base.model_copy(update={"model": base.model.model_copy(update=kinds),
                                     "stage1": base.stage1.model_copy(update={"nogoal_explore": w, "image_share": 0.4,
                                                                              "pixel_share": 0.5})})
             for w in (0.0, 0.5)]
    runs = []
    for c in every:
        d = NavDataset(path, c)
        d.reseed(5)
        runs.append(d.__getitems__(picked))
    given = 0
    for a, b in zip(*runs):
        if torch.isfinite(a["goal_image_xy"]).all() or torch.isfinite(a["goal_pixel_xy"]).all():
            given += 1
            assert float(a["critic_expert"]) == float(b["critic_expert"])
            assert torch.equal(a["critic_aug"], b["critic_aug"])
    assert given >= 5
    trail = np.array([[[-1.0, 0.0], [-0.5, 0.0], [0.0, 0.0]]])  # came from behind
    on = np.stack([np.linspace(0.1, 2.4, 24), np.zeros(24)], 1)  # straight on
    back = np.stack([np.linspace(0.1, -1.0, 24), np.full(24, 0.2)], 1)  # back along the trail
    d = trail_distance(np.stack([on, back])[None], trail)[0]
    np.testing.assert_allclose(d, [2.4, np.hypot(0.0, 0.2)], atol=1e-9)


def test_later_goals_come_from_the_same_episode(make_store, tiny_cfg):
    path, cfg = _labelled(make_store, tiny_cfg)
    ds = NavDataset(path, cfg, episodes=[1], later_goal_prob=1.0)
    poses = zarr.open_group(str(path), mode="r")["frames/pose"][:].astype(float)
    assert len(ds) == 30 and set(ds.episode) == {1}
    later = 0
    for i in range(len(ds)):
        item = ds[i]
        f = int(item["frame"])
        g = robot_to_world(item["goal"].numpy().astype(float), poses[f])
        d = np.linalg.norm(poses[:, :2] - g, axis=1)
        j = int(np.argmin(d))
        if d[j] < 1e-4:
            later += 1
            assert 30 <= j < 60 and j > f
    assert later > 0
    ds.reseed([0, 7])
    a = [ds[i]["goal"] for i in range(5)]
    ds.reseed([0, 7])
    assert all(torch.equal(x, ds[i]["goal"]) for i, x in enumerate(a))


def test_dataloader_with_two_workers_and_split(make_store, tiny_cfg):
    path, cfg = _labelled(make_store, tiny_cfg)
    train, val = split_episodes(path, 0.34, seed=0)
    assert sorted(train + val) == [0, 1, 2] and len(val) == 1
    ds = NavDataset(path, cfg, episodes=train)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=2, shuffle=True)
    frames = []
    for batch in loader:
        assert batch["rgb"].shape[1:] == (cfg.sim.rgb_history, 16, 16, 3)
        frames.extend(batch["frame"].tolist())
    assert sorted(frames) == sorted(ds.index.tolist())


def test_in_memory_items_equal_the_streamed_ones(make_store, tiny_cfg):
    path, cfg = _labelled(make_store, tiny_cfg)
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"rgb_history": 3, "history_stride": 2})})
    streamed, held = NavDataset(path, cfg), NavDataset(path, cfg, in_memory_bytes=2**30)
    assert held.in_memory and not streamed.in_memory
    assert not NavDataset(path, cfg, in_memory_bytes=held.store_bytes - 1).in_memory  # over the budget: per batch
    items = [0, 2, 2, 31, 60, 17, 1]  # padding, a repeated frame, episode starts, the NaN and inf depth frames
    for _ in range(2):  # a second read sees the same: making items leaves the RAM copy as it was
        for ds in (streamed, held):
            ds.reseed(7)
        for a, b in zip(streamed.__getitems__(items), held.__getitems__(items)):
            assert a.keys() == b.keys()
            for k in a:
                torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, equal_nan=True)
    assert np.isnan(held._memory["depth"][0, 0, 0])  # sanitised in the item, not in RAM


def test_in_memory_dataset_reaches_spawned_workers(make_store, tiny_cfg):
    path, cfg = _labelled(make_store, tiny_cfg)
    streamed = NavDataset(path, cfg, later_goal_prob=0.0)
    held = NavDataset(path, cfg, later_goal_prob=0.0, in_memory_bytes=2**30)
    loader = torch.utils.data.DataLoader(held, batch_size=16, num_workers=1, multiprocessing_context="spawn",
                                         worker_init_fn=_assert_worker_in_memory)
    for batch in loader:
        ref = streamed.__getitems__(batch["frame"].tolist())
        for k in ("rgb", "depth", "goal", "traj", "opp"):
            torch.testing.assert_close(batch[k], torch.stack([r[k] for r in ref]), rtol=0, atol=0)


def _assert_worker_in_memory(_worker_id):
    assert torch.utils.data.get_worker_info().dataset.in_memory
