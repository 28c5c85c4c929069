"""A Stage 2 recipe on several training seeds, each paired with its Stage 1 init (navcmpo.seeds). Prints figures.

    python benchmarks/stage2_seeds.py --init runs/quickstart/ckpt_navcmp_r4 --out runs/seeds/go2 \
        [--robot go2] [--seeds 0,1,2] [--preset default] [--set stage2.bc=false ...]

Per seed: `train stage2 --seed S` of the init into OUT/seed<S>, its delivered checkpoint (OUT/seed<S>/best
where it validated) evaluated on the benchmark's episodes on the robot, the paired SR difference to the init on
those episodes with its 95% interval; then the mean over seeds with Student's t-interval. A rerun keeps every
finished run and evaluation (use a new --out for another recipe). OUT/seeds.json holds the figures.
"""

from __future__ import annotations

import argparse


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", required=True, help="the Stage 1 checkpoint")
    ap.add_argument("--out", required=True)
    ap.add_argument("--robot", default=None, help="the embodiment to adapt to (stage2.robot)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="KEY=VALUE config override (repeatable)")
    args = ap.parse_args()

    from navcmpo.config import load_config
    from navcmpo.errors import NavcmpoError
    from navcmpo.seeds import run_seeds, seeds_table

    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"error: --seeds {args.seeds}: give whole numbers separated by commas, e.g. 0,1,2") from None
    try:
        sets = args.sets + ([f"stage2.robot={args.robot}"] if args.robot else [])
        cfg = load_config(args.preset, overrides=sets)
        summary = run_seeds(cfg, args.init, args.out, seeds)
    except NavcmpoError as exc:
        raise SystemExit(f"error: {exc}") from None
    print(seeds_table(summary))


if __name__ == "__main__":
    main()
