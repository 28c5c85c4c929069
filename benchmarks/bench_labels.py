"""Speed of `data label` and of the training loader (issue 4). Prints, writes nothing else.

    python benchmarks/bench_labels.py [--store PATH.zarr] [--preset default] [--batches 20]

Without --store it first builds a store with `data build` (2 scenes of each
family, 4 episodes each) in a temporary folder. It labels a copy of the store with 1 and
with 2 worker processes (labelled frames/s), then times NavDataset through a
DataLoader with 0 and 2 workers (samples/s), reading the store per batch, and
with 0 workers from the copy in RAM that `stage1.memory_gb` makes (its one-off
read timed apart).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def _build(tmp: Path, preset: str) -> Path:
    from navcmpo.config import load_config
    from navcmpo.data.build import build_dataset

    cfg = load_config(preset, overrides=["data.num_scenes=2", "data.episodes_per_scene=4", "data.workers=2"])
    t0 = time.perf_counter()
    path = build_dataset(cfg, tmp / "bench.zarr", progress=False)
    print(f"built {path} in {time.perf_counter() - t0:.1f} s")
    return path


def _label(store: Path, tmp: Path, preset: str, workers: int) -> Path:
    from navcmpo.config import load_config
    from navcmpo.data.labels import label_store

    copy = tmp / f"label-w{workers}.zarr"
    shutil.copytree(store, copy)
    if (copy / "labels").exists():
        shutil.rmtree(copy / "labels")
    cfg = load_config(preset, overrides=[f"labels.workers={workers}"])
    import zarr

    n = zarr.open_group(str(copy), mode="r")["frames/pose"].shape[0]
    t0 = time.perf_counter()
    label_store(copy, cfg)
    dt = time.perf_counter() - t0
    print(f"label  workers={workers}: {n} frames in {dt:.2f} s = {n / dt:.0f} frames/s (A={cfg.labels.num_aug})")
    return copy


def _loader(store: Path, preset: str, workers: int, batches: int, batch_size: int, threads: int | None = None,
            in_memory: bool = False) -> None:
    import torch

    if threads is not None:  # collate's torch.stack contends with Zarr's threads on a busy machine
        torch.set_num_threads(threads)

    from navcmpo.config import load_config
    from navcmpo.data.dataset import NavDataset

    cfg = load_config(preset)
    t0 = time.perf_counter()
    ds = NavDataset(store, cfg, in_memory_bytes=2**40 if in_memory else 0)
    read = f", store read into RAM in {time.perf_counter() - t0:.1f} s" if in_memory else ""
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=workers,
                                         persistent_workers=workers > 0)
    it = iter(loader)
    next(it)  # worker start-up and first chunk reads are not what we measure
    t0, seen = time.perf_counter(), 0
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        seen += len(batch["frame"])
    dt = time.perf_counter() - t0
    print(f"loader {'in RAM' if in_memory else 'per batch'} workers={workers} torch threads={torch.get_num_threads()}: "
          f"{seen} samples in {dt:.2f} s = {seen / dt:.0f} samples/s "
          f"(batch {batch_size}, rgb {tuple(batch['rgb'].shape[1:])}{read})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, help="an episodes store (default: build a small one)")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args()
    import os

    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.1f} (other work on the machine slows all figures)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        store = args.store or _build(tmp, args.preset)
        labelled = _label(store, tmp, args.preset, 1)
        _label(store, tmp, args.preset, 2)
        for workers, threads in ((0, None), (2, None), (0, 1)):
            _loader(labelled, args.preset, workers, args.batches, args.batch_size, threads)
        _loader(labelled, args.preset, 0, args.batches, args.batch_size, 1, in_memory=True)


if __name__ == "__main__":
    main()
