"""What of a Stage 2 run's change its generator and its critic each carry: the 2 x 2. Prints figures.

    python benchmarks/stage2_parts.py --init runs/quickstart/ckpt_navcmp_r4 \
        --tuned runs/quickstart/ckpt_navcmpo_go2/best --out runs/parts [--etas 0,0.4] [--robot go2]

Builds the four checkpoints {Stage 1, Stage 2} generator x {Stage 1, Stage 2} critic of a Stage 2 run
(`--tuned`, trained with its own critic: stage2.critic_update) and its Stage 1 init
(navcmpo.models.checkpoint.mix_stage2_parts) in OUT/<generator>_<critic>, evaluates each on the
benchmark's episodes on the Stage 2 robot with CGTR's step size at each of `--etas` (0: the critic only
ranks; the candidates are the generator's alone), and pairs every row with Stage 1 as it plans by default
(init_init at the checkpoint's own eta: it plans exactly as `--init`). A rerun keeps every finished
checkpoint and evaluation.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", required=True, help="the Stage 1 checkpoint")
    ap.add_argument("--tuned", required=True, help="its Stage 2 run's checkpoint (e.g. OUT/best)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--etas", default="0,0.4", help="CGTR step sizes, comma-separated")
    ap.add_argument("--robot", default=None, help="the embodiment to evaluate on (default: stage2.robot)")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="KEY=VALUE config override (repeatable)")
    args = ap.parse_args()

    from navcmpo.config import load_config
    from navcmpo.errors import NavcmpoError
    from navcmpo.eval.metrics import paired_difference
    from navcmpo.eval.results import read_results
    from navcmpo.methods import resolve_plan
    from navcmpo.models.checkpoint import STAGE2_PARTS, load_policy, mix_stage2_parts
    from navcmpo.quickstart import adapt_eval_config, elapsed_log, evaluate_step

    try:
        etas = [float(e) for e in args.etas.split(",") if e.strip()]
    except ValueError:
        raise SystemExit(f"error: --etas {args.etas}: give step sizes separated by commas, e.g. 0,0.4") from None
    if not etas or min(etas) < 0:
        raise SystemExit(f"error: --etas {args.etas}: give one or more step sizes of at least 0, e.g. 0,0.4")
    out = Path(args.out)
    try:
        sets = args.sets + ([f"stage2.robot={args.robot}"] if args.robot else [])
        cfg = adapt_eval_config(load_config(args.preset, overrides=sets))
        own_eta = resolve_plan(load_policy(args.init)[1])["eta"]
        out.mkdir(parents=True, exist_ok=True)
        log = elapsed_log(print, time.perf_counter())
        rows = []
        for gen in STAGE2_PARTS:
            for critic in STAGE2_PARTS:
                ckpt = out / f"{gen}_{critic}"
                if not (ckpt / "config.json").is_file():
                    mix_stage2_parts(ckpt, args.tuned, args.init, gen, critic)
                for eta in sorted(set(etas) | ({own_eta} if (gen, critic) == ("init", "init") else set())):
                    name = f"{gen}_{critic}_eta{eta:g}"
                    evaluate_step(cfg, str(ckpt), name, out, log, None, plan={"eta": eta})
                    rows.append((gen, critic, eta, read_results(out / f"eval_{name}.h5")[0]))
        control = next(r for g, c, e, r in rows if (g, c, e) == ("init", "init", own_eta))
        print(f"{cfg.eval.robot}, {len(control)} episodes; against Stage 1 planned with eta {own_eta:g} "
              f"(init_init): SR {100 * sum(bool(r['success']) for r in control) / len(control):.1f}%")
        print("generator  critic  eta   SR %   vs Stage 1  95% interval     only this / only Stage 1")
        for gen, critic, eta, records in rows:
            d = paired_difference(records, control)
            print(f"{'stage2' if gen == 'tuned' else 'stage1':<10} {'stage2' if critic == 'tuned' else 'stage1':<7} "
                  f"{eta:<5g} {100 * d['sr_a']:5.1f}  {100 * d['diff']:+10.1f}  [{100 * d['lo']:+.1f}, "
                  f"{100 * d['hi']:+.1f}]   {d['only_a']:>4} / {d['only_b']}")
    except NavcmpoError as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    main()
