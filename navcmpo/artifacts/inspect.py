"""`navcmpo data info`: what an artifact is, where it came from and what it holds."""

from __future__ import annotations

import json
from pathlib import Path

from navcmpo.artifacts.hdf5_store import HDF5_SIGNATURE, describe_h5, open_h5, read_attrs
from navcmpo.artifacts.json_doc import DIRECTORY_DOC, read_json
from navcmpo.artifacts.schemas import CURRENT_VERSIONS
from navcmpo.artifacts.zarr_store import describe_group, open_zarr, partial_path
from navcmpo.errors import ArtifactError

_LINEAGE_KEYS = ("schema", "schema_version", "id", "created", "producer", "state", "parents")
_KNOWN = ", ".join(sorted(CURRENT_VERSIONS))


def _header(attrs: dict, fmt: str, path: Path) -> dict:
    out = {"path": str(path), "format": fmt}
    out.update({k: attrs.get(k) for k in _LINEAGE_KEYS})
    out["preset"] = (attrs.get("config") or {}).get("preset")
    return out


def _kind_of(path: Path, attrs: dict) -> str:
    kind = attrs.get("schema")
    if kind not in CURRENT_VERSIONS:
        found = f"schema {kind!r}" if kind else "no 'schema' attribute"
        raise ArtifactError(f"{path}: not a navcmpo artifact (found {found}); expected one of {_KNOWN}")
    return kind


def _episode_counts(group) -> dict:
    counts = {}
    members = dict(group.groups())
    if "frames" in members and "rgb" in dict(members["frames"].arrays()):
        counts["frames"] = int(members["frames"]["rgb"].shape[0])
    if "episodes" in members and "scene" in dict(members["episodes"].arrays()):
        counts["episodes"] = int(members["episodes"]["scene"].shape[0])
    if "scenes" in members:
        counts["scenes"] = len(list(members["scenes"].groups()))
    return counts


def _describe_zarr(path: Path) -> dict:
    import zarr

    try:
        raw = dict(zarr.open_group(str(path), mode="r").attrs)
    except Exception as exc:
        raise ArtifactError(f"{path}: expected a navcmpo Zarr store, cannot open it ({exc})") from exc
    kind = _kind_of(path, raw)
    group = open_zarr(path, kind)
    out = _header(dict(group.attrs), "zarr", path)
    out["arrays"] = describe_group(group)
    out["counts"] = _episode_counts(group)
    if "scenes" in dict(group.groups()):  # scenes from files: the file, its content hash and options
        files = [{"scene": int(k), **{f: sub.attrs["source"][f] for f in ("file", "sha256", "options")}}
                 for k, sub in group["scenes"].groups() if "source" in sub.attrs]
        if files:
            out["scene_files"] = sorted(files, key=lambda f: f["scene"])
    nested = {}
    for name, sub in group.groups():
        if "schema" in sub.attrs:
            sub_attrs = dict(sub.attrs)
            entry = _header(sub_attrs, "zarr-group", path / name)
            entry["arrays"] = describe_group(sub)
            nested[name] = entry
    out["groups"] = nested
    return out


def _describe_directory(path: Path) -> dict:
    """A directory artifact (a checkpoint): its root document, its files and the tensors of each safetensors file."""
    doc = read_json(path / DIRECTORY_DOC, "navcmpo.checkpoint")
    out = _header(doc, "checkpoint", path)
    out["method"] = doc.get("method")
    out["files"] = sorted(p.name for p in path.iterdir() if p.is_file())
    out["arrays"] = {}
    for tensors in sorted(path.glob("*.safetensors")):
        from safetensors import safe_open

        with safe_open(str(tensors), framework="numpy") as f:
            for key in f.keys():
                sl = f.get_slice(key)
                shape = list(sl.get_shape())
                out["arrays"][f"{tensors.stem}/{key}"] = {"dtype": str(sl.get_dtype()), "ndim": len(shape), "shape": shape}
    return out


def describe(path: str | Path) -> dict:
    """A JSON-serialisable description of any navcmpo artifact at `path`."""
    path = Path(path)
    if not path.exists():
        hint = ""
        if partial_path(path).exists():
            hint = f"; a partial artifact {partial_path(path)} from an interrupted run exists: rerun with --resume"
        raise ArtifactError(f"{path} does not exist; expected a navcmpo artifact{hint}")
    if path.is_dir():
        if (path / "zarr.json").is_file():
            return _describe_zarr(path)
        if (path / DIRECTORY_DOC).is_file():
            return _describe_directory(path)
        raise ArtifactError(f"{path}: a directory that is neither a Zarr store nor a checkpoint; expected a navcmpo artifact")
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head == HDF5_SIGNATURE:
        import h5py

        with h5py.File(path, "r") as f:
            kind = _kind_of(path, read_attrs(f))
        with open_h5(path, kind) as f:
            out = _header(read_attrs(f), "hdf5", path)
            out["arrays"] = describe_h5(f)
        return out
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ArtifactError(f"{path}: not a navcmpo artifact (neither Zarr, HDF5 nor JSON); expected one of {_KNOWN}")
    kind = _kind_of(path, raw if isinstance(raw, dict) else {})
    doc = read_json(path, kind)
    out = _header(doc, "json", path)
    out["arrays"] = {}
    return out
