"""Checkpoint round trip, an old saved checkpoint still loading, clear errors."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from navcmpo.config import load_config
from navcmpo.errors import NavcmpoError
from navcmpo.methods import METHODS, resolve_plan
from navcmpo.models.checkpoint import load_policy, save_checkpoint
from navcmpo.models.generators import GENERATORS
from navcmpo.models.policy import build_policy

from tests.synthetic import STATS, synthetic_batch

FIXTURE = Path(__file__).parent / "fixtures" / "ckpt_tiny_navcmp_v1"


def _obs(cfg, seed=0):
    b = synthetic_batch(cfg, 2, seed=seed)
    return {k: b[k].numpy() for k in ("rgb", "depth", "goal")}


@pytest.mark.parametrize("method", list(METHODS))
def test_round_trip_gives_identical_plans(tmp_path, method, deterministic):
    torch.manual_seed(0)
    cfg = load_config("tiny", overrides=[f"generator.method={method}"])
    policy = build_policy(cfg, STATS)
    save_checkpoint(tmp_path / "ckpt", policy, cfg, STATS)
    loaded, cfg2 = load_policy(tmp_path / "ckpt")
    assert cfg2.to_dict() == cfg.to_dict()
    a, b = policy.plan(_obs(cfg), seed=3), loaded.plan(_obs(cfg), seed=3)
    np.testing.assert_array_equal(a.candidates, b.candidates)
    np.testing.assert_array_equal(a.scores, b.scores)
    doc = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert doc["schema"] == "navcmpo.checkpoint" and doc["method"] == method and doc["stats"] == STATS
    row = METHODS[method]  # the loaded policy is the table's row
    assert type(loaded.generator) is GENERATORS[row.generator] and loaded.use_opp == row.opp
    assert resolve_plan(cfg2)["steps"] == row.steps and resolve_plan(cfg2)["cgtr"] == row.cgtr


def test_a_checkpoint_saved_earlier_still_loads_and_plans_the_same():
    policy, cfg = load_policy(FIXTURE)
    expected = json.loads((FIXTURE / "expected_plan.json").read_text())
    res = policy.plan(_obs(cfg, seed=1), seed=7)
    # numbers recorded on one CPU: other kernels (ATEN_CPU_CAPABILITY, MKL_CBWR, ONEDNN_MAX_CPU_ISA) moved them 2.4e-7
    np.testing.assert_allclose(res.candidates, np.array(expected["candidates"]), atol=1e-5)
    np.testing.assert_allclose(res.scores, np.array(expected["scores"]), atol=1e-5)


def test_config_keys_removed_later_do_not_break_loading(tmp_path):
    torch.manual_seed(0)
    cfg = load_config("tiny")
    save_checkpoint(tmp_path / "c", build_policy(cfg, STATS), cfg, STATS)
    doc = json.loads((tmp_path / "c" / "config.json").read_text())
    doc["config"]["labels"]["an_old_loader_option"] = 1
    (tmp_path / "c" / "config.json").write_text(json.dumps(doc))
    assert load_policy(tmp_path / "c")[1].labels.num_aug == cfg.labels.num_aug
    doc["config"]["model"]["an_unknown_layer_option"] = 1
    (tmp_path / "c" / "config.json").write_text(json.dumps(doc))
    with pytest.raises(NavcmpoError, match="model config has keys this navcmpo does not know"):
        load_policy(tmp_path / "c")


def test_a_checkpoint_from_before_method_steps_plans_with_the_method_tables_steps(tmp_path):
    cfg = load_config("tiny", overrides=["generator.method_steps.navcmp=2"])
    save_checkpoint(tmp_path / "c", build_policy(cfg, STATS), cfg, STATS)
    assert resolve_plan(load_policy(tmp_path / "c")[1])["steps"] == 2
    doc = json.loads((tmp_path / "c" / "config.json").read_text())
    del doc["config"]["generator"]["method_steps"]  # as every checkpoint saved before the key existed
    (tmp_path / "c" / "config.json").write_text(json.dumps(doc))
    assert resolve_plan(load_policy(tmp_path / "c")[1])["steps"] == METHODS["navcmp"].steps == 5


def test_a_directory_without_a_model_is_a_clear_error(tmp_path):
    with pytest.raises(NavcmpoError, match="holds no model"):
        load_policy(tmp_path)


def test_checkpoint_helpers_know_the_files(tmp_path):
    from navcmpo.models import checkpoint as C

    cfg = load_config("tiny")
    policy = build_policy(cfg, STATS)
    out = tmp_path / "c"
    C.save_checkpoint(out, policy, cfg, STATS)
    assert C.trained_iterations(out) is None and C.load_trainer_state(out) is None
    state = {"tensors": {"optim/0/exp_avg": torch.ones(2)}, "meta": {"iteration": 7}}
    C.save_checkpoint(out, policy, cfg, STATS, state, iteration=7)
    assert C.trained_iterations(out) == 7 and C.load_trainer_state(out)["meta"] == {"iteration": 7}
    assert {p.name for p in C.existing_files(out)} == {C.CONFIG, C.WEIGHTS, C.STATE_TENSORS, C.STATE_META}
    assert C.metrics_path(out).parent == out and C.metrics_path(out).name in C.FILES
    weights = C.load_weights(out)
    assert all(torch.equal(weights[k], v) for k, v in policy.state_dict().items())


def make_fixture(out: Path = FIXTURE) -> None:
    """Write the fixture (run once when the format was v1; never regenerate it for a new format)."""
    torch.manual_seed(0)
    cfg = load_config("tiny")
    policy = build_policy(cfg, STATS)
    save_checkpoint(out, policy, cfg, STATS, iteration=0)
    res = policy.plan(_obs(cfg, seed=1), seed=7)
    (out / "expected_plan.json").write_text(json.dumps({"candidates": res.candidates.tolist(), "scores": res.scores.tolist()}))


if __name__ == "__main__":
    make_fixture()


def test_a_blend_averages_a_fine_tune_with_its_init_and_refuses_another_network(tmp_path):
    from navcmpo.models.checkpoint import blend_checkpoints, load_weights, read_checkpoint_meta

    cfg = load_config("tiny")
    torch.manual_seed(0)
    init = save_checkpoint(tmp_path / "init", build_policy(cfg, STATS), cfg, STATS)
    torch.manual_seed(1)
    tuned = save_checkpoint(tmp_path / "tuned", build_policy(cfg, STATS), cfg, STATS, iteration=7)
    out = blend_checkpoints(tmp_path / "blend", tuned, init, 0.25)
    a, b, w = load_weights(tuned), load_weights(init), load_weights(out)
    name = next(k for k in a if a[k].is_floating_point() and not torch.equal(a[k], b[k]))
    torch.testing.assert_close(w[name], 0.75 * a[name] + 0.25 * b[name])
    assert all(torch.equal(w[k], a[k]) for k in a if not a[k].is_floating_point())
    doc = read_checkpoint_meta(out)
    assert doc["blend"] == {"init_share": 0.25} and doc["iteration"] == 7
    assert [p["path"] for p in doc["parents"]] == [str(tuned), str(init)]
    load_policy(out)  # a checkpoint like any other
    other = load_config("tiny", overrides=["generator.method=navdp"])
    stranger = save_checkpoint(tmp_path / "navdp", build_policy(other, STATS), other, STATS)
    with pytest.raises(NavcmpoError, match="different networks"):
        blend_checkpoints(tmp_path / "x", tuned, stranger, 0.5)
    with pytest.raises(NavcmpoError, match="outside"):
        blend_checkpoints(tmp_path / "x", tuned, init, 1.5)
    assert not (tmp_path / "x").exists()


def test_a_checkpoint_from_before_the_no_goal_margin_plans_without_a_goal_with_its_guard_margin(tmp_path):
    """Before plan.nogoal_guard_margin every plan had plan.guard_margin: a stored config without the key reads
    it so; one with the key keeps its own. The results files of that time replay the same way."""
    from navcmpo.eval.replay import recorded_plan
    from navcmpo.models.checkpoint import CONFIG, read_checkpoint_meta, stored_config

    cfg = load_config("tiny", overrides=["plan.guard_margin=0.2"])
    out = save_checkpoint(tmp_path / "ckpt", build_policy(cfg, STATS), cfg, STATS)
    doc = json.loads((out / CONFIG).read_text())
    assert doc["config"]["plan"].pop("nogoal_guard_margin") == 0.0
    (out / CONFIG).write_text(json.dumps(doc))
    old = resolve_plan(stored_config(read_checkpoint_meta(out), out))
    assert (old["guard_margin"], old["nogoal_guard_margin"]) == (0.2, 0.2)
    assert resolve_plan(load_policy(out)[1])["nogoal_guard_margin"] == 0.2
    assert resolve_plan(cfg)["nogoal_guard_margin"] == 0.0  # a config that has the key keeps it
    assert recorded_plan({"settings_guard": True, "settings_guard_margin": 0.3})["nogoal_guard_margin"] == 0.3
    assert recorded_plan({"settings_guard_margin": 0.0, "settings_nogoal_guard_margin": 0.3})["nogoal_guard_margin"] == 0.3
