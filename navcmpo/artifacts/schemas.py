"""JSON Schemas of the artifacts (`navcmpo/data_schemas/<kind>.v<N>.json`).

A schema validates an artifact's *description*: a JSON document
`{"attrs": {root attributes}, "arrays": {"group/name": {"dtype", "ndim", "shape"}}}`
built from the store, so one standard JSON Schema covers both the lineage
attributes and which arrays must exist with which dtype and rank.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

from navcmpo.errors import ArtifactError

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "data_schemas"  # package data: inside the wheel

# The newest version of each kind this code reads and writes.
CURRENT_VERSIONS = {
    "navcmpo.episodes": 1,
    "navcmpo.labels": 1,
    "navcmpo.checkpoint": 1,
    "navcmpo.eval": 1,
    "navcmpo.eval_summary": 1,
    "navcmpo.profile": 1,
    "navcmpo.quickstart": 1,
    "navcmpo.reproduce": 1,
    "navcmpo.seeds": 1,
    "navcmpo.export": 1,
}


def schema_path(kind: str, version: int) -> Path:
    return SCHEMA_DIR / f"{kind.removeprefix('navcmpo.')}.v{version}.json"


@lru_cache(maxsize=None)
def load_schema(kind: str, version: int) -> dict:
    path = schema_path(kind, version)
    if not path.is_file():
        raise ArtifactError(f"no schema file {path} for {kind} v{version}; the installation is incomplete")
    return json.loads(path.read_text())


def check_kind_version(path: str | Path, found_kind: object, found_version: object, expected_kind: str) -> int:
    """Fail with one line naming path, expected and found kind/version."""
    if found_kind is None:
        raise ArtifactError(f"{path}: not a navcmpo artifact (no 'schema' attribute); expected {expected_kind}")
    if found_kind != expected_kind:
        raise ArtifactError(f"{path}: expected a {expected_kind} artifact, found {found_kind}")
    known = CURRENT_VERSIONS[expected_kind]
    if not isinstance(found_version, int):
        raise ArtifactError(f"{path}: {expected_kind} has no integer schema_version (found {found_version!r})")
    if found_version > known:
        raise ArtifactError(
            f"{path}: {expected_kind} schema_version {found_version} is newer than this navcmpo reads "
            f"(v{known}); upgrade navcmpo"
        )
    if found_version < 1:
        raise ArtifactError(f"{path}: {expected_kind} schema_version {found_version} is invalid")
    return found_version


def validate_description(path: str | Path, kind: str, version: int, description: dict) -> None:
    import jsonschema

    schema = load_schema(kind, version)
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(description), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        where = "/".join(str(p) for p in err.absolute_path) or "root"
        raise ArtifactError(f"{path}: invalid {kind} v{version} at {where}: {err.message}")
