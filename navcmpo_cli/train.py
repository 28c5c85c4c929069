"""`navcmpo train stage1|stage2`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import (
    ConfigOpt,
    DryRunOpt,
    OverwriteOpt,
    PresetOpt,
    SetOpt,
    dry_run_exit,
    handle_errors,
    resolve_config,
)

app = typer.Typer(help="Train policies: stage 1 (supervised) and stage 2 (PPO fine-tuning).", no_args_is_help=True)


@app.command("stage1")
@handle_errors
def stage1_command(
    data: Path = typer.Option(..., "--data", help="A labelled episodes store (PATH.zarr)."),
    method: str = typer.Option(..., "--method", help="navcmp, navdp, flownav or mp1."),
    out: Path = typer.Option(..., "--out", help="Checkpoint directory to write (model, config, trainer state, metrics.jsonl)."),
    preset: Optional[str] = PresetOpt,
    config: Optional[Path] = ConfigOpt,
    sets: Optional[list[str]] = SetOpt,
    iters: Optional[int] = typer.Option(None, "--iters", help="Training iterations (stage1.iters)."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Batch size per process (stage1.batch_size)."),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch intra-op threads (stage1.threads)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="DataLoader worker processes (stage1.num_workers)."),
    no_opp: bool = typer.Option(False, "--no-opp", help="Train without the OPP loss (ablation)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the checkpoint in --out."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this checkpoint's weights (same method and model), e.g. after `data aggregate`."),
    overwrite: bool = OverwriteOpt,
    dry_run: bool = DryRunOpt,
    device: str = typer.Option("auto", "--device", help="cpu, cuda, cuda:N or auto."),
) -> None:
    """Supervised pre-training of a method (navcmp, navdp, flownav, mp1) on a labelled episodes store.

    Under `torchrun --nproc_per_node N` the same command trains data-parallel (gloo on CPU, NCCL on GPU).
    """
    values = {"generator": {"method": method},
              "stage1": {"iters": iters, "batch_size": batch_size, "threads": threads, "num_workers": workers,
                         "opp": False if no_opp else None}}
    cfg = resolve_config(preset, config, sets, values)
    dry_run_exit(cfg, dry_run)
    from navcmpo.models.checkpoint import metrics_path
    from navcmpo.train.stage1 import train_stage1

    path = train_stage1(cfg, data, out, resume=resume, overwrite=overwrite, progress=True, device=device, init=init)
    if os.environ.get("RANK", "0") != "0":  # under torchrun only rank 0 reports
        return
    typer.echo(f"wrote {path} ({cfg.generator.method}, {cfg.stage1.iters} iterations; metrics in {metrics_path(path)})")


@app.command("stage2")
def stage2_command() -> None:
    """PPO fine-tuning in PyBullet with BC regularisation and critic update (not implemented yet: no issue covers it)."""
    typer.echo("error: `navcmpo train stage2` (PPO fine-tuning) is not implemented in this version", err=True)
    raise typer.Exit(2)
