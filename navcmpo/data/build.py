"""`navcmpo data build`: drive the privileged expert in procedural scenes and record an episodes store.

One task per scene, in the order of cfg.data.families x cfg.data.num_scenes
(scene index k), then one per scene file (cfg.scene_files.paths, family `custom`; prepared and checked
before the store is created, their geometry cached next to it; see navcmpo.sim.mesh_scenes). Each scene is built by one process (a PyBullet client per
process); episodes are appended in scene order as they finish (workers spool
them to PATH.spool next to the store), so any worker count gives the
same arrays and memory holds about one episode per process. Seeds derive from
(cfg.seed, family, scene number) only.

A recorded frame is one planning interval: the observation the policy would
see (newest RGB, depth), the pose at that instant and the expert's planned
trajectory from it. A fraction of episodes (cfg.data.recovery_fraction) starts
off the expert path with a perturbed heading, so the expert must recover.

Resume: after each scene's last episode the root attribute
`build_progress` records scenes/frames/episodes/trace counts; `--resume`
truncates every array to those counts and continues with the next scene.
Shapes: N frames, E episodes, M trace poses, W = 24 waypoints.
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navcmpo.errors import NavcmpoError
from navcmpo.sim.scenes import FAMILY_CODES

TERMINATIONS = {None: 0, "success": 1, "stuck": 2, "timeout": 3}  # 0 = max_frames_per_episode reached
FRAME_CHUNK = 8  # small: training reads random frames, and a read decompresses a whole chunk


@dataclass(frozen=True)
class SceneTask:
    index: int  # scene index k in the store
    family: str
    number: int  # scene number within its family
    seed: int  # scene seed for generate_scene
    spec: str = ""  # the SceneSpec JSON of a scene from a file ("" for generated scenes)


def scene_tasks(cfg, files: list = ()) -> list[SceneTask]:
    """Generated scenes, then `files` (prepared SceneSpecs of scene files)."""
    tasks = []
    for family in cfg.data.families:
        for i in range(cfg.data.num_scenes):
            state = np.random.SeedSequence([cfg.seed, FAMILY_CODES[family], i]).generate_state(1)[0]
            tasks.append(SceneTask(len(tasks), family, i, int(state & 0x7FFFFFFF)))
    for i, spec in enumerate(files):
        tasks.append(SceneTask(len(tasks), spec.family, i, spec.seed, spec.to_json()))
    return tasks


class SceneBuilder:
    """Builds the episodes of one scene after another with one reusable NavEnv (one PyBullet client)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.env = None

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    def open(self, task: SceneTask) -> dict:
        """Load the task's scene; returns what the store keeps of it (index, family, seed, spec JSON, points)."""
        from navcmpo.sim.env import NavEnv

        from navcmpo.sim.scenes import SceneSpec

        if self.env is None:
            self.env = NavEnv(self.cfg, robot=self.cfg.data.robot, family=task.family, scene_seed=task.seed)
        if task.spec:
            self.env.load_spec(SceneSpec.from_json(task.spec))
        else:
            self.env.load_scene(task.family, task.seed)
        geom = self.env.geometry
        return {"index": task.index, "family": task.family, "seed": task.seed, "spec": geom.spec.to_json(),
                "points": geom.points, "source": geom.spec.source}

    def episodes(self, task: SceneTask):
        """Yield the scene's episodes one by one (call `open` first), so only one is held in memory."""
        rng = np.random.default_rng([self.cfg.seed, FAMILY_CODES[task.family], task.number, 1])
        for _ in range(self.cfg.data.episodes_per_scene):
            yield self._episode(task, rng)

    def _episode(self, task: SceneTask, rng) -> dict:
        from navcmpo.sim.episodes import perturb_start, sample_start_goal, scene_distance_range
        from navcmpo.sim.expert import plan_path

        env, cfg = self.env, self.cfg
        radius = env.robot.radius
        horizon = min(cfg.sim.max_episode_s, cfg.data.max_frames_per_episode * cfg.sim.plan_interval_s)
        start, goal, _ = sample_start_goal(env.geometry, task.family, rng, radius,
                                           scene_distance_range(env.geometry.spec, 0.5 * env.robot.v_max * horizon))
        recovery = False
        if rng.random() < cfg.data.recovery_fraction:
            path = plan_path(env.geometry, start[:2], goal, radius)
            moved = None if path is None else perturb_start(env.geometry, path, rng, radius)
            if moved is not None:
                start, recovery = moved, True
        obs, info = env.reset(options={"start": start, "goal": goal})
        rec = {k: [] for k in _DTYPES}
        for _ in range(cfg.data.max_frames_per_episode):
            action = env.expert_action()
            for key, value in (("rgb", obs["rgb"][-1]), ("depth", obs["depth"]), ("pose", env.pose),
                               ("expert", action), ("time", env.t), ("trace_index", len(env.path) - 1)):
                rec[key].append(value)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        out = {k: np.asarray(v, dtype=_DTYPES[k]) for k, v in rec.items()}
        out.update(trace_pose=env.path.astype(np.float32), start=start.astype(np.float32),
                   goal=goal.astype(np.float32), recovery=recovery, success=info["termination"] == "success",
                   termination=TERMINATIONS[info["termination"]], geodesic=np.float32(info["geodesic_length"]))
        return out


# Per-frame arrays of an episode (trace_index: row of the episode's trace/pose at each frame).
_DTYPES = {"rgb": np.uint8, "depth": np.float32, "pose": np.float32, "expert": np.float32, "time": np.float32,
           "trace_index": np.int64}

# ---------------------------------------------------------------- worker processes
_WORKER: SceneBuilder | None = None


def _init_worker(cfg_dict: dict) -> None:
    global _WORKER
    from navcmpo.config import config_from_dict

    _WORKER = SceneBuilder(config_from_dict(cfg_dict))


def _spool_scene(task: SceneTask, spool: str) -> tuple[dict, list[str]]:
    """Build a scene in a worker, saving each episode to `spool` as it finishes; returns (scene, episode files)."""
    info = _WORKER.open(task)
    files = []
    for j, ep in enumerate(_WORKER.episodes(task)):
        path = Path(spool) / f"scene{task.index}-ep{j}.npz"
        np.savez(path, **ep)
        files.append(str(path))
    return info, files


def _read_spooled(files: list[str]):
    for name in files:
        with np.load(name) as data:
            ep = {key: data[key] for key in data.files}
        Path(name).unlink()
        yield ep


def _scene_streams(cfg, tasks: list[SceneTask], spool: Path):
    """Yield (scene, episode iterator) in task order.

    With workers, each scene's episodes are spooled to disk by the worker and read back one at a time;
    at most 2 x workers scenes are in flight, so memory holds one episode per process at most.
    """
    if cfg.data.workers == 1 or len(tasks) <= 1:
        builder = SceneBuilder(cfg)
        try:
            for task in tasks:
                yield builder.open(task), builder.episodes(task)
        finally:
            builder.close()
        return
    # A forkserver is a fresh interpreter (no inherited PyBullet client or zarr threads) that imports the
    # simulator once; workers fork from it instead of each importing numpy/scipy/pybullet again.
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["navcmpo.data.build", "navcmpo.sim.env"])
    with ctx.Pool(min(cfg.data.workers, len(tasks)), _init_worker, (cfg.to_dict(),)) as pool:
        todo, pending = deque(tasks), deque()
        while todo or pending:
            while todo and len(pending) < 2 * cfg.data.workers:
                pending.append(pool.apply_async(_spool_scene, (todo.popleft(), str(spool))))
            info, files = pending.popleft().get()
            yield info, _read_spooled(files)


# ---------------------------------------------------------------- the store
def _layout(cfg) -> dict:
    """name -> (per-row shape, dtype, chunk rows) of every appendable array."""
    h, w = cfg.sim.image_height, cfg.sim.image_width
    f32, i64 = np.float32, np.int64
    return {
        "frames/rgb": ((h, w, 3), np.uint8, FRAME_CHUNK), "frames/depth": ((h, w), f32, FRAME_CHUNK),
        "frames/pose": ((3,), f32, 4096), "frames/episode": ((), i64, 4096), "frames/expert": ((24, 3), f32, 1024),
        "frames/time": ((), f32, 4096), "frames/trace_index": ((), i64, 4096),
        "episodes/scene": ((), i64, 1024), "episodes/goal": ((2,), f32, 1024), "episodes/start": ((3,), f32, 1024),
        "episodes/frame_start": ((), i64, 1024), "episodes/num_frames": ((), i64, 1024),
        "episodes/success": ((), np.bool_, 1024), "episodes/recovery": ((), np.bool_, 1024),
        "episodes/termination": ((), np.int8, 1024), "episodes/geodesic": ((), f32, 1024),
        "trace/pose": ((3,), f32, 8192), "trace/episode": ((), i64, 8192),
    }


class EpisodeWriter:
    """Appends finished scenes to a (partial) episodes store and records progress for --resume."""

    def __init__(self, group, cfg, robot, resumed: bool):
        self.group, self.layout = group, _layout(cfg)
        if resumed:
            self._truncate(dict(group.attrs.get("build_progress") or {}))
            return
        for name, (shape, dtype, chunk) in self.layout.items():
            group.require_group(name.split("/")[0]).create_array(
                name.split("/")[1], shape=(0, *shape), chunks=(chunk, *shape), dtype=dtype)
        group.require_group("scenes")
        rob = group.require_group(f"robots/{robot.name}")
        rob.create_array("intrinsics", data=robot.intrinsics(cfg.sim.image_height, cfg.sim.image_width))
        rob.create_array("base_to_camera", data=robot.base_to_camera())
        rob.attrs.update(robot.to_dict())
        group["episodes"].attrs["termination_codes"] = {str(v): str(k) for k, v in TERMINATIONS.items()}
        self._set_progress(0, 0, 0, 0)

    def _set_progress(self, scenes: int, frames: int, episodes: int, trace: int) -> None:
        self.scenes_done, self.frames, self.episodes, self.trace = scenes, frames, episodes, trace
        self._written = {"frames": frames, "trace": trace}  # rows appended, including an unfinished scene
        self._rows: list[dict] = []  # episode rows of the scene being written
        self.group.attrs["build_progress"] = {"scenes": scenes, "frames": frames, "episodes": episodes, "trace": trace}

    def _truncate(self, progress: dict) -> None:
        """Drop whatever a killed build appended after its last completed scene."""
        counts = {k: int(progress.get(k, 0)) for k in ("frames", "episodes", "trace")}
        for name, (shape, _, _) in self.layout.items():
            arr = self.group[name]
            arr.resize((counts[name.split("/")[0]], *shape))
        done = int(progress.get("scenes", 0))
        scenes = self.group["scenes"]
        for key in list(scenes.group_keys()):
            if int(key) >= done:
                del scenes[key]
        self._set_progress(done, counts["frames"], counts["episodes"], counts["trace"])

    def append_episode(self, ep: dict, scene_index: int) -> None:
        """Append one episode's frames and trace now; its episode row waits for `finish_scene`."""
        g, n = self.group, len(ep["rgb"])
        episode = self.episodes + len(self._rows)
        values = {
            "frames/rgb": ep["rgb"], "frames/depth": ep["depth"], "frames/pose": ep["pose"],
            "frames/episode": np.full(n, episode), "frames/expert": ep["expert"], "frames/time": ep["time"],
            "frames/trace_index": self._written["trace"] + ep["trace_index"],
            "trace/pose": ep["trace_pose"], "trace/episode": np.full(len(ep["trace_pose"]), episode),
        }
        for name, value in values.items():
            g[name].append(np.asarray(value, dtype=self.layout[name][1]), axis=0)
        self._rows.append({"scene": scene_index, "goal": ep["goal"], "start": ep["start"],
                           "frame_start": self._written["frames"], "num_frames": n, "success": ep["success"],
                           "recovery": ep["recovery"], "termination": ep["termination"], "geodesic": ep["geodesic"]})
        self._written["frames"] += n
        self._written["trace"] += len(ep["trace_pose"])

    def finish_scene(self, scene: dict) -> None:
        """Append the scene's episode rows and its group, then record the progress (last, for --resume)."""
        g = self.group
        for key in self._rows[0]:
            name = f"episodes/{key}"
            g[name].append(np.asarray([r[key] for r in self._rows], dtype=self.layout[name][1]), axis=0)
        group = g["scenes"].create_group(str(scene["index"]))
        group.create_array("points", data=scene["points"], chunks=(65536, 3))
        group.attrs.update(spec=str(scene["spec"]), family=str(scene["family"]), seed=int(scene["seed"]))
        if scene.get("source"):  # a scene from a file: its name, content hash and options
            group.attrs["source"] = scene["source"]
        # A build killed before this line redoes the whole scene.
        self._set_progress(self.scenes_done + 1, self._written["frames"], self.episodes + len(self._rows),
                           self._written["trace"])

    def finish(self) -> None:
        self.group.attrs["counts"] = {"scenes": self.scenes_done, "frames": self.frames, "episodes": self.episodes}


def build_dataset(cfg, out, *, resume: bool = False, overwrite: bool = False, progress: bool = True) -> Path:
    """Build the episodes store `out` (navcmpo.episodes v1); returns its path."""
    from navcmpo.artifacts import commit_zarr, create_zarr
    from navcmpo.sim.mesh_scenes import cache_root, prepare_scene_files, scene_parents
    from navcmpo.sim.robots import get_robot

    robot = get_robot(cfg.data.robot)
    files = prepare_scene_files(cfg, cache_root(out), robot)  # bad files fail here, before the store exists
    if not cfg.data.families and not files:
        raise NavcmpoError("nothing to build: no scene families (data.families) and no scene files; "
                           "pass --scenes or --scene-file")
    group, resumed = create_zarr(out, "navcmpo.episodes", cfg.to_dict(), scene_parents(files), overwrite=overwrite,
                                 resume=resume, attrs={"robot": robot.name})
    writer = EpisodeWriter(group, cfg, robot, resumed)
    tasks = scene_tasks(cfg, files)[writer.scenes_done:]
    bar = _progress_bar(len(tasks) + writer.scenes_done, writer.scenes_done, progress)
    spool = Path(out).with_name(Path(out).name + ".spool")  # a killed build's leftovers go on the next run
    shutil.rmtree(spool, ignore_errors=True)
    spool.mkdir()
    try:
        for scene, episodes in _scene_streams(cfg, tasks, spool):
            for ep in episodes:
                writer.append_episode(ep, scene["index"])
            writer.finish_scene(scene)
            bar.set_postfix(frames=writer.frames, episodes=writer.episodes, refresh=False)
            bar.update(1)
    finally:
        bar.close()
        shutil.rmtree(spool, ignore_errors=True)
    writer.finish()
    return commit_zarr(group, out)


def _progress_bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="scene", desc="data build", disable=not enabled)
