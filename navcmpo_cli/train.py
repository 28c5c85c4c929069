"""`navcmpo train stage1|stage2`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import (
    BandOpt,
    ConfigOpt,
    DryRunOpt,
    FloorOpt,
    OverwriteOpt,
    PresetOpt,
    ScaleOpt,
    SceneFileOpt,
    SetOpt,
    UpOpt,
    dry_run_exit,
    handle_errors,
    resolve_config,
    scene_file_values,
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
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this checkpoint's weights (same method and model; a shared critic may start a model.critic_fork run), e.g. after `data aggregate`."),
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
@handle_errors
def stage2_command(
    init: Path = typer.Option(..., "--init", help="The Stage 1 checkpoint to fine-tune (navcmp or mp1)."),
    robot: Optional[str] = typer.Option(None, "--robot", help="Embodiment to adapt to: dingo or go2 (stage2.robot)."),
    out: Path = typer.Option(..., "--out", help="Checkpoint directory to write (model, config, trainer state, metrics.jsonl)."),
    preset: Optional[str] = PresetOpt,
    config: Optional[Path] = ConfigOpt,
    sets: Optional[list[str]] = SetOpt,
    iters: Optional[int] = typer.Option(None, "--iters", help="PPO iterations (stage2.iters)."),
    envs: Optional[int] = typer.Option(None, "--envs", help="Environments, one process each (stage2.envs)."),
    steps_per_env: Optional[int] = typer.Option(None, "--steps-per-env", help="Planning steps per env per iteration (stage2.steps_per_env)."),
    no_bc: bool = typer.Option(False, "--no-bc", help="Fine-tune without the BC loss (ablation)."),
    no_critic_update: bool = typer.Option(False, "--no-critic-update", help="Keep the trajectory critic frozen (ablation)."),
    scene_file: Optional[list[Path]] = SceneFileOpt,
    up: Optional[str] = UpOpt,
    scale: Optional[float] = ScaleOpt,
    floor: Optional[float] = FloorOpt,
    obstacle_band: Optional[str] = BandOpt,
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out."),
    overwrite: bool = OverwriteOpt,
    dry_run: bool = DryRunOpt,
    device: str = typer.Option("auto", "--device", help="cpu, cuda, cuda:N or auto."),
) -> None:
    """PPO fine-tuning of a Stage 1 MeanFlow policy in PyBullet, with BC regularisation and critic update.

    The network, simulator and planner settings come from the --init checkpoint; --preset, --config and --set
    give the stage2 section. Under `torchrun --nproc_per_node N` each process collects its own rollouts and the
    update is data-parallel.
    """
    values = {"stage2": {"robot": robot, "iters": iters, "envs": envs, "steps_per_env": steps_per_env,
                         "bc": False if no_bc else None, "critic_update": False if no_critic_update else None},
              "scene_files": scene_file_values(scene_file, up, scale, floor, obstacle_band)}
    cfg = resolve_config(preset, config, sets, values)
    dry_run_exit(cfg, dry_run)
    from navcmpo.train.stage2 import train_stage2

    from navcmpo.eval.validation import make_validator

    path = train_stage2(cfg, init, out, resume=resume, overwrite=overwrite, progress=True, device=device,
                        validator=make_validator)
    if os.environ.get("RANK", "0") != "0":
        return
    typer.echo(f"wrote {path} (navcmpo on {cfg.stage2.robot}, {cfg.stage2.iters} iterations; "
               f"metrics in {path / 'metrics.jsonl'})")
