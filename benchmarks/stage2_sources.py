"""Where a Stage 2 gain comes from: its generator, its critic, or CGTR. Prints figures only.

    python benchmarks/stage2_sources.py --stage1 runs/quickstart/ckpt_navcmp_r4 --stage2 runs/seeds/go2/seed0/best \
        --out runs/sources/seed0 [--robot go2] [--etas 0,0.4] [--preset default] [--set KEY=VALUE ...]

The 2 x 2 of {Stage 1, Stage 2} generator x {Stage 1, Stage 2} critic, each planned with every CGTR step eta of
--etas, evaluated on the benchmark's episodes on the robot (cfg.eval: 25 per family), each paired with Stage 1 as
it plans by default (Stage 1 generator and critic, the checkpoint's eta). A Stage 2 run forks the critic (its
own decoder) and, with stage2.train_encoder=false, leaves the encoders Stage 1's, so the mixtures are exact:

    g1c1  Stage 1's weights                         g2c2  Stage 2's weights
    g2c1  Stage 2's, the critic decoder Stage 1's   g1c2  Stage 1's, the critic decoder Stage 2's

A Stage 2 checkpoint whose encoders moved (train_encoder=true) is refused: its critic reads other features.
Every evaluation is kept in OUT (eval_<mix>_eta<eta>.h5); a rerun evaluates only what is missing, and one that
is the same evaluation as one in OUT or a `--reuse` folder (the seeds run's, say) is copied, not run again.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def mixtures(stage1: Path, stage2: Path, out: Path) -> dict[str, Path]:
    """The four checkpoints (g1c1 = stage1, g2c2 = stage2 themselves, the two mixtures written to OUT)."""
    import torch

    from navcmpo.models.checkpoint import load_policy, read_checkpoint_meta, save_checkpoint

    s1, _ = load_policy(stage1)
    s2, cfg2 = load_policy(stage2)
    if s2.critic_decoder is None:
        raise SystemExit(f"error: {stage2} has no forked critic; give a Stage 2 checkpoint (stage2.critic_fork)")
    # copies: a state dict holds the parameters themselves, which load_state_dict below overwrites
    w1, w2 = ({k: v.clone() for k, v in m.state_dict().items()} for m in (s1, s2))
    moved = [k for k in w1 if k.startswith(("obs_encoder.", "goal_embed.")) and not torch.equal(w1[k], w2[k])]
    if moved:
        raise SystemExit(f"error: {stage2} fine-tuned the encoders ({moved[0]}): its critic reads other features "
                         "than Stage 1's, so the mixtures are not defined; use a run with stage2.train_encoder=false")
    critic1 = {f"critic_decoder.{k[len('decoder.'):]}": v for k, v in w1.items() if k.startswith("decoder.")}
    critic2 = {k: v for k, v in w2.items() if k.startswith("critic_decoder.")}
    doc = read_checkpoint_meta(stage2)
    paths = {"g1c1": stage1, "g2c2": stage2}
    for name, weights in (("g2c1", {**w2, **critic1}), ("g1c2", {**w1, **critic2})):
        path = out / f"ckpt_{name}"
        if not (path / "config.json").is_file():
            s2.load_state_dict(weights)
            save_checkpoint(path, s2, cfg2, s2.stats, parents=doc.get("parents", []), method="navcmpo")
        paths[name] = path
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stage1", required=True, type=Path)
    ap.add_argument("--stage2", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--robot", default="go2")
    ap.add_argument("--etas", default="0,0.4")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--reuse", action="append", default=[], type=Path,
                    help="a folder whose evaluations are copied where one is the same evaluation (repeatable)")
    args = ap.parse_args()

    from navcmpo.config import load_config
    from navcmpo.eval.metrics import paired_difference
    from navcmpo.eval.results import read_results
    from navcmpo.quickstart import evaluate_step

    args.out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(args.preset, overrides=args.sets + [f"eval.robot={args.robot}"])
    etas = [float(e) for e in args.etas.split(",")]
    paths = mixtures(args.stage1, args.stage2, args.out)
    reuse = (args.out, *args.reuse)
    evaluate_step(cfg, str(args.stage1), "control", args.out, print, None, reuse=reuse)
    control, _ = read_results(args.out / "eval_control.h5")
    print(f"{'mix':<6} {'eta':>5}  SR %   vs Stage 1  95% interval    only mix / only Stage 1")
    for name, path in paths.items():
        for eta in etas:
            tag = f"{name}_eta{eta:g}"
            evaluate_step(cfg, str(path), tag, args.out, None, None, plan={"eta": eta}, reuse=reuse)
            d = paired_difference(read_results(args.out / f"eval_{tag}.h5")[0], control)
            print(f"{name:<6} {eta:>5g}  {100 * d['sr_a']:5.1f}  {100 * d['diff']:+6.1f}      "
                  f"[{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]   {d['only_a']:>4} / {d['only_b']}")


if __name__ == "__main__":
    main()
