import os
import shutil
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


@pytest.fixture(scope="session")
def labelled_tiny(tiny_store, tmp_path_factory):
    """A labelled copy of the shared tiny store (the shared one stays unlabelled for other tests)."""
    from navcmpo.config import load_config
    from navcmpo.data.labels import label_store

    path = tmp_path_factory.mktemp("labelled_store") / "tiny.zarr"
    shutil.copytree(tiny_store, path)
    label_store(path, load_config("tiny"))
    return path


@pytest.fixture(scope="session")
def odometry_ckpt(tmp_path_factory):
    """A random-weight tiny navcmp checkpoint that reads 3 odometry poses (with weights that make them matter)."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=["sim.odometry=3"])
    torch.manual_seed(0)
    policy = build_policy(cfg, STATS).eval()
    torch.nn.init.normal_(policy.goal_embed.odom[-1].weight)
    return save_checkpoint(tmp_path_factory.mktemp("odometry") / "ckpt", policy, cfg, STATS)


@pytest.fixture(scope="session")
def memory_ckpt(tmp_path_factory):
    """A random-weight tiny navcmp checkpoint that reads the local grid of its last 2 planning steps' depth."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.checkpoint import save_checkpoint
    from navcmpo.models.policy import build_policy
    from tests.synthetic import STATS

    cfg = load_config("tiny", overrides=["sim.memory=2", "sim.memory_cells=16"])
    torch.manual_seed(0)
    policy = build_policy(cfg, STATS).eval()
    return save_checkpoint(tmp_path_factory.mktemp("memory") / "ckpt", policy, cfg, STATS)
