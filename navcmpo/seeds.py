"""A Stage 2 recipe on several training seeds, each paired with its Stage 1 init on the same episodes.

    run_seeds(cfg, init, out, seeds, log=print) -> summary   (OUT/seeds.json, navcmpo.seeds v1)
    seeds_table(summary) -> str

One claim about a training recipe needs several training seeds (closed-loop success is chaotic, and one
run of PPO is an anecdote). For the recipe in `cfg.stage2` this trains `init` once per seed
(`--set seed=S`: the rollouts, episodes and updates; the validation episodes stay the run's fixed set),
evaluates each run's delivered checkpoint (OUT/best where it validated, else the last) on the benchmark's
episodes on cfg.stage2.robot, and pairs every one with the evaluation of `init` itself on the same
episodes: Stage 1 is the exact control (a zero-learning-rate run plans exactly as it,
tests/train/test_stage2_train.py). Per seed: SR, the paired difference and its 95% interval; over seeds:
the mean difference with Student's t-interval (n - 1 degrees of freedom).

Layout of OUT (every finished step kept, so a rerun continues where it stopped):
  eval_init.h5/.json        `init` on the benchmark, on cfg.stage2.robot
  seed<S>/                  the Stage 2 run of seed S (navcmpo checkpoint, metrics.jsonl, best/)
  eval_seed<S>.h5/.json     its delivered checkpoint on the same episodes
  seeds.json                the summary
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from navcmpo.errors import NavcmpoError

KIND = "navcmpo.seeds"


def t_interval(values: list[float], level: float = 0.95) -> tuple[float, float, float]:
    """(mean, lo, hi): Student's t-interval of the mean of `values` (None bounds for fewer than two)."""
    from navcmpo.eval.metrics import mean_interval

    mean, lo, hi = mean_interval(values, level)
    return (mean, None, None) if len(values) < 2 else (mean, lo, hi)


def run_seeds(cfg, init, out, seeds: list[int], *, log: Callable[[str], None] | None = print,
              progress=None) -> dict:
    """Stage 2 of `init` with cfg.stage2 on each of `seeds`, each evaluated and paired with `init`; the summary
    (also written to OUT/seeds.json)."""
    from navcmpo.artifacts import read_json, stamp, write_json
    from navcmpo.eval.metrics import paired_difference
    from navcmpo.eval.results import read_results
    from navcmpo.quickstart import adapt_eval_config, elapsed_log, evaluate_step, stage2_policy, stage2_step

    if not seeds or len(set(seeds)) != len(seeds):
        raise NavcmpoError(f"--seeds {seeds}: give distinct training seeds, e.g. --seeds 0,1,2")
    init, out = Path(init), Path(out)
    if not init.is_dir():
        raise NavcmpoError(f"--init {init}: no such checkpoint directory; give a Stage 1 checkpoint")
    out.mkdir(parents=True, exist_ok=True)
    log = elapsed_log(log, time.perf_counter())
    robot = cfg.stage2.robot
    ecfg = adapt_eval_config(cfg)
    evaluate_step(ecfg, str(init), "init", out, log, progress)
    control, _ = read_results(out / "eval_init.h5")
    earlier = {}  # the minutes of runs an earlier call trained (a kept run takes none now)
    if (out / "seeds.json").is_file():
        earlier = {r["seed"]: r["train_minutes"] for r in read_json(out / "seeds.json", KIND)["seeds"]}
    rows = []
    for seed in seeds:
        scfg = cfg.model_copy(update={"seed": int(seed)})
        ckpt = out / f"seed{seed}"
        t0 = time.perf_counter()
        kept = stage2_step(scfg, init, ckpt, log)
        minutes = earlier.get(seed) if kept else round((time.perf_counter() - t0) / 60, 2)
        policy = stage2_policy(ckpt)
        evaluate_step(adapt_eval_config(scfg), policy, f"seed{seed}", out, log, progress)
        records, _ = read_results(out / f"eval_seed{seed}.h5")
        d = paired_difference(records, control)
        rows.append({"seed": int(seed), "policy": policy, "sr": d["sr_a"], "diff": d["diff"], "lo": d["lo"],
                     "hi": d["hi"], "only_stage2": d["only_a"], "only_stage1": d["only_b"],
                     "train_minutes": minutes})
        if log is not None:
            log(f"[seeds] seed {seed}: SR {100 * d['sr_a']:.1f}%, {100 * d['diff']:+.1f} points "
                f"[{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}] against init")
    mean, lo, hi = t_interval([r["diff"] for r in rows])
    doc = {**stamp(KIND), "config": cfg.to_dict(), "robot": robot, "init": str(init),
           "init_sr": float(sum(bool(r["success"]) for r in control) / len(control)), "episodes": len(control),
           "seeds": rows, "mean_diff": mean, "mean_lo": lo, "mean_hi": hi}
    write_json(out / "seeds.json", doc, overwrite=True)
    return doc


def points(x: float | None) -> str:
    """A difference of rates in signed percentage points ("-" for a missing interval bound)."""
    return "-" if x is None else f"{100 * x:+.1f}"


def seeds_table(summary: dict) -> str:
    """The per-seed rows and the mean over seeds, as a plain-text table."""
    lines = [f"{summary['robot']}, {summary['episodes']} episodes; init {summary['init']}: "
             f"SR {100 * summary['init_sr']:.1f}%",
             "seed  SR %   vs init  95% interval     only Stage 2 / only init  train min"]
    for r in summary["seeds"]:
        minutes = "-" if r["train_minutes"] is None else f"{r['train_minutes']:.1f}"
        lines.append(f"{r['seed']:<5} {100 * r['sr']:5.1f}  {points(r['diff']):>7}  [{points(r['lo'])}, {points(r['hi'])}]"
                     f"   {r['only_stage2']:>4} / {r['only_stage1']:<4}                {minutes}")
    lines.append(f"mean over {len(summary['seeds'])} seeds: {points(summary['mean_diff'])} points, 95% t-interval "
                 f"[{points(summary['mean_lo'])}, {points(summary['mean_hi'])}]")
    return "\n".join(lines)
