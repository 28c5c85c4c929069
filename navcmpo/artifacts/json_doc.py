"""JSON artifacts (eval summary, profile summary, checkpoint config.json)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from navcmpo.artifacts.schemas import check_kind_version, validate_description
from navcmpo.artifacts.zarr_store import partial_path
from navcmpo.errors import ArtifactError

# A directory artifact (a checkpoint) keeps its root attributes in this JSON document, as a Zarr store in zarr.json.
DIRECTORY_DOC = "config.json"


def write_json(path: str | Path, doc: dict, *, overwrite: bool = False) -> Path:
    """Validate `doc` against its schema and write it atomically."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise ArtifactError(f"{path} already exists; pass --overwrite to replace it")
    validate_description(path, doc["schema"], doc["schema_version"], {"attrs": doc, "arrays": {}})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(path)
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)
    return path


def read_json(path: str | Path, kind: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path} does not exist; expected a {kind} JSON file")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path}: expected a {kind} JSON file, found invalid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise ArtifactError(f"{path}: expected a {kind} JSON object, found {type(doc).__name__}")
    check_kind_version(path, doc.get("schema"), doc.get("schema_version"), kind)
    validate_description(path, kind, doc["schema_version"], {"attrs": doc, "arrays": {}})
    return doc
