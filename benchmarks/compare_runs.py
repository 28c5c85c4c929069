"""The SR difference between two eval runs of the same episodes, with its 95% interval. Prints figures only.

    python benchmarks/compare_runs.py A.h5 B.h5 [--label-a A] [--label-b B]

Both results files must hold the same episode set (same families, episodes and seed, e.g. one checkpoint
with and without --no-cgtr). Prints the SR of each, the difference A - B with Newcombe's interval (the
runs treated as independent, which is conservative for paired episodes), and the paired counts:
episodes only A solved, only B solved, both.
"""

from __future__ import annotations

import argparse


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--label-a", default=None)
    ap.add_argument("--label-b", default=None)
    args = ap.parse_args()

    import numpy as np

    from navcmpo.eval.metrics import difference_interval
    from navcmpo.eval.results import read_results

    (ra, _), (rb, _) = read_results(args.a), read_results(args.b)
    key = lambda r: (r["family"], tuple(np.round(r["start"], 4)), tuple(np.round(r["goal"], 4)))  # noqa: E731
    if [key(r) for r in ra] != [key(r) for r in rb]:
        raise SystemExit("error: the two runs are not the same episodes; evaluate both with the same --scene, "
                         "--episodes and --seed")
    sa = np.array([bool(r["success"]) for r in ra])
    sb = np.array([bool(r["success"]) for r in rb])
    n = len(sa)
    d, lo, hi = difference_interval(int(sa.sum()), n, int(sb.sum()), n)
    la, lb = args.label_a or args.a, args.label_b or args.b
    print(f"{la}: SR {100 * sa.mean():.1f}% ({sa.sum()}/{n});  {lb}: SR {100 * sb.mean():.1f}% ({sb.sum()}/{n})")
    print(f"difference {la} - {lb}: {100 * d:+.1f} points, 95% interval [{100 * lo:+.1f}, {100 * hi:+.1f}]")
    print(f"paired: only {la} {int((sa & ~sb).sum())}, only {lb} {int((~sa & sb).sum())}, both {int((sa & sb).sum())}, "
          f"neither {int((~sa & ~sb).sum())}")


if __name__ == "__main__":
    main()
