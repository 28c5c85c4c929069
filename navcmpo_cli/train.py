"""`navcmpo train stage1|stage2`."""

from __future__ import annotations

import typer

from navcmpo_cli.common import not_yet

app = typer.Typer(help="Train policies: stage 1 (supervised) and stage 2 (PPO fine-tuning).", no_args_is_help=True)


@app.command("stage1")
def stage1_command() -> None:
    """Supervised pre-training of a method (navcmp, navdp, flownav, mp1) on a labelled episodes store."""
    not_yet("train stage1", 5)


@app.command("stage2")
def stage2_command() -> None:
    """PPO fine-tuning in PyBullet with BC regularisation and critic update (not implemented yet: no issue covers it)."""
    typer.echo("error: `navcmpo train stage2` (PPO fine-tuning) is not implemented in this version", err=True)
    raise typer.Exit(2)
