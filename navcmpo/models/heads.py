"""Fusion into the condition h, the goal token (a point, an image or none), and the heads on top.

NavDP-style: RGB-history and depth tokens (learnable positional embeddings),
and with sim.memory the local grid's tokens (navcmpo.sim.memory: what this
episode's depth frames showed around the body), are summarised by Q learnable
queries in a small transformer decoder -> h (B, Q, D). The trajectory decoder reads W trajectory tokens; as the policy
head its memory is [flow-time tokens, goal token, h] with a causal mask and it
outputs a velocity per waypoint; as the critic (same weights) its memory is h
only, no time tokens, no mask, mean-pooled to one score.

Planning (`TrajectoryDecoder.share`) computes the cross-attention keys and
values of [goal token, h] once per observation and layer (`SharedMemory`);
all flow steps, CGTR and the ranking of the K candidates reuse them, and only
the flow-time tokens are projected at each step.

Shapes: B batch, N history frames, H x W pixels, P tokens per image,
Q queries, D width, W waypoints, n flow-time tokens.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from navcmpo.models.encoders import CompactEncoder, build_image_encoders
from navcmpo.models.layers import DecoderBlock, TimeEmbedding
from navcmpo.sim.memory import CHANNELS as GRID_CHANNELS


@dataclass
class SharedMemory:
    """The memory [goal token, h] of B environments, read by the K candidates of each: per decoder layer the
    cross-attention's keys and values (B, heads, 1 + Q, D / heads), projected once. `goal` False: h only."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]
    goal: bool = True

    def without_goal(self) -> "SharedMemory":
        return SharedMemory([(k[:, :, 1:], v[:, :, 1:]) for k, v in self.kv], goal=False)


@dataclass
class Condition:
    """The encoded observation: h (B, Q, D) and the goal token (B, 1, D); `shared` set by TrajectoryDecoder.share."""

    memory: torch.Tensor
    goal: torch.Tensor
    shared: SharedMemory | None = None

    def repeat(self, k: int) -> "Condition":
        """Each environment's condition k times (env-major): (B, ...) -> (B*k, ...)."""
        return Condition(self.memory.repeat_interleave(k, 0), self.goal.repeat_interleave(k, 0))

    @property
    def pooled(self) -> torch.Tensor:
        return self.memory.mean(1)


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class GridEncoder(nn.Module):
    """The local grid (B, C, G, G) -> tokens (B, T, D): three stride-2 convolutions (T = ceil(G / 8)^2 cells
    of 8 x 8 grid cells each) with learnable positional embeddings."""

    def __init__(self, channels: int, cells: int, d: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, 16, 3, 2, 1), nn.GELU(),
            nn.Conv2d(16, 32, 3, 2, 1), nn.GELU(),
            nn.Conv2d(32, d, 3, 2, 1),
        )
        self.shape = (channels, cells, cells)
        with torch.no_grad():
            n = self.net(torch.zeros(1, *self.shape)).flatten(2).shape[-1]
        self.pe = nn.Parameter(torch.randn(n, d) * 0.02)

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        return self.net(grid.float()).flatten(2).transpose(1, 2) + self.pe


class ObservationEncoder(nn.Module):
    """rgb (B, N, H, W, 3) uint8, depth (B, H, W) metres[, grid (B, C, G, G) with sim.memory] -> h (B, Q, D)."""

    def __init__(self, cfg):
        super().__init__()
        m, s = cfg.model, cfg.sim
        self.rgb_enc, self.depth_enc, self.prep = build_image_encoders(m, s.depth_max)
        self.prep.depth_min, self.prep.depth_max = s.depth_min, s.depth_max
        self.image_hw = (s.image_height, s.image_width)
        self.history = s.rgb_history
        with torch.no_grad():
            p_rgb = self.rgb_enc(torch.zeros(1, 3, *self.image_hw)).shape[1]
            p_depth = self.depth_enc(torch.zeros(1, self.prep.depth_channels, *self.image_hw)).shape[1]
        d = m.d_model
        self.rgb_pe = nn.Parameter(torch.randn(self.history * p_rgb, d) * 0.02)
        self.depth_pe = nn.Parameter(torch.randn(p_depth, d) * 0.02)
        self.queries = nn.Parameter(torch.randn(m.num_queries, d) * 0.02)
        self.blocks = nn.ModuleList(DecoderBlock(d, m.n_heads, m.ffn_mult, m.dropout) for _ in range(m.fusion_layers))
        self.norm = nn.LayerNorm(d)
        self.grid_enc = GridEncoder(GRID_CHANNELS, s.memory_cells, d) if s.memory else None

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor, grid: torch.Tensor | None = None) -> torch.Tensor:
        B = rgb.shape[0]
        rgb_tok = self.rgb_enc(self.prep.rgb(rgb).flatten(0, 1))  # (B*N, P, D)
        rgb_tok = rgb_tok.reshape(B, -1, rgb_tok.shape[-1]) + self.rgb_pe
        depth_tok = self.depth_enc(self.prep.depth(depth)) + self.depth_pe
        tokens = [rgb_tok, depth_tok]
        if self.grid_enc is not None:
            if grid is None or tuple(grid.shape[1:]) != self.grid_enc.shape:
                got = "none" if grid is None else tuple(grid.shape)
                raise ValueError(f"this policy reads the local grid (sim.memory): expected grid "
                                 f"(B, {', '.join(map(str, self.grid_enc.shape))}), got {got}")
            tokens.append(self.grid_enc(grid))
        tokens = torch.cat(tokens, dim=1)
        x = self.queries.expand(B, -1, -1)
        for blk in self.blocks:
            x = blk(x, tokens)
        return self.norm(x)


class GoalEmbedding(nn.Module):
    """Point goal (B, 2) robot frame -> token (B, 1, D) from (x, y, 1), coordinates clipped to +-10 m.

    With `odometry` = P > 0 the token also carries the robot's last P poses (B, P, 3) in its frame
    (sim.odometry): an MLP of (x, y, cos yaw, sin yaw) added to it, its output layer zero at
    initialisation. Images alone cannot tell a robot pressed against a wall beside it from one driving
    freely, nor where its earlier frames were taken.

    With `nogoal` (model.goal_kinds has none) a goal of NaN means no goal (exploration): its token is a
    learned one in the goal's place (NavDP puts a zero token there), the odometry still added. An image or a
    pixel goal (model.goal_kinds has image, pixel) is a token of ImageGoalEncoder or PixelGoalEncoder, passed
    in `given` as (token (B, D), mask (B,) bool: the items that take it, their point goal NaN). A policy
    trained for point goals only is never given NaN (NavPolicy.plan refuses it).
    """

    LIMIT = 10.0

    def __init__(self, d: int, odometry: int = 0, nogoal: bool = False):
        super().__init__()
        self.lin = nn.Linear(3, d)
        self.none_token = nn.Parameter(torch.zeros(d)) if nogoal else None
        self.odometry = int(odometry)
        self.odom = _mlp(4 * self.odometry, d, d) if self.odometry else None
        if self.odom is not None:
            nn.init.zeros_(self.odom[-1].weight)
            nn.init.zeros_(self.odom[-1].bias)

    @classmethod
    def clip(cls, goal: torch.Tensor) -> torch.Tensor:
        return goal.float().clamp(-cls.LIMIT, cls.LIMIT)

    def forward(self, goal: torch.Tensor, odom: torch.Tensor | None = None,
                given: tuple[tuple[torch.Tensor, torch.Tensor], ...] = ()) -> torch.Tensor:
        # a missing goal (NaN) enters the linear layer as zero: NaN there would reach its weights' gradients
        has = ~torch.isnan(goal).any(1, keepdim=True)
        g = self.clip(torch.where(has, goal, torch.zeros_like(goal)))
        token = self.lin(torch.cat([g, torch.ones_like(g[:, :1])], dim=1))
        if self.none_token is not None:
            token = torch.where(has, token, self.none_token)
        for other, mask in given:
            token = torch.where(mask[:, None], other, token)
        if self.odom is not None:
            if odom is None or tuple(odom.shape[1:]) != (self.odometry, 3):
                got = "none" if odom is None else tuple(odom.shape)
                raise ValueError(f"this policy reads odometry: expected odom (B, {self.odometry}, 3), got {got}")
            o = odom.float()
            xy = o[..., :2].clamp(-self.LIMIT, self.LIMIT)
            feats = torch.cat([xy, torch.cos(o[..., 2:]), torch.sin(o[..., 2:])], dim=-1).flatten(1)
            token = token + self.odom(feats)
        return token.unsqueeze(1)


class ImageGoalEncoder(nn.Module):
    """Goal image and the current frame, (B, H, W, 3) uint8 each -> the goal token (B, D).

    As NavDP's image goal: the two images stacked as 6 channels into one encoder and pooled to one token, so
    the token can say where the goal view lies relative to what the robot sees now. A compact CNN (the
    cnn_pool stem) whatever the observation encoder is: the token is one vector, not a feature map.
    """

    def __init__(self, d: int, width: int):
        super().__init__()
        self.net = CompactEncoder(6, width, d, "cnn_pool")
        self.out = nn.Linear(d, d)

    @staticmethod
    def _prep(x: torch.Tensor) -> torch.Tensor:
        return x.movedim(-1, -3).float() / 127.5 - 1.0

    def forward(self, goal_image: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self._prep(goal_image), self._prep(rgb)], dim=1)
        return self.out(self.net(x).mean(1))


class PixelGoalEncoder(nn.Module):
    """Pixel goal (B, 2) (u column, v row of the current frame; navcmpo.sim.memory.pixel_goal) and the current
    depth (B, H, W) metres -> the goal token (B, D).

    As NavDP's pixel goal: a mask of the pixel (pixel_goal_mask: a square patch, or the edge strip of an
    off-screen target), here read together with the depth so that the token can say how far the marked surface
    is, and with two coordinate channels (column and row in [-1, 1]): where the mask lies is the bearing and,
    on the floor, the distance. The cnn_pool stem's 4 x 4 tokens are flattened, not averaged.
    """

    def __init__(self, d: int, width: int, depth_max: float):
        super().__init__()
        self.depth_max = float(depth_max)
        self.net = CompactEncoder(4, width, d, "cnn_pool")
        self.out = nn.Linear(16 * d, d)

    def forward(self, pixel: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        b, h, w = depth.shape
        d = depth.float()
        d = torch.where((d > 0) & (d <= self.depth_max), d / self.depth_max, torch.zeros_like(d))
        rows = torch.linspace(-1.0, 1.0, h, device=d.device)[:, None].expand(h, w)
        cols = torch.linspace(-1.0, 1.0, w, device=d.device)[None, :].expand(h, w)
        x = torch.stack([pixel_goal_mask(pixel, h, w).to(d), d, cols.expand(b, h, w), rows.expand(b, h, w)], dim=1)
        return self.out(self.net(x).flatten(1))


def pixel_goal_mask(pixel: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, 2) pixel goals -> (B, H, W) float masks: 1 on the (2r+1)-pixel square around (u, v), r = W // 32
    (5 x 5 px of 64: NavDP marks 20 x 20 of 640, which at 64 px would be 2 x 2), or on the r+1 columns of the
    edge where u is off-screen (u < 0: left, u >= W: right); all 0 for a NaN row."""
    r = max(w // 32, 1)
    u, v = pixel[:, 0, None, None].float(), pixel[:, 1, None, None].float()
    cols = torch.arange(w, device=pixel.device, dtype=torch.float32)[None, None, :]
    rows = torch.arange(h, device=pixel.device, dtype=torch.float32)[None, :, None]
    patch = ((cols - torch.floor(u)).abs() <= r) & ((rows - torch.floor(v)).abs() <= r)
    left, right = (u < 0) & (cols <= r), (u >= w) & (cols >= w - 1 - r)
    onscreen = (u >= 0) & (u < w)
    mask = (onscreen & patch) | left.expand(-1, h, -1) | right.expand(-1, h, -1)
    return mask.float()


def given_goal_rows(given: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(the given goals with the missing ones zero, (B,) bool mask of the items that take them): the items whose
    point goal is missing (NaN) and whose image or pixel goal is given. `given` (B, ...) is uint8 (every item has
    one) or float with NaN in the items that have none (a training batch mixing goal kinds)."""
    mask = torch.isnan(goal).any(1)
    if given.is_floating_point():
        has = ~torch.isnan(given).flatten(1).any(1)
        given = torch.nan_to_num(given, nan=0.0)
        mask = mask & has
    return given, mask


class TrajectoryDecoder(nn.Module):
    """Shared decoder: `velocity(z, times, cond)` for the generator, `critic(z, memory)` for scoring."""

    def __init__(self, mcfg, n_times: int, waypoints: int, channels: int = 3):
        super().__init__()
        d, W = mcfg.d_model, waypoints
        self.embed = nn.Linear(channels, d)
        self.pe = nn.Parameter(torch.randn(W, d) * 0.02)
        self.time = TimeEmbedding(d, n_times)
        self.blocks = nn.ModuleList(DecoderBlock(d, mcfg.n_heads, mcfg.ffn_mult, mcfg.dropout) for _ in range(mcfg.decoder_layers))
        self.norm = nn.LayerNorm(d)
        self.vel_out = nn.Linear(d, channels)
        self.critic_out = nn.Linear(d, 1)
        # the shared path checks that an environment's candidates share their flow times; an exported graph
        # (navcmpo.export), traced with symbolic shapes, cannot read values and turns it off
        self.check_times = True

    def _run(self, z: torch.Tensor, mem: torch.Tensor, causal: bool) -> torch.Tensor:
        x = self.embed(z) + self.pe
        for blk in self.blocks:
            x = blk(x, mem, causal=causal)
        return self.norm(x)

    def velocity(self, z: torch.Tensor, times: torch.Tensor, cond: Condition) -> tuple[torch.Tensor, torch.Tensor]:
        """z (B, W, C), times (B, n) -> (u (B, W, C), features (B, D) for the dispersive loss)."""
        if cond.shared is not None:
            return self._velocity_shared(z, times, cond.shared)
        mem = torch.cat([self.time(times), cond.goal, cond.memory], dim=1)
        x = self._run(z, mem, causal=True)
        return self.vel_out(x), x.mean(1)

    def critic(self, z: torch.Tensor, memory: torch.Tensor | SharedMemory) -> torch.Tensor:
        """z (B, W, C) (navcmpo.models.trajectory), memory (B, Q, D) or a SharedMemory -> score (B,)."""
        if isinstance(memory, SharedMemory):
            x = self._run_shared(z, memory.kv, causal=False)
        else:
            x = self._run(z, memory, causal=False)
        return self.critic_out(x.mean(1)).squeeze(-1)

    # ---- planning: K candidates per environment over one projected memory ----
    def share(self, cond: Condition, k: int) -> Condition:
        """cond of B environments -> that of their B*k candidates (env-major) with the SharedMemory attached.

        In training mode (dropout) it is plain `cond.repeat(k)`.
        """
        rep = cond.repeat(k)
        if self.training:
            return rep
        static = torch.cat([cond.goal, cond.memory], dim=1)
        rep.shared = SharedMemory([blk.cross_attn.project_kv(static) for blk in self.blocks])
        return rep

    def _run_shared(self, z: torch.Tensor, kv: list, causal: bool) -> torch.Tensor:
        x = self.embed(z) + self.pe
        for blk, (k, v) in zip(self.blocks, kv):
            x = blk.shared_forward(x, k, v, causal)
        return self.norm(x)

    def _velocity_shared(self, z: torch.Tensor, times: torch.Tensor, shared: SharedMemory):
        B = shared.kv[0][0].shape[0]
        per_env = times.view(B, -1, times.shape[-1])
        # one set of time tokens per environment: sampling steps all its candidates at the same times
        if self.check_times and per_env.shape[1] > 1 and not torch.equal(per_env, per_env[:, :1].expand_as(per_env)):
            raise ValueError("shared-memory velocity needs the same flow times for all candidates of an environment")
        tok = self.time(per_env[:, 0])
        kv = []
        for blk, (k, v) in zip(self.blocks, shared.kv):
            kt, vt = blk.cross_attn.project_kv(tok)
            kv.append((torch.cat([kt, k], 2), torch.cat([vt, v], 2)))
        x = self._run_shared(z, kv, causal=True)
        return self.vel_out(x), x.mean(1)


class OPPHead(nn.Module):
    """Pooled h (B, D) -> nearest-obstacle distance per sector (B, S), metres."""

    def __init__(self, d: int, sectors: int = 12):
        super().__init__()
        self.mlp = _mlp(d, d, sectors)

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.mlp(pooled)


class AuxGoalHead(nn.Module):
    """Goal token (B, 1, D) -> the clipped goal / 10 m (B, 2): NavDP's auxiliary loss keeps position in the goal embedding."""

    def __init__(self, d: int):
        super().__init__()
        self.mlp = _mlp(d, d, 2)

    def forward(self, goal_token: torch.Tensor) -> torch.Tensor:
        return self.mlp(goal_token.squeeze(1))
