"""`NavEnv`: point-goal navigation in a procedural PyBullet scene (gymnasium API).

Observation (dict): `rgb` (N, H, W, 3) uint8, oldest -> newest, N = cfg.sim.rgb_history,
one frame per planning step with stride cfg.sim.history_stride; slots before the episode
start are zeros (as NavDP's loader and NavDataset); `depth` (H, W) float32 metres (0 invalid); `goal` (2,)
float32 in the robot frame; with cfg.sim.odometry = P > 0 also `odom` (P, 3) float32, the poses of the
last P planning steps in the robot frame (navcmpo.sim.history.PoseHistory); with cfg.sim.memory > 0 also
`grid` (2, G, G) float32, the local grid of this and the last cfg.sim.memory planning steps' depth frames
(navcmpo.sim.memory). Action: (W, 3) float32
robot-frame trajectory (W = cfg.labels.waypoints), followed by the tracker for cfg.sim.plan_interval_s
at cfg.sim.control_hz.
Reward (cfg.stage2.reward_*, per planning step): progress * (decrease of the geodesic goal
distance, m) - clearance * (d_safe - ESDF) / (d_safe - radius) clipped to [0, 1] (d_safe = radius +
cfg.labels.safety_margin) - collision * (a control step was blocked) + success (once, at the goal)
- stuck (once, where the episode ends stuck). DESIGN section 3's 5 / 50 / 20 weights made a step near
a wall cost as much as 10 m of progress and paid success once with 20, so parking beat squeezing
through a gap; these weights make a success from any state return more than a failure from it.
`reset(options={"spec": SceneSpec})` runs in a hand-made scene or a scene from a file
(navcmpo.sim.mesh_scenes) instead of a generated one; a reset without a scene keeps the one loaded.
Episodes end on success (within cfg.sim.success_radius; terminated), when stuck
(moved < stuck_distance over stuck_window_s; terminated) or at the time limit (truncated).
`reset(options={"task": "nogoal"})` runs the episode without a goal (NavDP's exploration task): `goal` is
NaN in every observation, there is no success, and the episode ends at the first blocked control step
(termination "collision", as InternNav's no-goal evaluation ends on contact), stuck or at the time limit.
`reset(options={"task": "imagegoal"})` runs it to the same goal given as an image: `goal` is NaN and
`goal_image` (H, W, 3) uint8 is what the robot's camera sees standing at the goal, facing the way the
expert's shortest path arrives (`goal_view_pose`); it ends as a point-goal episode does.
`reset(options={"task": "pixelgoal"})` gives the same goal as a pixel: `goal` is NaN and `goal_pixel` (2,)
float32 is where the goal on the floor lies in the current frame, recomputed every step as NavDP's pixel-goal
client re-sends the target's pixel (navcmpo.sim.memory.pixel_goal: off-screen, the edge it lies beyond).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from navcmpo.config import check_families
from navcmpo.frames import path_length, world_to_robot
from navcmpo.sim.camera import Renderer
from navcmpo.sim.control import control_steps, follow
from navcmpo.sim.episodes import sample_start_goal, scene_distance_range
from navcmpo.sim.expert import expert_trajectory, plan_path, straight_trajectory
from navcmpo.sim.geometry import SceneGeometry
from navcmpo.sim.mesh_scenes import scene_geometry
from navcmpo.sim.history import FrameHistory, PoseHistory
from navcmpo.sim.memory import CHANNELS as GRID_CHANNELS
from navcmpo.sim.memory import DepthCamera, DepthMemory, pixel_goal
from navcmpo.sim.robots import get_robot
from navcmpo.sim.scenes import SceneSpec, generate_scene

REWARD_TERMS = ("progress", "clearance", "collision", "success", "stuck")  # info["reward_terms"], unweighted
TASKS = ("pointgoal", "imagegoal", "pixelgoal", "nogoal")  # reset(options={"task": ...})
ARRIVAL_M = 0.5  # the goal image faces along the expert path's last half metre
GOAL_LIMIT = 1000.0  # metres; a finite bound for the goal's observation space


class NavEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, cfg, robot: str = "dingo", family: str = "cluttered-easy", scene_seed: int = 0,
                 render_mode: str | None = None):
        check_families([family], allow_all=False, allow_custom=True)
        self.cfg, self.robot, self.render_mode = cfg, get_robot(robot), render_mode
        sim = cfg.sim
        self.h, self.w = sim.image_height, sim.image_width
        self.ctrl_steps, self.dt = control_steps(sim)
        self.d_safe = self.robot.radius + cfg.labels.safety_margin
        s2 = cfg.stage2
        self.reward_weights = {"progress": s2.reward_progress, "clearance": -s2.reward_clearance,
                               "collision": -s2.reward_collision, "success": s2.reward_success, "stuck": -s2.reward_stuck}
        self.observation_space = gym.spaces.Dict({
            "rgb": gym.spaces.Box(0, 255, (sim.rgb_history, self.h, self.w, 3), np.uint8),
            "depth": gym.spaces.Box(0.0, sim.depth_max, (self.h, self.w), np.float32),
            "goal": gym.spaces.Box(-GOAL_LIMIT, GOAL_LIMIT, (2,), np.float32),
            **({"odom": gym.spaces.Box(-GOAL_LIMIT, GOAL_LIMIT, (sim.odometry, 3), np.float32)} if sim.odometry else {}),
            **({"grid": gym.spaces.Box(0.0, 1.0, (GRID_CHANNELS, sim.memory_cells, sim.memory_cells), np.float32)}
               if sim.memory else {}),
        })
        self.action_space = gym.spaces.Box(-10.0, 10.0, (cfg.labels.waypoints, 3), np.float32)
        self.renderer = Renderer(self.h, self.w, sim.depth_min, sim.depth_max)
        self.scene = (family, int(scene_seed))
        self.geometry: SceneGeometry | None = None
        self._loaded = None
        self._spec_json = None  # the scene now loaded, so the same spec is not rebuilt every episode
        self.pose = np.zeros(3)
        self.goal = np.zeros(2)
        self.task = "pointgoal"

    # ------------------------------------------------------------ scene and episode
    def load_scene(self, family: str, seed: int) -> None:
        """Switch to the generated scene (family, seed); the next reset samples or takes an episode in it."""
        check_families([family], allow_all=False)
        if self._loaded != (family, int(seed)):
            self.load_spec(generate_scene(family, seed))
            self._loaded = self.scene  # generated scenes are cached by key, other specs by their JSON

    def load_spec(self, spec: SceneSpec) -> None:
        """Switch to any scene spec (a hand-made layout, a scene from a file); `scene` becomes (spec.family, spec.seed)."""
        check_families([spec.family], allow_all=False, allow_custom=True)
        self.scene = (spec.family, int(spec.seed))
        self._loaded = None
        text = spec.to_json()
        if text == self._spec_json:
            return
        self.geometry = scene_geometry(spec, self.cfg.sim.grid_resolution)
        self.renderer.set_scene(spec)
        self._spec_json = text

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        self.task = options.get("task", "pointgoal")
        if self.task not in TASKS:
            raise ValueError(f"task {self.task!r}; valid: {', '.join(TASKS)}")
        if "spec" in options:
            self.load_spec(options["spec"])
        elif "scene" in options or self._spec_json is None:
            self.load_scene(*options.get("scene", self.scene))
        # else: the scene loaded last (generated or a spec) stays
        radius = self.robot.radius
        if "start" in options and "goal" in options:
            self.pose = np.asarray(options["start"], dtype=np.float64).copy()
            self.goal = np.asarray(options["goal"], dtype=np.float64)[:2].copy()
        else:
            cap = 0.5 * self.robot.v_max * self.cfg.sim.max_episode_s
            self.pose, self.goal, _ = sample_start_goal(self.geometry, self.scene[0], self.np_random, radius,
                                                        scene_distance_range(self.geometry.spec, cap))
        self._field = self.geometry.geodesic(self.goal, radius)
        self.geodesic_length = self._geodesic_to_goal(self.pose)
        self.t, self.collisions, self.path_length = 0.0, 0, 0.0
        self._path = [self.pose.copy()]
        self._plan_poses = [self.pose.copy()]
        self._last_geo = self.geodesic_length
        self.expert_path = None
        self.goal_image = None
        if self.task == "imagegoal":
            self.goal_image, _ = self.renderer.render(self.goal_view_pose(), self.robot, 0.0)
        self._history = FrameHistory(self.cfg.sim.rgb_history, self.cfg.sim.history_stride)
        self._odometry = PoseHistory(self.cfg.sim.odometry) if self.cfg.sim.odometry else None
        self._camera = DepthCamera.of(self.robot, self.h, self.w)
        self._memory = DepthMemory(self.cfg.sim, self._camera) if self.cfg.sim.memory else None
        obs = self._observe()
        return obs, self._info(False, dict.fromkeys(REWARD_TERMS, 0.0), None)

    @property
    def path(self) -> np.ndarray:
        """(T, 3) driven poses so far at the control rate, the start first."""
        return np.asarray(self._path)

    def _geodesic_to_goal(self, pose) -> float:
        d = float(self._field.distance_at(pose[:2]))
        if np.isfinite(d):
            return d
        cell = self.geometry.nearest_free_cell(pose[:2], self.robot.radius)  # the robot touches an obstacle
        if cell is not None and np.isfinite(self._field.distance[cell]):
            near = self.geometry.cell_to_world(np.array(cell))
            return float(self._field.distance[cell] + np.linalg.norm(near - pose[:2]))
        return float(np.linalg.norm(self.goal - pose[:2]))

    # ------------------------------------------------------------ observation
    def _observe(self) -> dict:
        rgb, depth = self.renderer.render(self.pose, self.robot, self.t)
        goal = world_to_robot(self.goal, self.pose) if self.task == "pointgoal" else np.full(2, np.nan)
        obs = {"rgb": self._history.push(rgb), "depth": depth, "goal": goal.astype(np.float32)}
        if self.goal_image is not None:
            obs["goal_image"] = self.goal_image
        if self.task == "pixelgoal":
            obs["goal_pixel"] = pixel_goal(self._camera, world_to_robot(self.goal, self.pose), self.h, self.w)
        if self._odometry is not None:
            obs["odom"] = self._odometry.push(self.pose)
        if self._memory is not None:
            obs["grid"] = self._memory.push(depth, self.pose)
        return obs

    def render(self):
        if self.render_mode == "rgb_array":
            return self._history.latest.copy()
        return None

    # ------------------------------------------------------------ dynamics
    def step(self, action):
        traj = np.nan_to_num(np.asarray(action, dtype=np.float64).reshape(self.action_space.shape))
        poses, hits = follow(self.geometry, self.robot, traj, self.pose, self.ctrl_steps, self.dt)
        self.path_length += path_length(np.concatenate([self.pose[None], poses]))
        self._path.extend(poses)
        self.pose = poses[-1].copy()
        self.t += self.cfg.sim.plan_interval_s
        self.collisions += hits
        self._plan_poses.append(self.pose.copy())
        geo = self._geodesic_to_goal(self.pose)
        dist = float(np.linalg.norm(self.goal - self.pose[:2]))
        termination = self._termination(dist, hits)
        esdf, radius = float(self.geometry.esdf_at(self.pose[:2])), self.robot.radius
        terms = {"progress": self._last_geo - geo,
                 "clearance": float(np.clip((self.d_safe - esdf) / max(self.d_safe - radius, 1e-6), 0.0, 1.0)),
                 "collision": float(hits > 0), "success": float(termination == "success"),
                 "stuck": float(termination == "stuck")}
        self._last_geo = geo
        reward = float(sum(self.reward_weights[k] * v for k, v in terms.items()))
        obs = self._observe()
        truncated = termination == "timeout"
        return obs, reward, termination in ("success", "stuck", "collision"), truncated, self._info(hits > 0, terms, termination)

    def _termination(self, dist: float, hits: int) -> str | None:
        sim = self.cfg.sim
        if self.task == "nogoal":
            if hits:
                return "collision"
        elif dist < sim.success_radius:
            return "success"
        window = int(round(sim.stuck_window_s / sim.plan_interval_s))
        if len(self._plan_poses) > window:
            moved = np.linalg.norm(self._plan_poses[-1][:2] - self._plan_poses[-1 - window][:2])
            if moved < sim.stuck_distance:
                return "stuck"
        if self.t >= sim.max_episode_s - 1e-9:
            return "timeout"
        return None

    def _info(self, collided: bool, terms: dict, termination) -> dict:
        return {"pose": self.pose.copy(), "goal": self.goal.copy(),
                "distance_to_goal": float(np.linalg.norm(self.goal - self.pose[:2])),
                "geodesic_to_goal": float(self._last_geo), "collisions": int(self.collisions),
                "collided": bool(collided), "path_length": float(self.path_length),
                "reward_terms": {k: float(v) for k, v in terms.items()}, "termination": termination,
                "geodesic_length": float(self.geodesic_length), "scene": self.scene, "time": float(self.t)}

    def goal_view_pose(self) -> np.ndarray:
        """(x, y, yaw): the goal, facing the way the expert's shortest path from the robot's pose arrives there
        (along its last ARRIVAL_M metres; the bearing from the pose where no path is found). The image-goal
        task renders its goal image there at reset, from the start."""
        path = plan_path(self.geometry, self.pose[:2], self.goal, self.robot.radius, self.cfg.sim.expert_margin)
        tail = self.pose[:2]
        if path is not None and len(path) > 1:
            pts = np.asarray(path, dtype=np.float64)[:, :2]
            back = np.cumsum(np.linalg.norm(np.diff(pts[::-1], axis=0), axis=1))
            tail = pts[::-1][1:][min(int(np.searchsorted(back, ARRIVAL_M)), len(back) - 1)]
        d = self.goal - tail
        return np.array([self.goal[0], self.goal[1], float(np.arctan2(d[1], d[0]))])

    # ------------------------------------------------------------ privileged expert
    def expert_action(self) -> np.ndarray:
        """(W, 3) float32: the expert's trajectory from the current pose (replanned every call)."""
        lc = self.cfg.labels
        self.expert_path = plan_path(self.geometry, self.pose[:2], self.goal, self.robot.radius,
                                     self.cfg.sim.expert_margin)
        if self.expert_path is None:  # no free path (never for sampled episodes): head for the goal
            return straight_trajectory(world_to_robot(self.goal, self.pose), lc.spacing, lc.waypoints)
        return expert_trajectory(self.geometry, self.expert_path, self.pose, lc.spacing, lc.waypoints)

    def close(self):
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
            self.renderer = None
