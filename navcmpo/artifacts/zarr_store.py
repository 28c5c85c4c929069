"""Zarr stores with lineage, schema checks and an atomic commit.

A writer creates `PATH.partial`, fills it, and `commit_zarr` renames it to
`PATH`. A killed writer leaves `PATH.partial` (state "partial"), which readers
refuse and `--resume` continues. A group with its own schema inside a store
(the `labels` group of an episodes store) is committed the same way, by
renaming `labels.partial` to `labels`.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from navcmpo.artifacts.lineage import COMPLETE, PARTIAL, recipe_config, root_attrs
from navcmpo.artifacts.schemas import check_kind_version, validate_description
from navcmpo.errors import ArtifactError

PARTIAL_SUFFIX = ".partial"


def partial_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + PARTIAL_SUFFIX)


def _is_zarr_dir(path: Path) -> bool:
    return (path / "zarr.json").is_file()


def describe_group(group, prefix: str = "") -> dict:
    """Arrays of a group (recursively, stopping at nested artifacts) as name -> dtype/ndim/shape."""
    arrays: dict[str, dict] = {}
    for name, arr in group.arrays():
        arrays[prefix + name] = {"dtype": str(arr.dtype), "ndim": arr.ndim, "shape": list(arr.shape)}
    for name, sub in group.groups():
        if "schema" in sub.attrs:  # a nested artifact, validated on its own
            continue
        arrays.update(describe_group(sub, prefix + name + "/"))
    return arrays


def validate_group(path: Path, group) -> None:
    attrs = dict(group.attrs)
    validate_description(path, attrs["schema"], attrs["schema_version"], {"attrs": attrs, "arrays": describe_group(group)})


def create_zarr(
    path: str | Path,
    kind: str,
    config: dict,
    parents: list[dict] | None = None,
    *,
    overwrite: bool = False,
    resume: bool = False,
    attrs: dict | None = None,
):
    """Open `PATH.partial` for writing; returns (group, resumed).

    Refuses to touch a committed `PATH` unless `overwrite`; refuses a leftover
    partial store unless `resume` (continue it) or `overwrite` (start over).
    """
    import zarr

    final, tmp = Path(path), partial_path(path)
    if final.exists() and not overwrite:
        if resume:
            raise ArtifactError(f"{final} is already complete; nothing to resume (pass --overwrite to rebuild it)")
        raise ArtifactError(f"{final} already exists; pass --overwrite to replace it")
    if tmp.exists():
        if resume:
            group = zarr.open_group(str(tmp), mode="a")
            found = group.attrs.get("schema")
            check_kind_version(tmp, found, group.attrs.get("schema_version"), kind)
            if recipe_config(group.attrs.get("config") or {}) != recipe_config(config):
                raise ArtifactError(
                    f"{tmp}: the partial store was made with another config; rerun with the same options "
                    "or pass --overwrite to start over"
                )
            return group, True
        if not overwrite:
            raise ArtifactError(
                f"{tmp} is a partial store from an interrupted run; pass --resume to finish it or --overwrite to start over"
            )
        shutil.rmtree(tmp)
    final.parent.mkdir(parents=True, exist_ok=True)
    group = zarr.open_group(str(tmp), mode="w")
    group.attrs.update(root_attrs(kind, config, parents, **(attrs or {})))
    return group, False


def commit_zarr(group, path: str | Path) -> Path:
    """Validate the partial store, mark it complete and rename it to `path`."""
    final, tmp = Path(path), partial_path(path)
    group.attrs["state"] = COMPLETE
    validate_group(tmp, group)
    _replace_dir(tmp, final)
    return final


def _replace_dir(tmp: Path, final: Path) -> None:
    old = None
    if final.exists():
        old = final.with_name(final.name + f".old-{os.getpid()}")
        os.rename(final, old)
    os.rename(tmp, final)
    if old is not None:
        shutil.rmtree(old)


def open_zarr(path: str | Path, kind: str, mode: str = "r"):
    """Open a committed store of `kind`; one-line ArtifactError for anything else."""
    import zarr

    path = Path(path)
    if not path.exists():
        hint = ""
        if partial_path(path).exists():
            hint = f"; a partial store {partial_path(path)} from an interrupted run exists: rerun with --resume"
        raise ArtifactError(f"{path} does not exist; expected a {kind} Zarr store{hint}")
    if not path.is_dir() or not _is_zarr_dir(path):
        raise ArtifactError(f"{path}: expected a {kind} Zarr store, found a {'file' if path.is_file() else 'directory'} that is not one")
    try:
        group = zarr.open_group(str(path), mode=mode)
    except Exception as exc:  # zarr raises many types for damaged metadata
        raise ArtifactError(f"{path}: expected a {kind} Zarr store, cannot open it ({type(exc).__name__}: {exc})") from exc
    check_kind_version(path, group.attrs.get("schema"), group.attrs.get("schema_version"), kind)
    if group.attrs.get("state") != COMPLETE:
        raise ArtifactError(f"{path}: the {kind} store is partial (interrupted write); finish it with --resume")
    validate_group(path, group)
    return group


def create_subgroup(store_path: str | Path, name: str, kind: str, config: dict, parents: list[dict], *, overwrite: bool = False):
    """Start a nested artifact `<store>/<name>.partial` inside a committed store; returns the group."""
    import zarr

    store_path = Path(store_path)
    final, tmp = store_path / name, store_path / (name + PARTIAL_SUFFIX)
    if final.exists() and not overwrite:
        raise ArtifactError(f"{final} already exists; pass --overwrite to replace it")
    if tmp.exists():
        shutil.rmtree(tmp)  # a nested partial group holds only derived data: recompute it
    root = zarr.open_group(str(store_path), mode="a")
    group = root.create_group(name + PARTIAL_SUFFIX)
    group.attrs.update(root_attrs(kind, config, parents))
    return group


def commit_subgroup(group, store_path: str | Path, name: str) -> None:
    store_path = Path(store_path)
    tmp = store_path / (name + PARTIAL_SUFFIX)
    group.attrs["state"] = COMPLETE
    validate_group(tmp, group)
    _replace_dir(tmp, store_path / name)


def open_subgroup(store_path: str | Path, name: str, kind: str, hint: str = ""):
    """Open a committed nested artifact; `hint` says how to make it when missing."""
    import zarr

    store_path = Path(store_path)
    root = open_zarr(store_path, "navcmpo.episodes")
    if name not in [n for n, _ in root.groups()]:
        raise ArtifactError(f"{store_path} has no {name} group ({kind}){'; ' + hint if hint else ''}")
    group = zarr.open_group(str(store_path / name), mode="r")
    check_kind_version(store_path / name, group.attrs.get("schema"), group.attrs.get("schema_version"), kind)
    if group.attrs.get("state") != COMPLETE:
        raise ArtifactError(f"{store_path / name}: the {kind} group is partial; rerun the command that writes it")
    validate_group(store_path / name, group)
    return group


__all__ = [
    "PARTIAL",
    "COMPLETE",
    "partial_path",
    "create_zarr",
    "commit_zarr",
    "open_zarr",
    "create_subgroup",
    "commit_subgroup",
    "open_subgroup",
    "describe_group",
]
