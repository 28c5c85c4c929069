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

    from navcmpo.eval.metrics import paired_difference
    from navcmpo.eval.results import read_results

    p = paired_difference(read_results(args.a)[0], read_results(args.b)[0])
    if p is None:
        raise SystemExit("error: the two runs are not the same episodes; evaluate both with the same --scene, "
                         "--episodes and --seed")
    n, la, lb = p["n"], args.label_a or args.a, args.label_b or args.b
    print(f"{la}: SR {100 * p['sr_a']:.1f}% ({p['successes_a']}/{n});  {lb}: SR {100 * p['sr_b']:.1f}% ({p['successes_b']}/{n})")
    print(f"difference {la} - {lb}: {100 * p['diff']:+.1f} points, 95% interval [{100 * p['lo']:+.1f}, {100 * p['hi']:+.1f}]")
    print(f"paired: only {la} {p['only_a']}, only {lb} {p['only_b']}, both {p['both']}, neither {p['neither']}")


if __name__ == "__main__":
    main()
