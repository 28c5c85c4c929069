"""Data-parallel stage 1 with 2 gloo processes: the MeanFlow JVP trains and all ranks end identical."""

import os

import torch
import torch.multiprocessing as mp


def _worker(rank: int, world: int, init_file: str, out_dir: str) -> None:
    import torch.distributed as dist
    from safetensors.torch import save_file

    from navcmpo.config import load_config
    from navcmpo.models.policy import build_policy
    from navcmpo.train.distributed import broadcast_module
    from navcmpo.train.stage1 import make_optimizer, train_step
    from tests.synthetic import STATS, synthetic_batch

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    torch.manual_seed(100 + rank)  # different initial weights per rank: the broadcast must equalise them
    cfg = load_config("tiny")  # navcmp: the JVP path
    policy = build_policy(cfg, STATS)
    broadcast_module(policy)
    start = {k: v.clone() for k, v in policy.state_dict().items()}
    opt, sched = make_optimizer(policy, cfg)
    for step in range(2):  # each rank its own batch and its own flow noise
        terms = train_step(policy, synthetic_batch(cfg, 4, seed=10 * rank + step), opt, sched, cfg.stage1.grad_clip)
        assert torch.isfinite(torch.tensor(terms["loss"]))
    save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, os.path.join(out_dir, f"rank{rank}.safetensors"))
    save_file({k: v.contiguous() for k, v in start.items()}, os.path.join(out_dir, f"start{rank}.safetensors"))
    dist.destroy_process_group()


def test_two_gloo_ranks_end_with_identical_parameters(tmp_path):
    from safetensors.torch import load_file

    # fork: the children reuse the imported modules instead of importing torch again (seconds each)
    mp.start_processes(_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True, start_method="fork")
    a, b = load_file(str(tmp_path / "rank0.safetensors")), load_file(str(tmp_path / "rank1.safetensors"))
    s = load_file(str(tmp_path / "start0.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    moved = [k for k in a if a[k].is_floating_point() and not torch.equal(a[k], s[k])]
    assert any("decoder" in k for k in moved) and any("obs_encoder" in k for k in moved)
