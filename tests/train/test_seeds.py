"""The multi-seed protocol (navcmpo.seeds): one Stage 2 run per seed, each paired with the init on the same episodes."""

import json
import subprocess
import sys

import pytest

from navcmpo.config import load_config
from navcmpo.errors import NavcmpoError
from navcmpo.seeds import run_seeds, seeds_table, t_interval

FAST = ["stage2.iters=1", "eval.episodes=1", "eval.workers=1"]


def test_two_seeds_are_trained_paired_and_summarised_and_a_rerun_keeps_them(tiny_init, tmp_path):
    cfg = load_config("tiny", overrides=FAST)
    lines = []
    doc = run_seeds(cfg, tiny_init, tmp_path / "s", [0, 3], log=lines.append)
    assert [r["seed"] for r in doc["seeds"]] == [0, 3] and doc["episodes"] >= 1 and doc["robot"] == "go2"
    runs = [json.loads((tmp_path / "s" / f"seed{s}" / "config.json").read_text()) for s in (0, 3)]
    assert [r["config"]["seed"] for r in runs] == [0, 3]  # each run its own training seed
    for r in doc["seeds"]:
        assert -1 <= r["lo"] <= r["diff"] <= r["hi"] <= 1 and r["only_stage2"] + r["only_stage1"] <= doc["episodes"]
    assert doc["mean_diff"] == pytest.approx(sum(r["diff"] for r in doc["seeds"]) / 2)
    table = seeds_table(doc)
    assert "mean over 2 seeds" in table and table.count("\n") == 4
    again = []
    assert run_seeds(cfg, tiny_init, tmp_path / "s", [0, 3], log=again.append)["seeds"][1]["sr"] == doc["seeds"][1]["sr"]
    assert sum("kept" in ln for ln in again) == 5  # the init's evaluation, two runs and their evaluations
    with pytest.raises(NavcmpoError, match="distinct training seeds"):
        run_seeds(cfg, tiny_init, tmp_path / "s", [1, 1])


def test_the_t_interval_over_seeds():
    mean, lo, hi = t_interval([0.1, 0.2, 0.3])
    assert mean == pytest.approx(0.2) and (lo, hi) == pytest.approx((0.2 - 0.2484, 0.2 + 0.2484), abs=1e-4)
    assert t_interval([0.1]) == (0.1, None, None)


def test_the_benchmark_script_refuses_bad_seeds(tiny_init, tmp_path):
    out = subprocess.run([sys.executable, "benchmarks/stage2_seeds.py", "--init", str(tiny_init), "--out",
                          str(tmp_path / "x"), "--seeds", "0,a"], capture_output=True, text=True)
    assert out.returncode != 0 and "give whole numbers" in out.stderr
