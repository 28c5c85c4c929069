"""Policy: MeanFlow JVP vs finite differences, the total loss, CGTR, planning."""

import numpy as np
import pytest
import torch

from navcmpo.config import load_config
from navcmpo.methods import METHODS
from navcmpo.models.heads import Condition
from navcmpo.models.policy import build_policy

from tests.synthetic import STATS, synthetic_batch


def _policy(method="navcmp", *overrides, preset="tiny"):
    torch.manual_seed(0)
    cfg = load_config(preset, overrides=[f"generator.method={method}", *overrides])
    return build_policy(cfg, STATS), cfg


def test_meanflow_jvp_matches_central_differences():
    policy, cfg = _policy()
    policy = policy.double()
    gen = policy.generator
    g = torch.Generator().manual_seed(1)
    B, d = 3, cfg.model.d_model
    cond = Condition(torch.randn(B, cfg.model.num_queries, d, generator=g, dtype=torch.float64),
                     torch.randn(B, 1, d, generator=g, dtype=torch.float64))
    C = gen.channels
    z = torch.randn(B, 24, C, generator=g, dtype=torch.float64)
    v = torch.randn(B, 24, C, generator=g, dtype=torch.float64)
    t = torch.tensor([0.9, 0.6, 0.3], dtype=torch.float64)
    r = torch.tensor([0.2, 0.6, 0.1], dtype=torch.float64)
    u, u_tgt, _ = gen.target(z, r, t, v, cond)
    dudt = (v - u_tgt) / (t - r).clamp(0, 1)[:, None, None]
    h = 1e-7  # the sinusoidal time embedding has high frequencies: a small step, in float64
    with torch.no_grad():
        up, _ = gen._u(z + h * v, r, t + h, cond)
        um, _ = gen._u(z - h * v, r, t - h, cond)
    fd = (up - um) / (2 * h)
    keep = (t - r) > 0  # where r = t the target does not use du/dt
    torch.testing.assert_close(dudt[keep], fd[keep], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(u, gen._u(z, r, t, cond)[0])


@pytest.mark.parametrize("method", list(METHODS))
def test_total_loss_trains_every_part(method):
    policy, cfg = _policy(method)
    loss, terms = policy.compute_loss(synthetic_batch(cfg, 4))
    loss.backward()
    assert torch.isfinite(loss) and {"gen", "critic", "aux", "loss"} <= set(terms)
    assert ("opp" in terms) == METHODS[method].opp  # OPP belongs to NavCMP unless configured
    # the encoders get gradients although only the decoder runs under the JVP
    enc = [p.grad for p in policy.obs_encoder.parameters() if p.grad is not None]
    assert enc and sum(float(g.abs().sum()) for g in enc) > 0
    assert policy.decoder.critic_out.weight.grad.abs().sum() > 0


def test_no_opp_switch():
    policy, cfg = _policy("navcmp", "stage1.opp=false")
    _, terms = policy.compute_loss(synthetic_batch(cfg, 2))
    assert "opp" not in terms


def test_cgtr_raises_the_critic_score_on_average():
    policy, cfg = _policy()
    policy.eval()
    b = synthetic_batch(cfg, 8, seed=3)
    with torch.no_grad():
        cond = policy.encode(b["rgb"], b["depth"], b["goal"])
    z = torch.randn(8, 24, policy.generator.channels, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        mem = policy.critic_memory(cond)
        before = policy.critic(z, mem)
        z2 = policy.cgtr(z, mem, eta=0.4, delta=1.0)
        after = policy.critic(z2, mem)
    # scaled_xy: the step is taken on the waypoints in metres, each candidate's L2 norm clipped at delta
    step = (policy.denormalize(z2) - policy.denormalize(z))[..., :2].flatten(1).norm(dim=1)
    assert float(step.max()) <= 0.4 + 1e-5
    assert float(step.min()) > 0
    assert float((after - before).mean()) > 0


@pytest.mark.parametrize("steps", [1, 3])
def test_plan_applies_cgtr_once_and_returns_the_best(steps, monkeypatch):
    policy, cfg = _policy()
    b = synthetic_batch(cfg, 3, seed=5)
    obs = {k: b[k].numpy() for k in ("rgb", "depth", "goal")}
    calls = []
    real = policy.cgtr
    monkeypatch.setattr(policy, "cgtr", lambda z, m, e, d: calls.append(z.shape) or real(z, m, e, d))
    res = policy.plan(obs, candidates=5, steps=steps, profile=True, seed=0)
    assert calls == [(15, 24, policy.generator.channels)]
    assert res.trajectory.shape == (3, 24, 3) and res.candidates.shape == (3, 5, 24, 3) and res.scores.shape == (3, 5)
    best = res.scores.argmax(1)
    for i in range(3):
        assert (res.trajectory[i] == res.candidates[i, best[i]]).all()
    assert len(res.timings_ms["generate_steps"]) == steps
    assert {"encode", "generate", "cgtr", "rank"} <= set(res.timings_ms)
    off = policy.plan(obs, candidates=5, steps=steps, cgtr=False, seed=0)
    assert len(calls) == 1 and off.timings_ms == {}


def test_plan_is_reproducible_with_a_seed_and_waypoints_follow_the_stats(deterministic):
    policy, cfg = _policy("navdp")
    b = synthetic_batch(cfg, 2, seed=6)
    obs = {k: b[k] for k in ("rgb", "depth", "goal")}
    a, c = policy.plan(obs, seed=1), policy.plan(obs, seed=1)
    assert (a.candidates == c.candidates).all()
    x0 = policy.normalize(b["traj"])
    torch.testing.assert_close(policy.denormalize(x0)[..., :2], b["traj"][..., :2], atol=1e-5, rtol=0)


@pytest.mark.parametrize("critic_goal", [True, False])
def test_critic_sees_the_goal_unless_an_old_checkpoint_says_not(critic_goal):
    policy, cfg = _policy("navcmp", f"model.critic_goal={str(critic_goal).lower()}")
    policy.eval()
    b = synthetic_batch(cfg, 1, seed=5)
    z = torch.randn(1, 24, policy.generator.channels, generator=torch.Generator().manual_seed(6))
    scores = []
    with torch.no_grad():
        for goal in ([3.0, 0.0], [0.0, -3.0]):
            cond = policy.encode(b["rgb"], b["depth"], torch.tensor([goal]))
            scores.append(float(policy.critic(z, policy.critic_memory(cond))))
    assert (scores[0] != scores[1]) == critic_goal


def test_ddpm_refuses_more_steps_than_it_was_trained_with():
    from navcmpo.errors import NavcmpoError

    policy, cfg = _policy("navdp")
    b = synthetic_batch(cfg, 1)
    with pytest.raises(NavcmpoError, match="at most generator.ddpm_train_steps = 10"):
        policy.plan({k: b[k] for k in ("rgb", "depth", "goal")}, steps=20)


def test_fallback_turns_in_place_towards_the_goal_side_when_every_score_is_low():
    policy, cfg = _policy()
    b = synthetic_batch(cfg, 2, seed=7)
    goal = np.array([[2.0, 1.0], [2.0, -1.0]], np.float32)
    obs = {"rgb": b["rgb"].numpy(), "depth": b["depth"].numpy(), "goal": goal}
    off = policy.plan(obs, candidates=3, seed=0)
    assert not off.fallback.any()
    on = policy.plan(obs, candidates=3, seed=0, fallback=1e9)  # no score clears it
    assert on.fallback.all() and (on.candidates == off.candidates).all()
    assert np.allclose(on.trajectory[..., 0], 0.0)  # no forward motion: the tracker turns on the spot
    assert (on.trajectory[0, :, 1] > 0).all() and (on.trajectory[1, :, 1] < 0).all()


def test_tangent_yaw_holds_the_heading_where_the_path_stops():
    from navcmpo.models.trajectory import tangent_yaw

    xy = torch.tensor([[[0.1, 0.0], [0.1, 0.1], [0.1, 0.1], [0.0, 0.1]]])
    np.testing.assert_allclose(tangent_yaw(xy)[0].numpy(), [0.0, np.pi / 2, np.pi / 2, np.pi], atol=1e-6)


def test_hold_turn_passes_over_candidates_that_turn_in_place_against_the_last_plan():
    from navcmpo.sim.control import turn_side

    policy, cfg = _policy()
    b = synthetic_batch(cfg, 1, seed=3)
    obs = {k: b[k].numpy() for k in ("rgb", "depth", "goal")}
    for seed in range(50):  # an untrained policy's candidates point anywhere: find a turning choice with others
        free = policy.plan(obs, candidates=8, seed=seed)
        side, sides = int(turn_side(free.trajectory[0])), turn_side(free.candidates[0])
        if side != 0 and (sides != side).any():
            break
    else:
        pytest.fail("no seed gave a choice that turns in place beside a candidate that does not")
    held = policy.plan(obs, candidates=8, seed=seed, last_turn=[-side])
    assert int(turn_side(held.trajectory[0])) != side
    np.testing.assert_array_equal(held.candidates, free.candidates)
    np.testing.assert_array_equal(held.scores, free.scores)
    off = policy.plan(obs, candidates=8, seed=seed, last_turn=[-side], hold_turn=False)
    np.testing.assert_array_equal(off.trajectory, free.trajectory)


def test_hold_turn_keeps_the_ranking_where_every_candidate_turns_against():
    from navcmpo.models.policy import rank

    s = 0.1 * torch.arange(1, 5, dtype=torch.float32)[:, None]
    left, right, ahead = (torch.cat([x * s, y * s, 0 * s], 1) for x, y in ((0, 1), (0, -1), (1, 0)))
    cands = torch.stack([torch.stack([left, right, ahead]), torch.stack([left, left, left])]).numpy()  # (B=2, K=3, W, 3)
    scores = np.array([[3.0, 2.0, 1.0], [1.0, 3.0, 2.0]])
    assert rank(cands, scores, [-1, -1]).tolist() == [1, 1]  # row 0: left passed over; row 1: all turn left
    assert rank(cands, scores, [0, 0]).tolist() == [0, 1]


def test_the_guard_passes_over_plans_that_push_into_the_grid_before_the_turn_hold():
    from navcmpo.models.policy import rank
    from navcmpo.sim.memory import drives_into

    g, cell = 32, 0.1
    grid = np.zeros((1, 2, g, g), np.float32)
    grid[0, 0, 14:18, 19] = 1.0  # a wall 0.35 m to the left (cells x -0.2..0.2 m, y 0.3..0.4 m): centres 0.35 m off
    s = 0.1 * np.arange(1, 11)[:, None]
    left, right, ahead = (np.concatenate([x * s, y * s, 0 * s], 1) for x, y in ((0, 1), (0, -1), (1, 0)))
    cands = np.stack([left, right, ahead])[None]  # (1, 3, W, 3)
    blocked = drives_into(grid, cands, cell, radius=0.3)
    assert blocked.tolist() == [[True, False, False]]  # into the wall; away from it; along it, no closer
    assert not drives_into(np.zeros_like(grid), cands, cell, radius=0.3).any()
    assert not drives_into(grid, cands, cell, radius=0.3, reach=0.05).any()  # the wall is further along the path
    scores = np.array([[3.0, 2.0, 1.0]])
    assert rank(cands, scores, blocked=blocked).tolist() == [1]
    assert rank(cands, scores, [1], blocked=blocked).tolist() == [2]  # then the hold: right turns against left
    assert rank(cands, scores, blocked=np.ones_like(blocked)).tolist() == [0]  # all blocked: the critic's choice
    # the hold passes over what turns against only while something else is left: right, not the blocked left
    assert rank(cands[:, :2], scores[:, :2], [1], blocked=blocked[:, :2]).tolist() == [1]


def test_the_guard_margin_widens_the_body_it_keeps_off_the_grid():
    from navcmpo.errors import NavcmpoError
    from navcmpo.methods import resolve_plan
    from navcmpo.sim.memory import drives_into

    g, cell = 32, 0.1
    grid = np.zeros((1, 2, g, g), np.float32)
    grid[0, 0, 21, 19] = 1.0  # one occupied cell centred 0.55 m ahead, 0.35 m to the left
    s = 0.1 * np.arange(1, 11)[:, None]
    ahead, right = (np.concatenate([x * s, y * s, 0 * s], 1) for x, y in ((1, 0), (0, -1)))
    cands = np.stack([ahead, right])[None]  # ahead passes the cell 0.35 m off; right moves away from it
    assert drives_into(grid, cands, cell, radius=0.3).tolist() == [[False, False]]  # the edge 5 cm clear
    assert drives_into(grid, cands, cell, radius=0.3 + 0.15).tolist() == [[True, False]]
    _, cfg = _policy()
    assert resolve_plan(cfg)["guard_margin"] == cfg.plan.guard_margin
    assert resolve_plan(cfg, guard_margin=0.15)["guard_margin"] == 0.15
    with pytest.raises(NavcmpoError, match="--guard-margin -0.1: must be at least 0"):
        resolve_plan(cfg, guard_margin=-0.1)


def test_a_forked_critic_scores_plans_with_its_own_projections():
    policy, cfg = _policy()
    policy.fork_critic()
    with torch.no_grad():  # the fork now differs from the generator's decoder
        for p in policy.critic_decoder.parameters():
            p.add_(0.05 * torch.randn_like(p))
    b = synthetic_batch(cfg, 1, seed=5)
    obs = {k: b[k].numpy() for k in ("rgb", "depth", "goal")}
    res = policy.plan(obs, candidates=3, seed=0, cgtr=False)
    with torch.no_grad():
        cond = policy.encode(b["rgb"], b["depth"], b["goal"])
        z = policy.normalize(torch.as_tensor(res.candidates[0]).float())
        direct = policy.critic(z, policy.critic_memory(cond).repeat_interleave(3, 0))  # no shared K/V
        generator_kv = policy.decoder.critic(z, policy.critic_memory(policy.decoder.share(cond, 3)))
    np.testing.assert_allclose(res.scores[0], direct.numpy(), atol=1e-4)
    assert not np.allclose(res.scores[0], generator_kv.numpy(), atol=1e-4)


def test_an_odometry_policy_reads_its_poses_and_says_when_they_are_missing():
    policy, cfg = _policy("navcmp", "sim.odometry=3")
    batch = synthetic_batch(cfg, 4)
    assert batch["odom"].shape == (4, 3, 3)
    loss, _ = policy.compute_loss(batch)
    loss.backward()
    # the poses reach the loss: the output layer (zero at initialisation) gets a gradient
    assert policy.goal_embed.odom[-1].weight.grad.abs().sum() > 0
    obs = {k: batch[k] for k in ("rgb", "depth", "goal")}
    with pytest.raises(ValueError, match=r"reads odometry: expected odom \(B, 3, 3\), got none"):
        policy.plan(obs, seed=0)
    torch.nn.init.normal_(policy.goal_embed.odom[-1].weight)
    a = policy.plan({**obs, "odom": batch["odom"]}, seed=0).trajectory
    b = policy.plan({**obs, "odom": torch.zeros_like(batch["odom"])}, seed=0).trajectory
    assert not np.allclose(a, b)  # the plan depends on where the robot was


def test_a_memory_policy_reads_its_grid_and_says_when_it_is_missing():
    """With sim.memory the local grid's tokens join the fused memory of every method: the loss reaches the grid
    encoder, the plan depends on the grid, and a missing grid is named."""
    for method in ("navcmp", "navdp"):
        policy, cfg = _policy(method, "sim.memory=2", "sim.memory_cells=16")
        batch = synthetic_batch(cfg, 4)
        assert batch["grid"].shape == (4, 2, 16, 16)
        loss, _ = policy.compute_loss(batch)
        loss.backward()
        assert policy.obs_encoder.grid_enc.net[0].weight.grad.abs().sum() > 0
        obs = {k: batch[k] for k in ("rgb", "depth", "goal")}
        with pytest.raises(ValueError, match=r"reads the local grid \(sim.memory\): expected grid \(B, 2, 16, 16\), "
                                             r"got none"):
            policy.plan(obs, seed=0)
        a = policy.plan({**obs, "grid": batch["grid"]}, seed=0).scores
        b = policy.plan({**obs, "grid": torch.zeros_like(batch["grid"])}, seed=0).scores
        assert not np.allclose(a, b)


def test_a_nogoal_policy_plans_without_a_goal_and_a_point_goal_policy_refuses():
    """With model.goal_kinds [point, none] a NaN goal is no goal: it trains (the learned token gets a gradient,
    the auxiliary goal loss skips it) and plans, with NavDP's -10 for candidates shorter than 1 m; a policy
    trained for point goals only names the missing training."""
    from navcmpo.models.policy import NOGOAL_SHORT_PENALTY, nogoal_scores

    policy, cfg = _policy("navcmp", "model.goal_kinds=[point, none]")
    batch = synthetic_batch(cfg, 4)
    batch["goal"][:2] = float("nan")
    loss, terms = policy.compute_loss(batch)
    assert torch.isfinite(loss) and np.isfinite(terms["aux"])
    loss.backward()
    assert policy.goal_embed.none_token.grad.abs().sum() > 0
    obs = {k: batch[k] for k in ("rgb", "depth", "goal")}
    res = policy.plan(obs, seed=0)
    assert np.isfinite(res.trajectory).all() and np.isfinite(res.scores).all()
    # the rule itself: a plan ending 0.5 m out, or one that drives 2 m and comes back, loses 10 without a goal
    cands = np.zeros((2, 3, 24, 3))
    cands[:, 0, :, 0] = np.linspace(0.02, 0.5, 24)
    cands[:, 1, :, 0] = np.linspace(0.1, 2.4, 24)
    cands[:, 2, :, 0] = np.r_[np.linspace(0.1, 1.0, 12), np.linspace(0.9, 0.1, 12)]
    scores = np.zeros((2, 3), np.float32)
    out = nogoal_scores(cands, scores, np.array([[np.nan, np.nan], [3.0, 0.0]]))
    P = NOGOAL_SHORT_PENALTY
    np.testing.assert_array_equal(out, [[P, 0.0, P], [0.0, 0.0, 0.0]])
    assert out.dtype == scores.dtype
    # the fallback turns in place to the side the plan leans to where there is no goal
    from navcmpo.models.policy import turn_in_place

    plans = torch.zeros(2, 24, 3)
    plans[0, :, 1], plans[1, :, 1] = -0.3, 0.3
    home = turn_in_place(torch.tensor([[np.nan, np.nan], [1.0, -2.0]]), 24, plans=plans)
    assert home[0, -1, 1] < 0 and home[1, -1, 1] < 0  # the plan's right; the goal's right

    point_only, _ = _policy("navcmp")
    with pytest.raises(ValueError, match=r"trained for point goals only .*model.goal_kinds=\[point, none\]"):
        point_only.plan(obs, seed=0)


def test_plans_without_a_goal_get_the_nogoal_guard_margin(monkeypatch):
    """plan.nogoal_guard_margin for the environments without a goal, plan.guard_margin for those with one, in one
    batch; drives_into takes a radius per row; --guard-margin's resolve gives both."""
    from navcmpo.methods import resolve_plan
    from navcmpo.models import policy as P
    from navcmpo.sim.memory import drives_into

    g, cell = 32, 0.1
    grid = np.zeros((2, 2, g, g), np.float32)
    grid[:, 0, 21, 19] = 1.0  # one occupied cell centred 0.55 m ahead, 0.35 m to the left
    s = 0.1 * np.arange(1, 11)[:, None]
    ahead = np.concatenate([s, 0 * s, 0 * s], 1)
    cands = np.stack([ahead[None], ahead[None]])  # (2, 1, W, 3)
    assert drives_into(grid, cands, cell, radius=np.array([0.3, 0.45])).tolist() == [[False], [True]]
    _, cfg = _policy("navcmp", "plan.nogoal_guard_margin=0.3")
    res = resolve_plan(cfg)
    assert (res["guard_margin"], res["nogoal_guard_margin"]) == (0.0, 0.3)
    both = resolve_plan(cfg, guard_margin=0.1, nogoal_guard_margin=0.1)
    assert (both["guard_margin"], both["nogoal_guard_margin"]) == (0.1, 0.1)
    goal = np.array([[2.0, 0.0], [np.nan, np.nan], [np.nan, np.nan]])
    image = {"image": np.array([False, False, True])}  # an image goal is a goal
    assert P.guard_margins(res, goal, image).tolist() == [0.0, 0.3, 0.0]

    policy, cfg = _policy("navcmp", "sim.memory=2", "sim.memory_cells=32", "model.goal_kinds=[point, none]",
                          "plan.guard=true", "plan.nogoal_guard_margin=0.3")
    batch = synthetic_batch(cfg, 2, seed=5)
    obs = {k: batch[k].numpy() for k in ("rgb", "depth", "goal", "grid")}
    obs["goal"][1] = np.nan
    seen = []
    real = P.guard_mask
    monkeypatch.setattr(P, "guard_mask", lambda c, o, k, r, m: seen.append(np.asarray(m).tolist()) or real(c, o, k, r, m))
    policy.plan(obs, seed=0, candidates=4)
    policy.plan(obs, seed=0, candidates=4, guard_margin=0.1, nogoal_guard_margin=0.1)
    assert seen == [[0.0, 0.3], [0.1, 0.1]]


def test_the_guarded_plan_never_executes_a_blocked_candidate_while_another_is_free():
    """plan(guard=True) on a grid with a wall across the critic's first choice: the same candidates and scores,
    and the executed one is the best the guard leaves (sim.memory.drives_into with the given radius)."""
    from navcmpo.sim.memory import drives_into

    policy, cfg = _policy("navcmp", "sim.memory=2", "sim.memory_cells=32")
    batch = synthetic_batch(cfg, 1, seed=5)
    obs = {k: batch[k] for k in ("rgb", "depth", "goal")}
    grid = torch.zeros_like(batch["grid"])
    free = policy.plan({**obs, "grid": grid}, seed=0, candidates=8, hold_turn=False)
    x, y = free.trajectory[0, 4, :2]  # a wall of cells around the chosen plan's fifth waypoint
    i, j = int(np.floor(x / cfg.sim.memory_cell + 16)), int(np.floor(y / cfg.sim.memory_cell + 16))
    grid[0, 0, max(i - 1, 0):i + 2, max(j - 1, 0):j + 2] = 1.0
    off = policy.plan({**obs, "grid": grid}, seed=0, candidates=8, hold_turn=False, guard=False)
    on = policy.plan({**obs, "grid": grid}, seed=0, candidates=8, hold_turn=False, guard=True, radius=0.3)
    np.testing.assert_array_equal(on.candidates, off.candidates)
    np.testing.assert_array_equal(on.scores, off.scores)
    blocked = drives_into(grid.numpy(), on.candidates, cfg.sim.memory_cell, 0.3)[0]
    assert blocked[off.index[0]] and not blocked.all()
    assert not blocked[on.index[0]]
    assert on.scores[0, on.index[0]] == on.scores[0][~blocked].max()
