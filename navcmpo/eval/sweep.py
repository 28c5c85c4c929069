"""Sweeps of one planner setting (the paper's steps and eta figures).

`steps=1,2,5,10` runs every value with and without CGTR (SR versus steps,
two curves); `eta=0,0.2,...` runs every value with CGTR on (SR versus eta).
Every setting is a full benchmark run on the same episode set.
"""

from __future__ import annotations

from dataclasses import dataclass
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
