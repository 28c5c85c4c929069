"""The ONNX export against PyTorch: the same plans, and the planning step's time, side by side. Prints figures.

    python benchmarks/bench_onnx.py --policy runs/quickstart/ckpt_navcmp_r4 --out runs/onnx/qs [--observations 100]
    python benchmarks/bench_onnx.py --preset paper --out runs/onnx/paper --chains looped   # a random-weight checkpoint

1. Export (`navcmpo export`) of each chain in `--chains` (unrolled, looped), each also with int8 encoders
   (kept in OUT; a rerun reuses them). For the paper preset use `--chains looped`: on 2 cores its unrolled
   trace had not finished after 9 minutes, and the looped export took 15.
2. Agreement: each planner and PyTorch's plan the same recorded observations (an expert drive, as export's
   verification) with the same noise, one at a time: the largest waypoint difference over all candidates (m),
   the largest score difference, and how often both chose the same candidate.
3. Latency on `--threads` threads (default 1): PyTorch's planner and each ONNX planner in turn, interleaved
   over `--repeats` rounds so that machine load falls on all alike; the median ms and its ratio to PyTorch's.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def _random_checkpoint(preset: str, out: Path) -> Path:
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy

    if (out / "config.json").is_file():
        return out
    torch.manual_seed(0)
    cfg = load_config(preset)
    stats = {"delta_mean": [0.1, 0.0, 0.0], "delta_std": [0.05, 0.05, 0.1]}
    return save_checkpoint(out, build_policy(cfg, stats).eval(), cfg, stats)


def _export(policy: Path, out: Path, chain: str, quantize: str | None) -> Path:
    from navcmpo.export.onnx_export import export_onnx

    if not (out / "export.json").is_file():
        t0 = time.perf_counter()
        export_onnx(policy, out, chain=chain, quantize=quantize, verify_observations=4)
        print(f"exported {out} in {time.perf_counter() - t0:.0f} s")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", type=Path, help="a checkpoint (default: a random-weight one of --preset)")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--observations", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--chains", default="unrolled,looped", help="the chains to export, each also with int8 encoders")
    args = ap.parse_args()
    chains = [c.strip() for c in args.chains.split(",") if c.strip()]
    if not chains or set(chains) - {"unrolled", "looped"}:
        raise SystemExit(f"error: --chains {args.chains}: give unrolled, looped or both, e.g. --chains looped")

    import torch

    from navcmpo.export.onnx_export import compare_planners, recorded_observations
    from navcmpo.export.runtime import load_onnx_planner
    from navcmpo.models.checkpoint import load_policy

    args.out.mkdir(parents=True, exist_ok=True)
    ckpt = args.policy or _random_checkpoint(args.preset, args.out / f"ckpt_{args.preset}")
    torch.set_num_threads(args.threads)
    policy, cfg = load_policy(ckpt)
    planners = {"torch": policy}
    for chain in chains:
        planners[f"onnx {chain}"] = load_onnx_planner(ckpt, _export(ckpt, args.out / chain, chain, None),
                                                      threads=args.threads)
    for chain in chains:
        # the unrolled int8 export keeps its folder name from before the looped one existed
        q = _export(ckpt, args.out / ("int8" if chain == "unrolled" else f"int8_{chain}"), chain, "int8")
        planners[f"onnx {chain} int8"] = load_onnx_planner(ckpt, q, threads=args.threads, int8=True)
    records = recorded_observations(cfg, args.observations)
    print(f"{ckpt} ({cfg.preset} preset, {cfg.generator.method}), {len(records)} recorded observations, "
          f"{args.threads} thread(s)")
    print("agreement with PyTorch (same observations, same noise):")
    for name, planner in list(planners.items())[1:]:
        c = compare_planners(policy, planner, records)
        print(f"  {name:<20} waypoints within {c['max_waypoint_m']:.2e} m, scores within {c['max_score']:.2e}, "
              f"the same choice {c['same_choice']}/{c['observations']}")
    obs = {k: np.asarray(v)[None] for k, v in records[0].items()}
    times = {name: [] for name in planners}
    with torch.no_grad():
        for planner in planners.values():
            for i in range(5):
                planner.plan(obs, seed=i)
        for r in range(args.repeats):
            for name, planner in planners.items():
                t0 = time.perf_counter()
                planner.plan(obs, seed=r)
                times[name].append(1e3 * (time.perf_counter() - t0))
    base = float(np.median(times["torch"]))
    print(f"planning step, median of {args.repeats} (interleaved):")
    for name, t in times.items():
        med = float(np.median(t))
        print(f"  {name:<20} {med:7.1f} ms   ratio to torch {med / base:.2f}")


if __name__ == "__main__":
    main()
