"""`navcmpo export`: a checkpoint's planner as ONNX graphs with a manifest, verified against PyTorch."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import OverwriteOpt, handle_errors


@handle_errors
def export_command(
    policy: Path = typer.Option(..., "--policy", help="The checkpoint directory to export."),
    out: Path = typer.Option(..., "--out", help="The export directory (export.json and the .onnx graphs)."),
    fmt: str = typer.Option("onnx", "--format", help="The format; onnx is the one there is."),
    opset: int = typer.Option(18, "--opset", help="ONNX opset of the graphs."),
    chain: str = typer.Option("unrolled", "--chain", help="unrolled: the whole chain (steps, CGTR, critic) in one graph; looped: one graph per step, run in turn."),
    quantize: Optional[str] = typer.Option(None, "--quantize", help="int8: also the encoders with int8 weights (ONNX Runtime's dynamic quantization); plan with them by `--runtime onnx-int8`."),
    observations: int = typer.Option(32, "--verify-observations", help="Recorded observations the export is verified on against PyTorch."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Sampling steps baked into the graphs (default: the checkpoint's)."),
    candidates: Optional[int] = typer.Option(None, "--candidates", help="Candidates per planning step (default: the checkpoint's)."),
    cgtr: Optional[bool] = typer.Option(None, "--cgtr/--no-cgtr", help="Critic-guided refinement on or off (default: the checkpoint's)."),
    eta: Optional[float] = typer.Option(None, "--eta", help="CGTR step size (default: the checkpoint's)."),
    overwrite: bool = OverwriteOpt,
) -> None:
    """Export the planner (encoders, the generator's chain, CGTR's refinement with the critic's gradient, the critic)
    to ONNX for ONNX Runtime or TensorRT; refuses a checkpoint whose export does not plan as PyTorch does."""
    from navcmpo.errors import NavcmpoError
    from navcmpo.export.onnx_export import export_onnx

    if fmt != "onnx":
        raise NavcmpoError(f"--format {fmt}: the one format is onnx")
    if observations < 1:
        raise NavcmpoError(f"--verify-observations {observations}: at least 1")
    manifest = export_onnx(policy, out, opset=opset, chain=chain, quantize=quantize, overwrite=overwrite,
                           verify_observations=observations, log=lambda s: typer.echo(s, err=True),
                           plan={"steps": steps, "candidates": candidates, "cgtr": cgtr, "eta": eta})
    v = manifest["verify"]
    typer.echo(f"verified on {v['observations']} recorded observations: waypoints within {v['max_waypoint_m']:.1e} m "
               f"of PyTorch's (tolerance {v['tolerance_m']:g} m), scores within {v['max_score']:.1e}, the same choice "
               f"{v['same_choice']} times")
    if "int8" in v:
        q = v["int8"]
        typer.echo(f"int8 encoders: waypoints within {q['max_waypoint_m']:.2g} m, the same choice {q['same_choice']} "
                   f"of {q['observations']} times")
    typer.echo(f"wrote {out} ({', '.join(g['file'] for g in manifest['graphs'].values())}, export.json)")
