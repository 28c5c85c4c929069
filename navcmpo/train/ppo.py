"""PPO over the MeanFlow chain (DPPO / DMPO): the actor, GAE, reward scaling, the losses.

Notation: B environment steps in a minibatch, S steps per env, E envs,
T chain steps, K = K_ft stochastic (fine-tuned) steps, the last K of T,
W waypoints. One environment step is one action: the chain's last K steps
are K Gaussian "denoising actions", each with its own ratio; they share the
environment step's advantage, discounted over the chain by gamma_den^(T-1-k).

    ChainActor.act(obs, generator, last_turn) -> PlanResult (the executed plan, eval's K candidates, the Chain)
    ChainActor.log_prob(cond, chain) -> (B, K)
    ChainActor.bc_loss(means, ref_cond, chain) -> KL to the frozen Stage 1 chain (nats)
    gae(rewards, values, next_values, terminated, truncated, gamma, lam) -> (advantages, returns)
    policy_loss(logp, logp_old, adv, disc, clip) -> (loss, diagnostics)
"""

from __future__ import annotations

import math

import numpy as np
import torch

from navcmpo.errors import NavcmpoError
from navcmpo.models.generators import Chain
from navcmpo.models.heads import Condition
from navcmpo.models.policy import _tensor


def obs_tensors(obs: dict, device) -> tuple:
    """A batch of NavEnv observations -> (rgb uint8, depth, goal, odom or None, grid or None) tensors on `device`:
    the arguments of NavPolicy.encode and ValueNet."""
    odom = _tensor(obs["odom"], device).float() if "odom" in obs else None
    grid = _tensor(obs["grid"], device).float() if "grid" in obs else None
    return (_tensor(obs["rgb"], device), _tensor(obs["depth"], device).float(), _tensor(obs["goal"], device).float(),
            odom, grid)


def executed_waypoints(cfg, robot) -> int:
    """The waypoints the tracker can reach in one planning interval: the robot's top speed over the
    interval plus the pure-pursuit lookahead, in label spacings (go2 and dingo: 7 of 24)."""
    from navcmpo.sim.control import LOOKAHEAD

    reach = robot.v_max * cfg.sim.plan_interval_s + LOOKAHEAD
    return min(cfg.labels.waypoints, math.ceil(reach / cfg.labels.spacing - 1e-9))


class ChainActor:
    """The planner eval runs, as PPO's action process.

    A rollout step first plans exactly as `eval` does (NavPolicy.plan: K deterministic candidates,
    CGTR, the critic's ranking, the turn hold), then runs the chosen candidate's chain once more
    from the same initial noise with its last K_ft steps Gaussian (std sigma) and CGTR where eval
    applies it: that noisy chain is what the robot executes and what PPO scores, its
    log-probability summed over the waypoints the tracker reaches in the interval. The K ranked
    candidates stay eval's own, so the critic adapts on what it ranks at evaluation. The critic's
    choice is treated as part of the environment (its dependence on the weights is not
    differentiated): the ratio is that of the chosen chain alone, an approximation that ignores
    how moving the generator changes which candidate the critic picks. The frozen reference
    serves BC only.
    """

    def __init__(self, policy, ref, s2cfg, robot=None):
        from navcmpo.methods import resolve_plan
        from navcmpo.sim.robots import get_robot

        plan = resolve_plan(policy.cfg, candidates=s2cfg.candidates)
        if plan["fallback"] is not None:
            raise NavcmpoError("stage 2 does not train NavDP's fallback turn (plan.fallback): set plan.fallback=null")
        self.policy, self.ref = policy, ref
        self.steps, self.candidates = plan["steps"], plan["candidates"]
        self.cgtr = plan["cgtr"] and plan["eta"] > 0
        self.eta, self.delta = plan["eta"], plan["delta"]
        self.k_ft = self.steps if s2cfg.ft_steps is None else min(s2cfg.ft_steps, self.steps)
        self.start = self.steps - self.k_ft
        self.sigma = max(s2cfg.sigma, s2cfg.sigma_min)
        self.noise_clip = s2cfg.noise_clip
        self.clamp = (s2cfg.logprob_min, s2cfg.logprob_max)
        self.radius = get_robot(robot or s2cfg.robot).radius  # the body plan.guard keeps off the grid's obstacles
        self.waypoints = s2cfg.logprob_waypoints or executed_waypoints(policy.cfg, get_robot(robot or s2cfg.robot))

    def draw_noise(self, n: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(noise (n, K, W, C): the candidates' initial states, xi (K_ft, n, W, C): the exploration steps) for n envs."""
        gen, dev = self.policy.generator, self.policy.device
        noise = torch.randn(n, self.candidates, gen.waypoints, gen.channels, device=dev, generator=generator)
        xi = torch.randn(self.k_ft, n, gen.waypoints, gen.channels, device=dev, generator=generator)
        return noise, xi

    @torch.no_grad()
    def act(self, obs: dict, generator: torch.Generator | None = None, last_turn=None, cond=None, noise=None):
        """Plan for E environments: eval's PlanResult (candidates, critic scores, index) with `trajectory` (E, W, 3)
        the explored (executed) version of the chosen candidate and `chain` its Chain over the K_ft stochastic
        steps. `noise`: draw_noise's pair (else drawn from `generator`); row e of a batch plans as env e alone
        with row e of the noise."""
        cond = self.policy.encode_obs(obs) if cond is None else cond
        E = cond.memory.shape[0]
        noise, xi = self.draw_noise(E, generator) if noise is None else noise
        res = self.policy.plan(obs, candidates=self.candidates, last_turn=last_turn, radius=self.radius, cond=cond,
                               noise=noise)
        index = torch.as_tensor(res.index, device=noise.device)
        z, chain = self.explore(cond, noise[torch.arange(E, device=noise.device), index], xi)
        res.trajectory = self.policy.denormalize(z).cpu().numpy()
        res.chain = Chain(chain.states[self.start:], chain.guided, self.start, chain.steps)
        return res

    def explore(self, cond, z0: torch.Tensor, xi: torch.Tensor):
        """The chain from initial states z0 (E, W, C) with the last K_ft steps Gaussian (noise xi) and CGTR
        where eval applies it: (z (E, W, C), the whole Chain)."""
        policy = self.policy
        one = policy.decoder.share(cond, 1)
        guide = None
        if self.cgtr:
            memory = policy.critic_memory(policy.critic_share(cond, 1, one))
            guide = lambda z: policy.cgtr(z, memory, self.eta, self.delta)  # noqa: E731
        return policy.generator.sample(one, self.steps, noise=z0, guide=guide, sigma=self.sigma, stochastic=self.k_ft,
                                       noise_clip=self.noise_clip, step_noise=xi, return_chain=True)

    def step_means(self, cond, chain) -> list[torch.Tensor]:
        """The current network's mean (B, W, C) of each stored stochastic step."""
        return self.policy.generator.step_means(cond, chain)

    def log_prob(self, cond, chain, means=None) -> torch.Tensor:
        """(B, K_ft) log-probability of each stored stochastic step under the current weights, summed over
        the executed waypoints."""
        return self.policy.generator.log_prob(cond, chain, self.sigma, self.clamp, self.waypoints, means)

    def bc_loss(self, means: list[torch.Tensor], ref_cond, chain) -> torch.Tensor:
        """BC as a divergence in the ratio's units: the mean over states of KL(pi_theta || pi_ref) summed over
        the stochastic steps, each step a Gaussian of std sigma around its mean at the stored input (all
        waypoints and channels): sum_j |mu_j - mu_ref_j|^2 / (2 sigma^2), in nats. The frozen Stage 1 policy
        reads its own encoding `ref_cond` of the same observations."""
        with torch.no_grad():
            ref = self.ref.generator.step_means(ref_cond, chain)
        kl = sum((mu - r).pow(2).flatten(1).sum(1) for mu, r in zip(means, ref)) / (2 * self.sigma ** 2)
        return kl.mean()

    def critic_loss(self, cond, z: torch.Tensor, score: torch.Tensor) -> torch.Tensor:
        """MSE of the critic on ranked candidates z (B, K, W, C) against their true scores (B, K).
        A forked critic (its own decoder) learns alone: the encoders' features are held constant here."""
        if self.policy.critic_decoder is not None:
            cond = Condition(cond.memory.detach(), cond.goal.detach())
        B, K = score.shape
        # the memory's keys and values projected once per state for its K candidates (as plan ranks them)
        memory = self.policy.critic_memory(self.policy.critic_share(cond, K))
        pred = self.policy.critic(z.flatten(0, 1), memory)
        return (pred.view(B, K) - score).pow(2).mean()

    def denoise_discount(self, gamma_denoise: float) -> torch.Tensor:
        """(K,) gamma_den^(T-1-k) for the stochastic steps k = T-K .. T-1."""
        k = torch.arange(self.start, self.steps, dtype=torch.float32)
        return gamma_denoise ** (self.steps - 1 - k)


def candidate_subset(z: torch.Tensor, score: torch.Tensor, k: int | None, generator: torch.Generator | None = None):
    """k of each state's candidates, drawn without replacement: z (B, K, W, C), score (B, K) -> (B, k, W, C), (B, k);
    all of them where k is None or >= K. The critic's cost grows with the candidates it reads (stage2.critic_candidates)."""
    if k is None or k >= score.shape[1]:
        return z, score
    pick = torch.rand(score.shape, generator=generator).argsort(-1)[:, :k].to(score.device)
    return torch.take_along_dim(z, pick[:, :, None, None], 1), torch.take_along_dim(score, pick, 1)


def rank_correlation(pred: np.ndarray, true: np.ndarray) -> float:
    """Mean over rows of Spearman's rho between pred and true (rows, K); rows where either is constant skip."""
    from scipy.stats import rankdata

    rp, rt = rankdata(pred, axis=-1), rankdata(true, axis=-1)
    rp, rt = rp - rp.mean(-1, keepdims=True), rt - rt.mean(-1, keepdims=True)
    den = np.sqrt((rp ** 2).sum(-1) * (rt ** 2).sum(-1))
    ok = den > 0
    return float(np.mean((rp * rt).sum(-1)[ok] / den[ok])) if ok.any() else float("nan")


def gae(rewards, values, next_values, terminated, truncated, gamma: float, lam: float):
    """Generalised advantage estimation over (S, E) arrays, reversed in time.

    next_values[s] is V of the state after step s: the final observation where
    the episode was truncated (the time limit: bootstrapped), the next rollout
    state otherwise; ignored where it terminated. An episode end (terminated or
    truncated) stops the recursion. Returns (advantages, returns = adv + values).
    """
    rewards, values, next_values = (np.asarray(a, np.float64) for a in (rewards, values, next_values))
    term = np.asarray(terminated, bool)
    done = term | np.asarray(truncated, bool)
    adv = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1:])
    for s in reversed(range(len(rewards))):
        delta = rewards[s] + gamma * np.where(term[s], 0.0, next_values[s]) - values[s]
        last = delta + gamma * lam * np.where(done[s], 0.0, last)
        adv[s] = last
    return adv, adv + values


class ReturnScaler:
    """Divides rewards by a running std of the per-env discounted return (DPPO's reward scaling).
    With `on` False it passes rewards through unscaled (stage2.reward_scale=false)."""

    def __init__(self, n_envs: int, gamma: float, state: dict | None = None, on: bool = True):
        self.gamma, self.on = gamma, on
        state = state or {"count": 1e-4, "mean": 0.0, "var": 1.0}
        self.count, self.mean, self.var = float(state["count"]), float(state["mean"]), float(state["var"])
        self.ret = np.asarray(state.get("ret", np.zeros(n_envs)), np.float64).copy()

    def state(self) -> dict:
        """The running statistics and each env's running return: what a resumed run continues from."""
        return {"count": self.count, "mean": self.mean, "var": self.var, "ret": self.ret.tolist()}

    def reset(self) -> None:
        self.ret[:] = 0.0

    def __call__(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        if not self.on:
            return np.asarray(reward, np.float64)
        self.ret = self.ret * self.gamma + reward
        self._update(self.ret)
        self.ret[np.asarray(done, bool)] = 0.0
        return reward / math.sqrt(self.var + 1e-8)

    def _update(self, x: np.ndarray) -> None:
        n, m, v = len(x), float(np.mean(x)), float(np.var(x))
        total = self.count + n
        d = m - self.mean
        self.mean += d * n / total
        self.var = (self.var * self.count + v * n + d * d * self.count * n / total) / total
        self.count = total


def policy_loss(logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, disc: torch.Tensor, clip: float):
    """Clipped surrogate over (B, K) ratios with advantages adv (B,) x disc (K,); (loss, diagnostics)."""
    log_ratio = logp - logp_old
    ratio = log_ratio.exp()
    a = adv[:, None] * disc[None, :]
    loss = torch.max(-a * ratio, -a * ratio.clamp(1 - clip, 1 + clip)).mean()
    with torch.no_grad():
        diag = {"approx_kl": float(((ratio - 1) - log_ratio).mean()),
                "clipfrac": float(((ratio - 1).abs() > clip).float().mean()),
                "ratio_min": float(ratio.min()), "ratio_mean": float(ratio.mean()), "ratio_max": float(ratio.max()),
                "logp_new_min": float(logp.min()), "logp_new_max": float(logp.max())}
    return loss, diag


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    """1 - Var(target - pred) / Var(target); nan when the target is constant."""
    var = float(np.var(target))
    return float("nan") if var == 0 else 1.0 - float(np.var(target - pred)) / var
