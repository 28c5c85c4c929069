"""Writes converted episodes into a `navcmpo.episodes` store, one episode at a time.

Arrays (data_schemas/episodes.v1.json): frames/{rgb,depth,pose,episode} plus
frames/camera_to_world (N,4,4); episodes/{scene,goal,frame_start,num_frames,
intrinsics,base_to_camera} (the source folder of each episode in the attribute
`episodes.sources`); scenes/<k>/points; robots/<name>/{intrinsics,base_to_camera};
the robot name in the root attribute `robot`. Frames are appended as each
episode is converted, so memory does not grow with the dataset.
"""

from __future__ import annotations

import shutil

import numpy as np

from navcmpo.artifacts import commit_zarr, create_zarr, partial_path

_FRAME_CHUNK = 8


class EpisodeStoreWriter:
    def __init__(self, out, cfg, parents: list[dict], robot: str, *, overwrite: bool = False, attrs: dict | None = None):
        self.out, self.robot = out, robot
        h, w = cfg.sim.image_height, cfg.sim.image_width
        self.group, _ = create_zarr(out, "navcmpo.episodes", cfg.to_dict(), parents, overwrite=overwrite,
                                    attrs={"robot": robot, **(attrs or {})})
        f = self.group.create_group("frames")
        self.frames = {
            "rgb": f.create_array("rgb", shape=(0, h, w, 3), chunks=(_FRAME_CHUNK, h, w, 3), dtype="uint8"),
            "depth": f.create_array("depth", shape=(0, h, w), chunks=(_FRAME_CHUNK, h, w), dtype="float32"),
            "pose": f.create_array("pose", shape=(0, 3), chunks=(4096, 3), dtype="float32"),
            "episode": f.create_array("episode", shape=(0,), chunks=(4096,), dtype="int64"),
            "camera_to_world": f.create_array("camera_to_world", shape=(0, 4, 4), chunks=(1024, 4, 4), dtype="float32"),
        }
        self.episodes: dict[str, list] = {k: [] for k in
                                          ("scene", "goal", "frame_start", "num_frames", "source", "intrinsics",
                                           "base_to_camera")}
        self.num_scenes = 0
        self.num_frames = 0

    def add_scene(self, points: np.ndarray, source: str) -> int:
        k = self.num_scenes
        g = self.group.create_group(f"scenes/{k}")
        g.create_array("points", data=np.asarray(points, dtype=np.float32).reshape(-1, 3))
        g.attrs.update(family="external", source=source)
        self.num_scenes += 1
        return k

    def add_episode(self, ep) -> None:
        """`ep`: a navcmpo.data.ingest.Episode."""
        e = len(self.episodes["scene"])
        n = len(ep.pose)
        self.frames["rgb"].append(ep.rgb)
        self.frames["depth"].append(ep.depth.astype(np.float32))
        self.frames["pose"].append(ep.pose.astype(np.float32))
        self.frames["episode"].append(np.full(n, e, dtype=np.int64))
        self.frames["camera_to_world"].append(ep.camera_to_world.astype(np.float32))
        for key, value in (("scene", ep.scene), ("goal", ep.pose[-1, :2]), ("frame_start", self.num_frames),
                           ("num_frames", n), ("source", ep.source), ("intrinsics", ep.intrinsics),
                           ("base_to_camera", ep.base_to_camera)):
            self.episodes[key].append(value)
        self.num_frames += n

    def commit(self):
        g = self.group.create_group("episodes")
        ep = self.episodes
        g.create_array("scene", data=np.asarray(ep["scene"], dtype=np.int64))
        g.create_array("goal", data=np.asarray(ep["goal"], dtype=np.float32).reshape(-1, 2))
        g.create_array("frame_start", data=np.asarray(ep["frame_start"], dtype=np.int64))
        g.create_array("num_frames", data=np.asarray(ep["num_frames"], dtype=np.int64))
        g.attrs["sources"] = list(ep["source"])  # an attribute: zarr v3 has no stable string dtype
        g.create_array("intrinsics", data=np.asarray(ep["intrinsics"], dtype=np.float32).reshape(-1, 3, 3))
        g.create_array("base_to_camera", data=np.asarray(ep["base_to_camera"], dtype=np.float32).reshape(-1, 4, 4))
        r = self.group.create_group(f"robots/{self.robot}")
        r.create_array("intrinsics", data=np.asarray(ep["intrinsics"][0], dtype=np.float32))
        r.create_array("base_to_camera", data=np.asarray(ep["base_to_camera"][0], dtype=np.float32))
        return commit_zarr(self.group, self.out)

    def abort(self) -> None:
        """Remove the partial store: an ingest has no --resume, so a partial one is of no use."""
        shutil.rmtree(partial_path(self.out), ignore_errors=True)
