import json

import numpy as np
import pytest

from navcmpo.artifacts import read_json
from navcmpo.errors import ArtifactError
from navcmpo.eval.results import build_summary, read_results, table_rows, write_results, write_summary

FAMS = ["cluttered-easy", "home"]


def synthetic_records(n=6, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        fam = FAMS[i % 2]
        success = bool(i % 3)
        steps = int(rng.integers(5, 20))
        out.append({
            "index": i, "family": fam, "scene": 100 + i % 2, "start": rng.normal(size=3), "goal": rng.normal(size=2),
            "success": success, "spl": 0.7 * success, "spl_straight": 0.6 * success, "geodesic_length": 8.0,
            "path_length": 9.5, "straight_length": 7.0, "collisions": i, "steps": steps,
            "termination": "error" if i == 3 else ("success" if success else "timeout"),
            "reason": "RuntimeError: boom" if i == 3 else "", "step_ms": list(rng.uniform(1, 5, steps)),
            "planning_ms": 2.0, "path": rng.normal(size=(steps + 1, 3)),
        })
    return out


META = {"policy": "expert", "method": None, "robot": "dingo", "seed": 3, "families": FAMS,
        "settings": {"episodes_per_family": 3}}


def test_hdf5_and_summary_round_trip(tmp_path, tiny_cfg):
    recs = synthetic_records()
    h5 = write_results(tmp_path / "r.h5", recs, META, tiny_cfg.to_dict())
    back, attrs = read_results(h5)
    assert attrs["schema"] == "navcmpo.eval" and attrs["method"] is None and attrs["families"] == FAMS
    assert attrs["seed"] == 3 and attrs["config"]["preset"] == "tiny" and attrs["settings_episodes_per_family"] == 3
    assert len(back) == len(recs)
    for a, b in zip(recs, back):
        assert a["family"] == b["family"] and a["termination"] == b["termination"] and a["reason"] == b["reason"]
        np.testing.assert_allclose(a["path"], b["path"])
        np.testing.assert_allclose(a["step_ms"], b["step_ms"])
        np.testing.assert_allclose(a["start"], b["start"])
    summary = build_summary(recs, META)
    assert build_summary(back, {**META, **{k: attrs[k] for k in ("policy", "method", "robot", "seed", "families")}}) == summary
    path = write_summary(tmp_path / "s.json", summary)
    doc = read_json(path, "navcmpo.eval_summary")
    assert set(doc) >= {"schema", "schema_version", "policy", "method", "robot", "seed", "families", "average"}
    for block in [*doc["families"].values(), doc["average"]]:
        assert set(block) >= {"sr", "spl", "spl_straight", "collisions_per_episode", "episodes", "latency_ms"}
        assert 0 <= block["sr"] <= 1 and 0 <= block["spl"] <= 1
    assert doc["families"]["home"]["errors"] == 1


def test_hdf5_arrays_have_the_contract_names(tmp_path, tiny_cfg):
    import h5py

    write_results(tmp_path / "r.h5", synthetic_records(4), META, tiny_cfg.to_dict())
    with h5py.File(tmp_path / "r.h5") as f:
        assert f["episodes/start"].shape == (4, 3) and f["episodes/goal"].shape == (4, 2)
        assert f["episodes/success"].dtype == bool and f["paths/2"].shape[1] == 3
        for name in ("family", "scene", "spl", "spl_straight", "geodesic_length", "path_length", "straight_length",
                     "collisions", "steps", "termination", "planning_ms"):
            assert f[f"episodes/{name}"].shape == (4,)


def test_outputs_are_not_overwritten(tmp_path, tiny_cfg):
    write_results(tmp_path / "r.h5", synthetic_records(2), META, tiny_cfg.to_dict())
    with pytest.raises(ArtifactError, match="--overwrite"):
        write_results(tmp_path / "r.h5", synthetic_records(2), META, tiny_cfg.to_dict())
    write_results(tmp_path / "r.h5", synthetic_records(2), META, tiny_cfg.to_dict(), overwrite=True)


def test_table_looks_like_the_paper(tmp_path):
    summary = build_summary(synthetic_records(), META)
    header, rows = table_rows([summary])
    assert header[0] == "Method" and header[-1] == "Inference (ms)" and "home SR / SPL" in header
    assert rows[0][0] == "expert" and len(rows[0]) == len(header)
    sr, spl_v = (float(x) for x in rows[0][header.index("Average SR / SPL")].split(" / "))
    assert sr == pytest.approx(100 * summary["average"]["sr"], abs=0.05)
    json.dumps(summary)  # plain JSON types only


def test_compare_seeds_pairs_each_seed_and_refuses_what_cannot_pair(tmp_path, tiny_cfg):
    import subprocess
    import sys

    base = synthetic_records()  # 4 of 6 succeed
    better = [dict(r, success=True) for r in base]  # +2 of 6
    worse = [dict(r, success=r["success"] and r["index"] != 1) for r in base]  # -1 of 6
    files = {}
    for name, recs, robot in [("base", base, "dingo"), ("better", better, "dingo"), ("worse", worse, "dingo"),
                              ("go2", base, "go2")]:
        files[name] = str(write_results(tmp_path / f"{name}.h5", recs, dict(META, robot=robot), tiny_cfg.to_dict()))
    script = [sys.executable, "benchmarks/compare_seeds.py"]
    out = subprocess.run([*script, "--a", files["better"], files["worse"], "--b", files["base"], files["base"]],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    rows = out.stdout.splitlines()[2:4]
    assert [r.split()[3] for r in rows] == ["+33.3", "-16.7"]
    assert "mean over 2 seeds: +8.3 points" in out.stdout
    for a, b, why in [([files["better"]], [files["base"], files["base"]], "one of each per seed"),
                      ([files["go2"]], [files["base"]], "pair runs of one robot"),
                      ([str(tmp_path / "missing.h5")], [files["base"]], "does not exist")]:
        bad = subprocess.run([*script, "--a", *a, "--b", *b], capture_output=True, text=True)
        assert bad.returncode != 0 and why in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_bench_stuck_places_each_contact_against_the_cameras_view(capsys):
    """A wall beside the body lies beyond dingo's 68-degree view from its camera; one ahead lies within it."""
    import importlib.util
    from pathlib import Path

    from navcmpo.config import load_config
    from navcmpo.sim.robots import get_robot

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_stuck.py"
    spec = importlib.util.spec_from_file_location("bench_stuck", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    class Wall:  # the ESDF of a half-plane: x <= at (ahead) or y <= at (to the left)
        def __init__(self, axis, at):
            self.axis, self.at = axis, at

        def esdf_point(self, x, y):
            return self.at - (x if self.axis == 0 else y)

    drive = np.stack([np.linspace(-1.0, 0.0, 30), np.zeros(30), np.zeros(30)], 1)  # 1 m ahead along x, ending at 0
    records = [{"termination": "collision", "path": drive, "wall": Wall(1, 0.35)},
               {"termination": "collision", "path": drive, "wall": Wall(0, 0.36)},
               {"termination": "timeout", "path": drive, "wall": None}]
    bench.contacts("run.h5", records, lambda r: r["wall"], get_robot("dingo"), load_config("tiny"))
    out = capsys.readouterr().out
    assert "run.h5: 2 of 3 episodes ended at a contact" in out
    assert "0-113 degrees off the camera's axis" in out and "(34 degrees) in 1;" in out
    assert "driven over the last 2 s: 0.69-0.69 m" in out  # 20 control steps of 1/29 m
