"""Stage 2 training environments: NavEnv over a pool of training scenes, vectorised.

    make_vector_env(cfg, robot, choices, n, asynchronous) -> gymnasium VectorEnv

Every episode of a `TrainEnv` starts in one of `choices` (NavEnv reset
options: a generated scene `{"scene": (family, seed)}` where NavEnv samples
start and goal, or a fixed `{"spec", "start", "goal"}`), the env's own share
of them in turn, from a seed of its own, so a vector env reset with seeds
replays the same episodes and `snapshot` / `restore` carry one across a resume.
The action is (1+K, W, 3): the executed trajectory, then the K candidates it
was ranked among (robot frame at the pose the step starts from); the env drives
the first and labels the K with their true critic scores from the scene's
geometry (`navcmpo.data.labels.critic_scores`, the function that made the Stage
1 labels, with this robot's d_safe = its radius + labels.safety_margin, not the
one the checkpoint was trained for), computed in the env's process:
info["candidate_scores"] (K,).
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


def episode_seed(base: int, episode: int) -> int:
    """The seed of an env's episode `episode` since it was reset with seed `base`."""
    return int(np.random.SeedSequence([_TAG, int(base), int(episode)]).generate_state(1)[0]) & 0x7FFF_FFFF


class TrainEnv(gym.Wrapper):
    """NavEnv over the training scene pool, every episode seeded from (the env's reset seed, its episode
    count) and placed in scene (index + episode * n_envs) of `choices`: with as many envs as scenes each env
    keeps one scene, so every iteration visits every scene; with fewer each env cycles through its share.
    An episode is then a function of its seed and the actions driven, which is what `snapshot` keeps and
    `restore` replays: a resumed run continues every env's episode exactly where it was."""

    def __init__(self, cfg, robot: str, choices: list[dict], candidates: int = 1, index: int = 0, n_envs: int = 1):
        from navcmpo.sim.env import NavEnv

        first = choices[index % len(choices)].get("scene", ("cluttered-easy", 0))
        super().__init__(NavEnv(cfg, robot=robot, family=first[0], scene_seed=first[1]))
        self.choices, self.cfg = list(choices), cfg
        self.index, self.n_envs = int(index), int(n_envs)
        self.d_safe = self.env.d_safe  # the adapted-to robot's, whatever radius the Stage 1 labels used
        w = self.env.action_space.shape
        self.action_space = gym.spaces.Box(-10.0, 10.0, (1 + int(candidates), *w), np.float32)
        self._base, self._episode, self._actions = 0, -1, []
        self._tree = (None, None)  # (geometry, its obstacle KD-tree)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._base, self._episode = int(seed), -1
        self._episode += 1
        self._actions = []
        choice = options or self.choices[(self.index + self._episode * self.n_envs) % len(self.choices)]
        return self.env.reset(seed=episode_seed(self._base, self._episode), options=choice)

    def step(self, action):
        action = np.asarray(action, np.float64)
        pose, goal = self.env.pose.copy(), self.env.goal.copy()
        self._actions.append(action[0].astype(np.float32))
        obs, reward, terminated, truncated, info = self.env.step(action[0])
        info["candidate_scores"] = self.true_scores(action[1:], pose, goal)
        return obs, reward, terminated, truncated, info

    def snapshot(self) -> dict:
        """This env's episode as data: its reset seed, its episode count and the trajectories driven in it."""
        W = self.env.action_space.shape
        actions = np.stack(self._actions) if self._actions else np.zeros((0, *W), np.float32)
        return {"base": self._base, "episode": self._episode, "actions": actions}

    def restore(self, snapshots: list[dict]):
        """Replay snapshots[self.index] (one per env of the vector): the same episode, at the same step;
        returns its observation."""
        snap = snapshots[self.index]
        self._base, self._episode = int(snap["base"]), int(snap["episode"]) - 1
        obs, _ = self.reset()
        for a in np.asarray(snap["actions"], np.float32):
            self._actions.append(a)
            obs, _, terminated, truncated, _ = self.env.step(a.astype(np.float64))
            if terminated or truncated:
                raise RuntimeError("an env snapshot's episode ended while it was replayed: the simulator is not "
                                   "deterministic here")
        return obs

    def _obstacles(self):
        from navcmpo.data.labels import obstacle_tree

        if self._tree[0] is not self.env.geometry:
            self._tree = (self.env.geometry, obstacle_tree(self.env.geometry.points))
        return self._tree[1]

    def true_scores(self, trajs: np.ndarray, pose: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(K,) critic scores of robot-frame trajectories (K, W, 3) planned at `pose` towards `goal`."""
        from navcmpo.data.labels import critic_scores
        from navcmpo.frames import poses_to_world

        lc = self.cfg.labels
        return np.asarray(critic_scores(poses_to_world(trajs, pose), self._obstacles(), goal, self.d_safe,
                                        lc.lambda_c, lc.lambda_g), np.float32)


def _make(cfg, robot: str, choices: list[dict], candidates: int, index: int, n_envs: int) -> TrainEnv:
    return TrainEnv(cfg, robot, choices, candidates, index, n_envs)


def make_vector_env(cfg, robot: str, choices: list[dict], n: int, asynchronous: bool, candidates: int = 1):
    """n TrainEnvs (actions of 1 + `candidates` trajectories), one process each when `asynchronous`; finished
    episodes reset in the same step (the final observation and info are in info["final_obs"] / info["final_info"])."""
    fns = [functools.partial(_make, cfg, robot, choices, candidates, i, n) for i in range(n)]
    mode = gym.vector.AutoresetMode.SAME_STEP
    if asynchronous and n > 1:
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode, context="spawn")
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
