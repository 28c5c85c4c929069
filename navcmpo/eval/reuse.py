"""Keeping an evaluation that has been run already: the same policy on the same episodes, planned the same way.

    evaluation_key(env_cfg, policy, meta, files) -> str | None  what decides its outcome, hashed
    reusable_evaluation(key, dirs) -> Path | None               an eval_*.json there with this key
    copy_evaluation(summary, h5, js) -> dict                    it and its results file, copied

Episodes are seeded per spec, so an evaluation's records depend on the policy, the simulator, label and episode
settings, the planner settings and the scene files' content, not on the worker layout (navcmpo.eval.benchmark).
The key hashes exactly those: a checkpoint by its weights' and its recipe's content (not its path or its
id, which two trainings on two machines share), the scene files by content hash. The quickstart on scene
files uses it for its init's benchmark evaluation, the same for every building: the run that made the init
has it already (about 3 minutes of the 30).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import navcmpo

# the settings that decide what an episode does (workers, threads and the backend do not: episodes are seeded)
OUTCOME_SETTINGS = ("episodes_per_family", "scenes_per_family", "steps", "candidates", "cgtr", "eta", "delta",
                    "fallback", "hold_turn", "odometry")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _policy_identity(policy: str) -> dict | None:
    """expert/straight by name, a checkpoint by its weights' and recipe's content; None for a server (no artifact)."""
    from navcmpo.eval.http_agent import is_http_spec
    from navcmpo.eval.policy_spec import is_checkpoint_spec

    if not is_checkpoint_spec(policy):
        return {"agent": policy}
    if is_http_spec(policy):
        return None
    from navcmpo.artifacts.lineage import recipe_config
    from navcmpo.models.checkpoint import WEIGHTS, read_checkpoint_meta

    meta = read_checkpoint_meta(policy)
    return {"weights": _sha256(Path(policy) / WEIGHTS), "config": recipe_config(meta.get("config") or {})}


def evaluation_key(env_cfg, policy: str, meta: dict, files: list) -> str | None:
    """The hash of what decides the records of `policy` evaluated with `meta` (prepare_benchmark's) in envs of
    `env_cfg` on the scene files `files` (SceneSpec); None for a planning server."""
    from navcmpo.artifacts.lineage import recipe_config

    identity = _policy_identity(policy)
    if identity is None:
        return None
    config = env_cfg.to_dict()
    scene_files = None
    if files:
        options = {k: v for k, v in recipe_config(config["scene_files"]).items() if k != "paths"}
        scene_files = {"options": options, "sha256": sorted(s.source["sha256"] for s in files)}
    # sim and labels: the envs' physics, episode limits and action shape, and the expert's and straight's paths
    if identity.get("weights") and env_cfg.eval.runtime != "torch":  # the graphs plan, not the weights
        from navcmpo.export.runtime import read_manifest

        manifest = read_manifest(env_cfg.eval.export)
        identity["onnx"] = {k: manifest[k] for k in ("checkpoint", "opset", "chain", "quantize", "graphs")}
    blob = {"producer": navcmpo.__version__, "policy": identity, "robot": meta["robot"], "seed": meta["seed"],
            "families": meta["families"], "settings": {k: meta["settings"].get(k) for k in OUTCOME_SETTINGS},
            "sim": recipe_config(config["sim"]), "labels": recipe_config(config["labels"]),
            "scene_files": scene_files}
    if meta["settings"].get("guard"):  # keys of runs made before the guard stay as they were
        blob["settings"]["guard"] = True
        # and those made before its margin; a no-goal run's plans have the no-goal margin (before it, guard_margin)
        key = "nogoal_guard_margin" if meta.get("task") == "nogoal" else "guard_margin"
        if meta["settings"].get(key):
            blob["settings"]["guard_margin"] = meta["settings"][key]
    if meta.get("task", "pointgoal") != "pointgoal":  # point-goal keys stay those of the runs made before tasks
        blob["task"] = {"task": meta["task"]}
        if meta["task"] == "nogoal":
            blob["task"]["explore_cell"] = env_cfg.eval.explore_cell
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _complete_summary(js: Path) -> dict | None:
    """The summary document at `js` when it and its results file beside it are one complete evaluation, else None."""
    from navcmpo.artifacts import open_h5, read_attrs, read_json
    from navcmpo.errors import NavcmpoError
    from navcmpo.eval.results import EVAL_KIND

    try:
        doc = read_json(js, "navcmpo.eval_summary")
        with open_h5(js.with_suffix(".h5"), EVAL_KIND) as f:  # the root attributes only, not every episode
            attrs = read_attrs(f)
    except (NavcmpoError, OSError, ValueError, KeyError):
        return None  # not an evaluation this code reads: never stands for one
    # the results file must be this summary's (an interrupted --overwrite can leave another run's beside it)
    same = attrs.get("id") == doc.get("id") and attrs.get("evaluation_key") == doc.get("evaluation_key")
    return doc if doc.get("state") == "complete" and same else None


def reusable_evaluation(key: str | None, dirs) -> Path | None:
    """An eval_*.json summary in `dirs` with evaluation key `key` (prepare_benchmark's meta), its results
    file beside it; None when there is none (or no key: a server)."""
    if key is None:
        return None
    for folder in dirs:
        for js in sorted(Path(folder).glob("eval_*.json")):
            doc = _complete_summary(js)
            if doc is not None and doc.get("evaluation_key") == key:
                return js
    return None


def copy_evaluation(summary: Path, h5: Path, js: Path) -> dict:
    """Copy the evaluation `summary` (and its .h5) to `h5` and `js`, results file first (a summary is the mark
    that an evaluation is complete); returns the summary document."""
    from navcmpo.artifacts import read_json

    for src, dst in ((summary.with_suffix(".h5"), h5), (summary, js)):
        part = dst.with_name(dst.name + ".copying")  # never a half-copied file under the final name
        shutil.copyfile(src, part)
        part.replace(dst)
    return read_json(js, "navcmpo.eval_summary")
