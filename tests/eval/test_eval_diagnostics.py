"""Open-loop diagnostics: every figure is computed from the policy's own candidates and the scene geometry."""

import shutil

import numpy as np


def test_open_loop_reports_errors_ranking_and_cgtr_moves(tiny_store, tmp_path):
    from navcmpo.config import load_config
    from navcmpo.data.labels import label_store
    from navcmpo.eval.diagnostics import open_loop
    from navcmpo.models.checkpoint import load_policy
    from navcmpo.train.stage1 import train_stage1

    store = tmp_path / "s.zarr"
    shutil.copytree(tiny_store, store)
    shutil.rmtree(store / "labels", ignore_errors=True)
    cfg = load_config("tiny", overrides=["stage1.iters=2", "sim.odometry=2"])  # a policy that reads its poses
    label_store(store, cfg)
    policy, _ = load_policy(train_stage1(cfg, store, tmp_path / "ck", progress=False))
    d = open_loop(policy, store, frames=6, candidates=3, batch=4, cgtr=True)
    w, r = d["waypoint_error_m"], d["ranking"]
    assert d["frames"] == 6 and w["best_of_k_median"] <= w["chosen_median"]  # the best of K is never worse
    assert sum(b["frames"] for b in w["chosen_by_obstacle_m"].values()) == 6
    assert r["true_score_best_mean"] >= r["true_score_chosen_mean"]
    assert 0.0 <= r["unsafe_chosen_mean"] <= 1.0 and np.isfinite(d["cgtr_move_m"]["median"])
    assert 0.0 < d["cgtr_move_m"]["median"] <= cfg.plan.eta * cfg.plan.delta + 1e-6  # metres, bounded by eta * delta
