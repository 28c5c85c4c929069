"""Episode sets, the runner and the reference agents against A's simulator (tiny/default presets)."""

import numpy as np
import pytest

from navcmpo.config import load_config
from navcmpo.eval.agents import ExpertAgent, StraightAgent
from navcmpo.eval.benchmark import _Worker, run_episode, run_specs
from navcmpo.eval.episodes import EpisodeSpec, benchmark_episodes, scene_seeds


def test_episode_sets_are_deterministic(tiny_cfg):
    fams = ["cluttered-easy", "home"]
    a = benchmark_episodes(tiny_cfg, fams, 0, 2, "dingo")
    b = benchmark_episodes(tiny_cfg, fams, 0, 2, "dingo")
    c = benchmark_episodes(tiny_cfg, fams, 1, 2, "dingo")
    assert a == b and a != c
    assert [s.index for s in a] == [0, 1, 2, 3] and [s.family for s in a] == ["cluttered-easy"] * 2 + ["home"] * 2
    # benchmark scenes are held out from the small seeds `data build` uses
    assert all(s >= 1000 for s in scene_seeds("home", 0, 10))


def test_cluttered_episodes_are_longer_than_indoor():
    from navcmpo.sim.episodes import distance_range

    cfg = load_config("default", overrides=["eval.scenes_per_family=2"])
    specs = benchmark_episodes(cfg, ["cluttered-hard", "commercial"], 0, 2, "dingo")
    assert len({s.scene for s in specs if s.family == "cluttered-hard"}) == 2  # several scenes per family
    cap = 0.5 * 0.5 * cfg.sim.max_episode_s
    for s in specs:
        lo, hi = distance_range(s.family)
        assert lo - 1e-6 <= s.geodesic_length <= min(hi, max(cap, hi)) + 1e-6
    clutter = min(s.geodesic_length for s in specs if s.family == "cluttered-hard")
    indoor = max(s.geodesic_length for s in specs if s.family == "commercial")
    assert clutter > indoor


def _box(cx, cy, sx, sy):
    return {"kind": "box", "center": [cx, cy], "size": [sx, sy], "yaw": 0.0, "height": 1.6,
            "color": [0.7, 0.4, 0.3], "role": "wall"}


def _wall_scene():
    from navcmpo.sim.scenes import SceneSpec

    # a 12 x 8 m room; a wall across x = 6 from y = 0 to y = 4.5 leaves a 3.5 m gap at the top
    room = [_box(6, 0, 12.2, 0.2), _box(6, 8, 12.2, 0.2), _box(0, 4, 0.2, 8.2), _box(12, 4, 0.2, 8.2)]
    return SceneSpec("home", 424242, (0.0, 0.0, 12.0, 8.0), room + [_box(6.0, 2.25, 0.2, 4.7)])


def test_expert_succeeds_and_straight_fails_behind_a_wall(tiny_cfg):
    from navcmpo.sim.env import NavEnv

    spec = _wall_scene()
    env = NavEnv(tiny_cfg, robot="dingo", family=spec.family, scene_seed=spec.seed)
    ep = EpisodeSpec(0, "home", spec.seed, 0, (3.0, 2.0, 0.0), (9.0, 2.0), float("nan"), 5)
    try:
        expert = run_episode(env, ExpertAgent(), ep, 200, scene_spec=spec)
        straight = run_episode(env, StraightAgent(), ep, 200, scene_spec=spec)
    finally:
        env.close()
    assert expert["success"] and expert["termination"] == "success", expert["termination"]
    # the geodesic goes round the wall: well above the 6 m straight line
    assert expert["geodesic_length"] > 7.5 and expert["straight_length"] == pytest.approx(6.0)
    assert 0.5 < expert["spl"] <= 1.0 and expert["spl_straight"] < expert["spl"]
    assert not straight["success"] and straight["termination"] in ("stuck", "timeout")
    assert straight["spl"] == 0.0 and straight["collisions"] > 0


def test_an_episode_that_raises_is_recorded_and_the_run_goes_on(tiny_cfg, monkeypatch):
    from navcmpo.sim.env import NavEnv

    specs = benchmark_episodes(tiny_cfg, ["cluttered-easy"], 0, 2, "dingo")
    bad_goal = np.asarray(specs[0].goal)
    original = NavEnv.step

    def flaky_step(self, action):
        if np.allclose(self.goal, bad_goal) and self.t > 1.0:
            raise RuntimeError("physics exploded")
        return original(self, action)

    monkeypatch.setattr(NavEnv, "step", flaky_step)
    records = run_specs(tiny_cfg, specs, "expert", {}, "dingo", workers=1)
    assert [r["termination"] for r in records] == ["error", "success"]
    assert records[0]["reason"] == "RuntimeError: physics exploded" and not records[0]["success"]
    assert records[0]["path"].shape[1] == 3 and len(records[0]["path"]) > 1  # the path driven until the error
    assert records[0]["steps"] >= 2  # the steps before the error are kept


def test_worker_rebuilds_its_env_after_an_error(tiny_cfg):
    worker = _Worker(tiny_cfg, "dingo", "expert", {}, None)
    bad = EpisodeSpec(0, "cluttered-easy", 1, 0, (1.0, 1.0), (2.0, 2.0), 1.0, 1)  # a pose without yaw
    try:
        assert worker.run(bad)["termination"] == "error" and worker.env is None
        good = benchmark_episodes(tiny_cfg, ["cluttered-easy"], 0, 1, "dingo")[0]
        assert worker.run(good)["termination"] == "success"
    finally:
        worker.close()


def test_two_workers_give_the_same_records_as_one(tiny_cfg):
    specs = benchmark_episodes(tiny_cfg.model_copy(update={"eval": tiny_cfg.eval.model_copy(update={"scenes_per_family": 2})}),
                               ["cluttered-easy"], 0, 3, "dingo")
    one = run_specs(tiny_cfg, specs, "expert", {}, "dingo", workers=1)
    two = run_specs(tiny_cfg, specs, "expert", {}, "dingo", workers=2)
    assert [r["index"] for r in two] == [0, 1, 2]
    for a, b in zip(one, two):
        assert a["termination"] == b["termination"] and a["spl"] == b["spl"]
        np.testing.assert_array_equal(a["path"], b["path"])


def _crash_on_scene_7(chunk):
    import os

    from navcmpo.eval import benchmark

    if chunk[0].scene == 7:
        os._exit(3)  # what a segfault in the simulator looks like to the pool
    return [benchmark._record(s, {}, 1, [1.0], None, "timeout", "") for s in chunk]


def test_a_dead_worker_process_is_recorded_not_hung(tiny_cfg):
    from navcmpo.eval.benchmark import map_chunks

    specs = [EpisodeSpec(i, "cluttered-easy", 7 if i == 0 else 8, i, (1.0, 1.0, 0.0), (3.0, 1.0), 2.0, i) for i in range(3)]
    records = []
    map_chunks(_crash_on_scene_7, [[s] for s in specs], 2, (tiny_cfg, "dingo", "expert", {}, None), records.append)
    by_index = {r["index"]: r for r in records}
    assert sorted(by_index) == [0, 1, 2]  # every episode has a record, the run returned
    assert by_index[0]["termination"] == "error" and "worker process died" in by_index[0]["reason"]


def test_worker_threads_share_the_cores():
    import os

    from navcmpo.eval.benchmark import worker_threads

    cores = os.cpu_count() or 1
    assert worker_threads(1) == cores and worker_threads(2) == max(1, cores // 2) and worker_threads(10 * cores) == 1


def test_a_stuck_ending_is_told_apart_by_what_holds_the_robot(tiny_cfg):
    """The taxonomy every evaluation records: against the wall ahead, pinned by the wall beside, or in free space."""
    from navcmpo.eval.outcomes import end_outcome, outcome_counts
    from navcmpo.sim.mesh_scenes import scene_geometry
    from navcmpo.sim.robots import get_robot

    geo, robot = scene_geometry(_wall_scene(), tiny_cfg.sim.grid_resolution), get_robot("dingo")
    touch = 5.9 - robot.radius  # the wall's face is at x = 5.9
    assert end_outcome("stuck", geo, robot, (touch, 2.0, 0.0)) == "stuck_ahead"  # facing the wall
    assert end_outcome("stuck", geo, robot, (touch, 2.0, 0.5 * np.pi - 0.1)) == "stuck_side"  # along it, rubbing it
    assert end_outcome("stuck", geo, robot, (3.0, 6.0, 0.0)) == "stuck_free"
    assert end_outcome("success", geo, robot, (3.0, 6.0, 0.0)) == "success"
    counts = outcome_counts([{"outcome": "stuck_side"}, {"outcome": "success"}, {"outcome": "stuck_side"}])
    assert counts["stuck_side"] == 2 and counts["success"] == 1 and sum(counts.values()) == 3
    assert outcome_counts([{"termination": "stuck"}]) is None  # records from before the taxonomy
