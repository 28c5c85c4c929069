"""What the generator and the critic see of a trajectory: its representation z.

Two codecs map robot-frame waypoints (..., W, 3) to z (..., W, C) and back:

- `scaled_xy` (default, C = 2): the per-step XY deltas divided by the label
  spacing (0.1 m), so a step along the path is a vector of length about 1 and
  every waypoint weighs the same; yaw is not generated but derived from the
  path tangent (the tracker executes x, y only). A fixed scale, like NavDP's
  x4 on its deltas: no dataset statistics, so a model fine-tuned on an
  aggregated store keeps the units it was trained in.
- `pooled_deltas` (checkpoints before it, C = 3): (delta - mean) / std with
  one mean/std per coordinate pooled over all waypoints of the training
  store. Measured on the default store: the first yaw delta then carried 27%
  of the target's sum of squares, which is why it is no longer the default.

Shapes: W waypoints, C channels of z.
"""

from __future__ import annotations

import math

import torch

REPRESENTATIONS = ("scaled_xy", "pooled_deltas")


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _deltas(traj: torch.Tensor) -> torch.Tensor:
    prev = torch.cat([torch.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], dim=-2)
    return traj - prev


def tangent_yaw(xy: torch.Tensor, min_step: float = 1e-4) -> torch.Tensor:
    """(..., W, 2) waypoints -> (..., W) heading of the step into each waypoint; a step shorter than
    `min_step` (a trajectory that has arrived) keeps the heading before it (0 at the start)."""
    d = _deltas(xy)
    yaw = torch.atan2(d[..., 1], d[..., 0])
    moving = d.norm(dim=-1) > min_step
    W = xy.shape[-2]
    idx = torch.arange(W, device=xy.device).expand(yaw.shape)
    # the last moving step up to each waypoint: a running max, written as a max under a lower-triangular mask
    # (exact on these integers; ONNX has no cummax, and navcmpo.export traces this function)
    upto = torch.tril(torch.ones(W, W, dtype=torch.bool, device=xy.device))
    last = torch.where(moving, idx, torch.zeros_like(idx))[..., None, :].masked_fill(~upto, 0).amax(-1)
    held = torch.gather(yaw, -1, last)
    return torch.where(moving | (last > 0), held, torch.zeros_like(held))


def channels(representation: str) -> int:
    """C, the channels of z."""
    if representation not in REPRESENTATIONS:
        raise ValueError(f"unknown trajectory representation {representation!r}; valid: {', '.join(REPRESENTATIONS)}")
    return 2 if representation == "scaled_xy" else 3


def encode(traj: torch.Tensor, representation: str, scale: float, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """(..., W, 3) robot-frame waypoints -> z (..., W, C)."""
    d = _deltas(traj)
    if representation == "scaled_xy":
        return d[..., :2] * scale
    d = torch.cat([d[..., :2], _wrap(d[..., 2:3])], dim=-1)
    return (d - mean) / std


def decode(z: torch.Tensor, representation: str, scale: float, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """z (..., W, C) -> (..., W, 3) waypoints, yaw in [-pi, pi)."""
    if representation == "scaled_xy":
        xy = (z / scale).cumsum(-2)
        return torch.cat([xy, tangent_yaw(xy)[..., None]], dim=-1)
    traj = (z * std + mean).cumsum(-2)
    return torch.cat([traj[..., :2], _wrap(traj[..., 2:])], dim=-1)
