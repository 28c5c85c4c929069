"""A 2D toy problem for the generators: a small MLP velocity net and a 4-mode Gaussian mixture."""

import torch
from torch import nn

from navcmpo.models.heads import Condition
from navcmpo.models.layers import timestep_embedding


class ToyNet(nn.Module):
    """net(z (B, 1, 2), times (B, n), cond) -> (out (B, 1, 2), features (B, H))."""

    def __init__(self, n_times: int, hidden: int = 128):
        super().__init__()
        self.n_times = n_times
        self.body = nn.Sequential(nn.Linear(2 + 16 * n_times, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU())
        self.out = nn.Linear(hidden, 2)

    def forward(self, z, times, cond):
        emb = [timestep_embedding(times[:, i], 16, scale=10.0) for i in range(times.shape[1])]
        f = self.body(torch.cat([z.flatten(1), *emb], dim=1))
        return self.out(f)[:, None], f


def toy_data(n: int, generator=None) -> torch.Tensor:
    """(n, 1, 2) samples of 4 tight Gaussians at (+-1.5, +-1.5)."""
    centres = torch.tensor([[1.5, 1.5], [-1.5, 1.5], [1.5, -1.5], [-1.5, -1.5]])
    idx = torch.arange(n) % 4  # equal mode counts: a steadier reference for the distance
    return (centres[idx] + 0.15 * torch.randn(n, 2, generator=generator))[:, None]


def toy_cond(n: int) -> Condition:
    return Condition(torch.zeros(n, 1, 1), torch.zeros(n, 1, 1))


def sliced_wasserstein(a: torch.Tensor, b: torch.Tensor, projections: int = 64, seed: int = 0) -> float:
    """Sliced W1 distance between two (n, 2) point sets of equal size.

    W1, not W2: a few per cent of mass in the wrong mode (sampling noise of the
    mode counts) would dominate W2 between two samples of the same mixture.
    """
    g = torch.Generator().manual_seed(seed)
    dirs = torch.randn(projections, 2, generator=g)
    dirs = dirs / dirs.norm(dim=1, keepdim=True)
    pa, _ = (a @ dirs.T).sort(0)
    pb, _ = (b @ dirs.T).sort(0)
    return float((pa - pb).abs().mean())
