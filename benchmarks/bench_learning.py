"""What a trained policy has learned (issue 9). Prints figures only.

    python benchmarks/bench_learning.py --held-out HELD.zarr --policy CKPT [--policy CKPT ...]
        [--frames 256] [--episodes 10] [--workers 2]

For each checkpoint (e.g. the quickstart's rounds runs/quickstart/ckpt_navcmp_r0, _r1, _r2):
1. open loop on the frames of a labelled held-out store (build one with another seed:
   `navcmpo data build --seed 1000 --num-scenes 1 --out HELD.zarr && navcmpo data label HELD.zarr`):
   waypoint error of the chosen and of the best of K candidates, split by obstacle
   distance and turn; the critic's rank correlation with the true score over the
   generated candidates; the CGTR displacement (navcmpo.eval.diagnostics), with
   CGTR off and on;
2. closed loop: SR (95% interval), collisions per episode and terminations on the
   benchmark, against the checkpoint's training data (frames of its store) and its
   iterations counted along its --init chain: a learning curve.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def lineage(ckpt: Path) -> tuple[int, int]:
    """(frames of the store it was trained on, iterations including the checkpoints it was initialised from)."""
    import zarr

    doc = json.loads((ckpt / "config.json").read_text())
    frames, iters = 0, int(doc.get("iteration") or 0)
    for parent in doc.get("parents", []):
        if parent.get("schema") == "navcmpo.episodes" and Path(parent["path"]).exists():
            frames = int(zarr.open_group(parent["path"], mode="r")["frames/pose"].shape[0])
        if parent.get("schema") == "navcmpo.checkpoint" and Path(parent["path"]).exists():
            iters += lineage(Path(parent["path"]))[1]
    return frames, iters


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--held-out", required=True, help="a labelled episodes store of scenes not trained on")
    ap.add_argument("--policy", action="append", required=True, help="checkpoint directory (repeatable)")
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--candidates", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=10, help="closed-loop episodes per family (0 = skip)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()

    import torch

    from navcmpo.config import load_config
    from navcmpo.eval.benchmark import run_benchmark
    from navcmpo.eval.diagnostics import open_loop
    from navcmpo.eval.metrics import summarize_families
    from navcmpo.models.checkpoint import load_policy

    torch.set_num_threads(1)
    curve = []
    for spec in args.policy:
        policy, cfg = load_policy(spec)
        frames, iters = lineage(Path(spec))
        print(f"== {spec}: trained on {frames} frames, {iters} iterations")
        for cgtr in (False, True):
            d = open_loop(policy, args.held_out, frames=args.frames, candidates=args.candidates, cgtr=cgtr)
            w, r = d["waypoint_error_m"], d["ranking"]
            print(f"  open loop, CGTR {'on ' if cgtr else 'off'} ({d['frames']} frames, K={d['candidates']}, first "
                  f"{d['near_waypoints']} waypoints): error chosen {100 * w['chosen_median']:.1f} cm, best of K "
                  f"{100 * w['best_of_k_median']:.1f} cm; critic Spearman {r['spearman_mean']:+.2f}; unsafe chosen "
                  f"{r['unsafe_chosen_mean']:.3f} vs candidates {r['unsafe_candidates_mean']:.3f}; true score chosen "
                  f"{r['true_score_chosen_mean']:+.2f} vs best {r['true_score_best_mean']:+.2f}")
            by_obs = ", ".join(f"{k} m: {100 * v['median']:.1f} cm ({v['frames']})"
                               for k, v in w["chosen_by_obstacle_m"].items() if v["median"] is not None)
            by_turn = ", ".join(f"{k} deg: {100 * v['median']:.1f} cm ({v['frames']})"
                                for k, v in w["chosen_by_turn_deg"].items() if v["median"] is not None)
            print(f"    by obstacle distance {by_obs}\n    by turn {by_turn}")
        print(f"  CGTR moves the farthest waypoint {100 * d['cgtr_move_m']['median']:.1f} cm (median), "
              f"{100 * d['cgtr_move_m']['p90']:.1f} cm (p90)")
        if args.episodes:
            base = load_config(cfg.preset)
            res = run_benchmark(base, spec, families=["all"], episodes=args.episodes, workers=args.workers)
            _, avg = summarize_families(res.records, res.meta["families"])
            curve.append((spec, frames, iters, avg))
    if curve:
        print("\nlearning curve (closed loop, all families):")
        print(f"{'checkpoint':40s} {'frames':>7s} {'iters':>6s} {'SR %':>6s} {'95% CI':>12s} {'coll/ep':>8s}  terminations")
        for spec, frames, iters, avg in curve:
            lo, hi = avg["sr_ci95"]
            print(f"{spec:40s} {frames:7d} {iters:6d} {100 * avg['sr']:6.1f} {100 * lo:5.1f}-{100 * hi:5.1f} "
                  f"{avg['collisions_per_episode']:8.1f}  {avg['terminations']}")


if __name__ == "__main__":
    main()
