"""Stage 1 on the real tiny store: every method trains, resume equals uninterrupted, bad input fails early."""

import json

import numpy as np
import pytest
import torch

from navcmpo.config import load_config
from navcmpo.errors import NavcmpoError
from navcmpo.methods import METHODS
from navcmpo.models.checkpoint import load_policy
from navcmpo.train.stage1 import BatchOrder, lr_factor, train_stage1


def _cfg(method="navcmp", *sets):
    return load_config("tiny", overrides=[f"generator.method={method}", *sets])


def _curve(out):
    return [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_trains_a_step_and_writes_a_loadable_checkpoint(labelled_tiny, tmp_path, method):
    out = train_stage1(_cfg(method, "stage1.iters=1"), labelled_tiny, tmp_path / method, progress=False)
    (row,) = _curve(out)
    assert row["iter"] == 1 and np.isfinite(row["loss"])
    policy, cfg = load_policy(out)
    assert cfg.generator.method == method
    obs = {"rgb": np.zeros((2, 2, 32, 32, 3), np.uint8), "depth": np.ones((2, 32, 32), np.float32),
           "goal": np.array([[3.0, 1.0], [2.0, -1.0]], np.float32)}
    assert policy.plan(obs).trajectory.shape == (2, 24, 3)


class _Killed(Exception):
    pass


def test_resume_reproduces_the_uninterrupted_loss_curve(labelled_tiny, tmp_path, monkeypatch, deterministic):
    from navcmpo.train import stage1

    cfg = _cfg("navcmp", "stage1.iters=6", "stage1.ckpt_every=3", "stage1.log_every=1", "stage1.ema_decay=0.9")
    full = train_stage1(cfg, labelled_tiny, tmp_path / "full", progress=False)
    real_save = stage1._Run.save

    def save_then_die(run, finished):  # the process is killed right after the checkpoint of iteration 3
        real_save(run, finished)
        if run.it == 3:
            raise _Killed

    monkeypatch.setattr(stage1._Run, "save", save_then_die)
    with pytest.raises(_Killed):
        train_stage1(cfg, labelled_tiny, tmp_path / "part", progress=False)
    monkeypatch.setattr(stage1._Run, "save", real_save)
    part = train_stage1(cfg, labelled_tiny, tmp_path / "part", resume=True, progress=False)
    a, b = _curve(full), _curve(part)
    assert [r["iter"] for r in b] == [1, 2, 3, 4, 5, 6]
    # both runs in this process round alike on any CPU: resume is bit-exact, not merely close
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    wa, wb = load_policy(full)[0].state_dict(), load_policy(part)[0].state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_nan_loss_stops_with_the_iteration_and_keeps_the_last_checkpoint(labelled_tiny, tmp_path, monkeypatch):
    from navcmpo.models.policy import NavPolicy

    real = NavPolicy.compute_loss
    calls = []

    def poisoned(self, batch, scorer=None):  # a loss that blows up at the 4th update
        loss, terms = real(self, batch, scorer)
        calls.append(1)
        return (loss * float("nan"), {**terms, "loss": float("nan")}) if len(calls) == 4 else (loss, terms)

    monkeypatch.setattr(NavPolicy, "compute_loss", poisoned)
    with pytest.raises(NavcmpoError, match=r"not finite at iteration 4 .*loss=nan.*from iteration 3"):
        train_stage1(_cfg("navdp", "stage1.iters=6", "stage1.ckpt_every=3"), labelled_tiny, tmp_path / "o", progress=False)
    assert json.loads((tmp_path / "o" / "config.json").read_text())["iteration"] == 3


def test_bad_input_fails_before_training(tiny_store, labelled_tiny, tmp_path):
    with pytest.raises(NavcmpoError, match="has no labels; run `navcmpo data label"):
        train_stage1(_cfg(), tiny_store, tmp_path / "a", progress=False)
    with pytest.raises(NavcmpoError, match="holds 32x32 images but the config expects 48x48"):
        train_stage1(_cfg("navcmp", "sim.image_height=48", "sim.image_width=48"), labelled_tiny, tmp_path / "b", progress=False)
    out = train_stage1(_cfg("navdp", "stage1.iters=2", "stage1.ckpt_every=1"), labelled_tiny, tmp_path / "c", progress=False)
    with pytest.raises(NavcmpoError, match="holds a navdp checkpoint of preset tiny, not navcmp/tiny"):
        train_stage1(_cfg("navcmp", "stage1.iters=4"), labelled_tiny, out, resume=True, progress=False)
    with pytest.raises(NavcmpoError, match="already holds a checkpoint; pass --resume"):
        train_stage1(_cfg("navdp", "stage1.iters=2"), labelled_tiny, out, progress=False)
    with pytest.raises(NavcmpoError, match="already at iteration 2 of 2"):
        train_stage1(_cfg("navdp", "stage1.iters=2"), labelled_tiny, out, resume=True, progress=False)


def test_schedule_and_data_order():
    f = [lr_factor(i, 2, 10, 0.1) for i in range(10)]
    assert f[:3] == [0.5, 1.0, 1.0] and f[-1] == pytest.approx(1 - 0.9 * 7 / 8)
    a = BatchOrder(10, 4, seed=0)
    assert a.indices(5) == BatchOrder(10, 4, seed=0).indices(5)  # a pure function of the iteration
    epoch = sorted(a.indices(0) + a.indices(1) + a.indices(2)[:2])
    assert epoch == list(range(10))  # every item once per epoch
    r0, r1 = BatchOrder(10, 2, 0, rank=0, world=2), BatchOrder(10, 2, 0, rank=1, world=2)
    assert sorted(r0.indices(0) + r1.indices(0)) == sorted(a.indices(0))  # ranks split the global batch


def test_near_frames_are_repeated_in_every_epoch():
    repeats = np.array([1, 3, 1, 1, 2])
    order = BatchOrder(5, 4, seed=1, repeats=repeats)
    epoch = sorted(order.indices(0) + order.indices(1))  # 8 slots = one epoch of the 8 repeated items
    assert epoch == [0, 1, 1, 1, 2, 3, 4, 4]


def _assert_weights(got: dict, want: dict) -> None:
    """Every tensor of `got` is `want`'s of that name (a 1e-12 learning rate's update is far below 1e-6)."""
    for name, value in got.items():
        torch.testing.assert_close(value, want[name], atol=1e-6, rtol=0, msg=name)


def test_init_starts_from_a_checkpoint_of_the_same_network_only(labelled_tiny, tmp_path):
    from navcmpo.models.checkpoint import load_policy, read_checkpoint_meta

    first = train_stage1(_cfg("navcmp", "stage1.iters=2"), labelled_tiny, tmp_path / "a", progress=False)
    zero = _cfg("navcmp", "stage1.iters=1", "stage1.lr=1e-12")  # one update that changes nothing measurable
    second = train_stage1(zero, labelled_tiny, tmp_path / "b", init=first, progress=False)
    a, _ = load_policy(first)
    b, _ = load_policy(second)
    assert list(a.state_dict()) == list(b.state_dict())
    _assert_weights(b.state_dict(), a.state_dict())
    assert str(first) in [p["path"] for p in read_checkpoint_meta(second)["parents"]]
    with pytest.raises(NavcmpoError, match="cannot start this navdp run"):
        train_stage1(_cfg("navdp", "stage1.iters=1"), labelled_tiny, tmp_path / "c", init=first, progress=False)
    with pytest.raises(NavcmpoError, match=r"reads other observations \(sim.odometry 0 vs 4\)"):
        train_stage1(_cfg("navcmp", "stage1.iters=1", "sim.odometry=4"), labelled_tiny, tmp_path / "d", init=first,
                     progress=False)


def test_a_shared_critic_checkpoint_starts_a_forked_critic_run_as_its_copy(labelled_tiny, tmp_path):
    first = train_stage1(_cfg("navcmp", "stage1.iters=2"), labelled_tiny, tmp_path / "a", progress=False)
    zero = _cfg("navcmp", "stage1.iters=1", "stage1.lr=1e-12", "model.critic_fork=true")
    forked = train_stage1(zero, labelled_tiny, tmp_path / "f", init=first, progress=False)
    a, _ = load_policy(first)
    f, cfg = load_policy(forked)
    assert cfg.model.critic_fork and f.critic_decoder is not None
    _assert_weights(f.critic_decoder.state_dict(), a.decoder.state_dict())  # the critic's own decoder: a copy
    # a forked critic cannot be shared back
    with pytest.raises(NavcmpoError, match="set model.critic_fork=true"):
        train_stage1(_cfg("navcmp", "stage1.iters=1"), labelled_tiny, tmp_path / "s", init=forked, progress=False)


@pytest.mark.parametrize("extra", [(), ("model.goal_kinds=[point, none]", "stage1.nogoal_share=0.5",
                                     "stage1.nogoal_explore=0.5", "sim.odometry=2")], ids=["point", "nogoal"])
def test_critic_learns_scores_of_generated_samples(labelled_tiny, tmp_path, extra):
    import json

    out = train_stage1(_cfg("navcmp", "stage1.iters=2", "stage1.critic_samples=2", "stage1.log_every=1", *extra),
                       labelled_tiny, tmp_path / "s", progress=False)
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["critic_samples"]) and r["critic_samples"] >= 0 for r in rows)


def test_a_point_goal_checkpoint_starts_a_run_that_adds_no_goal_planning(labelled_tiny, tmp_path):
    first = train_stage1(_cfg("navcmp", "stage1.iters=2"), labelled_tiny, tmp_path / "a", progress=False)
    both = _cfg("navcmp", "stage1.iters=1", "stage1.lr=1e-12", "model.goal_kinds=[point, none]")
    second = train_stage1(both, labelled_tiny, tmp_path / "b", init=first, progress=False)
    a, _ = load_policy(first)
    b, cfg = load_policy(second)
    assert cfg.model.goal_kinds == ["point", "none"] and b.goal_embed.none_token is not None
    new = {k: v for k, v in b.state_dict().items() if not k.endswith("none_token")}
    _assert_weights(new, a.state_dict())  # every weight but the new token is the init's
    # the other way round drops a trained goal kind: refused
    with pytest.raises(NavcmpoError, match="cannot start this navcmp run"):
        train_stage1(_cfg("navcmp", "stage1.iters=1"), labelled_tiny, tmp_path / "c", init=second, progress=False)
