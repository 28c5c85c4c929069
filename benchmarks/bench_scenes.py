"""Scene preparation from mesh files (issue 12): time and memory against the face count. Prints figures,
writes only to a temporary folder.

    python benchmarks/bench_scenes.py [--faces 10000,100000,1000000] [--no-samurai]

For each face count, the walled test room (tests/sim/rooms.py) is subdivided to about that many faces
and its vertices jittered by 5 mm (like a scan: no face is exactly flat or vertical), then written as
binary PLY. Each file is prepared (read, floor, occupancy from the full mesh, ESDF inputs, points,
render decimation, cache write) in a fresh subprocess that reports its wall time, the time of loading
the prepared geometry (with the ESDF) and its peak resident memory (VmHWM). samurai.urdf from
pybullet_data (125k faces, through PyBullet) is measured the same way as a real asset.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

CHILD = textwrap.dedent("""
    import json, sys, time
    import pybullet, scipy.ndimage, trimesh  # imported before the clock starts
    from navcmpo.sim.mesh_scenes import SceneFileOptions, load_geometry, prepare_scene
    t0 = time.perf_counter()
    spec = prepare_scene(sys.argv[1], SceneFileOptions(), 0.05, sys.argv[2])
    t1 = time.perf_counter()
    geom = load_geometry(spec, 0.05)
    t2 = time.perf_counter()
    meta = json.load(open(spec.source["cache"] + "/meta.json"))
    # VmHWM: this process's own peak (ru_maxrss would start at the parent's size from the fork)
    hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
    print(json.dumps({"prepare_s": t1 - t0, "load_s": t2 - t1, "rss_mib": hwm / 1024,
                      "faces": meta["faces"], "render_faces": meta["render_faces"], "grid": meta["shape"],
                      "points": int(len(geom.points)), "free": meta["free_cells"], "floor": meta["floor_height"]}))
""")


def room_file(out: Path, faces: int, seed: int = 0) -> Path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from shelves import subdivided

    from tests.sim.rooms import room_mesh

    subdivided(room_mesh(), faces, seed).export(out)
    return out


def measure(path: Path, cache: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", CHILD, str(path), str(cache)], capture_output=True, text=True,
                          check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--faces", default="10000,100000,1000000")
    ap.add_argument("--no-samurai", action="store_true")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other work caps the figures)")
    print(f"{'scene':<22} {'faces':>9} {'prepare s':>9} {'load s':>7} {'peak MiB':>8} {'render faces':>12} "
          f"{'grid':>11} {'points':>8}")
    with tempfile.TemporaryDirectory(prefix="bench-scenes-") as tmp:
        tmp = Path(tmp)
        files = [(f"room {int(n):,}", room_file(tmp / f"room{n}.ply", int(n))) for n in args.faces.split(",")]
        if not args.no_samurai:
            import pybullet_data

            files.append(("samurai.urdf", Path(pybullet_data.getDataPath()) / "samurai.urdf"))
        for name, path in files:
            r = measure(path, tmp / "cache")
            grid = "x".join(str(v) for v in r["grid"])
            print(f"{name:<22} {r['faces']:>9,} {r['prepare_s']:>9.2f} {r['load_s']:>7.2f} {r['rss_mib']:>8.0f} "
                  f"{r['render_faces']:>12,} {grid:>11} {r['points']:>8,}")


if __name__ == "__main__":
    main()
