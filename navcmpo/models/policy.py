"""The navigation policy: encoders + fusion + shared decoder + heads + a generator.

    policy.compute_loss(batch) -> (loss, terms)      paper eq. Stage1
    policy.plan(obs, ...) -> PlanResult               K candidates, T steps, CGTR, critic ranking

The network works on a trajectory representation z (navcmpo.models.trajectory:
scaled XY deltas by default, pooled-statistics deltas for older checkpoints);
waypoints are recovered with a cumulative sum. Nothing here branches on the method:
the generator object (and the config's defaults) is what differs.

Shapes: B environments / batch, K candidates, A augmentations, W = 24
waypoints, C channels of z, N history frames, H x W pixels, Q queries, D width.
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
from navcmpo.models import trajectory
from navcmpo.models.generators import cuda_sync, make_generator
from navcmpo.models.heads import (
    AuxGoalHead,
    Condition,
    GoalEmbedding,
    ImageGoalEncoder,
    ObservationEncoder,
    OPPHead,
    PixelGoalEncoder,
    TrajectoryDecoder,
    given_goal_rows,
)


# NavPolicy.encode's arguments, in order, as observation dicts name them (`odom` only with sim.odometry,
# `grid` only with sim.memory, `goal_image` only for image goals, `goal_pixel` only for pixel goals)
INPUT_KEYS = ("rgb", "depth", "goal", "odom", "grid", "goal_image", "goal_pixel")
# the goal kinds given instead of a point goal: the observation key, the policy's encoder, the kinds to train
GIVEN_GOALS = {"image": ("goal_image", "image_goal_enc", "[point, none, image]"),
               "pixel": ("goal_pixel", "pixel_goal_enc", "[point, none, pixel]")}


@dataclass
class PlanResult:
    trajectory: np.ndarray  # (B, W, 3) the chosen candidate, robot frame
    candidates: np.ndarray  # (B, K, W, 3)
    scores: np.ndarray  # (B, K) critic scores
    timings_ms: dict = field(default_factory=dict)  # encode, generate, cgtr, rank, generate_steps
    fallback: np.ndarray | None = None  # (B,) bool: the robot turns in place (best score below plan.fallback)
    index: np.ndarray | None = None  # (B,) the chosen candidate of each environment
    chain: object = None  # with return_chain: the generators.Chain of the chosen candidates (Stage 2's action)
    # with details (recordings, navcmpo.eval.recording): "opp" (B, S) metres where the policy trains OPP, and
    # where CGTR ran "cgtr_before" / "cgtr_after" (B, K, W, 3), the state it refined decoded to waypoints
    details: dict | None = None


def turn_in_place(goal: torch.Tensor, waypoints: int, spacing: float = 0.1,
                  plans: torch.Tensor | None = None) -> torch.Tensor:
    """(B, 2) goals -> (B, W, 3) waypoints straight out to the goal's side: the tracker turns on the spot
    (the target is beyond its turn-in-place angle) for the planning interval. Without a goal (NaN) the side
    the plan (B, W, 3) `plans` leans to (its mean y, NavDP's server rule), else the left."""
    y = goal[:, 1]
    if plans is not None:
        y = torch.where(torch.isnan(y), plans[..., 1].mean(1).to(y.dtype), y)
    side = torch.where(torch.isnan(y) | (y >= 0), 1.0, -1.0)[:, None]
    s = spacing * torch.arange(1, waypoints + 1, device=goal.device, dtype=goal.dtype)[None]
    y = side * s
    return torch.stack([torch.zeros_like(y), y, (side * math.pi / 2).expand_as(y)], dim=-1)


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
        self.representation = cfg.model.trajectory
        self.scale = 1.0 / cfg.labels.spacing
        channels = trajectory.channels(self.representation)
        self.generator = make_generator(cfg.generator, self._velocity, W, channels)
        self.obs_encoder = ObservationEncoder(cfg)
        self.goal_embed = GoalEmbedding(d, cfg.sim.odometry, nogoal="none" in cfg.model.goal_kinds)
        kinds = cfg.model.goal_kinds
        self.image_goal_enc = ImageGoalEncoder(d, cfg.model.encoder_width) if "image" in kinds else None
        self.pixel_goal_enc = PixelGoalEncoder(d, cfg.model.encoder_width, cfg.sim.depth_max) \
            if "pixel" in kinds else None
        self.decoder = TrajectoryDecoder(cfg.model, self.generator.n_times, W, channels)
        # NavDP's critic shares the generator's decoder; a forked critic (Stage 2) has its own copy
        self.critic_decoder = TrajectoryDecoder(cfg.model, self.generator.n_times, W, channels) \
            if cfg.model.critic_fork else None
        self.opp_head = OPPHead(d, cfg.labels.opp_sectors)
        self.aux_head = AuxGoalHead(d)
        # the store's statistics (used by pooled_deltas only; kept in every checkpoint's state dict)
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
        """(..., W, 3) robot-frame waypoints -> z (..., W, C)."""
        return trajectory.encode(traj, self.representation, self.scale, self.delta_mean, self.delta_std)

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        """z (..., W, C) -> waypoints (..., W, 3), yaw wrapped to [-pi, pi)."""
        return trajectory.decode(z, self.representation, self.scale, self.delta_mean, self.delta_std)

    # ---- networks --------------------------------------------------------
    def encode(self, rgb: torch.Tensor, depth: torch.Tensor, goal: torch.Tensor,
               odom: torch.Tensor | None = None, grid: torch.Tensor | None = None,
               goal_image: torch.Tensor | None = None, goal_pixel: torch.Tensor | None = None) -> Condition:
        """rgb (B, N, H, W, 3) uint8, depth (B, H, W), goal (B, 2), odom (B, P, 3) where sim.odometry = P > 0,
        grid (B, 2, G, G) where sim.memory > 0, goal_image (B, H, W, 3) for image goals (uint8, or float with
        NaN in the items without one: heads.given_goal_rows), goal_pixel (B, 2) for pixel goals (u, v of the
        current frame, NaN in the items without one) -> Condition. An item's goal is its point where given, else
        its goal image or pixel where given, else none."""
        given = []  # (token, mask) of each goal kind given instead of a point: read with the newest RGB, or depth
        if goal_image is not None:
            given.append(self._given_goal("image", goal_image, goal, rgb[:, -1]))
        if goal_pixel is not None:
            given.append(self._given_goal("pixel", goal_pixel, goal, depth))
        return Condition(self.obs_encoder(rgb, depth, grid), self.goal_embed(goal, odom, tuple(given)))

    def _given_goal(self, kind: str, value: torch.Tensor, goal: torch.Tensor, frame: torch.Tensor):
        """(the goal token of an image or pixel goal (B, D), (B,) the items that take it)."""
        encoder = getattr(self, GIVEN_GOALS[kind][1])
        if encoder is None:
            raise ValueError(not_trained(kind, self.cfg.model.goal_kinds))
        value, mask = given_goal_rows(value, goal)
        return encoder(value, frame), mask

    def encode_obs(self, obs: dict) -> Condition:
        """encode() of a batched observation dict (numpy or torch): its INPUT_KEYS, odom and grid where present."""
        return self.encode(*(_tensor(obs[k], self.device) if obs.get(k) is not None else None for k in INPUT_KEYS))

    def critic_memory(self, cond: Condition) -> torch.Tensor:
        """What the critic attends to: h and, unless an old checkpoint says otherwise, the goal token.

        NavDP's critic sees h only, but NavCMPO's score has a goal-progress term, which a
        goal-blind critic could only learn as an average over goals.
        """
        if cond.shared is not None:
            return cond.shared if self.cfg.model.critic_goal else cond.shared.without_goal()
        return torch.cat([cond.goal, cond.memory], 1) if self.cfg.model.critic_goal else cond.memory

    def critic(self, z: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """Trajectories z (B, W, C) with critic memory (B, M, D) or a SharedMemory -> scores (B,)."""
        return self._critic_decoder.critic(z, memory)

    @property
    def _critic_decoder(self) -> TrajectoryDecoder:
        return self.decoder if self.critic_decoder is None else self.critic_decoder

    def critic_share(self, cond: Condition, k: int, generator_share: Condition | None = None) -> Condition:
        """`cond` for k candidates each with the critic's SharedMemory: the generator's (`generator_share`, or
        projected here) unless the critic has its own decoder, whose projections it then needs."""
        if self.critic_decoder is not None:
            return self.critic_decoder.share(cond, k)
        return generator_share if generator_share is not None else self.decoder.share(cond, k)

    def fork_critic(self) -> None:
        """Give the critic a decoder of its own, a copy of the shared one (scores unchanged)."""
        import copy

        if self.critic_decoder is None:
            self.critic_decoder = copy.deepcopy(self.decoder)
            self.cfg = self.cfg.model_copy(update={"model": self.cfg.model.model_copy(update={"critic_fork": True})})

    # ---- training --------------------------------------------------------
    def compute_loss(self, batch: dict, scorer=None) -> tuple[torch.Tensor, dict]:
        """Paper eq. Stage1 on a batch of NavDataset items (tensors with a leading batch dim).

        `scorer` (navcmpo.train.critic_targets.TrueScorer): with stage1.critic_samples > 0 the critic
        also learns the true scores of the generator's own samples of this batch.
        """
        s1 = self.cfg.stage1
        cond = self.encode_obs(batch)
        x0 = self.normalize(batch["traj"].float())
        gen, terms = self.generator.loss(x0, cond)
        total = s1.w_gen * gen
        terms["gen"] = gen.item()
        if self.use_opp:
            opp = F.smooth_l1_loss(self.opp_head(cond.pooled), batch["opp"].float())
            total = total + s1.w_opp * opp
            terms["opp"] = opp.item()
        critic = self.critic_loss(x0, batch, cond)
        if scorer is not None and s1.critic_samples > 0:
            sampled = self._sampled_critic_loss(batch, cond, scorer)
            critic = critic + sampled
            terms["critic_samples"] = sampled.item()
        # the goal in units of the 10 m clip: metres squared would dominate the total loss and the grad clip;
        # an image goal's target is where its frame was taken, a pixel goal's the point it marks; items without
        # a goal have nothing to regress
        target = batch["goal"]
        for key in ("goal_image_xy", "goal_pixel_xy"):
            if batch.get(key) is not None:
                target = torch.where(torch.isnan(target), batch[key].to(target), target)
        has = ~torch.isnan(target).any(1)
        aux = F.mse_loss(self.aux_head(cond.goal[has]), GoalEmbedding.clip(target[has]) / GoalEmbedding.LIMIT) \
            if bool(has.any()) else cond.goal.sum() * 0.0
        total = total + s1.w_critic * critic + s1.w_aux * aux
        terms.update(critic=critic.item(), aux=aux.item(), loss=total.item())
        return total, terms

    def _sampled_critic_loss(self, batch: dict, cond: Condition, scorer) -> torch.Tensor:
        """MSE of the critic on S generated samples per item, half of them after one CGTR step (what it
        ranks at inference), against their true scores."""
        s1, pc = self.cfg.stage1, self.cfg.plan
        B, S = batch["traj"].shape[0], s1.critic_samples
        frozen = Condition(cond.memory.detach(), cond.goal.detach()).repeat(S)
        with torch.no_grad():
            z = self.generator.sample(frozen, s1.critic_sample_steps)
        refine = torch.arange(B * S, device=z.device) % 2 == 1
        if bool(refine.any()):
            z = z.clone()
            z[refine] = self.cgtr(z[refine], self.critic_memory(frozen)[refine], pc.eta, pc.delta).detach()
        traj = self.denormalize(z).view(B, S, z.shape[1], 3).cpu().numpy()
        true = scorer(traj, batch["pose"].cpu().numpy(), batch["scene"].cpu().numpy(), batch["goal_world"].cpu().numpy(),
                      batch["odom"].cpu().numpy() if "odom" in batch else None)
        pred = self.critic(z, self.critic_memory(cond).repeat_interleave(S, 0)).view(B, S)
        return F.mse_loss(pred, torch.as_tensor(true, dtype=pred.dtype, device=pred.device))

    def critic_loss(self, x0, batch, cond) -> torch.Tensor:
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
        """One critic-guided step on z (B, W, C): x <- x + eta * clip(grad_x C, delta), the clip on each
        candidate's L2 norm.

        With `scaled_xy`, x is the candidate's XY waypoints in metres (z is a linear map of them), so
        eta * delta bounds the waypoints' displacement in metres: 0.4 m at the paper's 0.4 and 1.0.
        With `pooled_deltas` (older checkpoints) x is z itself, as those checkpoints were run.
        """
        metric = self.representation == "scaled_xy"
        with torch.enable_grad():
            x = (self.denormalize(z)[..., :2] if metric else z).detach().requires_grad_(True)
            score = self.critic(self._waypoints_to_z(x) if metric else x, memory)
            (grad,) = torch.autograd.grad(score.sum(), x)
        norm = grad.flatten(1).norm(dim=1).clamp_min(1e-12)
        scale = (delta / norm).clamp(max=1.0)[:, None, None]
        x = x.detach() + eta * grad * scale
        return self._waypoints_to_z(x) if metric else x

    def _waypoints_to_z(self, xy: torch.Tensor) -> torch.Tensor:
        return self.normalize(torch.cat([xy, torch.zeros_like(xy[..., :1])], dim=-1))

    @torch.no_grad()
    def plan(self, obs: dict, candidates=None, steps=None, cgtr=None, eta=None, delta=None,
             profile: bool = False, seed: int | None = None, fallback: float | None = None,
             hold_turn: bool | None = None, last_turn=None, guard: bool | None = None, radius: float | None = None,
             guard_margin: float | None = None, nogoal_guard_margin: float | None = None,
             generator: torch.Generator | None = None,
             sigma: float = 0.0, stochastic: int = 0, noise_clip: float = 3.0, return_chain: bool = False,
             cond: Condition | None = None, details: bool = False, noise: torch.Tensor | None = None) -> PlanResult:
        """Plan for B environments at once: encode once, K candidates each, T steps, CGTR, rank.

        CGTR is applied once, to the state entering the last step (the output of
        the penultimate step); with T = 1 that is the noise before the single step.
        `seed` makes the noise reproducible (else the global torch RNG).
        `fallback` (else cfg.plan.fallback; None = off): NavDP's rule, where the best
        critic score is below it the robot turns in place towards the goal's side.
        `last_turn` (B,): `sim.control.turn_side` of each environment's last executed plan
        (None or 0 at an episode's start). With `hold_turn` (else cfg.plan.hold_turn)
        candidates that turn in place against it are passed over unless all do: where
        the goal lies behind an obstacle, left and right candidates score alike and
        a fresh choice every step would turn the robot back and forth on the spot.
        `guard` (else cfg.plan.guard), for a policy that reads the local grid: candidates that push a body of
        `radius` metres (else the radius of the robot the checkpoint's data was driven with) and `guard_margin`
        more (else cfg.plan.guard_margin; `nogoal_guard_margin`, else cfg.plan.nogoal_guard_margin, for the
        environments without a goal) onto what the grid holds are passed over first, unless all do
        (sim.memory.drives_into).
        Stage 2 plans through here too: `generator` (instead of `seed`), `sigma` / `stochastic` /
        `noise_clip` make the chain's last steps Gaussian (IterativeGenerator.sample), `return_chain`
        keeps the chosen candidates' Chain, `cond` is a Condition already encoded from `obs`.
        `noise` (B, K, W, C): the candidates' initial states (else drawn from `generator` / `seed`), so that a
        batch plans each of its rows exactly as that row alone with its own noise.
        `details` fills PlanResult.details (what a recording shows; it computes no more than it reads, so the
        plan is the same with or without it).
        """
        dev = self.device
        res = resolve_plan(self.cfg, steps, candidates, cgtr, eta, delta, fallback, hold_turn, guard, guard_margin,
                           nogoal_guard_margin)
        K, T, use_cgtr, eta, delta = res["candidates"], res["steps"], res["cgtr"], res["eta"], res["delta"]
        was_training = self.training
        self.eval()
        gen = generator if generator is not None else (
            torch.Generator(device=dev).manual_seed(seed) if seed is not None else None)
        timings: dict = {"generate_steps": []}
        clock = _Clock(dev, profile)

        goal = np.asarray(_tensor(obs["goal"], "cpu"), dtype=np.float64)
        given = given_rows(obs, goal)
        check_goals(goal, self.cfg.model.goal_kinds, given)
        cond = self.encode_obs(obs) if cond is None else cond
        timings["encode"] = clock.lap()
        B = cond.memory.shape[0]
        cond_k = self.decoder.share(cond, K)  # memory K/V projected once for all candidates, steps, CGTR, ranking
        critic_mem = self.critic_memory(self.critic_share(cond, K, cond_k))
        cgtr_ms = [0.0]
        extra = None
        if details:
            extra = {"opp": self.opp_head(cond.pooled).cpu().numpy() if self.use_opp else None}

        def guide(z):
            t0 = clock.now()
            out = self.cgtr(z, critic_mem, eta, delta)
            cgtr_ms[0] = clock.since(t0)
            if extra is not None:
                for key, state in (("cgtr_before", z), ("cgtr_after", out)):
                    extra[key] = self.denormalize(state).view(B, K, z.shape[1], 3).cpu().numpy()
            return out

        use_cgtr = use_cgtr and eta > 0  # eta = 0 is no refinement: skip it, so it equals CGTR off exactly
        if noise is not None:
            noise = _tensor(noise, dev).float().reshape(B * K, *noise.shape[-2:])
        z = self.generator.sample(cond_k, T, noise=noise, guide=guide if use_cgtr else None, generator=gen,
                                  step_times=timings["generate_steps"] if profile else None, return_chain=return_chain,
                                  sigma=sigma, stochastic=stochastic, noise_clip=noise_clip)
        z, chain = z if return_chain else (z, None)
        total = clock.lap()
        timings["cgtr"] = cgtr_ms[0]
        timings["generate"] = total - cgtr_ms[0]
        cands = self.denormalize(z).view(B, K, z.shape[1], 3)
        cands_np = cands.cpu().numpy()  # the result's copy, also what the turn hysteresis reads
        scores_np = nogoal_scores(cands_np, self.critic(z, critic_mem).view(B, K).cpu().numpy(), goal, given)
        scores = torch.as_tensor(scores_np, device=dev)
        blocked = guard_mask(self.cfg, obs, cands_np, radius, guard_margins(res, goal, given)) if res["guard"] else None
        index = torch.as_tensor(rank(cands_np, scores_np, last_turn if res["hold_turn"] else None, blocked), device=dev)
        best = cands[torch.arange(B, device=dev), index]
        if chain is not None:
            chain = chain.select(torch.arange(B, device=dev) * K + index)
        fallback = res["fallback"]
        turn = torch.zeros(B, dtype=torch.bool, device=dev)
        if fallback is not None:
            turn = scores.max(1).values < fallback
            home = turn_in_place(_tensor(obs["goal"], dev).float(), best.shape[1], plans=best)
            best = torch.where(turn[:, None, None], home, best)
        timings["rank"] = clock.lap()
        self.train(was_training)
        return PlanResult(best.cpu().numpy(), cands_np, scores_np, timings if profile else {},
                          turn.cpu().numpy(), index.cpu().numpy(), chain, extra)


NOGOAL_SHORT_M, NOGOAL_SHORT_PENALTY = 1.0, -10.0  # NavDP's no-goal rule


def not_trained(kind: str, kinds) -> str:
    """The one-line refusal of an image or pixel goal given to a policy trained without that kind."""
    return (f"{'an' if kind == 'image' else 'a'} {kind} goal is given, and this policy is not trained for {kind} goals (model.goal_kinds "
            f"{list(kinds)}); train one with --set 'model.goal_kinds={GIVEN_GOALS[kind][2]}'")


def given_rows(obs: dict, goal: np.ndarray) -> dict[str, np.ndarray]:
    """{kind: (B,) bool} the environments of a batched observation that plan to their goal image or pixel
    (heads.given_goal_rows), for the kinds the observation carries."""
    return {kind: given_goal_rows(_tensor(obs[key], "cpu"), torch.as_tensor(goal))[1].numpy()
            for kind, (key, _, _) in GIVEN_GOALS.items() if obs.get(key) is not None}


def check_goals(goal: np.ndarray, kinds, given: dict[str, np.ndarray] | None = None) -> None:
    """ValueError where a goal (B, 2) is missing (NaN: no goal) for a policy trained for point goals only, or an
    image or pixel goal (`given`: given_rows) is given to one trained without that kind."""
    nogoal = np.isnan(goal).any(1)
    given = given or {}
    if len(given) > 1 and np.logical_and.reduce(list(given.values())).any():
        raise ValueError("an environment is given both a goal image and a pixel goal; give each one goal kind")
    for kind, rows in given.items():
        if rows.any() and kind not in kinds:
            raise ValueError(not_trained(kind, kinds))
        nogoal = nogoal & ~rows
    if "none" not in kinds and nogoal.any():
        raise ValueError("a goal is missing (NaN), and this policy is trained for point goals only "
                         f"(model.goal_kinds {list(kinds)}); no-goal planning needs a checkpoint trained with "
                         "--set 'model.goal_kinds=[point, none]'")


def nogoal_rows(goal: np.ndarray, given: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """(B,) bool: the environments without a goal: no point (NaN) and no image or pixel goal (`given`,
    given_rows)."""
    nogoal = np.isnan(np.asarray(goal)).any(1)
    for rows in (given or {}).values():
        nogoal = nogoal & ~np.asarray(rows, dtype=bool)
    return nogoal


def guard_margins(res: dict, goal: np.ndarray, given: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """(B,) the guard's margin of each environment of a resolved plan `res` (resolve_plan): nogoal_guard_margin
    where it has no goal, guard_margin where it has one."""
    return np.where(nogoal_rows(goal, given), res["nogoal_guard_margin"], res["guard_margin"])


def nogoal_scores(cands: np.ndarray, scores: np.ndarray, goal: np.ndarray,
                  given: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """The critic scores (B, K) to rank, where an environment has no goal (NaN, and no image or pixel goal:
    `given`, given_rows)
    with NavDP's rule: candidates (B, K, W, 3) whose last waypoint lies less than 1 m from the robot get -10
    (exploring means moving away; a critic of safety alone favours standing)."""
    nogoal = nogoal_rows(goal, given)
    if not nogoal.any():
        return scores
    reach = np.linalg.norm(np.asarray(cands)[..., -1, :2], axis=-1)
    penalty = np.where(reach < NOGOAL_SHORT_M, NOGOAL_SHORT_PENALTY, 0.0)
    return np.where(nogoal[:, None], scores + penalty, scores).astype(scores.dtype)


def guard_mask(cfg, obs: dict, cands: np.ndarray, radius: float | None = None,
               margin=0.0) -> np.ndarray | None:
    """(B, K) the candidates plan.guard passes over (sim.memory.drives_into on the observation's grid, a body
    of `radius` metres, else the data's robot's, with `margin` metres more, one for all or (B,) one per
    environment: guard_margins); None for a policy that reads no grid."""
    if obs.get("grid") is None:
        return None
    from navcmpo.sim.memory import drives_into
    from navcmpo.sim.robots import get_robot

    radius = get_robot(cfg.data.robot).radius if radius is None else float(radius)
    return drives_into(_tensor(obs["grid"], "cpu").numpy(), cands, cfg.sim.memory_cell,
                       radius + np.asarray(margin, dtype=np.float64))


def rank(cands: np.ndarray, scores: np.ndarray, last_turn=None, blocked=None) -> np.ndarray:
    """(B,) the chosen candidate of each environment: the best critic score (B, K), passing over candidates
    (B, K, W, 3) that `blocked` (B, K) flags (plan.guard: sim.memory.drives_into; None = none) unless all of a
    row are, then over those that turn in place opposite to `last_turn` (B,) unless all the rest would
    (plan.hold_turn; None = no hold). The ranking of NavPolicy.plan and of the ONNX planner
    (navcmpo.export.runtime)."""
    ranked = np.asarray(scores, dtype=np.float64)
    passed = np.zeros(ranked.shape, dtype=bool)
    if blocked is not None:
        blocked = np.asarray(blocked, dtype=bool)
        passed = blocked & ~blocked.all(1, keepdims=True)
    if last_turn is not None:
        against = _against(cands, last_turn)
        passed = passed | (against & ~(against | passed).all(1, keepdims=True))
    return np.where(passed, -np.inf, ranked).argmax(1)


def _against(cands: np.ndarray, turn) -> np.ndarray:
    """(B, K) bool: candidates (B, K, W, 3) that turn in place opposite to `turn` (B,)."""
    from navcmpo.sim.control import turn_side

    turn = np.asarray(turn, dtype=np.int8).reshape(-1, 1)
    if len(turn) != cands.shape[0]:
        raise ValueError(f"last_turn has {len(turn)} entries for {cands.shape[0]} environments")
    return (turn != 0) & (turn_side(cands) == -turn)


def batch_of_one(obs: dict) -> dict:
    """One environment's observation (NavEnv's: rgb, depth, goal, odom with sim.odometry) -> the batch of one
    NavPolicy.plan reads."""
    return {k: np.asarray(v)[None] for k, v in obs.items()}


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
