"""Stage-1 training speed (issue 5). Prints, writes nothing.

    nice python benchmarks/bench_train.py [--preset default] [--iters 10] [--threads 2] [--encoders]

Times `train_step` (forward, loss, backward, clip, AdamW) on random batches of
the preset's shapes (navcmpo.models.synthetic), so the figure is the model's
cost without the loader (bench_labels.py times the loader). Reports samples/s
per method and the MeanFlow / flow-matching step-time ratio, with the two
measured interleaved so load on the machine affects both alike. --encoders
also times the compact encoder variants with the navcmp loss.
"""

from __future__ import annotations

import argparse
import statistics
import time


def _setup(preset: str, method: str, extra: list[str]):
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.policy import build_policy
    from navcmpo.models.synthetic import STATS, synthetic_batch
    from navcmpo.train.stage1 import make_optimizer

    torch.manual_seed(0)
    cfg = load_config(preset, overrides=[f"generator.method={method}", *extra])
    policy = build_policy(cfg, STATS)
    opt, sched = make_optimizer(policy, cfg)
    batch = synthetic_batch(cfg, cfg.stage1.batch_size)
    return cfg, policy, opt, sched, batch


def _time_step(run) -> float:
    from navcmpo.train.stage1 import train_step

    cfg, policy, opt, sched, batch = run
    t0 = time.perf_counter()
    train_step(policy, batch, opt, sched, cfg.stage1.grad_clip)
    return time.perf_counter() - t0


def _interleaved(runs: dict, iters: int) -> dict:
    """Median seconds per step of each run, the runs taking turns each iteration (1 warm-up)."""
    times = {k: [] for k in runs}
    for i in range(iters + 1):
        for k, run in runs.items():
            t = _time_step(run)
            if i:
                times[k].append(t)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--encoders", action="store_true", help="also time the compact encoder variants")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    methods = ["navcmp", "navdp", "flownav", "mp1"]
    runs = {m: _setup(args.preset, m, []) for m in methods}
    batch = runs["navcmp"][0].stage1.batch_size
    med = _interleaved(runs, args.iters)
    print(f"preset {args.preset}, batch {batch}, {args.threads} threads, median of {args.iters} steps")
    for m in methods:
        print(f"  {m:8s} {1000 * med[m]:7.1f} ms/step  {batch / med[m]:7.1f} samples/s")
    print(f"  MeanFlow (navcmp) / flow matching (flownav) step time: {med['navcmp'] / med['flownav']:.2f}")
    if args.encoders:
        from navcmpo.models.encoders import COMPACT_VARIANTS

        enc = {v: _setup(args.preset, "navcmp", [f"model.compact_variant={v}"]) for v in COMPACT_VARIANTS}
        med = _interleaved(enc, args.iters)
        print("compact encoder variants (navcmp loss):")
        for v, run in enc.items():
            n = sum(p.numel() for p in run[1].obs_encoder.parameters())
            tokens = run[1].obs_encoder.rgb_pe.shape[0] + run[1].obs_encoder.depth_pe.shape[0]
            print(f"  {v:8s} {1000 * med[v]:7.1f} ms/step  {tokens:4d} tokens  {n / 1e3:6.1f}k encoder+fusion params")


if __name__ == "__main__":
    main()
