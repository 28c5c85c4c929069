"""The attributes every artifact records at its root (DESIGN section 5)."""

from __future__ import annotations

import hashlib
import json
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import navcmpo
from navcmpo.artifacts.schemas import CURRENT_VERSIONS
from navcmpo.config import MEMORY_KEYS

PARTIAL, COMPLETE = "partial", "complete"


# Settings that change how fast an artifact is made, never what it holds (cluster: where its tasks ran).
EXECUTION_KEYS = frozenset({"workers", "num_workers", "threads", "device", "cluster"})


def recipe_config(config: dict) -> dict:
    """`config` without execution-only settings: what decides an artifact's content. A sim section without the
    local grid (sim.memory 0) leaves out the grid's keys, and a model for point goals only its goal kinds and
    stage1.nogoal_share, a stage1.nogoal_explore of 0 (or without no goal), a model without image (pixel) goals stage1.image_share (pixel_share), an unset stage1.image_near, a plan.nogoal_guard_margin of 0 (or without no goal), and a point-goal evaluation its task and explore_cell, so that each is the recipe it was
    before those keys existed."""
    out = {k: recipe_config(v) if isinstance(v, dict) else v for k, v in config.items() if k not in EXECUTION_KEYS}
    if out.get("memory") == 0 and "memory_cells" in out:
        for k in MEMORY_KEYS:
            out.pop(k, None)
    if out.get("goal_kinds") == ["point"]:  # likewise a model for point goals only, and its stage1 share
        out.pop("goal_kinds")
    if out.get("task") == "pointgoal":  # an eval section of the point-goal benchmark
        out.pop("task")
        out.pop("explore_cell", None)
    if isinstance(out.get("model"), dict) and isinstance(out.get("stage1"), dict):
        kinds = out["model"].get("goal_kinds", ["point"])
        if "goal_kinds" not in out["model"]:
            out["stage1"].pop("nogoal_share", None)
        if "none" not in kinds or not out["stage1"].get("nogoal_explore"):  # it changes nothing: as before the key
            out["stage1"].pop("nogoal_explore", None)
        for kind, key in (("image", "image_share"), ("pixel", "pixel_share")):
            if kind not in kinds:
                out["stage1"].pop(key, None)
        if "image" not in kinds or out["stage1"].get("image_near") is None:  # as before the key existed
            out["stage1"].pop("image_near", None)
    if isinstance(out.get("model"), dict) and isinstance(out.get("plan"), dict):
        if "none" not in out["model"].get("goal_kinds", ["point"]) or not out["plan"].get("nogoal_guard_margin"):
            out["plan"].pop("nogoal_guard_margin", None)  # it plans nothing there: as before the key
    return out


def recipe_id(kind: str, config: dict, parents: list[dict]) -> str:
    """A deterministic id: the same kind, recipe config and inputs give the same id."""
    blob = json.dumps({"kind": kind, "config": recipe_config(config), "parents": [p.get("id") for p in parents]},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def stamp(kind: str, *, created: bool = True) -> dict:
    """schema, schema_version (the version this code writes), producer and, with `created`, the time now."""
    out = {"schema": kind, "schema_version": CURRENT_VERSIONS[kind], "producer": f"navcmpo {navcmpo.__version__}"}
    if created:
        out["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return out


def root_attrs(kind: str, config: dict, parents: list[dict] | None = None, **extra: Any) -> dict:
    parents = list(parents or [])
    return {
        **stamp(kind),
        "id": recipe_id(kind, config, parents),
        "config": config,
        "parents": parents,
        "state": PARTIAL,
        **extra,
    }


def parent_ref(path: str, attrs: dict) -> dict:
    """How a child artifact names one of its inputs."""
    return {"path": str(path), "schema": attrs.get("schema"), "id": attrs.get("id")}


def parent_candidates(ref: dict, child) -> list[Path]:
    """Where the input `ref` (parent_ref's) of the artifact at `child` may be now: its path as recorded (relative
    to the directory the child was made in), that path under each folder above the child (the run's folder
    seen from elsewhere) and beside the child. The caller keeps the first whose id is ref's."""
    recorded = Path(ref["path"])
    if recorded.is_absolute():
        return [recorded]
    here = Path(child).resolve()
    return list(dict.fromkeys([recorded, *(up / recorded for up in here.parents), here.parent / recorded.name]))
