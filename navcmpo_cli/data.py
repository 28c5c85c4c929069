"""`navcmpo data build|ingest|label|info`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from navcmpo_cli.common import handle_errors, not_yet

app = typer.Typer(help="Build, ingest, label and inspect navigation datasets.", no_args_is_help=True)


@app.command("build")
def build_command() -> None:
    """Drive the privileged expert in PyBullet scenes and record an episodes store (RGB-D, poses, point clouds)."""
    not_yet("data build", 3)


@app.command("ingest")
def ingest_command() -> None:
    """Convert an external RGB-D navigation dataset (NavDP layouts) into an episodes store."""
    not_yet("data ingest", 4)


@app.command("label")
def label_command() -> None:
    """Add OPP labels, expert and augmented trajectories and critic scores to an episodes store."""
    not_yet("data label", 4)


@app.command("info")
@handle_errors
def info_command(
    path: Path = typer.Argument(..., help="An artifact: episodes store, checkpoint directory, eval/profile file."),
    as_json: bool = typer.Option(False, "--json", help="Print the description as JSON."),
) -> None:
    """Describe an artifact: kind, version, lineage, arrays with shapes, counts."""
    from navcmpo.artifacts import describe

    desc = describe(path)
    if as_json:
        typer.echo(json.dumps(desc, indent=2))
        return
    _print_description(desc)


def _print_description(desc: dict, indent: str = "") -> None:
    typer.echo(f"{indent}{desc['path']}: {desc['schema']} v{desc['schema_version']} ({desc['format']}, {desc['state']})")
    typer.echo(f"{indent}  id {desc['id']}  created {desc['created']}  by {desc['producer']}  preset {desc.get('preset')}")
    for p in desc.get("parents") or []:
        typer.echo(f"{indent}  parent {p.get('schema')} {p.get('id')} {p.get('path', '')}")
    for key, value in (desc.get("counts") or {}).items():
        typer.echo(f"{indent}  {key}: {value}")
    arrays = desc.get("arrays") or {}
    if arrays:
        width = max(len(n) for n in arrays)
        for name, a in arrays.items():
            shape = "x".join(str(s) for s in a["shape"]) or "scalar"
            typer.echo(f"{indent}  {name.ljust(width)}  {a['dtype']:>8}  {shape}")
    for sub in (desc.get("groups") or {}).values():
        _print_description(sub, indent + "  ")
