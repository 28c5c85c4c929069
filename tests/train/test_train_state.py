"""Trainer state: RNG states, optimizer state and EMA survive a save and restore through safetensors + JSON."""

import json
import random

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from navcmpo.train.state import EMA, load_optimizer_state, optimizer_state, rng_state, set_rng_state


def _through_files(tmp_path, tensors: dict, meta: dict) -> tuple[dict, dict]:
    """What a checkpoint directory gives back: tensors via safetensors, meta via JSON."""
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp_path / "t.safetensors"))
    return load_file(str(tmp_path / "t.safetensors")), json.loads(json.dumps(meta))


def _draws() -> tuple:
    return torch.rand(3).tolist(), np.random.rand(3).tolist(), [random.random() for _ in range(3)]


def test_rng_state_restores_every_generator(tmp_path):
    torch.manual_seed(1), np.random.seed(2), random.seed(3)
    tensors, meta = _through_files(tmp_path, *rng_state())
    first = _draws()
    assert _draws() != first  # the generators moved on
    set_rng_state(tensors, meta)
    assert _draws() == first


def _model_and_opt():
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    return model, torch.optim.AdamW(model.parameters(), lr=1e-2)


def _step(model, opt, seed: int) -> None:
    opt.zero_grad()
    model(torch.randn(4, 3, generator=torch.Generator().manual_seed(seed))).pow(2).sum().backward()
    opt.step()


def test_optimizer_state_round_trip_continues_identically(tmp_path):
    model, opt = _model_and_opt()
    for i in range(3):
        _step(model, opt, i)
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    tensors, meta = _through_files(tmp_path, *optimizer_state(opt))
    assert any(k.endswith("/exp_avg") for k in tensors) and meta["param_groups"][0]["lr"] == pytest.approx(1e-2)
    _step(model, opt, 3)
    want = {k: v.clone() for k, v in model.state_dict().items()}

    other, opt2 = _model_and_opt()
    other.load_state_dict(weights)
    load_optimizer_state(opt2, tensors, meta)
    _step(other, opt2, 3)
    for k in want:
        torch.testing.assert_close(other.state_dict()[k], want[k], rtol=0, atol=0)


def test_ema_averages_floats_and_copies_the_rest():
    model = torch.nn.BatchNorm1d(2)
    ema = EMA(model, decay=0.5)
    with torch.no_grad():
        model.weight.fill_(3.0)  # from 1.0
    model.num_batches_tracked.fill_(7)
    ema.update(model)
    torch.testing.assert_close(ema.shadow["weight"], torch.full((2,), 2.0))
    assert int(ema.shadow["num_batches_tracked"]) == 7
