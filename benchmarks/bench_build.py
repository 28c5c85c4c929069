"""Speed and memory of `data build` (issues 3 and 26). Prints figures, writes only to a temporary folder.

    python benchmarks/bench_build.py [--preset default] [--memory-episodes 2]
    python benchmarks/bench_build.py --scenes-only [--scene-faces 0,500000] [--scene-episodes 48]
    python benchmarks/bench_build.py --ray-only [--ray-episodes 8]      (needs the ray extra)

1. frames/s of the default preset with 1 worker and with 2 workers, run one
   after the other in this process (same machine state), and the speed-up; the
   load average is printed too, since on a shared machine other processes cap it.
2. peak resident memory of a build of 4 and of 16 scenes (1 worker), each in
   a fresh subprocess that reports its own ru_maxrss and tracemalloc peak:
   arrays are appended scene by scene, so the peak must not grow with scenes.
3. one big building: frames/s of a build of `--scene-episodes` episodes in one
   procedural scene (commercial, 1 worker), then in the shelf-and-aisle building
   of benchmarks/shelves.py (seed 0) at each `--scene-faces` count (0 = as
   generated, about 25k faces; else subdivided and jittered to that many), with
   1 worker and with 2 (the episode is the unit of work, so one scene uses both).
   Each building is prepared once before its builds (its time printed apart).
4. the Ray backend beside the process pool (`--ray`, `--ray-only`): frames/s of a build of `--ray-episodes`
   episodes (cluttered-easy, 2 scenes) with 1 and 2 workers on each backend (the fastest of
   `--ray-repeats` runs, the backends taking turns), the same arrays, Ray's overhead
   at equal workers (a local Ray of 2 CPUs, started and warmed once, its start-up printed apart), and a
   simulated scale-out: tasks that replay a recorded episode (no simulation), written by the driver as a
   build writes them, give the episodes/s one driver takes in; with the per-episode time of one worker,
   how many workers saturate it.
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


def timed_build(preset: str, out: Path, workers: int, values: dict | None = None) -> tuple[int, float]:
    """Returns (frames, wall seconds) of one build (config `values` over the preset)."""
    from navcmpo.artifacts import describe
    from navcmpo.config import load_config
    from navcmpo.data.build import build_dataset

    cfg = load_config(preset, overrides=[f"data.workers={workers}"], values=values)
    t0 = time.perf_counter()
    path = build_dataset(cfg, out, progress=False)
    return describe(path)["counts"]["frames"], time.perf_counter() - t0


def memory_run(preset: str, out: Path, scenes_per_family: int, episodes: int) -> dict:
    sets = [f"data.num_scenes={scenes_per_family}", f"data.episodes_per_scene={episodes}", "data.workers=1",
            "data.families=[cluttered-easy, cluttered-hard, home, commercial]"]
    proc = subprocess.run([sys.executable, "-c", MEMORY_CHILD, str(out), preset, *sets], capture_output=True,
                          text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def building_runs(preset: str, tmp: Path, faces: list[int], episodes: int) -> None:
    """Section 3 of the module doc."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from shelves import write_shelves

    from navcmpo.config import load_config
    from navcmpo.sim.mesh_scenes import cache_root, prepare_scene_files

    one = {"data": {"families": ["commercial"], "num_scenes": 1, "episodes_per_scene": episodes}}
    n, s = timed_build(preset, tmp / "proc.zarr", 1, one)
    procedural = n / s
    print(f"one procedural scene (commercial), workers=1: {n} frames in {s:.1f} s = {procedural:.1f} frames/s")
    for count in faces:
        path = write_shelves(tmp / f"shelves-{count}.obj", seed=0, faces=count or None)
        files = {"data": {"families": []}, "scene_files": {"paths": [str(path)], "episodes": episodes}}
        t0 = time.perf_counter()
        spec = prepare_scene_files(load_config(preset, values=files), cache_root(tmp / "b.zarr"))[0]
        meta = json.loads((Path(spec.source["cache"]) / "meta.json").read_text())
        print(f"building {path.name}: {meta['faces']:,} faces, rendered with {meta['render_faces']:,} (clusters "
              f"{meta['render_cluster_m']:g} m), prepared once in {time.perf_counter() - t0:.1f} s")
        speed = {}
        for workers in (1, 2):
            n, s = timed_build(preset, tmp / f"b{count}-{workers}.zarr", workers, files)
            speed[workers] = n / s
            print(f"  workers={workers}: {n} frames in {s:.1f} s = {n / s:.1f} frames/s "
                  f"(load average {os.getloadavg()[0]:.2f})")
        print(f"  procedural / building with 1 worker {procedural / speed[1]:.2f}x; speed-up {speed[2] / speed[1]:.2f}x "
              "from 1 to 2 workers")


class _Replay:
    """A runner of navcmpo.data.parallel that hands back recorded episodes: the driver's side of a build alone."""

    def __init__(self, episodes: list[dict]):
        self.episodes = episodes

    def run(self, task: int):
        return None, [self.episodes[task % len(self.episodes)]]

    def close(self) -> None:
        pass


def driver_rate(preset: str, tmp: Path, recorded: list[dict], head: dict, cluster, count: int) -> float:
    """Episodes/s that a driver takes in and writes (as build_dataset does) from 2 Ray workers replaying `recorded`."""
    from navcmpo.config import load_config
    from navcmpo.data.build import episode_columns
    from navcmpo.data.episode_store import SIM, EpisodeWriter
    from navcmpo.data.parallel import ordered_episodes

    cfg = load_config(preset)
    spool = tmp / "replay.spool"
    spool.mkdir()
    writer = EpisodeWriter.create(tmp / "replay.zarr", cfg, SIM)
    writer.add_scene(head["points"], {"spec": head["spec"], "family": head["family"], "seed": head["seed"]})
    t0 = time.perf_counter()
    for k, (_, episodes) in enumerate(ordered_episodes(_Replay, (recorded,), list(range(count)), 2, spool, [],
                                                       cluster=cluster)):
        for ep in episodes:
            writer.append_episode(*episode_columns(ep, 0))
        if (k + 1) % 8 == 0:
            writer.flush()
    writer.commit()
    return count / (time.perf_counter() - t0)


def ray_runs(preset: str, tmp: Path, episodes: int, repeats: int) -> None:
    """Section 4 of the module doc."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ray_common import overhead_line, scale_out_line, start_ray

    from navcmpo.config import load_config
    from navcmpo.data.build import SceneBuilder, episode_tasks, scene_tasks

    print(f"local Ray started and its 2 workers warmed in {start_ray(['navcmpo.data.build', 'navcmpo.sim.env']):.1f} s "
          "(once per command)")
    build = {"data": {"families": ["cluttered-easy"], "num_scenes": 2, "episodes_per_scene": max(1, episodes // 2)}}
    count = 2 * build["data"]["episodes_per_scene"]
    rates, secs, stores = {}, {}, {}
    for rep in range(repeats):  # the backends take turns, so a change in the machine's load hits both; best kept
        for workers in (1, 2):
            for backend in ("local", "ray"):
                out = tmp / f"{backend}{workers}-{rep}.zarr"
                n, s = timed_build(preset, out, workers, {**build, "cluster": {"backend": backend}})
                if s < secs.get((backend, workers), float("inf")):
                    rates[backend, workers], secs[backend, workers], stores[backend, workers] = n / s, s, out
                print(f"  {backend:5s} workers={workers}: {n} frames in {s:.1f} s = {n / s:.1f} frames/s "
                      f"(load average {os.getloadavg()[0]:.2f})")
    print(f"  same arrays on Ray as with 1 local worker: {same_store(stores['local', 1], stores['ray', 2])}")
    print(f"  best of {repeats}: " + ", ".join(f"{b} {w}: {rates[b, w]:.1f}" for b, w in rates) + " frames/s")
    print("  " + overhead_line("frames/s", {w: rates["local", w] for w in (1, 2)}, {w: rates["ray", w] for w in (1, 2)}))
    cfg = load_config(preset, values=build)
    builder = SceneBuilder(cfg.to_dict())
    try:
        head, recorded = None, []
        for task in episode_tasks(scene_tasks(cfg))[:2]:
            h, eps = builder.run(task)
            head, recorded = head or h, recorded + list(eps)
    finally:
        builder.close()
    frames = sum(len(ep["pose"]) for ep in recorded) / len(recorded)
    rate = driver_rate(preset, tmp, recorded, head, cfg.cluster.model_copy(update={"backend": "ray"}), 64)
    print(f"  driver on Ray: {rate:.1f} replayed episodes/s written ({rate * frames:.0f} frames/s, {frames:.0f} "
          "frames an episode)")
    print("  " + scale_out_line("episode", secs["ray", 1] / count, rate))


def same_store(a: Path, b: Path) -> bool:
    import numpy as np
    import zarr

    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    return all(np.array_equal(ga[k][:], gb[k][:]) for k in ("frames/rgb", "frames/depth", "frames/pose", "frames/expert"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--memory-episodes", type=int, default=2, help="episodes per scene in the memory runs")
    ap.add_argument("--scenes-only", action="store_true", help="only section 3 (one big building)")
    ap.add_argument("--no-scenes", action="store_true", help="without section 3")
    ap.add_argument("--scene-faces", default="0,500000", help="face counts of the building, 0 = as generated")
    ap.add_argument("--scene-episodes", type=int, default=48, help="episodes of each build in section 3")
    ap.add_argument("--ray", action="store_true", help="with section 4 (the Ray backend; needs the ray extra)")
    ap.add_argument("--ray-only", action="store_true", help="only section 4")
    ap.add_argument("--ray-episodes", type=int, default=8, help="episodes of each build in section 4")
    ap.add_argument("--ray-repeats", type=int, default=2, help="section 4: runs of each build, the fastest kept")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-build-") as tmp:
        tmp = Path(tmp)
        if args.ray_only:
            print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
            ray_runs(args.preset, tmp, args.ray_episodes, args.ray_repeats)
            return
        if args.scenes_only:
            print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
            building_runs(args.preset, tmp, [int(v) for v in args.scene_faces.split(",")], args.scene_episodes)
            return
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
        if not args.no_scenes:
            building_runs(args.preset, tmp, [int(v) for v in args.scene_faces.split(",")], args.scene_episodes)
        if args.ray:
            ray_runs(args.preset, tmp, args.ray_episodes, args.ray_repeats)


if __name__ == "__main__":
    main()
