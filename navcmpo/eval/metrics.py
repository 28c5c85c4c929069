"""Benchmark metrics: SR, SPL (geodesic and NavDP's straight-line variant), summaries.

SPL follows Anderson et al. 2018: S * l / max(l, p) with l the shortest path
length and p the driven path length. `spl` uses the geodesic shortest path,
`spl_straight` the straight-line start-goal distance (NavDP's benchmark).

An episode record is a dict with at least `family`, `success` (bool), `spl`,
`spl_straight`, `collisions`, `termination` and `step_ms` (list of planning
times of its steps, ms).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

SUMMARY_KEYS = ("sr", "spl", "spl_straight", "collisions_per_episode", "episodes", "latency_ms")


def spl(success: bool, shortest: float, driven: float) -> float:
    """S * l / max(l, p); 0 for a failure. A non-positive or infinite l gives 0 (undefined episode)."""
    if not success or not np.isfinite(shortest) or shortest <= 0:
        return 0.0
    return float(shortest / max(shortest, driven))


def path_length(poses: np.ndarray) -> float:
    """Length of a driven path, poses (P,2+) world: the sum of XY segment lengths."""
    poses = np.asarray(poses, dtype=np.float64)
    if len(poses) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum())


def _median(values: Sequence[float]) -> float | None:
    return float(np.median(values)) if len(values) else None


TERMINATIONS = ("success", "stuck", "timeout", "collision", "error")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (sound at 0% and 100%, unlike the normal one)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def difference_interval(s1: int, n1: int, s2: int, n2: int) -> tuple[float, float, float]:
    """(p1 - p2, lo, hi): a difference of two success rates with Newcombe's 95% interval (from the two
    Wilson intervals; sound near 0% and 100% where the normal one is not)."""
    p1, p2 = s1 / max(n1, 1), s2 / max(n2, 1)
    (l1, u1), (l2, u2) = wilson_interval(s1, n1), wilson_interval(s2, n2)
    d = p1 - p2
    return d, float(d - np.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)), float(d + np.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))


def episode_key(record: dict) -> tuple:
    return (record["family"], tuple(np.round(record["start"], 4)), tuple(np.round(record["goal"], 4)))


def same_episodes(records_a: Sequence[dict], records_b: Sequence[dict]) -> bool:
    """Whether two runs' records are the same episodes (family, start, goal) in the same order."""
    return [episode_key(r) for r in records_a] == [episode_key(r) for r in records_b]


def paired_difference(records_a: Sequence[dict], records_b: Sequence[dict]) -> dict:
    """SR of A minus SR of B over the same episodes: {sr_a, sr_b, diff, lo, hi, n, only_a, only_b, both,
    neither}; [lo, hi] is Newcombe's 95% interval (difference_interval, the runs treated as independent,
    which is conservative for paired episodes), the counts are the pairs. Episodes that differ (family,
    start, goal, in order) are a one-line NavcmpoError."""
    from navcmpo.errors import NavcmpoError

    if not same_episodes(records_a, records_b):
        raise NavcmpoError("the two runs are not the same episodes; evaluate both with the same --scene, "
                           "--episodes and --seed")
    sa = np.array([bool(r["success"]) for r in records_a], dtype=bool)
    sb = np.array([bool(r["success"]) for r in records_b], dtype=bool)
    n = len(sa)
    d, lo, hi = difference_interval(int(sa.sum()), n, int(sb.sum()), n)
    return {"sr_a": float(sa.mean()) if n else 0.0, "sr_b": float(sb.mean()) if n else 0.0, "diff": d, "lo": lo,
            "hi": hi, "n": n, "only_a": int((sa & ~sb).sum()), "only_b": int((~sa & sb).sum()),
            "both": int((sa & sb).sum()), "neither": int((~sa & ~sb).sum())}


def mean_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """(mean, lo, hi): Student's t-interval of the mean ((mean, mean, mean) for fewer than 2 values)."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return 0.0, 0.0, 0.0
    mean = float(v.mean())
    if len(v) < 2:
        return mean, mean, mean
    half = float(stats.t.ppf(0.5 + level / 2, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))
    return mean, mean - half, mean + half


def exploration_stats(records: Sequence[dict]) -> dict:
    """The no-goal task's figures over episodes: mean time survived (s) and area explored (m^2), each with its
    95% t-interval; an episode that raised counts 0 for both."""
    time_s = [r["time_s"] if r["termination"] != "error" else 0.0 for r in records]
    area = [r.get("area_m2", 0.0) if r["termination"] != "error" else 0.0 for r in records]
    t, tlo, thi = mean_interval(time_s)
    a, alo, ahi = mean_interval(area)
    return {"time_s": t, "time_s_ci95": [tlo, thi], "area_m2": a, "area_m2_ci95": [alo, ahi]}


def paired_ratio(records_a: Sequence[dict], records_b: Sequence[dict], key: str = "area_m2") -> dict:
    """The no-goal task's A against B on the same episodes: {mean_a, mean_b, ratio (of the means), diff, lo, hi}
    with [lo, hi] the 95% t-interval of the paired per-episode difference of `key`."""
    from navcmpo.errors import NavcmpoError

    if not same_episodes(records_a, records_b):
        raise NavcmpoError("the two runs are not the same episodes; evaluate both with the same --scene, "
                           "--episodes and --seed")
    a = np.array([r.get(key, 0.0) for r in records_a], dtype=np.float64)
    b = np.array([r.get(key, 0.0) for r in records_b], dtype=np.float64)
    d, lo, hi = mean_interval(a - b)
    return {"mean_a": float(a.mean()), "mean_b": float(b.mean()),
            "ratio": float(a.mean() / b.mean()) if b.mean() > 0 else float("inf"), "diff": d, "lo": lo, "hi": hi,
            "n": len(a)}


def summarize(records: Iterable[dict], task: str = "pointgoal") -> dict:
    """Rates over a set of episodes -> {sr, sr_ci95, spl, spl_straight, collisions_per_episode, episodes,
    latency_ms, errors, terminations}.

    Errored episodes count as failures (the policy did not reach the goal) and are
    counted separately under `errors`. latency_ms = median over all planning steps.
    sr_ci95 = the Wilson 95% interval of the SR; terminations = episodes per way of ending; outcomes = the
    same with stuck split by what held the robot (navcmpo.eval.outcomes; None for records without them).
    """
    from navcmpo.eval.outcomes import outcome_counts

    records = list(records)
    n = len(records)
    steps = [t for r in records for t in r.get("step_ms", [])]
    ends = {t: sum(r["termination"] == t for r in records) for t in TERMINATIONS}
    explore = {}
    if task == "nogoal":
        explore = exploration_stats(records)
    if n == 0:
        return {"sr": 0.0, "sr_ci95": [0.0, 1.0], "spl": 0.0, "spl_straight": 0.0, "collisions_per_episode": 0.0,
                "episodes": 0, "latency_ms": None, "errors": 0, "terminations": ends, "outcomes": None, **explore}
    return {
        **explore,
        "sr": float(np.mean([bool(r["success"]) for r in records])),
        "spl": float(np.mean([r["spl"] for r in records])),
        "spl_straight": float(np.mean([r["spl_straight"] for r in records])),
        "collisions_per_episode": float(np.mean([r["collisions"] for r in records])),
        "episodes": n,
        "latency_ms": _median(steps),
        "errors": ends["error"],
        "terminations": ends,
        "outcomes": outcome_counts(records),
        "sr_ci95": list(wilson_interval(ends["success"], n)),
    }


def summarize_families(records: Sequence[dict], families: Sequence[str], task: str = "pointgoal") -> tuple[dict, dict]:
    """Per-family summaries and their average.

    The average of the rates is the mean over families (as the paper's "Average"
    column), so a family with more episodes does not dominate; `episodes`,
    `errors` and `terminations` are totals, `latency_ms` the median over all
    steps and `sr_ci95` the interval of the pooled rate (the average's own
    when every family has the same number of episodes).
    """
    per = {f: summarize((r for r in records if r["family"] == f), task) for f in families}
    present = [s for s in per.values() if s["episodes"] > 0]
    avg = summarize(records, task)
    means = ("sr", "spl", "spl_straight", "collisions_per_episode") + (("time_s", "area_m2") if task == "nogoal" else ())
    for key in means:
        avg[key] = float(np.mean([s[key] for s in present])) if present else 0.0
    return per, avg
