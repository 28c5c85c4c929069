import os

import pytest

# Keep the suite fast and deterministic on 2 shared cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture
def tiny_cfg():
    from navcmpo.config import load_config

    return load_config("tiny")


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory):
    """Path of an episodes store built by `data build` with the tiny preset (about a second)."""
    from navcmpo.config import load_config
    from navcmpo.data.build import build_dataset

    return build_dataset(load_config("tiny"), tmp_path_factory.mktemp("tiny_store") / "tiny.zarr", progress=False)
