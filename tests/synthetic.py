"""Random batches in the NavDataset item format (contract), for tests and benchmarks/bench_train.py without a store."""

import math

import torch

STATS = {"delta_mean": [0.095, 0.0, 0.0], "delta_std": [0.02, 0.03, 0.05]}


def synthetic_batch(cfg, batch: int = 4, seed: int = 0) -> dict:
    """Tensors shaped like a collated batch of NavDataset items for `cfg`."""
    g = torch.Generator().manual_seed(seed)
    s, A = cfg.sim, cfg.labels.num_aug
    H, W, N = s.image_height, s.image_width, s.rgb_history
    yaw = (torch.rand(batch, 1, generator=g) - 0.5) * 0.05
    steps = torch.arange(1, 25).float() * 0.1
    heading = yaw * torch.arange(1, 25).float()
    traj = torch.stack([steps * torch.cos(heading), steps * torch.sin(heading), heading], dim=-1)
    rot = (torch.rand(batch, A, 1, 1, generator=g) - 0.5) * math.pi / 1.5
    aug = traj[:, None].clone()
    aug = torch.cat([aug[..., :1] * torch.cos(rot) - aug[..., 1:2] * torch.sin(rot),
                     aug[..., :1] * torch.sin(rot) + aug[..., 1:2] * torch.cos(rot), aug[..., 2:] + rot], dim=-1)
    return {
        "rgb": torch.randint(0, 256, (batch, N, H, W, 3), generator=g, dtype=torch.uint8),
        "depth": torch.rand(batch, H, W, generator=g) * 5.0,
        "goal": torch.randn(batch, 2, generator=g) * 3.0,
        "traj": traj,
        "traj_aug": aug,
        "critic_expert": torch.rand(batch, generator=g) * 0.2,
        "critic_aug": -torch.rand(batch, A, generator=g) * 5.0,
        "opp": torch.rand(batch, 12, generator=g) * 5.0,
        **({"odom": torch.randn(batch, s.odometry, 3, generator=g)} if s.odometry else {}),
        **({"grid": (torch.rand(batch, 2, s.memory_cells, s.memory_cells, generator=g) < 0.2).float()}
           if s.memory else {}),
    }
