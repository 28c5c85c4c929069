"""Transformer building blocks shared by the fusion module and the trajectory decoder.

Attention goes through `F.scaled_dot_product_attention`, so outside the
MeanFlow JVP PyTorch picks its fused kernel. Forward-mode AD is not
implemented for the fused CPU/GPU kernels, so every `torch.func.jvp` call
runs inside `jvp_safe()`, which restricts SDPA to the math kernel.

Planning takes a second path (`DecoderBlock.shared_forward`, eval mode only):
the K candidates of one environment read the same memory, so its
cross-attention keys/values are projected once per observation and the
K x L queries of an environment attend to them in one call. It computes the
same function as `forward` to float rounding (tests/models/test_models_shared.py).

Shapes: B batch, L query tokens, M memory tokens, D model width.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel


@contextmanager
def jvp_safe():
    """SDPA restricted to the math kernel (the only one with forward-mode AD)."""
    with sdpa_kernel(SDPBackend.MATH):
        yield


class Attention(nn.Module):
    """Multi-head attention: x (B, L, D) attends over mem (B, M, D) (self-attention when mem is None)."""

    def __init__(self, d: int, heads: int, dropout: float = 0.0):
        super().__init__()
        if d % heads:
            raise ValueError(f"d_model {d} is not divisible by n_heads {heads}")
        self.heads, self.dropout = heads, dropout
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)

    def project_kv(self, mem: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of mem (B, M, D) -> k, v (B, heads, M, D / heads)."""
        B, M, D = mem.shape
        return F.linear(mem, self.kv.weight, self.kv.bias).view(B, M, 2, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)

    def attend_shared(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Inference cross-attention of the R = B * K rows of x (R, L, D), env-major, over each environment's
        projected memory k, v (B, heads, M, D / heads): an environment's K x L queries attend in one call."""
        R, L, D = x.shape
        B = k.shape[0]
        q = self.q(x).view(B, (R // B) * L, self.heads, D // self.heads).transpose(1, 2)
        return self.out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(R, L, D))

    def forward(self, x: torch.Tensor, mem: torch.Tensor | None = None, causal: bool = False) -> torch.Tensor:
        mem = x if mem is None else mem
        B, L, D = x.shape
        h = self.heads
        q = self.q(x).view(B, L, h, D // h).transpose(1, 2)
        k, v = self.project_kv(mem)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=causal)
        return self.out(y.transpose(1, 2).reshape(B, L, D))


class DecoderBlock(nn.Module):
    """Pre-norm transformer decoder layer: self-attention, cross-attention to memory, GELU FFN."""

    def __init__(self, d: int, heads: int, ffn_mult: int, dropout: float = 0.0):
        super().__init__()
        self.n1, self.n2, self.n3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = Attention(d, heads, dropout)
        self.cross_attn = Attention(d, heads, dropout)
        self.ffn = nn.Sequential(nn.Linear(d, ffn_mult * d), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_mult * d, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mem: torch.Tensor, causal: bool = False) -> torch.Tensor:
        x = x + self.drop(self.self_attn(self.n1(x), causal=causal))
        x = x + self.drop(self.cross_attn(self.n2(x), mem))
        return x + self.drop(self.ffn(self.n3(x)))

    def shared_forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, causal: bool = False) -> torch.Tensor:
        """`forward` in eval mode for B * K rows x (R, L, D) whose memory is given per environment as the
        cross-attention's projected k, v (B, heads, M, D / heads)."""
        x = x + self.self_attn(self.n1(x), causal=causal)
        x = x + self.cross_attn.attend_shared(self.n2(x), k, v)
        return x + self.ffn(self.n3(x))


def timestep_embedding(t: torch.Tensor, dim: int, scale: float = 100.0) -> torch.Tensor:
    """Sinusoidal embedding of flow times t (...,) in [0, 1] -> (..., dim).

    scale 100 rather than the 1000 of diffusion step embeddings: du/dt enters the
    MeanFlow target, and the highest frequency bounds how steep u can be in t.
    """
    half = dim // 2
    dtype = t.dtype if t.is_floating_point() else torch.float32
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=dtype) / half)
    args = scale * t[..., None].to(dtype) * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim - 2 * half))


class TimeEmbedding(nn.Module):
    """One learned token per flow time: times (B, n) -> (B, n, D)."""

    def __init__(self, d: int, n_times: int):
        super().__init__()
        self.mlps = nn.ModuleList(nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d)) for _ in range(n_times))
        self.d = d

    def forward(self, times: torch.Tensor) -> torch.Tensor:
        return torch.stack([mlp(timestep_embedding(times[:, i], self.d)) for i, mlp in enumerate(self.mlps)], dim=1)
