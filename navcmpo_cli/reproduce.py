"""`navcmpo reproduce`: the paper's tables on the benchmark, every method under one budget."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import DryRunOpt, SetOpt, dry_run_exit, echo_table, handle_errors, resolve_config


@handle_errors
def reproduce_command(
    out: Path = typer.Option(..., "--out", help="Directory for every artifact, results.json, results.md and the figures."),
    budget: Optional[str] = typer.Option(None, "--budget", help="quick: the default preset's reproduce sizes, about 85 minutes on 2 idle cores, over 2 hours on slow ones (docs/tutorials/reproduce.md; the default); full: the paper preset, for a GPU."),
    methods: Optional[str] = typer.Option(None, "--methods", help="Comma list of the main table's methods: navdp, flownav, mp1, navcmp (default: the preset's reproduce.methods, all four)."),
    stage2: Optional[bool] = typer.Option(None, "--stage2/--no-stage2", help="Also the Stage 2 rows on stage2.robot: navcmpo, without BC, without critic adaptation (default: the preset's reproduce.stage2)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Variant chains trained at once, one process each (default 1: on 2 cores keep 1)."),
    preset: Optional[str] = typer.Option(None, "--preset", "-p", help="A preset instead of a budget (tiny for a smoke run); with --budget it must be that budget's."),
    sets: Optional[list[str]] = SetOpt,
    dry_run: bool = DryRunOpt,
) -> None:
    """Train every method on the same expert data with the same DAgger recipe, evaluate each with expert and
    straight on the same benchmark episodes, the ablations and the quality-latency sweeps; write OUT/results.md.

    Rerunning the same command resumes: finished steps are kept, an interrupted one continues.
    """
    from navcmpo.reproduce import budget_preset, check_methods

    names = check_methods(methods) if methods is not None else None
    name, label = budget_preset(budget, preset)
    cfg = resolve_config(name, None, sets, {"reproduce": {"stage2": stage2, "workers": workers}})
    dry_run_exit(cfg, dry_run)

    from navcmpo.reproduce import run_reproduce

    given = {"--out": out, "--budget": budget, "--methods": methods, "--workers": workers, "--preset": preset}
    command = " ".join(["navcmpo reproduce", *(f"{k} {v}" for k, v in given.items() if v is not None),
                        *({True: ["--stage2"], False: ["--no-stage2"]}.get(stage2, [])), *(f"--set {s}" for s in sets or [])])
    doc = run_reproduce(cfg, out, methods=names, budget=label, command=command, log=lambda s: typer.echo(s, err=True))
    main = doc["tables"]["main"]
    rows = [[n, f"{100 * doc['cells'][n]['summary']['average']['sr']:.1f}",
             f"{100 * doc['cells'][n]['summary']['average']['spl']:.1f}"] for n in main]
    echo_table(rows, ["policy", "SR %", "SPL %"])
    typer.echo(f"tables and figures in {out / 'results.md'}", err=True)

