"""The quickstart's report: DIR/report.md and its figures, PNGs in DIR/report/, from what the chain wrote.

    write_report(dir) -> DIR/report.md      (`navcmpo report DIR`; `navcmpo quickstart` ends with it)

Sections, each left out where its artifacts are absent:
- the results table of results.json (the one the quickstart prints);
- the learning curve of each trained method's DAgger rounds: the SR of the episodes each checkpoint drove
  in the training scenes (round k's on-policy episodes in agg_<method>_r<k>.zarr, driven by checkpoint
  k-1), the last checkpoint's benchmark SR, and the Stage 1 loss of every round (ckpt_*/metrics.jsonl);
- maps of a success and a failure per family: the first trained method's benchmark episodes
  (eval_<method>.h5), with expert's and straight's paths of the same episode;
- the go2 pair (navcmp-<robot> against navcmpo-<robot>): both rows, their paired difference and the
  Stage 2 curves of ckpt_navcmpo_<robot>;
- the planning latency breakdown of profile.json.
Links are relative, so the directory reads on any Git host.
"""

from __future__ import annotations

import json
from pathlib import Path

from navcmpo.errors import NavcmpoError

REPORT = "report.md"
FIGURES = "report"  # the folder of its PNGs, beside report.md
REFERENCE_POLICIES = ("expert", "straight")


def write_report(directory: str | Path) -> Path:
    """(Re)write DIR/report.md and DIR/report/*.png from a quickstart directory's artifacts."""
    from navcmpo.artifacts import read_json

    d = Path(directory)
    if not (d / "results.json").is_file():
        raise NavcmpoError(f"{d} has no results.json; give a directory written by `navcmpo quickstart`")
    results = read_json(d / "results.json", "navcmpo.quickstart")
    figures = d / FIGURES
    figures.mkdir(exist_ok=True)
    for old in figures.glob("*.png"):  # a figure of an earlier report whose episode is no longer chosen
        old.unlink()
    methods = _trained_methods(d, results)
    lines = [f"# Quickstart report: {d.name}", "",
             f"Preset `{results.get('preset')}`; {results.get('minutes', 0.0):.1f} minutes in the run that wrote "
             "results.json. Rewrite this page with `navcmpo report DIR`.", ""]
    lines += _results_section(results)
    for method in methods:
        lines += _rounds_section(d, method, results["summaries"].get(method))
    if methods:
        lines += _maps_section(d, methods[0])
    lines += _given_goal_sections(results)
    lines += _exploration_section(d, results)
    lines += _adaptation_section(d, results["summaries"])
    if results.get("profile"):
        lines += _latency_section(d, results["profile"])
    path = d / REPORT
    path.write_text("\n".join(lines).rstrip() + "\n")
    return path


def _trained_methods(d: Path, results: dict) -> list[str]:
    """The summaries' names that are methods trained in `d` (a ckpt_<name>_r0 directory, or r1 where round 0
    was an --init checkpoint), in results order."""
    return [name for name in results["summaries"] if any((d / f"ckpt_{name}_r{k}").is_dir() for k in (0, 1))]


def _rel(d: Path, path: Path) -> str:
    return path.relative_to(d).as_posix()


def _md_table(header: list[str], rows: list[list]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return out + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows] + [""]


def _results_section(results: dict) -> list[str]:
    from navcmpo.eval.results import table_rows

    summaries = {n: s for n, s in results["summaries"].items() if s.get("task", "pointgoal") == "pointgoal"}
    header, rows = table_rows([{**s, "label": name} for name, s in summaries.items()])
    return ["## Results", "", *_md_table(header, rows),
            "SR / SPL in % per scene family and their mean; SR 95% CI: Wilson interval of the pooled SR; Stuck: "
            "episodes that ended stuck; Inference: median planning time per step (ms).", ""]


GIVEN_GOAL_SECTIONS = {  # task: (heading, what each episode's goal is given as)
    "imagegoal": ("Image goals", "the image the robot's camera sees standing at it, facing the way the expert "
                  "arrives (no point goal); columns as above. random-turn cannot read the image."),
    "pixelgoal": ("Pixel goals", "where it lies on the floor in each frame, at the image's edge when out of view "
                  "(no point goal); columns as above. random-turn cannot read the pixel."),
}


def _given_goal_sections(results: dict) -> list[str]:
    """The image- and pixel-goal tasks' tables (summaries named NAME-imagegoal, NAME-pixelgoal): the point-goal
    episodes, each goal given another way."""
    from navcmpo.eval.results import table_rows

    lines = []
    for task, (heading, given) in GIVEN_GOAL_SECTIONS.items():
        summaries = {n: s for n, s in results["summaries"].items() if s.get("task") == task}
        if summaries:
            header, rows = table_rows([{**s, "label": name} for name, s in summaries.items()])
            lines += [f"## {heading}", "", *_md_table(header, rows), f"The benchmark's episodes, each goal given as {given}", ""]
    return lines


def _exploration_section(d: Path, results: dict) -> list[str]:
    """The no-goal task's table (summaries named NAME-nogoal) and each policy's area against straight's on the
    same starts."""
    from navcmpo.eval.metrics import paired_ratio
    from navcmpo.eval.results import table_rows

    summaries = {n: s for n, s in results["summaries"].items() if s.get("task") == "nogoal"}
    if not summaries:
        return []
    header, rows = table_rows([{**s, "label": name} for name, s in summaries.items()])
    out = ["## No goal: exploration", "", *_md_table(header, rows),
           "The benchmark's starts without their goals, until the first contact, stuck or the time limit: mean "
           "time survived (s) and area explored (m2, the 0.1 m cells the depth camera saw), each with its 95% "
           "t-interval.", ""]
    straight, _ = _eval_records(d, "straight-nogoal")
    for name in summaries:
        if name == "straight-nogoal" or straight is None:
            continue
        records, _ = _eval_records(d, name)
        if records is not None:
            p = paired_ratio(records, straight)
            out += [f"{name}: area {p['mean_a']:.1f} m2 against straight's {p['mean_b']:.1f} ({p['ratio']:.2f}x); "
                    f"paired difference {p['diff']:+.1f} m2 [{p['lo']:+.1f}, {p['hi']:+.1f}] over {p['n']} starts.", ""]
    return out


# ---------------------------------------------------------------- the DAgger rounds

def _rounds(d: Path, method: str) -> list[dict]:
    """One dict per round k of `method`: its checkpoint, store, iterations, loss curve and the SR of the
    episodes it added (driven by checkpoint k-1)."""
    import numpy as np

    from navcmpo.artifacts import open_zarr
    from navcmpo.models.checkpoint import metrics_path, trained_iterations

    rounds, done, prev_episodes = [], 0, None
    k = 0
    if not (d / f"ckpt_{method}_r0").is_dir() and (d / "episodes.zarr").exists():  # round 0 was --init
        k, prev_episodes = 1, open_zarr(d / "episodes.zarr", "navcmpo.episodes")["episodes"]["success"].shape[0]
    while (d / f"ckpt_{method}_r{k}").is_dir():
        ckpt = d / f"ckpt_{method}_r{k}"
        store = d / ("episodes.zarr" if k == 0 else f"agg_{method}_r{k}.zarr")
        row = {"round": k, "checkpoint": ckpt.name, "store": store.name, "episodes": None, "driven": 0,
               "driven_sr": None, "beta": None, "iters": trained_iterations(ckpt) or 0, "loss": []}
        if store.exists():
            ep = open_zarr(store, "navcmpo.episodes")["episodes"]
            success = np.asarray(ep["success"][:], dtype=bool)
            row["episodes"] = len(success)
            if k > 0 and prev_episodes is not None:
                new = slice(prev_episodes, len(success))  # an aggregated store appends to its source's episodes
                row["driven"] = len(success) - prev_episodes
                if row["driven"]:
                    row["driven_sr"] = float(success[new].mean())
                    row["beta"] = float(np.asarray(ep["beta"][:])[new].mean())
            prev_episodes = len(success)
        metrics = metrics_path(ckpt)
        if metrics.is_file():
            logged = [json.loads(ln) for ln in metrics.read_text().splitlines() if ln.strip()]
            row["loss"] = [(done + r["iter"], r["loss"]) for r in logged if "loss" in r]
        done += row["iters"]
        rounds.append(row)
        k += 1
    return rounds


def _rounds_section(d: Path, method: str, summary: dict | None) -> list[str]:
    from navcmpo.eval.plots import plot_rounds

    rounds = _rounds(d, method)
    if not rounds:
        return []
    bench = (rounds[-1]["round"], summary["average"]["sr"]) if summary else None
    png = plot_rounds(d / FIGURES / f"rounds_{method}.png", rounds, bench)
    rows = []
    for r in rounds:
        driven = (f"{r['driven']} episode{'s' if r['driven'] != 1 else ''}, SR {100 * r['driven_sr']:.1f}%"
                  + (f" (the expert drives {100 * r['beta']:.0f}% of steps)" if r["beta"] else "")
                  if r["driven_sr"] is not None else "-")
        last = f"{r['loss'][-1][1]:.3f}" if r["loss"] else "-"
        rows.append([r["round"], f"`{r['checkpoint']}`", f"`{r['store']}`", r["episodes"] or "-", driven,
                     r["iters"], last])
    out = [f"## Learning curve of the {method} DAgger rounds", "",
           f"![{method} rounds]({_rel(d, png)})", "",
           *_md_table(["round", "checkpoint", "trained on", "episodes", "added by the previous checkpoint",
                       "iterations", "last loss"], rows)]
    out += [f"Round k's store adds the episodes checkpoint k-1 drove in the training scenes, labelled by the "
            f"expert; their SR is the left curve."
            + (f" The last checkpoint scores {100 * summary['average']['sr']:.1f}% on the benchmark's "
               f"{summary['average']['episodes']} test episodes." if summary else ""), ""]
    return out


# ---------------------------------------------------------------- episode maps

def _eval_records(d: Path, name: str):
    from navcmpo.eval.results import read_results

    path = d / f"eval_{name}.h5"
    if not path.is_file():
        return None, None
    records, attrs = read_results(path)
    for i, r in enumerate(records):  # records are stored in episode-index order
        r["index"] = i
    return records, attrs


def _maps_section(d: Path, method: str) -> list[str]:
    from navcmpo.config import config_from_dict
    from navcmpo.eval.metrics import same_episodes
    from navcmpo.eval.plots import plot_results_maps
    from navcmpo.config import FAMILIES

    records, attrs = _eval_records(d, method)
    if records is None:
        return []
    cfg = config_from_dict(attrs["config"])
    others = {}
    for name in REFERENCE_POLICIES:
        recs, _ = _eval_records(d, name)
        if recs is not None and same_episodes(recs, records):
            others[name] = recs
    rows = []
    for family in [f for f in attrs["families"] if f in FAMILIES]:  # scenes from files have no generator
        mine = [r for r in records if r["family"] == family]
        picks = [next((r for r in mine if r["success"]), None), next((r for r in mine if not r["success"]), None)]
        cells = [family]
        for pick in picks:
            if pick is None:
                cells.append("none in this run")
                continue
            (png,) = plot_results_maps(d / FIGURES, {method: [pick], **others}, cfg, attrs["robot"])
            cells.append(f"![episode {pick['index']}]({_rel(d, png)})<br>episode {pick['index']}: "
                         f"{pick['termination']}, {pick['geodesic_length']:.1f} m geodesic, SPL {pick['spl']:.2f}")
        rows.append(cells)
    if not rows:
        return []
    drawn = ", ".join([method, *others])
    return [f"## Episodes: a success and a failure per family ({method})", "",
            f"Top-down maps of the benchmark episodes in `eval_{method}.h5`: the driven paths of {drawn}, "
            "the shortest path dashed, the start (circle) and the goal (star).", "",
            *_md_table(["family", "success", "failure"], rows)]


# ---------------------------------------------------------------- Stage 2 on another robot

def _adaptation_section(d: Path, summaries: dict) -> list[str]:
    from navcmpo.eval.metrics import paired_difference, same_episodes
    from navcmpo.eval.plots import plot_stage2_curves
    from navcmpo.eval.results import table_rows

    out = []
    for name in summaries:
        robot = name[len("navcmp-"):] if name.startswith("navcmp-") else None
        if not robot or f"navcmpo-{robot}" not in summaries:
            continue
        pair = [f"navcmp-{robot}", f"navcmpo-{robot}"]
        header, rows = table_rows([{**summaries[n], "label": n} for n in pair])
        out += [f"## {robot}: Stage 1 against its Stage 2 fine-tune", "", *_md_table(header, rows)]
        (before, _), (after, _) = _eval_records(d, pair[0]), _eval_records(d, pair[1])
        p = (paired_difference(after, before) if before is not None and after is not None and same_episodes(after, before)
             else None)
        if p is not None:
            out += [f"Paired over the same {p['n']} episodes: {100 * p['diff']:+.1f} points, 95% interval "
                    f"[{100 * p['lo']:+.1f}, {100 * p['hi']:+.1f}] (Newcombe); only after Stage 2 {p['only_a']}, "
                    f"only before {p['only_b']}, both {p['both']}, neither {p['neither']}.", ""]
        curves = plot_stage2_curves(d / FIGURES, d / f"ckpt_navcmpo_{robot}")
        if curves is not None:
            named = curves.with_name(f"stage2_{robot}.png")
            curves.replace(named)
            out += [f"![Stage 2 on {robot}]({_rel(d, named)})", "",
                    f"Stage 2's curves (`ckpt_navcmpo_{robot}/metrics.jsonl`): reward and episode return per PPO "
                    "iteration, SR of the training episodes that finished and of the validation episodes.", ""]
    return out


# ---------------------------------------------------------------- latency

def _latency_section(d: Path, profile: dict) -> list[str]:
    from navcmpo.eval.plots import LATENCY_PARTS, plot_latency

    policies = profile["policies"]
    png = plot_latency(d / FIGURES / "latency.png", policies)
    rows = [[f"`{p['name']}`", p["method"], p["steps"], p["candidates"], "on" if p["cgtr"] else "off",
             f"{p['median_ms']:.1f} ({p['p10_ms']:.1f}-{p['p90_ms']:.1f})",
             *[f"{p['breakdown_ms'].get(k, 0.0):.1f}" for k in LATENCY_PARTS], f"{p['ratio_to_first']:.2f}"]
            for p in policies]
    return ["## Planning latency", "", f"![latency]({_rel(d, png)})", "",
            *_md_table(["policy", "method", "steps", "K", "CGTR", "median ms (p10-p90)",
                        *[f"{k} ms" for k in LATENCY_PARTS], "ratio"], rows),
            f"One planning step at batch 1 on {profile.get('device_name', profile.get('device'))} with "
            f"{profile.get('threads')} thread(s), {profile.get('repeats')} repeats; the parts are medians of "
            "their own, so they need not add up to the median; ratio: against the first policy.", ""]
