"""The planner as ONNX graphs: each piece of NavPolicy.plan traced to plain operators, with a dynamic batch.

    export_graph(module, args, path, input_names, output_names, opset) -> path

The pieces (modules over a NavPolicy in eval mode; their forward is what the graph computes):

    Encode   rgb (B, N, H, W, 3) uint8, depth (B, H, W) m, goal (B, 2) m[, odom (B, P, 3)][, grid (B, 2, G, G)]
             -> memory (B, Q, D), goal_token (B, 1, D)
    Chain    memory, goal_token, noise (B, K, W, C) -> candidates (B, K, W, 3) m/rad, scores (B, K)
             the whole chain unrolled: the T steps, CGTR before the last one (with the critic's gradient
             in the graph), the critic's scores of the final candidates
    Step     (one per step index k) z (B, K, W, C), memory, goal_token -> z after step k of T
    Guide    z, memory, goal_token -> z after one CGTR step
    Score    z, memory, goal_token -> candidates (B, K, W, 3), scores (B, K)

Every piece calls the policy's own methods (encode, decoder.share, generator.step, cgtr, critic,
denormalize), so a graph computes what PyTorch computes. Tracing goes through `make_fx` with symbolic
shapes, which records the backward operators of CGTR's `torch.autograd.grad` as plain operators (an
exporter alone refuses autograd); attention runs on SDPA's math kernel while tracing, whose backward is
matrix products.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.fx.experimental._config  # noqa: F401  (export_graph patches it)
from torch import nn

from navcmpo.models.heads import Condition


class _Piece(nn.Module):
    def __init__(self, policy, plan: dict):
        super().__init__()
        self.policy, self.plan = policy, plan

    def _shared(self, memory, goal, k: int):
        """The condition of B environments' k candidates and the critic's memory, projected once (as plan)."""
        p = self.policy
        cond = Condition(memory, goal)
        cond_k = p.decoder.share(cond, k)
        return cond_k, p.critic_memory(p.critic_share(cond, k, cond_k))

    def _guide(self, critic_mem):
        p, plan = self.policy, self.plan
        if not (plan["cgtr"] and plan["eta"] > 0):
            return None
        return lambda z: p.cgtr(z, critic_mem, plan["eta"], plan["delta"])


class Encode(_Piece):
    def forward(self, rgb, depth, goal, *more):
        """`more`: odom where the policy reads odometry, then grid where it reads the local grid."""
        sim = self.policy.cfg.sim
        more = list(more)
        odom = more.pop(0) if sim.odometry else None
        grid = more.pop(0) if sim.memory else None
        cond = self.policy.encode(rgb, depth, goal, odom, grid)
        return cond.memory, cond.goal


class Chain(_Piece):
    def forward(self, memory, goal, noise):
        B, K, W, C = noise.shape
        cond_k, critic_mem = self._shared(memory, goal, K)
        z = self.policy.generator.sample(cond_k, self.plan["steps"], noise=noise.reshape(B * K, W, C),
                                         guide=self._guide(critic_mem))
        return self.policy.denormalize(z).view(B, K, W, 3), self.policy.critic(z, critic_mem).view(B, K)


class Step(_Piece):
    def __init__(self, policy, plan: dict, k: int):
        super().__init__(policy, plan)
        self.k = k

    def forward(self, z, memory, goal):
        B, K, W, C = z.shape
        cond_k, _ = self._shared(memory, goal, K)
        out = self.policy.generator.step(z.reshape(B * K, W, C), self.k, self.plan["steps"], cond_k)
        return out.view(B, K, W, C)


class Guide(_Piece):
    def forward(self, z, memory, goal):
        B, K, W, C = z.shape
        _, critic_mem = self._shared(memory, goal, K)
        return self._guide(critic_mem)(z.reshape(B * K, W, C)).view(B, K, W, C)


class Score(_Piece):
    def forward(self, z, memory, goal):
        B, K, W, C = z.shape
        _, critic_mem = self._shared(memory, goal, K)
        flat = z.reshape(B * K, W, C)
        return self.policy.denormalize(flat).view(B, K, W, 3), self.policy.critic(flat, critic_mem).view(B, K)


def export_graph(module: nn.Module, args: tuple, path: Path, input_names: list[str], output_names: list[str],
                 opset: int) -> Path:
    """Trace `module` on example `args` (batch first) and write it to `path` as ONNX, the batch dynamic.
    The weights are constants of the trace (exported as initialisers), its inputs the only symbolic shapes."""
    from torch.fx.experimental.proxy_tensor import make_fx

    from navcmpo.models.layers import jvp_safe

    grads = [p.requires_grad for p in module.parameters()]
    for p in module.parameters():
        p.requires_grad_(False)  # CGTR differentiates the trajectory only
    try:
        # no duck sizing: the batch would share its symbol with any other dimension of the same size (C = 2,
        # say) and be specialised with it
        with jvp_safe(), torch.fx.experimental._config.patch(use_duck_shape=False):
            graph = make_fx(module, tracing_mode="symbolic", _allow_non_fake_inputs=True)(*args)
        graph.eval()  # the trace holds `module`'s eval behaviour; its new GraphModule starts in training mode
    finally:
        for p, g in zip(module.parameters(), grads):
            p.requires_grad_(g)
    batch = torch.export.Dim("batch", min=1, max=4096)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(graph, args, str(path), dynamo=True, input_names=input_names, output_names=output_names,
                      dynamic_shapes=tuple({0: batch} for _ in args), opset_version=opset, external_data=False,
                      verbose=False)
    return path
