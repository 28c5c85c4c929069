"""`navcmpo view`: a Rerun recording (.rrd) of a dataset's or an evaluation's episode."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import OverwriteOpt, handle_errors


@handle_errors
def view_command(
    source: Path = typer.Argument(..., help="An episodes store (data build / aggregate / ingest, .zarr) or an eval results file (eval --out, .h5)."),
    episode: int = typer.Option(0, "--episode", "-e", help="The episode's index in the store or the results file."),
    out: Optional[Path] = typer.Option(None, "--out", help="The .rrd file (default: SOURCE_episode_NNNN.rrd beside SOURCE)."),
    policy: Optional[str] = typer.Option(None, "--policy", help="Results file only: the checkpoint to replay with, where the one it names has moved."),
    overwrite: bool = OverwriteOpt,
) -> None:
    """Write a Rerun recording of one episode: frames, poses on the occupancy map, goal, candidates and critic
    scores, CGTR's move, OPP against its label. A results file's episode is replayed as the evaluation ran it.
    Open it with `rerun FILE.rrd`."""
    from navcmpo.errors import NavcmpoError
    from navcmpo.eval.recording import record_store_episode, require_rerun
    from navcmpo.eval.replay import replay_eval_episode

    require_rerun()
    if not source.exists():
        raise NavcmpoError(f"{source} does not exist; pass an episodes store (.zarr) or an eval results file (.h5)")
    out = out or source.with_name(f"{source.stem}_episode_{episode:04d}.rrd")
    if source.is_dir():
        if policy is not None:
            raise NavcmpoError("--policy is for a results file; a store's episodes are recorded as stored")
        done = record_store_episode(source, episode, out, overwrite=overwrite)
        typer.echo(f"wrote {out}: episode {episode}, {done['frames']} frames"
                   f"{', with labels' if done['labels'] else ' (no labels in the store)'}", err=True)
    else:
        res = replay_eval_episode(source, episode, out, policy=policy, overwrite=overwrite)
        new, old = res["record"], res["stored"]
        match = "the same path" if res["same"] else (f"a different path than the evaluation's ({old['termination']}, "
                                                     f"{old['steps']} steps): another machine or settings")
        typer.echo(f"wrote {out}: episode {episode} replayed, {new['termination']} after {new['steps']} steps, "
                   f"{match}", err=True)
    typer.echo(f"open it with: rerun {out}", err=True)
