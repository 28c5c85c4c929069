"""The Stage 1 training loader over a labelled episodes store.

An item is one frame f of an episode (tensors; N = cfg.sim.rgb_history, A augmentations):
- `rgb` (N,H,W,3) uint8, oldest -> newest, frames f - stride*(N-1) ... f with
  stride = cfg.sim.history_stride recorded frames; history slots before the
  episode's first frame are zeros (NavDP's padding; NavEnv pads the same way).
- `depth` (H,W) float32 metres of frame f; NaN/inf and values outside
  [sim.depth_min, sim.depth_max] become 0 (invalid), their count is `depth_invalid`.
- `goal` (2,) float32 in the robot frame of f: the episode goal, or with
  probability cfg.labels.later_goal_prob the position of a later frame of the
  same episode (as NavDP samples goals). A later goal is drawn only among
  frames at least one trajectory horizon (W * spacing) further along the
  path, so the expert trajectory label still leads towards it. Episodes
  driven (partly) by a policy (`episodes/beta` < 1, from `data aggregate`)
  always take their episode goal: their path is not the expert's.
  With "none" in cfg.model.goal_kinds a share cfg.stage1.nogoal_share of the items has no goal: `goal` and
  `goal_world` NaN, their critic labels safety alone (NavDP trains its no-goal branch on the same
  trajectories), plus with cfg.stage1.nogoal_explore that weight x labels.trail_distance to the odometry
  window's positions and the frame's own (moving on, not back).
  With "image" in cfg.model.goal_kinds a share cfg.stage1.image_share of the items that can take a later
  goal and have not been drawn without one has an image goal: `goal_image` (H,W,3) float32 is the RGB of a later frame drawn as
  for later goals (NavDP's image goals are later frames of the same trajectory; with cfg.stage1.image_near from
  that many metres along the path instead of one horizon), `goal_image_xy` (2,) the
  position it was taken at in the robot frame of f (the auxiliary head's target), `goal` NaN, and the critic
  labels and `goal_world` are those of that position. Items without an image goal have both NaN (so that a
  batch can mix goal kinds: NavPolicy.encode).
  With "pixel" in cfg.model.goal_kinds a share cfg.stage1.pixel_share of the items with neither no goal nor
  an image goal has its goal (the episode's or a later frame's, drawn as above) as a pixel: `goal_pixel` (2,)
  float32 is where the goal on the floor lies in the item's depth frame (navcmpo.sim.memory.pixel_goal with the
  episode's camera: off-screen, the edge it lies beyond), `goal_pixel_xy` (2,) the goal in the robot frame,
  `goal` NaN; items without one have both NaN. Every item can take one, the last metres before an episode's
  goal and the episodes a policy drove included.
- `traj` (24,3), `traj_aug` (A,24,3), `opp` (12,) from the labels group, and
  `critic_expert` (), `critic_aug` (A,) recomputed for the sampled goal from the
  stored unsafe fractions: s = -lambda_c * unsafe + lambda_g * (|g - tau_1| - |g - tau_W|).
- `odom` (P,3) float32 with cfg.sim.odometry = P > 0: the poses of frames f-P ... f-1 in the robot
  frame of f, those before the episode's first frame its first pose (as NavEnv's PoseHistory). Like the
  RGB history it counts recorded frames: planning steps in stores of `data build` and `data aggregate`,
  the source's frames in ingested ones (whose spacing in time NavEnv then does not reproduce).
- `grid` (2,G,G) float32 with cfg.sim.memory = M > 0: the local grid (navcmpo.sim.memory) of the depth of
  frames f-M ... f placed with their poses in the robot frame of f (frames before the episode's first are its
  first, as NavEnv's DepthMemory adds nothing for them), back-projected with the camera the store records.
- `frame` () int64 index of f in the store; `pose` (3,) float64 its world pose,
  `goal_world` (2,) float64 the goal in the world, `scene` () int64 its scene.

Window indices and goal ranges are computed once in the constructor; images
and labels are read per item from the Zarr chunks, or, where they fit in
`in_memory_bytes`, from copies read once into RAM (per batch the Zarr reads take
nearly all of the loader's time: 260-361 samples/s against about 10,000 from RAM,
default preset, benchmarks/bench_labels.py). The same items come out either way. The Zarr
handles are opened lazily in each process, so the dataset works with DataLoader
workers.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from navcmpo.data.labels import critic_from_unsafe, episode_bounds, odometry_trail, trail_distance
from navcmpo.errors import NavcmpoError
from navcmpo.frames import arc_length, poses_to_robot, world_to_robot
from navcmpo.sim.memory import DepthCamera, local_grid, pixel_goal


# what an item reads per frame: key -> path in the store
_ARRAYS = {"rgb": "frames/rgb", "depth": "frames/depth", "opp": "labels/opp",
           "traj": "labels/traj_expert", "traj_aug": "labels/traj_aug"}


def _episode_goals(root) -> np.ndarray:
    return np.asarray(root["episodes/goal"][:], dtype=np.float64)[:, :2]


def _episode_cameras(root, cfg) -> dict:
    """{episode: DepthCamera} for the store's depth images: each episode's own camera where the store keeps one
    per episode (ingested data: episodes/intrinsics, episodes/base_to_camera), else its robot's record
    (robots/<name>; episodes/robot says whose episode where the store mixes robots), else the robot's model."""
    from navcmpo.data.labels import store_robots
    from navcmpo.sim.robots import get_robot

    episodes = dict(root["episodes"].arrays())
    n = root["episodes/scene"].shape[0]
    if "intrinsics" in episodes and "base_to_camera" in episodes:
        K, T = (np.asarray(episodes[k][:], dtype=np.float64) for k in ("intrinsics", "base_to_camera"))
        return {e: DepthCamera(K[e], T[e]) for e in range(n)}
    h, w = root["frames/depth"].shape[1:]
    names = store_robots(root) or [cfg.data.robot]
    cameras = {}
    for name in names:
        if "robots" in root and name in root["robots"].group_keys():
            rec = root[f"robots/{name}"]
            cameras[name] = DepthCamera(np.asarray(rec["intrinsics"][:], dtype=np.float64),
                                        np.asarray(rec["base_to_camera"][:], dtype=np.float64))
        else:
            cameras[name] = DepthCamera.of(get_robot(name), h, w)
    if len(names) > 1 and "robot" in episodes:
        return {e: cameras[str(r)] for e, r in enumerate(np.asarray(episodes["robot"][:]).reshape(-1))}
    return dict.fromkeys(range(n), cameras[names[0]])


def split_episodes(path, val_fraction: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """Random split of the store's episodes into (train, val) episode indices.

    With val_fraction > 0 and at least two episodes, each side gets at least one.
    """
    from navcmpo.artifacts import open_zarr

    if not 0 <= val_fraction < 1:
        raise NavcmpoError(f"val_fraction must be in [0, 1), got {val_fraction}")
    root = open_zarr(path, "navcmpo.episodes")
    used = np.unique(np.asarray(root["frames/episode"][:]))
    perm = np.random.default_rng(seed).permutation(used)
    n_val = int(round(len(used) * val_fraction))
    if val_fraction > 0 and len(used) > 1:
        n_val = min(max(n_val, 1), len(used) - 1)
    return sorted(int(e) for e in perm[n_val:]), sorted(int(e) for e in perm[:n_val])


class NavDataset(torch.utils.data.Dataset):
    """Frames of a labelled episodes store as training items (see the module docstring)."""

    def __init__(self, path, cfg, episodes=None, *, later_goal_prob: float | None = None, in_memory_bytes: int = 0):
        from navcmpo.artifacts import open_subgroup, open_zarr

        self.path, self.cfg = str(path), cfg
        root = open_zarr(path, "navcmpo.episodes")
        labels = open_subgroup(path, "labels", "navcmpo.labels", hint=f"run `navcmpo data label {path}`")
        self.poses = np.asarray(root["frames/pose"][:], dtype=np.float64)[:, :3]
        episode = np.asarray(root["frames/episode"][:], dtype=np.int64)
        if labels["opp"].shape[0] != len(episode):
            raise NavcmpoError(
                f"{path}: labels cover {labels['opp'].shape[0]} frames but the store has {len(episode)}; "
                f"run `navcmpo data label {path} --overwrite`"
            )
        self.goals = _episode_goals(root)
        self.scenes = np.asarray(root["episodes/scene"][:], dtype=np.int64)
        expert_driven = np.ones(len(self.goals), dtype=bool)
        if "beta" in dict(root["episodes"].arrays()):
            expert_driven = np.asarray(root["episodes/beta"][:]) >= 1.0
        attrs = dict(labels.attrs)
        self.labels_attrs = attrs
        missing = [k for k in ("lambda_c", "lambda_g", "delta_mean", "delta_std") if k not in attrs]
        missing += [k for k in ("unsafe_expert", "unsafe_aug") if k not in dict(labels.arrays())]
        if missing:
            raise NavcmpoError(f"{path}: the labels group lacks {', '.join(missing)}; "
                               f"run `navcmpo data label {path} --overwrite`")
        self.lambda_c, self.lambda_g = float(attrs["lambda_c"]), float(attrs["lambda_g"])
        self._stats = {"delta_mean": list(attrs["delta_mean"]), "delta_std": list(attrs["delta_std"])}
        self.unsafe_expert = np.asarray(labels["unsafe_expert"][:], dtype=np.float64)
        self.unsafe_aug = np.asarray(labels["unsafe_aug"][:], dtype=np.float64)
        self.later_goal_prob = cfg.labels.later_goal_prob if later_goal_prob is None else float(later_goal_prob)
        self.index = self._select(episode, episodes)
        self.episode = episode[self.index]
        # (M,) metres from each item's pose to the nearest obstacle (its closest OPP sector)
        self.obstacle_distance = np.asarray(labels["opp"][:], dtype=np.float32)[self.index].min(axis=1)
        self._windows(episode, float(attrs.get("waypoints", 24)) * float(attrs.get("spacing", 0.1)), expert_driven)
        self.cameras = _episode_cameras(root, cfg) if cfg.sim.memory or "pixel" in cfg.model.goal_kinds else None
        self._handles = None
        self._pid = None
        self._rng = None
        self._memory = None
        arrays = {k: root[v] for k, v in _ARRAYS.items()}
        self.store_bytes = int(sum(a.nbytes for a in arrays.values()))  # the whole store's, whatever `episodes` picks
        if in_memory_bytes and self.store_bytes <= in_memory_bytes:
            self._memory = {k: np.asarray(a[:]) for k, a in arrays.items()}

    @property
    def in_memory(self) -> bool:
        return self._memory is not None

    def _select(self, episode: np.ndarray, episodes) -> np.ndarray:
        if episodes is None:
            index = np.arange(len(episode))
        else:
            wanted = np.asarray(sorted(set(int(e) for e in episodes)), dtype=np.int64)
            unknown = np.setdiff1d(wanted, np.unique(episode))
            if len(unknown):
                raise NavcmpoError(f"{self.path}: episodes {unknown.tolist()} are not in the store")
            index = np.flatnonzero(np.isin(episode, wanted))
        if len(index) == 0:
            raise NavcmpoError(f"{self.path}: no frames selected; the store or the episode list is empty")
        return index

    def _windows(self, episode: np.ndarray, horizon: float, expert_driven: np.ndarray) -> None:
        """History indices (M,N) with -1 for padding, and later-goal frame ranges [lo, hi) per item."""
        starts, ends = episode_bounds(episode)
        n_hist, stride = self.cfg.sim.rgb_history, self.cfg.sim.history_stride
        hist = self.index[:, None] + stride * np.arange(-(n_hist - 1), 1)[None, :]
        self.history = np.where(hist >= starts[self.index, None], hist, -1)
        past = self.index[:, None] + np.arange(-self.cfg.sim.odometry, 0)[None, :]
        self.odom_frames = np.maximum(past, starts[self.index, None])
        seen = self.index[:, None] + np.arange(-self.cfg.sim.memory, 1)[None, :]
        self.memory_frames = np.maximum(seen, starts[self.index, None])
        # Distance along the whole frame sequence, monotone, so one searchsorted serves all episodes.
        cum = arc_length(self.poses, episode)
        self.later_lo = np.searchsorted(cum, cum[self.index] + horizon, side="left")
        self.later_hi = np.where(expert_driven[self.episode], ends[self.index], self.later_lo)
        near = self.cfg.stage1.image_near  # image goals may start nearer than the horizon: the last metres too
        self.image_lo = self.later_lo if near is None else np.searchsorted(cum, cum[self.index] + near, side="left")
        self.image_hi = np.where(expert_driven[self.episode], ends[self.index], self.image_lo)

    @property
    def stats(self) -> dict:
        return {k: list(v) for k, v in self._stats.items()}

    def __len__(self) -> int:
        return len(self.index)

    def __getstate__(self):
        state = self.__dict__.copy()
        state.update(_handles=None, _pid=None, _rng=None)  # each worker opens its own handles
        return state

    def _open(self):
        if self._handles is None or self._pid != os.getpid():
            import zarr

            if self._memory is not None:
                self._handles = self._memory
            else:
                root = zarr.open_group(self.path, mode="r")
                self._handles = {k: root[v] for k, v in _ARRAYS.items()}
            self._pid = os.getpid()
            self._rng = np.random.default_rng(torch.initial_seed())  # distinct per DataLoader worker and epoch
        return self._handles

    def reseed(self, seed) -> None:
        """Restart the item randomness (goal sampling) from `seed` (int or sequence of ints), e.g. per batch."""
        self._open()
        self._rng = np.random.default_rng(seed)

    def _later_frames(self, items: np.ndarray, prob: float, image: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """((B,) bool: the items that take a later frame, with chance `prob` where they have one; (B,) the frame
        each of those takes, drawn uniformly among its later frames (`image`: from stage1.image_near along the
        path), 0 for the others)."""
        lo, hi = (self.image_lo[items], self.image_hi[items]) if image else (self.later_lo[items], self.later_hi[items])
        take = (lo < hi) & (self._rng.random(len(items)) < prob)
        j = lo + np.floor(self._rng.random(len(items)) * np.maximum(hi - lo, 1)).astype(np.int64)
        return take, np.where(take, j, 0)

    def _goals(self, items: np.ndarray) -> np.ndarray:
        """(B,) item indices -> (B,2) goals in the world frame (episode goal or a later frame's position)."""
        later, j = self._later_frames(items, self.later_goal_prob)
        return np.where(later[:, None], self.poses[j, :2], self.goals[self.episode[items]])

    def _sanitise(self, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B,H,W) depth -> the same with invalid values 0, and (B,) counts of values made invalid."""
        sim = self.cfg.sim
        depth = np.asarray(depth, dtype=np.float32)
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(depth) | (depth < sim.depth_min) | (depth > sim.depth_max)
        invalid = np.count_nonzero(bad & (depth != 0), axis=(1, 2))
        depth[bad] = 0.0
        return depth, invalid

    @staticmethod
    def _rows(arr, rows: np.ndarray) -> np.ndarray:
        """arr[rows]: indexed directly in RAM, else with one Zarr read of the distinct rows (chunks are fetched
        concurrently)."""
        if isinstance(arr, np.ndarray):
            return arr[rows]
        uniq, inverse = np.unique(rows, return_inverse=True)
        return np.asarray(arr.oindex[uniq])[inverse.reshape(-1)]

    def _grids(self, h, items: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(B, 2, G, G) local grids of the items (their memory frames' depth and poses)."""
        seen = self.memory_frames[items]  # (B, M + 1)
        depth, _ = self._sanitise(self._rows(h["depth"], seen.reshape(-1)))
        depth = depth.reshape(*seen.shape, *depth.shape[1:])
        rel = poses_to_robot(self.poses[seen], poses[:, None])
        episodes = self.episode[items]
        return np.stack([local_grid(depth[b], rel[b], self.cameras[episodes[b]], self.cfg.sim)
                         for b in range(len(items))])

    def __getitem__(self, i: int) -> dict:
        return self.__getitems__([i])[0]

    def __getitems__(self, indices) -> list[dict]:
        """Items of a batch, read with one Zarr access per array (DataLoader calls this when present)."""
        h = self._open()
        items = np.asarray(indices, dtype=np.int64)
        frames = self.index[items]
        hist = self.history[items]
        valid = hist >= 0
        rgb = np.zeros((*hist.shape, *h["rgb"].shape[1:]), dtype=np.uint8)
        if valid.any():
            rgb[valid] = self._rows(h["rgb"], hist[valid])
        depth, invalid = self._sanitise(self._rows(h["depth"], frames))
        poses = self.poses[frames]
        goal_world = self._goals(items)
        kinds = self.cfg.model.goal_kinds
        none = np.zeros(len(items), dtype=bool)
        if "none" in kinds:  # no goal (NaN) for a share of the items: exploration
            none = self._rng.random(len(items)) < self.cfg.stage1.nogoal_share
        image = np.zeros(len(items), dtype=bool)
        if "image" in kinds:  # of the others, the position of the later frame the goal image shows
            image, shown = self._later_frames(items, self.cfg.stage1.image_share, image=True)
            image &= ~none
            goal_world = np.where(image[:, None], self.poses[shown, :2], goal_world)
        pixel = np.zeros(len(items), dtype=bool)
        if "pixel" in kinds:  # of the rest, the goal marked where the current frame shows it
            pixel = (self._rng.random(len(items)) < self.cfg.stage1.pixel_share) & ~none & ~image
        goal_world = np.where(none[:, None], np.nan, goal_world)
        scene = self.scenes[self.episode[items]]
        goal = np.stack([world_to_robot(g, p) for g, p in zip(goal_world, poses)])
        traj = self._rows(h["traj"], frames).astype(np.float64)
        aug = self._rows(h["traj_aug"], frames).astype(np.float64)
        past = poses_to_robot(self.poses[self.odom_frames[items]], poses[:, None]) if self.cfg.sim.odometry else None
        lambda_e = self.cfg.stage1.nogoal_explore if none.any() else 0.0
        explore_e = explore_a = None
        if lambda_e:
            trail = odometry_trail(past, len(items))
            explore_e, explore_a = trail_distance(traj, trail), trail_distance(aug, trail)
        crit_e = critic_from_unsafe(self.unsafe_expert[frames], traj, goal, self.lambda_c, self.lambda_g,
                                    explore_e, lambda_e)
        crit_a = critic_from_unsafe(self.unsafe_aug[frames], aug, goal[:, None], self.lambda_c, self.lambda_g,
                                    explore_a, lambda_e)
        opp = self._rows(h["opp"], frames)
        odom = None if past is None else past.astype(np.float32)
        grid = self._grids(h, items, poses) if self.cfg.sim.memory else None
        goal_image = image_xy = None
        if "image" in kinds:
            goal_image = np.full((len(items), *h["rgb"].shape[1:]), np.nan, dtype=np.float32)
            if image.any():
                goal_image[image] = self._rows(h["rgb"], shown[image])
            image_xy = np.where(image[:, None], goal, np.nan).astype(np.float32)
            goal = np.where(image[:, None], np.nan, goal)  # the point goal hidden: the image is the goal
        goal_pixel = pixel_xy = None
        if "pixel" in kinds:
            h_img, w_img = depth.shape[1:]
            goal_pixel = np.full((len(items), 2), np.nan, dtype=np.float32)
            for b in np.flatnonzero(pixel):
                goal_pixel[b] = pixel_goal(self.cameras[int(self.episode[items[b]])], goal[b], h_img, w_img)
            pixel_xy = np.where(pixel[:, None], goal, np.nan).astype(np.float32)
            goal = np.where(pixel[:, None], np.nan, goal)
        f32 = torch.float32
        return [
            {
                **({"odom": torch.from_numpy(odom[b])} if odom is not None else {}),
                **({"grid": torch.from_numpy(grid[b])} if grid is not None else {}),
                **({"goal_image": torch.from_numpy(goal_image[b]), "goal_image_xy": torch.from_numpy(image_xy[b])}
                   if goal_image is not None else {}),
                **({"goal_pixel": torch.from_numpy(goal_pixel[b]), "goal_pixel_xy": torch.from_numpy(pixel_xy[b])}
                   if goal_pixel is not None else {}),
                "rgb": torch.from_numpy(rgb[b]),
                "depth": torch.from_numpy(depth[b]),
                "goal": torch.as_tensor(goal[b], dtype=f32),
                "traj": torch.as_tensor(traj[b], dtype=f32),
                "traj_aug": torch.as_tensor(aug[b], dtype=f32),
                "critic_expert": torch.as_tensor(crit_e[b], dtype=f32),
                "critic_aug": torch.as_tensor(crit_a[b], dtype=f32),
                "opp": torch.as_tensor(opp[b], dtype=f32),
                "depth_invalid": torch.as_tensor(int(invalid[b]), dtype=torch.int64),
                "frame": torch.as_tensor(int(frames[b]), dtype=torch.int64),
                "pose": torch.as_tensor(poses[b], dtype=torch.float64),
                "goal_world": torch.as_tensor(goal_world[b], dtype=torch.float64),
                "scene": torch.as_tensor(int(scene[b]), dtype=torch.int64),
            }
            for b in range(len(items))
        ]
