"""On-policy data (DAgger): roll out a checkpoint, label every visited state with the expert.

    aggregate_store(cfg, data, policy, out, ...) -> out

`out` is a new version of the episodes store `data`: a copy of its frames,
episodes and scenes (without its labels, which no longer cover all frames)
plus `cfg.aggregate.episodes` new episodes driven in the store's own scenes
(training scenes; the benchmark's are disjoint). At every planning step the
expert's plan from the current pose is recorded as the frame's `expert`
trajectory (the label `data label` takes), and the executed trajectory is
the expert's with probability beta, else the policy's (DAgger's mixture;
beta = 0 is the pure policy). New episodes record their beta in
`episodes/beta` (1.0 for expert episodes), so the loader knows the driven
path is not the expert's and draws no goal from it.

Episode e (numbered after the source's episodes) runs in scene e mod S of the
S scenes it drives in (all, or those of cfg.aggregate.families; with
cfg.aggregate.file_share, that share of the episodes round the file scenes and
the rest round the procedural ones), with a
start/goal pair and policy noise from (cfg.seed, e); episodes are written scene
by scene (e ascending within a scene), one episode per task over the workers
(navcmpo.data.parallel): the same arrays for any worker count, and a resumed
run (after a kill) continues after the last flush. Scenes from files are used
as `eval` uses them: the file recorded by the store, checked by its content
hash, or found by that hash among cfg.scene_files.paths (`--scene-file`) when
it has moved; the new store records where it was found. Parents: the source
store and the checkpoint.
Shapes: N frames, W = 24 waypoints.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navcmpo.errors import NavcmpoError

_TAG = 0x6461_6767  # "dagg": keeps aggregation seeds apart from build and benchmark seeds
FLUSH_EVERY = 8  # episodes between resume points
PRELOAD = ["navcmpo.train.aggregate", "navcmpo.sim.env", "torch"]


@dataclass(frozen=True)
class _Task:
    scene: int  # scene index in the store
    episode: int  # e, the store episode number that seeds it


def _tasks(scenes: list[int], first: int, count: int, file_scenes: list[int] | None = None,
           file_share: float | None = None) -> list[_Task]:
    """Episodes first .. first + count - 1 in write order (by scene): episode e in scenes[e mod len(scenes)];
    with `file_share` and both kinds among `scenes`, the first round(count * file_share) episodes go round
    the file scenes and the others round the procedural ones (a building gets its share however many
    procedural scenes the store has)."""
    files = [k for k in scenes if k in set(file_scenes or [])]
    procedural = [k for k in scenes if k not in set(files)]
    if file_share is None or not files or not procedural:
        groups = [(scenes, range(first, first + count))]
    else:
        split = first + round(count * file_share)
        groups = [(files, range(first, split)), (procedural, range(split, first + count))]
    tasks = [_Task(group[e % len(group)], e) for group, episodes in groups for e in episodes]
    return sorted(tasks, key=lambda t: (t.scene, t.episode))


class _Roller:
    """One process's env and policy (a runner of navcmpo.data.parallel): drives one episode per task."""

    def __init__(self, cfg_dict: dict, specs: list[str], policy_dir: str, robot: str, plan: dict, threads: int):
        import torch

        from navcmpo.config import config_from_dict
        from navcmpo.models.checkpoint import load_policy
        from navcmpo.sim.env import NavEnv

        torch.set_num_threads(max(1, threads))
        self.cfg = config_from_dict(cfg_dict)
        self.policy, _ = load_policy(policy_dir, device="cpu")
        self.plan = {k: v for k, v in plan.items() if v is not None}
        self.specs = specs  # SceneSpec JSON per store scene (file scenes where their files are now)
        self.env = NavEnv(self.cfg, robot=robot)

    def run(self, task: _Task) -> tuple[None, list[dict]]:
        from navcmpo.sim.scenes import SceneSpec

        spec = SceneSpec.from_json(self.specs[task.scene])
        self.env.load_spec(spec)  # the env rebuilds nothing for the spec it has loaded
        return None, [self._episode(spec, task.episode)]

    def _episode(self, spec, e: int) -> dict:
        from navcmpo.data.build import drive_episode
        from navcmpo.sim.episodes import sample_start_goal, scene_distance_range

        env, cfg, agg = self.env, self.cfg, self.cfg.aggregate
        rng = np.random.default_rng([cfg.seed, _TAG, e])
        max_frames = agg.max_frames_per_episode
        horizon = min(cfg.sim.max_episode_s, max_frames * cfg.sim.plan_interval_s)
        start, goal, _ = sample_start_goal(env.geometry, spec.family, rng, env.robot.radius,
                                           scene_distance_range(spec, 0.5 * env.robot.v_max * horizon))
        noise_seed = int(rng.integers(2**31))
        turn = [0]  # turn_side of the executed plan, for the policy's hysteresis (plan.hold_turn)

        def choose(obs, expert, step):
            from navcmpo.models.policy import batch_of_one
            from navcmpo.sim.control import turn_side

            if rng.random() < agg.beta:
                chosen = expert
            else:
                seed = int(np.random.SeedSequence([noise_seed, step]).generate_state(1)[0])
                chosen = self.policy.plan(batch_of_one(obs), seed=seed, last_turn=turn, radius=self.env.robot.radius,
                                          **self.plan).trajectory[0]
            turn[0] = int(turn_side(chosen))
            return chosen

        out = drive_episode(env, {"start": start, "goal": goal}, max_frames, choose)
        out.update(recovery=False, beta=np.float32(agg.beta))
        return out

    def close(self) -> None:
        self.env.close()


def check_inputs(cfg, data: Path, policy: Path) -> tuple[dict, dict]:
    """One-line errors for what cannot be aggregated; returns (store attrs, checkpoint doc)."""
    from navcmpo.artifacts import open_zarr
    from navcmpo.models.checkpoint import read_checkpoint_meta

    if not 0.0 <= cfg.aggregate.beta <= 1.0:
        raise NavcmpoError(f"--beta {cfg.aggregate.beta}: the expert's share must be in [0, 1]")
    root = open_zarr(data, "navcmpo.episodes")
    scenes = root["scenes"] if "scenes" in dict(root.groups()) else None
    if scenes is None or "build_progress" not in root.attrs or \
            any("spec" not in dict(g.attrs) for _, g in scenes.groups()):
        raise NavcmpoError(f"{data} has no simulator scenes (scene specs of `navcmpo data build`); aggregation "
                           "drives the simulator in the store's scenes, so give a built store")
    if "labels" not in dict(root.groups()):
        raise NavcmpoError(f"{data} has no labels; run `navcmpo data label {data}` first (aggregation continues "
                           "a labelled store that a checkpoint was trained on)")
    doc = read_checkpoint_meta(policy)
    ck_sim = doc["config"].get("sim", {})
    h, w = root["frames/rgb"].shape[1:3]
    if (ck_sim.get("image_height"), ck_sim.get("image_width")) != (h, w):
        raise NavcmpoError(f"{policy} plans on {ck_sim.get('image_height')}x{ck_sim.get('image_width')} images but "
                           f"{data} holds {h}x{w}; aggregate with a checkpoint trained on this store's preset")
    robot = dict(root.attrs).get("robot")
    ck_robot = doc["config"].get("data", {}).get("robot")
    if robot and ck_robot and robot != ck_robot:
        raise NavcmpoError(f"{policy} was trained for robot {ck_robot} but {data} holds {robot} episodes; "
                           "aggregate with a checkpoint of the same robot")
    return dict(root.attrs), doc


def store_scene_specs(root, paths, resolution: float, cache) -> list:
    """The store's scenes as SceneSpecs, file scenes where their files are now
    (navcmpo.sim.mesh_scenes.find_scene_files)."""
    from navcmpo.sim.mesh_scenes import find_scene_files
    from navcmpo.sim.scenes import SceneSpec

    scenes = root["scenes"]
    count = len(list(scenes.group_keys()))
    specs = [SceneSpec.from_json(str(dict(scenes[str(k)].attrs)["spec"])) for k in range(count)]
    return find_scene_files(specs, paths, resolution, cache)


def driven_scenes(specs: list, families: list[str] | None, data) -> list[int]:
    """The store scenes that aggregation drives in: all, or those of `families`."""
    if families is None:
        return list(range(len(specs)))
    scenes = [k for k, s in enumerate(specs) if s.family in families]
    if not scenes:
        held = sorted({s.family for s in specs})
        raise NavcmpoError(f"{data} has no scene of aggregate.families {', '.join(families)} (it holds "
                           f"{', '.join(held)}); name families the store has")
    return scenes


def aggregate_store(cfg, data, policy, out, *, overwrite: bool = False, resume: bool = False,
                    progress: bool = True) -> Path:
    """Write `out`: the store `data` plus cfg.aggregate.episodes episodes driven by `policy` (see module doc).

    `cfg` gives the aggregation settings, the seed and where moved scene files are (scene_files.paths);
    the simulator settings are the checkpoint's.
    """
    from navcmpo.artifacts import open_zarr, parent_ref
    from navcmpo.cluster import check_backend
    from navcmpo.config import CUSTOM, config_from_dict
    from navcmpo.data.build import episode_bar, episode_columns
    from navcmpo.data.episode_store import EpisodeWriter
    from navcmpo.data.parallel import ordered_episodes
    from navcmpo.models.checkpoint import stored_config
    from navcmpo.sim.mesh_scenes import cache_root, scene_caches

    data, policy, out = Path(data), Path(policy), Path(out)
    attrs, doc = check_inputs(cfg, data, policy)
    check_backend(cfg.cluster)
    ck_cfg = stored_config(doc, policy)
    robot = attrs.get("robot") or ck_cfg.data.robot
    # the scenes, file scenes checked (moved or edited files are errors here, before anything is written)
    specs = store_scene_specs(open_zarr(data, "navcmpo.episodes"), cfg.scene_files.paths, ck_cfg.sim.grid_resolution,
                              cache_root(out))
    scenes = driven_scenes(specs, cfg.aggregate.families, data)
    # the env runs the checkpoint's simulator settings; aggregation settings and seed are this run's
    run_cfg = ck_cfg.model_copy(update={"aggregate": cfg.aggregate, "seed": cfg.seed})
    # the new store's config: the source's, plus what this run added
    store_cfg = config_from_dict({**attrs["config"], "aggregate": cfg.aggregate.model_dump(mode="json"), "seed": cfg.seed})
    parents = [parent_ref(str(data), attrs), parent_ref(str(policy), doc)]
    source = attrs["build_progress"]
    writer = EpisodeWriter.extend(data, out, store_cfg, parents=parents, attrs={"robot": robot},
                                  overwrite=overwrite, resume=resume)
    for k, spec in enumerate(specs):  # where each file scene's file was found (the next round starts there)
        if spec.source is not None:
            writer.set_scene_attrs(k, {"spec": spec.to_json(), "source": spec.source})
    done = writer.progress["episodes"] - int(source["episodes"])
    file_scenes = [k for k, spec in enumerate(specs) if spec.family == CUSTOM]
    tasks = _tasks(scenes, int(source["episodes"]), cfg.aggregate.episodes, file_scenes,
                   cfg.aggregate.file_share)[done:]
    workers = max(1, cfg.aggregate.workers)
    plan = {"candidates": cfg.aggregate.candidates, "cgtr": cfg.aggregate.cgtr}
    args = (run_cfg.to_dict(), [s.to_json() for s in specs], str(policy), robot, plan, cfg.aggregate.threads)
    spool = out.with_name(out.name + ".spool")
    shutil.rmtree(spool, ignore_errors=True)
    spool.mkdir(parents=True)
    bar = episode_bar("data aggregate", cfg.aggregate.episodes, done, progress)
    try:
        driven = ordered_episodes(_Roller, args, tasks, workers, spool, PRELOAD, cluster=cfg.cluster,
                                  assets=[str(policy), *scene_caches(specs)],
                                  label=lambda t: f"episode {t.episode} in scene {t.scene} (scene seed {specs[t.scene].seed})")
        for k, ((_, episodes), task) in enumerate(zip(driven, tasks)):
            for ep in episodes:
                writer.append_episode(*episode_columns(ep, task.scene))
            if k + 1 == len(tasks) or tasks[k + 1].scene != task.scene or (k + 1) % FLUSH_EVERY == 0:
                writer.flush()  # a run killed after this line resumes with the next episode
            bar.update(1)
            bar.set_postfix(frames=writer.progress["frames"], refresh=False)
    finally:
        bar.close()
        shutil.rmtree(spool, ignore_errors=True)
    return writer.commit()
