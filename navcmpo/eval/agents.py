"""Agents the benchmark drives: `expert`, `straight` and a checkpoint's NavPolicy.

An agent has `reset(seed)` (called at the start of every episode) and
`act(obs, env) -> (W,3)` float32 robot-frame trajectory (W = env's action length). `last_ms` is the
wall time of the latest `act` (the planning latency of that step).
The observation history (the last N RGB frames) is kept by NavEnv and reset
with the episode, so a policy agent plans on `obs` as it comes.
"""

from __future__ import annotations

import abc
import time
from pathlib import Path

import numpy as np

from navcmpo.errors import NavcmpoError

REFERENCE_AGENTS = ("expert", "straight")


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
    """Drives straight at the goal, blind to obstacles: the benchmark's floor."""

    name = "straight"

    def _plan(self, obs: dict, env) -> np.ndarray:
        from navcmpo.sim.expert import straight_trajectory

        lc = env.cfg.labels
        return straight_trajectory(np.asarray(obs["goal"], dtype=np.float64).reshape(2), lc.spacing, lc.waypoints)


class PolicyAgent(Agent):
    """A NavPolicy (any method): plans on a batch of one; `plan` = keyword overrides for NavPolicy.plan."""

    def __init__(self, policy, plan: dict | None = None, name: str = "policy", method: str | None = None) -> None:
        super().__init__()
        self.policy = policy
        self.plan = {k: v for k, v in (plan or {}).items() if v is not None}
        self.name = name
        self.method = method
        self.seed, self.step = None, 0

    def reset(self, seed: int | None = None) -> None:
        self.seed, self.step = seed, 0

    def _plan(self, obs: dict, env) -> np.ndarray:
        import torch

        batch = {"rgb": obs["rgb"][None], "depth": obs["depth"][None], "goal": np.asarray(obs["goal"], np.float32)[None]}
        # The noise of step i of an episode comes from (episode seed, i): an episode's result does not
        # depend on the worker it ran in nor on the episodes before it.
        seed = None if self.seed is None else int(np.random.SeedSequence([self.seed, self.step]).generate_state(1)[0])
        self.step += 1
        with torch.no_grad():
            result = self.policy.plan(batch, seed=seed, **self.plan)
        return np.asarray(result.trajectory)[0]


def is_checkpoint_spec(spec: str) -> bool:
    return spec not in REFERENCE_AGENTS


def load_agent(spec: str, cfg=None, plan: dict | None = None) -> tuple[Agent, object | None]:
    """`expert`, `straight` or a checkpoint directory -> (agent, checkpoint config or None).

    A path that is not a checkpoint gives one line naming what is missing (from load_policy).
    """
    if spec == "expert":
        return ExpertAgent(), None
    if spec == "straight":
        return StraightAgent(), None
    path = Path(spec)
    if not path.exists():
        raise NavcmpoError(f"--policy {spec}: no such checkpoint directory; pass a checkpoint dir, expert or straight")
    if not path.is_dir():
        raise NavcmpoError(f"--policy {spec}: not a directory; pass a checkpoint dir, expert or straight")
    from navcmpo.models.checkpoint import load_policy

    policy, ckpt_cfg = load_policy(path, device="cpu")
    policy.eval()
    return PolicyAgent(policy, plan, name=str(path), method=ckpt_cfg.generator.method), ckpt_cfg
