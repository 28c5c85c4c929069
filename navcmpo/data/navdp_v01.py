"""Reader of NavDP's v0.1 layout for `navcmpo data ingest --format navdp-v0.1` (see navcmpo.data.ingest).

Every directory below SRC holding a `data.json` is one trajectory, one episode
with its own scene: `rgb/<t>.jpg`, `depth/<t>.png`, `data.json` with
`camera_trajectory`, `camera_intrinsic`, `camera_extrinsic`, and `path.ply`
(or `path.pcd`) whose points coloured (0, 0, 0.5) are the obstacles.
"""

from __future__ import annotations

import json
from pathlib import Path

from navcmpo.data.sources import (
    Damaged,
    SourceEpisode,
    SourceScene,
    as_matrices,
    cloud_file,
    intrinsics_matrix,
    read_image,
    read_points,
    try_read,
)


def _json_field(doc: dict, key: str, path: Path):
    if key not in doc:
        raise Damaged(path, f"no '{key}' field")
    return doc[key]


def _v01_episode(traj: Path):
    def load() -> SourceEpisode:
        path = traj / "data.json"
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise Damaged(path, f"unreadable JSON ({exc})") from exc
        if not isinstance(doc, dict):
            raise Damaged(path, "not a JSON object")
        poses = as_matrices(_json_field(doc, "camera_trajectory", path), "camera_trajectory", path)
        K = intrinsics_matrix(_json_field(doc, "camera_intrinsic", path), path)
        ext = doc.get("camera_extrinsic")
        ext = None if ext is None else as_matrices(ext, "camera_extrinsic", path)[0]

        def frames():
            for t in range(len(poses)):
                rgb = try_read(read_image, traj / "rgb" / f"{t}.jpg")
                depth = try_read(read_image, traj / "depth" / f"{t}.png", depth=True)
                yield t, rgb, depth

        return SourceEpisode(str(traj), poses, K, ext, frames)

    return load


def read_navdp_v01(src: Path) -> list[SourceScene]:
    """One scene per trajectory directory (a directory with data.json)."""
    scenes = []
    for traj in sorted(p.parent for p in src.rglob("data.json")):
        cloud = cloud_file(traj, "path")
        scenes.append(SourceScene(str(traj), lambda c=cloud: read_points(c, obstacle_colour=True), [_v01_episode(traj)]))
    return scenes
