"""Stage 2 parts: the chain's log-probability, the frozen / sigma -> 0 chain, BC at init, GAE by hand."""

import numpy as np
import pytest
import torch

from navcmpo.config import load_config
from navcmpo.models.generators import Chain
from navcmpo.train.ppo import ChainActor, ReturnScaler, candidate_subset, gae, obs_tensors, policy_loss
from tests.compare import assert_same_waypoints


def _obs(n=3, seed=0):
    rng = np.random.default_rng(seed)
    return {"rgb": rng.integers(0, 255, (n, 2, 32, 32, 3), dtype=np.uint8),
            "depth": rng.uniform(0.2, 4.0, (n, 32, 32)).astype(np.float32),
            "goal": rng.uniform(-4, 4, (n, 2)).astype(np.float32)}


def _actor(policy, *sets):
    return ChainActor(policy, policy, load_config("tiny", overrides=list(sets)).stage2)


def _gen(seed=5):
    return torch.Generator().manual_seed(seed)


def test_log_prob_of_a_stored_step_is_the_closed_form_gaussian_over_the_executed_prefix(tiny_policy):
    actor = _actor(tiny_policy, "stage2.sigma=0.1")
    obs = _obs()
    chain = actor.act(obs, _gen()).chain
    C, P = actor.policy.generator.channels, actor.waypoints
    assert chain.states.shape == (actor.k_ft + 1, 3, 24, C) and actor.k_ft == 5 and P == 7  # go2: 0.3 + 0.4 m
    assert chain.guided is not None  # navcmp plans with CGTR: the last step reads the corrected state
    with torch.no_grad():
        cond = tiny_policy.encode(*obs_tensors(obs, "cpu"))
        logp = actor.log_prob(cond, chain)
        gen = tiny_policy.generator
        for j in range(actor.k_ft):
            mu = gen.step(chain.step_input(j), chain.start + j, chain.steps, cond)
            x = chain.states[j + 1]
            assert ((x - mu).abs() <= 0.1 * 3.0 + 1e-5).all()  # noise clipped at 3 sigma
            closed = (-0.5 * ((x - mu) / 0.1) ** 2 - np.log(0.1) - 0.5 * np.log(2 * np.pi))[:, :P].flatten(1).sum(1)
            assert torch.allclose(logp[:, j], closed, rtol=1e-5, atol=1e-3)  # a sum of 14 terms of size ~1
        # the CGTR step is scored around the corrected input, not the raw penultimate state
        raw = gen.step(chain.states[-2], chain.steps - 1, chain.steps, cond)
        assert not torch.allclose(raw, gen.step(chain.guided, chain.steps - 1, chain.steps, cond))
        # waypoints beyond the executed prefix are never driven: moving them leaves the likelihood (exactly: the
        # decoder is causal over waypoints, so the prefix's means never read them; masked terms add exact zeros)
        far = chain.states.clone()
        far[1:, :, P:] += 0.2
        assert torch.equal(actor.log_prob(cond, Chain(far, chain.guided, chain.start, chain.steps)), logp)
        near = chain.states.clone()
        near[1:, :, :P] += 0.2
        assert not torch.allclose(actor.log_prob(cond, Chain(near, chain.guided, chain.start, chain.steps)), logp)


def test_the_rollout_ranks_eval_candidates_and_explores_the_chosen_one(tiny_policy):
    """ChainActor.act ranks exactly eval's K candidates (NavPolicy.plan: CGTR, ranking, turn hold) for the same
    noise; what it executes is the chosen candidate's chain again with Gaussian last steps: eval's plan as
    sigma -> 0 or with no stochastic step, an explored one with noise."""
    obs = _obs()
    turn = np.array([1, 0, -1])
    actor = _actor(tiny_policy, "stage2.sigma=0.3", "stage2.candidates=4")
    noise, xi = actor.draw_noise(3, _gen(7))
    expected = tiny_policy.plan(obs, candidates=4, last_turn=turn, noise=noise)
    noisy = actor.act(obs, last_turn=turn, noise=(noise, xi))
    assert np.array_equal(noisy.candidates, expected.candidates) and np.array_equal(noisy.index, expected.index)
    assert not np.allclose(noisy.trajectory, expected.trajectory, atol=1e-3)
    frozen = _actor(tiny_policy, "stage2.ft_steps=0", "stage2.candidates=4")
    res = frozen.act(obs, last_turn=turn, noise=(noise, xi[:0]))
    assert_same_waypoints(res.trajectory, expected.trajectory)
    assert res.chain.states.shape[0] == 1
    tiny = _actor(tiny_policy, "stage2.sigma=1e-9", "stage2.sigma_min=0", "stage2.candidates=4")
    assert_same_waypoints(tiny.act(obs, last_turn=turn, noise=(noise, xi)).trajectory, expected.trajectory)
    assert expected.candidates.shape == (3, 4, 24, 3)


def test_bc_is_the_kl_of_the_chain_steps_from_stage_1_and_zero_at_initialisation(tiny_policy):
    from navcmpo.train.stage2 import _copy_policy

    fine = _copy_policy(tiny_policy, tiny_policy.cfg)
    actor = ChainActor(fine, tiny_policy, load_config("tiny", overrides=["stage2.sigma=0.2"]).stage2)
    obs = _obs()
    cond = fine.encode(*obs_tensors(obs, "cpu"))
    chain = actor.act(obs, _gen()).chain
    bc = actor.bc_loss(actor.step_means(cond, chain), cond, chain)
    assert float(bc.detach()) == 0.0 and bc.requires_grad
    with torch.no_grad():
        next(fine.decoder.parameters()).add_(0.05)
    means = actor.step_means(cond, chain)
    with torch.no_grad():
        ref = tiny_policy.generator.step_means(cond, chain)
    closed = sum(((m - r) ** 2).flatten(1).sum(1) for m, r in zip(means, ref)) / (2 * 0.2 ** 2)
    kl = actor.bc_loss(means, cond, chain)
    assert float(kl) > 0 and torch.allclose(kl, closed.mean())  # nats: the ratio's units, every waypoint


def test_the_batched_planner_plans_each_env_as_it_alone_for_the_same_noise(tiny_policy):
    """One forward pass over all environments' candidates gives each environment the plan it gets alone."""
    actor = _actor(tiny_policy, "stage2.sigma=0.2", "stage2.candidates=4")
    obs, turn = _obs(4, seed=3), np.array([1, 0, -1, 0])
    noise, xi = actor.draw_noise(4, _gen(11))
    batch = actor.act(obs, last_turn=turn, noise=(noise, xi))
    for e in range(4):
        one = actor.act({k: v[e:e + 1] for k, v in obs.items()}, last_turn=turn[e:e + 1],
                        noise=(noise[e:e + 1], xi[:, e:e + 1]))
        assert one.index[0] == batch.index[e]
        np.testing.assert_allclose(one.candidates[0], batch.candidates[e], atol=1e-5)
        np.testing.assert_allclose(one.scores[0], batch.scores[e], atol=1e-5)
        np.testing.assert_allclose(one.trajectory[0], batch.trajectory[e], atol=1e-5)
        torch.testing.assert_close(one.chain.states[:, 0], batch.chain.states[:, e], atol=1e-5, rtol=1e-5)


def test_gae_matches_a_hand_computed_case_with_a_termination_and_a_truncation():
    # one env, 4 steps: the episode terminates at step 1; a new one is truncated (time limit) at step 3
    r = np.array([[1.0], [2.0], [0.5], [1.0]])
    v = np.array([[0.5], [1.0], [0.2], [0.4]])
    nv = np.array([[1.0], [9.0], [0.4], [3.0]])  # V(next): 9 is a reset state (ignored), 3 = V(final obs)
    term = np.array([[False], [True], [False], [False]])
    trunc = np.array([[False], [False], [False], [True]])
    g, lam = 0.9, 0.8
    d3 = 1.0 + g * 3.0 - 0.4  # bootstrapped at the time limit
    d2 = 0.5 + g * 0.4 - 0.2
    d1 = 2.0 - 1.0  # terminal: no bootstrap
    d0 = 1.0 + g * 1.0 - 0.5
    a3, a2, a1 = d3, d2 + g * lam * d3, d1
    a0 = d0 + g * lam * a1
    adv, ret = gae(r, v, nv, term, trunc, g, lam)
    assert adv[:, 0] == pytest.approx([a0, a1, a2, a3])
    assert ret[:, 0] == pytest.approx(np.array([a0, a1, a2, a3]) + v[:, 0])


def test_return_scaler_and_clipped_surrogate():
    s = ReturnScaler(2, 0.99)
    out = s(np.array([10.0, -10.0]), np.array([False, True]))
    assert s.ret.tolist() == [10.0, 0.0] and np.all(np.abs(out) < 10.0)  # scaled by the std of the returns
    again = ReturnScaler(2, 0.99, s.state())  # a resumed run continues each env's running return
    assert again.ret.tolist() == [10.0, 0.0] and again.var == s.var
    off = ReturnScaler(2, 0.99, on=False)  # stage2.reward_scale=false
    assert off(np.array([10.0, -10.0]), np.array([False, True])).tolist() == [10.0, -10.0]
    logp_old = torch.zeros(2, 3)
    logp = torch.log(torch.tensor([[1.5, 1.0, 1.0], [0.5, 1.0, 1.0]]))
    loss, diag = policy_loss(logp, logp_old, torch.tensor([1.0, -1.0]), torch.ones(3), clip=0.2)
    # ratio 1.5 with A = 1 is clipped to 1.2; ratio 0.5 with A = -1 is clipped to 0.8
    assert float(loss) == pytest.approx(-(1.2 + 1 + 1 - 0.8 - 1 - 1) / 6)
    assert diag["clipfrac"] == pytest.approx(2 / 6) and diag["ratio_max"] == pytest.approx(1.5)


def test_the_critic_reads_a_subset_of_distinct_candidates_each_with_its_own_score():
    z = torch.arange(3 * 6, dtype=torch.float32).view(3, 6, 1, 1).expand(3, 6, 4, 2).clone()
    score = 10 * torch.arange(3 * 6, dtype=torch.float32).view(3, 6)
    sub_z, sub_score = candidate_subset(z, score, 4, torch.Generator().manual_seed(0))
    assert sub_z.shape == (3, 4, 4, 2) and sub_score.shape == (3, 4)
    torch.testing.assert_close(sub_score, 10 * sub_z[:, :, 0, 0])  # the pairing survives the draw
    for row in range(3):  # distinct candidates of that state's own K
        picked = sub_z[row, :, 0, 0].tolist()
        assert len(set(picked)) == 4 and all(6 * row <= v < 6 * row + 6 for v in picked)
    same_z, same_score = candidate_subset(z, score, None)
    assert same_z is z and same_score is score


def test_ddpm_chain_has_no_likelihood(tiny_policy):
    from navcmpo.errors import NavcmpoError
    from navcmpo.models.generators import make_generator

    gen = make_generator(load_config("tiny", overrides=["generator.method=navdp"]).generator, tiny_policy._velocity, 24)
    with pytest.raises(NavcmpoError, match="navcmp, mp1"):
        gen.log_prob(None, None, 0.1)


def test_episodes_run_on_across_collections_and_the_horizon_is_bootstrapped(tiny_cfg):
    """A second collect continues the first's episodes (obs, lengths), and GAE at the rollout horizon
    bootstraps from V(obs[S]) as a hand computation says."""
    from navcmpo.models.policy import build_policy
    from navcmpo.train.envs import make_vector_env, training_scenes
    from navcmpo.train.rollout import Collector
    from tests.synthetic import STATS

    torch.manual_seed(0)
    policy = build_policy(tiny_cfg, STATS).eval()
    actor = ChainActor(policy, policy, tiny_cfg.stage2)
    envs = make_vector_env(tiny_cfg, "go2", training_scenes(["cluttered-easy"], 0, 1), 2, False, actor.candidates)
    try:
        col = Collector(envs, actor, ReturnScaler(2, 0.99))
        col.reset([3, 4])
        a = col.collect(3, _gen(1))
        b = col.collect(3, _gen(2))
    finally:
        envs.close()
    assert not (a.terminated | a.truncated).any()  # 1.5 s: nobody arrives or sticks yet
    for k in a.obs:
        assert np.array_equal(a.obs[k][3], b.obs[k][0]), k  # the same state: the episode went on
    assert np.array_equal(col.ep_len, [6, 6])
    # one env, the horizon cuts a running episode after 2 steps: no done, bootstrap from V(obs[S]) = 2.0
    r, v, nv = np.array([[1.0], [0.5]]), np.array([[0.3], [0.6]]), np.array([[0.6], [2.0]])
    none = np.zeros((2, 1), bool)
    g, lam = 0.9, 0.5
    d1 = 0.5 + g * 2.0 - 0.6
    d0 = 1.0 + g * 0.6 - 0.3
    adv, _ = gae(r, v, nv, none, none, g, lam)
    assert adv[:, 0] == pytest.approx([d0 + g * lam * d1, d1])


def test_critic_targets_use_the_adapted_robots_d_safe(tiny_cfg):
    """Stage 1 labels may have used another radius (labels.robot_radius); adaptation scores with go2's."""
    from navcmpo.data.labels import critic_scores
    from navcmpo.frames import poses_to_world
    from navcmpo.sim.robots import get_robot
    from navcmpo.train.envs import TrainEnv, training_scenes

    cfg = tiny_cfg.model_copy(update={"labels": tiny_cfg.labels.model_copy(update={"robot_radius": 0.3})})
    env = TrainEnv(cfg, "go2", training_scenes(["cluttered-easy"], 0, 1), candidates=3)
    try:
        env.reset(seed=0)
        d_safe = get_robot("go2").radius + cfg.labels.safety_margin
        assert env.d_safe == pytest.approx(d_safe) and env.action_space.shape == (4, 24, 3)
        pose, goal = env.env.pose.copy(), env.env.goal.copy()
        rng = np.random.default_rng(0)
        trajs = np.cumsum(rng.normal(0.1, 0.1, (3, 24, 3)), axis=1)
        _, _, _, _, info = env.step(np.concatenate([trajs[:1], trajs]))
        world = poses_to_world(trajs, pose)
        want = critic_scores(world, env._obstacles(), goal, d_safe, cfg.labels.lambda_c, cfg.labels.lambda_g)
        assert info["candidate_scores"] == pytest.approx(want, abs=1e-5)
    finally:
        env.close()
