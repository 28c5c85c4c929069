import numpy as np
import pytest

from navcmpo.errors import NavcmpoError
from navcmpo.eval.profile import check_device, synthetic_observation, timing_stats


def test_timing_stats():
    stats = timing_stats(np.arange(1, 101, dtype=float))
    assert stats["median_ms"] == pytest.approx(50.5)
    assert stats["p10_ms"] == pytest.approx(10.9) and stats["p90_ms"] == pytest.approx(90.1)
    with pytest.raises(ValueError):
        timing_stats([])


def test_synthetic_observation_shapes(tiny_cfg):
    obs = synthetic_observation(tiny_cfg, batch=3)
    s = tiny_cfg.sim
    assert obs["rgb"].shape == (3, s.rgb_history, s.image_height, s.image_width, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (3, s.image_height, s.image_width) and obs["depth"].min() >= s.depth_min
    assert obs["goal"].shape == (3, 2)


def test_device_check():
    import torch

    assert check_device("cpu") == "cpu"
    with pytest.raises(NavcmpoError, match="unknown device"):
        check_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(NavcmpoError, match="no CUDA GPU"):
            check_device("cuda")
