"""Two training recipes over the same seeds (an ablation against its full recipe): each seed's SR difference on the
same episodes with its paired 95% interval, then the mean over seeds with Student's t-interval. Prints figures.

    python benchmarks/compare_seeds.py --a ABL/eval_seed0.h5 ABL/eval_seed1.h5 ABL/eval_seed2.h5 \
        --b FULL/eval_seed0.h5 FULL/eval_seed1.h5 FULL/eval_seed2.h5 [--label-a "no BC"] [--label-b "the recipe"]

The i-th run of --a is paired with the i-th of --b: give them in the same seed order. Every pair must hold the same
episodes (the same benchmark and seed), of one robot and one goal task (no-goal runs: `benchmarks/compare_runs.py`).
"""

from __future__ import annotations

import argparse


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", nargs="+", required=True, help="one eval run per seed of the recipe compared")
    ap.add_argument("--b", nargs="+", required=True, help="one eval run per seed of the recipe it is compared with")
    ap.add_argument("--label-a", default="A")
    ap.add_argument("--label-b", default="B")
    args = ap.parse_args()
    if len(args.a) != len(args.b):
        raise SystemExit(f"error: {len(args.a)} runs for --a and {len(args.b)} for --b; give one of each per seed")

    from navcmpo.errors import NavcmpoError
    from navcmpo.eval.metrics import paired_difference
    from navcmpo.eval.results import read_results
    from navcmpo.seeds import points as pct
    from navcmpo.seeds import t_interval

    la, lb = args.label_a, args.label_b
    print(f"{la} against {lb}, seed by seed (paired on the same episodes)")
    print(f"pair  SR {la} %  SR {lb} %  difference  95% interval     only {la} / only {lb}")
    diffs = []
    for i, (a, b) in enumerate(zip(args.a, args.b)):
        try:
            (ra, attrs_a), (rb, attrs_b) = read_results(a), read_results(b)
            for key in ("robot", "task"):
                if attrs_a[key] != attrs_b[key]:
                    raise NavcmpoError(f"{a} is a {attrs_a[key]} run and {b} a {attrs_b[key]} run; pair runs of one "
                                       f"{key}")
            if attrs_a["task"] == "nogoal":
                raise NavcmpoError(f"{a} is a no-goal run: it has no success rate; compare no-goal runs with "
                                   "benchmarks/compare_runs.py")
            c = paired_difference(ra, rb)
        except (NavcmpoError, OSError) as exc:
            raise SystemExit(f"error: pair {i}: {exc}") from None
        diffs.append(c["diff"])
        print(f"{i:<5} {100 * c['sr_a']:6.1f}  {100 * c['sr_b']:6.1f}  {pct(c['diff']):>6}  "
              f"[{pct(c['lo'])}, {pct(c['hi'])}]   {c['only_a']:>4} / {c['only_b']}")
    mean, lo, hi = t_interval(diffs)
    if len(diffs) == 1:
        print(f"one seed: {pct(mean)} points, no interval over seeds (give three seeds for a claim)")
    else:
        print(f"mean over {len(diffs)} seeds: {pct(mean)} points, 95% t-interval [{pct(lo)}, {pct(hi)}]")


if __name__ == "__main__":
    main()
