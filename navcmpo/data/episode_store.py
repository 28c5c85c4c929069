"""The `navcmpo.episodes` store: its layout table and the one writer of it (data build, ingest, aggregation).

`LAYOUT` names every appendable array, its per-row shape, dtype, chunk rows
and its origin: `core` arrays are in every store, `sim` ones in stores
recorded in the simulator (data build, aggregation), `external` ones in
ingested stores. navcmpo/data_schemas/episodes.v1.json describes the same arrays.

    frames/<name>    N rows, one per recorded frame, episodes contiguous
    episodes/<name>  E rows, one per episode
    trace/<name>     M rows (sim): the driven poses at the control rate
    scenes/<k>/points (P,3) obstacle points; the scene's attributes on the group
    robots/<name>/{intrinsics, base_to_camera}

Writing a new store (it lives in PATH.partial until `commit`):

    writer = EpisodeWriter.create(out, cfg, origin="sim", parents=[...], attrs={"robot": "dingo"})
    writer.add_robot("dingo", K, T_bc, attrs=robot.to_dict())
    k = writer.add_scene(points, {"family": ..., "spec": ..., "seed": ...})
    writer.append_episode(frames={"rgb": (n,H,W,3), "depth": ..., "pose": ..., ...},
                          episode={"scene": k, "goal": (2,), ...}, trace=(m,3) or None)
    writer.flush()      # a resume point: the progress attribute now counts what is written
    writer.commit()     # validate, mark complete, rename PATH.partial -> PATH; returns PATH

`append_episode` takes exactly the store's columns, by their name inside the
group: `frames` every frames/ array except `episode` (the writer numbers the
episodes), `episode` every episodes/ array except `frame_start`/`num_frames`
(the writer counts them), `source` kept in the episodes attribute `sources`
(zarr v3 has no stable string dtype), and `trace` when the store has trace/
arrays; `frames["trace_index"]` is then the row within the episode's own
trace. Frames and trace are written at once; episode rows at the next
`flush` (or `commit`).

Resume: `create(..., resume=True)` reopens a leftover PATH.partial made with
the same config and truncates every array to the last `flush` (root
attribute `build_progress`), deleting scenes added after it; `progress` then
says where to continue. `abort()` removes the partial store.

Copy and extend: `EpisodeWriter.extend(src, out, cfg, parents=...)` copies
the committed store `src` to PATH.partial without its nested artifacts (the
`labels` group would no longer cover the frames), gives it new lineage
(parents default to `src`) and continues after its last rows: new episodes
may use the existing scenes (`episode["scene"]` < `progress["scenes"]`) or
new ones from `add_scene`. An interrupted extension resumes with
`extend(..., resume=True)`.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navcmpo.artifacts import commit_zarr, create_zarr, parent_ref, partial_path, root_attrs

KIND = "navcmpo.episodes"
CORE, SIM, EXTERNAL = "core", "sim", "external"
FRAME_CHUNK = 8  # small: training reads random frames, and a read decompresses a whole chunk
POINTS_CHUNK = 65536
# Episode end codes of episodes/termination (0 = the recorder's frame limit was reached).
TERMINATIONS = {None: 0, "success": 1, "stuck": 2, "timeout": 3}
PROGRESS_ATTR = "build_progress"  # the name data build gave it first; partial stores of older versions resume


@dataclass(frozen=True)
class Column:
    shape: tuple  # per row; "height", "width" = image size, "waypoints" = trajectory length
    dtype: str
    chunk: int  # rows per chunk
    origin: str  # CORE, SIM or EXTERNAL


LAYOUT = {
    "frames/rgb": Column(("height", "width", 3), "uint8", FRAME_CHUNK, CORE),
    "frames/depth": Column(("height", "width"), "float32", FRAME_CHUNK, CORE),
    "frames/pose": Column((3,), "float32", 4096, CORE),
    "frames/episode": Column((), "int64", 4096, CORE),
    "frames/expert": Column(("waypoints", 3), "float32", 1024, SIM),
    "frames/time": Column((), "float32", 4096, SIM),
    "frames/trace_index": Column((), "int64", 4096, SIM),
    "frames/camera_to_world": Column((4, 4), "float32", 1024, EXTERNAL),
    "episodes/scene": Column((), "int64", 1024, CORE),
    "episodes/goal": Column((2,), "float32", 1024, CORE),
    "episodes/frame_start": Column((), "int64", 1024, CORE),
    "episodes/num_frames": Column((), "int64", 1024, CORE),
    "episodes/start": Column((3,), "float32", 1024, SIM),
    "episodes/success": Column((), "bool", 1024, SIM),
    "episodes/recovery": Column((), "bool", 1024, SIM),
    "episodes/termination": Column((), "int8", 1024, SIM),
    "episodes/geodesic": Column((), "float32", 1024, SIM),
    "episodes/beta": Column((), "float32", 1024, SIM),  # share of expert steps (1 = expert-driven; aggregation < 1)
    "episodes/intrinsics": Column((3, 3), "float32", 1024, EXTERNAL),
    "episodes/base_to_camera": Column((4, 4), "float32", 1024, EXTERNAL),
    "trace/pose": Column((3,), "float32", 8192, SIM),
    "trace/episode": Column((), "int64", 8192, SIM),
}
# Per-episode text, kept as a list attribute of the episodes group: column -> attribute name.
TEXT_COLUMNS = {"episodes/source": ("sources", EXTERNAL)}
# Columns added after stores were first written: the value of the rows written before them.
LATER_COLUMNS = {"episodes/beta": 1.0}
ROBOT_ARRAYS = {"intrinsics": ((3, 3), "float64"), "base_to_camera": ((4, 4), "float64")}
_COUNTED = {"frames": "frames/pose", "episodes": "episodes/scene", "trace": "trace/pose"}  # group -> an array of it


def column_names(origin: str) -> list[str]:
    """The arrays and text columns of a store of `origin` (SIM or EXTERNAL), core ones included."""
    return [name for name, col in LAYOUT.items() if col.origin in (CORE, origin)] + \
        [name for name, (_, o) in TEXT_COLUMNS.items() if o == origin]


def row_shape(name: str, cfg) -> tuple:
    sizes = {"height": cfg.sim.image_height, "width": cfg.sim.image_width, "waypoints": cfg.labels.waypoints}
    return tuple(sizes.get(s, s) for s in LAYOUT[name].shape)


class EpisodeWriter:
    """Appends episodes to a partial episodes store; see the module docstring for the whole API."""

    def __init__(self, group, out, cfg, resumed: bool):
        self.group, self.out, self.resumed = group, Path(out), resumed
        self.shapes = {name: row_shape(name, cfg) for name in LAYOUT}
        present = {f"{g}/{a}" for g, sub in group.groups() for a, _ in sub.arrays()}
        self.columns = [n for n in LAYOUT if n in present]
        self.columns += [n for n, (attr, _) in TEXT_COLUMNS.items() if attr in group["episodes"].attrs]
        self._rows: list[dict] = []  # episode rows waiting for `flush`

    # ---------------------------------------------------------------- opening
    @classmethod
    def create(cls, out, cfg, origin: str, *, parents: list[dict] | None = None, attrs: dict | None = None,
               overwrite: bool = False, resume: bool = False) -> "EpisodeWriter":
        """A new store of `origin` (SIM or EXTERNAL) at `out`.partial, or with `resume` the leftover one continued."""
        group, resumed = create_zarr(out, KIND, cfg.to_dict(), parents, overwrite=overwrite, resume=resume,
                                     attrs=attrs)
        if not resumed:
            names = column_names(origin)
            for name in names:
                grp, arr = name.split("/")
                if name in TEXT_COLUMNS:
                    group.require_group(grp).attrs[TEXT_COLUMNS[name][0]] = []
                    continue
                col, shape = LAYOUT[name], row_shape(name, cfg)
                group.require_group(grp).create_array(arr, shape=(0, *shape), chunks=(col.chunk, *shape),
                                                      dtype=col.dtype)
            if "episodes/termination" in names:
                group["episodes"].attrs["termination_codes"] = {str(v): str(k) for k, v in TERMINATIONS.items()}
            group.require_group("scenes")
            writer = cls(group, out, cfg, False)
            writer._set_progress({"scenes": 0, "frames": 0, "episodes": 0, "trace": 0})
            return writer
        writer = cls(group, out, cfg, True)
        writer._truncate(dict(group.attrs.get(PROGRESS_ATTR) or {}))
        return writer

    @classmethod
    def extend(cls, src, out, cfg, *, parents: list[dict] | None = None, attrs: dict | None = None,
               overwrite: bool = False, resume: bool = False) -> "EpisodeWriter":
        """A copy of the committed store `src` at `out`.partial with new lineage, to append episodes to."""
        import zarr

        from navcmpo.artifacts import open_zarr

        if resume and partial_path(out).exists():
            return cls.create(out, cfg, "", parents=parents, attrs=attrs, resume=True)
        source = open_zarr(src, KIND)
        parents = [parent_ref(str(src), dict(source.attrs))] if parents is None else parents
        group, _ = create_zarr(out, KIND, cfg.to_dict(), parents, overwrite=overwrite)  # checks `out`, made empty
        tmp = partial_path(out)
        shutil.rmtree(tmp)
        nested = {name for name, sub in source.groups() if "schema" in sub.attrs}
        shutil.copytree(src, tmp, ignore=lambda d, names: [n for n in names if Path(d) == Path(src) and n in nested])
        group = zarr.open_group(str(tmp), mode="a")
        group.attrs.update(root_attrs(KIND, cfg.to_dict(), parents, **(attrs or {})))
        origin = SIM if "trace" in dict(group.groups()) else EXTERNAL
        for name, value in LATER_COLUMNS.items():  # a store older than the column: its rows get the default
            grp, arr = name.split("/")
            if LAYOUT[name].origin in (CORE, origin) and arr not in dict(group[grp].arrays()):
                col, rows = LAYOUT[name], group[_COUNTED[grp]].shape[0]
                group[grp].create_array(arr, data=np.full((rows, *col.shape), value, dtype=col.dtype),
                                        chunks=(col.chunk, *col.shape))
        writer = cls(group, out, cfg, False)
        counts = {g: int(group[name].shape[0]) for g, name in _COUNTED.items() if name in writer.columns}
        writer._set_progress({"scenes": len(list(group["scenes"].groups())), **counts})
        return writer

    # ---------------------------------------------------------------- state
    @property
    def progress(self) -> dict:
        """Rows and scenes written up to the last `flush`: {"scenes", "frames", "episodes", "trace"}."""
        return dict(self._progress)

    def _set_progress(self, progress: dict) -> None:
        self._progress = {k: int(progress.get(k, 0)) for k in ("scenes", *_COUNTED)}
        self._written = {k: self._progress[k] for k in ("frames", "trace")}  # rows appended, unflushed ones too
        self._scenes = self._progress["scenes"]
        self._rows = []
        self.group.attrs[PROGRESS_ATTR] = dict(self._progress)

    def _truncate(self, progress: dict) -> None:
        """Drop whatever a killed writer appended after its last `flush`."""
        for name in self.columns:
            grp = name.split("/")[0]
            if name in TEXT_COLUMNS:
                attr = TEXT_COLUMNS[name][0]
                self.group[grp].attrs[attr] = list(self.group[grp].attrs[attr])[: int(progress.get(grp, 0))]
                continue
            self.group[name].resize((int(progress.get(grp, 0)), *self.shapes[name]))
        done = int(progress.get("scenes", 0))
        scenes = self.group["scenes"]
        for key in list(scenes.group_keys()):
            if int(key) >= done:
                del scenes[key]
        self._set_progress(progress)

    # ---------------------------------------------------------------- writing
    def add_robot(self, name: str, intrinsics, base_to_camera, attrs: dict | None = None) -> None:
        """robots/<name>/{intrinsics (3,3), base_to_camera (4,4)}; a robot already recorded is kept as it is."""
        robots = self.group.require_group("robots")
        if name in robots.group_keys():
            return
        rob = robots.create_group(name)
        for key, value in (("intrinsics", intrinsics), ("base_to_camera", base_to_camera)):
            shape, dtype = ROBOT_ARRAYS[key]
            rob.create_array(key, data=np.asarray(value, dtype=dtype).reshape(shape))
        rob.attrs.update(attrs or {})

    def add_scene(self, points, attrs: dict) -> int:
        """scenes/<k>/points (P,3) with the scene's attributes; returns its index k."""
        k = self._scenes
        group = self.group["scenes"].create_group(str(k))
        group.create_array("points", data=np.asarray(points, dtype="float32").reshape(-1, 3), chunks=(POINTS_CHUNK, 3))
        group.attrs.update(attrs)
        self._scenes += 1
        return k

    def set_scene_attrs(self, k: int, attrs: dict) -> None:
        """Update the attributes of scene k (e.g. where a scene file is now)."""
        self.group["scenes"][str(k)].attrs.update(attrs)

    def append_episode(self, frames: dict, episode: dict, trace=None) -> int:
        """Append one episode's frames (and trace) now; its episode row waits for `flush`. Returns its index."""
        self._check_keys("frames", frames, {"episode"})
        self._check_keys("episodes", episode, {"frame_start", "num_frames"})
        has_trace = "trace/pose" in self.columns
        if has_trace == (trace is None):
            raise ValueError(f"this store {'needs' if has_trace else 'has no'} a trace for each episode")
        scene = int(episode["scene"])
        if not 0 <= scene < self._scenes:
            raise ValueError(f"episode scene {scene} is not in the store (scenes 0..{self._scenes - 1}); add_scene first")
        index = self._progress["episodes"] + len(self._rows)
        n = len(frames["pose"])
        values = {f"frames/{k}": v for k, v in frames.items()}
        values["frames/episode"] = np.full(n, index)
        if has_trace:
            values["frames/trace_index"] = self._written["trace"] + np.asarray(frames["trace_index"])
            values["trace/pose"] = trace
            values["trace/episode"] = np.full(len(trace), index)
        for name, value in values.items():
            self.group[name].append(np.asarray(value, dtype=LAYOUT[name].dtype).reshape(-1, *self.shapes[name]), axis=0)
        self._rows.append({**episode, "frame_start": self._written["frames"], "num_frames": n})
        self._written["frames"] += n
        self._written["trace"] += len(trace) if has_trace else 0
        return index

    def _check_keys(self, group: str, given: dict, computed: set) -> None:
        want = {n.split("/")[1] for n in self.columns if n.startswith(group + "/")} - computed
        if set(given) != want:
            raise ValueError(f"{group} of an episode: missing {sorted(want - set(given))}, "
                             f"unknown {sorted(set(given) - want)} (the store's columns: {sorted(want)})")

    def flush(self) -> None:
        """Append the waiting episode rows, then record the progress (last: a writer killed before redoes them)."""
        g = self.group
        for name in self.columns:
            if not name.startswith("episodes/") or not self._rows:
                continue
            key = name.split("/")[1]
            values = [r[key] for r in self._rows]
            if name in TEXT_COLUMNS:
                attr = TEXT_COLUMNS[name][0]
                g["episodes"].attrs[attr] = [*g["episodes"].attrs[attr], *[str(v) for v in values]]
                continue
            g[name].append(np.asarray(values, dtype=LAYOUT[name].dtype).reshape(-1, *self.shapes[name]), axis=0)
        self._set_progress({"scenes": self._scenes, **self._written, "episodes": self._progress["episodes"] + len(self._rows)})

    def commit(self) -> Path:
        """Flush, record the counts, validate and rename PATH.partial to PATH; returns PATH."""
        self.flush()
        p = self._progress
        self.group.attrs["counts"] = {"scenes": p["scenes"], "frames": p["frames"], "episodes": p["episodes"]}
        return commit_zarr(self.group, self.out)

    def abort(self) -> None:
        """Remove the partial store (for writers without --resume, where a partial store is of no use)."""
        shutil.rmtree(partial_path(self.out), ignore_errors=True)
