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

The store is written by `navcmpo.data.episode_store.EpisodeWriter`, flushed
after each scene's last episode, so `--resume` truncates to the last complete
scene and continues with the next one.
Shapes: N frames, E episodes, M trace poses, W = 24 waypoints.
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navcmpo.data.episode_store import LAYOUT, SIM, TERMINATIONS, EpisodeWriter
from navcmpo.errors import NavcmpoError
from navcmpo.sim.scenes import FAMILY_CODES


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
            path = plan_path(env.geometry, start[:2], goal, radius, cfg.sim.expert_margin)
            moved = None if path is None else perturb_start(env.geometry, path, rng, radius)
            if moved is not None:
                start, recovery = moved, True
        out = drive_episode(env, {"start": start, "goal": goal}, cfg.data.max_frames_per_episode,
                            lambda obs, expert, step: expert)
        out["recovery"] = recovery
        return out


def drive_episode(env, options: dict, max_frames: int, choose) -> dict:
    """Reset `env` with `options` (start, goal, scene) and record up to `max_frames` planning steps.

    Each frame holds the observation and the expert's plan from the frame's pose (`expert`, the label);
    `choose(obs, expert, step) -> trajectory` is what is executed (the expert itself in `data build`,
    the policy or the expert in `data aggregate`). Returns the episode's arrays and row values.
    """
    obs, info = env.reset(options=options)
    rec = {k: [] for k in FRAME_DTYPES}
    for step in range(max_frames):
        expert = env.expert_action()
        for key, value in (("rgb", obs["rgb"][-1]), ("depth", obs["depth"]), ("pose", env.pose),
                           ("expert", expert), ("time", env.t), ("trace_index", len(env.path) - 1)):
            rec[key].append(value)
        obs, _, terminated, truncated, info = env.step(choose(obs, expert, step))
        if terminated or truncated:
            break
    out = {k: np.asarray(v, dtype=FRAME_DTYPES[k]) for k, v in rec.items()}
    out.update(trace_pose=env.path.astype(np.float32), start=np.asarray(options["start"], np.float32),
               goal=np.asarray(options["goal"], np.float32), success=info["termination"] == "success",
               termination=TERMINATIONS[info["termination"]], geodesic=np.float32(info["geodesic_length"]))
    return out


# Per-frame arrays of an episode (trace_index: row of the episode's trace/pose at each frame).
FRAME_DTYPES = {k: LAYOUT[f"frames/{k}"].dtype for k in ("rgb", "depth", "pose", "expert", "time", "trace_index")}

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


def build_dataset(cfg, out, *, resume: bool = False, overwrite: bool = False, progress: bool = True) -> Path:
    """Build the episodes store `out` (navcmpo.episodes v1); returns its path."""
    from navcmpo.sim.mesh_scenes import cache_root, prepare_scene_files, scene_parents
    from navcmpo.sim.robots import get_robot

    robot = get_robot(cfg.data.robot)
    files = prepare_scene_files(cfg, cache_root(out), robot)  # bad files fail here, before the store exists
    if not cfg.data.families and not files:
        raise NavcmpoError("nothing to build: no scene families (data.families) and no scene files; "
                           "pass --scenes or --scene-file")
    writer = EpisodeWriter.create(out, cfg, SIM, parents=scene_parents(files), overwrite=overwrite, resume=resume,
                                  attrs={"robot": robot.name})
    if not writer.resumed:
        writer.add_robot(robot.name, robot.intrinsics(cfg.sim.image_height, cfg.sim.image_width),
                         robot.base_to_camera(), attrs=robot.to_dict())
    done = writer.progress["scenes"]
    tasks = scene_tasks(cfg, files)[done:]
    bar = _progress_bar(len(tasks) + done, done, progress)
    spool = Path(out).with_name(Path(out).name + ".spool")  # a killed build's leftovers go on the next run
    shutil.rmtree(spool, ignore_errors=True)
    spool.mkdir()
    try:
        for scene, episodes in _scene_streams(cfg, tasks, spool):
            attrs = {"spec": str(scene["spec"]), "family": str(scene["family"]), "seed": int(scene["seed"])}
            if scene.get("source"):  # a scene from a file: its name, content hash and options
                attrs["source"] = scene["source"]
            k = writer.add_scene(scene["points"], attrs)  # k = scene["index"]
            for ep in episodes:
                writer.append_episode(*episode_columns(ep, k))
            writer.flush()  # a build killed before this line redoes the whole scene
            bar.set_postfix(frames=writer.progress["frames"], episodes=writer.progress["episodes"], refresh=False)
            bar.update(1)
    finally:
        bar.close()
        shutil.rmtree(spool, ignore_errors=True)
    return writer.commit()


def episode_columns(ep: dict, scene: int) -> tuple[dict, dict, np.ndarray]:
    """A recorded episode (SceneBuilder) -> (frames, episode, trace) for EpisodeWriter.append_episode."""
    frames = {k: ep[k] for k in FRAME_DTYPES}
    episode = {"scene": scene, "beta": ep.get("beta", 1.0),
               **{k: ep[k] for k in ("goal", "start", "success", "recovery", "termination", "geodesic")}}
    return frames, episode, ep["trace_pose"]


def _progress_bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="scene", desc="data build", disable=not enabled)
