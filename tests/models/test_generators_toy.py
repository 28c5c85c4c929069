"""The generators learn a 2D toy distribution (MeanFlow one-step samples, DDPM / FM losses)."""

import pytest
import torch

from navcmpo.config import load_config
from navcmpo.models.generators import dispersive_loss, make_generator
from .toy import ToyNet, sliced_wasserstein, toy_cond, toy_data


def _setup(method: str, *overrides: str):
    torch.manual_seed(0)
    cfg = load_config("tiny", overrides=[f"generator.method={method}", *overrides])
    gen = make_generator(cfg.generator, None, waypoints=1)
    net = ToyNet(gen.n_times)
    gen.net = net
    return gen, net


def _train(gen, net, iters: int, batch: int = 256, lr: float = 3e-3) -> list[float]:
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    g = torch.Generator().manual_seed(1)
    losses = []
    for _ in range(iters):
        loss, terms = gen.loss(toy_data(batch, g), toy_cond(batch))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(terms["gen_mse"])
    return losses


def _one_step_distance(gen, n: int = 1024) -> float:
    with torch.no_grad():
        noise = torch.randn(n, 1, 2, generator=torch.Generator().manual_seed(2))
        x = gen.sample(toy_cond(n), 1, noise=noise)
    data = toy_data(n, torch.Generator().manual_seed(3))
    return sliced_wasserstein(x[:, 0], data[:, 0])


def test_meanflow_one_step_samples_approach_the_data():
    # on 2 dimensions the per-sample error is tiny and p = 1 over-normalises it; p = 0.5 learns in seconds
    gen, net = _setup("navcmp", "generator.adaptive_p=0.5")
    before = _one_step_distance(gen)
    _train(gen, net, 600)
    after = _one_step_distance(gen)
    assert after < 0.6 * before, (before, after)


@pytest.mark.parametrize("method", ["navdp", "flownav"])
def test_generator_losses_fall(method):
    gen, net = _setup(method)
    losses = _train(gen, net, 300)
    first, last = sum(losses[:30]) / 30, sum(losses[-30:]) / 30
    assert last < 0.7 * first, (first, last)


def test_dispersive_loss_rewards_spread_features():
    same = torch.ones(8, 4)
    spread = torch.randn(8, 4, generator=torch.Generator().manual_seed(0))
    assert abs(float(dispersive_loss(same))) < 1e-6
    assert float(dispersive_loss(spread)) < -0.2
