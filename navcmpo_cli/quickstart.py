"""`navcmpo quickstart`: the whole chain on one preset."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import (
    BandOpt,
    ConfigOpt,
    DryRunOpt,
    FloorOpt,
    PresetOpt,
    ScaleOpt,
    SceneFileOpt,
    SetOpt,
    UpOpt,
    dry_run_exit,
    echo_table,
    handle_errors,
    resolve_config,
    scene_file_values,
)


@handle_errors
def quickstart_command(
    out: Path = typer.Option(Path("runs/quickstart"), "--out", help="Directory for every artifact of the chain."),
    methods: str = typer.Option("navcmp", "--methods", help="Comma list of methods to train: navcmp, navdp, flownav, mp1."),
    scene_file: Optional[list[Path]] = SceneFileOpt,
    mix_families: bool = typer.Option(False, "--mix-families", help="With --scene-file: procedural data too: with --init the store it was trained on (quickstart.replay_init), else the preset's families' expert episodes."),
    init: Optional[Path] = typer.Option(None, "--init", help="A checkpoint to start from instead of training from scratch: round 1 drives it (e.g. runs/quickstart/ckpt_navcmp_r4); the delivered checkpoint blends the last round's weights with it (quickstart.init_share)."),
    up: Optional[str] = UpOpt,
    scale: Optional[float] = ScaleOpt,
    floor: Optional[float] = FloorOpt,
    obstacle_band: Optional[str] = BandOpt,
    preset: Optional[str] = PresetOpt,
    config: Optional[Path] = ConfigOpt,
    sets: Optional[list[str]] = SetOpt,
    dry_run: bool = DryRunOpt,
) -> None:
    """Build data, label it, train navcmp and its DAgger rounds, evaluate it against expert and straight, profile it.

    With --scene-file: the chain in your buildings (files only, unless --mix-families), evaluated on held-out
    routes, held-out files (with several) and the procedural benchmark; --init fine-tunes a checkpoint.
    Rerunning the same command resumes: finished steps are kept, an interrupted one continues.
    """
    from navcmpo.config import METHODS
    from navcmpo.errors import NavcmpoError

    names = tuple(m.strip() for m in methods.split(",") if m.strip())
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        raise NavcmpoError(f"--methods {methods!r}: unknown {', '.join(bad) or 'empty list'}; valid: {', '.join(METHODS)}")
    if mix_families and not scene_file:
        raise NavcmpoError("--mix-families mixes the procedural families into a chain on scene files; "
                           "pass --scene-file PATH too")
    files = scene_file_values(scene_file, up, scale, floor, obstacle_band)
    cfg = resolve_config(preset, config, sets, {"scene_files": files,
                                                "data": {"families": [] if scene_file and not mix_families else None}})
    dry_run_exit(cfg, dry_run)

    from navcmpo.eval.results import table_rows
    from navcmpo.quickstart import run_quickstart

    report = run_quickstart(cfg, out, methods=names, init=init, log=lambda s: typer.echo(s, err=True))
    labelled = [{**s, "label": name} for s, name in zip(report.summaries, report.names)]
    from navcmpo.eval.benchmark import GIVEN_TASKS

    for task in ("pointgoal", *GIVEN_TASKS, "nogoal"):  # one table per task
        rows_of = [s for s in labelled if s.get("task", "pointgoal") == task]
        if rows_of:
            header, rows = table_rows(rows_of)
            echo_table(rows, header)
    if report.profile:
        typer.echo("")
        echo_table([[p["name"], p["steps"], p["candidates"], "on" if p["cgtr"] else "off", f"{p['median_ms']:.1f}",
                     f"{p['ratio_to_first']:.2f}"] for p in report.profile["policies"]],
                   ["policy", "steps", "K", "CGTR", "median ms", "ratio"])
    typer.echo(f"artifacts in {out}; results in {out / 'results.json'}", err=True)


@handle_errors
def report_command(
    directory: Path = typer.Argument(..., help="A directory written by `navcmpo quickstart`, e.g. runs/quickstart."),
) -> None:
    """(Re)write DIR/report.md and its figures DIR/report/*.png from the quickstart's artifacts in DIR.

    The results table, the DAgger rounds' learning curve, maps of a success and a failure per family,
    the go2 pair before and after Stage 2, and the planning latency breakdown.
    """
    from navcmpo.eval.report import write_report

    typer.echo(f"wrote {write_report(directory)}", err=True)
