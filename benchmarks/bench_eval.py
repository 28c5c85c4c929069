"""Speed of `navcmpo eval` and the latency ratio of `navcmpo profile` (issue 6). Prints figures only.

    python benchmarks/bench_eval.py [--preset default] [--episodes 4] [--repeats 20] [--policy expert]
    python benchmarks/bench_eval.py --ray-only [--episodes 2]      (needs the ray extra)

1. episodes per minute of the benchmark (all four families, `--episodes` per
   family) with 1 worker and with 2 workers, one after the other in this
   process, and the speed-up; the two runs must give the same records.
2. latency of one planning step of navcmp (its MeanFlow steps on the preset + CGTR) against
   navdp (its DDPM steps), random weights on the preset, all candidates in one
   batch, the two taking turns: median / p10 / p90, the breakdown and the ratio
   (the paper: 60 / 85 ms = 0.71).
3. the Ray backend beside the process pool (`--ray`, `--ray-only`): episodes per minute of section 1's
   benchmark with 1 and 2 workers on each backend (the fastest of `--ray-repeats` runs, the backends
   taking turns), the same records, Ray's overhead at equal workers (a
   local Ray of 2 CPUs, started and warmed once, its start-up printed apart), and a simulated scale-out:
   chunks whose tasks hand back records without simulating give the episodes/s one driver takes in; with
   the per-episode time of one worker, how many workers saturate it.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def episodes_per_minute(preset: str, policy: str, episodes: int, workers: int, backend: str = "local"):
    from navcmpo.config import load_config
    from navcmpo.eval.benchmark import run_benchmark

    cfg = load_config(preset, values={"cluster": {"backend": backend}})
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


def _replay_chunk(chunk) -> list[dict]:
    """A chunk's records without simulating it: the driver's and Ray's side of an eval alone."""
    from navcmpo.eval.benchmark import _record

    return [_record(spec, {}, 100, [1.0] * 100, np.zeros((100, 3)), "timeout", "") for spec in chunk]


def ray_runs(preset: str, policy: str, episodes: int, repeats: int) -> None:
    """Section 3 of the module doc."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ray_common import overhead_line, scale_out_line, start_ray

    from navcmpo.config import load_config
    from navcmpo.eval.benchmark import _chunks, map_chunks
    from navcmpo.eval.episodes import benchmark_episodes

    print(f"local Ray started and its 2 workers warmed in {start_ray(['navcmpo.eval.benchmark', 'navcmpo.sim.env']):.1f} s "
          "(once per command)")
    rates, secs, records = {}, {}, {}
    for _ in range(repeats):  # the backends take turns, so a change in the machine's load hits both; best kept
        for workers in (1, 2):
            for backend in ("local", "ray"):
                r, s = episodes_per_minute(preset, policy, episodes, workers, backend)
                if s < secs.get((backend, workers), float("inf")):
                    rates[backend, workers], secs[backend, workers], records[backend, workers] = 60 * len(r) / s, s, r
                print(f"  {backend:5s} workers={workers}: {len(r)} episodes in {s:.1f} s = "
                      f"{60 * len(r) / s:.0f} episodes/min (load average {os.getloadavg()[0]:.2f})")
    print(f"  same records on Ray as with 1 local worker: {same_records(records['local', 1], records['ray', 2])}")
    print(f"  best of {repeats}: " + ", ".join(f"{b} {w}: {rates[b, w]:.0f}" for b, w in rates) + " episodes/min")
    print("  " + overhead_line("episodes/min", {w: rates["local", w] for w in (1, 2)},
                               {w: rates["ray", w] for w in (1, 2)}))
    cfg = load_config(preset)
    specs = benchmark_episodes(cfg, list(cfg.eval.families), 0, 50, "dingo")  # 200 episodes, a chunk a scene
    done = []
    t0 = time.perf_counter()
    map_chunks(_replay_chunk, _chunks(specs, 2), 2, (cfg, "dingo", "expert", {}, 1), done.append,
               cluster=cfg.cluster.model_copy(update={"backend": "ray"}))
    rate = len(done) / (time.perf_counter() - t0)
    print(f"  driver on Ray: {rate:.0f} replayed episode records/s")
    n = len(records["ray", 1])
    print("  " + scale_out_line("episode", secs["ray", 1] / n, rate))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--episodes", type=int, default=4, help="episodes per family")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--policy", default="expert")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads for the latency part (1 is steadier on a shared machine)")
    ap.add_argument("--ray", action="store_true", help="with section 3 (the Ray backend; needs the ray extra)")
    ap.add_argument("--ray-only", action="store_true", help="only section 3")
    ap.add_argument("--ray-repeats", type=int, default=2, help="section 3: runs of each eval, the fastest kept")
    args = ap.parse_args()
    if args.ray_only:
        ray_runs(args.preset, args.policy, args.episodes, args.ray_repeats)
        return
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
    if args.ray:
        ray_runs(args.preset, args.policy, args.episodes, args.ray_repeats)


if __name__ == "__main__":
    main()
