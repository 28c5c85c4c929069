"""The navigation policy: encoders + fusion + shared decoder + heads + a generator.

    policy.compute_loss(batch) -> (loss, terms)      paper eq. Stage1
    policy.plan(obs, ...) -> PlanResult               K candidates, T steps, CGTR, critic ranking

The network works on normalised per-step deltas x = (delta - mean) / std
(statistics of the training store, saved with the checkpoint); waypoints
are recovered with a cumulative sum. Nothing here branches on the method:
the generator object (and the config's defaults) is what differs.

Shapes: B environments / batch, K candidates, A augmentations, W = 24
waypoints, N history frames, H x W pixels, Q queries, D width.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from navcmpo.methods import resolve_plan
from navcmpo.models.generators import cuda_sync, make_generator
from navcmpo.models.heads import (
    AuxGoalHead,
    Condition,
    GoalEmbedding,
    ObservationEncoder,
    OPPHead,
    TrajectoryDecoder,
)


@dataclass
class PlanResult:
    trajectory: np.ndarray  # (B, W, 3) the chosen candidate, robot frame
    candidates: np.ndarray  # (B, K, W, 3)
    scores: np.ndarray  # (B, K) critic scores
    timings_ms: dict = field(default_factory=dict)  # encode, generate, cgtr, rank, generate_steps


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _check_stats(stats: dict) -> tuple[list, list]:
    try:
        mean, std = [float(x) for x in stats["delta_mean"]], [float(x) for x in stats["delta_std"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"stats need delta_mean and delta_std (3 numbers each), got {stats!r}") from exc
    if len(mean) != 3 or len(std) != 3:
        raise ValueError(f"stats need delta_mean and delta_std of length 3, got {stats!r}")
    return mean, std


class NavPolicy(nn.Module):
    def __init__(self, cfg, stats: dict):
        super().__init__()
        self.cfg = cfg
        mean, std = _check_stats(stats)
        self.stats = {"delta_mean": mean, "delta_std": std}
        d, W = cfg.model.d_model, cfg.labels.waypoints
        self.generator = make_generator(cfg.generator, self._velocity, W)
        self.obs_encoder = ObservationEncoder(cfg)
        self.goal_embed = GoalEmbedding(d)
        self.decoder = TrajectoryDecoder(cfg.model, self.generator.n_times, W)
        self.opp_head = OPPHead(d, cfg.labels.opp_sectors)
        self.aux_head = AuxGoalHead(d)
        self.register_buffer("delta_mean", torch.tensor(mean, dtype=torch.float32))
        # a constant dimension (e.g. no turning in a tiny store) must not divide by zero
        self.register_buffer("delta_std", torch.tensor(std, dtype=torch.float32).clamp_min(1e-4))
        s1 = cfg.stage1
        self.use_opp = s1.opp if s1.opp is not None else cfg.generator.spec.opp

    @property
    def device(self) -> torch.device:
        return self.delta_mean.device

    def _velocity(self, z, times, cond):
        return self.decoder.velocity(z, times, cond)

    # ---- normalisation -------------------------------------------------
    def normalize(self, traj: torch.Tensor) -> torch.Tensor:
        """(..., W, 3) robot-frame waypoints -> normalised per-step deltas (..., W, 3)."""
        prev = torch.cat([torch.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], dim=-2)
        d = traj - prev
        d = torch.cat([d[..., :2], _wrap(d[..., 2:])], dim=-1)
        return (d - self.delta_mean) / self.delta_std

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        """Normalised deltas (..., W, 3) -> waypoints (..., W, 3), yaw wrapped to [-pi, pi)."""
        traj = (z * self.delta_std + self.delta_mean).cumsum(-2)
        return torch.cat([traj[..., :2], _wrap(traj[..., 2:])], dim=-1)

    # ---- networks --------------------------------------------------------
    def encode(self, rgb: torch.Tensor, depth: torch.Tensor, goal: torch.Tensor) -> Condition:
        """rgb (B, N, H, W, 3) uint8, depth (B, H, W), goal (B, 2) -> Condition."""
        return Condition(self.obs_encoder(rgb, depth), self.goal_embed(goal))

    def critic_memory(self, cond: Condition) -> torch.Tensor:
        """What the critic attends to: h and, unless an old checkpoint says otherwise, the goal token.

        NavDP's critic sees h only, but NavCMPO's score has a goal-progress term, which a
        goal-blind critic could only learn as an average over goals.
        """
        return torch.cat([cond.goal, cond.memory], 1) if self.cfg.model.critic_goal else cond.memory

    def critic(self, z: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """Normalised trajectories z (B, W, 3) with critic memory (B, M, D) -> scores (B,)."""
        return self.decoder.critic(z, memory)

    # ---- training --------------------------------------------------------
    def compute_loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """Paper eq. Stage1 on a batch of NavDataset items (tensors with a leading batch dim)."""
        s1 = self.cfg.stage1
        cond = self.encode(batch["rgb"], batch["depth"], batch["goal"])
        x0 = self.normalize(batch["traj"].float())
        gen, terms = self.generator.loss(x0, cond)
        total = s1.w_gen * gen
        terms["gen"] = gen.item()
        if self.use_opp:
            opp = F.smooth_l1_loss(self.opp_head(cond.pooled), batch["opp"].float())
            total = total + s1.w_opp * opp
            terms["opp"] = opp.item()
        critic = self._critic_loss(x0, batch, cond)
        # the goal in units of the 10 m clip: metres squared would dominate the total loss and the grad clip
        aux = F.mse_loss(self.aux_head(cond.goal), GoalEmbedding.clip(batch["goal"]) / GoalEmbedding.LIMIT)
        total = total + s1.w_critic * critic + s1.w_aux * aux
        terms.update(critic=critic.item(), aux=aux.item(), loss=total.item())
        return total, terms

    def _critic_loss(self, x0, batch, cond) -> torch.Tensor:
        """MSE of the critic on the expert and the A augmented trajectories (paper eq. critic loss)."""
        aug = batch.get("traj_aug")
        B = x0.shape[0]
        z = x0[:, None] if aug is None or aug.shape[1] == 0 else torch.cat([x0[:, None], self.normalize(aug.float())], 1)
        n = z.shape[1]
        scores = self.critic(z.flatten(0, 1), self.critic_memory(cond).repeat_interleave(n, 0)).view(B, n)
        loss = F.mse_loss(scores[:, 0], batch["critic_expert"].float())
        if n > 1:
            loss = loss + F.mse_loss(scores[:, 1:], batch["critic_aug"].float())
        return loss

    # ---- inference -------------------------------------------------------
    def cgtr(self, z: torch.Tensor, memory: torch.Tensor, eta: float, delta: float) -> torch.Tensor:
        """z <- z + eta * clip(grad_z C(z, h), delta), the clip on each candidate's L2 norm. z (B, W, 3)."""
        with torch.enable_grad():
            zz = z.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.critic(zz, memory).sum(), zz)
        norm = grad.flatten(1).norm(dim=1).clamp_min(1e-12)
        scale = (delta / norm).clamp(max=1.0)[:, None, None]
        return z + eta * grad * scale

    @torch.no_grad()
    def plan(self, obs: dict, candidates=None, steps=None, cgtr=None, eta=None, delta=None,
             profile: bool = False, seed: int | None = None) -> PlanResult:
        """Plan for B environments at once: encode once, K candidates each, T steps, CGTR, rank.

        CGTR is applied once, to the state entering the last step (the output of
        the penultimate step); with T = 1 that is the noise before the single step.
        `seed` makes the noise reproducible (else the global torch RNG).
        """
        dev = self.device
        res = resolve_plan(self.cfg, steps, candidates, cgtr, eta, delta)
        K, T, use_cgtr, eta, delta = res["candidates"], res["steps"], res["cgtr"], res["eta"], res["delta"]
        was_training = self.training
        self.eval()
        gen = torch.Generator(device=dev).manual_seed(seed) if seed is not None else None
        timings: dict = {"generate_steps": []}
        clock = _Clock(dev, profile)

        rgb, depth, goal = (_tensor(obs[k], dev) for k in ("rgb", "depth", "goal"))
        cond = self.encode(rgb, depth, goal)
        timings["encode"] = clock.lap()
        B = rgb.shape[0]
        cond_k = cond.repeat(K)
        critic_mem = self.critic_memory(cond_k)
        cgtr_ms = [0.0]

        def guide(z):
            t0 = clock.now()
            out = self.cgtr(z, critic_mem, eta, delta)
            cgtr_ms[0] = clock.since(t0)
            return out

        z = self.generator.sample(cond_k, T, guide=guide if use_cgtr else None, generator=gen,
                                  step_times=timings["generate_steps"] if profile else None)
        total = clock.lap()
        timings["cgtr"] = cgtr_ms[0]
        timings["generate"] = total - cgtr_ms[0]
        scores = self.critic(z, critic_mem).view(B, K)
        cands = self.denormalize(z).view(B, K, *z.shape[1:])
        best = cands[torch.arange(B, device=dev), scores.argmax(1)]
        timings["rank"] = clock.lap()
        self.train(was_training)
        return PlanResult(best.cpu().numpy(), cands.cpu().numpy(), scores.cpu().numpy(), timings if profile else {})


def _tensor(x, device) -> torch.Tensor:
    """numpy (possibly read-only, e.g. from a simulator buffer) or torch -> a tensor on `device`."""
    if torch.is_tensor(x):
        return x.to(device)
    x = np.asarray(x)
    return torch.from_numpy(x if x.flags.writeable else x.copy()).to(device)


class _Clock:
    """Wall-clock laps in ms, synchronising CUDA first so GPU work is counted where it happens."""

    def __init__(self, device: torch.device, on: bool):
        self.device, self.on = device, on
        self.last = self.now()

    def now(self) -> float:
        if self.on:
            cuda_sync(self.device)
        return time.perf_counter()

    def since(self, t0: float) -> float:
        return 1000.0 * (self.now() - t0)

    def lap(self) -> float:
        t = self.now()
        ms, self.last = 1000.0 * (t - self.last), t
        return ms


def build_policy(cfg, stats: dict) -> NavPolicy:
    """A fresh policy for `cfg` with the dataset's delta statistics {"delta_mean", "delta_std"}."""
    return NavPolicy(cfg, stats)
