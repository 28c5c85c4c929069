"""The floor of one planning step (issue 11): encoder once + T decoder passes + CGTR's critic forward/backward +
the ranking critic, measured part by part beside the full `plan` of navcmp and navdp. Prints figures only.

    python benchmarks/bench_latency_floor.py [--preset default] [--repeats 30] [--threads 1]

Random weights on the preset (latency does not depend on them), K = plan.candidates, all parts and both plans
timed in turn in every round so that machine load spreads over all of them; medians. The floor ratio
(e + T s + g + c) / (e + T' s + c), with each method's steps T (navcmp) and T' (navdp) on the preset, bounds
navcmp / navdp from below for any implementation in which a decoder pass costs the same for both methods.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import torch

    from navcmpo.config import load_config
    from navcmpo.eval.profile import RANDOM_STATS, synthetic_observation
    from navcmpo.methods import resolve_plan
    from navcmpo.models.policy import build_policy

    torch.set_num_threads(args.threads)
    cfg = load_config(args.preset)
    K = cfg.plan.candidates
    cfgs = {m: cfg.model_copy(update={"generator": cfg.generator.model_copy(update={"method": m})})
            for m in ("navcmp", "navdp")}
    pols = {m: build_policy(c, RANDOM_STATS).eval() for m, c in cfgs.items()}
    steps = {m: resolve_plan(c)["steps"] for m, c in cfgs.items()}
    obs = synthetic_observation(cfg)
    p = pols["navcmp"]
    with torch.no_grad():
        cond = p.encode_obs(obs)
        shared = p.decoder.share(cond, K)
    z = torch.randn(K, cfg.labels.waypoints, p.generator.channels)
    times = torch.tensor([[0.6, 0.2]]).repeat(K, 1)
    mem = p.critic_memory(p.critic_share(cond, K, shared))
    parts = {
        "encode": lambda: p.encode_obs(obs),
        "decoder pass": lambda: p.decoder.velocity(z, times, shared),
        "critic fwd": lambda: p.critic(z, mem),
        "critic fwd+bwd": lambda: p.cgtr(z, mem, cfg.plan.eta, cfg.plan.delta),
        "plan navcmp": lambda: pols["navcmp"].plan(obs),
        "plan navdp": lambda: pols["navdp"].plan(obs),
    }
    times_ms = {k: [] for k in parts}
    with torch.no_grad():
        for r in range(args.repeats + 3):
            for key, fn in parts.items():
                t0 = time.perf_counter()
                fn()
                if r >= 3:
                    times_ms[key].append(1e3 * (time.perf_counter() - t0))
    med = {k: float(np.median(v)) for k, v in times_ms.items()}
    print(f"{args.preset} preset, K={K}, {args.threads} thread(s), {args.repeats} rounds; medians in ms:")
    print("  " + ", ".join(f"{k} {v:.2f}" for k, v in med.items()))
    e, s, c, g = med["encode"], med["decoder pass"], med["critic fwd"], med["critic fwd+bwd"]
    t, t_dp = steps["navcmp"], steps["navdp"]
    floor_cmp, floor_dp = e + t * s + g + c, e + t_dp * s + c
    print(f"  floor navcmp = encode + {t} passes + critic fwd/bwd + ranking critic = {floor_cmp:.1f}; "
          f"floor navdp = encode + {t_dp} passes + ranking critic = {floor_dp:.1f}; floor ratio {floor_cmp / floor_dp:.2f}")
    print(f"  measured plans: navcmp {med['plan navcmp']:.1f}, navdp {med['plan navdp']:.1f}, "
          f"ratio {med['plan navcmp'] / med['plan navdp']:.2f} (target <= 0.55)")


if __name__ == "__main__":
    main()
