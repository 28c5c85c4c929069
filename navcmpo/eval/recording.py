"""Rerun recordings (`.rrd`) of episodes, to watch in the Rerun viewer (`rerun FILE.rrd`; the `view` extra).

    record_store_episode(store, episode, out)     an episode of an episodes store (data build, aggregate, ingest)
    EvalRecorder(out, spec, cfg)                   an evaluated episode as it runs (`navcmpo eval --record N`):
                                                   run_episode calls step() each planning step, finish() at its end
    navcmpo.eval.replay.replay_eval_episode        an episode of an eval results file run again and recorded

Entities. `map/*` is in the pixels of the scene's top-down occupancy image
(column = x, rows flipped so that +y is up; the `map` property gives origin
and metres per pixel); trajectories are drawn in the world, from the pose
they were planned at.

    map/occupancy               static  the occupancy grid (dark = obstacle)
    map/start, map/goal         static  points; map/reference the geodesic shortest path (evaluations),
                                        map/trace the driven path at the control rate (stores that have it)
    map/robot/footprint         step    the robot's disc; map/robot/heading an arrow; map/path the path so far
    map/candidates              step    every candidate, coloured by its critic score (labelled with it)
    map/chosen                  step    the trajectory the robot executes
    map/cgtr/before, map/cgtr/shift     the state CGTR refined (decoded to waypoints) and its move (arrows)
    map/expert, map/augmented   step    (stores) the expert trajectory and the labels' augmented ones (critic score)
    map/opp/predicted, map/opp/label    outlines through the OPP sectors' distances: prediction, label
    camera/rgb, camera/depth    step    the current frame (depth in metres)
    camera/goal_image           static  the image-goal task's goal image
    camera/rgb/goal_pixel       step    the pixel-goal task's pixel on the frame (at the edge when out of view)
    plan/score/{chosen,max,min}, plan/scores (bar chart), plan/cgtr_shift_m, plan/latency_ms
    opp/predicted, opp/label (bar charts), opp/error_m; episode/goal_distance_m; episode/end (text)

Timelines: `step` (the planning step, a store's frame) and `sim_time` (seconds, where known).
Recording reads what the episode computes anyway; it draws no random numbers and moves nothing, so an
evaluation gives the same results with and without it (tests/eval/test_eval_recording.py).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from navcmpo.errors import NavcmpoError
from navcmpo.frames import poses_to_world

EXTRA = "view"
INSTALL = f"pip install -e '.[{EXTRA}]'"
FREE, OCCUPIED = 235, 60  # grey levels of the map image
CHOSEN_RGB, EXPERT_RGB, LABEL_RGB, PREDICTED_RGB = (230, 30, 30), (30, 160, 60), (40, 40, 40), (30, 110, 230)


def require_rerun():
    """The rerun module, or one line saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise NavcmpoError(f"recordings need rerun-sdk, which is not installed: {INSTALL}") from None
    return rerun


def rrd_name(index: int, family: str) -> str:
    """The file name of an evaluated episode's recording (as the episode maps are named)."""
    return f"episode_{int(index):04d}_{family}.rrd"


class MapFrame:
    """World xy <-> pixels of a top-down occupancy image: grid rows are y (cell (0,0) centred at `origin`)."""

    def __init__(self, occupancy: np.ndarray, origin, resolution: float) -> None:
        self.occupancy = np.asarray(occupancy, dtype=bool)
        self.origin = (float(origin[0]), float(origin[1]))
        self.resolution = float(resolution)

    @classmethod
    def from_points(cls, points: np.ndarray, poses: np.ndarray, resolution: float = 0.05) -> "MapFrame":
        """A grid of the obstacle points' XY, 1 m around them and the poses (a store scene with no spec)."""
        xy = np.concatenate([np.asarray(points, dtype=np.float64).reshape(-1, 3)[:, :2],
                             np.asarray(poses, dtype=np.float64).reshape(-1, 3)[:, :2]])
        lo, hi = xy.min(0) - 1.0, xy.max(0) + 1.0
        shape = (np.ceil((hi - lo) / resolution).astype(int) + 1)[::-1]
        occ = np.zeros(shape, bool)
        cells = np.rint((np.asarray(points, dtype=np.float64).reshape(-1, 3)[:, :2] - lo) / resolution).astype(int)
        occ[cells[:, 1], cells[:, 0]] = True
        return cls(occ, lo, resolution)

    def pixels(self, xy) -> np.ndarray:
        """(..., 2+) world -> (..., 2) float image pixels (u right, v down)."""
        xy = np.asarray(xy, dtype=np.float64)
        h = self.occupancy.shape[0]
        u = (xy[..., 0] - self.origin[0]) / self.resolution + 0.5
        v = h - 0.5 - (xy[..., 1] - self.origin[1]) / self.resolution
        return np.stack([u, v], -1)

    def image(self) -> np.ndarray:
        return np.where(self.occupancy[::-1], OCCUPIED, FREE).astype(np.uint8)


def _blueprint(rr):
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial2DView(name="map", origin="map"),
        rrb.Vertical(rrb.Spatial2DView(name="rgb", origin="camera/rgb"),
                     rrb.Spatial2DView(name="depth", origin="camera/depth")),
        rrb.Vertical(rrb.TimeSeriesView(name="plan", origin="plan"),
                     rrb.BarChartView(name="OPP predicted (m per sector)", origin="opp/predicted"),
                     rrb.BarChartView(name="OPP label (m per sector)", origin="opp/label")),
        column_shares=[3, 2, 2]), collapse_panels=False)


class Recording:
    """One .rrd being written (to PATH.partial, renamed on close): the drawing primitives of the layers above."""

    def __init__(self, path: str | Path, name: str, mapframe: MapFrame, radius: float) -> None:
        rr = self.rr = require_rerun()
        self.path, self.map, self.radius = Path(path), mapframe, float(radius)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(self.path.name + ".partial")
        self.rec = rr.RecordingStream("navcmpo")
        self.rec.set_log_time_enabled(False)  # no wall-clock timelines: the episode's own steps and seconds
        self.rec.set_log_tick_enabled(False)
        self.rec.save(self.tmp, default_blueprint=_blueprint(rr))
        self.rec.send_recording_name(name)
        self.rec.send_property("map", rr.AnyValues(origin_x=mapframe.origin[0], origin_y=mapframe.origin[1],
                                                    metres_per_pixel=mapframe.resolution))
        self.log("map/occupancy", rr.Image(mapframe.image()), static=True)

    def log(self, entity: str, archetype, static: bool = False) -> None:
        self.rec.log(entity, archetype, static=static)

    def time(self, step: int, seconds: float | None = None) -> None:
        self.rec.set_time("step", sequence=int(step))
        if seconds is not None:
            self.rec.set_time("sim_time", duration=float(seconds))

    def scalar(self, entity: str, value) -> None:
        if value is not None and np.isfinite(value):
            self.log(entity, self.rr.Scalars(float(value)))

    def markers(self, start, goal) -> None:
        rr = self.rr
        self.log("map/start", rr.Points2D(self.map.pixels(np.asarray(start)[None, :2]), radii=4.0,
                                          colors=[(40, 170, 60)], labels=["start"]), static=True)
        self.log("map/goal", rr.Points2D(self.map.pixels(np.asarray(goal)[None, :2]), radii=5.0,
                                         colors=[(240, 190, 0)], labels=["goal"]), static=True)

    def line(self, entity: str, xy, colour, width: float = 1.0, static: bool = False) -> None:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, np.shape(xy)[-1])
        if len(xy) >= 2:
            self.log(entity, self.rr.LineStrips2D([self.map.pixels(xy)], colors=[colour], radii=width / 2), static)

    def robot(self, pose, path=None) -> None:
        rr, pose = self.rr, np.asarray(pose, dtype=np.float64)
        a = np.linspace(0.0, 2 * np.pi, 33)
        disc = pose[:2] + self.radius * np.stack([np.cos(a), np.sin(a)], -1)
        self.log("map/robot/footprint", rr.LineStrips2D([self.map.pixels(disc)], colors=[(20, 20, 20)], radii=0.6))
        tip = pose[:2] + self.radius * np.array([np.cos(pose[2]), np.sin(pose[2])])
        origin = self.map.pixels(pose[:2])
        self.log("map/robot/heading", rr.Arrows2D(origins=[origin], vectors=[self.map.pixels(tip) - origin],
                                                  colors=[(20, 20, 20)]))
        if path is not None:
            self.line("map/path", np.asarray(path)[:, :2], (120, 60, 200), width=1.5)

    def trajectories(self, entity: str, pose, traj, scores=None, colour=None, width: float = 1.0) -> None:
        """(K, W, 3) robot-frame trajectories planned at `pose`, from the robot out, labelled with `scores`."""
        traj = np.asarray(traj, dtype=np.float64).reshape(-1, np.shape(traj)[-2], 3)
        world = poses_to_world(traj, np.asarray(pose, dtype=np.float64))[..., :2]
        strips = [self.map.pixels(np.concatenate([np.asarray(pose)[None, :2], w])) for w in world]
        labels = None
        if scores is not None:
            scores = np.asarray(scores, dtype=np.float64).reshape(-1)
            labels = [f"{s:+.2f}" for s in scores]
            colours = _score_colours(scores) if colour is None else [colour] * len(strips)
        else:
            colours = [colour or (90, 90, 90)] * len(strips)
        self.log(entity, self.rr.LineStrips2D(strips, colors=colours, radii=width / 2, labels=labels))

    def opp(self, pose, predicted, label, max_dist: float) -> None:
        """The predicted obstacle distance per sector against the label (metres): bar charts, and on the map a
        closed outline through the sectors' ends around the robot."""
        rr = self.rr
        for name, values, colour in (("predicted", predicted, PREDICTED_RGB), ("label", label, LABEL_RGB)):
            if values is None:
                continue
            values = np.clip(np.asarray(values, dtype=np.float64).reshape(-1), 0.0, max_dist)
            angle = pose[2] + 2 * np.pi * np.arange(len(values)) / len(values)  # sector 0 on the heading, CCW
            ends = pose[:2] + values[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
            self.line(f"map/opp/{name}", np.concatenate([ends, ends[:1]]), colour, width=0.8)
            self.log(f"opp/{name}", rr.BarChart(values, color=colour))
        if predicted is not None and label is not None:
            self.scalar("opp/error_m", np.mean(np.abs(np.asarray(predicted) - np.asarray(label))))

    def images(self, rgb, depth) -> None:
        if rgb is not None:
            self.log("camera/rgb", self.rr.Image(np.asarray(rgb, dtype=np.uint8)))
        if depth is not None:
            self.log("camera/depth", self.rr.DepthImage(np.asarray(depth, dtype=np.float32), meter=1.0))

    def abort(self) -> None:
        """Stop writing and remove the partial file."""
        try:
            self.rec.disconnect()
        finally:
            self.tmp.unlink(missing_ok=True)

    def close(self) -> Path:
        self.rec.flush()
        self.rec.disconnect()  # writes the footer (the recording's index) and closes the file
        os.replace(self.tmp, self.path)
        return self.path


def _score_colours(scores: np.ndarray) -> list:
    """viridis over this step's score range: the best candidate is yellow, the worst purple."""
    from matplotlib import colormaps

    span = float(scores.max() - scores.min())
    t = (scores - scores.min()) / span if span > 0 else np.ones_like(scores)
    return (255 * colormaps["viridis"](t)[:, :3]).astype(np.uint8).tolist()


def _plan_layers(rec: Recording, pose, result) -> None:
    """A PlanResult's candidates, scores, CGTR move and OPP prediction (batch row 0)."""
    scores = np.asarray(result.scores)[0]
    rec.trajectories("map/candidates", pose, np.asarray(result.candidates)[0], scores)
    rec.log("plan/scores", rec.rr.BarChart(scores))
    index = int(np.asarray(result.index)[0]) if result.index is not None else int(np.argmax(scores))
    for name, value in (("chosen", scores[index]), ("max", scores.max()), ("min", scores.min())):
        rec.scalar(f"plan/score/{name}", value)
    details = result.details or {}
    before, after = details.get("cgtr_before"), details.get("cgtr_after")
    if before is not None and after is not None:
        rec.trajectories("map/cgtr/before", pose, before[0], colour=(150, 150, 150), width=0.5)
        origins = poses_to_world(np.asarray(before[0], dtype=np.float64), pose)[..., :2].reshape(-1, 2)
        ends = poses_to_world(np.asarray(after[0], dtype=np.float64), pose)[..., :2].reshape(-1, 2)
        o = rec.map.pixels(origins)
        rec.log("map/cgtr/shift", rec.rr.Arrows2D(origins=o, vectors=rec.map.pixels(ends) - o, colors=[(255, 120, 0)]))
        move = np.linalg.norm(np.asarray(after[0])[..., :2] - np.asarray(before[0])[..., :2], axis=-1)
        rec.scalar("plan/cgtr_shift_m", move.max(-1).mean())  # each candidate's largest move, averaged


class EvalRecorder:
    """Records one evaluated episode while run_episode drives it; the scene is read at the first step."""

    def __init__(self, path: str | Path, spec, cfg) -> None:
        require_rerun()  # fail before the episode, not at its first step
        self.path, self.spec, self.cfg = Path(path), spec, cfg
        self.rec: Recording | None = None
        self.tree, self.steps, self.failed = None, 0, False

    def _open(self, env) -> None:
        from navcmpo.data.labels import obstacle_tree
        from navcmpo.sim.expert import plan_path

        g, spec = env.geometry, self.spec
        name = spec.scene_name or f"scene {spec.scene}"
        self.rec = Recording(self.path, f"{spec.family} {name} episode {spec.index}",
                             MapFrame(g.occupancy, g.origin, g.resolution), env.robot.radius)
        self.rec.markers(spec.start, spec.goal)
        ref = plan_path(g, np.asarray(spec.start)[:2], np.asarray(spec.goal)[:2], env.robot.radius,
                        self.cfg.sim.expert_margin)
        if ref is not None:
            self.rec.line("map/reference", ref, (0, 0, 0), width=0.8, static=True)
        self.tree = obstacle_tree(g.points)

    def step(self, obs: dict, env, agent, action) -> None:
        """The planning step just decided: what the agent saw, where it was, what it planned and executes.

        A recording that fails says so once and stops; the episode goes on as it would without it."""
        if self.failed:
            return
        try:
            self._step(obs, env, agent, action)
        except Exception as exc:
            import warnings

            self.failed = True
            if self.rec is not None:
                self.rec.abort()
            warnings.warn(f"recording {self.path} stopped at step {self.steps}: {type(exc).__name__}: {exc}",
                          stacklevel=2)

    def _step(self, obs: dict, env, agent, action) -> None:
        from navcmpo.data.labels import opp_labels

        if self.rec is None:
            self._open(env)
        rec, lc = self.rec, self.cfg.labels
        rec.time(self.steps, env.t)
        rec.images(np.asarray(obs["rgb"])[-1], obs["depth"])
        if self.steps == 0 and obs.get("goal_image") is not None:
            rec.log("camera/goal_image", rec.rr.Image(np.asarray(obs["goal_image"], dtype=np.uint8)), static=True)
        if obs.get("goal_pixel") is not None:  # an off-screen goal (u = -1 or W) drawn on the edge it lies beyond
            h, w = np.asarray(obs["depth"]).shape
            u, v = np.clip(np.asarray(obs["goal_pixel"], dtype=np.float64), 0, [w - 0.5, h - 0.5])
            rec.log("camera/rgb/goal_pixel", rec.rr.Points2D([[u, v]], radii=1.5, colors=[[255, 40, 40]]))
        rec.robot(env.pose, env.path)
        rec.scalar("episode/goal_distance_m", np.linalg.norm(env.goal - env.pose[:2]))
        rec.scalar("plan/latency_ms", agent.last_ms)
        result = getattr(agent, "last_result", None)
        predicted = None
        if result is not None:
            _plan_layers(rec, env.pose, result)
            predicted = (result.details or {}).get("opp")
            predicted = None if predicted is None else predicted[0]
        rec.trajectories("map/chosen", env.pose, action, colour=CHOSEN_RGB, width=2.0)
        label = opp_labels(self.tree, env.pose[None], lc.opp_sectors, lc.opp_max)[0]
        rec.opp(env.pose, predicted, label, lc.opp_max)
        self.steps += 1

    def finish(self, env, termination: str, reason: str = "") -> Path | None:
        """The final pose and how the episode ended; closes the file."""
        if self.rec is None or self.failed:
            return None
        rec = self.rec
        rec.time(self.steps, env.t)
        rec.robot(env.pose, env.path)
        rec.log("episode/end", rec.rr.TextLog(f"{termination}{': ' + reason if reason else ''}",
                                              level="INFO" if termination == "success" else "WARN"))
        self.rec = None
        return rec.close()


def record_store_episode(store: str | Path, episode: int, out: str | Path, *, overwrite: bool = False) -> dict:
    """Write `out` (.rrd) for episode `episode` of an episodes store: frames, poses, goal, expert, labels.

    Returns {"frames", "labels"} (whether the store's labels were recorded)."""
    from navcmpo.artifacts import open_zarr

    root = open_zarr(store, "navcmpo.episodes")
    count = int(root["episodes/scene"].shape[0])
    if not 0 <= episode < count:
        raise NavcmpoError(f"--episode {episode}: {store} holds episodes 0..{count - 1}")
    refuse_existing(out, overwrite)
    rows = np.flatnonzero(np.asarray(root["frames/episode"][:]) == episode)  # contiguous (the store's layout)
    lo, n = (int(rows[0]), len(rows)) if len(rows) else (0, 0)
    if n == 0:
        raise NavcmpoError(f"--episode {episode}: {store} holds no frames of it")
    names = dict(root["frames"].arrays())
    frames = {k: np.asarray(root[f"frames/{k}"][lo:lo + n]) for k in ("rgb", "depth", "pose", "expert", "time")
              if k in names}
    labels = _store_labels(store, root, lo, n)
    scene = int(root["episodes/scene"][episode])
    goal = np.asarray(root["episodes/goal"][episode], dtype=np.float64)
    rec = Recording(out, f"{Path(store).name} episode {episode}", _store_map(root, scene, frames["pose"]),
                    _radius(root))
    poses = frames["pose"].astype(np.float64)
    start = np.asarray(root["episodes/start"][episode]) if "start" in dict(root["episodes"].arrays()) else poses[0]
    rec.markers(start, goal)
    if "trace" in dict(root.groups()):
        mask = np.asarray(root["trace/episode"][:]) == episode
        rec.line("map/trace", np.asarray(root["trace/pose"][:])[mask][:, :2], (120, 60, 200), width=1.0, static=True)
    opp_max = float(labels["attrs"].get("opp_max", 5.0)) if labels else 5.0
    for i in range(n):
        pose = poses[i]
        rec.time(i, float(frames["time"][i]) if "time" in frames else None)
        rec.images(frames["rgb"][i], frames["depth"][i])
        rec.robot(pose, poses[: i + 1])
        rec.scalar("episode/goal_distance_m", np.linalg.norm(goal - pose[:2]))
        expert = labels["traj_expert"][i] if labels else frames.get("expert", [None] * n)[i]
        if expert is not None:
            rec.trajectories("map/expert", pose, expert, colour=EXPERT_RGB, width=2.0)
        if labels:
            rec.scalar("labels/critic_expert", labels["critic_expert"][i])
            if labels["traj_aug"].shape[1]:
                rec.trajectories("map/augmented", pose, labels["traj_aug"][i], labels["critic_aug"][i])
            rec.opp(pose, None, labels["opp"][i], opp_max)
    rec.close()
    return {"frames": n, "labels": bool(labels)}


def refuse_existing(out, overwrite: bool) -> None:
    if Path(out).exists() and not overwrite:
        raise NavcmpoError(f"{out} already exists; pass --overwrite to replace it")


def _radius(root) -> float:
    """The store robot's body radius (robots/<name> attributes), dingo's where the store does not say."""
    from navcmpo.sim.robots import get_robot

    name = str(dict(root.attrs).get("robot", ""))
    robots = dict(root.groups()).get("robots")
    if robots is not None and name in robots.group_keys() and "radius" in robots[name].attrs:
        return float(robots[name].attrs["radius"])
    return get_robot("dingo").radius


def _store_labels(store, root, lo: int, n: int) -> dict | None:
    """The labels rows of frames lo..lo+n and the group's attributes, None where the store has no labels."""
    if "labels" not in dict(root.groups()):
        return None
    from navcmpo.artifacts import open_subgroup

    group = open_subgroup(store, "labels", "navcmpo.labels")
    out = {k: np.asarray(group[k][lo:lo + n]) for k in ("opp", "traj_expert", "traj_aug", "critic_expert", "critic_aug")}
    out["attrs"] = dict(group.attrs)
    return out


def _store_map(root, scene: int, poses) -> MapFrame:
    """The scene's occupancy grid from its spec (as the simulator has it), else a grid of its obstacle points."""
    attrs = dict(root["scenes"][str(scene)].attrs)
    resolution = float(dict(root.attrs).get("config", {}).get("sim", {}).get("grid_resolution", 0.05))
    if attrs.get("spec"):
        from navcmpo.sim.mesh_scenes import scene_geometry
        from navcmpo.sim.scenes import SceneSpec

        try:
            g = scene_geometry(SceneSpec.from_json(str(attrs["spec"])), resolution)
            return MapFrame(g.occupancy, g.origin, g.resolution)
        except (OSError, KeyError, ValueError):
            pass  # a scene file's prepared grid is gone: draw the points instead
    return MapFrame.from_points(np.asarray(root["scenes"][str(scene)]["points"][:]), poses, resolution)


def check_record_dir(n: int, folder: str | Path, overwrite: bool) -> Path:
    """The folder of `eval --record n`, checked before the run: rerun installed, no recordings there."""
    if n < 0:
        raise NavcmpoError(f"--record {n}: the number of episodes to record, 0 or more")
    require_rerun()
    folder = Path(folder)
    old = sorted(folder.glob("episode_*.rrd")) if folder.is_dir() else []
    if old and not overwrite:
        raise NavcmpoError(f"{folder} already holds recordings ({old[0].name}, ...); pass --overwrite or --record-dir")
    return folder
