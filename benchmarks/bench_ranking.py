"""How much closed-loop success the critic's ranking leaves on the table (issue 9). Prints figures only.

    python benchmarks/bench_ranking.py CKPT [--episodes 10] [--seed 0] [--rank critic,true,geodesic] [--workers 2]

Runs the benchmark's episodes (cfg.eval's families and scenes, `--episodes` per
family, the same per-step noise seeds as `navcmpo eval`) with the checkpoint's
own candidates, and picks the executed one three ways:
- `critic`: the learned critic, as `navcmpo eval` does (hold_turn included);
- `true`: the score the critic is trained to predict (paper eq. critic, the
  labels' lambda_c and lambda_g), computed on the simulator's privileged
  geometry: unsafe waypoints from the ESDF, goal progress in straight-line
  distance;
- `geodesic`: the same score with the goal progress measured along the
  geodesic field the expert plans on (a stronger privileged target).
The last two are oracles (they read the map): they bound what a better critic
could give from the same candidates, and the gap between them is what the
score definition itself costs. Differences are paired on the same episodes.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp

import numpy as np

RANKS = ("critic", "true", "geodesic")
_WORKER: dict = {}


def _true_scores(env, cands: np.ndarray, geodesic: bool) -> np.ndarray:
    """(K,) the critic target of (K, W, 3) robot-frame candidates on the env's geometry."""
    from navcmpo.frames import poses_to_world

    lc = env.cfg.labels
    world = poses_to_world(cands.astype(np.float64), env.pose)[..., :2]
    unsafe = (env.geometry.esdf_at(world) < env.robot.radius + lc.safety_margin).mean(-1)
    if geodesic:
        start = env._geodesic_to_goal(env.pose)
        gain = np.array([start - env._geodesic_to_goal(np.array([*w[-1], 0.0])) for w in world])
    else:
        gain = np.linalg.norm(env.goal - env.pose[:2]) - np.linalg.norm(env.goal - world[:, -1], axis=-1)
    return -lc.lambda_c * unsafe + lc.lambda_g * gain


def _agent(policy, rank: str):
    from navcmpo.eval.agents import PolicyAgent, step_seed
    from navcmpo.sim.control import turn_side

    class RankedAgent(PolicyAgent):
        """The checkpoint's candidates, executed by another ranking than its critic's."""

        def _plan(self, obs, env):
            import torch

            batch = {"rgb": obs["rgb"][None], "depth": obs["depth"][None],
                     "goal": np.asarray(obs["goal"], np.float32)[None]}
            seed = step_seed(self.seed, self.step)
            self.step += 1
            with torch.no_grad():
                result = self.policy.plan(batch, seed=seed, last_turn=[self.turn])
            cands = np.asarray(result.candidates)[0]
            traj = cands[int(np.argmax(_true_scores(env, cands, rank == "geodesic")))]
            self.turn = int(turn_side(traj))
            return traj

    return PolicyAgent(policy) if rank == "critic" else RankedAgent(policy)


def _init(ckpt: str, rank: str) -> None:
    import torch

    from navcmpo.models.checkpoint import load_policy

    torch.set_num_threads(1)
    policy, cfg = load_policy(ckpt)
    _WORKER.update(agent=_agent(policy, rank), cfg=cfg)


def _run(spec) -> tuple[int, str]:
    from navcmpo.eval.benchmark import _max_steps, run_episode
    from navcmpo.sim.env import NavEnv

    cfg = _WORKER["cfg"]
    env = NavEnv(cfg, robot=cfg.eval.robot, family=spec.family, scene_seed=spec.scene)
    try:
        record = run_episode(env, _WORKER["agent"], spec, _max_steps(cfg))
    finally:
        env.close()
    return spec.index, record["termination"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per family")
    ap.add_argument("--seed", type=int, default=0, help="benchmark episode set (eval.seed)")
    ap.add_argument("--rank", default=",".join(RANKS), help=f"comma-separated, among {', '.join(RANKS)}")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from navcmpo.eval.benchmark import env_config
    from navcmpo.eval.episodes import benchmark_episodes
    from navcmpo.eval.metrics import wilson_interval
    from navcmpo.models.checkpoint import load_policy

    ranks = [r.strip() for r in args.rank.split(",") if r.strip()]
    bad = [r for r in ranks if r not in RANKS]
    if bad or not ranks:
        raise SystemExit(f"--rank {args.rank}: choose among {', '.join(RANKS)}")
    _, cfg = load_policy(args.checkpoint)
    cfg = env_config(cfg, cfg)
    specs = benchmark_episodes(cfg, list(cfg.eval.families), args.seed, args.episodes, cfg.eval.robot)
    outcomes = {}
    for rank in ranks:
        with mp.get_context("spawn").Pool(args.workers, initializer=_init, initargs=(args.checkpoint, rank)) as pool:
            outcomes[rank] = dict(pool.map(_run, specs, chunksize=1))
    n = len(specs)
    print(f"{args.checkpoint}: {n} episodes (seed {args.seed}), the checkpoint's candidates ranked three ways")
    print(f"{'ranking':<10} {'SR %':>6} {'95% CI':>13} {'stuck':>6}  paired against critic")
    for rank in ranks:
        ok = np.array([outcomes[rank][s.index] == "success" for s in specs])
        lo, hi = wilson_interval(int(ok.sum()), n)
        stuck = sum(outcomes[rank][s.index] == "stuck" for s in specs)
        paired = ""
        if rank != "critic" and "critic" in outcomes:
            base = np.array([outcomes["critic"][s.index] == "success" for s in specs])
            paired = f"only {rank} {int((ok & ~base).sum())}, only critic {int((base & ~ok).sum())}"
        print(f"{rank:<10} {100 * ok.mean():6.1f} {100 * lo:6.1f}-{100 * hi:5.1f} {stuck:>6}  {paired}")


if __name__ == "__main__":
    main()
