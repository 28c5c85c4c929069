"""How much closed-loop success the critic's ranking leaves on the table (issue 9). Prints figures only.

    python benchmarks/bench_ranking.py CKPT [--episodes 10] [--seed 0] [--rank critic,true,geodesic] [--workers 2]

Runs the benchmark's episodes (the checkpoint's own config: its eval families,
scenes and robot, as `navcmpo eval` of a quickstart checkpoint with the same
preset; `--episodes` per family, the same per-step noise seeds) with the
checkpoint's own candidates, and picks the executed one three ways:
- `critic`: the learned critic, as `navcmpo eval` does;
- `true`: the score the critic is trained to predict (paper eq. critic, the
  labels' function and settings: unsafe waypoints against the scene's
  obstacle points, straight-line goal progress from the first waypoint to
  the last), computed in the simulator's scene;
- `geodesic`: the same score with the goal progress measured along the
  geodesic field the expert plans on (a stronger privileged target).
All three keep the plan's turn hold and guard (plan.hold_turn, plan.guard).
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
    """(K,) the critic's training target of (K, W, 3) robot-frame candidates in the env's scene: the labels'
    function on the scene's obstacle points (as Stage 2's critic update scores, train/envs.py), or the same
    with geodesic goal progress from the first waypoint to the last."""
    from navcmpo.data.labels import critic_scores, obstacle_tree, unsafe_fraction
    from navcmpo.frames import poses_to_world

    lc = env.cfg.labels
    if _WORKER.get("geometry") is not env.geometry:
        _WORKER.update(geometry=env.geometry, tree=obstacle_tree(env.geometry.points))
    tree, d_safe = _WORKER["tree"], (lc.robot_radius or env.robot.radius) + lc.safety_margin
    world = poses_to_world(cands.astype(np.float64), env.pose)
    if not geodesic:
        return critic_scores(world, tree, env.goal, d_safe, lc.lambda_c, lc.lambda_g)
    geo = [[env._geodesic_to_goal(np.array([*w[i, :2], 0.0])) for i in (0, -1)] for w in world]
    gain = np.array([a - b for a, b in geo])
    return -lc.lambda_c * unsafe_fraction(world, tree, d_safe) + lc.lambda_g * gain


def _agent(policy, rank: str):
    from navcmpo.eval.agents import PolicyAgent
    from navcmpo.methods import resolve_plan
    from navcmpo.models.policy import guard_mask, rank as ranking

    class RankedAgent(PolicyAgent):
        """The checkpoint's candidates, executed by another ranking than its critic's."""

        def _plan(self, obs, env):
            self._obs = obs  # the grid the guard reads (this benchmark plans on the simulator's poses)
            return super()._plan(obs, env)

        def _pick(self, result, env):
            cands = np.asarray(result.candidates)[0]
            scores = _true_scores(env, cands, rank == "geodesic")
            plan = resolve_plan(self.policy.cfg, **self.plan)  # the critic's pick's turn hysteresis and guard
            hold = [self.turn] if plan["hold_turn"] else None
            blocked = guard_mask(self.policy.cfg, {k: v[None] for k, v in self._obs.items()}, cands[None],
                                 env.robot.radius, plan["guard_margin"]) if plan["guard"] else None
            return cands[int(ranking(cands[None], scores[None], hold, blocked)[0])]

    return PolicyAgent(policy) if rank == "critic" else RankedAgent(policy)


def _init(ckpt: str, rank: str) -> None:
    import torch

    from navcmpo.models.checkpoint import load_policy

    torch.set_num_threads(1)
    policy, cfg = load_policy(ckpt)
    _WORKER.update(agent=_agent(policy, rank), cfg=cfg)


def _run(spec) -> tuple[int, str]:
    from navcmpo.eval.benchmark import EpisodeError, _max_steps, run_episode
    from navcmpo.sim.env import NavEnv

    cfg = _WORKER["cfg"]
    if _WORKER.get("env") is None:  # one env per worker, as navcmpo eval's: each episode loads its scene
        _WORKER["env"] = NavEnv(cfg, robot=cfg.eval.robot, family=spec.family, scene_seed=spec.scene)
    try:
        return spec.index, run_episode(_WORKER["env"], _WORKER["agent"], spec, _max_steps(cfg))["termination"]
    except EpisodeError:  # an episode that raises is a result, as in navcmpo eval; the next one gets a fresh env
        _WORKER.pop("env").close()
        return spec.index, "error"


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

    from navcmpo.errors import NavcmpoError

    ranks = list(dict.fromkeys(r.strip() for r in args.rank.split(",") if r.strip()))
    if not ranks or any(r not in RANKS for r in ranks):
        raise SystemExit(f"--rank {args.rank}: choose among {', '.join(RANKS)}")
    if args.episodes < 1 or args.workers < 1:
        raise SystemExit("--episodes and --workers must be at least 1")
    try:
        _, cfg = load_policy(args.checkpoint)
    except NavcmpoError as exc:
        raise SystemExit(str(exc)) from None
    cfg = env_config(cfg, cfg)
    specs = benchmark_episodes(cfg, list(cfg.eval.families), args.seed, args.episodes, cfg.eval.robot)
    outcomes = {}
    for rank in ranks:
        with mp.get_context("spawn").Pool(args.workers, initializer=_init, initargs=(args.checkpoint, rank)) as pool:
            outcomes[rank] = dict(pool.map(_run, specs, chunksize=1))
    n = len(specs)
    print(f"{args.checkpoint}: {n} episodes (seed {args.seed}), the checkpoint's candidates ranked by {', '.join(ranks)}")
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
