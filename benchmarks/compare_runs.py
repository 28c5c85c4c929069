"""The SR difference between two eval runs of the same episodes, with its 95% interval. Prints figures only.

    python benchmarks/compare_runs.py A.h5 B.h5 [--label-a A] [--label-b B]
    python benchmarks/compare_runs.py A_seed0.h5,A_seed7.h5 B_seed0.h5,B_seed7.h5   # 200 episodes, pooled

Both results files must hold the same episode set (same families, episodes and seed, e.g. one checkpoint
with and without --no-cgtr). Prints the SR of each, the difference A - B with Newcombe's interval (the
runs treated as independent, which is conservative for paired episodes), and the paired counts:
episodes only A solved, only B solved, both. The point-, image- and pixel-goal tasks run the same episodes to the
same goals and compare with each other (the goal given one way against another). Two runs of the no-goal task (`eval --task nogoal`) are compared
on the area explored and the time survived instead: each mean, the ratio of the areas, and the paired
per-start differences with their 95% t-intervals. Several files joined by commas are pooled, their episodes in
order (A's i-th file against B's i-th): e.g. the benchmark's 100 episodes and 100 of another seed.
"""

from __future__ import annotations

import argparse


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="a results file, or several joined by commas (pooled)")
    ap.add_argument("b", help="the same episodes' results for the other policy, in the same order")
    ap.add_argument("--label-a", default=None)
    ap.add_argument("--label-b", default=None)
    args = ap.parse_args()

    from navcmpo.errors import NavcmpoError
    from navcmpo.eval.metrics import paired_difference

    la, lb = args.label_a or args.a, args.label_b or args.b
    files_a, files_b = ([p for p in arg.split(",") if p] for arg in (args.a, args.b))
    if not files_a or not files_b or len(files_a) != len(files_b):
        raise SystemExit(f"error: {la} and {lb} name {len(files_a)} and {len(files_b)} results files; give each "
                         "run's files, the same number in the same order, one per episode set")
    try:
        (ra, attrs_a), (rb, attrs_b) = _pooled(files_a, la), _pooled(files_b, lb)
    except NavcmpoError as exc:
        raise SystemExit(f"error: {exc}") from None
    if (attrs_a["task"] == "nogoal") != (attrs_b["task"] == "nogoal"):  # a goal given as a point, image or pixel
        raise SystemExit(f"error: {la} is a {attrs_a['task']} run and {lb} a {attrs_b['task']} run; compare runs of "
                         "one task, or of two ways of giving the same goals (pointgoal, imagegoal, pixelgoal)")
    try:
        if attrs_a["task"] == "nogoal":
            return _exploration(ra, rb, la, lb)
        c = paired_difference(ra, rb)
    except NavcmpoError as exc:
        pooled = "; pooled, give both sides' files in the same order" if len(files_a) > 1 else ""
        raise SystemExit(f"error: {exc}{pooled}") from None
    n, a, b = c["n"], c["only_a"] + c["both"], c["only_b"] + c["both"]
    print(f"{la}: SR {100 * c['sr_a']:.1f}% ({a}/{n});  {lb}: SR {100 * c['sr_b']:.1f}% ({b}/{n})")
    print(f"difference {la} - {lb}: {100 * c['diff']:+.1f} points, 95% interval [{100 * c['lo']:+.1f}, {100 * c['hi']:+.1f}]")
    print(f"paired: only {la} {c['only_a']}, only {lb} {c['only_b']}, both {c['both']}, neither {c['neither']}")


def _pooled(paths: list[str], label: str):
    """The records of the results files, in order, and the first file's attrs; files of different tasks, or
    that hold an episode twice (the same run pooled with itself), are an error."""
    from navcmpo.eval.metrics import episode_key
    from navcmpo.eval.results import read_results

    records, attrs, seen = [], None, set()
    for path in paths:
        recs, at = read_results(path)
        if attrs is not None and at["task"] != attrs["task"]:
            raise SystemExit(f"error: {label} pools a {attrs['task']} run with a {at['task']} run ({path}); pool "
                             "runs of one task")
        keys = {episode_key(r) for r in recs}
        if keys & seen:
            raise SystemExit(f"error: {path} holds episodes {label} already pools; pool runs of different episode "
                             "sets (another --seed)")
        seen |= keys
        records += recs
        attrs = attrs or at
    return records, attrs


def _exploration(ra, rb, la: str, lb: str) -> None:
    from navcmpo.eval.metrics import paired_ratio

    area, time_s = paired_ratio(ra, rb, "area_m2"), paired_ratio(ra, rb, "time_s")
    print(f"{la}: area {area['mean_a']:.1f} m2, time {time_s['mean_a']:.1f} s;  {lb}: area {area['mean_b']:.1f} m2, "
          f"time {time_s['mean_b']:.1f} s  ({area['n']} starts)")
    print(f"area {la} / {lb}: {area['ratio']:.2f}x; difference {area['diff']:+.1f} m2, 95% interval "
          f"[{area['lo']:+.1f}, {area['hi']:+.1f}]")
    print(f"time survived {la} - {lb}: {time_s['diff']:+.1f} s, 95% interval [{time_s['lo']:+.1f}, {time_s['hi']:+.1f}]")


if __name__ == "__main__":
    main()
