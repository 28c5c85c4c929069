"""HDF5 result files (eval, profile) with lineage and an atomic commit.

Nested attributes (config, parents) are stored as JSON strings, since HDF5
attributes hold no dicts. A writer writes `PATH.partial` and renames it on
success; on an exception the partial file is removed.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path

from navcmpo.artifacts.lineage import COMPLETE, root_attrs
from navcmpo.artifacts.schemas import check_kind_version, validate_description
from navcmpo.artifacts.zarr_store import partial_path
from navcmpo.errors import ArtifactError

_JSON_ATTRS = ("config", "parents")
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def read_attrs(f) -> dict:
    out = {}
    for key, value in f.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        if key in _JSON_ATTRS and isinstance(value, str):
            value = json.loads(value)
        elif hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
            value = value.item()
        out[key] = value
    return out


def describe_h5(f) -> dict:
    import h5py

    arrays: dict[str, dict] = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            arrays[name] = {"dtype": str(obj.dtype), "ndim": obj.ndim, "shape": list(obj.shape)}

    f.visititems(visit)
    return arrays


def _validate(path: Path, f) -> None:
    attrs = read_attrs(f)
    validate_description(path, attrs["schema"], attrs["schema_version"], {"attrs": attrs, "arrays": describe_h5(f)})


@contextmanager
def write_h5(path: str | Path, kind: str, config: dict, parents: list[dict] | None = None, *, overwrite: bool = False, attrs: dict | None = None):
    """Yield an open h5py.File for writing; commit it to `path` when the block ends cleanly."""
    import h5py

    final, tmp = Path(path), partial_path(path)
    if final.exists() and not overwrite:
        raise ArtifactError(f"{final} already exists; pass --overwrite to replace it")
    final.parent.mkdir(parents=True, exist_ok=True)
    f = h5py.File(tmp, "w")
    try:
        for key, value in root_attrs(kind, config, parents, **(attrs or {})).items():
            f.attrs[key] = json.dumps(value) if key in _JSON_ATTRS else value
        yield f
        f.attrs["state"] = COMPLETE
        _validate(tmp, f)
        f.close()
        os.replace(tmp, final)
    except BaseException:
        f.close()
        tmp.unlink(missing_ok=True)
        raise


def open_h5(path: str | Path, kind: str):
    """Open a committed HDF5 artifact of `kind` read-only."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path} does not exist; expected a {kind} HDF5 file")
    with open(path, "rb") as fh:
        if fh.read(8) != HDF5_SIGNATURE:
            raise ArtifactError(f"{path}: expected a {kind} HDF5 file, found a file that is not HDF5")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ArtifactError(f"{path}: expected a {kind} HDF5 file, cannot open it ({exc})") from exc
    attrs = read_attrs(f)
    try:
        check_kind_version(path, attrs.get("schema"), attrs.get("schema_version"), kind)
        if attrs.get("state") != COMPLETE:
            raise ArtifactError(f"{path}: the {kind} file is partial (interrupted write); rerun the command")
        _validate(path, f)
    except ArtifactError:
        f.close()
        raise
    return f
