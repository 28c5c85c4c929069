"""Speed of Stage 2 (issue 10). Prints figures only.

    python benchmarks/bench_stage2.py [--preset default] [--envs 2] [--steps 32] [--iters 3]

1. environment steps per second of rollout collection (`train.rollout.collect`,
   the policy called once per step on the batch) with the same `--envs`
   environments in 1 process (SyncVectorEnv) and in one process each
   (AsyncVectorEnv), and the ratio;
2. the time shares of one PPO iteration: rollout, log-prob (and value)
   recomputation, update, from `--iters` iterations of `train_stage2` on a
   random-weight navcmp checkpoint of the preset (the first iteration, which
   pays for warm-up, is left out), with the Stage 1 encoders frozen
   (`stage2.train_encoder=false`) and fine-tuned, one after the other.
The weights are random: speed does not depend on them.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

STATS = {"delta_mean": [0.1, 0.0, 0.0], "delta_std": [0.05, 0.05, 0.1]}


def random_checkpoint(preset: str, out: Path) -> Path:
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy

    torch.manual_seed(0)
    cfg = load_config(preset)
    return save_checkpoint(out, build_policy(cfg, STATS).eval(), cfg, STATS)


def rollout_rate(preset: str, envs: int, steps: int, asynchronous: bool) -> float:
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.policy import build_policy
    from navcmpo.train.envs import make_vector_env, training_scenes
    from navcmpo.train.ppo import ChainActor, ReturnScaler
    from navcmpo.train.rollout import collect

    cfg = load_config(preset)
    torch.manual_seed(0)
    policy = build_policy(cfg, STATS).eval()
    actor = ChainActor(policy, policy, cfg.stage2)
    s2 = cfg.stage2
    venv = make_vector_env(cfg, s2.robot, training_scenes(s2.families, 0, 1), envs, asynchronous, s2.critic_aug)
    try:
        collect(venv, actor, 2, list(range(envs)), ReturnScaler(envs, s2.gamma))  # start-up, scene caches
        t0 = time.perf_counter()
        collect(venv, actor, steps, list(range(envs)), ReturnScaler(envs, s2.gamma), torch.Generator().manual_seed(0))
        return envs * steps / (time.perf_counter() - t0)
    finally:
        venv.close()


def iteration_shares(preset: str, iters: int, envs: int, steps: int, train_encoder: bool) -> dict:
    from navcmpo.config import load_config
    from navcmpo.train.stage2 import train_stage2

    with tempfile.TemporaryDirectory() as tmp:
        init = random_checkpoint(preset, Path(tmp) / "init")
        cfg = load_config(preset, overrides=[f"stage2.iters={iters}", f"stage2.envs={envs}",
                                             f"stage2.steps_per_env={steps}", "stage2.value_warmup_iters=0",
                                             f"stage2.train_encoder={str(train_encoder).lower()}"])
        out = train_stage2(cfg, init, Path(tmp) / "s2", progress=False)
        rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()][1:]
    return {k: sum(r[k] for r in rows) / len(rows) for k in ("rollout_s", "logprob_s", "update_s", "steps_per_s")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--envs", type=int, default=2)
    ap.add_argument("--steps", type=int, default=32, help="planning steps per env")
    ap.add_argument("--iters", type=int, default=3)
    args = ap.parse_args()
    one = rollout_rate(args.preset, args.envs, args.steps, asynchronous=False)
    many = rollout_rate(args.preset, args.envs, args.steps, asynchronous=True)
    print(f"rollout {args.envs} envs in 1 process: {one:.1f} env steps/s; in {args.envs} processes: {many:.1f} "
          f"env steps/s ({many / one:.2f}x)")
    for train_encoder in (False, True):
        t = iteration_shares(args.preset, args.iters, args.envs, args.steps, train_encoder)
        total = t["rollout_s"] + t["logprob_s"] + t["update_s"]
        print(f"iteration, encoders {'fine-tuned' if train_encoder else 'frozen'} ({args.envs} envs x {args.steps} "
              f"steps, mean of {args.iters - 1}): {total:.2f} s = rollout {t['rollout_s']:.2f} s "
              f"({100 * t['rollout_s'] / total:.0f}%) + log-prob/value recomputation {t['logprob_s']:.2f} s "
              f"({100 * t['logprob_s'] / total:.0f}%) + update {t['update_s']:.2f} s ({100 * t['update_s'] / total:.0f}%)")


if __name__ == "__main__":
    main()
