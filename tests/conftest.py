import os

import pytest

# Keep the suite fast and deterministic on 2 shared cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture
def tiny_cfg():
    from navcmpo.config import load_config

    return load_config("tiny")
