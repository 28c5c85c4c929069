"""The Ray backend of the episode-parallel steps (`data build`, `data aggregate`, `eval`): their pool on a cluster.

    pool = RayPool(cfg.cluster, workers, initializer, initargs, assets)
    for item, result, error in pool.imap(fn, items): ...   # in item order; error None or the Ray error

It stands in for the process pools of navcmpo.data.parallel and navcmpo.eval.benchmark behind the same
calls: a worker process runs `initializer(*initargs)` once (the runner it keeps: simulator, policy) and then
`fn(item)` per task, as a pool process does, so the arrays and records are those of the local run. What differs:
- each item is a Ray task (one CPU), run again up to cluster.max_retries times when its worker process or
  node dies; an exception raised by `fn` is not retried (bad input fails the same way again);
- at most `workers` tasks run and 2 x workers are outstanding (finished, not yet taken in order), as in the pools;
- the files a task reads (a scene file's prepared cache, a checkpoint directory: `assets`) travel as tar
  archives through the object store and are unpacked once per node under its temp dir, named by content hash.
  Every string in initargs and items that names an asset (the path itself, a path inside it, a JSON text
  holding one) is rewritten to the unpacked copy, and back in the results, so no node needs the driver's
  files and the artifact records the driver's paths;
- joining a cluster (cluster.address), the driver ships its own navcmpo package as the job's runtime env
  (py_modules): the workers run the driver's code, so the nodes need only its dependencies and Ray.
A Ray session already started in the process (ray.init) is used as it is.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import tarfile
import tempfile
from collections import deque
from pathlib import Path

from navcmpo.errors import NavcmpoError

HINT = "pip install 'navcmpo[ray]' (in a checkout: pip install -e '.[ray]')"
ASSET_DIR = "navcmpo-assets"  # under each node's temp dir
# a local Ray gives its processes 30 s to register, which a machine busy with other work can miss
LOCAL_TRIES = 3


def require_ray():
    """The ray module, or a one-line NavcmpoError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise NavcmpoError(f"--backend ray needs Ray, which is not installed: {HINT}") from None
    return ray


def connect(cluster):
    """The ray module, joined to cluster.address or to a new local Ray of cluster.local_cpus (None: all cores)."""
    ray = require_ray()
    if ray.is_initialized():
        return ray
    import navcmpo

    for _ in range(1 if cluster.address else LOCAL_TRIES):
        try:
            if cluster.address:
                ray.init(address=cluster.address, runtime_env={"py_modules": [str(Path(navcmpo.__file__).parent)]})
            else:  # a new Ray, not a cluster this machine joined with `ray start`
                ray.init(address="local", num_cpus=cluster.local_cpus, include_dashboard=False)
            return ray
        except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError or a bare Exception here
            ray.shutdown()  # what a start that timed out left running
            error = exc
    where = f"the Ray cluster at {cluster.address}" if cluster.address else "a local Ray"
    raise NavcmpoError(f"could not start or join {where}: {_first_line(error)}; start the head with "
                       "`ray start --head` and pass the address it prints (--address HOST:PORT)")


def check_backend(cluster) -> None:
    """Fail before any output is written: Ray missing, or its cluster unreachable."""
    if cluster.backend == "ray":
        connect(cluster)


def failure(error: BaseException) -> str:
    """One line for a task's Ray error: what the task raised, or that its worker died (after the retries)."""
    ray = require_ray()
    if isinstance(error, ray.exceptions.RayTaskError):
        cause = getattr(error, "cause", None) or error
        return _first_line(cause)
    return f"the Ray worker died on every try ({type(error).__name__})"


def task_died(error: BaseException) -> bool:
    """True where the worker process or node died, False where the task raised."""
    return not isinstance(error, require_ray().exceptions.RayTaskError)


def _first_line(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".strip()
    return text.splitlines()[0][:300]


class RayPool:
    """`workers` Ray tasks at a time, each worker process set up once by initializer(*initargs)."""

    def __init__(self, cluster, workers: int, initializer, initargs: tuple, assets=()):
        self.ray = ray = connect(cluster)
        self.workers = max(1, int(workers))
        shipped = ship(ray, assets)
        # in a list: Ray resolves object refs that are a task's own arguments, and this one a worker reads once
        self.setup = [ray.put((initializer, initargs, shipped))]
        self.remote = ray.remote(_run_task).options(num_cpus=1, max_retries=cluster.max_retries)

    def imap(self, fn, items):
        """Yield (item, fn(item) or None, None or its Ray error) in item order."""
        ray, w = self.ray, self.workers
        todo, outstanding, running = deque(items), deque(), set()
        try:
            while todo or outstanding:
                while todo and len(outstanding) < 2 * w and len(running) < w:
                    item = todo.popleft()
                    ref = self.remote.remote(self.setup, fn, item)
                    outstanding.append((item, ref))
                    running.add(ref)
                item, ref = outstanding[0]
                if ref in running:  # wait for any task, so a free slot is refilled while the first one runs
                    ready, _ = ray.wait(list(running), num_returns=1)
                    running.difference_update(ready)
                    continue
                outstanding.popleft()
                try:
                    result, error = ray.get(ref), None
                except ray.exceptions.RayError as exc:
                    result, error = None, exc
                yield item, result, error
        finally:  # a run that stopped early (failed, interrupted) leaves no task running for nothing
            for ref in running:
                ray.cancel(ref)


# ---------------------------------------------------------------- on a worker
_SETUP = {"key": None, "paths": None}


def _run_task(setup: list, fn, item):
    """One task on a worker: set the process up for this pool once, then fn(item) on the local copies."""
    import ray

    key = setup[0].hex()
    if _SETUP["key"] != key:
        initializer, initargs, shipped = ray.get(setup[0])
        paths = Relocation(unpack(ray, shipped))
        initializer(*paths.apply(initargs))
        _SETUP.update(key=key, paths=paths)
    paths = _SETUP["paths"]
    return paths.undo(fn(paths.apply(item)))


# ---------------------------------------------------------------- assets
def ship(ray, paths) -> list[tuple]:
    """(path as given, its absolute path on the driver, content digest, object ref of its tar archive) for
    files or folders."""
    out = []
    for given in dict.fromkeys(str(p) for p in paths):
        digest, data = pack(Path(given))
        out.append((given, str(Path(given).resolve()), digest, ray.put(data)))
    return out


def pack(path: Path) -> tuple[str, bytes]:
    """An uncompressed tar of `path` (a file or folder) with times and owners cleared, so the same content
    gives the same digest and a node unpacks it once."""
    def clean(info: tarfile.TarInfo) -> tarfile.TarInfo:
        info.mtime, info.uid, info.gid, info.uname, info.gname = 0, 0, 0, "", ""
        return info

    if not path.exists():
        raise NavcmpoError(f"{path}: no such file or folder to send to the Ray workers")
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        tar.add(path, arcname=path.name, filter=clean)
    data = buf.getvalue()
    return hashlib.sha256(data).hexdigest()[:20], data


def unpack(ray, shipped: list[tuple]) -> list[tuple[str, str, str]]:
    """(path as given on the driver, its absolute path there, its unpacked copy on this node) per asset."""
    root = Path(tempfile.gettempdir()) / ASSET_DIR
    out = []
    for given, absolute, digest, ref in shipped:
        folder = root / digest
        if not folder.is_dir():
            tmp = root / f"{digest}.partial-{os.getpid()}"
            tmp.mkdir(parents=True, exist_ok=True)
            with tarfile.open(fileobj=io.BytesIO(ray.get(ref)), mode="r") as tar:
                if hasattr(tarfile, "data_filter"):
                    tar.extractall(tmp, filter="data")
                else:  # Python without extraction filters: our own archive, written by pack
                    tar.extractall(tmp)
            try:
                tmp.rename(folder)
            except OSError:  # another process on this node unpacked the same archive first
                import shutil

                shutil.rmtree(tmp, ignore_errors=True)
        out.append((given, absolute, str(folder / Path(absolute).name)))
    return out


class Relocation:
    """Rewrites the strings that name shipped paths to their local copies (apply) and back (undo).

    A string equal to a path as given is replaced whole; an absolute path is also replaced where it
    starts a longer path or sits in a JSON text (followed by the end, `/`, `"` or `\\`)."""

    def __init__(self, paths: list[tuple[str, str, str]]):
        """paths: (as given, absolute on the driver, local copy) per asset."""
        self.forward = self._rules({**{g: local for g, _, local in paths}, **{a: local for _, a, local in paths}})
        self.backward = self._rules({local: a for _, a, local in paths})

    @staticmethod
    def _rules(mapping: dict) -> tuple[dict, list]:
        subs = []
        for old in sorted((k for k in mapping if os.path.isabs(k)), key=len, reverse=True):
            new = mapping[old]
            for o, n in {(old, new), (json.dumps(old)[1:-1], json.dumps(new)[1:-1])}:
                subs.append((re.compile(re.escape(o) + r'(?=$|[/"\\])'), n.replace("\\", "\\\\")))
        return mapping, subs

    def apply(self, value):
        return _rewrite(value, *self.forward)

    def undo(self, value):
        return _rewrite(value, *self.backward)


def _rewrite(value, whole: dict, subs: list):
    """`value` with its strings rewritten, through dicts, lists, tuples and dataclasses (others kept)."""
    if not whole:
        return value
    if isinstance(value, str):
        if value in whole:
            return whole[value]
        for pattern, new in subs:
            value = pattern.sub(new, value)
        return value
    if isinstance(value, dict):
        return {k: _rewrite(v, whole, subs) for k, v in value.items()}
    if isinstance(value, list):
        return [_rewrite(v, whole, subs) for v in value]
    if isinstance(value, tuple):
        items = [_rewrite(v, whole, subs) for v in value]
        return type(value)(*items) if hasattr(value, "_fields") else tuple(items)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.replace(value, **{f.name: _rewrite(getattr(value, f.name), whole, subs)
                                             for f in dataclasses.fields(value) if f.init})
    return value
