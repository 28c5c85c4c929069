"""The no-goal task (`navcmpo eval --task nogoal`): the env without goals, the area explored, the random-turn
baseline, the results and summary it writes, and what is refused."""

import numpy as np
import pytest
from typer.testing import CliRunner

from navcmpo.config import load_config
from navcmpo.errors import NavcmpoError
from navcmpo.eval.agents import RandomTurnAgent, StraightAgent
from navcmpo.eval.benchmark import run_episode
from navcmpo.eval.episodes import EpisodeSpec
from navcmpo_cli.main import app
from tests.eval.test_eval_episodes_runner import _wall_scene

runner = CliRunner()


@pytest.fixture(scope="module")
def nogoal_ckpt(tmp_path_factory):
    """A random-weight tiny navcmp checkpoint trained (in its config) for point goals and none."""
    import torch

    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=["model.goal_kinds=[point, none]"])
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("nogoal") / "ckpt", build_policy(cfg, STATS).eval(), cfg, STATS)


def _episode(env, agent, task="nogoal", steps=60):
    spec = _wall_scene()  # a 12 x 8 m room, a wall across x = 6 from y = 0 to 4.5, the robot at (3, 2) facing it
    ep = EpisodeSpec(0, "home", spec.seed, 0, (3.0, 2.0, 0.0), (9.0, 2.0), float("nan"), 5)
    return run_episode(env, agent, ep, steps, scene_spec=spec, task=task)


def test_straight_ends_at_the_wall_and_random_turn_turns_away(tiny_cfg):
    from navcmpo.sim.env import NavEnv

    spec = _wall_scene()
    env = NavEnv(tiny_cfg, robot="dingo", family=spec.family, scene_seed=spec.seed)
    try:
        obs, _ = env.reset(options={"spec": spec, "start": np.array([3.0, 2.0, 0.0]), "goal": np.array([3.5, 2.0]),
                                    "task": "nogoal"})
        assert np.isnan(obs["goal"]).all()
        _, _, terminated, _, info = env.step(np.zeros((tiny_cfg.labels.waypoints, 3), np.float32))
        assert info["termination"] is None and not terminated  # within the success radius, but no goal to reach
        straight = _episode(env, StraightAgent())
        turning = _episode(env, RandomTurnAgent())
        pointgoal = _episode(env, StraightAgent(), task="pointgoal")
        with pytest.raises(ValueError, match="task 'explore'"):
            env.reset(options={"task": "explore"})
    finally:
        env.close()
    assert straight["termination"] == "collision" and not straight["success"]
    assert 2.0 < straight["time_s"] < 15.0 and straight["path_length"] == pytest.approx(2.4, abs=0.5)
    assert straight["area_m2"] > 1.0
    # the reactive baseline sees the wall, turns and goes on: longer alive, more seen
    assert turning["time_s"] > straight["time_s"] + 5 and turning["area_m2"] > straight["area_m2"]
    # point goals keep their ending (blocked at the wall, no collision ending) and have no area
    assert pointgoal["termination"] != "collision" and "area_m2" not in pointgoal


def test_the_area_counts_each_seen_cell_once(tiny_cfg):
    from navcmpo.eval.exploration import ExploredArea
    from navcmpo.sim.robots import get_robot

    area = ExploredArea(get_robot("dingo"), 32, 32, tiny_cfg.sim, cell=0.1)
    depth = np.full((32, 32), 2.0, np.float32)
    area.add(np.zeros((32, 32), np.float32), np.zeros(3))  # no readings: nothing seen
    assert area.area_m2 == 0.0
    area.add(depth, np.zeros(3))
    once = area.area_m2
    area.add(depth, np.zeros(3))
    assert once > 0.0 and area.area_m2 == once  # the same view again adds nothing
    area.add(depth, np.array([0.0, 0.0, np.pi]))  # facing back: new cells
    assert area.area_m2 > 1.5 * once


def test_eval_nogoal_writes_time_and_area_and_a_table(tmp_path, nogoal_ckpt):
    from navcmpo.artifacts import read_json
    from navcmpo.eval.metrics import paired_ratio
    from navcmpo.eval.results import read_results

    outs = {}
    for name, policy in [("straight", "straight"), ("turn", "random-turn"), ("policy", str(nogoal_ckpt))]:
        out = tmp_path / f"{name}.h5"
        args = ["eval", "--task", "nogoal", "--policy", policy, "--preset", "tiny", "--scene", "cluttered-easy",
                "--episodes", "2", "--out", str(out)]
        if name == "policy":
            args += ["--table-with", str(tmp_path / "straight.json"), "--plot", str(tmp_path / "maps")]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        outs[name] = out
    assert "Average time (s) / area (m2)" in result.output and "collision / stuck / timeout" in result.output
    assert len(list((tmp_path / "maps").glob("episode_*.png"))) == 2  # maps without a goal
    summary = read_json(tmp_path / "policy.json", "navcmpo.eval_summary")
    avg = summary["average"]
    assert summary["task"] == "nogoal" and avg["sr"] == 0.0
    assert 0 < avg["time_s"] <= 30.0 and avg["area_m2"] > 0 and avg["area_m2_ci95"][0] <= avg["area_m2"]
    records, attrs = read_results(outs["policy"])
    assert attrs["task"] == "nogoal" and all(r["termination"] in ("collision", "stuck", "timeout") for r in records)
    assert np.mean([r["time_s"] for r in records]) == pytest.approx(avg["time_s"])
    ratio = paired_ratio(records, read_results(outs["straight"])[0])
    assert ratio["n"] == 2 and ratio["mean_b"] > 0 and ratio["lo"] <= ratio["diff"] <= ratio["hi"]
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "compare_runs.py"
    cmp = subprocess.run([sys.executable, str(script), str(outs["turn"]), str(outs["straight"]), "--label-a", "turn",
                          "--label-b", "straight"], capture_output=True, text=True)
    assert cmp.returncode == 0, cmp.stderr
    assert "area turn / straight: " in cmp.stdout and "time survived turn - straight: " in cmp.stdout
    # a point-goal summary does not join a no-goal table
    point = runner.invoke(app, ["eval", "--policy", "straight", "--preset", "tiny", "--scene", "cluttered-easy",
                                "--episodes", "1", "--out", str(tmp_path / "p.h5"), "--table-with",
                                str(tmp_path / "policy.json")])
    assert point.exit_code == 2 and "is a nogoal evaluation; this run is pointgoal" in point.output
    assert not (tmp_path / "p.h5").exists()  # refused before running
    point = runner.invoke(app, ["eval", "--policy", "straight", "--preset", "tiny", "--scene", "cluttered-easy",
                                "--episodes", "1", "--out", str(tmp_path / "p.h5")])
    assert point.exit_code == 0, point.output
    mixed = subprocess.run([sys.executable, str(script), str(outs["turn"]), str(tmp_path / "p.h5")],
                           capture_output=True, text=True)
    assert mixed.returncode != 0 and "compare runs of one task" in mixed.stderr
    # episode sets pooled: each run's files joined by commas, in the same order
    turn, straight, p = str(outs["turn"]), str(outs["straight"]), str(tmp_path / "p.h5")
    for name, policy in (("turn7", "random-turn"), ("straight7", "straight")):  # another seed's starts
        more = runner.invoke(app, ["eval", "--task", "nogoal", "--policy", policy,
                                   "--preset", "tiny", "--scene", "cluttered-easy", "--episodes", "2", "--seed", "7",
                                   "--out", str(tmp_path / f"{name}.h5")])
        assert more.exit_code == 0, more.output
    turn7, straight7 = str(tmp_path / "turn7.h5"), str(tmp_path / "straight7.h5")
    pooled = subprocess.run([sys.executable, str(script), f"{turn},{turn7}", f"{straight},{straight7}"],
                            capture_output=True, text=True)
    assert pooled.returncode == 0, pooled.stderr
    assert "(4 starts)" in pooled.stdout
    for a, b, says in ((f"{turn},{turn7}", straight, "name 2 and 1 results files"),
                       (",", ",", "name 0 and 0 results files"),
                       (f"{turn},{turn}", f"{straight},{straight}", "holds episodes"),
                       (f"{turn},{p}", f"{straight},{straight7}", "pool runs of one task"),
                       (f"{turn7},{turn}", f"{straight},{straight7}", "in the same order"),
                       (str(tmp_path / "missing.h5"), straight, "does not exist")):
        bad = subprocess.run([sys.executable, str(script), a, b], capture_output=True, text=True)
        assert bad.returncode != 0 and says in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


def test_what_cannot_explore_is_refused_before_running(tmp_path, odometry_ckpt):
    from navcmpo.eval.benchmark import prepare_benchmark

    cfg = load_config("tiny", overrides=["eval.task=nogoal"])
    with pytest.raises(NavcmpoError, match="the expert plans to the episode's goal"):
        prepare_benchmark(cfg, "expert")
    with pytest.raises(NavcmpoError, match=r"trained for point goals only .*model.goal_kinds=\[point, none\]"):
        prepare_benchmark(cfg, str(odometry_ckpt))
    result = runner.invoke(app, ["eval", "--task", "explore", "--policy", "straight", "--preset", "tiny",
                                 "--out", str(tmp_path / "r.h5")])
    assert result.exit_code == 2 and "eval.task" in result.output and not (tmp_path / "r.h5").exists()
    # the point-goal evaluation key is that of the runs before tasks; a no-goal one differs
    point = prepare_benchmark(load_config("tiny"), "straight").meta["evaluation_key"]
    assert prepare_benchmark(cfg, "straight").meta["evaluation_key"] != point


def test_the_nogoal_guard_margin_is_what_a_nogoal_evaluation_records_and_keys(tmp_path):
    """A no-goal run records both margins and is keyed by the no-goal one (its plans' margin), a point-goal run by
    guard_margin alone."""
    import torch

    from navcmpo.eval.benchmark import prepare_benchmark
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=["model.goal_kinds=[point, none]", "sim.memory=2", "sim.memory_cells=16",
                                         "plan.guard=true", "plan.nogoal_guard_margin=0.3"])
    torch.manual_seed(0)
    ckpt = str(save_checkpoint(tmp_path / "ckpt", build_policy(cfg, STATS).eval(), cfg, STATS))
    tasks = {t: load_config("tiny", overrides=[f"eval.task={t}"]) for t in ("pointgoal", "nogoal")}

    def meta(task, **plan):
        return prepare_benchmark(tasks[task], ckpt, plan=plan, scene_cache=tmp_path / "cache").meta

    settings = meta("nogoal")["settings"]
    assert (settings["guard"], settings["guard_margin"], settings["nogoal_guard_margin"]) == (True, 0.0, 0.3)
    key = {t: meta(t)["evaluation_key"] for t in tasks}
    assert meta("nogoal", nogoal_guard_margin=0.0)["evaluation_key"] != key["nogoal"]
    assert meta("nogoal", guard_margin=0.2)["evaluation_key"] == key["nogoal"]  # no plan of it has a goal
    assert meta("pointgoal", nogoal_guard_margin=0.0)["evaluation_key"] == key["pointgoal"]
    assert meta("pointgoal", guard_margin=0.2)["evaluation_key"] != key["pointgoal"]
