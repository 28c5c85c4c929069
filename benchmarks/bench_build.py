"""Speed and memory of `data build` (issue 3). Prints figures, writes only to a temporary folder.

    python benchmarks/bench_build.py [--preset default] [--memory-episodes 2]

1. frames/s of the default preset with 1 worker and with 2 workers, run one
   after the other in this process (same machine state), and the speed-up; the
   load average is printed too, since on a shared machine other processes cap it.
2. peak resident memory of a build of 4 and of 16 scenes (1 worker), each in
   a fresh subprocess that reports its own ru_maxrss and tracemalloc peak:
   arrays are appended scene by scene, so the peak must not grow with scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

MEMORY_CHILD = textwrap.dedent("""
    import json, resource, sys, tracemalloc
    from navcmpo.config import load_config
    from navcmpo.data.build import build_dataset
    import zarr
    tracemalloc.start()
    cfg = load_config(sys.argv[2], overrides=sys.argv[3:])
    path = build_dataset(cfg, sys.argv[1], progress=False)
    frames = zarr.open_group(str(path), mode="r")["frames/rgb"].shape[0]
    peak_py = tracemalloc.get_traced_memory()[1]
    rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    print(json.dumps({"frames": frames, "rss_mib": rss_kib / 1024, "traced_mib": peak_py / 2**20}))
""")


def timed_build(preset: str, out: Path, workers: int) -> tuple[int, float]:
    """Returns (frames, wall seconds) of one build."""
    from navcmpo.artifacts import describe
    from navcmpo.config import load_config
    from navcmpo.data.build import build_dataset

    cfg = load_config(preset, overrides=[f"data.workers={workers}"])
    t0 = time.perf_counter()
    path = build_dataset(cfg, out, progress=False)
    return describe(path)["counts"]["frames"], time.perf_counter() - t0


def memory_run(preset: str, out: Path, scenes_per_family: int, episodes: int) -> dict:
    sets = [f"data.num_scenes={scenes_per_family}", f"data.episodes_per_scene={episodes}", "data.workers=1",
            "data.families=[cluttered-easy, cluttered-hard, home, commercial]"]
    proc = subprocess.run([sys.executable, "-c", MEMORY_CHILD, str(out), preset, *sets], capture_output=True,
                          text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--memory-episodes", type=int, default=2, help="episodes per scene in the memory runs")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-build-") as tmp:
        tmp = Path(tmp)
        print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
        n1, s1 = timed_build(args.preset, tmp / "w1.zarr", 1)
        print(f"build  workers=1: {n1} frames in {s1:.1f} s = {n1 / s1:.1f} frames/s ({args.preset} preset)")
        n2, s2 = timed_build(args.preset, tmp / "w2.zarr", 2)
        print(f"build  workers=2: {n2} frames in {s2:.1f} s = {n2 / s2:.1f} frames/s; speed-up {s1 / s2:.2f}x "
              f"(load average now {os.getloadavg()[0]:.2f})")
        for per_family in (1, 4):
            m = memory_run(args.preset, tmp / f"mem{per_family}.zarr", per_family, args.memory_episodes)
            print(f"memory {4 * per_family:2d} scenes: {m['frames']} frames, peak RSS {m['rss_mib']:.0f} MiB, "
                  f"peak Python allocations {m['traced_mib']:.1f} MiB")


if __name__ == "__main__":
    main()
