"""Sweeps of one planner setting (the paper's steps and eta figures).

`steps=1,2,5,10` runs every value with and without CGTR (SR versus steps,
two curves); `eta=0,0.2,...` runs every value with CGTR on (SR versus eta).
Every setting is a full benchmark run on the same episode set.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from navcmpo.errors import NavcmpoError

SWEEPABLE = {"steps": int, "eta": float}


@dataclass(frozen=True)
class SweepPoint:
    """One setting of a sweep: its curve label, x value and NavPolicy.plan overrides."""

    label: str
    value: float
    plan: dict

    def tag(self, param: str) -> str:
        """File-name tag, e.g. steps5_cgtr, eta0.4."""
        base = f"{param}{self.value:g}"
        return f"{base}_{'cgtr' if self.plan.get('cgtr') else 'nocgtr'}" if param == "steps" else base


def parse_sweep(text: str) -> tuple[str, list]:
    """'steps=1,2,5,10' -> ('steps', [1, 2, 5, 10]); a bad spec is a one-line error."""
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep or name not in SWEEPABLE:
        raise NavcmpoError(f"--sweep {text!r}: write steps=1,2,5,10 or eta=0,0.2,0.4 (sweepable: {', '.join(SWEEPABLE)})")
    try:
        values = [SWEEPABLE[name](v) for v in raw.split(",") if v.strip()]
    except ValueError as exc:
        raise NavcmpoError(f"--sweep {text!r}: values must be {SWEEPABLE[name].__name__}s separated by commas") from exc
    if not values or (name == "steps" and min(values) < 1) or (name == "eta" and min(values) < 0):
        raise NavcmpoError(f"--sweep {text!r}: give at least one value; steps >= 1, eta >= 0")
    return name, values


def sweep_points(param: str, values: list, base_plan: dict) -> list[SweepPoint]:
    """The runs of a sweep; base_plan = the other CLI overrides (candidates, ...)."""
    if param == "steps":
        return [SweepPoint(label, v, {**base_plan, "steps": int(v), "cgtr": cgtr})
                for label, cgtr in (("with CGTR", True), ("w/o CGTR", False)) for v in values]
    return [SweepPoint("CGTR", v, {**base_plan, "eta": float(v), "cgtr": True}) for v in values]


def sweep_series(param: str, points: list[SweepPoint], summaries: list[dict], key: str = "sr") -> tuple[list, dict]:
    """x values and {label: [average metric per x]} for plot_sweep."""
    xs = sorted({p.value for p in points})
    series: dict[str, list] = {}
    for point, summary in zip(points, summaries):
        series.setdefault(point.label, [None] * len(xs))[xs.index(point.value)] = summary["average"][key]
    return xs, series


def tagged_path(path: Path, tag: str) -> Path:
    """results.h5 + steps5_cgtr -> results_steps5_cgtr.h5"""
    path = Path(path)
    return path.with_name(f"{path.stem}_{tag}{path.suffix}")


@dataclass
class SweepResult:
    param: str
    points: list[SweepPoint]
    summaries: list[dict]  # one per point, each with a "label" for the table
    outputs: list[Path] = field(default_factory=list)  # results HDF5 per point
    plot: Path | None = None


def run_sweep(cfg, policy: str, sweep: str, plan: dict | None = None, out: str | Path = "sweep.h5",
              json_path: str | Path | None = None, plot_dir: str | Path | None = None, *, overwrite: bool = False,
              progress=None, on_point=None) -> SweepResult:
    """Evaluate every point of `sweep` ('steps=1,2,5,10' or 'eta=0,0.2,...') and draw its figure.

    Each point writes `out` and `json_path` tagged with the point (results_steps5_cgtr.h5, ...);
    the figure goes to plot_dir (default: out's folder) as sweep_<param>.png.
    `on_point(point, tag)` is called before each run (for progress lines).
    """
    from navcmpo.eval.policy_spec import is_checkpoint_spec
    from navcmpo.eval.benchmark import evaluate
    from navcmpo.eval.plots import plot_sweep

    param, values = parse_sweep(sweep)
    if not is_checkpoint_spec(policy):
        raise NavcmpoError(f"--sweep {param} needs a checkpoint policy; {policy!r} has no {param}")
    base = {k: v for k, v in (plan or {}).items() if k not in ("steps", "cgtr", "eta")}
    result = SweepResult(param, sweep_points(param, values, base), [])
    out = Path(out)
    for point in result.points:
        tag = point.tag(param)
        if on_point is not None:
            on_point(point, tag)
        target = tagged_path(out, tag)
        summary, _ = evaluate(cfg, policy, point.plan, target, tagged_path(json_path, tag) if json_path else None,
                              overwrite=overwrite, progress=progress)
        summary["label"] = f"{point.label} {param}={point.value:g}"
        result.summaries.append(summary)
        result.outputs.append(target)
    xs, series = sweep_series(param, result.points, result.summaries)
    latency = None
    if param == "eta":
        series = {"SR": series["CGTR"], "SPL": sweep_series(param, result.points, result.summaries, "spl")[1]["CGTR"]}
    else:
        latency = sweep_series(param, result.points, result.summaries, "latency_ms")[1]
    families = ", ".join(result.summaries[0]["families"])
    result.plot = plot_sweep(Path(plot_dir or out.parent) / f"sweep_{param}.png", xs, series, xlabel=param,
                             ylabel="%" if param == "eta" else "SR (%)", title=f"{policy}: average over {families}",
                             latency=latency)
    return result
