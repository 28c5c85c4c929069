"""Benchmark results: the `navcmpo.eval` v1 HDF5 file, the summary JSON and the table rows.

Episode records (one dict per episode, from `navcmpo.eval.benchmark`) hold:
`family` str, `scene` int (scene seed), `scene_name` str (the file of a scene
from a file, "" otherwise; optional), `start` (3,) world pose, `goal` (2,)
world xy, `success` bool, `spl`, `spl_straight`, `geodesic_length`,
`path_length`, `straight_length`, `collisions` int, `steps` int,
`termination` str (success|timeout|stuck|error), `outcome` str (navcmpo.eval.outcomes: the termination
with stuck split into stuck_side|stuck_ahead|stuck_free; "" in files from before it), `reason` str ("" unless
error), `planning_ms` (median per step), `step_ms` list (E_i,), `path` (P,3), `time_s` (the episode's
simulated duration; not in files from before the tasks) and, in the no-goal task's, `area_m2` (the area
explored). The no-goal task's episodes end with termination collision (at the first contact)
too; its summary carries `task` "nogoal" and the time and area statistics (navcmpo.eval.metrics).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from navcmpo.artifacts import open_h5, read_attrs, recipe_id, stamp, write_h5, write_json
from navcmpo.errors import ArtifactError
from navcmpo.eval.metrics import summarize_families

EVAL_KIND = "navcmpo.eval"
SUMMARY_KIND = "navcmpo.eval_summary"
_FLOAT_KEYS = ("spl", "spl_straight", "geodesic_length", "path_length", "straight_length", "planning_ms")
_INT_KEYS = ("scene", "collisions", "steps")
_TASK_KEYS = ("time_s", "area_m2")  # floats, optional in older files
_STR_KEYS = ("family", "termination", "reason")


def ensure_new(paths: list, overwrite: bool) -> None:
    """Refuse before a long run when an output exists and --overwrite is not given."""
    for path in paths:
        if path is not None and Path(path).exists() and not overwrite:
            raise ArtifactError(f"{path} already exists; pass --overwrite to replace it")


def write_results(path: str | Path, records: list[dict], meta: dict, config: dict, parents: list[dict] | None = None,
                  *, overwrite: bool = False) -> Path:
    """Write episodes/*, paths/<i> and step_ms/<i>; meta = {policy, method, robot, seed, families}."""
    import h5py

    attrs = {"policy": meta["policy"], "method": meta.get("method") or "", "robot": meta["robot"],
             "seed": int(meta["seed"]), "families": ",".join(meta["families"]), "task": meta.get("task", "pointgoal")}
    # run settings that are set (HDF5 attributes hold no None): steps, candidates, cgtr, eta, workers, threads
    attrs.update({f"settings_{k}": v for k, v in (meta.get("settings") or {}).items() if v is not None})
    if meta.get("evaluation_key"):
        attrs["evaluation_key"] = meta["evaluation_key"]
    with write_h5(path, EVAL_KIND, config, parents, overwrite=overwrite, attrs=attrs) as f:
        ep = f.create_group("episodes")
        text = h5py.string_dtype()
        for key in _STR_KEYS:
            ep.create_dataset(key, data=np.array([r[key] for r in records], dtype=object), dtype=text)
        for key in ("scene_name", "outcome"):  # optional in older files
            ep.create_dataset(key, data=np.array([r.get(key, "") for r in records], dtype=object), dtype=text)
        for key in _FLOAT_KEYS:
            ep.create_dataset(key, data=np.array([r[key] for r in records], dtype=np.float64).reshape(-1))
        for key in _INT_KEYS:
            ep.create_dataset(key, data=np.array([r[key] for r in records], dtype=np.int64).reshape(-1))
        for key in _TASK_KEYS:
            if any(key in r for r in records):
                ep.create_dataset(key, data=np.array([r.get(key, np.nan) for r in records], dtype=np.float64).reshape(-1))
        ep.create_dataset("success", data=np.array([bool(r["success"]) for r in records], dtype=bool).reshape(-1))
        ep.create_dataset("start", data=np.array([r["start"] for r in records], dtype=np.float64).reshape(-1, 3))
        ep.create_dataset("goal", data=np.array([r["goal"] for r in records], dtype=np.float64).reshape(-1, 2))
        paths, steps = f.create_group("paths"), f.create_group("step_ms")
        for i, r in enumerate(records):
            paths.create_dataset(str(i), data=np.asarray(r["path"], dtype=np.float64).reshape(-1, 3))
            steps.create_dataset(str(i), data=np.asarray(r["step_ms"], dtype=np.float64).reshape(-1))
    return Path(path)


def read_results(path: str | Path) -> tuple[list[dict], dict]:
    """Records and root attrs of a committed results file (the inverse of write_results)."""
    f = open_h5(path, EVAL_KIND)
    with f:
        attrs = read_attrs(f)
        ep = f["episodes"]
        n = ep["success"].shape[0]
        names = [k for k in (*_STR_KEYS, "scene_name", "outcome") if k in ep]  # older files lack the last two
        cols = {k: [v.decode() if isinstance(v, bytes) else str(v) for v in ep[k][()]] for k in names}
        cols.update({k: ep[k][()].tolist() for k in (*_FLOAT_KEYS, *_INT_KEYS)})
        cols.update({k: ep[k][()].tolist() for k in _TASK_KEYS if k in ep})
        cols["success"] = ep["success"][()].tolist()
        starts, goals = ep["start"][()], ep["goal"][()]
        records = []
        for i in range(n):
            r = {k: cols[k][i] for k in cols}
            r.update(start=starts[i], goal=goals[i], path=f["paths"][str(i)][()], step_ms=f["step_ms"][str(i)][()].tolist())
            records.append(r)
    attrs["method"] = attrs.get("method") or None
    attrs["task"] = attrs.get("task") or "pointgoal"
    attrs["families"] = [s for s in str(attrs.get("families", "")).split(",") if s]
    return records, attrs


def build_summary(records: list[dict], meta: dict, config: dict | None = None, parents: list[dict] | None = None) -> dict:
    """The summary document (schema navcmpo.eval_summary v1); meta as for write_results, plus `settings`.

    With `config`, the lineage keys id (that of the results file), state and parents are added;
    no creation time, so two runs of the same evaluation give the same document (latency aside).
    """
    task = meta.get("task", "pointgoal")
    per, avg = summarize_families(records, meta["families"], task)
    lineage = {}
    if config is not None:
        parents = list(parents or [])
        lineage = {"id": recipe_id(EVAL_KIND, config, parents), "state": "complete", "parents": parents}
    return {
        **stamp(SUMMARY_KIND, created=False),
        **lineage,
        "policy": meta["policy"],
        "method": meta.get("method"),
        "robot": meta["robot"],
        "seed": int(meta["seed"]),
        "task": task,
        "families": per,
        "average": avg,
        "settings": meta.get("settings", {}),
        **({"evaluation_key": meta["evaluation_key"]} if meta.get("evaluation_key") else {}),  # navcmpo.eval.reuse
    }


def write_summary(path: str | Path, summary: dict, *, overwrite: bool = False) -> Path:
    return write_json(path, summary, overwrite=overwrite)


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def table_rows(summaries: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Header and rows like the paper's main table: SR / SPL (%) per family, average, the stuck episodes and
    what held them (pinned from the side / blocked ahead / in free space), latency (ms).

    Columns are the union of the summaries' families ("-" where a summary has none).
    """
    families = list(dict.fromkeys(f for s in summaries for f in s["families"]))
    if any(s.get("task") == "nogoal" for s in summaries):
        return _exploration_rows(summaries, families)
    header = ["Method", *[f"{f} SR / SPL" for f in families], "Average SR / SPL", "SR 95% CI", "Stuck",
              "side / ahead / free", "Inference (ms)"]
    rows = []
    for s in summaries:
        cells = [s.get("label") or s["method"] or s["policy"]]
        for f in families:
            fam = s["families"].get(f)
            cells.append(f"{_pct(fam['sr'])} / {_pct(fam['spl'])}" if fam and fam["episodes"] else "-")
        avg = s["average"]
        cells.append(f"{_pct(avg['sr'])} / {_pct(avg['spl'])}")
        ci, ends = avg.get("sr_ci95"), avg.get("terminations")
        cells.append(f"{_pct(ci[0])}-{_pct(ci[1])}" if ci else "-")
        cells.append(f"{ends['stuck']}/{avg['episodes']}" if ends else "-")
        kinds = avg.get("outcomes")  # what held the stuck ones (navcmpo.eval.outcomes)
        cells.append(f"{kinds['stuck_side']} / {kinds['stuck_ahead']} / {kinds['stuck_free']}" if kinds else "-")
        cells.append(_latency(s))
        rows.append(cells)
    return header, rows


def _latency(s: dict) -> str:
    latency = "-" if s["average"]["latency_ms"] is None else f"{s['average']['latency_ms']:.1f}"
    if (s.get("settings") or {}).get("latency") == "http_round_trip":
        latency += " (HTTP round trip)"
    return latency


def _exploration_rows(summaries: list[dict], families: list[str]) -> tuple[list[str], list[list[str]]]:
    """The no-goal task's table: time survived (s) / area explored (m^2) per family and on average, their
    intervals, how the episodes ended (collision / stuck / timeout), latency."""
    header = ["Method", *[f"{f} time / area" for f in families], "Average time (s) / area (m2)", "time 95% CI",
              "area 95% CI", "collision / stuck / timeout", "Inference (ms)"]
    rows = []
    for s in summaries:
        if s.get("task") != "nogoal":
            raise ArtifactError(f"{s.get('label') or s['policy']} is a {s.get('task', 'pointgoal')} evaluation; "
                                "a no-goal table takes no-goal evaluations only (--table-with)")
        cells = [s.get("label") or s["method"] or s["policy"]]
        for f in families:
            fam = s["families"].get(f)
            cells.append(f"{fam['time_s']:.0f} / {fam['area_m2']:.1f}" if fam and fam["episodes"] else "-")
        avg = s["average"]
        ends = avg["terminations"]
        cells += [f"{avg['time_s']:.1f} / {avg['area_m2']:.1f}",
                  "{:.1f}-{:.1f}".format(*avg["time_s_ci95"]), "{:.1f}-{:.1f}".format(*avg["area_m2_ci95"]),
                  f"{ends['collision']} / {ends['stuck']} / {ends['timeout']}", _latency(s)]
        rows.append(cells)
    return header, rows
