"""The benchmark runner: episodes over `workers` processes, one NavEnv each (or Ray tasks: cfg.cluster).

Every episode is reset to its spec (scene, start, goal) and seeded with its
own seed, so results do not depend on the worker layout or on the order in
which episodes run. An exception inside an episode is recorded with
termination "error" and its reason; the worker rebuilds its env and goes on.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navcmpo.config import check_families
from navcmpo.eval.policy_spec import is_checkpoint_spec, load_agent
from navcmpo.eval.episodes import EpisodeSpec, benchmark_episodes
from navcmpo.eval.http_agent import PIXEL_OVER_HTTP, is_http_spec
from navcmpo.eval.metrics import spl
from navcmpo.eval.outcomes import end_outcome
from navcmpo.methods import resolve_plan


@dataclass
class BenchmarkResult:
    records: list[dict]  # one per episode, ordered by spec index (see navcmpo.eval.results)
    meta: dict  # policy, method, robot, seed, families, settings
    env_config: object  # the NavcmpoConfig the envs ran with
    parents: list[dict]  # lineage: the checkpoint's reference, if any


def _reason(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".strip()
    return text.splitlines()[0][:300]


def _max_steps(cfg) -> int:
    # A safety net above the env's own time limit, so a broken env can never loop forever.
    return int(math.ceil(cfg.sim.max_episode_s / cfg.sim.plan_interval_s)) + 10


def _record(spec: EpisodeSpec, info: dict, steps: int, step_ms: list[float], path, termination: str, reason: str,
            area: float | None = None) -> dict:
    success = termination == "success"
    path = np.asarray(path, dtype=np.float64).reshape(-1, 3) if path is not None and len(path) else np.asarray([spec.start])
    geo = float(info.get("geodesic_length", spec.geodesic_length)) if info else spec.geodesic_length
    straight = float(np.hypot(spec.goal[0] - spec.start[0], spec.goal[1] - spec.start[1]))
    driven = float(info.get("path_length", 0.0)) if info else 0.0
    return {
        "index": spec.index, "family": spec.family, "scene": spec.scene, "scene_name": spec.scene_name,
        "start": np.asarray(spec.start),
        "goal": np.asarray(spec.goal), "success": success, "spl": spl(success, geo, driven),
        "spl_straight": spl(success, straight, driven), "geodesic_length": geo, "path_length": driven,
        "straight_length": straight, "collisions": int(info.get("collisions", 0)) if info else 0, "steps": steps,
        "termination": termination, "outcome": "error" if termination == "error" else "", "reason": reason,
        "step_ms": step_ms,
        "planning_ms": float(np.median(step_ms)) if step_ms else float("nan"), "path": path,
        "time_s": float(info.get("time", 0.0)) if info else 0.0,
        **({"area_m2": float(area)} if area is not None else {}),  # the no-goal task's
    }


class EpisodeError(Exception):
    """An episode raised inside the simulator or the agent; `record` is its partial record (termination error)."""

    def __init__(self, record: dict) -> None:
        super().__init__(record["reason"])
        self.record = record


def run_episode(env, agent, spec: EpisodeSpec, max_steps: int, scene_spec=None, recorder=None,
                task: str = "pointgoal", explore_cell: float = 0.1) -> dict:
    """Drive one episode to its end; returns its record (see navcmpo.eval.results).

    task "nogoal": the episode's start without its goal (NavEnv's no-goal task); the record's area_m2 is the
    area its camera saw (navcmpo.eval.exploration, cells of `explore_cell` metres); point goals have none.

    scene_spec: a hand-made SceneSpec to run in instead of the generated scene (spec.family, spec.scene).
    recorder: a navcmpo.eval.recording.EvalRecorder, told every planning step and the end (it changes nothing).
    Raises EpisodeError with the steps, path and counts so far when anything inside raises.
    """
    options = {"scene": (spec.family, spec.scene), "start": np.asarray(spec.start), "goal": np.asarray(spec.goal),
               "task": task}
    if scene_spec is not None:
        options["spec"] = scene_spec
    info: dict = {}
    step_ms: list[float] = []
    started = False
    explored = None
    try:
        obs, info = env.reset(seed=spec.seed, options=options)
        started = True
        if task == "nogoal":
            from navcmpo.eval.exploration import ExploredArea

            explored = ExploredArea(env.robot, env.h, env.w, env.cfg.sim, explore_cell)
        agent.reset(spec.seed)
        termination = None
        for _ in range(max_steps):
            if explored is not None:
                explored.add(obs["depth"], env.pose)
            action = agent.act(obs, env)
            step_ms.append(agent.last_ms)
            if recorder is not None:
                recorder.step(obs, env, agent, action)
            obs, _reward, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                termination = info.get("termination") or ("timeout" if truncated else "stuck")
                break
    except Exception as exc:  # an episode that raises is a result, not the end of the run
        path = env.path if started else None
        area = explored.area_m2 if explored is not None else None
        record = _record(spec, info, len(step_ms), step_ms, path, "error", _reason(exc), area)
        _finish(recorder, env, record)
        raise EpisodeError(record) from exc
    if explored is not None:
        explored.add(obs["depth"], env.pose)  # what the last step showed
    record = _record(spec, info, len(step_ms), step_ms, env.path, termination or "timeout", "",
                     explored.area_m2 if explored is not None else None)
    record["outcome"] = end_outcome(record["termination"], env.geometry, env.robot, env.pose)
    _finish(recorder, env, record)
    return record


def _finish(recorder, env, record: dict) -> None:
    """Close the episode's recording; the record names the file it wrote (not written to the results file)."""
    written = recorder.finish(env, record["termination"], record["reason"]) if recorder is not None else None
    if written is not None:
        record["recording"] = str(written)


class _Worker:
    """One process's env + agent; rebuilds the env after an episode raised. `record` = {spec index: .rrd path}
    of the episodes to record."""

    def __init__(self, cfg, robot: str, policy: str, plan: dict, threads: int | None,
                 record: dict | None = None) -> None:
        if threads and is_checkpoint_spec(policy):  # expert/straight never import torch
            import torch

            torch.set_num_threads(threads)
        self.cfg, self.robot = cfg, robot
        self.agent, _ = load_agent(policy, cfg, plan)
        self.env = None
        self.max_steps = _max_steps(cfg)
        self.record = record or {}

    def run(self, spec: EpisodeSpec) -> dict:
        try:
            if self.env is None:
                from navcmpo.sim.env import NavEnv

                self.env = NavEnv(self.cfg, robot=self.robot, family=spec.family, scene_seed=spec.scene)
            scene = None
            if spec.scene_spec:  # a scene from a file: its spec (the env keeps it loaded across episodes)
                from navcmpo.sim.scenes import SceneSpec

                scene = SceneSpec.from_json(spec.scene_spec)
            ev = self.cfg.eval
            return run_episode(self.env, self.agent, spec, self.max_steps, scene, self._recorder(spec), ev.task,
                               ev.explore_cell)
        except EpisodeError as exc:
            self.close()  # the env may be half-way through a step: start the next episode in a fresh one
            return exc.record
        except Exception as exc:  # the env could not even be built
            self.close()
            return _record(spec, {}, 0, [], None, "error", _reason(exc),
                           0.0 if self.cfg.eval.task == "nogoal" else None)

    def _recorder(self, spec: EpisodeSpec):
        """An EvalRecorder where `spec` is to be recorded (the agent then keeps its plan's details), else None."""
        recorder = None
        if spec.index in self.record:
            from navcmpo.eval.recording import EvalRecorder

            recorder = EvalRecorder(self.record[spec.index], spec, self.cfg)
        if hasattr(self.agent, "details"):
            self.agent.details = recorder is not None
        return recorder

    def close(self) -> None:
        if self.env is not None:
            env, self.env = self.env, None
            try:
                env.close()
            except Exception:
                pass  # a broken env may fail to disconnect; the next episode gets a fresh one anyway


_WORKER: _Worker | None = None


def _init_worker(args) -> None:
    global _WORKER
    if _WORKER is not None:  # a Ray worker process serves one run after another
        _WORKER.close()
    _WORKER = _Worker(*args)


def _run_chunk(chunk: list[EpisodeSpec]) -> list[dict]:
    return [_WORKER.run(spec) for spec in chunk]


def _chunks(specs: list[EpisodeSpec], workers: int) -> list[list[EpisodeSpec]]:
    """Contiguous runs of one scene (an env switches scenes rarely), cut so every worker has work."""
    by_scene: dict[tuple, list[EpisodeSpec]] = {}
    for s in specs:
        by_scene.setdefault((s.family, s.scene), []).append(s)
    size = max(1, math.ceil(len(specs) / (2 * workers)))
    return [group[i:i + size] for group in by_scene.values() for i in range(0, len(group), size)]


def run_specs(cfg, specs: list[EpisodeSpec], policy: str, plan: dict, robot: str, workers: int = 1,
              progress: Callable[[dict, int, int], None] | None = None, record: dict | None = None) -> list[dict]:
    """Run `specs` with `workers` processes (or Ray tasks, cfg.cluster); returns records ordered by spec index.
    `record`: {spec index: .rrd path} of episodes to record as they run (navcmpo.eval.recording; on a Ray
    cluster the path is on the node that runs the episode)."""
    records: list[dict] = []

    def done(record: dict) -> None:
        records.append(record)
        if progress is not None:
            progress(record, len(records), len(specs))

    ray = cfg.cluster.backend == "ray"
    if not ray and (workers <= 1 or len(specs) <= 1):
        worker = _Worker(cfg, robot, policy, plan, None, record)  # in-process: the caller's torch threads
        try:
            for spec in specs:
                done(worker.run(spec))
        finally:
            worker.close()
    else:
        init = (cfg, robot, policy, plan, worker_threads(workers, cfg.cluster), record)
        map_chunks(_run_chunk, _chunks(specs, workers), workers, init, done, cluster=cfg.cluster,
                   assets=eval_assets(policy, specs))
    return sorted(records, key=lambda r: r["index"])


def worker_threads(workers: int, cluster=None) -> int:
    """torch intra-op threads per worker process: the cores shared out (oversubscribed OpenMP threads
    slow a planning step 10x or more on a busy machine); a Ray task holds one core."""
    if cluster is not None and cluster.backend == "ray":
        return 1
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def eval_assets(policy: str, specs: list[EpisodeSpec]) -> list[str]:
    """The files a worker elsewhere needs: the checkpoint directory and the file scenes' prepared caches."""
    from navcmpo.sim.mesh_scenes import scene_caches
    from navcmpo.sim.scenes import SceneSpec

    scenes = [SceneSpec.from_json(text) for text in dict.fromkeys(s.scene_spec for s in specs if s.scene_spec)]
    own = [policy] if is_checkpoint_spec(policy) and not is_http_spec(policy) else []
    return own + scene_caches(scenes)


def map_chunks(fn, chunks: list[list[EpisodeSpec]], workers: int, init_args: tuple, done, *, cluster=None,
               assets=()) -> None:
    """Run fn(chunk) -> records in `workers` spawned processes, calling done(record) as chunks finish.

    A worker process that dies (a crash inside the simulator's C code, not an
    exception) breaks the pool: its episodes and those still pending are
    recorded as errors instead of hanging the run. With cluster.backend ray the
    chunks are Ray tasks (navcmpo.cluster), `assets` shipped to them; a chunk
    whose worker died on every retry is recorded as errors, one that raised
    (the worker could not be set up) fails the run.
    """
    if cluster is not None and cluster.backend == "ray":
        _ray_chunks(fn, chunks, workers, init_args, done, cluster, assets)
        return
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: a fresh interpreter per worker (no inherited torch threads or PyBullet clients).
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(init_args,)) as pool:
        futures = {pool.submit(fn, chunk): chunk for chunk in chunks}
        for future in as_completed(futures):
            try:
                records = future.result()
            except Exception as exc:  # BrokenProcessPool: the process running this chunk, or another one, died
                why = f"worker process died ({_reason(exc)}); a crash in this or a concurrent episode"
                records = [_record(spec, {}, 0, [], None, "error", why) for spec in futures[future]]
            for record in records:
                done(record)


def _ray_chunks(fn, chunks, workers: int, init_args: tuple, done, cluster, assets) -> None:
    from navcmpo.cluster import RayPool, failure, task_died
    from navcmpo.errors import NavcmpoError

    pool = RayPool(cluster, workers, _init_worker, (init_args,), assets)
    for chunk, records, error in pool.imap(fn, chunks):
        if error is not None:
            where = f"episodes {chunk[0].index}..{chunk[-1].index} ({chunk[0].family} scene {chunk[0].scene})"
            if not task_died(error):
                raise NavcmpoError(f"{where} failed on a Ray worker: {failure(error)}")
            why = f"{failure(error)}: a crash in one of these episodes"
            records = [_record(spec, {}, 0, [], None, "error", why) for spec in chunk]
        for record in records:
            done(record)


@dataclass
class PreparedBenchmark:
    """What run_benchmark will run, known before any episode: the envs' config, the scene files, the resolved
    arguments and the summary's meta, its `evaluation_key` included (navcmpo.eval.reuse)."""
    env_cfg: object
    files: list
    families: list[str]
    episodes: int
    seed: int
    robot: str
    plan: dict
    workers: int
    meta: dict


def prepare_benchmark(cfg, policy: str, *, families: list[str] | None = None, episodes: int | None = None,
                      seed: int | None = None, robot: str | None = None, plan: dict | None = None,
                      workers: int | None = None, scene_cache: str | Path | None = None) -> PreparedBenchmark:
    """Everything of run_benchmark but the episodes (same arguments): checks the policy loads, prepares the
    scene files."""
    from navcmpo.cluster import check_backend
    from navcmpo.errors import NavcmpoError
    from navcmpo.eval.reuse import evaluation_key
    from navcmpo.sim.mesh_scenes import CACHE_DIR, prepare_scene_files
    from navcmpo.sim.robots import get_robot
    from navcmpo.sim.scenes import CUSTOM

    ev = cfg.eval
    named = ev.families if families is None else families
    families = check_families(named) if named else []  # none: only the scene files (checked below)
    episodes = ev.episodes if episodes is None else episodes
    seed = ev.seed if seed is None else seed
    robot = robot or ev.robot
    plan = {k: v for k, v in (plan or {}).items() if v is not None}
    workers = workers or ev.workers
    check_backend(cfg.cluster)
    if ev.task in GIVEN_TASKS and ev.runtime != "torch" and not is_http_spec(policy):  # before an export is asked for
        raise NavcmpoError(f"--task {ev.task}: the ONNX export plans point goals and none; use --runtime torch")
    check_task(ev.task, policy, None)  # what the task alone refuses, before a checkpoint or server is asked
    agent, ckpt_cfg = load_agent(policy, cfg, plan)  # fails fast on a bad checkpoint
    check_task(ev.task, policy, ckpt_cfg, getattr(agent, "health", None))
    warn_other_robot(agent, ckpt_cfg, robot)
    env_cfg = env_config(cfg, ckpt_cfg)
    files = prepare_scene_files(env_cfg, scene_cache or Path.cwd() / CACHE_DIR, get_robot(robot))
    if not families and not files:
        raise NavcmpoError("nothing to evaluate: no scene families (eval.families) and no scene files; "
                           "pass --scene or --scene-file")
    meta = {"policy": policy, "method": agent.method, "robot": robot, "seed": int(seed), "task": ev.task,
            "families": families + ([CUSTOM] if files else []),
            "settings": settings(ckpt_cfg, plan, episodes, ev.scenes_per_family, workers, ev.odometry, cfg.cluster),
            "scene_specs": {(CUSTOM, s.seed): s.to_json() for s in files}}  # for the maps
    if (plan.get("guard_margin") or plan.get("nogoal_guard_margin")) and not meta["settings"]["guard"]:
        import warnings

        warnings.warn("--guard-margin is not used: the guard is off (pass --guard) or the checkpoint reads no "
                      "local grid (sim.memory)", stacklevel=2)
    if ckpt_cfg is not None:  # what ran the planner: PyTorch or ONNX Runtime on an export
        meta["settings"]["runtime"] = ev.runtime
        meta["settings"]["export"] = ev.export if ev.runtime != "torch" else None
    if is_http_spec(policy):  # the latency recorded per step is the client's whole request
        meta["settings"].update(latency="http_round_trip", threads=None, served_checkpoint=(agent.health or {}).get("id"))
    meta["evaluation_key"] = evaluation_key(env_cfg, policy, meta, files)
    return PreparedBenchmark(env_cfg, files, families, episodes, int(seed), robot, plan, workers, meta)


def run_benchmark(cfg, policy: str, *, families: list[str] | None = None, episodes: int | None = None,
                  seed: int | None = None, robot: str | None = None, plan: dict | None = None,
                  workers: int | None = None, progress=None, scene_cache: str | Path | None = None,
                  record: tuple[Path, int] | None = None) -> BenchmarkResult:
    """Evaluate `policy` (expert | straight | checkpoint dir) on the benchmark sets.

    None arguments take cfg.eval's values; `plan` = NavPolicy.plan overrides
    (steps, candidates, cgtr, eta). For a checkpoint the envs use the
    checkpoint's observation settings (image size, RGB history). The scene
    files of cfg.scene_files (family `custom`) are prepared under `scene_cache`
    (default: navcmpo-scene-cache in the working directory). `record` = (dir, n): Rerun recordings of the
    first n episodes in dir (navcmpo.eval.recording).
    """
    from navcmpo.sim.mesh_scenes import scene_parents

    p = prepare_benchmark(cfg, policy, families=families, episodes=episodes, seed=seed, robot=robot, plan=plan,
                          workers=workers, scene_cache=scene_cache)
    specs = benchmark_episodes(p.env_cfg, p.families, p.seed, p.episodes, p.robot, p.files)
    records = run_specs(p.env_cfg, specs, policy, p.plan, p.robot, p.workers, progress, record_paths(specs, record))
    return BenchmarkResult(records, p.meta, p.env_cfg, checkpoint_parents(policy) + scene_parents(p.files))


def record_paths(specs: list[EpisodeSpec], record: tuple[Path, int] | None) -> dict:
    """{spec index: .rrd path} of the first n specs, record = (dir, n)."""
    if not record:
        return {}
    from navcmpo.eval.recording import rrd_name

    folder, n = Path(record[0]), int(record[1])
    return {s.index: str(folder / rrd_name(s.index, s.family)) for s in specs[:n]}


GIVEN_TASKS = {"imagegoal": "image", "pixelgoal": "pixel"}  # the tasks whose goal is given as a goal kind


def check_task(task: str, policy: str, ckpt_cfg, health: dict | None = None) -> None:
    """A one-line NavcmpoError where `policy` cannot run `task` (eval.task); `health`: a planning server's
    /health, which says whether it plans goal images."""
    from navcmpo.errors import NavcmpoError

    if task in GIVEN_TASKS:
        kind = GIVEN_TASKS[task]
        if ckpt_cfg is not None and kind not in ckpt_cfg.model.goal_kinds:
            raise NavcmpoError(f"--task {task}: {policy} is not trained for {kind} goals (model.goal_kinds "
                               f"{ckpt_cfg.model.goal_kinds}); train one with --set "
                               f"'model.goal_kinds=[point, none, {kind}]' (`navcmpo train stage1 --init` it from "
                               "this checkpoint)")
        if task == "pixelgoal" and is_http_spec(policy):
            raise NavcmpoError(PIXEL_OVER_HTTP.format(policy=policy))
        if health is not None and health.get("plans_images") is False:
            raise NavcmpoError(f"--task imagegoal: the server at {policy} plans point goals and none (an ONNX "
                               "runtime); serve the checkpoint with --runtime torch")
        return
    if task != "nogoal":
        return
    if policy == "expert":
        raise NavcmpoError("--task nogoal: the expert plans to the episode's goal; compare a no-goal policy with "
                           "straight or random-turn")
    if ckpt_cfg is not None and "none" not in ckpt_cfg.model.goal_kinds:
        raise NavcmpoError(f"--task nogoal: {policy} is trained for point goals only (model.goal_kinds "
                           f"{ckpt_cfg.model.goal_kinds}); train one with --set 'model.goal_kinds=[point, none]' "
                           "(`navcmpo train stage1 --init` it from this checkpoint)")


def warn_other_robot(agent, ckpt_cfg, robot: str) -> None:
    """A Stage 2 checkpoint whose critic was adapted to one robot (its trajectories scored with that robot's
    d_safe) ranks plans for that body: say so, once, when it is evaluated on another."""
    import warnings

    s2 = getattr(ckpt_cfg, "stage2", None)
    if agent.method == "navcmpo" and s2 is not None and s2.critic_update and s2.robot != robot:
        warnings.warn(f"this navcmpo checkpoint's critic was adapted to {s2.robot}; evaluating it on {robot} ranks "
                      f"plans with {s2.robot}'s clearance (fine-tune it on {robot} with `navcmpo train stage2 "
                      f"--robot {robot}`)", stacklevel=2)


def evaluate(cfg, policy: str, plan: dict | None = None, out: str | Path = "eval.h5", json_path: str | Path | None = None,
             *, overwrite: bool = False, progress=None, record: int = 0,
             record_dir: str | Path | None = None) -> tuple[dict, BenchmarkResult]:
    """run_benchmark with cfg.eval's families/episodes/seed/robot/workers, then write the results HDF5 and the
    summary JSON (default: `out` with .json). `record` > 0: Rerun recordings of the first `record` episodes in
    `record_dir` (default: OUT_rrd beside `out`). Refuses existing outputs before running unless overwrite.
    Returns (summary document, result)."""
    from navcmpo.eval.results import build_summary, ensure_new, write_results, write_summary

    out = Path(out)
    json_path = Path(json_path) if json_path is not None else out.with_suffix(".json")
    ensure_new([out, json_path], overwrite)
    recording = None
    if record:
        from navcmpo.eval.recording import check_record_dir

        recording = (check_record_dir(record, record_dir or default_record_dir(out), overwrite), record)
    from navcmpo.sim.mesh_scenes import cache_root

    result = run_benchmark(cfg, policy, plan=plan, progress=progress, scene_cache=cache_root(out), record=recording)
    config = result.env_config.to_dict()
    write_results(out, result.records, result.meta, config, result.parents, overwrite=overwrite)
    summary = build_summary(result.records, result.meta, config, result.parents)
    write_summary(json_path, summary, overwrite=overwrite)
    return summary, result


def default_record_dir(out: str | Path) -> Path:
    """Where `eval --record` puts its recordings without --record-dir: OUT_rrd beside the results file."""
    out = Path(out)
    return out.with_name(out.stem + "_rrd")


def checkpoint_parents(policy: str) -> list[dict]:
    """[parent_ref] of a checkpoint policy, [] for expert/straight."""
    if not is_checkpoint_spec(policy):
        return []
    if is_http_spec(policy):
        return []  # a server is no artifact; its checkpoint id is in the summary's settings
    from navcmpo.artifacts import parent_ref
    from navcmpo.models.checkpoint import read_checkpoint_meta

    return [parent_ref(policy, read_checkpoint_meta(policy))]


def env_config(cfg, ckpt_cfg):
    """The run's config with the checkpoint's observation fields (the model needs the shapes it was trained on)."""
    if ckpt_cfg is None:
        return cfg
    from navcmpo.config import OBSERVATION_KEYS

    sim = cfg.sim.model_copy(update={k: getattr(ckpt_cfg.sim, k) for k in OBSERVATION_KEYS})
    return cfg.model_copy(update={"sim": sim})


def settings(ckpt_cfg, plan: dict, episodes: int, scenes: int, workers: int, odometry: str = "true",
             cluster=None) -> dict:
    """The planner settings the run used (None where the agent has none), the odometry a checkpoint that reads
    it (or places its local grid with it) was given (eval.odometry), where it ran (local or ray) and the torch threads per worker."""
    ray = cluster is not None and cluster.backend == "ray"
    out = {"episodes_per_family": int(episodes), "scenes_per_family": int(scenes), "workers": int(workers),
           "backend": "ray" if ray else "local",
           "steps": None, "candidates": None, "cgtr": None, "eta": None, "delta": None, "fallback": None,
           "hold_turn": None, "guard": None, "guard_margin": None, "nogoal_guard_margin": None, "odometry": None,
           "threads": None}
    if ckpt_cfg is not None:
        res = resolve_plan(ckpt_cfg, **plan)
        out.update(res)
        out["guard"] = res["guard"] and bool(ckpt_cfg.sim.memory)  # without the grid it has nothing to read
        out["guard_margin"] = res["guard_margin"] if out["guard"] else None
        out["nogoal_guard_margin"] = res["nogoal_guard_margin"] if out["guard"] else None
        out["odometry"] = odometry if ckpt_cfg.sim.odometry or ckpt_cfg.sim.memory else None  # the grid's poses too
        if workers > 1 or ray:
            out["threads"] = worker_threads(workers, cluster)
        else:
            import torch

            out["threads"] = int(torch.get_num_threads())
    return out
