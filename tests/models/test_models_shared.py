"""Planning over a SharedMemory (memory K/V projected once) computes what the repeated-memory path computes."""

import pytest
import torch

from navcmpo.config import load_config
from navcmpo.eval.profile import synthetic_observation
from navcmpo.models.policy import build_policy
from tests.compare import assert_same_plan
from tests.synthetic import STATS


def _policy(method, *overrides):
    torch.manual_seed(0)
    cfg = load_config("tiny", overrides=[f"generator.method={method}", *overrides])
    return build_policy(cfg, STATS).eval(), cfg


def _repeated_plan(policy, obs, **kw):
    """The reference: plan with the memory repeated K times (no SharedMemory)."""
    policy.decoder.share = lambda cond, k: cond.repeat(k)
    try:
        return policy.plan(obs, **kw)
    finally:
        del policy.decoder.share


@pytest.mark.parametrize("method,overrides", [("navcmp", ()), ("navcmp", ("model.critic_goal=false",)),
                                              ("navdp", ()), ("flownav", ()), ("mp1", ())])
def test_plan_matches_the_repeated_memory_path(method, overrides):
    policy, cfg = _policy(method, *overrides)
    obs = synthetic_observation(cfg, batch=2, seed=3)
    fast = policy.plan(obs, seed=5, candidates=6)
    ref = _repeated_plan(policy, obs, seed=5, candidates=6)
    assert_same_plan(fast, ref)  # positions in metres; yaw only where the path's tangent defines it


def test_velocity_critic_and_cgtr_match_per_call():
    policy, cfg = _policy("navcmp")
    g = torch.Generator().manual_seed(2)
    B, K, d = 2, 3, cfg.model.d_model
    with torch.no_grad():
        cond = policy.encode(torch.randint(0, 255, (B, cfg.sim.rgb_history, cfg.sim.image_height, cfg.sim.image_width, 3),
                                           generator=g, dtype=torch.uint8),
                             torch.rand(B, cfg.sim.image_height, cfg.sim.image_width, generator=g) * 4,
                             torch.tensor([[3.0, 1.0], [2.0, -2.0]]))
        rep, shared = cond.repeat(K), policy.decoder.share(cond, K)
        z = torch.randn(B * K, 24, policy.generator.channels, generator=g)
        times = torch.tensor([[0.8, 0.2]]).repeat(B * K, 1)
        for a, b in zip(policy.decoder.velocity(z, times, shared), policy.decoder.velocity(z, times, rep)):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(policy.critic(z, policy.critic_memory(shared)),
                                   policy.critic(z, policy.critic_memory(rep)), atol=1e-5, rtol=1e-5)
    moved = policy.cgtr(z, policy.critic_memory(shared), 0.4, 1.0)
    torch.testing.assert_close(moved, policy.cgtr(z, policy.critic_memory(rep), 0.4, 1.0), atol=1e-5, rtol=1e-5)
    assert not torch.equal(moved, z)  # the refinement did move the candidates


def test_shared_path_refuses_per_candidate_times_and_is_off_in_training():
    policy, cfg = _policy("navcmp")
    cond = policy.encode(*[torch.as_tensor(v) for v in synthetic_observation(cfg).values()])
    shared = policy.decoder.share(cond, 2)
    with pytest.raises(ValueError, match="same flow times"):
        policy.decoder.velocity(torch.zeros(2, 24, policy.generator.channels), torch.tensor([[0.8, 0.2], [0.6, 0.2]]), shared)
    policy.train()
    assert policy.decoder.share(cond, 2).shared is None
