import numpy as np
import pytest

from navcmpo.errors import NavcmpoError
from navcmpo.eval.plots import grid_extent, plot_episode_map, plot_sweep
from navcmpo.eval.sweep import parse_sweep, sweep_points, sweep_series, tagged_path


def test_parse_sweep():
    assert parse_sweep("steps=1,2,5,10") == ("steps", [1, 2, 5, 10])
    assert parse_sweep("eta=0,0.2,0.4") == ("eta", [0.0, 0.2, 0.4])
    for bad in ("steps", "gamma=1,2", "steps=a,b", "steps=0,1", "eta="):
        with pytest.raises(NavcmpoError, match="--sweep"):
            parse_sweep(bad)


def test_steps_sweep_runs_with_and_without_cgtr():
    points = sweep_points("steps", [1, 5], {"candidates": 8})
    assert [(p.label, p.value, p.plan["cgtr"]) for p in points] == [
        ("with CGTR", 1, True), ("with CGTR", 5, True), ("w/o CGTR", 1, False), ("w/o CGTR", 5, False)]
    assert all(p.plan["candidates"] == 8 for p in points)
    assert [p.tag("steps") for p in points][:2] == ["steps1_cgtr", "steps5_cgtr"]
    summaries = [{"average": {"sr": v}} for v in (0.1, 0.5, 0.0, 0.3)]
    xs, series = sweep_series("steps", points, summaries)
    assert xs == [1, 5] and series == {"with CGTR": [0.1, 0.5], "w/o CGTR": [0.0, 0.3]}
    eta = sweep_points("eta", [0.0, 0.4], {})
    assert [p.plan for p in eta] == [{"eta": 0.0, "cgtr": True}, {"eta": 0.4, "cgtr": True}]
    assert tagged_path("out/r.h5", "eta0.4").as_posix() == "out/r_eta0.4.h5"


def test_plots_write_pngs(tmp_path):
    occ = np.zeros((40, 60), bool)
    occ[:, 28:32] = True
    occ[15:25, 28:32] = False  # a door
    paths = {"navcmp": np.array([[0.5, 0.5, 0], [1.5, 1.0, 0], [2.5, 1.0, 0]]), "navdp": np.array([[0.5, 0.5, 0], [2.5, 1.5, 0]])}
    png = plot_episode_map(tmp_path / "m.png", occ, (0.0, 0.0), 0.05, paths, (0.5, 0.5), (2.5, 1.0),
                           reference=np.array([[0.5, 0.5], [2.5, 1.0]]), title="t", success={"navcmp": True})
    assert png.read_bytes()[:4] == b"\x89PNG"
    png = plot_sweep(tmp_path / "s" / "sweep.png", [1, 2, 5], {"a": [0.1, 0.2, 0.3], "b": [0.0, 0.1, 0.2]}, xlabel="steps",
                     latency={"a": [10, 20, 50], "b": [8, 15, 40]})
    assert png.stat().st_size > 1000
    # cell (0,0) centred at the origin, rows along y
    assert grid_extent((40, 60), (0.0, 0.0), 0.05) == pytest.approx((-0.025, 2.975, -0.025, 1.975))


def test_maps_overlay_runs_of_the_same_episodes(tmp_path, tiny_cfg):
    from navcmpo.eval.plots import _matching

    a = {"family": "home", "start": np.array([1.0, 2.0, 0.0]), "goal": np.array([3.0, 4.0]), "index": 0}
    b = {**a, "index": 7}
    other = {**a, "goal": np.array([3.0, 4.5])}
    assert _matching([other, b], a) is b and _matching([other], a) is None
