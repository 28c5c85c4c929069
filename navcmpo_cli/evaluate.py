"""`navcmpo eval` and `navcmpo profile`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import (
    AddressOpt,
    BackendOpt,
    BandOpt,
    ConfigOpt,
    ExportOpt,
    DryRunOpt,
    FloorOpt,
    OverwriteOpt,
    PresetOpt,
    RuntimeOpt,
    ScaleOpt,
    SceneFileOpt,
    SetOpt,
    UpOpt,
    cluster_values,
    dry_run_exit,
    echo_table,
    handle_errors,
    resolve_config,
    scene_file_values,
)


def _progress(record: dict, done: int, total: int) -> None:
    extra = f" ({record['reason']})" if record["reason"] else ""
    scene = record.get("scene_name") or f"scene {record['scene']}"
    typer.echo(f"[{done}/{total}] {record['family']} {scene}: {record['termination']}{extra}, "
               f"{record['steps']} steps, {record['path_length']:.1f}/{record['geodesic_length']:.1f} m", err=True)


@handle_errors
def eval_command(
    policy: str = typer.Option(..., "--policy", help="A checkpoint directory, `expert` (privileged planner), `straight`, `random-turn` (straight, turning on the spot to a random side when depth shows an obstacle ahead), or a planning server's URL (http://HOST:PORT, any server of NavDP's protocol)."),
    task: Optional[str] = typer.Option(None, "--task", help="pointgoal (default: SR, SPL); imagegoal: the same episodes, the goal given as the image a camera at the goal sees, facing the way the expert arrives (SR, SPL; a checkpoint trained with image in model.goal_kinds); pixelgoal: the same episodes, the goal given as where it lies in each frame, at the image's edge when out of view (SR, SPL; pixel in model.goal_kinds); or nogoal: explore from each episode's start without its goal until contact, stuck or the time limit (time survived, area explored; none in model.goal_kinds)."),
    scene: Optional[str] = typer.Option(None, "--scene", help="cluttered-easy, cluttered-hard, home, commercial, a comma list of them, or all (default: the config's eval.families)."),
    episodes: Optional[int] = typer.Option(None, "--episodes", help="Episodes per family."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the episode sets and the policy noise."),
    robot: Optional[str] = typer.Option(None, "--robot", help="dingo or go2."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Sampling steps (default: the checkpoint's)."),
    candidates: Optional[int] = typer.Option(None, "--candidates", help="Candidates per planning step."),
    cgtr: Optional[bool] = typer.Option(None, "--cgtr/--no-cgtr", help="Critic-guided refinement on or off."),
    eta: Optional[float] = typer.Option(None, "--eta", help="CGTR step size."),
    fallback: Optional[float] = typer.Option(None, "--fallback", help="NavDP's rule: turn in place when the best critic score is below this (e.g. -3)."),
    hold_turn: Optional[bool] = typer.Option(None, "--hold-turn/--no-hold-turn", help="Hysteresis: keep turning in place the way the last plan turned (default: the checkpoint's plan.hold_turn)."),
    guard: Optional[bool] = typer.Option(None, "--guard/--no-guard", help="With the local grid: pass over candidates that push the body onto what the grid holds, unless all do (default: the checkpoint's plan.guard)."),
    guard_margin: Optional[float] = typer.Option(None, "--guard-margin", help="Metres the guard adds to the body's radius, for plans with a goal and without (default: the checkpoint's plan.guard_margin and plan.nogoal_guard_margin)."),
    odometry: Optional[str] = typer.Option(None, "--odometry", help="What a checkpoint that reads odometry (or places its local grid with it) gets: true (the simulator's poses, default), estimated (dead reckoning along its own plans, what `navcmpo serve` gives a client that sends no pose_data) or none."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes (or Ray tasks at once), one simulator each."),
    runtime: Optional[str] = RuntimeOpt,
    export: Optional[Path] = ExportOpt,
    backend: Optional[str] = BackendOpt,
    address: Optional[str] = AddressOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="Results HDF5 (navcmpo.eval v1)."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Summary JSON (default: next to --out)."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Directory for PNG figures (episode maps, sweep curves)."),
    plot_with: Optional[list[Path]] = typer.Option(None, "--plot-with", help="Other results files of the same episodes to overlay on the maps (repeatable)."),
    sweep: Optional[str] = typer.Option(None, "--sweep", help="steps=1,2,5,10 (with and without CGTR) or eta=0,0.2,0.4."),
    table_with: Optional[list[Path]] = typer.Option(None, "--table-with", help="Other summary JSONs to add as rows of the printed table (repeatable)."),
    record: int = typer.Option(0, "--record", help="Rerun recordings (.rrd) of the first N episodes, every planning step (the `view` extra)."),
    record_dir: Optional[Path] = typer.Option(None, "--record-dir", help="Folder of the --record files (default: OUT_rrd beside --out)."),
    scene_file: Optional[list[Path]] = SceneFileOpt,
    up: Optional[str] = UpOpt,
    scale: Optional[float] = ScaleOpt,
    floor: Optional[float] = FloorOpt,
    obstacle_band: Optional[str] = BandOpt,
    preset: Optional[str] = PresetOpt,
    config: Optional[Path] = ConfigOpt,
    sets: Optional[list[str]] = SetOpt,
    dry_run: bool = DryRunOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """Point-goal benchmark in PyBullet: SR, SPL, collisions per scene family, for a checkpoint, expert, straight or random-turn.

    --task imagegoal: the same episodes, each goal given as the view from it; --task pixelgoal: as where it lies in each frame. --task nogoal: the same episodes' starts without goals (time survived, area explored). With --scene-file (and no --scene) only those files are evaluated, --episodes episodes each (family custom)."""
    from navcmpo.errors import NavcmpoError
    from navcmpo.config import check_families

    if episodes is not None and episodes < 1:
        raise NavcmpoError(f"--episodes {episodes}: need at least 1 episode per family")
    families = check_families(scene.split(",")) if scene else ([] if scene_file else None)
    cfg = resolve_config(preset, config, sets, {"eval": {"task": task, "families": families, "episodes": episodes, "seed": seed,
                                                         "robot": robot, "workers": workers, "odometry": odometry,
                                                         "runtime": runtime, "export": export and str(export)},
                                                "scene_files": scene_file_values(scene_file, up, scale, floor,
                                                                                 obstacle_band),
                                                "cluster": cluster_values(backend, address)})
    dry_run_exit(cfg, dry_run)
    if out is None:
        raise NavcmpoError("--out RESULTS.h5 is required (where the per-episode results go)")
    plan = {"steps": steps, "candidates": candidates, "cgtr": cgtr, "eta": eta, "fallback": fallback,
            "hold_turn": hold_turn, "guard": guard, "guard_margin": guard_margin,
            "nogoal_guard_margin": guard_margin}
    from navcmpo.artifacts import read_json
    from navcmpo.eval.policy_spec import is_checkpoint_spec
    from navcmpo.eval.results import table_rows

    given = [f"--{k.replace('_', '-')}" for k, v in {**plan, "odometry": odometry}.items()
             if v is not None and k != "nogoal_guard_margin"]  # --guard-margin gives both margins
    if given and not is_checkpoint_spec(policy):
        typer.echo(f"note: {', '.join(given)} ignored: `{policy}` is not a learned policy", err=True)
    others = [read_json(path, "navcmpo.eval_summary") for path in table_with or []]
    for path, other in zip(table_with or [], others):  # before the run: one table holds one task's columns
        if other.get("task", "pointgoal") != cfg.eval.task:
            raise NavcmpoError(f"--table-with {path} is a {other.get('task', 'pointgoal')} evaluation; this run is "
                               f"{cfg.eval.task}: give summaries of the same task")
    if sweep:
        if cfg.eval.task != "pointgoal":
            raise NavcmpoError(f"--sweep plots point-goal success rates: run it without --task {cfg.eval.task}")
        if record:
            raise NavcmpoError("--record records one evaluation; run it without --sweep")
        from navcmpo.eval.sweep import run_sweep

        res = run_sweep(cfg, policy, sweep, plan, out, json_path, plot, overwrite=overwrite, progress=_progress,
                        on_point=lambda point, tag: typer.echo(f"sweep: {tag}", err=True))
        header, rows = table_rows([*others, *res.summaries])
        echo_table(rows, header)
        typer.echo(f"wrote {len(res.outputs)} results files next to {out} and {res.plot}", err=True)
        return
    from navcmpo.eval.benchmark import evaluate

    summary, result = evaluate(cfg, policy, plan, out, json_path, overwrite=overwrite, progress=_progress,
                               record=record, record_dir=record_dir)
    typer.echo(f"wrote {out} and {json_path or out.with_suffix('.json')}", err=True)
    if record:
        from navcmpo.eval.benchmark import default_record_dir

        written = sum("recording" in r for r in result.records)
        typer.echo(f"wrote {written} recordings to {record_dir or default_record_dir(out)} "
                   "(open one with: rerun FILE.rrd)", err=True)
    header, rows = table_rows([*others, summary])
    echo_table(rows, header)
    if plot is not None:
        from navcmpo.eval.policy_spec import is_checkpoint_spec
        from navcmpo.eval.plots import plot_run_maps, plot_stage2_curves

        written = plot_run_maps(plot, result, plot_with or [])
        typer.echo(f"wrote {len(written)} episode maps to {plot}", err=True)
        curves = plot_stage2_curves(plot, policy) if is_checkpoint_spec(policy) else None
        if curves is not None:
            typer.echo(f"wrote {curves} (Stage 2 reward and success per iteration)", err=True)


@handle_errors
def profile_command(
    policy: Optional[list[str]] = typer.Option(None, "--policy", help="Checkpoint directory to time (repeatable)."),
    method: Optional[list[str]] = typer.Option(None, "--method", help="Build a random-weight model of this method on --preset (repeatable): navcmp, navdp, flownav, mp1."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Sampling steps (default: each method's)."),
    candidates: Optional[int] = typer.Option(None, "--candidates", help="Candidates per planning step."),
    cgtr: Optional[bool] = typer.Option(None, "--cgtr/--no-cgtr", help="CGTR on or off (default: each policy's)."),
    repeats: Optional[int] = typer.Option(None, "--repeats", help="Timed planning steps after warm-up."),
    warmup: Optional[int] = typer.Option(None, "--warmup", help="Untimed planning steps first."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch intra-op threads (ONNX Runtime's too with --runtime onnx)."),
    runtime: Optional[str] = RuntimeOpt,
    export: Optional[Path] = ExportOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="Profile HDF5 (navcmpo.profile v1)."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Profile JSON (default: next to --out)."),
    preset: Optional[str] = PresetOpt,
    config: Optional[Path] = ConfigOpt,
    sets: Optional[list[str]] = SetOpt,
    dry_run: bool = DryRunOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """Latency of one planning step, broken down (encode, generate, CGTR, rank), for several policies in one run."""
    from navcmpo.errors import NavcmpoError

    cfg = resolve_config(preset, config, sets, {"profile": {"repeats": repeats, "warmup": warmup, "device": device,
                                                            "threads": threads},
                                                "eval": {"runtime": runtime, "export": export and str(export)}})
    dry_run_exit(cfg, dry_run)
    if out is None:
        raise NavcmpoError("--out PROFILE.h5 is required")
    from navcmpo.eval.profile import run_profile

    doc = run_profile(cfg, policy or [], method or [], {"steps": steps, "candidates": candidates, "cgtr": cgtr},
                      out, json_path, overwrite=overwrite)
    typer.echo(f"device {doc['device']} ({doc['device_name']}), {doc['threads']} threads, {doc['repeats']} repeats", err=True)
    rows = [[p["name"], p["method"], p["steps"], p["candidates"], "on" if p["cgtr"] else "off", f"{p['median_ms']:.1f}",
             f"{p['p10_ms']:.1f}-{p['p90_ms']:.1f}", f"{p['breakdown_ms']['encode']:.1f}",
             f"{p['breakdown_ms']['generate']:.1f} ({p['breakdown_ms']['generate_per_step']:.1f}/step)",
             f"{p['breakdown_ms']['cgtr']:.1f}", f"{p['breakdown_ms']['rank']:.1f}", f"{p['ratio_to_first']:.2f}"]
            for p in doc["policies"]]
    echo_table(rows, ["policy", "method", "steps", "K", "CGTR", "median ms", "p10-p90", "encode", "generate",
                      "cgtr", "rank", "ratio"])
    typer.echo(f"wrote {out} and {json_path or out.with_suffix('.json')}", err=True)
