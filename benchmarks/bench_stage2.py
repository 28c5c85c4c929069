"""Speed of Stage 2. Prints figures only.

    python benchmarks/bench_stage2.py [--preset default] [--envs 2] [--steps 32] [--iters 3]
    python benchmarks/bench_stage2.py --set stage2.critic_candidates=4 [--set ...]
    python benchmarks/bench_stage2.py --spread CHECKPOINT [--sigma 0.1,0.2,0.3] [--robot go2]

--spread: what exploration sigma does to the executed path. On 32 start states
of the robot's training scenes, the checkpoint's plan is sampled with the
same initial noise once deterministically and 8 times with sigma on the chain's
stochastic steps; it prints the RMS displacement (cm) of the waypoint at the
end of the executed prefix (ChainActor.waypoints) and of the last waypoint.

1. environment steps per second of rollout collection (`train.rollout.Collector`,
   the planner called once per step on the batch) with the same `--envs`
   environments in 1 process (SyncVectorEnv) and in one process each
   (AsyncVectorEnv), and the ratio;
2. the time shares of one PPO iteration: rollout, log-prob (and value)
   recomputation, PPO update, critic update, and environment steps per minute, from `--iters` iterations of `train_stage2` on a
   random-weight navcmp checkpoint of the preset (the first iteration, which
   pays for warm-up, is left out), with the Stage 1 encoders frozen
   (`stage2.train_encoder=false`) and fine-tuned, one after the other.
The weights are random: speed does not depend on them.
--set KEY=VALUE (repeatable): instead of 1 and 2, the iteration with the preset's
Stage 2 and with the overrides, side by side in one run, and the ratio.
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
    from navcmpo.train.rollout import Collector

    cfg = load_config(preset)
    torch.manual_seed(0)
    policy = build_policy(cfg, STATS).eval()
    actor = ChainActor(policy, policy, cfg.stage2)
    s2 = cfg.stage2
    venv = make_vector_env(cfg, s2.robot, training_scenes(s2.families, 0, 1), envs, asynchronous, actor.candidates)
    try:
        col = Collector(venv, actor, ReturnScaler(envs, s2.gamma))
        col.reset(list(range(envs)))
        col.collect(2)  # start-up, scene caches
        t0 = time.perf_counter()
        col.collect(steps, torch.Generator().manual_seed(0))
        return envs * steps / (time.perf_counter() - t0)
    finally:
        venv.close()


def iteration_shares(preset: str, iters: int, envs: int, steps: int, train_encoder: bool | None,
                     overrides: tuple = ()) -> dict:
    from navcmpo.config import load_config
    from navcmpo.train.stage2 import train_stage2

    with tempfile.TemporaryDirectory() as tmp:
        init = random_checkpoint(preset, Path(tmp) / "init")
        cfg = load_config(preset, overrides=[f"stage2.iters={iters}", f"stage2.envs={envs}",
                                             f"stage2.steps_per_env={steps}", "stage2.value_warmup_iters=0",
                                             "stage2.value_warmup_ev=null", "stage2.val_every=null",
                                             *([] if train_encoder is None else [f"stage2.train_encoder={str(train_encoder).lower()}"]),
                                             *overrides])
        out = train_stage2(cfg, init, Path(tmp) / "s2", progress=False)
        rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()][1:]
    out = {k: sum(r.get(k, 0.0) for r in rows) / len(rows) for k in ("rollout_s", "logprob_s", "update_s", "critic_s",
                                                                      "steps_per_s")}
    out["steps_per_min"] = 60 * envs * steps / _total(out)
    return out


def _total(t: dict) -> float:
    return t["rollout_s"] + t["logprob_s"] + t["update_s"] + t["critic_s"]


def sigma_spread(checkpoint: str, sigmas: list[float], robot: str, states: int = 32, draws: int = 8) -> dict:
    """sigma -> (RMS cm at the executed prefix's last waypoint, RMS cm at the last waypoint)."""
    import numpy as np
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import load_policy
    from navcmpo.train.envs import TrainEnv, training_scenes
    from navcmpo.train.ppo import ChainActor

    policy, cfg = load_policy(checkpoint)
    s2 = load_config("default").stage2
    env = TrainEnv(cfg, robot, training_scenes(s2.families, 0, 2))
    obs = []
    try:
        for i in range(states):
            o, _ = env.reset(seed=i)
            obs.append(o)
    finally:
        env.close()
    batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    out = {}
    for sigma in sigmas:
        actor = ChainActor(policy, policy, s2.model_copy(update={"sigma": sigma, "candidates": 1}), robot)
        P = actor.waypoints
        with torch.no_grad():  # one initial noise; each draw's noise on the stochastic steps against none
            cond = policy.encode_obs(batch)
            z0 = torch.randn(states, policy.generator.waypoints, policy.generator.channels,
                             generator=torch.Generator().manual_seed(0))
            plain = policy.denormalize(policy.generator.sample(cond, actor.steps, noise=z0)).numpy()[..., :2]
            d = np.stack([policy.denormalize(policy.generator.sample(
                cond, actor.steps, noise=z0, generator=torch.Generator().manual_seed(k + 1), sigma=actor.sigma,
                stochastic=actor.k_ft)).numpy()[..., :2] - plain for k in range(draws)])
        rms = lambda w: float(100 * np.sqrt((d[:, :, w] ** 2).sum(-1).mean()))  # noqa: E731
        out[sigma] = (P, rms(P - 1), rms(-1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spread", metavar="CHECKPOINT", help="measure the executed path's spread under sigma instead")
    ap.add_argument("--sigma", default="0.05,0.1,0.2,0.3,0.5")
    ap.add_argument("--robot", default="go2")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--envs", type=int, default=2)
    ap.add_argument("--steps", type=int, default=32, help="planning steps per env")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="compare the preset's iteration with these overrides instead")
    args = ap.parse_args()
    if args.spread:
        for sigma, (P, near, far) in sigma_spread(args.spread, [float(x) for x in args.sigma.split(",")],
                                                   args.robot).items():
            print(f"sigma {sigma:g}: RMS displacement {near:.1f} cm at waypoint {P} (executed prefix), "
                  f"{far:.1f} cm at the last waypoint")
        return
    if args.set:
        rows = {"preset": iteration_shares(args.preset, args.iters, args.envs, args.steps, None),
                " ".join(args.set): iteration_shares(args.preset, args.iters, args.envs, args.steps, None, tuple(args.set))}
        for name, t in rows.items():
            print(f"{args.preset} {name} ({args.envs} envs x {args.steps} steps, mean of {args.iters - 1}): "
                  f"{_total(t):.2f} s = rollout {t['rollout_s']:.2f} + log-prob/value {t['logprob_s']:.2f} + PPO update "
                  f"{t['update_s']:.2f} + critic update {t['critic_s']:.2f} s: {t['steps_per_min']:.0f} env steps/min")
        base, new = rows.values()
        print(f"speed-up of the iteration: {_total(base) / _total(new):.2f}x (update {base['update_s'] / new['update_s']:.2f}x)")
        return
    one = rollout_rate(args.preset, args.envs, args.steps, asynchronous=False)
    many = rollout_rate(args.preset, args.envs, args.steps, asynchronous=True)
    print(f"rollout {args.envs} envs in 1 process: {one:.1f} env steps/s; in {args.envs} processes: {many:.1f} "
          f"env steps/s ({many / one:.2f}x)")
    for train_encoder in (False, True):
        t = iteration_shares(args.preset, args.iters, args.envs, args.steps, train_encoder)
        total = _total(t)
        print(f"iteration, encoders {'fine-tuned' if train_encoder else 'frozen'} ({args.envs} envs x {args.steps} "
              f"steps, mean of {args.iters - 1}): {total:.2f} s = rollout {t['rollout_s']:.2f} s "
              f"({100 * t['rollout_s'] / total:.0f}%) + log-prob/value recomputation {t['logprob_s']:.2f} s "
              f"({100 * t['logprob_s'] / total:.0f}%) + PPO update {t['update_s']:.2f} s ({100 * t['update_s'] / total:.0f}%)"
              f" + critic update {t['critic_s']:.2f} s ({100 * t['critic_s'] / total:.0f}%): {t['steps_per_min']:.0f} "
              "env steps/min")


if __name__ == "__main__":
    main()
