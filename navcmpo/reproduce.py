"""The paper's tables on the benchmark (issue 23): every method trained under one budget, the ablations and the
quality-latency sweeps, reported in results.md.

    run_reproduce(cfg, out, *, methods=None, budget="", command="", log=None, progress=None) -> dict (results.json)

The chain is the quickstart's (navcmpo.quickstart), run once per variant on one expert store:
  episodes.zarr                      data build + label (cfg.data), the same expert data for every variant
  ckpt_<variant>_r<k>/               each variant's Stage 1 (r0) and DAgger rounds at cfg.reproduce's sizes,
  agg_<variant>_r<k>.zarr            every round aggregating with the variant's own last checkpoint
  ckpt_<s2 variant>_<robot>/         reproduce.stage2: `train stage2` of navcmp's last checkpoint and its ablations
  eval_<cell>.h5/.json               one evaluation per distinct cell, all on cfg.eval's episodes (the Stage 2
                                     cells on stage2.robot's)
  profile.h5/.json                   planning latency of every learned cell (cfg.profile), one run
  fig_steps.png, fig_eta.png, fig_latency.png, results.json (navcmpo.reproduce v1), results.md
Variants: the methods (reproduce.methods) and, with reproduce.ablations and navcmp among them, navcmp-noopp
(stage1.opp off). Cells: each variant's last checkpoint planned by default, expert and straight; navcmp with
CGTR off and with K = 1; navcmp at each sweep point. Cells that plan identically share one evaluation (eta 0
is CGTR off exactly; the sweep point at navcmp's own steps with CGTR is navcmp's cell).
Every step is kept when its artifact is complete, so a killed run resumes where it stopped; a kept evaluation
made with other settings is refused in one line instead of being reported.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from navcmpo.errors import NavcmpoError
from navcmpo.quickstart import (adapt_eval_config, build_and_label, elapsed_log, evaluate_step, stage2_policy,
                                stage2_step, train_rounds)

RESULTS_KIND = "navcmpo.reproduce"
BUDGETS = {"quick": "default", "full": "paper"}  # budget -> the preset whose reproduce section sizes it
PLAN_KEYS = ("steps", "candidates", "cgtr", "eta")  # the plan settings a kept evaluation is checked against
NAVCMP = "navcmp"
NOOPP = "navcmp-noopp"
# (cell, variant, plan overrides, what it is) of the Stage 1 ablations, each paired against navcmp
ABLATIONS = ((NOOPP, NOOPP, {}, "without OPP (trained with stage1.opp off)"),
             ("navcmp-nocgtr", NAVCMP, {"cgtr": False}, "without CGTR (at eval)"),
             ("navcmp-k1", NAVCMP, {"candidates": 1}, "K = 1 candidate, no ranking (at eval)"))
# (Stage 2 run, its stage2 overrides, what it is): navcmpo is paired against navcmp, its ablations against it
STAGE2_RUNS = (("navcmpo", {}, "Stage 2 with the preset's settings"),
               ("navcmpo-nobc", {"bc": False}, "without BC regularisation"),
               ("navcmpo-nocritic", {"critic_update": False}, "without critic adaptation"))


@dataclass(frozen=True)
class Variant:
    """One trained chain: `method` with stage1.opp `opp` (None = the method's default)."""

    name: str
    method: str
    opp: bool | None = None


@dataclass
class Cell:
    """One evaluation: `policy` is a variant's last checkpoint (or a Stage 2 run's, or expert / straight) planned
    with `plan`; `owner` is the cell whose evaluation it shares (itself unless it plans identically to another)."""

    name: str
    policy: str
    plan: dict = field(default_factory=dict)
    robot: str | None = None  # None: cfg.eval.robot; else stage2.robot's episodes (adapt_eval_config)
    owner: str = ""
    learned: bool = True


def budget_preset(budget: str | None, preset: str | None) -> tuple[str, str]:
    """(preset, budget label) of --budget / --preset: quick is the default preset, full the paper preset; a
    preset alone is its own budget. An unknown budget, or a preset that contradicts the budget, is a one-line error."""
    if budget is not None and budget not in BUDGETS:
        raise NavcmpoError(f"--budget {budget!r}: unknown; valid: quick (the default preset, about 85 minutes on 2 "
                           "idle cores), full (the paper preset, for a GPU)")
    if budget is None:
        preset = preset or BUDGETS["quick"]
        return preset, {p: b for b, p in BUDGETS.items()}.get(preset, f"preset {preset}")
    if preset is not None and preset != BUDGETS[budget]:
        raise NavcmpoError(f"--budget {budget} is the {BUDGETS[budget]} preset; drop --preset {preset} or --budget")
    return BUDGETS[budget], budget


def check_methods(names) -> list[str]:
    """The methods of a comma list or sequence, repeats dropped; an unknown one or none is a one-line error."""
    from navcmpo.methods import METHODS

    if isinstance(names, str):
        names = names.split(",")
    names = list(dict.fromkeys(n.strip() for n in names if n.strip()))
    bad = [n for n in names if n not in METHODS]
    if bad or not names:
        raise NavcmpoError(f"--methods: unknown {', '.join(bad) or 'empty list'}; valid: {', '.join(METHODS)}")
    return names


def sized_config(cfg):
    """cfg with reproduce's training sizes (iters, rounds, round_iters) in stage1 / aggregate: every variant's recipe."""
    rp = cfg.reproduce
    s1 = {} if rp.iters is None else {"iters": rp.iters}
    agg = {k: v for k, v in (("rounds", rp.rounds), ("round_iters", rp.round_iters)) if v is not None}
    return cfg.model_copy(update={"stage1": cfg.stage1.model_copy(update=s1),
                                  "aggregate": cfg.aggregate.model_copy(update=agg)})


def plan_variants(cfg, methods: list[str]) -> list[Variant]:
    out = [Variant(m, m) for m in methods]
    if cfg.reproduce.ablations and NAVCMP in methods:
        out.append(Variant(NOOPP, NAVCMP, opp=False))
    return out


def variant_config(cfg, variant: Variant):
    """The chain config of `variant`: its method, and stage1.opp where it switches OPP."""
    s1 = cfg.stage1 if variant.opp is None else cfg.stage1.model_copy(update={"opp": variant.opp})
    return cfg.model_copy(update={"generator": cfg.generator.model_copy(update={"method": variant.method}),
                                  "stage1": s1})


def _sweep_cells(cfg, navcmp: str) -> tuple[list[Cell], dict]:
    """navcmp's sweep cells and {param: {values, series {label: [cell per value]}}} (navcmpo.eval.sweep's points)."""
    from navcmpo.eval.sweep import sweep_points

    cells, sweeps = [], {}
    for param, values in (("steps", cfg.reproduce.sweep_steps), ("eta", cfg.reproduce.sweep_eta)):
        if not values:
            continue
        xs = sorted(set(values))
        series: dict[str, list] = {}
        for point in sweep_points(param, xs, {}):
            cell = Cell(f"{NAVCMP}_{point.tag(param)}", navcmp, dict(point.plan))
            cells.append(cell)
            series.setdefault(point.label, []).append(cell.name)
        sweeps[param] = {"values": xs, "series": series}
    return cells, sweeps


def plan_cells(cfg, methods: list[str], ckpts: dict[str, str]) -> tuple[list[Cell], dict]:
    """Every Stage 1 cell and the tables {main, ablations, stage2 (empty), sweeps}; owners set (share_plans)."""
    cells = [Cell(m, ckpts[m]) for m in methods] + [Cell(r, r, learned=False) for r in ("expert", "straight")]
    tables: dict = {"main": [c.name for c in cells], "ablations": [], "stage2": [], "sweeps": {}}
    if NAVCMP in ckpts:
        if cfg.reproduce.ablations:
            for name, variant, plan, what in ABLATIONS:
                cells.append(Cell(name, ckpts[variant], dict(plan)))
                tables["ablations"].append([name, what])
        sweep, tables["sweeps"] = _sweep_cells(cfg, ckpts[NAVCMP])
        cells += sweep
    return share_plans(cells), tables


def stage2_cells(cfg, navcmp: str, stage2: dict[str, str]) -> tuple[list[Cell], list[list[str]]]:
    """The Stage 2 table's cells on stage2.robot (navcmp's checkpoint, then each Stage 2 run) and its rows."""
    robot = cfg.stage2.robot
    cells = [Cell(f"{NAVCMP}-{robot}", navcmp, robot=robot)]
    rows = [[cells[0].name, "Stage 1 (navcmp's last checkpoint)"]]
    for name, _, what in STAGE2_RUNS:
        cells.append(Cell(f"{name}-{robot}", stage2[name], robot=robot))
        rows.append([cells[-1].name, what])
    return share_plans(cells), rows


def share_plans(cells: list[Cell]) -> list[Cell]:
    """Set each cell's owner: the first cell that plans identically (same policy, robot and resolved plan)."""
    owners: dict[tuple, str] = {}
    for cell in cells:
        cell.owner = owners.setdefault(_plan_key(cell), cell.name)
    return cells


def _resolved(cell: Cell) -> dict:
    """The plan a learned cell runs: its overrides resolved on its checkpoint's config (as eval resolves them)."""
    from navcmpo.methods import resolve_plan
    from navcmpo.models.checkpoint import read_checkpoint_meta, stored_config

    return resolve_plan(stored_config(read_checkpoint_meta(cell.policy), cell.policy), **cell.plan)


def _plan_key(cell: Cell) -> tuple:
    """What decides a cell's episodes: its policy, robot and resolved plan."""
    if not cell.learned:
        return (cell.policy, cell.robot)
    res = _resolved(cell)
    refine = res["cgtr"] and res["eta"] > 0  # NavPolicy.plan skips a zero step: eta 0 plans as CGTR off
    return (str(Path(cell.policy).resolve()), cell.robot, res["steps"], res["candidates"], refine,
            res["eta"] if refine else None, res["delta"] if refine else None, res["fallback"], res["hold_turn"],
            res["guard"], (res["guard_margin"], res["nogoal_guard_margin"]) if res["guard"] else None)


def _chain_job(cfg_doc: dict, variant: Variant, episodes: str, out: str, lines) -> tuple[str, float]:
    """One variant's chain in a worker process (reproduce.workers > 1); returns (last checkpoint, seconds).
    Its log lines go to the queue `lines` (None: no log), which the parent relays to its own log."""
    from navcmpo.config import config_from_dict

    t0 = time.perf_counter()
    log = None if lines is None else (lambda text: lines.put(f"[{variant.name}] {text}"))
    ckpt = train_rounds(variant_config(config_from_dict(cfg_doc), variant), Path(episodes), Path(out), log,
                   name=variant.name)
    return str(ckpt), time.perf_counter() - t0


def _relay(lines, log) -> None:
    """Pass the workers' log lines to `log` until a None arrives."""
    while (text := lines.get()) is not None:
        log(text)


def _shared(cfg, workers: int):
    """cfg with the cores shared out among `workers` concurrent chains (threads and worker processes each)."""
    cores = os.cpu_count() or 1
    split = lambda n: max(1, (n or cores) // workers)  # noqa: E731
    return cfg.model_copy(update={
        "stage1": cfg.stage1.model_copy(update={"threads": split(cfg.stage1.threads)}),
        "aggregate": cfg.aggregate.model_copy(update={"workers": split(cfg.aggregate.workers)}),
        "labels": cfg.labels.model_copy(update={"workers": split(cfg.labels.workers)})})


def _train_variants(cfg, variants: list[Variant], episodes: Path, out: Path, log, times: dict) -> dict[str, str]:
    """Each variant's chain (one after another, or reproduce.workers at once); {variant: last checkpoint}."""
    workers = min(cfg.reproduce.workers, len(variants))
    if workers <= 1:
        ckpts = {}
        for v in variants:
            t0 = time.perf_counter()
            ckpts[v.name] = str(train_rounds(variant_config(cfg, v), episodes, out, log, name=v.name))
            times[f"train {v.name}"] = time.perf_counter() - t0
        return ckpts
    return _train_parallel(cfg, variants, episodes, out, log, times, workers)


def _train_parallel(cfg, variants: list[Variant], episodes: Path, out: Path, log, times: dict,
                    workers: int) -> dict[str, str]:
    """The chains in `workers` spawned processes, the cores shared out (_shared); their log lines relayed."""
    import multiprocessing as mp
    import threading
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")  # fresh interpreters: no inherited torch threads or PyBullet clients
    cores = os.cpu_count() or 1
    if log is not None:
        log(f"[reproduce] {len(variants)} chains, {workers} at a time, {max(1, cores // workers)} of the {cores} "
            "cores each" + ("; fewer cores than 2 a chain make each slower than one at a time" if cores < 2 * workers
                            else ""))
    doc, ckpts = _shared(cfg, workers).to_dict(), {}
    with ctx.Manager() as manager:  # a queue the spawned workers can reach: their lines reach this log
        lines = manager.Queue() if log is not None else None
        relay = threading.Thread(target=_relay, args=(lines, log), daemon=True) if lines is not None else None
        if relay is not None:
            relay.start()
        try:
            with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
                futures = {v.name: pool.submit(_chain_job, doc, v, str(episodes), str(out), lines) for v in variants}
                for name, future in futures.items():
                    ckpts[name], times[f"train {name} (parallel)"] = future.result()
        finally:
            if relay is not None:
                lines.put(None)
                relay.join()
    return ckpts


def _train_stage2(cfg, navcmp: str, out: Path, log, times: dict) -> dict[str, str]:
    """`train stage2` of navcmp's last checkpoint on stage2.robot with the preset's settings, and its ablations."""
    stage2 = {}
    for name, update, _ in STAGE2_RUNS:
        ckpt = out / f"ckpt_{name}_{cfg.stage2.robot}"
        t0 = time.perf_counter()
        stage2_step(cfg.model_copy(update={"stage2": cfg.stage2.model_copy(update=update)}), Path(navcmp), ckpt, log)
        times[f"train stage2 {name}"] = time.perf_counter() - t0
        stage2[name] = stage2_policy(ckpt)
    return stage2


def _expected(cfg, cell: Cell) -> dict:
    """What a kept evaluation of `cell` must have been made with."""
    ev = cfg.eval
    want = {"policy": str(Path(cell.policy).resolve()) if cell.learned else cell.policy, "robot": ev.robot,
            "seed": ev.seed, "families": list(ev.families), "episodes_per_family": ev.episodes}
    if cell.learned:
        want.update({k: v for k, v in _resolved(cell).items() if k in PLAN_KEYS})
    return want


def _found(summary: dict, cell: Cell) -> dict:
    s = summary["settings"]
    got = {"policy": str(Path(summary["policy"]).resolve()) if cell.learned else summary["policy"],
           "robot": summary["robot"], "seed": summary["seed"], "families": list(summary["families"]),
           "episodes_per_family": s.get("episodes_per_family")}
    if cell.learned:
        got.update({k: s.get(k) for k in PLAN_KEYS})
    return got


def _evaluate_cells(cfg, cells: list[Cell], out: Path, log, progress, times: dict) -> dict[str, dict]:
    """Evaluate every owner cell (kept where done, checked to match); {cell: summary} for all cells."""
    owners = [c for c in cells if c.owner == c.name]
    done: dict[str, dict] = {}
    for i, cell in enumerate(owners, 1):
        ecfg = cfg if cell.robot is None else adapt_eval_config(cfg)
        if log is not None:
            log(f"[reproduce] evaluation {i}/{len(owners)}: {cell.name}"
                + (f" ({', '.join(f'{k} {v}' for k, v in cell.plan.items())})" if cell.plan else ""))
        t0 = time.perf_counter()
        summary = evaluate_step(ecfg, cell.policy, cell.name, out, log, progress, cell.plan)
        times[f"eval {cell.name}"] = time.perf_counter() - t0
        want, got = _expected(ecfg, cell), _found(summary, cell)
        if want != got:
            diff = ", ".join(f"{k} {got[k]} (wanted {want[k]})" for k in want if want[k] != got[k])
            raise NavcmpoError(f"{out / f'eval_{cell.name}.json'} was made with other settings: {diff}; delete "
                               "it to evaluate again, or choose a new --out")
        done[cell.name] = summary
    return {c.name: done[c.owner] for c in cells}


def _profile(cfg, cells: list[Cell], out: Path, log) -> dict | None:
    """Planning latency of every learned owner cell in one run (kept when profile.json has the same cells)."""
    from navcmpo.artifacts import read_json
    from navcmpo.eval.profile import PROFILE_KIND, checkpoint_entry, profile_to_files

    learned = [c for c in cells if c.learned and c.owner == c.name]
    if not learned:
        return None
    h5, js = out / "profile.h5", out / "profile.json"
    if h5.exists() and js.exists():
        doc = read_json(js, PROFILE_KIND)
        if [p["name"] for p in doc["policies"]] == [c.name for c in learned]:
            if log is not None:
                log(f"[profile] {js} exists, kept")
            return doc
    if log is not None:
        log(f"[profile] {len(learned)} planners -> {h5}")
    return profile_to_files(cfg, lambda: [checkpoint_entry(cfg, c.policy, c.plan, c.name) for c in learned],
                            h5, js, overwrite=True)


def _comparisons(out: Path, cells: list[Cell], tables: dict) -> list[dict]:
    """Paired SR differences over the same episodes: navcmp - each other method and straight, each ablation - navcmp,
    navcmpo - navcmp and each Stage 2 ablation - navcmpo (on stage2.robot)."""
    from navcmpo.eval.metrics import paired_difference
    from navcmpo.eval.results import read_results

    by_name = {c.name: c for c in cells}
    pairs = [(NAVCMP, m) for m in tables["main"] if m not in (NAVCMP, "expert") and NAVCMP in by_name]
    pairs += [(name, NAVCMP) for name, _ in tables["ablations"]]
    s2 = [name for name, _ in tables["stage2"]]
    if s2:
        pairs += [(s2[1], s2[0])] + [(name, s2[1]) for name in s2[2:]]
    records: dict[str, list] = {}

    def of(name: str) -> list:
        owner = by_name[name].owner
        if owner not in records:
            records[owner] = read_results(out / f"eval_{owner}.h5")[0]
        return records[owner]

    return [{"a": a, "b": b, **paired_difference(of(a), of(b))} for a, b in pairs]


def source_commit() -> str:
    """The git commit of the navcmpo source that ran (with '+changes' when the tree has uncommitted edits)."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    return head + (" +changes" if dirty else "")


def machine() -> dict:
    """The machine the run measured on: platform, CPU model, cores, torch, GPU (if any)."""
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {"platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count() or 1, "torch": torch.__version__,
            "python": platform.python_version(), "gpu": gpu}


def recipe(cfg, methods: list[str]) -> dict:
    """The budget in numbers: what every variant trained on and how long, and the episodes every cell ran."""
    d, agg, ev = cfg.data, cfg.aggregate, cfg.eval
    return {"expert_episodes": len(d.families) * d.num_scenes * d.episodes_per_scene, "iters": cfg.stage1.iters,
            "rounds": agg.rounds, "round_episodes": agg.episodes, "round_iters": agg.round_iters or cfg.stage1.iters,
            "beta": agg.beta, "beta_decay": agg.beta_decay, "eval_families": list(ev.families),
            "eval_episodes_per_family": ev.episodes, "eval_seed": ev.seed, "robot": ev.robot, "methods": methods,
            "stage2_robot": cfg.stage2.robot if cfg.reproduce.stage2 else None,
            "stage2_iters": cfg.stage2.iters if cfg.reproduce.stage2 else None}


def run_reproduce(cfg, out: str | Path, *, methods=None, budget: str = "", command: str = "",
                  log: Callable[[str], None] | None = None, progress=None) -> dict:
    """Run (or resume) every step for the tables; write results.json, the figures and results.md; return the
    results document. `methods` (default reproduce.methods) are the main table's; `budget` and `command` are
    recorded as given."""
    from navcmpo.artifacts import stamp, write_json
    from navcmpo.eval.reproduce_report import write_figures, write_markdown

    t0 = time.perf_counter()
    log = elapsed_log(log, t0)
    methods = check_methods(cfg.reproduce.methods if methods is None else methods)
    if cfg.scene_files.paths:
        raise NavcmpoError("reproduce runs the procedural benchmark; drop scene_files.paths (use `navcmpo "
                           "quickstart --scene-file` for buildings from files)")
    cfg = sized_config(cfg)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    episodes = out / "episodes.zarr"
    build_and_label(cfg, episodes, log)
    times["data build + label"] = time.perf_counter() - t0
    if NAVCMP not in methods and log is not None:
        log("[reproduce] navcmp is not among the methods: no ablations, sweeps or Stage 2 rows")
    ckpts = _train_variants(cfg, plan_variants(cfg, methods), episodes, out, log, times)
    cells, tables = plan_cells(cfg, methods, ckpts)
    summaries = _evaluate_cells(cfg, cells, out, log, progress, times)
    if cfg.reproduce.stage2 and NAVCMP in ckpts:  # after the Stage 1 tables: Stage 2 runs are the long part
        more, tables["stage2"] = stage2_cells(cfg, ckpts[NAVCMP], _train_stage2(cfg, ckpts[NAVCMP], out, log, times))
        summaries.update(_evaluate_cells(cfg, more, out, log, progress, times))
        cells += more
    t1 = time.perf_counter()
    profile = _profile(cfg, cells, out, log)
    times["profile"] = time.perf_counter() - t1
    doc = {**stamp(RESULTS_KIND), "budget": budget or f"preset {cfg.preset}", "preset": cfg.preset,
           "command": command, "commit": source_commit(), "machine": machine(), "recipe": recipe(cfg, methods),
           "minutes": (time.perf_counter() - t0) / 60.0,
           "cells": {c.name: {"file": f"eval_{c.owner}.h5", "owner": c.owner, "policy": c.policy, "plan": c.plan,
                              "robot": c.robot, "learned": c.learned, "summary": summaries[c.name]} for c in cells},
           "tables": tables, "comparisons": _comparisons(out, cells, tables), "profile": profile,
           "seconds": times, "figures": {}}
    doc["figures"] = write_figures(out, doc)
    write_json(out / "results.json", doc, overwrite=True)
    write_markdown(out / "results.md", doc)
    if log is not None:
        log(f"[reproduce] tables in {out / 'results.md'}")
    return doc
