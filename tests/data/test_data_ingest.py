import json

import numpy as np
import pytest
import trimesh
import zarr
from PIL import Image
from scipy.spatial.transform import Rotation

from navcmpo.data.ingest import ingest_dataset
from navcmpo.errors import NavcmpoError
from navcmpo.sim.robots import get_robot

T = 6  # frames per fixture episode
HW = (32, 32)  # the tiny preset's image size, so depth compares pixel for pixel


def base_poses(t0=0.0, n=T):
    t = t0 + 0.3 * np.arange(n)
    return np.c_[1.0 + t, 0.5 * np.sin(t), np.arctan2(0.5 * np.cos(t), 1.0)]


def camera_to_world(pose):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    wb = np.array([[c, -s, 0, pose[0]], [s, c, 0, pose[1]], [0, 0, 1, 0], [0, 0, 0, 1]])
    return wb @ get_robot("dingo").base_to_camera()


def raw_depth(t):
    d = np.full(HW, 10000 + 1000 * t, np.uint16)
    d[0, 0], d[1, 1] = 0, 60000  # invalid, and 6 m: beyond depth_max
    return d


K = [[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]]
OBSTACLES = np.array([[2.0, 1.0, 0.2], [2.0, 1.0, 0.6], [3.0, -1.0, 0.3]])


def write_cloud(path, colour_path_points=True):
    pts = np.concatenate([OBSTACLES, [[1.0, 0.0, 0.0], [1.3, 0.1, 0.0]]])
    colours = np.array([[0, 0, 128, 255]] * 3 + [[0, 0, 0, 255]] * 2, np.uint8)
    trimesh.PointCloud(pts if colour_path_points else OBSTACLES, colors=colours if colour_path_points else None).export(path)


def make_v01(root, quaternions=False):
    for k, name in enumerate(["scene1/traj_a", "scene1/traj_b"]):
        traj = root / name
        (traj / "rgb").mkdir(parents=True)
        (traj / "depth").mkdir()
        poses = base_poses(t0=k)
        for t in range(T):
            Image.fromarray(np.full((*HW, 3), 40 * t, np.uint8)).save(traj / "rgb" / f"{t}.jpg")
            Image.fromarray(raw_depth(t)).save(traj / "depth" / f"{t}.png")
        cams = [camera_to_world(p) for p in poses]
        if quaternions and k == 1:
            cams = [np.r_[m[:3, 3], Rotation.from_matrix(m[:3, :3]).as_quat()].tolist() for m in cams]
        else:
            cams = [m.tolist() for m in cams]
        doc = {"camera_trajectory": cams, "camera_intrinsic": K,
               "camera_extrinsic": get_robot("dingo").base_to_camera().tolist()}
        (traj / "data.json").write_text(json.dumps(doc))
        write_cloud(traj / "path.ply")
    (root / "scene1/traj_a/rgb/2.jpg").write_bytes(b"not a jpeg")  # one damaged frame
    return root


def check_store(out, want_poses, summary):
    root = zarr.open_group(str(out), mode="r")
    assert root["frames/rgb"].shape == (summary["frames"], *HW, 3)
    np.testing.assert_allclose(root["frames/pose"][:], want_poses, atol=1e-5)
    return root


def test_ingest_v01_poses_depth_points_and_damaged_frame(tmp_path, tiny_cfg):
    src = make_v01(tmp_path / "src", quaternions=True)
    out = tmp_path / "v01.zarr"
    summary = ingest_dataset(src, out, "navdp-v0.1", tiny_cfg)
    assert summary["episodes"] == 2 and summary["frames"] == 2 * T - 1 and summary["skipped_frames"] == 1
    assert "traj_a/rgb/2.jpg" in summary["damaged"][0]
    keep = [t for t in range(T) if t != 2]
    want = np.concatenate([base_poses(0)[keep], base_poses(1)])
    root = check_store(out, want, summary)
    depth = root["frames/depth"][:]
    assert depth[0, 5, 5] == pytest.approx(1.0) and depth[2, 5, 5] == pytest.approx(1.3)  # frame 3 of traj_a
    assert depth[0, 0, 0] == 0.0 and depth[0, 1, 1] == 0.0 and summary["depth_out_of_range"] == 2 * T - 1
    np.testing.assert_allclose(root["scenes/0/points"][:], OBSTACLES, atol=1e-6)  # path points dropped
    np.testing.assert_allclose(root["episodes/goal"][1], base_poses(1)[-1, :2], atol=1e-5)
    assert root.attrs["robot"] == "dingo" and root["robots/dingo/intrinsics"].shape == (3, 3)


def test_ingest_strict_fails_on_first_damaged_file(tmp_path, tiny_cfg):
    src = make_v01(tmp_path / "src")
    with pytest.raises(NavcmpoError, match="rgb/2.jpg"):
        ingest_dataset(src, tmp_path / "s.zarr", "navdp-v0.1", tiny_cfg, strict=True)
    assert not (tmp_path / "s.zarr").exists() and not (tmp_path / "s.zarr.partial").exists()
    (src / "scene1/traj_b/data.json").write_text("{broken")
    summary = ingest_dataset(src, tmp_path / "n.zarr", "navdp-v0.1", tiny_cfg)
    assert summary["episodes"] == 1 and summary["skipped_episodes"] == 1
    with pytest.raises(NavcmpoError, match="--overwrite"):
        ingest_dataset(src, tmp_path / "n.zarr", "navdp-v0.1", tiny_cfg)


def test_ingest_errors_name_the_problem(tmp_path, tiny_cfg):
    with pytest.raises(NavcmpoError, match="not a directory"):
        ingest_dataset(tmp_path / "nope", tmp_path / "x.zarr", "navdp-v0.1", tiny_cfg)
    (tmp_path / "empty").mkdir()
    with pytest.raises(NavcmpoError, match="no navdp-lerobot dataset found"):
        ingest_dataset(tmp_path / "empty", tmp_path / "x.zarr", "navdp-lerobot", tiny_cfg)
    with pytest.raises(NavcmpoError, match="unknown format"):
        ingest_dataset(tmp_path / "empty", tmp_path / "x.zarr", "rosbag", tiny_cfg)


def test_missing_optional_dependency_names_the_extra():
    from navcmpo.data.lerobot import _require

    with pytest.raises(NavcmpoError, match=r"navcmpo\[lerobot\]"):
        _require("no_such_module_for_navcmpo", "videos")


# ---------------------------------------------------------------- LeRobot layout


def write_video(path, frames, depth):
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("ffv1" if depth else "mpeg4", rate=10)
        stream.pix_fmt = "gray16le" if depth else "yuv420p"
        stream.width, stream.height = HW[1], HW[0]
        for img in frames:
            frame = av.VideoFrame.from_ndarray(img, format="gray16le" if depth else "rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_parquet(path, episode, poses):
    import pyarrow as pa
    import pyarrow.parquet as pq

    order = np.r_[1, 0, np.arange(2, T)]  # rows out of order: frame_index sorts them
    ext = get_robot("dingo").base_to_camera().reshape(-1).tolist()
    table = pa.table({
        "episode_index": [episode] * T,
        "frame_index": order.tolist(),
        "observation.camera_pose": [camera_to_world(poses[t]).reshape(-1).tolist() for t in order],
        "observation.camera_intrinsic": [np.reshape(K, -1).tolist()] * T,
        "observation.camera_extrinsic": [ext] * T,
    })
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def make_lerobot(root):
    scene = root / "scene_a"
    (scene / "meta").mkdir(parents=True)
    features = {"observation.images.rgb": {"dtype": "video"}, "observation.images.depth": {"dtype": "video"}}
    (scene / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "features": features}))
    write_cloud(scene / "meta/pointcloud.ply", colour_path_points=False)
    rgb = [np.full((*HW, 3), 30 * t, np.uint8) for t in range(T)]
    for e in range(2):
        write_parquet(scene / f"data/chunk-000/episode_{e:06d}.parquet", e, base_poses(t0=e))
    write_video(scene / "videos/chunk-000/observation.images.rgb/episode_000000.mp4", rgb, False)
    write_video(scene / "videos/chunk-000/observation.images.depth/episode_000000.mkv", [raw_depth(t) for t in range(T)], True)
    for t in range(T):  # episode 1 as image folders instead of videos
        for key, img in (("rgb", Image.fromarray(rgb[t])), ("depth", Image.fromarray(raw_depth(t)))):
            folder = scene / f"images/observation.images.{key}/episode_000001"
            folder.mkdir(parents=True, exist_ok=True)
            img.save(folder / f"frame_{t:06d}.png")
    return root


def test_ingest_lerobot_videos_and_image_folders(tmp_path, tiny_cfg):
    src = make_lerobot(tmp_path / "lr")
    out = tmp_path / "lr.zarr"
    summary = ingest_dataset(src, out, "navdp-lerobot", tiny_cfg)
    assert summary["episodes"] == 2 and summary["frames"] == 2 * T and not summary["damaged"]
    root = check_store(out, np.concatenate([base_poses(0), base_poses(1)]), summary)
    depth = root["frames/depth"][:]
    np.testing.assert_allclose(depth[:T, 5, 5], 1.0 + 0.1 * np.arange(T), atol=1e-6)  # lossless 16-bit video
    np.testing.assert_allclose(depth[T:, 5, 5], 1.0 + 0.1 * np.arange(T), atol=1e-6)
    assert np.all(depth[:, 1, 1] == 0.0)
    assert abs(int(root["frames/rgb"][3, 5, 5, 0]) - 90) <= 6  # lossy video, close to the source colour
    np.testing.assert_allclose(root["scenes/0/points"][:], OBSTACLES, atol=1e-6)
    np.testing.assert_array_equal(root["episodes/scene"][:], [0, 0])


def test_ingested_store_labels_and_loads(tmp_path, tiny_cfg):
    from navcmpo.data.dataset import NavDataset
    from navcmpo.data.labels import label_store

    src = make_lerobot(tmp_path / "lr")
    out = tmp_path / "lr.zarr"
    ingest_dataset(src, out, "navdp-lerobot", tiny_cfg)
    label_store(out, tiny_cfg)
    labels = zarr.open_group(str(out / "labels"), mode="r")
    assert labels.attrs["d_safe"] == pytest.approx(get_robot("dingo").radius + tiny_cfg.labels.safety_margin)
    item = NavDataset(out, tiny_cfg)[T + 2]
    assert item["rgb"].shape == (tiny_cfg.sim.rgb_history, *HW, 3) and item["traj"].shape == (24, 3)
    # the local grid back-projects each episode's depth with that episode's own camera, as recorded
    cfg = tiny_cfg.model_copy(update={"sim": tiny_cfg.sim.model_copy(update={"memory": 2})})
    ds = NavDataset(out, cfg)
    root = zarr.open_group(str(out), mode="r")
    for e in range(root["episodes/scene"].shape[0]):
        np.testing.assert_array_equal(ds.cameras[e].K, root["episodes/intrinsics"][e])
        np.testing.assert_array_equal(ds.cameras[e].base_to_camera, root["episodes/base_to_camera"][e])
    assert ds[T + 2]["grid"].shape == (2, cfg.sim.memory_cells, cfg.sim.memory_cells)


def test_pcd_cloud_reads_with_open3d_or_names_the_extra(tmp_path):
    from navcmpo.data.sources import read_points

    path = tmp_path / "cloud.pcd"
    header = "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n"
    path.write_text(header + "\n".join(" ".join(map(str, p)) for p in OBSTACLES) + "\n")
    try:
        import open3d  # noqa: F401
    except ImportError:
        with pytest.raises(NavcmpoError, match=r"navcmpo\[open3d\]"):
            read_points(path, obstacle_colour=False)
        return
    np.testing.assert_allclose(read_points(path, obstacle_colour=False), OBSTACLES, atol=1e-6)


def test_lerobot_images_embedded_in_parquet(tmp_path, tiny_cfg):
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    def png(img):
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG")
        return {"bytes": buf.getvalue(), "path": None}

    scene = tmp_path / "src/scene_b"
    write_parquet(scene / "data/chunk-000/episode_000000.parquet", 0, base_poses())
    table = pq.read_table(scene / "data/chunk-000/episode_000000.parquet")
    order = table.column("frame_index").to_pylist()
    table = table.append_column("observation.images.rgb", pa.array([png(np.full((*HW, 3), 10 * t, np.uint8)) for t in order]))
    table = table.append_column("observation.images.depth", pa.array([png(raw_depth(t)) for t in order]))
    pq.write_table(table, scene / "data/chunk-000/episode_000000.parquet")
    (scene / "meta").mkdir()
    write_cloud(scene / "meta/pointcloud.ply", colour_path_points=False)
    summary = ingest_dataset(tmp_path / "src", tmp_path / "e.zarr", "navdp-lerobot", tiny_cfg)
    root = check_store(tmp_path / "e.zarr", base_poses(), summary)
    np.testing.assert_allclose(root["frames/depth"][:, 5, 5], 1.0 + 0.1 * np.arange(T), atol=1e-6)
    np.testing.assert_array_equal(root["frames/rgb"][:, 0, 0, 0], 10 * np.arange(T))
