import shutil

import pytest


@pytest.fixture(scope="session")
def labelled_tiny(tiny_store, tmp_path_factory):
    """A labelled copy of the shared tiny store (the shared one stays unlabelled for other tests)."""
    from navcmpo.config import load_config
    from navcmpo.data.labels import label_store

    path = tmp_path_factory.mktemp("stage1_store") / "tiny.zarr"
    shutil.copytree(tiny_store, path)
    label_store(path, load_config("tiny"))
    return path
