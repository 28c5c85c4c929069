"""Stage 2 runs on the tiny preset: diagnostics, checkpoints eval loads, resume, the non-finite stop, bad input."""

import json

import numpy as np
import pytest
import torch

from navcmpo.config import load_config
from navcmpo.errors import NavcmpoError
from navcmpo.train.stage2 import train_stage2


def _cfg(*sets):
    return load_config("tiny", overrides=list(sets))


def _curve(out):
    return [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]


def test_a_run_logs_the_diagnostics_and_writes_a_navcmpo_checkpoint(tiny_init, tmp_path):
    from navcmpo.eval.policy_spec import load_agent

    out = train_stage2(_cfg(), tiny_init, tmp_path / "s2", progress=False)
    rows = _curve(out)
    assert [r["iter"] for r in rows] == [1, 2] and rows[-1]["env_steps"] == 24
    for key in ("progress", "clearance", "collision", "success", "stuck", "reward", "policy_loss", "value_loss",
                "bc_loss", "critic_loss", "approx_kl", "clipfrac", "explained_variance", "ratio_min", "ratio_mean",
                "ratio_max", "logp_old_min", "logp_new_max", "sigma", "grad_norm", "rollout_s", "logprob_s", "update_s",
                "steps_per_s", "success_rate", "return_auc", "critic_rank_corr", "chosen_score_gap", "value_warmup"):
        assert key in rows[0], key
    assert rows[0]["ratio_first_dev"] <= 1e-6  # before the first step the update's log-probs are the rollout's
    doc = json.loads((out / "config.json").read_text())
    assert doc["method"] == "navcmpo" and doc["parents"][0]["path"] == str(tiny_init) and doc["iteration"] == 2
    agent, cfg = load_agent(str(out))
    assert agent.method == "navcmpo" and cfg.stage2.robot == "go2"
    start = load_agent(str(tiny_init))[0].policy.state_dict()
    moved = [k for k, v in agent.policy.state_dict().items() if k in start and not torch.equal(v, start[k])]
    assert any("decoder" in k for k in moved) and any("obs_encoder" in k for k in moved)


def test_frozen_encoders_train_the_decoder_and_value_head_only(tiny_init, tmp_path):
    from navcmpo.models.checkpoint import load_policy

    out = train_stage2(_cfg("stage2.train_encoder=false"), tiny_init, tmp_path / "s2", progress=False)
    rows = _curve(out)
    assert rows[0]["ratio_first_dev"] <= 1e-6 and all(np.isfinite(r["value_loss"]) for r in rows)
    start = load_policy(tiny_init)[0].state_dict()
    moved = {k for k, v in load_policy(out)[0].state_dict().items() if k in start and not torch.equal(v, start[k])}
    assert any(k.startswith("decoder") for k in moved)
    assert not any(k.startswith(("obs_encoder", "goal_embed")) for k in moved)


class _Killed(Exception):
    pass


def test_resume_after_a_kill_reproduces_the_curve(tiny_init, tmp_path, monkeypatch, deterministic):
    from navcmpo.models.checkpoint import load_policy
    from navcmpo.train import stage2

    cfg = _cfg("stage2.iters=3")
    full = train_stage2(cfg, tiny_init, tmp_path / "full", progress=False)
    real_save = stage2._Stage2Run.save

    def save_then_die(run, finished):  # killed right after the checkpoint of iteration 2
        real_save(run, finished)
        if run.it == 2:
            raise _Killed

    monkeypatch.setattr(stage2._Stage2Run, "save", save_then_die)
    with pytest.raises(_Killed):
        train_stage2(cfg, tiny_init, tmp_path / "part", progress=False)
    monkeypatch.setattr(stage2._Stage2Run, "save", real_save)
    part = train_stage2(cfg, tiny_init, tmp_path / "part", resume=True, progress=False)
    a, b = _curve(full), _curve(part)
    assert [r["iter"] for r in b] == [1, 2, 3]
    # both runs in this process round alike on any CPU: resume is bit-exact, not merely close
    for key in ("reward", "policy_loss", "value_loss", "bc_loss", "critic_loss", "approx_kl"):
        assert [r[key] for r in a] == [r[key] for r in b], key
    wa, wb = load_policy(full)[0].state_dict(), load_policy(part)[0].state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_a_non_finite_loss_stops_with_the_iteration_and_keeps_the_last_checkpoint(tiny_init, tmp_path, monkeypatch):
    from navcmpo.train import ppo

    real = ppo.ChainActor.bc_loss
    calls = []

    def poisoned(self, *args):  # BC blows up in the second iteration
        calls.append(1)
        loss = real(self, *args)
        return loss * float("nan") if len(calls) > 4 else loss

    monkeypatch.setattr(ppo.ChainActor, "bc_loss", poisoned)
    with pytest.raises(NavcmpoError, match=r"loss is not finite at iteration 2 .*bc_loss=nan.*from iteration 1"):
        train_stage2(_cfg("stage2.iters=3"), tiny_init, tmp_path / "o", progress=False)
    assert json.loads((tmp_path / "o" / "config.json").read_text())["iteration"] == 1


def test_bad_input_fails_before_training(tiny_init, tmp_path):
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy

    cfg = _cfg("generator.method=navdp")
    navdp = save_checkpoint(tmp_path / "navdp", build_policy(cfg, {"delta_mean": [0.1, 0, 0], "delta_std": [1, 1, 1]}),
                            cfg, {"delta_mean": [0.1, 0, 0], "delta_std": [1, 1, 1]})
    with pytest.raises(NavcmpoError, match="navdp checkpoint; Stage 2 fine-tunes a MeanFlow chain: .*navcmp or mp1"):
        train_stage2(_cfg(), navdp, tmp_path / "a", progress=False)
    with pytest.raises(NavcmpoError, match="unknown robot 'spot'; valid: dingo, go2"):
        _cfg("stage2.robot=spot")
    with pytest.raises(NavcmpoError, match="no such checkpoint directory"):
        train_stage2(_cfg(), tmp_path / "none", tmp_path / "b", progress=False)
    out = train_stage2(_cfg("stage2.iters=1"), tiny_init, tmp_path / "c", progress=False)
    with pytest.raises(NavcmpoError, match="already at iteration 1 of 1"):
        train_stage2(_cfg("stage2.iters=1"), tiny_init, out, resume=True, progress=False)
    with pytest.raises(NavcmpoError, match="other stage2 settings"):
        train_stage2(_cfg("stage2.iters=2", "stage2.sigma=0.3"), tiny_init, out, resume=True, progress=False)
    with pytest.raises(NavcmpoError, match="already holds a checkpoint; pass --resume"):
        train_stage2(_cfg("stage2.iters=2"), tiny_init, out, progress=False)


def test_a_short_run_on_an_open_scene_with_a_near_goal_raises_the_return(tmp_path):
    """Same episodes and noise per iteration (seeded by the iteration): fine-tuned vs an actor lr of ~0."""
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from navcmpo.sim.scenes import SceneSpec

    torch.manual_seed(0)
    # pooled_deltas with wide stats: a random-weight policy then drives far enough to hit the room's edge
    # (a clearance penalty of 50 here), so there is something to learn in 8 iterations; the PPO code is the
    # same for every trajectory representation
    legacy = "model.trajectory=pooled_deltas"
    stats = {"delta_mean": [0.1, 0.0, 0.0], "delta_std": [0.05, 0.1, 0.1]}  # wide enough that sigma explores
    init = save_checkpoint(tmp_path / "init", build_policy(_cfg(legacy), stats).eval(), _cfg(legacy), stats)
    scenes = [{"spec": SceneSpec("cluttered-easy", 0, (0.0, 0.0, 9.0, 5.0), []), "start": np.array([2.0, 1.2, 0.0]),
               "goal": np.array([3.5, 4.0])}]  # 3.2 m, off to the left, near the room's edge
    sets = ["stage2.iters=8", "stage2.envs=4", "stage2.steps_per_env=20", "stage2.minibatch=20", "stage2.epochs=4",
            "stage2.sigma=0.5", "stage2.target_kl=null", "stage2.bc=false", "stage2.critic_update=false",
            "stage2.reward_clearance=50", "stage2.clip=0.2", "sim.max_episode_s=5", legacy]
    curves = {}
    for lr in (3e-4, 1e-12):  # the log-probability sums 21 dimensions: 1e-3 clipped 80% of the ratios
        out = train_stage2(_cfg(*sets, f"stage2.lr_actor={lr}"), init, tmp_path / f"lr{lr}", progress=False,
                           scenes=scenes)
        curves[lr] = [r["episode_return"] for r in _curve(out)]
    tuned, frozen = curves[3e-4], curves[1e-12]
    assert tuned[0] == pytest.approx(frozen[0])  # the same first iteration: nothing has been learnt yet
    # the control drifts into the room's edge at random (measured: -10.5 over the last four iterations), the
    # fine-tuned actor learns to keep off it (-2.7, one hit); one hit more or less moves a mean by about 4
    assert np.mean(tuned[4:]) > np.mean(frozen[4:]) + 5.0


def test_a_very_large_bc_weight_keeps_the_policy_at_the_reference(tiny_init, tmp_path):
    """Same rollouts and updates but for BC: without it the actor's deterministic chain moves away from Stage 1's,
    with a weight of 1e4 it stays much closer (measured: a fifth of the squared distance)."""
    from navcmpo.models.checkpoint import load_policy
    from tests.synthetic import synthetic_batch

    ref, cfg = load_policy(tiny_init)
    b = synthetic_batch(cfg, 8, seed=1)
    noise = torch.randn(8, ref.generator.waypoints, ref.generator.channels, generator=torch.Generator().manual_seed(0))

    def chain(policy):
        with torch.no_grad():
            return policy.denormalize(policy.generator.sample(policy.encode(b["rgb"], b["depth"], b["goal"]),
                                                              5, noise=noise))[..., :2]

    sets = ["stage2.iters=3", "stage2.lr_actor=1e-3", "stage2.target_kl=null", "stage2.critic_update=false"]
    moved = {}
    for name, extra in (("off", "stage2.bc=false"), ("heavy", "stage2.w_bc=1e4")):
        out = train_stage2(_cfg(*sets, extra), tiny_init, tmp_path / name, progress=False)
        moved[name] = float((chain(load_policy(out)[0]) - chain(ref)).pow(2).mean())
    assert moved["off"] > 0 and moved["heavy"] < 0.5 * moved["off"], moved


def test_a_forked_critic_keeps_the_actor_and_the_critic_updates_apart(tiny_init, tmp_path):
    """NavDP's critic shares the generator's decoder; Stage 2 forks it, so each loss moves only its own network."""
    from navcmpo.models.checkpoint import load_policy

    start = load_policy(tiny_init)[0].state_dict()
    no_critic = load_policy(train_stage2(_cfg("stage2.critic_update=false"), tiny_init, tmp_path / "a", progress=False))[0]
    assert no_critic.cfg.model.critic_fork and no_critic.critic_decoder is not None
    for k, v in no_critic.critic_decoder.state_dict().items():  # the critic is exactly Stage 1's
        assert torch.equal(v, start[f"decoder.{k}"]), k
    assert any(not torch.equal(v, start[f"decoder.{k}"]) for k, v in no_critic.decoder.state_dict().items())
    # the critic loss reaches the critic's decoder only: not the generator's, not the encoders
    from navcmpo.train.ppo import ChainActor
    from tests.synthetic import synthetic_batch

    policy = load_policy(tiny_init)[0]
    policy.fork_critic()
    actor = ChainActor(policy, policy, policy.cfg.stage2)
    b = synthetic_batch(policy.cfg, 2, seed=2)
    cond = policy.encode(b["rgb"], b["depth"], b["goal"])
    z = policy.normalize(torch.stack([b["traj"], b["traj"] + 0.05], 1).float())
    actor.critic_loss(cond, z, torch.tensor([[-1.0, -2.0], [0.0, -0.5]])).backward()
    grads = {n: p.grad for n, p in policy.named_parameters()}
    assert any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if n.startswith("critic_decoder."))
    assert all(g is None for n, g in grads.items() if not n.startswith("critic_decoder.")), \
        [n for n, g in grads.items() if g is not None and not n.startswith("critic_decoder.")]


def test_a_forked_init_refuses_to_share_its_critic_back(tiny_init, tmp_path):
    forked = train_stage2(_cfg("stage2.iters=1"), tiny_init, tmp_path / "a", progress=False)
    with pytest.raises(NavcmpoError, match="forked critic"):
        train_stage2(_cfg("stage2.iters=1", "stage2.critic_fork=false"), forked, tmp_path / "b", progress=False)


def test_a_policy_that_reads_odometry_fine_tunes_and_evaluates_on_its_poses(tiny_init, tmp_path):
    """Stage 2 rollouts, value net and PPO update on `odom`; the run and eval keep the checkpoint's sim.odometry
    whatever their own config says."""
    from navcmpo.eval.benchmark import env_config
    from navcmpo.models.checkpoint import load_policy, save_checkpoint
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS

    cfg = _cfg("sim.odometry=3")
    torch.manual_seed(0)
    init = save_checkpoint(tmp_path / "init", build_policy(cfg, STATS).eval(), cfg, STATS)
    out = train_stage2(_cfg("stage2.train_encoder=false"), init, tmp_path / "s2", progress=False)  # odometry 0 here
    rows = _curve(out)
    assert rows[0]["ratio_first_dev"] <= 1e-6 and all(np.isfinite(r["value_loss"]) for r in rows)
    policy, ck_cfg = load_policy(out)
    assert ck_cfg.sim.odometry == 3 and policy.goal_embed.odom is not None
    assert env_config(_cfg(), ck_cfg).sim.odometry == 3


def test_a_zero_actor_learning_rate_is_an_exact_control(tiny_init, tmp_path):
    """The baseline of every Stage 2 comparison: lr_actor = 0 and no critic update leave the planner exactly
    Stage 1's, so eval gives the same outcomes episode for episode (the value net still trains)."""
    from navcmpo.eval.benchmark import run_benchmark
    from navcmpo.models.checkpoint import load_policy

    out = train_stage2(_cfg("stage2.lr_actor=0", "stage2.critic_update=false"), tiny_init, tmp_path / "s2",
                       progress=False)
    start, tuned = load_policy(tiny_init)[0].state_dict(), load_policy(out)[0].state_dict()
    assert all(torch.equal(tuned[k], start[k]) for k in start)
    assert all(torch.equal(v, start[f"decoder.{k[len('critic_decoder.'):]}"])
               for k, v in tuned.items() if k.startswith("critic_decoder."))
    a, b = (run_benchmark(_cfg(), str(p), families=["cluttered-easy"], episodes=2, robot="go2", workers=1).records
            for p in (tiny_init, out))
    assert [(x["termination"], x["path_length"]) for x in a] == [(x["termination"], x["path_length"]) for x in b]


def test_validation_draws_a_learning_curve_and_keeps_the_best_checkpoint(tiny_init, tmp_path):
    from navcmpo.eval.policy_spec import load_agent
    from navcmpo.train.stage2 import BEST

    from navcmpo.eval.validation import make_validator

    cfg = _cfg("stage2.val_every=1", "stage2.val_episodes=2", "stage2.val_workers=1", "sim.max_episode_s=5")
    out = train_stage2(cfg, tiny_init, tmp_path / "s2", progress=False, validator=make_validator)
    rows = [r for r in _curve(out) if "val_success_rate" in r]
    assert [r["iter"] for r in rows] == [0, 1, 2]  # iteration 0: the Stage 1 policy on the same episodes
    assert all(0.0 <= r["val_success_rate"] <= 1.0 for r in rows)
    from navcmpo.eval.plots import plot_stage2_curves

    assert plot_stage2_curves(tmp_path, out).is_file()
    agent, _ = load_agent(str(out / BEST))
    assert agent.method == "navcmpo"
    state = json.loads((out / "trainer_state.json").read_text())
    best = max(rows, key=lambda r: r["val_success_rate"])  # the first of the best: ties keep the earlier
    assert state["best"] == {"iter": best["iter"], "val_success_rate": best["val_success_rate"]}


def test_where_stage_1_validates_best_its_weights_are_delivered_as_best(tiny_init, tmp_path):
    from navcmpo.models.checkpoint import load_policy
    from navcmpo.train.stage2 import BEST

    seen = []

    def validator(cfg, robot, scenes):  # Stage 1 (iteration 0) validates best, every later checkpoint worse
        return lambda ckpt: seen.append(json.loads((tmp_path / "s2" / "config.json").read_text())["iteration"]) \
            or (0.5 if seen[-1] == 0 else 0.25)

    out = train_stage2(_cfg("stage2.val_every=1", "stage2.iters=2"), tiny_init, tmp_path / "s2", progress=False,
                       validator=validator)
    assert seen == [0, 1, 2]
    start, best, last = (load_policy(p)[0].state_dict() for p in (tiny_init, out / BEST, out))
    assert all(torch.equal(best[k], start[k]) for k in start)  # Stage 1's generator, encoders and heads
    assert all(torch.equal(v, start[f"decoder.{k[len('critic_decoder.'):]}"])  # its critic, forked unchanged
               for k, v in best.items() if k.startswith("critic_decoder."))
    assert any(not torch.equal(last[k], start[k]) for k in start)  # while training did move the weights
    assert json.loads((out / "trainer_state.json").read_text())["best"] == {"iter": 0, "val_success_rate": 0.5}


def test_checkpoint_boundaries_change_nothing_that_is_learnt(tiny_init, tmp_path, monkeypatch, deterministic):
    """ckpt_every 1 and 4 give the same weights and records; so does a run killed after iteration 2 and
    resumed, whose envs replay their episodes to where they were (episodes run across the boundary)."""
    from navcmpo.models.checkpoint import load_policy
    from navcmpo.train import stage2

    sets = ["stage2.iters=4", "stage2.steps_per_env=4", "sim.max_episode_s=6"]
    timing = ("rollout_s", "logprob_s", "update_s", "critic_s", "steps_per_s")
    records = lambda out: [{k: v for k, v in r.items() if k not in timing} for r in _curve(out)]  # noqa: E731
    every1 = train_stage2(_cfg(*sets, "stage2.ckpt_every=1"), tiny_init, tmp_path / "a", progress=False)
    every4 = train_stage2(_cfg(*sets, "stage2.ckpt_every=4"), tiny_init, tmp_path / "b", progress=False)
    real = stage2._Stage2Run.iteration

    def killed(self):
        if self.it == 2:
            raise _Killed
        return real(self)

    monkeypatch.setattr(stage2._Stage2Run, "iteration", killed)
    with pytest.raises(_Killed):
        train_stage2(_cfg(*sets, "stage2.ckpt_every=1"), tiny_init, tmp_path / "c", progress=False)
    monkeypatch.setattr(stage2._Stage2Run, "iteration", real)
    resumed = train_stage2(_cfg(*sets, "stage2.ckpt_every=1"), tiny_init, tmp_path / "c", resume=True, progress=False)
    a = records(every1)
    assert any(r["episodes"] for r in a) and len(a) == 4
    assert sum(r["episodes"] for r in a) < 2 * 4 * 4 / 2  # episodes outlive an iteration: they cross boundaries
    for other in (every4, resumed):
        assert records(other) == a
        wa, wo = load_policy(every1)[0].state_dict(), load_policy(other)[0].state_dict()
        assert all(torch.equal(wa[k], wo[k]) for k in wa)


def test_unscaled_rewards_reach_gae_as_the_env_pays_them(tiny_init, tmp_path, monkeypatch):
    from navcmpo.train import stage2

    seen = {}
    real = stage2.gae

    def spy(rewards, *args):
        seen.setdefault("scaled", []).append(np.array(rewards))
        return real(rewards, *args)

    monkeypatch.setattr(stage2, "gae", spy)
    real_iteration = stage2._Stage2Run.iteration

    def iteration(self):
        row = real_iteration(self)
        seen.setdefault("reward", []).append(row["reward"])
        return row

    monkeypatch.setattr(stage2._Stage2Run, "iteration", iteration)
    for flag in ("true", "false"):
        seen.clear()
        train_stage2(_cfg(f"stage2.reward_scale={flag}", "stage2.iters=1"), tiny_init, tmp_path / flag, progress=False)
        mean = float(np.mean(seen["scaled"][0]))
        if flag == "false":
            assert mean == pytest.approx(seen["reward"][0])
        else:
            assert mean != pytest.approx(seen["reward"][0])


def test_validation_refuses_benchmark_scenes(tiny_init, tmp_path):
    from navcmpo.eval.episodes import scene_seeds

    from navcmpo.eval.validation import make_validator

    cfg = _cfg("stage2.val_every=1", "stage2.val_episodes=2")
    bench = [{"scene": ("cluttered-easy", scene_seeds("cluttered-easy", cfg.eval.seed, 1)[0])}]
    with pytest.raises(NavcmpoError, match="validation scenes include benchmark scenes"):
        train_stage2(cfg, tiny_init, tmp_path / "s2", progress=False, scenes=bench, validator=make_validator)
    with pytest.raises(NavcmpoError, match="needs a validator"):
        train_stage2(cfg, tiny_init, tmp_path / "s3", progress=False)
    assert not (tmp_path / "s2" / "config.json").exists()
    with pytest.raises(NavcmpoError, match="must be a multiple of ckpt_every"):
        _cfg("stage2.val_every=3", "stage2.ckpt_every=2")
