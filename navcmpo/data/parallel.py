"""Episodes recorded by worker processes and handed back in task order (data build, data aggregate).

    for head, episodes in ordered_episodes(Runner, args, tasks, workers, spool, preload): ...

The unit of work is one episode, so one scene with many episodes keeps every worker busy. A runner
(one per process: its simulator, for aggregation its policy too) has `run(task) -> (head, episodes)`,
where `head` is what the writer needs before the task's episodes (a new scene's points, or None) and
`episodes` an iterator of episode dicts, and `close()`. A runner keeps its scene loaded between tasks,
so tasks should come grouped by scene. With workers, each finished episode is saved to the `spool`
folder and read back by the caller in task order, with at most 2 x workers tasks in flight: any
worker count gives the same arrays, and memory holds about one episode per process.

With cluster.backend `ray` the same runners run as Ray tasks (navcmpo.cluster.RayPool): the episodes come
back through the object store instead of the spool, and the files the runner reads (`assets`) are shipped.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from collections import deque
from pathlib import Path

import numpy as np

_RUNNER = None
_NAMES = itertools.count()


def _init(runner_cls, args: tuple) -> None:
    global _RUNNER
    if _RUNNER is not None:  # a Ray worker process serves one run after another
        _RUNNER.close()
    _RUNNER = runner_cls(*args)


def _spool(task, spool: str) -> tuple[object, list[str]]:
    head, episodes = _RUNNER.run(task)
    files = []
    for ep in episodes:
        path = Path(spool) / f"{os.getpid()}-{next(_NAMES)}.npz"
        np.savez(path, **ep)
        files.append(str(path))
    return head, files


def _collect(task) -> tuple[object, list[dict]]:
    head, episodes = _RUNNER.run(task)
    return head, list(episodes)


def _read_spooled(files: list[str]):
    for name in files:
        with np.load(name) as data:
            ep = {key: data[key] for key in data.files}
        Path(name).unlink()
        yield ep


def ordered_episodes(runner_cls, args: tuple, tasks: list, workers: int, spool: Path, preload: list[str], *,
                     cluster=None, assets=(), label=str):
    """Yield (head, episode iterator) per task, in task order, from `workers` processes (inline for one) or,
    with cluster.backend ray, `workers` Ray tasks at a time; a Ray task that fails is a NavcmpoError naming
    label(task)."""
    if cluster is not None and cluster.backend == "ray":
        yield from _ray_episodes(runner_cls, args, tasks, workers, cluster, assets, label)
        return
    if workers <= 1 or len(tasks) <= 1:
        runner = runner_cls(*args)
        try:
            for task in tasks:
                yield runner.run(task)
        finally:
            runner.close()
        return
    # A forkserver is a fresh interpreter (no inherited PyBullet client, torch or zarr threads) that imports
    # `preload` once; workers fork from it instead of each importing numpy/scipy/pybullet again.
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(preload)
    with ctx.Pool(min(workers, len(tasks)), _init, (runner_cls, args)) as pool:
        todo, pending = deque(tasks), deque()
        while todo or pending:
            while todo and len(pending) < 2 * workers:
                pending.append(pool.apply_async(_spool, (todo.popleft(), str(spool))))
            head, files = pending.popleft().get()
            yield head, _read_spooled(files)


def _ray_episodes(runner_cls, args: tuple, tasks: list, workers: int, cluster, assets, label):
    from navcmpo.cluster import RayPool, failure
    from navcmpo.errors import NavcmpoError

    pool = RayPool(cluster, workers, _init, (runner_cls, args), assets)
    for task, result, error in pool.imap(_collect, tasks):
        if error is not None:
            raise NavcmpoError(f"{label(task)} failed on a Ray worker: {failure(error)}")
        head, episodes = result
        yield head, iter(episodes)
