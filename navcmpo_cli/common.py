"""Shared CLI plumbing: error handling, config options, printing.

Commands import torch, pybullet and transformers inside their bodies, never at
module level, so `navcmpo --help` stays fast.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import typer

from navcmpo.errors import NavcmpoError

STATE = {"debug": False}

PresetOpt = typer.Option(None, "--preset", "-p", help="Preset: tiny, default or paper.")
ConfigOpt = typer.Option(None, "--config", "-c", help="YAML file with config values (nested like --dry-run prints).")
SetOpt = typer.Option(None, "--set", help="Override one value, e.g. --set stage1.lr=3e-4 (repeatable).")
DryRunOpt = typer.Option(False, "--dry-run", help="Print the resolved config and exit.")
OverwriteOpt = typer.Option(False, "--overwrite", help="Replace an existing output.")
SceneFileOpt = typer.Option(None, "--scene-file", help="A mesh (.obj .ply .stl .glb .gltf .off), URDF or SDF file, a folder of them or a .txt list of them (repeatable): scenes of family `custom`.")
UpOpt = typer.Option(None, "--up", help="Up axis of the scene files: z or y.")
ScaleOpt = typer.Option(None, "--scale", help="Scene file units to metres (0.01 for centimetres).")
FloorOpt = typer.Option(None, "--floor", help="Floor height of the scene files in metres after scaling (default: detected).")
BackendOpt = typer.Option(None, "--backend", help="Where the episodes run: local (this machine's processes) or ray (Ray tasks; pip install 'navcmpo[ray]'); same output either way.")
AddressOpt = typer.Option(None, "--address", help="With --backend ray: the cluster's head (HOST:PORT from `ray start --head`, or auto); default: a local Ray on this machine's cores.")
RuntimeOpt = typer.Option(None, "--runtime", help="What plans: torch (PyTorch, default), onnx (ONNX Runtime on the graphs of `navcmpo export`, given by --export; the onnx extra) or onnx-int8 (its int8 encoders, exported with --quantize int8).")
ExportOpt = typer.Option(None, "--export", help="With --runtime onnx: the checkpoint's export directory (from `navcmpo export`).")
BandOpt = typer.Option(None, "--obstacle-band", help="LO,HI: heights above the floor in metres where surfaces are obstacles (default 0.1,1.0).")


def fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def handle_errors(fn):
    """Turn NavcmpoError into one line on stderr and exit 2 (a traceback with --debug)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except NavcmpoError as exc:
            if STATE["debug"]:
                raise
            fail(str(exc))
        except KeyboardInterrupt:
            typer.echo("interrupted; rerun with --resume where the command supports it", err=True)
            raise typer.Exit(130)

    return wrapper


def resolve_config(preset: Optional[str], config: Optional[Path], sets: Optional[list[str]], values: Optional[dict] = None):
    """Build the config from preset, file, --set overrides and explicit option values (None = not given)."""
    from navcmpo.config import load_config

    return load_config(preset=preset, config_file=config, overrides=sets or [], values=_drop_none(values or {}))


def _drop_none(d: dict) -> dict:
    out = {}
    for key, value in d.items():
        if isinstance(value, dict):
            value = _drop_none(value)
            if value:
                out[key] = value
        elif value is not None:
            out[key] = value
    return out


def scene_file_values(paths, up, scale, floor, band) -> dict:
    """The `scene_files` config values of the scene-file options (None = not given)."""
    values = {"paths": [str(p) for p in paths] if paths else None, "up": up, "scale": scale, "floor": floor}
    if band is not None:
        parts = band.split(",")
        try:
            values["obstacle_min"], values["obstacle_max"] = (float(v) for v in parts)
        except ValueError:
            raise NavcmpoError(f"--obstacle-band {band!r} is not LO,HI in metres; write e.g. 0.1,1.0") from None
    return values


def cluster_values(backend, address) -> dict:
    """The `cluster` config values of --backend / --address (an address alone means backend ray)."""
    if address is not None and backend is None:
        backend = "ray"
    return {"backend": backend, "address": address}


def dry_run_exit(cfg, dry_run: bool) -> None:
    if dry_run:
        typer.echo(cfg.to_yaml().rstrip())
        raise typer.Exit(0)


def echo_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths))
    typer.echo(line)
    typer.echo("  ".join("-" * w for w in widths))
    for r in rows:
        typer.echo("  ".join(str(c).ljust(w) for c, w in zip(r, widths)))
