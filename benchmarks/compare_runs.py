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

    from navcmpo.errors import NavcmpoError
    from navcmpo.eval.metrics import paired_difference
    from navcmpo.eval.results import read_results

    (ra, _), (rb, _) = read_results(args.a), read_results(args.b)
    try:
        c = paired_difference(ra, rb)
    except NavcmpoError as exc:
        raise SystemExit(f"error: {exc}") from None
    n, a, b = c["n"], c["only_a"] + c["both"], c["only_b"] + c["both"]
    la, lb = args.label_a or args.a, args.label_b or args.b
    print(f"{la}: SR {100 * c['sr_a']:.1f}% ({a}/{n});  {lb}: SR {100 * c['sr_b']:.1f}% ({b}/{n})")
    print(f"difference {la} - {lb}: {100 * c['diff']:+.1f} points, 95% interval [{100 * c['lo']:+.1f}, {100 * c['hi']:+.1f}]")
    print(f"paired: only {la} {c['only_a']}, only {lb} {c['only_b']}, both {c['both']}, neither {c['neither']}")


if __name__ == "__main__":
    main()
