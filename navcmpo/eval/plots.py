"""Figures (PNG, matplotlib Agg): top-down episode maps and the sweep curves.

- episode map: occupancy grid, the driven path of each policy in its own
  colour, the geodesic shortest path dashed, start and goal (the paper's
  trajectory figure);
- sweep: SR (and SPL) versus a planner setting, one curve per variant
  (the paper's steps-with/without-CGTR and eta figures);
- quality-latency: SR against planning latency, one point per method;
- Stage 2 curves: reward and success rate per PPO iteration from a
  checkpoint's metrics.jsonl (the paper's reward figure);
- the quickstart report's figures: the DAgger rounds' learning curve and the
  planning latency breakdown (navcmpo.eval.report).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:cyan")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def grid_extent(shape: tuple[int, int], origin, resolution: float) -> tuple[float, float, float, float]:
    """imshow extent (xmin, xmax, ymin, ymax) of an (H,W) grid whose cell (0,0) is centred at `origin`.

    Row index = y, column index = x (NavEnv's grids); drawn with origin='lower'.
    """
    h, w = shape
    x0, y0 = float(origin[0]) - resolution / 2, float(origin[1]) - resolution / 2
    return (x0, x0 + w * resolution, y0, y0 + h * resolution)


def plot_episode_map(out: str | Path, occupancy: np.ndarray, origin, resolution: float, paths: dict[str, np.ndarray],
                     start, goal, *, reference: np.ndarray | None = None, title: str = "",
                     success: dict[str, bool] | None = None) -> Path:
    """One episode's top-down map; paths = {policy label: (P,2+) world}. Returns the PNG path."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 5), dpi=110)
    ax.imshow(np.asarray(occupancy, dtype=float), origin="lower", cmap="Greys", vmin=0, vmax=1.4,
              extent=grid_extent(np.shape(occupancy), origin, resolution), interpolation="nearest")
    if reference is not None and len(reference):
        ax.plot(reference[:, 0], reference[:, 1], "k--", lw=1.0, label="shortest path")
    for (label, path), colour in zip(paths.items(), COLOURS * 4):
        path = np.asarray(path)
        mark = "" if success is None else (" (ok)" if success.get(label) else " (fail)")
        ax.plot(path[:, 0], path[:, 1], color=colour, lw=1.8, label=f"{label}{mark}")
    ax.plot(start[0], start[1], "o", color="tab:green", ms=8, mec="k", label="start")
    if goal is not None:  # None: an episode of the no-goal task
        ax.plot(goal[0], goal[1], "*", color="gold", ms=14, mec="k", label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    return _save(fig, plt, out)


def plot_sweep(out: str | Path, xs: list[float], series: dict[str, list[float]], *, xlabel: str,
               ylabel: str = "SR (%)", title: str = "", latency: dict[str, list[float]] | None = None) -> Path:
    """Curves of a rate (in [0,1], drawn in %) versus a setting, one per label; with `latency`
    ({label: ms per planning step}) a second panel of inference time, as the paper's steps figure."""
    plt = _pyplot()
    panels = 2 if latency else 1
    fig, axes = plt.subplots(1, panels, figsize=(5 * panels, 3.6), dpi=110, squeeze=False)
    _curves(axes[0, 0], xs, {k: 100 * np.asarray(v, dtype=float) for k, v in series.items()}, xlabel, ylabel)
    axes[0, 0].set_ylim(-2, 102)
    if latency:
        _curves(axes[0, 1], xs, {k: np.asarray(v, dtype=float) for k, v in latency.items()}, xlabel, "inference (ms)")
    fig.suptitle(title, fontsize=9)
    return _save(fig, plt, out)


def plot_quality_latency(out: str | Path, points: list[dict], curves: dict[str, list[tuple[float, float]]] | None = None,
                         *, title: str = "") -> Path:
    """SR against planning latency: one marker per point {label, ms, sr, ci (lo, hi)} with its SR interval as an
    error bar (rates in [0,1], drawn in %), and `curves` {label: [(ms, sr), ...]} as dashed lines (a sweep)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=110)
    for (label, line), colour in zip((curves or {}).items(), COLOURS[::-1] * 4):
        line = sorted(line)
        ax.plot([m for m, _ in line], [100 * r for _, r in line], "--", color=colour, alpha=0.6, label=label)
    for point, colour in zip(points, COLOURS * 4):
        lo, hi = point["ci"]
        err = [[100 * (point["sr"] - lo)], [100 * (hi - point["sr"])]]
        ax.errorbar([point["ms"]], [100 * point["sr"]], yerr=err, fmt="o", color=colour, capsize=3, label=point["label"])
    ax.set_xlabel("planning latency (ms, profile)")
    ax.set_ylabel("SR (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(title, fontsize=9)
    return _save(fig, plt, out)


def _curves(ax, xs, series: dict, xlabel: str, ylabel: str) -> None:
    for (label, ys), colour in zip(series.items(), COLOURS * 4):
        ax.plot(xs, ys, "o-", color=colour, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_xticks(xs)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _save(fig, plt, out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_results_maps(out_dir: str | Path, runs: dict[str, list[dict]], cfg, robot: str, *,
                      limit: int | None = None, scenes: dict | None = None) -> list[Path]:
    """A map per episode of the first run, overlaying every run's driven path of the same episode.

    runs = {label: records}; runs are matched by start/goal, so they must come
    from the same episode set (same families, episodes, seed, robot).
    scenes: {(family, scene): SceneSpec JSON} of scenes that are not generated (files), drawn from their spec.
    """
    from navcmpo.sim.scenes import SceneSpec

    from navcmpo.sim.expert import plan_path
    from navcmpo.sim.mesh_scenes import scene_geometry
    from navcmpo.sim.robots import get_robot
    from navcmpo.sim.scenes import generate_scene

    radius = get_robot(robot).radius
    labels = list(runs)
    first = runs[labels[0]][: limit or None]
    cache: dict[tuple, object] = {}
    written = []
    for rec in first:
        key = (rec["family"], int(rec["scene"]))
        if key not in cache:
            spec = SceneSpec.from_json(scenes[key]) if scenes and key in scenes else generate_scene(*key)
            cache = {key: scene_geometry(spec, resolution=cfg.sim.grid_resolution)}
        geometry = cache[key]
        nogoal = "area_m2" in rec  # the no-goal task: no goal, no shortest path; each path says how it ended
        paths, ok = {}, {}
        for label in labels:
            match = _matching(runs[label], rec)
            if match is not None and nogoal:
                label = (f"{label} ({match['termination']} at {match['time_s']:.0f} s, "
                         f"{match.get('area_m2', 0.0):.0f} m2 seen)")
            if match is not None:
                paths[label], ok[label] = np.asarray(match["path"]), bool(match["success"])
        reference = None if nogoal else plan_path(geometry, np.asarray(rec["start"])[:2],
                                                  np.asarray(rec["goal"])[:2], radius, cfg.sim.expert_margin)
        name = rec.get("scene_name") or f"scene {rec['scene']}"
        title = (f"{rec['family']} {name} episode {rec['index']}  "
                 + ("no goal" if nogoal else f"geodesic {rec['geodesic_length']:.1f} m"))
        out = Path(out_dir) / f"episode_{int(rec['index']):04d}_{rec['family']}.png"
        written.append(plot_episode_map(out, geometry.occupancy, geometry.origin, geometry.resolution, paths,
                                        rec["start"], None if nogoal else rec["goal"], reference=reference,
                                        title=title, success=None if nogoal else ok))
    return written


def _matching(records: list[dict], rec: dict) -> dict | None:
    for r in records:
        if (r["family"] == rec["family"] and np.allclose(r["start"], rec["start"], atol=1e-6)
                and np.allclose(r["goal"], rec["goal"], atol=1e-6)):
            return r
    return None


def plot_run_maps(out_dir: str | Path, result, others: list[str | Path] = (), *, limit: int | None = None) -> list[Path]:
    """Episode maps of a BenchmarkResult, overlaying the paths of other results files of the same episodes."""
    from navcmpo.eval.results import read_results

    runs = {result.meta["method"] or result.meta["policy"]: result.records}
    for path in others:
        records, attrs = read_results(path)
        label = attrs.get("method") or attrs["policy"]
        runs[label if label not in runs else f"{label} ({Path(path).stem})"] = records
    return plot_results_maps(out_dir, runs, result.env_config, result.meta["robot"], limit=limit,
                             scenes=result.meta.get("scene_specs"))


def plot_stage2_curves(out_dir: str | Path, checkpoint: str | Path) -> Path | None:
    """`stage2_curves.png` (reward per step and mean episode return; success rate) of a Stage 2
    checkpoint's metrics.jsonl; None when `checkpoint` is no Stage 2 run."""
    import json

    metrics = Path(checkpoint) / "metrics.jsonl"
    rows = [json.loads(ln) for ln in metrics.read_text().splitlines() if ln.strip()] if metrics.is_file() else []
    checks = [r for r in rows if "val_success_rate" in r]  # validation rows (stage2.val_every)
    rows = [r for r in rows if "episode_return" in r]
    if not rows:
        return None
    plt = _pyplot()
    it = [r["iter"] for r in rows]
    val = lambda key: np.array([np.nan if r.get(key) is None else r[key] for r in rows], dtype=float)  # noqa: E731
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6), dpi=110)
    a.plot(it, val("episode_return"), "o-", color=COLOURS[0], label="episode return")
    a.plot(it, val("reward"), "-", color=COLOURS[1],
           label="reward per step")
    a.set_xlabel("PPO iteration")
    a.set_ylabel("reward")
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    b.plot(it, 100 * val("success_rate"), "o-", color=COLOURS[2], label="finished training episodes")
    if checks:
        b.plot([r["iter"] for r in checks], [100 * r["val_success_rate"] for r in checks], "s-", color=COLOURS[3],
               label="validation episodes (as eval plans)")
        b.legend(fontsize=8)
    b.set_xlabel("PPO iteration")
    b.set_ylabel("SR (%)")
    b.set_ylim(-2, 102)
    b.grid(alpha=0.3)
    fig.suptitle(f"Stage 2: {Path(checkpoint).name}", fontsize=9)
    return _save(fig, plt, Path(out_dir) / "stage2_curves.png")


def plot_rounds(out: str | Path, rounds: list[dict], benchmark: tuple[int, float] | None = None) -> Path:
    """The DAgger rounds' learning curve: SR of the episodes each checkpoint drove in the training scenes
    (round k's on-policy episodes, driven by checkpoint k-1) and, with `benchmark` = (round, SR), the last
    checkpoint's benchmark SR; beside it the Stage 1 loss over the iterations of the whole chain.

    rounds = [{"round", "driven_sr" (None for none), "beta", "loss": [(iteration of the chain, loss)]}]."""
    plt = _pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6), dpi=110)
    driven = [(r["round"] - 1, r["driven_sr"], r["beta"]) for r in rounds if r.get("driven_sr") is not None]
    if driven:
        a.plot([d[0] for d in driven], [100 * d[1] for d in driven], "o-", color=COLOURS[1],
               label="episodes it drove in training scenes")
        for x, sr, beta in driven:
            if beta:
                a.annotate(f"expert drives {100 * beta:.0f}% of steps", (x, 100 * sr), fontsize=7,
                           textcoords="offset points", xytext=(4, -12))
    if benchmark is not None:
        a.plot([benchmark[0]], [100 * benchmark[1]], "s", color=COLOURS[0], ms=8, label="benchmark (test scenes)")
    a.set_xlabel("checkpoint (DAgger round)")
    a.set_ylabel("SR (%)")
    a.set_xticks([r["round"] for r in rounds])
    a.set_ylim(-2, 102)
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    for r, colour in zip(rounds, COLOURS * 4):
        if r["loss"]:
            its, loss = zip(*r["loss"])
            b.plot(its, loss, "-", color=colour, lw=1.2, label=f"round {r['round']}")
    b.set_xlabel("Stage 1 iteration (the chain's)")
    b.set_ylabel("training loss")
    b.grid(alpha=0.3)
    b.legend(fontsize=7)
    fig.suptitle("DAgger rounds", fontsize=9)
    return _save(fig, plt, out)


LATENCY_PARTS = ("encode", "generate", "cgtr", "rank")


def plot_latency(out: str | Path, policies: list[dict]) -> Path:
    """Stacked bars of the planning step's parts (profile.json's breakdown_ms), one bar per policy."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 1.2 + 0.6 * len(policies)), dpi=110)
    names = [f"{Path(p['name']).name} ({p['steps']} steps)" for p in policies]
    left = np.zeros(len(policies))
    for part, colour in zip(LATENCY_PARTS, COLOURS):
        ms = np.array([p["breakdown_ms"].get(part, 0.0) for p in policies], dtype=float)
        ax.barh(names, ms, left=left, color=colour, label=part)
        left += ms
    for y, p in enumerate(policies):
        ax.text(left[y], y, f"  median {p['median_ms']:.1f} ms", va="center", fontsize=8)
    ax.set_xlim(0, left.max() * 1.35 if len(left) else 1)
    ax.invert_yaxis()
    ax.set_xlabel("ms per planning step (medians of the parts)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the bars, never over them
    return _save(fig, plt, out)
