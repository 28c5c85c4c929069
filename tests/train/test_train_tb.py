"""TensorBoard curves: Stage 1 and Stage 2 write metrics.jsonl's rows as event files, read back with
tensorboard's own reader; a resumed run shows each iteration once; without tensorboard nothing is written."""

import json
import sys

import pytest

from navcmpo.config import load_config
from navcmpo.train.stage1 import train_stage1
from navcmpo.train.stage2 import train_stage2


def _rows(out):
    return [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]


def _scalars(out) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(out))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _jsonl_curve(rows, key):
    return [(r["iter"], pytest.approx(r[key], rel=1e-6)) for r in rows if r.get(key) is not None]


def test_stage1_writes_its_losses_and_learning_rate_as_tensorboard_curves(labelled_tiny, tmp_path):
    out = train_stage1(load_config("tiny", overrides=["stage1.iters=10"]), labelled_tiny, tmp_path / "s1", progress=False)
    rows, curves = _rows(out), _scalars(out)
    assert [r["iter"] for r in rows] == [5, 10]
    for key in ("loss", "gen", "critic", "opp", "lr", "grad_norm", "samples_per_s"):
        assert curves[key] == _jsonl_curve(rows, key), key


class _Killed(Exception):
    pass


def test_a_resumed_stage1_run_shows_each_iteration_once(labelled_tiny, tmp_path, monkeypatch):
    from navcmpo.train import stage1

    cfg = load_config("tiny", overrides=["stage1.iters=6", "stage1.ckpt_every=3", "stage1.log_every=1"])
    real_log = stage1._Run._log

    def log_then_die(run, terms, sps):  # killed after logging iteration 4, past the checkpoint of 3
        real_log(run, terms, sps)
        if run.it == 4:
            raise _Killed

    monkeypatch.setattr(stage1._Run, "_log", log_then_die)
    with pytest.raises(_Killed):
        train_stage1(cfg, labelled_tiny, tmp_path / "s1", progress=False)
    monkeypatch.setattr(stage1._Run, "_log", real_log)
    out = train_stage1(cfg, labelled_tiny, tmp_path / "s1", resume=True, progress=False)
    rows = _rows(out)
    assert [r["iter"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert _scalars(out)["loss"] == _jsonl_curve(rows, "loss")  # the killed run's iteration 4 is purged


def test_stage2_writes_its_ppo_diagnostics_and_validation_sr(tiny_init, tmp_path):
    rates = iter([0.25, 0.5, 0.75])

    def validator(cfg, robot, scenes):  # stands in for closed-loop validation: a known SR per call
        return lambda checkpoint: next(rates)

    cfg = load_config("tiny", overrides=["stage2.val_every=1"])
    out = train_stage2(cfg, tiny_init, tmp_path / "s2", progress=False, validator=validator)
    rows, curves = _rows(out), _scalars(out)
    assert [s for s, _ in curves["val_success_rate"]] == [0, 1, 2]
    assert [v for _, v in curves["val_success_rate"]] == [0.25, 0.5, 0.75]
    for key in ("reward", "policy_loss", "value_loss", "bc_loss", "critic_loss", "approx_kl", "clipfrac",
                "explained_variance", "critic_rank_corr", "steps_per_s"):
        assert len(_jsonl_curve(rows, key)) == 2 and curves[key] == _jsonl_curve(rows, key), key


def test_without_tensorboard_training_writes_no_event_file(labelled_tiny, tmp_path, monkeypatch):
    # None in sys.modules makes `from torch.utils.tensorboard import ...` raise ImportError, as when not installed
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    out = train_stage1(load_config("tiny", overrides=["stage1.iters=5"]), labelled_tiny, tmp_path / "s1", progress=False)
    assert [r["iter"] for r in _rows(out)] == [5]
    assert not list(out.glob("events.out.tfevents.*"))
