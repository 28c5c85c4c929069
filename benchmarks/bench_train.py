"""Stage-1 training speed (issue 5). Prints, writes nothing.

    nice python benchmarks/bench_train.py [--preset default] [--iters 10] [--threads 2] [--breakdown]
                                          [--encoders] [--data LABELLED.zarr --train-iters 150]

Times `train_step` (forward, loss, backward, clip, AdamW) on random batches of
the preset's shapes (tests/synthetic.py), so the figure is the model's
cost without the loader (bench_labels.py times the loader). Reports samples/s
per method and the MeanFlow / flow-matching step-time ratio, with the two
measured interleaved so load on the machine affects both alike. --encoders
also times the compact encoder variants with the navcmp loss and, with
--data, trains each briefly and compares held-out OPP / critic losses (the
terms that need spatial features).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root: tests/synthetic.py makes the batches


def _setup(preset: str, method: str, extra: list[str]):
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS, synthetic_batch
    from navcmpo.train.stage1 import make_optimizer

    torch.manual_seed(0)
    cfg = load_config(preset, overrides=[f"generator.method={method}", *extra])
    policy = build_policy(cfg, STATS)
    opt, sched = make_optimizer(policy, cfg)
    batch = synthetic_batch(cfg, cfg.stage1.batch_size)
    return cfg, policy, opt, sched, batch


def _time_step(run) -> tuple[float, float]:
    """(wall, process CPU) seconds of one training step."""
    from navcmpo.train.stage1 import train_step

    cfg, policy, opt, sched, batch = run
    t0, c0 = time.perf_counter(), time.process_time()
    train_step(policy, batch, opt, sched, cfg.stage1.grad_clip)
    return time.perf_counter() - t0, time.process_time() - c0


def _interleaved(runs: dict, iters: int) -> tuple[dict, dict]:
    """Median wall and CPU seconds per step of each run, the runs taking turns each iteration (1 warm-up).

    The CPU time (all threads of this process) is the steadier figure on a shared machine.
    """
    wall, cpu = {k: [] for k in runs}, {k: [] for k in runs}
    for i in range(iters + 1):
        for k, run in runs.items():
            w, c = _time_step(run)
            if i:
                wall[k].append(w)
                cpu[k].append(c)
    return ({k: statistics.median(v) for k, v in wall.items()}, {k: statistics.median(v) for k, v in cpu.items()})


def _short_training(data: str, preset: str, variant: str, iters: int) -> dict:
    """Train navcmp with one encoder variant on the train episodes, return mean loss terms on held-out ones."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.data.dataset import NavDataset, split_episodes
    from navcmpo.models.policy import build_policy
    from navcmpo.train.stage1 import make_optimizer, train_step

    cfg = load_config(preset, overrides=[f"model.compact_variant={variant}", f"stage1.iters={iters}", "stage1.warmup_iters=10"])
    train_eps, val_eps = split_episodes(data, 0.25, seed=0)
    train, val = NavDataset(data, cfg, train_eps), NavDataset(data, cfg, val_eps)
    torch.manual_seed(0)
    policy = build_policy(cfg, train.stats)
    opt, sched = make_optimizer(policy, cfg)
    g = torch.Generator().manual_seed(0)
    collate = torch.utils.data.default_collate
    t0 = time.perf_counter()
    for i in range(iters):
        train.reseed([0, i])
        idx = torch.randint(0, len(train), (cfg.stage1.batch_size,), generator=g).tolist()
        train_step(policy, collate(train.__getitems__(idx)), opt, sched, cfg.stage1.grad_clip)
    elapsed = time.perf_counter() - t0
    terms: dict = {}
    with torch.no_grad():
        for j in range(0, len(val), 64):
            val.reseed([1, j])
            _, t = policy.compute_loss(collate(val.__getitems__(list(range(j, min(j + 64, len(val)))))))
            for k, v in t.items():
                terms.setdefault(k, []).append(v)
    return {"s_per_iter": elapsed / iters, **{k: statistics.mean(v) for k, v in terms.items()}}


def _median_ms(fn, n: int) -> float:
    fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1000 * statistics.median(ts)


def _breakdown(preset: str, method: str, iters: int, data: str | None) -> dict:
    """ms of the parts of a training step (forward + backward each), and of loading one batch."""
    import torch

    cfg, policy, opt, sched, b = _setup(preset, method, [])
    with torch.no_grad():
        cond = policy.encode_obs(b)
    x0 = policy.normalize(b["traj"])

    def encode():
        c = policy.encode_obs(b)
        (c.memory.sum() + c.goal.sum()).backward()

    def generator():
        policy.generator.loss(x0, cond)[0].backward()

    def critic():
        policy.critic_loss(x0, b, cond).backward()

    out = {"encoders+fusion": _median_ms(encode, iters), "generator loss": _median_ms(generator, iters),
           "critic loss": _median_ms(critic, iters), "whole step": 1000 * _interleaved({0: (cfg, policy, opt, sched, b)}, iters)[0][0]}
    if data:
        from navcmpo.data.dataset import NavDataset

        ds = NavDataset(data, cfg)
        g = torch.Generator().manual_seed(0)
        out["load a batch"] = _median_ms(
            lambda: torch.utils.data.default_collate(ds.__getitems__(torch.randint(0, len(ds), (cfg.stage1.batch_size,), generator=g).tolist())), iters)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--encoders", action="store_true", help="also time the compact encoder variants")
    ap.add_argument("--data", help="with --encoders: a labelled store; train each variant briefly, report held-out losses")
    ap.add_argument("--train-iters", type=int, default=150)
    ap.add_argument("--breakdown", action="store_true", help="time the parts of a step for navcmp and flownav (+ loading with --data)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    methods = ["navcmp", "navdp", "flownav", "mp1"]
    runs = {m: _setup(args.preset, m, []) for m in methods}
    batch = runs["navcmp"][0].stage1.batch_size
    med, cpu = _interleaved(runs, args.iters)
    print(f"preset {args.preset}, batch {batch}, {args.threads} threads, median of {args.iters} steps")
    for m in methods:
        print(f"  {m:8s} {1000 * med[m]:7.1f} ms/step wall  {batch / med[m]:7.1f} samples/s  "
              f"({1000 * cpu[m]:7.1f} ms CPU/step)")
    print(f"  MeanFlow (navcmp) / flow matching (flownav) step time: {med['navcmp'] / med['flownav']:.2f} wall, "
          f"{cpu['navcmp'] / cpu['flownav']:.2f} CPU")
    if args.breakdown:
        for m in ("navcmp", "flownav"):
            parts = _breakdown(args.preset, m, args.iters, args.data)
            print(f"{m} step parts (ms, forward + backward): " + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()))
    if args.encoders:
        from navcmpo.models.encoders import COMPACT_VARIANTS

        enc = {v: _setup(args.preset, "navcmp", [f"model.compact_variant={v}"]) for v in COMPACT_VARIANTS}
        med, cpu = _interleaved(enc, args.iters)
        print("compact encoder variants (navcmp loss):")
        for v, run in enc.items():
            n = sum(p.numel() for p in run[1].obs_encoder.parameters())
            tokens = run[1].obs_encoder.rgb_pe.shape[0] + run[1].obs_encoder.depth_pe.shape[0]
            print(f"  {v:8s} {1000 * med[v]:7.1f} ms/step wall ({1000 * cpu[v]:7.1f} CPU)  {tokens:4d} tokens  "
                  f"{n / 1e3:6.1f}k encoder+fusion params")
        if args.data:
            print(f"held-out losses after {args.train_iters} iterations (navcmp, 3/4 of the episodes to train):")
            for v in COMPACT_VARIANTS:
                r = _short_training(args.data, args.preset, v, args.train_iters)
                shown = "  ".join(f"{k} {r[k]:.3f}" for k in ("opp", "critic", "aux", "gen_mse"))
                print(f"  {v:8s} {r['s_per_iter']:.2f} s/iter (with loading)  {shown}")


if __name__ == "__main__":
    main()
