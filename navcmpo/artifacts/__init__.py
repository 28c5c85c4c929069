"""Versioned artifacts: Zarr stores, HDF5 files and JSON documents with lineage.

Every artifact records `schema`, `schema_version`, `id`, `created`, `producer`,
`config`, `parents` and `state` at its root and is checked against
`navcmpo/data_schemas/<kind>.v<N>.json` when opened.
"""

from navcmpo.artifacts.hdf5_store import open_h5, read_attrs, write_h5
from navcmpo.artifacts.inspect import describe
from navcmpo.artifacts.json_doc import DIRECTORY_DOC, read_json, write_json
from navcmpo.artifacts.lineage import parent_ref, recipe_id, root_attrs, stamp
from navcmpo.artifacts.schemas import CURRENT_VERSIONS
from navcmpo.artifacts.zarr_store import (
    commit_subgroup,
    commit_zarr,
    create_subgroup,
    create_zarr,
    open_subgroup,
    open_zarr,
    partial_path,
)

__all__ = [
    "CURRENT_VERSIONS",
    "DIRECTORY_DOC",
    "commit_subgroup",
    "commit_zarr",
    "create_subgroup",
    "create_zarr",
    "describe",
    "open_h5",
    "open_subgroup",
    "open_zarr",
    "parent_ref",
    "partial_path",
    "read_attrs",
    "read_json",
    "recipe_id",
    "root_attrs",
    "stamp",
    "write_h5",
    "write_json",
]
