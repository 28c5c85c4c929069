"""`navcmpo data build|ingest|label|info`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from navcmpo_cli.common import (
    AddressOpt,
    BackendOpt,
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
    cluster_values,
    dry_run_exit,
    handle_errors,
    resolve_config,
    scene_file_values,
)

app = typer.Typer(help="Build, ingest, label and inspect navigation datasets.", no_args_is_help=True)


@app.command("build")
@handle_errors
def build_command(
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="The episodes store to write (PATH.zarr)."),
    scenes: Optional[str] = typer.Option(None, "--scenes", help="Comma list of families or `all`: cluttered-easy, cluttered-hard, home, commercial."),
    num_scenes: Optional[int] = typer.Option(None, "--num-scenes", help="Scenes per family."),
    episodes_per_scene: Optional[int] = typer.Option(None, "--episodes-per-scene", help="Expert episodes per scene, scene files included (default: the preset's data.episodes_per_scene; files: scene_files.episodes)."),
    robot: Optional[str] = typer.Option(None, "--robot", help="dingo or go2."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of scenes and episodes (same seed + config = same arrays)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes (or Ray tasks at once), one PyBullet client each."),
    backend: Optional[str] = BackendOpt,
    address: Optional[str] = AddressOpt,
    resume: bool = typer.Option(False, "--resume", help="Finish a partial store left by an interrupted build."),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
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
    """Drive the privileged expert in PyBullet scenes and record an episodes store (RGB-D, poses, point clouds).

    With --scene-file (and no --scenes) the scenes are those files only, one scene per file."""
    import time

    from navcmpo.config import check_families
    from navcmpo.errors import NavcmpoError

    families = check_families(scenes.split(",")) if scenes is not None else None
    if families is None and scene_file:
        families = []
    values = {"seed": seed, "data": {"families": families, "num_scenes": num_scenes, "robot": robot,
                                     "episodes_per_scene": episodes_per_scene, "workers": workers},
              "cluster": cluster_values(backend, address),
              "scene_files": {**scene_file_values(scene_file, up, scale, floor, obstacle_band),
                              "episodes": episodes_per_scene}}
    cfg = resolve_config(preset, config, sets, values)
    dry_run_exit(cfg, dry_run)
    if out is None:
        raise NavcmpoError("--out PATH.zarr is required (where the episodes store goes)")
    from navcmpo.artifacts import describe
    from navcmpo.data.build import build_dataset

    t0 = time.perf_counter()
    path = build_dataset(cfg, out, resume=resume, overwrite=overwrite, progress=not no_progress)
    counts = describe(path)["counts"]
    secs = time.perf_counter() - t0
    rate = "resumed" if resume else f"{counts['frames'] / max(secs, 1e-9):.1f} frames/s"
    typer.echo(f"wrote {path}: {counts['scenes']} scenes, {counts['episodes']} episodes, {counts['frames']} frames "
               f"in {secs:.1f} s ({rate})")


@app.command("aggregate")
@handle_errors
def aggregate_command(
    data: Path = typer.Option(..., "--data", "-d", help="The labelled episodes store the checkpoint was trained on."),
    policy: Path = typer.Option(..., "--policy", help="The checkpoint directory that drives."),
    out: Path = typer.Option(..., "--out", "-o", help="The new episodes store (a copy of --data plus the new episodes)."),
    episodes: Optional[int] = typer.Option(None, "--episodes", help="New episodes, spread over the store's scenes."),
    beta: Optional[float] = typer.Option(None, "--beta", help="Chance per step of executing the expert's plan (0 = pure policy)."),
    candidates: Optional[int] = typer.Option(None, "--candidates", help="Policy candidates per plan (default: the checkpoint's)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the new episodes and the policy noise."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes (or Ray tasks at once), one simulator and policy each."),
    backend: Optional[str] = BackendOpt,
    address: Optional[str] = AddressOpt,
    resume: bool = typer.Option(False, "--resume", help="Finish a partial store left by an interrupted run."),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
    scene_file: Optional[list[Path]] = typer.Option(None, "--scene-file", help="Where the store's scene files are now, if they moved: files, folders or .txt lists of them (repeatable), matched to the store's scenes by content."),
    preset: Optional[str] = PresetOpt,
    config: Optional[Path] = ConfigOpt,
    sets: Optional[list[str]] = SetOpt,
    dry_run: bool = DryRunOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """DAgger: roll out a checkpoint in the store's scenes, label every visited state with the expert's plan.

    Scenes from files are driven in the files the store recorded (checked by content hash)."""
    import time

    values = {"seed": seed, "aggregate": {"episodes": episodes, "beta": beta, "candidates": candidates,
                                          "workers": workers},
              "scene_files": {"paths": [str(p) for p in scene_file] if scene_file else None},
              "cluster": cluster_values(backend, address)}
    cfg = resolve_config(preset, config, sets, values)
    dry_run_exit(cfg, dry_run)
    from navcmpo.artifacts import describe
    from navcmpo.train.aggregate import aggregate_store

    t0 = time.perf_counter()
    path = aggregate_store(cfg, data, policy, out, resume=resume, overwrite=overwrite, progress=not no_progress)
    counts = describe(path)["counts"]
    typer.echo(f"wrote {path}: {counts['episodes']} episodes, {counts['frames']} frames in "
               f"{time.perf_counter() - t0:.1f} s; label it with `navcmpo data label {path}`")


@app.command("ingest")
@handle_errors
def ingest_command(
    src: Path = typer.Argument(..., help="Root folder of the dataset."),
    fmt: str = typer.Option(..., "--format", "-f", help="navdp-v0.1 or navdp-lerobot."),
    out: Path = typer.Option(..., "--out", "-o", help="The episodes store to write (PATH.zarr)."),
    strict: bool = typer.Option(False, "--strict", help="Fail on the first damaged frame or file instead of skipping it."),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
    preset: Optional[str] = PresetOpt,
    config: Optional[Path] = ConfigOpt,
    sets: Optional[list[str]] = SetOpt,
    dry_run: bool = DryRunOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """Convert an external RGB-D navigation dataset (NavDP layouts) into an episodes store."""
    import time

    cfg = resolve_config(preset, config, sets)
    dry_run_exit(cfg, dry_run)
    from navcmpo.data.ingest import ingest_dataset

    t0 = time.perf_counter()
    summary = ingest_dataset(src, out, fmt, cfg, strict=strict, overwrite=overwrite, progress=not no_progress)
    typer.echo(
        f"wrote {summary['out']}: {summary['scenes']} scenes, {summary['episodes']} episodes, {summary['frames']} frames "
        f"in {time.perf_counter() - t0:.1f} s; skipped {summary['skipped_frames']} frames and "
        f"{summary['skipped_episodes']} episodes; {summary['depth_out_of_range']} depth pixels out of range set to 0"
    )
    for line in summary["damaged"][:20]:
        typer.echo(f"  damaged: {line}")
    if len(summary["damaged"]) > 20:
        typer.echo(f"  ... and {len(summary['damaged']) - 20} more damaged inputs")


@app.command("label")
@handle_errors
def label_command(
    path: Path = typer.Argument(..., help="The episodes store (PATH.zarr); the labels group is written inside it."),
    augment: Optional[int] = typer.Option(None, "--augment", "-a", help="Augmented trajectories per frame (labels.num_aug)."),
    workers: Optional[int] = typer.Option(None, "--workers", "-w", help="Processes (labels.workers)."),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
    preset: Optional[str] = PresetOpt,
    config: Optional[Path] = ConfigOpt,
    sets: Optional[list[str]] = SetOpt,
    dry_run: bool = DryRunOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """Add OPP labels, expert and augmented trajectories and critic scores to an episodes store."""
    import time

    cfg = resolve_config(preset, config, sets, {"labels": {"num_aug": augment, "workers": workers}})
    dry_run_exit(cfg, dry_run)
    from navcmpo.artifacts import open_subgroup
    from navcmpo.data.labels import label_store

    t0 = time.perf_counter()
    reused = label_store(path, cfg, overwrite=overwrite, progress=not no_progress)
    seconds = time.perf_counter() - t0
    attrs = dict(open_subgroup(path, "labels", "navcmpo.labels").attrs)
    source = f", {reused} of them taken from the parent store {attrs['reused']['path']}," if reused else ""
    rate = (attrs["frames"] - reused) / max(seconds, 1e-9)
    typer.echo(
        f"labelled {attrs['frames']} frames of {path}{source} in {seconds:.1f} s ({rate:.0f} frames/s); "
        f"A={attrs['num_aug']}, d_safe={attrs['d_safe']:.2f} m (robot {', '.join(attrs['robot'])}); "
        f"unsafe waypoints: expert {attrs['unsafe_expert_mean']:.3f}, augmented {attrs['unsafe_aug_mean']:.3f}"
    )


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
    for src in desc.get("scene_files") or []:
        opts = ", ".join(f"{k}={v}" for k, v in src["options"].items())
        typer.echo(f"{indent}  scene {src['scene']}: custom, file {src['file']}  sha256 {src['sha256'][:16]}  {opts}")
    rows = _array_rows(desc.get("arrays") or {})
    if rows:
        width = max(len(r[0]) for r in rows)
        for name, dtype, shape in rows:
            typer.echo(f"{indent}  {name.ljust(width)}  {dtype:>8}  {shape}")
    for sub in (desc.get("groups") or {}).values():
        _print_description(sub, indent + "  ")


def _array_rows(arrays: dict) -> list[tuple[str, str, str]]:
    """Sorted (name, dtype, shape) rows; numbered siblings (scenes/0/points, scenes/1/points, ...) as one row."""
    import re

    groups: dict[str, list[dict]] = {}
    for name, a in sorted(arrays.items()):
        groups.setdefault(re.sub(r"/\d+(/|$)", r"/*\1", name), []).append(a)
    rows = []
    for name, items in groups.items():
        dtype = ",".join(sorted({a["dtype"] for a in items}))
        if len(items) == 1:
            rows.append((name, dtype, "x".join(str(s) for s in items[0]["shape"]) or "scalar"))
            continue
        dims = list(zip(*[a["shape"] for a in items])) if len({a["ndim"] for a in items}) == 1 else []
        shape = "x".join(str(d[0]) if len(set(d)) == 1 else f"{min(d)}..{max(d)}" for d in dims) or "mixed"
        rows.append((name, dtype, f"{len(items)} arrays, {shape}"))
    return rows
