"""What bench_build.py and bench_eval.py share for the Ray backend (issue 25): a local Ray started once and
warmed, the overhead line and the scale-out estimate. Needs the `ray` extra."""

from __future__ import annotations

import os
import time

RAY_CPUS = 2


def _warm(modules: list[str]) -> int:
    import importlib

    for name in modules:
        importlib.import_module(name)
    return os.getpid()


def start_ray(modules: list[str]) -> float:
    """Start a local Ray of RAY_CPUS CPUs and import `modules` in each of its workers; returns the seconds it took
    (what a command line pays once, before its first task)."""
    from navcmpo.cluster import connect
    from navcmpo.config import ClusterConfig

    t0 = time.perf_counter()
    ray = connect(ClusterConfig(backend="ray", local_cpus=RAY_CPUS))
    warm = ray.remote(_warm).options(num_cpus=1)
    ray.get([warm.remote(modules) for _ in range(RAY_CPUS)])
    return time.perf_counter() - t0


def overhead_line(unit: str, local: dict, ray: dict) -> str:
    """Ray's cost against the process pool at equal workers: {workers: rate} each, higher is faster."""
    parts = [f"{w} worker{'s' if w > 1 else ''}: {100 * (local[w] / ray[w] - 1):+.0f}%" for w in sorted(local)]
    return f"Ray time over the pool's ({unit}, same workers; aim within +15%): " + ", ".join(parts)


def scale_out_line(what: str, per_task_s: float, driver_rate: float, cores_per_node: int = 16) -> str:
    """How many tasks in flight (and nodes of `cores_per_node` cores) one driver keeps up with: a task takes
    per_task_s on a worker, the driver takes in driver_rate tasks/s when the tasks cost nothing."""
    tasks = per_task_s * driver_rate
    return (f"scale-out: one {what} takes {per_task_s:.2f} s on one worker; the driver takes in {driver_rate:.1f} "
            f"{what}s/s from tasks that cost nothing, so about {tasks:.0f} workers in flight saturate it "
            f"(~{tasks / cores_per_node:.1f} nodes of {cores_per_node} cores)")
