import pytest


STATS = {"delta_mean": [0.1, 0.0, 0.0], "delta_std": [0.02, 0.02, 0.05]}


@pytest.fixture(scope="session")
def tiny_policy():
    """A random-weight navcmp policy of the tiny preset, in eval mode."""
    import torch

    from navcmpo.config import load_config
    from navcmpo.models.policy import build_policy

    torch.manual_seed(0)
    return build_policy(load_config("tiny"), STATS).eval()


@pytest.fixture(scope="session")
def tiny_init(tiny_policy, tmp_path_factory):
    """A Stage 1 checkpoint directory holding `tiny_policy` (what `train stage2 --init` takes)."""
    from navcmpo.models.checkpoint import save_checkpoint

    return save_checkpoint(tmp_path_factory.mktemp("init") / "navcmp", tiny_policy, tiny_policy.cfg, STATS)
