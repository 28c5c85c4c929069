"""Stage 2 training environments: NavEnv over a pool of training scenes, vectorised.

    make_vector_env(cfg, robot, choices, n, asynchronous) -> gymnasium VectorEnv

Every episode of a `TrainEnv` starts in one of `choices` (NavEnv reset
options: a generated scene `{"scene": (family, seed)}` where NavEnv samples
start and goal, or a fixed `{"spec", "start", "goal"}`), drawn by the env's
own seeded RNG, so a vector env reset with seeds replays the same episodes.
Each step also labels the executed trajectory and `aug` augmentations of it
with the critic score from the scene's geometry (`navcmpo.data.labels.critic_scores`,
the function that made the Stage 1 labels), computed in the env's process:
info["critic_traj"] (aug+1, W, 3) robot frame at the pose the step started
from, info["critic_score"] (aug+1,).
Training scenes come from seeds of their own tag, never the benchmark's
(`navcmpo.eval.episodes`) nor `data build`'s small consecutive seeds.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np

from navcmpo.config import FAMILIES

_TAG = 0x7374_6732  # "stg2"


def training_scenes(families: list[str], seed: int, per_family: int) -> list[dict]:
    """Reset options of the training scene pool: `per_family` generated scenes of each family."""
    out = []
    for family in families:
        state = np.random.SeedSequence([_TAG, FAMILIES.index(family), int(seed)]).generate_state(per_family)
        out += [{"scene": (family, int(s) & 0x7FFF_FFFF)} for s in state]
    return out


class TrainEnv(gym.Wrapper):
    def __init__(self, cfg, robot: str, choices: list[dict], aug: int = 0):
        from navcmpo.sim.env import NavEnv

        first = choices[0].get("scene", ("cluttered-easy", 0))
        super().__init__(NavEnv(cfg, robot=robot, family=first[0], scene_seed=first[1]))
        self.choices, self.aug, self.cfg = list(choices), int(aug), cfg
        lc = cfg.labels
        self.d_safe = (lc.robot_radius or self.env.robot.radius) + lc.safety_margin
        self._rng = np.random.default_rng(0)
        self._tree = (None, None)  # (geometry, its obstacle KD-tree)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng([int(seed), 1])
        choice = options or self.choices[int(self._rng.integers(len(self.choices)))]
        return self.env.reset(seed=seed, options=choice)

    def step(self, action):
        pose, goal = self.env.pose.copy(), self.env.goal.copy()
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["critic_traj"], info["critic_score"] = self._critic_labels(np.asarray(action, np.float64), pose, goal)
        return obs, reward, terminated, truncated, info

    def _obstacles(self):
        from navcmpo.data.labels import obstacle_tree

        if self._tree[0] is not self.env.geometry:
            self._tree = (self.env.geometry, obstacle_tree(self.env.geometry.points))
        return self._tree[1]

    def _critic_labels(self, traj: np.ndarray, pose: np.ndarray, goal: np.ndarray):
        """(aug+1, W, 3) the executed trajectory then its augmentations, and their critic scores."""
        from navcmpo.data.augment import augment_trajectories
        from navcmpo.data.labels import critic_scores
        from navcmpo.frames import poses_to_world, world_to_robot

        lc, tree = self.cfg.labels, self._obstacles()
        trajs = traj[None]
        if self.aug:
            near = None
            if tree is not None:
                idx = tree.query_ball_point(pose[:2], lc.waypoints * lc.spacing)
                near = world_to_robot(tree.data[idx], pose) if idx else None
            extra = augment_trajectories(traj, self._rng, self.aug, kinds=lc.aug_kinds, rotate_max=lc.rotate_max,
                                         lateral_max=lc.lateral_max, spacing=lc.spacing, obstacles=near)
            trajs = np.concatenate([trajs, extra])
        scores = critic_scores(poses_to_world(trajs, pose), tree, goal, self.d_safe, lc.lambda_c, lc.lambda_g)
        return trajs.astype(np.float32), np.asarray(scores, np.float32)


def _make(cfg, robot: str, choices: list[dict], aug: int) -> TrainEnv:
    return TrainEnv(cfg, robot, choices, aug)


def make_vector_env(cfg, robot: str, choices: list[dict], n: int, asynchronous: bool, aug: int = 0):
    """n TrainEnvs, one process each when `asynchronous`; finished episodes reset in the same step
    (the final observation and info are in info["final_obs"] / info["final_info"])."""
    fns = [functools.partial(_make, cfg, robot, choices, aug) for _ in range(n)]
    mode = gym.vector.AutoresetMode.SAME_STEP
    if asynchronous and n > 1:
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode, context="spawn")
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
