"""Labels of an episodes store (DESIGN section 3): OPP, trajectories, critic scores.

- OPP: per 30-degree sector around the robot (sector 0 centred on the heading,
  counter-clockwise), the XY distance to the nearest obstacle point, clipped
  at `opp_max`. A scene without obstacle points gives `opp_max` everywhere.
- Expert trajectory (cfg.labels.trajectory): `plan` (default) takes the
  privileged planner's answer at the frame's pose (`frames/expert`, recorded by
  `data build` and `data aggregate`): it leads to the goal from wherever the
  robot is, on or off the expert's own path. `trace`, and stores without
  `frames/expert` (ingested data), use the episode's own future poses
  resampled at 0.1 m arc length in the robot frame; where the episode ends
  within the horizon the remaining waypoints stay at its last position.
- Augmented trajectories: `navcmpo.data.augment`.
- Critic: s = -lambda_c * unsafe + lambda_g * (|g - tau_1| - |g - tau_W|),
  unsafe = fraction of waypoints whose XY distance D to the nearest obstacle
  point is below d_safe. `unsafe` is stored too, so a loader can rescore a
  trajectory for another goal without the point cloud.

All nearest-neighbour work goes through scipy's cKDTree, vectorised over
poses and waypoints. Shapes: N frames, P points, A augmentations, W
waypoints, S sectors.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from navcmpo.config import LabelConfig
from navcmpo.data.augment import augment_trajectories
from navcmpo.frames import arc_length, per_row, poses_to_world

__all__ = ["augment_trajectories", "critic_from_unsafe", "critic_scores", "label_store", "obstacle_tree", "opp_labels",
           "odometry_trail", "trail_distance", "unsafe_fraction"]

_PAIR_BUDGET = 2_000_000  # (pose, point) pairs held at once by opp_labels


def obstacle_tree(points: np.ndarray) -> cKDTree | None:
    """KD-tree over the XY of (P,3) obstacle points; None for an empty cloud."""
    pts = np.asarray(points, dtype=np.float64)
    xy = pts.reshape(-1, pts.shape[-1])[:, :2] if pts.size else np.zeros((0, 2))
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) == 0:
        return None
    return cKDTree(np.unique(xy, axis=0))  # obstacle surfaces repeat XY at many heights


def _as_tree(tree_or_points) -> cKDTree | None:
    if tree_or_points is None or isinstance(tree_or_points, cKDTree):
        return tree_or_points
    return obstacle_tree(tree_or_points)


def opp_labels(tree_or_points, poses: np.ndarray, sectors: int = 12, max_dist: float = 5.0) -> np.ndarray:
    """(N,3) world poses -> (N,S) nearest obstacle XY distance per sector, clipped at max_dist."""
    tree = _as_tree(tree_or_points)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    out = np.full((len(poses), sectors), float(max_dist))
    if tree is None or len(poses) == 0:
        return out
    width = 2 * np.pi / sectors
    # Chunk the poses so that the list of (pose, point) pairs within max_dist stays bounded.
    probe = tree.query_ball_point(poses[:: max(1, len(poses) // 16), :2], max_dist, return_length=True)
    chunk = int(max(1, _PAIR_BUDGET // max(1.0, float(np.max(probe)))))
    for lo in range(0, len(poses), chunk):
        p = poses[lo : lo + chunk]
        pairs = cKDTree(p[:, :2]).sparse_distance_matrix(tree, max_dist, output_type="ndarray")
        i, j, d = pairs["i"], pairs["j"], pairs["v"]
        rel = tree.data[j] - p[i, :2]
        bearing = np.mod(np.arctan2(rel[:, 1], rel[:, 0]) - p[i, 2] + width / 2, 2 * np.pi)
        sector = np.minimum((bearing // width).astype(np.int64), sectors - 1)
        flat = out[lo : lo + chunk].reshape(-1)
        np.minimum.at(flat, i * sectors + sector, d)
        out[lo : lo + chunk] = flat.reshape(-1, sectors)
    return out


def unsafe_fraction(traj_world: np.ndarray, tree, d_safe: float) -> np.ndarray:
    """(..., W, 2+) world waypoints -> (...) fraction with obstacle distance D < d_safe."""
    tree = _as_tree(tree)
    xy = np.asarray(traj_world, dtype=np.float64)[..., :2]
    if tree is None:
        return np.zeros(xy.shape[:-2])
    d, _ = tree.query(xy.reshape(-1, 2), distance_upper_bound=d_safe)  # beyond d_safe -> inf
    return (d < d_safe).reshape(xy.shape[:-1]).mean(axis=-1)


def critic_from_unsafe(unsafe, traj, goal_xy, lambda_c: float, lambda_g: float, explore=None,
                       lambda_e: float = 0.0) -> np.ndarray:
    """Critic score from unsafe fractions (...), waypoints (..., W, 2+) and goal (..., 2) in one frame; where the
    goal is NaN (no goal: exploration) the score is safety, plus `lambda_e` x `explore` (...) where given
    (trail_distance: how far the trajectory moves on from where the robot has been)."""
    traj = np.asarray(traj, dtype=np.float64)
    goal = np.asarray(goal_xy, dtype=np.float64)
    gain = np.linalg.norm(goal - traj[..., 0, :2], axis=-1) - np.linalg.norm(goal - traj[..., -1, :2], axis=-1)
    nogoal = np.isnan(gain)
    progress = lambda_e * np.asarray(explore, dtype=np.float64) if explore is not None and lambda_e else 0.0
    return -lambda_c * np.asarray(unsafe) + np.where(nogoal, progress, lambda_g * np.nan_to_num(gain))


def odometry_trail(past, n: int) -> np.ndarray:
    """(n, P + 1, 2) the positions a robot held: its odometry window `past` (n, P, 2+) in its robot frame (None:
    no odometry) and its own, the origin."""
    here = np.zeros((n, 1, 2))
    return here if past is None else np.concatenate([np.asarray(past, dtype=np.float64)[..., :2], here], axis=1)


def trail_distance(traj, trail) -> np.ndarray:
    """(B, ..., W, 2+) waypoints and (B, P, 2+) positions the robot held (its trail), both in the robot frame ->
    (B, ...) metres from each trajectory's last waypoint to the nearest trail position: what a no-goal
    trajectory adds to where the robot has been."""
    end = np.asarray(traj, dtype=np.float64)[..., -1, :2]
    trail = np.asarray(trail, dtype=np.float64)[..., :2]
    lead = end.reshape(len(end), -1, 2)  # (B, S, 2)
    d = np.linalg.norm(lead[:, :, None, :] - trail[:, None, :, :], axis=-1).min(-1)
    return d.reshape(end.shape[:-1])


def critic_scores(traj_world, tree, goal_xy, d_safe: float, lambda_c: float = 5.0, lambda_g: float = 0.1) -> np.ndarray:
    """(..., W, 2+) world waypoints, goal (..., 2) broadcastable to traj[..., 0, :2] -> scores (...)."""
    return critic_from_unsafe(unsafe_fraction(traj_world, tree, d_safe), traj_world, goal_xy, lambda_c, lambda_g)


def to_world(traj: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N, ..., W, 3) robot-frame poses, one frame pose (N,3) each -> world (N, ..., W, 3)."""
    traj = np.asarray(traj, dtype=np.float64)
    return poses_to_world(traj, per_row(poses, traj.ndim))


def episode_bounds(episode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) episode index, contiguous runs -> (N,) first frame and (N,) one past the last frame of each frame's run."""
    episode = np.asarray(episode)
    n = len(episode)
    starts = np.concatenate([[0], np.flatnonzero(np.diff(episode) != 0) + 1]).astype(np.int64)
    ends = np.concatenate([starts[1:], [n]]).astype(np.int64)
    run = np.repeat(np.arange(len(starts)), ends - starts)
    return starts[run], ends[run]


def arc_lengths(poses: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """(N,) distance travelled since the start of each frame's episode."""
    cum = arc_length(poses, episode)
    first, _ = episode_bounds(episode)
    return cum - cum[first]


# ---------------------------------------------------------------- labelling a store

@dataclass(frozen=True)
class LabelContext:
    """What labelling a store needs in every process: the store's small per-frame arrays and the settings."""

    path: str
    poses: np.ndarray  # (N,3) frame poses
    episode: np.ndarray  # (N,) episode of each frame
    goal: np.ndarray  # (E,2) episode goals
    scene: np.ndarray  # (E,) scene of each episode
    route_xy: np.ndarray  # (M,2) the driven path the expert labels follow (see _route)
    route_s: np.ndarray  # (M,) arc length along it within its episode
    route_end: np.ndarray  # (M,) one past the last route row of the row's episode
    route_row: np.ndarray  # (N,) route row of each frame
    seed: int
    plan: bool  # labels take frames/expert (the planner's answer at each frame), else the driven route
    d_safe: float
    labels: LabelConfig


_CTX: LabelContext | None = None  # this process's context (set by _init_worker)
_TREES: dict = {}  # scene index -> cKDTree | None, cached per process


def _init_worker(ctx: LabelContext | None) -> None:
    global _CTX
    _CTX = ctx
    _TREES.clear()


def _scene_tree(k: int):
    if k not in _TREES:
        import zarr

        root = zarr.open_group(_CTX.path, mode="r")
        _TREES[k] = obstacle_tree(root[f"scenes/{k}/points"][:])
    return _TREES[k]


def _expert_at(f: int) -> np.ndarray:
    """(W,3) robot-frame expert trajectory of frame f along its episode's future driven route."""
    from navcmpo.frames import poses_to_robot, resample_arclength

    c, lc = _CTX, _CTX.labels
    r = int(c.route_row[f])
    end = int(c.route_end[r])
    s = c.route_s
    stop = min(end, r + int(np.searchsorted(s[r:end], s[r] + lc.waypoints * lc.spacing, side="left")) + 1)
    path = np.concatenate([c.poses[f : f + 1, :2], c.route_xy[r + 1 : stop]])
    world = resample_arclength(path, lc.spacing, lc.waypoints, start_yaw=c.poses[f, 2])
    return poses_to_robot(world, c.poses[f])


def _augment_scene(expert, poses, tree, rng) -> np.ndarray:
    """(n,W,3) expert trajectories of frames of one scene -> (n,A,W,3)."""
    from navcmpo.frames import world_to_robot

    lc = _CTX.labels
    A, kinds = lc.num_aug, tuple(lc.aug_kinds)
    near = None
    if tree is not None and "obstacle" in [kinds[a % len(kinds)] for a in range(A)]:
        near = tree.query_ball_point(poses[:, :2], lc.waypoints * lc.spacing)
    out = np.empty((len(expert), A, lc.waypoints, 3))
    for k in range(len(expert)):
        obstacles = world_to_robot(tree.data[near[k]], poses[k]) if near is not None and near[k] else None
        out[k] = augment_trajectories(
            expert[k], rng, A, kinds=kinds, rotate_max=lc.rotate_max, lateral_max=lc.lateral_max,
            spacing=lc.spacing, obstacles=obstacles,
        )
    return out


def _label_chunk(bounds: tuple[int, int]) -> dict:
    """Labels of frames [start, stop): a dict of float32 arrays plus delta sums."""
    c, lc = _CTX, _CTX.labels
    A = lc.num_aug
    start, stop = bounds
    idx = np.arange(start, stop)
    poses = c.poses[idx]
    episode = c.episode[idx]
    rng = np.random.default_rng([c.seed, start])  # fixed chunking: same labels for any worker count
    if c.plan:
        import zarr

        expert = np.asarray(zarr.open_group(c.path, mode="r")["frames/expert"][start:stop], dtype=np.float64)
    else:
        expert = np.stack([_expert_at(int(f)) for f in idx])
    aug = np.empty((len(idx), A, lc.waypoints, 3))
    opp = np.empty((len(idx), lc.opp_sectors))
    unsafe_e, unsafe_a = np.empty(len(idx)), np.empty((len(idx), A))
    scene = c.scene[episode]
    for k in np.unique(scene):
        m = scene == k
        tree = _scene_tree(int(k))
        opp[m] = opp_labels(tree, poses[m], lc.opp_sectors, lc.opp_max)
        aug[m] = _augment_scene(expert[m], poses[m], tree, rng)
        unsafe_e[m] = unsafe_fraction(to_world(expert[m], poses[m]), tree, c.d_safe)
        unsafe_a[m] = unsafe_fraction(to_world(aug[m], poses[m]), tree, c.d_safe)
    goal = c.goal[episode]
    world_e, world_a = to_world(expert, poses), to_world(aug, poses)
    f32 = np.float32
    return {
        "opp": opp.astype(f32),
        "traj_expert": expert.astype(f32),
        "traj_aug": aug.astype(f32),
        "unsafe_expert": unsafe_e.astype(f32),
        "unsafe_aug": unsafe_a.astype(f32),
        "critic_expert": critic_from_unsafe(unsafe_e, world_e, goal, lc.lambda_c, lc.lambda_g).astype(f32),
        "critic_aug": critic_from_unsafe(unsafe_a, world_a, goal[:, None], lc.lambda_c, lc.lambda_g).astype(f32),
        **_delta_sums(expert),
    }


def _delta_sums(expert: np.ndarray) -> dict:
    """The chunk's sums for the stored delta mean and std (the expert trajectories' waypoint steps)."""
    from navcmpo.frames import trajectory_to_deltas

    deltas = trajectory_to_deltas(expert).reshape(-1, 3)
    return {"_sum": deltas.sum(axis=0), "_sumsq": (deltas**2).sum(axis=0), "_count": len(deltas)}


def store_robots(root) -> list[str]:
    """Robot names recorded in an episodes store (root attr `robot`, episodes attrs or `episodes/robot`)."""
    for attrs in (root.attrs, root["episodes"].attrs):
        value = attrs.get("robot")
        if value:
            return [value] if isinstance(value, str) else sorted(set(value))
    if "robot" in dict(root["episodes"].arrays()):
        return sorted({str(v) for v in np.asarray(root["episodes/robot"][:]).reshape(-1)})
    return []


def safety_distance(root, cfg) -> tuple[float, list[str], float]:
    """d_safe = robot radius + cfg.labels.safety_margin; the largest radius when a store mixes robots.

    Returns (d_safe, robot names, radius). A store without a robot record uses cfg.data.robot.
    """
    names = store_robots(root) or [cfg.data.robot]
    if cfg.labels.robot_radius is not None:
        radius = float(cfg.labels.robot_radius)
    else:
        from navcmpo.sim.robots import get_robot

        radius = max(float(get_robot(n).radius) for n in names)
    return radius + float(cfg.labels.safety_margin), names, radius


def _context(path, root, cfg, d_safe: float) -> LabelContext:
    from navcmpo.errors import ArtifactError

    poses = np.asarray(root["frames/pose"][:], dtype=np.float64)[:, :3]
    episode = np.asarray(root["frames/episode"][:], dtype=np.int64)
    goal = np.asarray(root["episodes/goal"][:], dtype=np.float64)[:, :2]
    scene = np.asarray(root["episodes/scene"][:], dtype=np.int64)
    if len(episode) and (episode.min() < 0 or episode.max() >= len(goal)):
        raise ArtifactError(f"{path}: frames/episode refers to episodes outside episodes/goal (0..{len(goal) - 1})")
    have = set(dict(root["scenes"].groups())) if "scenes" in dict(root.groups()) else set()
    missing = sorted({int(k) for k in scene[np.unique(episode)]} - {int(k) for k in have if k.isdigit()})
    if missing:
        raise ArtifactError(f"{path}: scenes {missing} have no scenes/<k>/points; rebuild or re-ingest the store")
    return LabelContext(str(path), poses, episode, goal, scene, **_route(root, poses, episode), seed=int(cfg.seed),
                        plan=_plans(path, root, cfg.labels),
                        d_safe=float(d_safe), labels=cfg.labels)


def _plans(path, root, lc) -> bool:
    """Whether the labels take frames/expert (the planner's answer; else the driven trace)."""
    from navcmpo.errors import ArtifactError

    if lc.trajectory != "plan" or "expert" not in dict(root["frames"].arrays()):
        return False
    plans = root["frames/expert"]
    if plans.shape[1] != lc.waypoints:
        raise ArtifactError(f"{path}: frames/expert has {plans.shape[1]} waypoints, the labels want {lc.waypoints}; "
                            f"set labels.waypoints={plans.shape[1]} or labels.trajectory=trace")
    return True


def _route(root, poses: np.ndarray, episode: np.ndarray) -> dict:
    """The driven path the expert labels follow: the dense `trace/pose` of `data build` when the
    store has it (with `frames/trace_index`), else the frame poses themselves."""
    arrays = dict(root["frames"].arrays())
    if "trace_index" in arrays and "trace" in dict(root.groups()):
        xy = np.asarray(root["trace/pose"][:], dtype=np.float64)[:, :2]
        route_episode = np.asarray(root["trace/episode"][:], dtype=np.int64)
        row = np.asarray(root["frames/trace_index"][:], dtype=np.int64)
    else:
        xy, route_episode, row = poses[:, :2], episode, np.arange(len(poses))
    _, end = episode_bounds(route_episode)
    return {"route_xy": xy, "route_s": arc_lengths(xy, route_episode), "route_end": end, "route_row": row}


def _create_arrays(group, n: int, lc) -> dict:
    ch, A, W = lc.chunk_frames, lc.num_aug, lc.waypoints
    shapes = {
        "opp": (n, lc.opp_sectors), "traj_expert": (n, W, 3), "traj_aug": (n, A, W, 3),
        "critic_expert": (n,), "critic_aug": (n, A), "unsafe_expert": (n,), "unsafe_aug": (n, A),
    }
    return {
        name: group.create_array(name, shape=shape, chunks=(max(1, min(ch, n)),) + tuple(max(1, s) for s in shape[1:]),
                                 dtype="float32", fill_value=0.0)
        for name, shape in shapes.items()
    }


def _parent_stores(path, root):
    """(path, group) of each episodes store in `root`'s lineage that is still there unchanged (same id): as
    recorded, or beside `path` under its recorded name (a chain's directory moved or run from elsewhere)."""
    import zarr

    for ref in root.attrs.get("parents", []):
        if ref.get("schema") != "navcmpo.episodes":
            continue
        for where in dict.fromkeys([Path(ref["path"]), Path(path).parent / Path(ref["path"]).name]):
            try:
                group = zarr.open_group(str(where), mode="r")
            except Exception:  # missing or not a store: nothing to reuse there
                continue
            if dict(group.attrs).get("id") == ref.get("id"):
                yield where, group
                break


def _same_prefix(root, parent, frames: int) -> bool:
    """Whether `root` starts with `parent`'s first `frames` frames, all its episodes and their scenes' points
    (a store copied by `data aggregate` or `data build` on a base store, then extended)."""
    if parent["frames/pose"].shape[0] < frames or root["frames/pose"].shape[0] < frames:
        return False
    for name in ("frames/pose", "frames/episode", "frames/expert"):
        if not np.array_equal(parent[name][:frames], root[name][:frames]):
            return False
    episodes = parent["episodes/goal"].shape[0]
    if root["episodes/goal"].shape[0] < episodes:
        return False
    for name in ("episodes/goal", "episodes/scene"):
        if not np.array_equal(parent[name][:], root[name][:episodes]):
            return False
    for k in np.unique(parent["episodes/scene"][:]):
        key = f"scenes/{int(k)}/points"
        if key not in root or not np.array_equal(parent[key][:], root[key][:]):
            return False
    return True


def _reusable_labels(path, root, cfg, ctx: LabelContext):
    """(parent path, its labels group, frames) when a parent store's labels hold this store's first frames'
    labels exactly: same label settings, seed and d_safe, the same frames, episodes and scene points, and
    planner labels (frames/expert); whole label chunks only, so the frames after them are labelled as a full
    run labels them (the RNG is seeded per chunk). None when nothing can be reused."""
    from navcmpo.artifacts.lineage import COMPLETE, recipe_config

    if not ctx.plan:
        return None
    want = recipe_config({"seed": cfg.seed, "labels": cfg.to_dict()["labels"]})
    for where, parent in _parent_stores(path, root):
        labels = parent.get("labels")
        if labels is None or labels.attrs.get("state") != COMPLETE:
            continue
        attrs = dict(labels.attrs)
        stored = attrs.get("config", {})
        if recipe_config({"seed": stored.get("seed"), "labels": stored.get("labels", {})}) != want or \
                attrs.get("d_safe") != ctx.d_safe or attrs.get("trajectory") != "plan":
            continue
        frames = int(attrs.get("frames", 0)) // cfg.labels.chunk_frames * cfg.labels.chunk_frames
        if frames and _same_prefix(root, parent, frames):
            return where, labels, frames
    return None


def _reused_chunks(labels, root, names, frames: int, chunk: int):
    """(start, stop, result) of the first `frames` frames, read from a parent's `labels` group."""
    for lo in range(0, frames, chunk):
        hi = min(frames, lo + chunk)
        res = {name: labels[name][lo:hi] for name in names}
        yield lo, hi, {**res, **_delta_sums(np.asarray(root["frames/expert"][lo:hi], dtype=np.float64))}


def _run_chunks(ctx: LabelContext, n: int, lc, progress: bool, start: int = 0):
    """Yield (start, stop, result) for consecutive chunks from frame `start` (a chunk boundary), in processes
    when lc.workers > 1."""
    bounds = [(lo, min(n, lo + lc.chunk_frames)) for lo in range(start, n, lc.chunk_frames)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, initial=start, desc="label", unit="frame")
    try:
        if lc.workers <= 1 or len(bounds) <= 1:
            _init_worker(ctx)
            results = map(_label_chunk, bounds)
            yield from _progress(bounds, results, bar)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            # forkserver: workers fork from a clean server with this module preloaded (fast start-up,
            # no inherited Zarr event-loop thread as plain fork would have).
            mpc = mp.get_context("forkserver")
            mpc.set_forkserver_preload(["navcmpo.data.labels", "navcmpo.data.augment", "zarr"])
            with ProcessPoolExecutor(lc.workers, mp_context=mpc, initializer=_init_worker, initargs=(ctx,)) as pool:
                yield from _progress(bounds, pool.map(_label_chunk, bounds), bar)
    finally:
        if bar is not None:
            bar.close()
        _init_worker(None)  # the inline run's arrays and KD-trees are not needed after labelling


def _progress(bounds, results, bar):
    for (lo, hi), res in zip(bounds, results):
        if bar is not None:
            bar.update(hi - lo)
        yield lo, hi, res


def label_store(path, cfg, *, overwrite: bool = False, progress: bool = False) -> int:
    """Write the `labels` group (navcmpo.labels v1) of the episodes store at `path`; return how many frames'
    labels were taken from a parent store.

    Frames are labelled in chunks of cfg.labels.chunk_frames (in cfg.labels.workers
    processes) and written as they come, so only the small per-frame pose and
    index arrays are held whole. The frames a parent store in the lineage holds unchanged (an aggregated
    store's copied part) take the parent's labels, which are the ones labelling them again gives: a DAgger
    round labels only its new episodes. Refuses an existing `labels` group unless `overwrite`.
    """
    from navcmpo.artifacts import commit_subgroup, create_subgroup, open_zarr, parent_ref

    lc = cfg.labels
    root = open_zarr(path, "navcmpo.episodes")
    d_safe, robots, radius = safety_distance(root, cfg)
    ctx = _context(path, root, cfg, d_safe)
    n = len(ctx.poses)
    reuse = _reusable_labels(path, root, cfg, ctx)
    group = create_subgroup(path, "labels", "navcmpo.labels", cfg.to_dict(), [parent_ref(str(path), dict(root.attrs))],
                            overwrite=overwrite)
    arrays = _create_arrays(group, n, lc)
    total, total_sq, count = np.zeros(3), np.zeros(3), 0
    unsafe_sum = np.zeros(2)
    reused, chunks = 0, iter(())
    if reuse is not None:
        where, labels, reused = reuse
        group.attrs["reused"] = {"path": str(where), "id": dict(labels.attrs).get("id"), "frames": reused}
        chunks = _reused_chunks(labels, root, arrays, reused, lc.chunk_frames)
    for lo, hi, res in itertools.chain(chunks, _run_chunks(ctx, n, lc, progress, start=reused)):
        for name, arr in arrays.items():
            arr[lo:hi] = res[name]
        total, total_sq, count = total + res["_sum"], total_sq + res["_sumsq"], count + res["_count"]
        unsafe_sum += [res["unsafe_expert"].sum(), res["unsafe_aug"].mean(axis=1).sum() if lc.num_aug else 0.0]
    mean = total / max(count, 1)
    std = np.sqrt(np.maximum(total_sq / max(count, 1) - mean**2, 0.0))
    group.attrs.update(
        opp_max=float(lc.opp_max), d_safe=float(d_safe), lambda_c=float(lc.lambda_c), lambda_g=float(lc.lambda_g),
        delta_mean=mean.tolist(), delta_std=np.maximum(std, 1e-6).tolist(), robot=robots, robot_radius=radius,
        num_aug=lc.num_aug, aug_kinds=list(lc.aug_kinds), waypoints=lc.waypoints, spacing=lc.spacing,
        trajectory="plan" if ctx.plan else "trace",
        opp_sectors=lc.opp_sectors, frames=n,
        unsafe_expert_mean=float(unsafe_sum[0] / max(n, 1)), unsafe_aug_mean=float(unsafe_sum[1] / max(n, 1)),
    )
    commit_subgroup(group, path, "labels")
    return reused
