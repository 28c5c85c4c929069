"""`navcmpo data build`: drive the privileged expert in procedural scenes and record an episodes store.

Scenes in the order of cfg.data.families x cfg.data.num_scenes (scene index k), then one per scene
file (cfg.scene_files.paths, family `custom`; prepared and checked before the store is created,
their geometry cached next to it; see navcmpo.sim.mesh_scenes), with cfg.data.episodes_per_scene
episodes each (a file: cfg.scene_files.episodes, default the same). The unit of work is the episode
(navcmpo.data.parallel), so one big building uses every worker; each process keeps one PyBullet
client and its scene loaded. Episodes are written in scene order as they finish, so any worker
count gives the same arrays and memory holds about one episode per process. Episode j of a scene
draws from its own seed (cfg.seed, family, scene number, j) only.

A recorded frame is one planning interval: the observation the policy would
see (newest RGB, depth), the pose at that instant and the expert's planned
trajectory from it. A fraction of episodes (cfg.data.recovery_fraction) starts
off the expert path with a perturbed heading, so the expert must recover.

The store is written by `navcmpo.data.episode_store.EpisodeWriter`, flushed at
each scene's end and every FLUSH_EVERY episodes, so `--resume` truncates to the
last flush and continues with the next episode.
Shapes: N frames, E episodes, M trace poses, W = 24 waypoints.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navcmpo.data.episode_store import KIND, LAYOUT, SIM, TERMINATIONS, EpisodeWriter
from navcmpo.data.parallel import ordered_episodes
from navcmpo.errors import NavcmpoError
from navcmpo.sim.scenes import FAMILY_CODES

FLUSH_EVERY = 8  # episodes between resume points inside a scene
PRELOAD = ["navcmpo.data.build", "navcmpo.sim.env"]  # what the worker processes import once


@dataclass(frozen=True)
class SceneTask:
    index: int  # scene index k in the store
    family: str
    number: int  # scene number within its family
    seed: int  # scene seed for generate_scene
    episodes: int  # expert episodes recorded in it
    spec: str = ""  # the SceneSpec JSON of a scene from a file ("" for generated scenes)


@dataclass(frozen=True)
class EpisodeTask:
    scene: SceneTask
    episode: int  # j, the episode's number within its scene

    def __str__(self) -> str:  # what a failed task's message names
        s = self.scene
        return f"episode {self.episode} of scene {s.index} ({s.family} {s.number}, scene seed {s.seed})"


def scene_tasks(cfg, files: list = (), first: int = 0) -> list[SceneTask]:
    """Generated scenes, then `files` (prepared SceneSpecs of scene files); store indices from `first`."""
    tasks = []
    for family in cfg.data.families:
        for i in range(cfg.data.num_scenes):
            state = np.random.SeedSequence([cfg.seed, FAMILY_CODES[family], i]).generate_state(1)[0]
            tasks.append(SceneTask(first + len(tasks), family, i, int(state & 0x7FFFFFFF), cfg.data.episodes_per_scene))
    per_file = cfg.scene_files.episodes or cfg.data.episodes_per_scene
    for i, spec in enumerate(files):
        tasks.append(SceneTask(first + len(tasks), spec.family, i, spec.seed, per_file, spec.to_json()))
    return tasks


def episode_tasks(scenes: list[SceneTask]) -> list[EpisodeTask]:
    """Every episode of every scene, in store order (scene by scene)."""
    return [EpisodeTask(s, j) for s in scenes for j in range(s.episodes)]


class SceneBuilder:
    """Records episode tasks with one reusable NavEnv (one PyBullet client), keeping the last scene loaded
    (a runner of navcmpo.data.parallel)."""

    def __init__(self, cfg_dict: dict):
        from navcmpo.config import config_from_dict

        self.cfg = config_from_dict(cfg_dict)
        self.env = None

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    def run(self, task: EpisodeTask) -> tuple[dict | None, list[dict]]:
        """(the scene's record for the store before its first episode, else None; [the episode])."""
        scene = self.open(task.scene)
        return (scene if task.episode == 0 else None), [self._episode(task)]

    def open(self, task: SceneTask) -> dict:
        """Load the task's scene (kept when loaded); returns what the store keeps of it (index, family, seed,
        spec JSON, points)."""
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

    def _episode(self, task: EpisodeTask) -> dict:
        from navcmpo.sim.episodes import perturb_start, sample_start_goal, scene_distance_range
        from navcmpo.sim.expert import plan_path

        env, cfg = self.env, self.cfg
        rng = np.random.default_rng([cfg.seed, FAMILY_CODES[task.scene.family], task.scene.number, 1, task.episode])
        family = task.scene.family
        radius = env.robot.radius
        horizon = min(cfg.sim.max_episode_s, cfg.data.max_frames_per_episode * cfg.sim.plan_interval_s)
        start, goal, _ = sample_start_goal(env.geometry, family, rng, radius,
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


def build_dataset(cfg, out, *, base=None, resume: bool = False, overwrite: bool = False,
                  progress: bool = True) -> Path:
    """Build the episodes store `out` (navcmpo.episodes v1); returns its path.

    `base`: a committed simulator store that `out` extends: a copy of it, then this build's scenes and
    episodes after its own (the scene chain replays an --init checkpoint's training store this way)."""
    from navcmpo.cluster import check_backend
    from navcmpo.sim.mesh_scenes import cache_root, prepare_scene_files, scene_caches, scene_parents
    from navcmpo.sim.robots import get_robot

    check_backend(cfg.cluster)
    robot = get_robot(cfg.data.robot)
    files = prepare_scene_files(cfg, cache_root(out), robot)  # bad files fail here, before the store exists
    if not cfg.data.families and not files:
        raise NavcmpoError("nothing to build: no scene families (data.families) and no scene files; "
                           "pass --scenes or --scene-file")
    if base is None:
        writer = EpisodeWriter.create(out, cfg, SIM, parents=scene_parents(files), overwrite=overwrite,
                                      resume=resume, attrs={"robot": robot.name})
        if not writer.resumed:
            writer.add_robot(robot.name, robot.intrinsics(cfg.sim.image_height, cfg.sim.image_width),
                             robot.base_to_camera(), attrs=robot.to_dict())
        first = {"scenes": 0, "episodes": 0}
    else:  # the base store has the robot already
        first, ref = _check_base_store(cfg, base, robot.name)
        writer = EpisodeWriter.extend(base, out, cfg, parents=[ref, *scene_parents(files)],
                                      attrs={"robot": robot.name}, overwrite=overwrite, resume=resume)
    spool = Path(out).with_name(Path(out).name + ".spool")  # a killed build's leftovers go on the next run
    shutil.rmtree(spool, ignore_errors=True)
    spool.mkdir()
    tasks = episode_tasks(scene_tasks(cfg, files, first["scenes"]))
    done = writer.progress["episodes"] - first["episodes"]
    bar = episode_bar("data build", len(tasks), done, progress)
    try:
        todo = tasks[done:]
        since = 0  # episodes since the last flush
        recorded = ordered_episodes(SceneBuilder, (cfg.to_dict(),), todo, cfg.data.workers, spool, PRELOAD,
                                    cluster=cfg.cluster, assets=scene_caches(files))
        for (scene, episodes), task in zip(recorded, todo):
            if scene is not None:
                attrs = {"spec": str(scene["spec"]), "family": str(scene["family"]), "seed": int(scene["seed"])}
                if scene.get("source"):  # a scene from a file: its name, content hash and options
                    attrs["source"] = scene["source"]
                writer.add_scene(scene["points"], attrs)  # index scene["index"]: scenes come in order
            for ep in episodes:
                writer.append_episode(*episode_columns(ep, task.scene.index))
            since += 1
            if task.episode == task.scene.episodes - 1 or since >= FLUSH_EVERY:
                writer.flush()  # a build killed before this line redoes the episodes since the last one
                since = 0
            bar.set_postfix(frames=writer.progress["frames"], scenes=writer.progress["scenes"], refresh=False)
            bar.update(1)
    finally:
        bar.close()
        shutil.rmtree(spool, ignore_errors=True)
    return writer.commit()


def _check_base_store(cfg, base, robot: str) -> tuple[dict, dict]:
    """({"scenes", "episodes"} of the committed simulator store `base`, its parent ref) after checking that
    its frames are what this build records (robot and simulator settings); else a one-line error."""
    from navcmpo.artifacts import open_zarr, parent_ref
    from navcmpo.config import config_from_dict

    group = open_zarr(base, KIND)  # a missing or unfinished store is a one-line error here
    attrs = dict(group.attrs)
    if "trace" not in dict(group.groups()):
        raise NavcmpoError(f"{base} was not recorded in the simulator (an ingested store); extend a built one")
    stored = config_from_dict({k: v for k, v in (attrs.get("config") or {}).items() if k in ("sim", "data")})
    if attrs.get("robot", stored.data.robot) != robot or stored.sim != cfg.sim:
        raise NavcmpoError(f"{base} was recorded with another robot or other sim settings than this build's; "
                           "give this build its settings (--set sim.KEY=VALUE) or build without it")
    progress = attrs["build_progress"]
    return {"scenes": int(progress["scenes"]), "episodes": int(progress["episodes"])}, parent_ref(str(base), attrs)


def episode_columns(ep: dict, scene: int) -> tuple[dict, dict, np.ndarray]:
    """A recorded episode (SceneBuilder) -> (frames, episode, trace) for EpisodeWriter.append_episode."""
    frames = {k: ep[k] for k in FRAME_DTYPES}
    episode = {"scene": scene, "beta": ep.get("beta", 1.0),
               **{k: ep[k] for k in ("goal", "start", "success", "recovery", "termination", "geodesic")}}
    return frames, episode, ep["trace_pose"]


def episode_bar(desc: str, total: int, initial: int, enabled: bool):
    """The progress bar of a long step, counting episodes."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="episode", desc=desc, disable=not enabled)
