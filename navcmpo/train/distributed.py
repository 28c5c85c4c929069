"""Data-parallel training under `torchrun` (gloo on CPU, NCCL on GPU).

`torch.func.jvp` (the MeanFlow target) cannot run through a
`DistributedDataParallel` wrapper, and calling `ddp.module` to get around it
silently skips DDP's gradient synchronisation. So the trainer never wraps the
model: every rank runs the plain module, and after `backward()` the gradients
are averaged by hand with one flat all-reduce (`all_reduce_gradients`) --
what DDP does, minus the overlap of communication with the backward pass.
Initial weights are broadcast from rank 0, so all ranks start equal and stay
equal (tests/train/test_stage1_ddp.py checks it with 2 gloo processes).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch._utils import _flatten_dense_tensors, _unflatten_dense_tensors


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    """Join the process group torchrun describes (WORLD_SIZE > 1); a single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        torch.cuda.set_device(local)
    return DistInfo(dist.get_rank(), dist.get_world_size(), local)


def current() -> DistInfo:
    """The process group this process is in (set up by torchrun or a test)."""
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    return DistInfo()


def broadcast_module(module: torch.nn.Module) -> None:
    """Copy rank 0's parameters and buffers to every rank."""
    if current().world > 1:
        for t in module.state_dict().values():
            dist.broadcast(t, src=0)


def all_reduce_gradients(module: torch.nn.Module) -> None:
    """Average the gradients of all trainable parameters over ranks (one flat all-reduce).

    A parameter without a gradient contributes zeros, so every rank reduces
    the same buffer even if a head was unused on one of them.
    """
    world = current().world
    if world <= 1:
        return
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    grads = [p.grad for p in params]
    flat = _flatten_dense_tensors(grads)
    dist.all_reduce(flat)
    flat /= world
    for g, synced in zip(grads, _unflatten_dense_tensors(flat, grads)):
        g.copy_(synced)


def all_reduce_mean(values: torch.Tensor) -> torch.Tensor:
    """Mean of a tensor over ranks (loss terms for logging and the NaN check)."""
    if current().world > 1:
        values = values.clone()
        dist.all_reduce(values)
        values /= current().world
    return values


def shutdown() -> None:
    """Leave the process group this process joined in `init_distributed`."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if current().world > 1:
        dist.barrier()
