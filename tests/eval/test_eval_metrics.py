import math

import numpy as np
import pytest

from navcmpo.eval.metrics import path_length, spl, summarize, summarize_families


def test_straight_corridor_gives_spl_one():
    # Driving the shortest path exactly: l_path == l_geo.
    xs = np.linspace(0.0, 8.0, 81)
    path = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=1)
    assert path_length(path) == pytest.approx(8.0)
    assert spl(True, 8.0, path_length(path)) == pytest.approx(1.0)


def test_known_detour_gives_the_ratio():
    # A wall between start (0,0) and goal (4,0): the geodesic goes round it (6 m),
    # the driven path takes a wider detour of 3 + 4 + 3 = 10 m.
    path = np.array([[0, 0, 0], [0, 3, 0], [4, 3, 0], [4, 0, 0]], float)
    driven = path_length(path)
    assert driven == pytest.approx(10.0)
    assert spl(True, 6.0, driven) == pytest.approx(0.6)
    assert spl(True, 4.0, driven) == pytest.approx(0.4)  # spl_straight with the 4 m line


def test_failure_and_degenerate_cases():
    assert spl(False, 5.0, 5.0) == 0.0
    assert spl(True, 0.0, 1.0) == 0.0
    assert spl(True, math.inf, 1.0) == 0.0
    # Shorter than the geodesic (cutting corners within the success radius) is capped at 1.
    assert spl(True, 5.0, 4.0) == 1.0


def _rec(family, success, spl_v, collisions=0, termination=None, step_ms=(10.0,)):
    return {"family": family, "success": success, "spl": spl_v, "spl_straight": spl_v / 2, "collisions": collisions,
            "termination": termination or ("success" if success else "timeout"), "step_ms": list(step_ms)}


def test_summaries_average_over_families():
    recs = [_rec("home", True, 0.8, 1), _rec("home", False, 0.0, 3, "error"),
            _rec("commercial", True, 1.0, 0, step_ms=(20.0, 30.0)), _rec("commercial", True, 0.6),
            _rec("commercial", True, 0.2)]
    per, avg = summarize_families(recs, ["home", "commercial"])
    assert per["home"]["sr"] == 0.5 and per["home"]["errors"] == 1 and per["home"]["collisions_per_episode"] == 2
    assert per["commercial"]["sr"] == 1.0 and per["commercial"]["spl"] == pytest.approx(0.6)
    assert avg["sr"] == pytest.approx(0.75)  # mean of the families, not of the 5 episodes
    assert avg["episodes"] == 5 and avg["errors"] == 1
    assert avg["latency_ms"] == pytest.approx(10.0)  # median over all 6 steps
    assert summarize([])["episodes"] == 0


def test_wilson_interval_and_termination_counts():
    from navcmpo.eval.metrics import wilson_interval

    lo, hi = wilson_interval(0, 25)
    assert lo == 0.0 and 0.12 < hi < 0.14  # an empty score still has an upper bound
    lo, hi = wilson_interval(15, 25)
    assert lo < 0.6 < hi and lo == pytest.approx(0.407, abs=2e-3) and hi == pytest.approx(0.766, abs=2e-3)
    recs = [{"success": t == "success", "spl": 1.0 if t == "success" else 0.0, "spl_straight": 0.0, "collisions": 0,
             "termination": t, "family": "home"} for t in ["success", "stuck", "stuck", "timeout"]]
    s = summarize(recs)
    assert s["terminations"] == {"success": 1, "stuck": 2, "timeout": 1, "collision": 0, "error": 0}
    assert s["sr_ci95"] == list(wilson_interval(1, 4))


def test_difference_interval_contains_the_difference_and_shrinks_with_more_episodes():
    from navcmpo.eval.metrics import difference_interval

    d, lo, hi = difference_interval(60, 100, 45, 100)
    assert d == pytest.approx(0.15) and lo < 0.15 < hi and lo > 0.0  # 15 points over 100 episodes: significant
    d2, lo2, hi2 = difference_interval(6, 10, 4, 10)
    assert lo2 < 0 < hi2 and (hi2 - lo2) > (hi - lo)


def test_paired_difference_counts_the_pairs_and_refuses_other_episodes():
    import numpy as np
    import pytest

    from navcmpo.errors import NavcmpoError
    from navcmpo.eval.metrics import difference_interval, paired_difference

    def run(successes):
        return [{"family": "home", "start": np.array([i, 0.0, 0.0]), "goal": np.array([i, 5.0]), "success": s}
                for i, s in enumerate(successes)]

    a, b = run([1, 1, 1, 0, 0, 1]), run([1, 0, 0, 0, 1, 1])
    c = paired_difference(a, b)
    assert (c["only_a"], c["only_b"], c["both"], c["neither"], c["n"]) == (2, 1, 2, 1, 6)
    assert (c["diff"], c["lo"], c["hi"]) == difference_interval(4, 6, 3, 6) and c["sr_a"] == 4 / 6
    with pytest.raises(NavcmpoError, match="not the same episodes"):
        paired_difference(a, run([1, 0, 0, 0, 1, 1])[::-1])
