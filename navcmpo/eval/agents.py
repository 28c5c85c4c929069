"""Agents the benchmark drives: `expert`, `straight`, `random-turn`, a checkpoint's NavPolicy, a planning server
(http_agent.py).

An agent has `reset(seed)` (called at the start of every episode) and
`act(obs, env) -> (W,3)` float32 robot-frame trajectory (W = env's action length). `last_ms` is the
wall time of the latest `act` (the planning latency of that step).
The observation history (the last N RGB frames) is kept by NavEnv and reset
with the episode, so a policy agent plans on `obs` as it comes.
"""

from __future__ import annotations

import abc
import time

import numpy as np


REFERENCE_AGENTS = ("expert", "straight", "random-turn")


class Agent(abc.ABC):
    name = "agent"
    method: str | None = None

    def __init__(self) -> None:
        self.last_ms = 0.0

    def reset(self, seed: int | None = None) -> None:
        """Start of an episode; `seed` fixes the agent's sampling noise for it."""

    def act(self, obs: dict, env) -> np.ndarray:
        t0 = time.perf_counter()
        traj = np.asarray(self._plan(obs, env), dtype=np.float32).reshape(env.action_space.shape)
        self.last_ms = 1e3 * (time.perf_counter() - t0)
        return traj

    @abc.abstractmethod
    def _plan(self, obs: dict, env) -> np.ndarray:
        """The (W, 3) robot-frame trajectory for `obs`, defined by each agent."""


class ExpertAgent(Agent):
    """The privileged planner (geodesic field on the true map): the benchmark's upper bound."""

    name = "expert"

    def _plan(self, obs: dict, env) -> np.ndarray:
        return env.expert_action()


class StraightAgent(Agent):
    """Drives straight at the goal, blind to obstacles: the benchmark's floor (without a goal: straight ahead)."""

    name = "straight"

    def _plan(self, obs: dict, env) -> np.ndarray:
        from navcmpo.sim.expert import straight_trajectory

        lc = env.cfg.labels
        return straight_trajectory(np.asarray(obs["goal"], dtype=np.float64).reshape(2), lc.spacing, lc.waypoints)


class RandomTurnAgent(Agent):
    """`straight` that turns away from what its depth camera shows ahead: where a depth reading at obstacle
    height (sim.memory_heights) lies within AHEAD_M of the body's front, in a corridor as wide as the body,
    it turns on the spot to a side drawn at random (seeded per episode) and keeps that side until the way
    ahead is clear. The reactive baseline of the no-goal task; on point goals a goal-seeking bug algorithm."""

    name = "random-turn"
    AHEAD_M = 0.5  # look-ahead beyond the body's radius
    MARGIN_M = 0.05  # corridor half-width beyond the body's radius

    def __init__(self) -> None:
        super().__init__()
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.side = 0  # 0: not turning; 1 left, -1 right
        self.camera = None

    def blocked(self, depth: np.ndarray, env) -> bool:
        from navcmpo.sim.memory import DepthCamera, back_project

        if self.camera is None:
            self.camera = DepthCamera.of(env.robot, *depth.shape)
        pts = back_project(depth, self.camera, env.cfg.sim)
        r, (low, high) = env.robot.radius, env.cfg.sim.memory_heights
        near = ((pts[:, 0] > 0) & (pts[:, 0] < r + self.AHEAD_M) & (np.abs(pts[:, 1]) < r + self.MARGIN_M)
                & (pts[:, 2] >= low) & (pts[:, 2] <= high))
        return bool(near.any())

    def _plan(self, obs: dict, env) -> np.ndarray:
        from navcmpo.sim.expert import straight_trajectory, turn_trajectory

        lc = env.cfg.labels
        if not self.blocked(obs["depth"], env):
            self.side = 0
            return straight_trajectory(np.asarray(obs["goal"], dtype=np.float64).reshape(2), lc.spacing, lc.waypoints)
        if self.side == 0:
            self.side = 1 if self.rng.random() < 0.5 else -1
        return turn_trajectory(self.side, lc.spacing, lc.waypoints)


ODOMETRY_MODES = ("true", "estimated", "none")


class PolicyAgent(Agent):
    """A NavPolicy (any method): plans on a batch of one; `plan` = keyword overrides for NavPolicy.plan.

    `odometry` (cfg.eval.odometry), for a policy that reads odometry: "true" plans on the env's poses,
    "estimated" on poses dead-reckoned along its own executed plans (PlanOdometry, as `navcmpo serve` does
    for a client that sends no pose_data), "none" on a robot that seems to stand still (zeros). A policy that
    reads the local grid (sim.memory) gets it built on the same poses."""

    def __init__(self, policy, plan: dict | None = None, name: str = "policy", method: str | None = None,
                 odometry: str = "true") -> None:
        super().__init__()
        from navcmpo.methods import resolve_plan

        self.policy = policy
        self.plan = {k: v for k, v in (plan or {}).items() if v is not None}
        resolve_plan(policy.cfg, **self.plan)  # out-of-range settings: one line now, not an error per episode
        if odometry not in ODOMETRY_MODES:
            raise ValueError(f"odometry {odometry!r}; valid: {', '.join(ODOMETRY_MODES)}")
        self.name = name
        self.method = method
        self.odometry = odometry
        self.seed, self.step, self.turn = None, 0, 0
        self.odo = None  # PlanOdometry of the episode (odometry "estimated" or "none")
        self.memory = None  # its DepthMemory where the policy reads the local grid
        self.last_result = None  # the latest PlanResult (candidates and scores), for diagnostics
        self.details = False  # PlanResult.details (OPP, CGTR) too: set while an episode is recorded

    def reset(self, seed: int | None = None) -> None:
        self.seed, self.step, self.turn, self.odo, self.memory = seed, 0, 0, None, None

    def _odom(self, obs: dict, env) -> dict:
        """obs with `odom` and `grid` as this agent's odometry mode sees them: the grid (sim.memory) places
        the episode's depth frames with the same poses as `odom` (none: all where the robot stands now)."""
        if ("odom" not in obs and "grid" not in obs) or self.odometry == "true":
            return obs
        if self.odo is None:
            from navcmpo.sim.history import PlanOdometry
            from navcmpo.sim.memory import DepthCamera, DepthMemory

            self.odo = PlanOdometry(max(env.cfg.sim.odometry, 1), env.robot, env.cfg.sim)
            self.memory = DepthMemory(env.cfg.sim, DepthCamera.of(env.robot, *obs["depth"].shape)) \
                if "grid" in obs else None
        odom = self.odo.observe()
        out = dict(obs)
        if "odom" in obs:
            out["odom"] = odom if self.odometry == "estimated" else np.zeros_like(obs["odom"])
        if self.memory is not None:
            out["grid"] = self.memory.push(obs["depth"], self.odo.pose if self.odometry == "estimated" else np.zeros(3))
        return out

    def _plan(self, obs: dict, env) -> np.ndarray:
        import torch

        from navcmpo.models.policy import batch_of_one
        from navcmpo.sim.control import turn_side

        seed = step_seed(self.seed, self.step)
        self.step += 1
        with torch.no_grad():
            self.last_result = self.policy.plan(batch_of_one(self._odom(obs, env)), seed=seed, last_turn=[self.turn],
                                                radius=env.robot.radius, details=self.details, **self.plan)
        traj = self._pick(self.last_result, env)
        self.turn = int(turn_side(traj))  # the plan's hysteresis (plan.hold_turn) reads it next step
        if self.odo is not None:
            self.odo.executed(traj)
        return traj

    def _pick(self, result, env) -> np.ndarray:
        """The (W, 3) trajectory executed from a PlanResult: the policy's choice (a diagnostic may rank the
        candidates otherwise; benchmarks/bench_ranking.py)."""
        return np.asarray(result.trajectory)[0]


def step_seed(episode_seed: int | None, step: int) -> int | None:
    """The noise seed of step i of an episode, from (episode seed, i): an episode's result does not
    depend on the worker it ran in nor on the episodes before it."""
    return None if episode_seed is None else int(np.random.SeedSequence([episode_seed, step]).generate_state(1)[0])
