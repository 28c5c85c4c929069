import os
import sys

import pytest

# Keep the suite fast and deterministic on 2 shared cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _suite_threads():
    """Every test runs at OMP_NUM_THREADS torch threads: training and eval call torch.set_num_threads, which
    would otherwise carry into the tests after them and make a result depend on the order tests ran in."""
    yield
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


@pytest.fixture
def deterministic():
    """torch.use_deterministic_algorithms(True) for a test that two runs are bit-identical (restored after)."""
    import torch

    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(before)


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
