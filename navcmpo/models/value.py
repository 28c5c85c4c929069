"""The Stage 2 value network V(o): not the trajectory critic (which scores trajectories).

Its own copy of the observation encoder and goal embedding (initialised from
the Stage 1 policy, so it starts from features that already know the scene),
then an MLP on [pooled h, goal token] -> V. Where Stage 2 freezes the encoders
(`stage2.train_encoder` off) the copy equals the policy's, so V reads the
policy's Condition (`from_condition`) and only the head trains.
Shapes: B batch, D width.
"""

from __future__ import annotations

import torch
from torch import nn

from navcmpo.models.heads import Condition, GoalEmbedding, ObservationEncoder


class ValueNet(nn.Module):
    def __init__(self, cfg, hidden: int = 256):
        super().__init__()
        d = cfg.model.d_model
        self.obs_encoder = ObservationEncoder(cfg)
        self.goal_embed = GoalEmbedding(d, cfg.sim.odometry, nogoal="none" in cfg.model.goal_kinds)
        self.head = nn.Sequential(nn.Linear(2 * d, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                  nn.Linear(hidden, 1))

    @classmethod
    def from_policy(cls, policy, hidden: int = 256) -> "ValueNet":
        """A value net whose encoder and goal embedding start as copies of `policy`'s."""
        net = cls(policy.cfg, hidden)
        net.obs_encoder.load_state_dict(policy.obs_encoder.state_dict())
        net.goal_embed.load_state_dict(policy.goal_embed.state_dict())
        pairs = [*zip(net.obs_encoder.parameters(), policy.obs_encoder.parameters()),
                 *zip(net.goal_embed.parameters(), policy.goal_embed.parameters())]
        for p_net, p_pol in pairs:
            p_net.requires_grad_(p_pol.requires_grad)  # a frozen DINOv2 (or a frozen Stage 2 encoder) stays frozen
        return net.to(policy.device)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor, goal: torch.Tensor,
                odom: torch.Tensor | None = None, grid: torch.Tensor | None = None) -> torch.Tensor:
        """rgb (B, N, H, W, 3) uint8, depth (B, H, W), goal (B, 2), odom (B, P, 3) where sim.odometry = P > 0,
        grid (B, 2, G, G) where sim.memory > 0 -> V (B,)."""
        return self.from_condition(Condition(self.obs_encoder(rgb, depth, grid), self.goal_embed(goal, odom)))

    def from_condition(self, cond: Condition) -> torch.Tensor:
        """V (B,) of encoded observations: h (B, Q, D) pooled, the goal token (B, 1, D)."""
        return self.head(torch.cat([cond.memory.mean(1), cond.goal.squeeze(1)], dim=1)).squeeze(-1)
