"""Speed of `navcmpo eval` and the latency ratio of `navcmpo profile` (issue 6). Prints figures only.

    python benchmarks/bench_eval.py [--preset default] [--episodes 4] [--repeats 20] [--policy expert]

1. episodes per minute of the benchmark (all four families, `--episodes` per
   family) with 1 worker and with 2 workers, one after the other in this
   process, and the speed-up; the two runs must give the same records.
2. latency of one planning step of navcmp (its MeanFlow steps on the preset + CGTR) against
   navdp (its DDPM steps), random weights on the preset, all candidates in one
   batch, the two taking turns: median / p10 / p90, the breakdown and the ratio
   (the paper: 60 / 85 ms = 0.71).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def episodes_per_minute(preset: str, policy: str, episodes: int, workers: int):
    from navcmpo.config import load_config
    from navcmpo.eval.benchmark import run_benchmark

    cfg = load_config(preset)
    t0 = time.perf_counter()
    result = run_benchmark(cfg, policy, families=["all"], episodes=episodes, workers=workers)
    secs = time.perf_counter() - t0
    return result.records, secs


def same_records(a: list[dict], b: list[dict]) -> bool:
    return all(x["termination"] == y["termination"] and np.array_equal(x["path"], y["path"]) for x, y in zip(a, b))


def latency(preset: str, repeats: int, threads: int) -> dict:
    import torch

    from navcmpo.config import load_config
    from navcmpo.eval.profile import build_entries, profile_policies

    torch.set_num_threads(threads)
    cfg = load_config(preset)
    entries = build_entries(cfg, [], ["navcmp", "navdp"], {})
    doc, _ = profile_policies(entries, repeats=repeats, warmup=cfg.profile.warmup, device="cpu")
    return doc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--episodes", type=int, default=4, help="episodes per family")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--policy", default="expert")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads for the latency part (1 is steadier on a shared machine)")
    args = ap.parse_args()
    r1, s1 = episodes_per_minute(args.preset, args.policy, args.episodes, 1)
    print(f"eval   workers=1: {len(r1)} episodes in {s1:.1f} s = {60 * len(r1) / s1:.0f} episodes/min "
          f"({args.policy}, {args.preset} preset, {sum(r['steps'] for r in r1)} planning steps)")
    r2, s2 = episodes_per_minute(args.preset, args.policy, args.episodes, 2)
    print(f"eval   workers=2: {len(r2)} episodes in {s2:.1f} s = {60 * len(r2) / s2:.0f} episodes/min; "
          f"speed-up {s1 / s2:.2f}x; same records as 1 worker: {same_records(r1, r2)}")
    doc = latency(args.preset, args.repeats, args.threads)
    print(f"profile on {doc['device']} ({doc['threads']} threads), {doc['repeats']} repeats after {doc['warmup']} warm-up:")
    for p in doc["policies"]:
        b = p["breakdown_ms"]
        print(f"  {p['method']:7s} steps {p['steps']:2d} K {p['candidates']} CGTR {'on ' if p['cgtr'] else 'off'} "
              f"median {p['median_ms']:.1f} ms (p10 {p['p10_ms']:.1f}, p90 {p['p90_ms']:.1f}); encode {b['encode']:.1f}, "
              f"generate {b['generate']:.1f} ({b['generate_per_step']:.2f}/step), cgtr {b['cgtr']:.1f}, rank {b['rank']:.1f}")
    navcmp, navdp = doc["policies"]
    print(f"ratio navcmp / navdp = {navcmp['median_ms'] / navdp['median_ms']:.2f} (paper 0.71; target <= 0.55)")


if __name__ == "__main__":
    main()
