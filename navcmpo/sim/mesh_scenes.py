"""Scenes from files (family `custom`): occupancy, ESDF, obstacle points and a render mesh from a mesh, URDF or SDF.

Preparing a file (once per file content, options and grid resolution; cached):
1. read its parts (navcmpo.sim.mesh_files), turn the up axis to +z and scale to metres;
2. find the floor (navcmpo.sim.mesh_raster.detect_floor) unless given; a mesh without one gets a floor under
   its whole footprint. The scene is shifted so that the floor is at z = 0, where the robots stand;
3. the grid covers the largest connected piece of floor. A cell is free where floor lies under it (upward
   faces up to `obstacle_min`) and no surface passes through the slab from `obstacle_min` to `obstacle_max`
   above it (which holds anything overhanging below a camera under `obstacle_max`), and it belongs to the
   largest connected free region (the insides of closed solids, whose surfaces alone are rasterised, and
   closed-off rooms are occupied). Rasterised from the full mesh, however many faces it has;
4. obstacle points: the slab's surfaces sampled at POINT_SPACING (one per 0.05 x 0.05 x 0.25 m voxel, as the
   generated scenes) plus the edges of floor-less cells, for the labels' OPP distances and critic scores;
5. the render mesh: the parts with their textures or colours, decimated by vertex clustering above
   RENDER_FACES faces (rendering only; the occupancy came from the full mesh); faces of closed solids
   the camera cannot be inside are marked to be drawn one-sided (the rest from both sides). The
   renderer cuts it into RENDER_TILE squares and draws only those in the camera's view.

The cache lives in `<cache_root>/<file stem>-<key>/` (`cache_root(out)` puts it next to an output); the key
hashes the file's content (with the files it references), the options and the resolution. A folder is
written under a temporary name and renamed, so one that exists is complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from navcmpo.errors import NavcmpoError
from navcmpo.sim import mesh_raster as mr
from navcmpo.sim.geometry import POINT_LAYER, POINT_SPACING, SceneGeometry
from navcmpo.sim.mesh_files import SUFFIXES, Part, check_path, content_hash, load_parts, references
from navcmpo.sim.scenes import CUSTOM, SceneSpec

CACHE_DIR = "navcmpo-scene-cache"
CACHE_VERSION = 2  # 2: render faces that are drawn one-sided (s<g>)
RENDER_FACES = 200_000  # faces the renderer gets at most (TinyRenderer time grows with them)
RENDER_CHUNK = 20_000  # faces per PyBullet visual shape: 6 vertices each, its limit is 131072
RENDER_TILE = 2.0  # metres: the render mesh is cut into squares of this side, each hidden while out of view
COLOUR_LEVELS = 6  # per channel, when per-face colours are grouped into single-colour shapes
FLOOR_RGBA = (0.55, 0.55, 0.55, 1.0)
PAD = 2  # occupied cells around the floor


@dataclass(frozen=True)
class SceneFileOptions:
    """What files differ in (config section `scene_files`); `distance_range` only affects episode sampling."""

    up: str = "z"
    scale: float = 1.0
    floor: float | None = None
    obstacle_min: float = 0.1
    obstacle_max: float = 1.0
    distance_range: tuple[float, float] = (4.0, 10.0)

    @classmethod
    def from_config(cls, section) -> "SceneFileOptions":
        return cls(section.up, float(section.scale), section.floor, float(section.obstacle_min),
                   float(section.obstacle_max), tuple(float(v) for v in section.distance_range))

    @classmethod
    def from_dict(cls, d: dict) -> "SceneFileOptions":
        return cls(**{**d, "distance_range": tuple(d["distance_range"])})

    def to_dict(self) -> dict:
        return {**asdict(self), "distance_range": list(self.distance_range)}


def cache_root(out) -> Path:
    """The cache folder for an output file or store: a sibling of it, shared by outputs in that folder."""
    return Path(out).resolve().parent / CACHE_DIR


# ---------------------------------------------------------------- preparing
def prepare_scene(path, options: SceneFileOptions, resolution: float, root) -> SceneSpec:
    """The scene spec of a file, preparing (or reusing) its cached geometry under `root`."""
    path = check_path(path).resolve()
    sha = content_hash(path)
    geometry_options = {k: v for k, v in options.to_dict().items() if k != "distance_range"}
    blob = json.dumps({"sha256": sha, "options": geometry_options, "resolution": float(resolution),
                       "version": CACHE_VERSION}, sort_keys=True)
    folder = Path(root) / f"{re.sub(r'[^A-Za-z0-9_.-]', '_', path.stem)}-{hashlib.sha256(blob.encode()).hexdigest()[:16]}"
    if not (folder / "meta.json").is_file():
        _write_cache(folder, *_prepare(path, options, float(resolution)))
    meta = json.loads((folder / "meta.json").read_text())
    source = {"file": path.name, "path": str(path), "sha256": sha, "options": options.to_dict(), "cache": str(folder)}
    return SceneSpec(CUSTOM, int(sha[:7], 16), tuple(meta["bounds"]), [], FLOOR_RGBA[:3], 0, source=source)


def _world_matrix(options: SceneFileOptions) -> np.ndarray:
    out = np.eye(4)
    if options.up == "y":  # (x, y, z) -> (x, -z, y): the file's +y becomes +z, right-handed
        out[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    out[:3, :3] *= options.scale
    return out


def _prepare(path: Path, options: SceneFileOptions, res: float) -> tuple[dict, dict, dict]:
    """(meta, geometry arrays, render arrays) of a file."""
    t0 = time.perf_counter()
    parts = [p.transformed(_world_matrix(options)) for p in load_parts(path)]
    tri = np.concatenate([p.vertices[p.faces] for p in parts])
    normals, areas = mr.face_normals_areas(tri)
    floor = options.floor if options.floor is not None else mr.detect_floor(tri, normals, areas)
    floor = float(tri[:, :, 2].min()) if floor is None else float(floor)
    tri[:, :, 2] -= floor
    shift = np.eye(4)
    shift[2, 3] = -floor
    parts = [p.transformed(shift) for p in parts]
    lo, hi = tri[:, :, :2].reshape(-1, 2).min(axis=0), tri[:, :, :2].reshape(-1, 2).max(axis=0)
    origin = np.floor(lo / res) * res - PAD * res  # cell centres on multiples of the resolution
    shape = tuple(int(v) for v in (np.ceil((hi - origin) / res).astype(int) + PAD + 1)[::-1])
    on_floor = mr.floor_faces(tri, normals, options.obstacle_min)
    added_floor = areas[on_floor].sum() < mr.MIN_FLOOR_AREA
    if added_floor:  # no floor in the file (or none at the given height): one under the whole footprint
        xs, ys = origin[0] + res * np.arange(shape[1]), origin[1] + res * np.arange(shape[0])
        floor_mask = ((xs >= lo[0]) & (xs <= hi[0]))[None, :] & ((ys >= lo[1]) & (ys <= hi[1]))[:, None]
    else:
        floor_mask = ndimage.binary_closing(mr.rasterise(tri[on_floor][:, :, :2], origin, res, shape, spacing=res))
    (r0, r1), (c0, c1) = _largest_piece(floor_mask)
    floor_mask = floor_mask[r0:r1, c0:c1]
    origin = origin + res * np.array([c0, r0])
    slab = mr.clip_slab(tri, options.obstacle_min, options.obstacle_max)
    occupancy = mr.rasterise(slab[:, :, :2], origin, res, floor_mask.shape) | ~floor_mask
    points = _obstacle_points(slab, floor_mask, occupancy, origin, res, options.obstacle_min)
    # Free cells cut off from the largest free region (inside closed solids such as walls and pillars,
    # whose surfaces alone were rasterised, or closed rooms) are out of reach: they count as occupied.
    labels, n = ndimage.label(~occupancy)
    if n > 1:
        occupancy = labels != 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
    bounds = [float(origin[0] - res / 2), float(origin[1] - res / 2),
              float(origin[0] + res * (floor_mask.shape[1] - 0.5)), float(origin[1] + res * (floor_mask.shape[0] - 0.5))]
    render, cell = _render_arrays(parts, bounds if added_floor else None, ~occupancy, origin, res)
    meta = {"file": path.name, "options": options.to_dict(), "resolution": res, "floor_height": floor,
            "added_floor": bool(added_floor), "origin": [float(v) for v in origin], "shape": list(occupancy.shape),
            "bounds": bounds, "faces": int(len(tri)), "render_faces": int(sum(len(render[k]) for k in render if k[0] == "f")),
            "render_cluster_m": cell, "free_cells": int((~occupancy).sum()), "seconds": time.perf_counter() - t0}
    return meta, {"occupancy": occupancy, "points": points}, render


def _largest_piece(mask: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    """Row and column ranges of the largest 8-connected piece of `mask`, with PAD cells around it."""
    labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
    if n == 0:
        return (0, mask.shape[0]), (0, mask.shape[1])
    piece = labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
    rows, cols = np.nonzero(piece.any(axis=1))[0], np.nonzero(piece.any(axis=0))[0]
    return ((max(0, rows[0] - PAD), min(mask.shape[0], rows[-1] + PAD + 1)),
            (max(0, cols[0] - PAD), min(mask.shape[1], cols[-1] + PAD + 1)))


def _obstacle_points(slab, floor_mask, occupancy, origin, res, z_edge) -> np.ndarray:
    """(P, 3) float32: the slab's surfaces inside the grid, and the centres of floor-less cells at the floor's edge."""
    pts = mr.sample_points(slab, POINT_SPACING, POINT_LAYER)
    h, w = occupancy.shape
    lo, hi = origin - res / 2, origin + res * (np.array([w, h]) - 0.5)
    pts = pts[np.all((pts[:, :2] >= lo) & (pts[:, :2] <= hi), axis=1)]
    edge = ~floor_mask & ndimage.binary_dilation(~occupancy, structure=np.ones((3, 3)))
    r, c = np.nonzero(edge)
    ring = np.column_stack([origin[0] + res * c, origin[1] + res * r, np.full(len(r), z_edge)]).astype(np.float32)
    return np.concatenate([pts, ring])


def _render_groups(parts: list[Part]) -> list[dict]:
    """Single-appearance groups: textured parts as they are, per-face colours split by colour, plain colours merged."""
    out, plain = [], {}
    for p in parts:
        if p.texture is not None:
            out.append({"v": p.vertices, "f": p.faces, "uv": p.uv, "tex": p.texture, "rgba": p.rgba})
        elif p.face_rgba is not None:
            q = np.clip(np.rint(p.face_rgba * (COLOUR_LEVELS - 1)), 0, COLOUR_LEVELS - 1).astype(np.int64)
            keys, inverse = np.unique(q, axis=0, return_inverse=True)
            order = np.argsort(inverse.reshape(-1), kind="stable")
            for key, faces in zip(keys, np.split(p.faces[order], np.cumsum(np.bincount(inverse.reshape(-1)))[:-1])):
                plain.setdefault(tuple(key / (COLOUR_LEVELS - 1)), []).append(_compact(p.vertices, faces))
        else:
            plain.setdefault(tuple(np.round(p.rgba, 3)), []).append((p.vertices, p.faces))
    for rgba, pieces in plain.items():
        offsets = np.cumsum([0] + [len(v) for v, _ in pieces])
        out.append({"v": np.concatenate([v for v, _ in pieces]), "rgba": np.asarray(rgba),
                    "f": np.concatenate([f + o for (_, f), o in zip(pieces, offsets)])})
    return out


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices the faces use, and the faces renumbered to them."""
    used, inverse = np.unique(faces, return_inverse=True)
    return vertices[used], inverse.reshape(-1, 3)


def _decimated(group: dict, cell: float) -> dict:
    vmap, merged, keep = mr.cluster_vertices(group["v"], group["f"], cell)
    out = {**group, "v": merged, "f": vmap[group["f"][keep]]}
    if group.get("uv") is not None:  # a cluster's UV: the mean of its vertices' (rendering only)
        counts = np.bincount(vmap, minlength=len(merged))[:, None]
        out["uv"] = np.stack([np.bincount(vmap, weights=group["uv"][:, d], minlength=len(merged)) for d in range(2)], 1) / counts
    return out


def _render_arrays(parts: list[Part], floor_bounds, free: np.ndarray, origin, res: float) -> tuple[dict, float]:
    """npz arrays of the render mesh (v<g>, f<g>, s<g>, uv<g>, tex<g>, rgba) and the clustering cell used (0 = none)."""
    groups = _render_groups(parts)
    cell = 0.0
    if sum(len(g["f"]) for g in groups) > RENDER_FACES:
        cell = 0.02
        while True:
            small = [_decimated(g, cell) for g in groups]
            if sum(len(g["f"]) for g in small) <= RENDER_FACES:
                break
            cell *= 2
        groups = small
    if floor_bounds is not None:
        x0, y0, x1, y1 = floor_bounds
        groups.append({"v": np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float),
                       "f": np.array([[0, 1, 2], [0, 2, 3]]), "rgba": np.asarray(FLOOR_RGBA)})
    single = np.split(_one_sided(np.concatenate([g["v"][g["f"]] for g in groups]), free, origin, res),
                      np.cumsum([len(g["f"]) for g in groups])[:-1])
    arrays = {"rgba": np.stack([np.asarray(g["rgba"], np.float32) for g in groups])}
    for i, g in enumerate(groups):
        arrays[f"v{i}"], arrays[f"f{i}"] = g["v"].astype(np.float32), g["f"].astype(np.int32)
        arrays[f"s{i}"] = single[i]
        if g.get("tex") is not None:
            arrays[f"uv{i}"], arrays[f"tex{i}"] = g["uv"].astype(np.float32), g["tex"]
    return arrays, cell


def _one_sided(tri: np.ndarray, free: np.ndarray, origin, res: float) -> np.ndarray:
    """(T,) bool: faces whose back the camera never sees, so they are drawn one-sided (half the renderer's work).

    Those of closed, outward-wound surfaces (navcmpo.sim.mesh_raster.closed_solids) whose xy extent holds no
    free cell: the camera is always above a free cell (its base keeps the robot's radius from obstacles, the
    camera sits less than that ahead of it), so it is outside such a solid. Everything else (open
    surfaces, a closed shell around the free floor, inside-out or broken ones) is drawn from both sides.
    """
    comp, closed, lo, hi = mr.closed_solids(tri)
    h, w = free.shape
    table = np.zeros((h + 1, w + 1), np.int64)  # summed-area table of free cells
    table[1:, 1:] = np.cumsum(np.cumsum(free, axis=0), axis=1)
    # the cells whose square overlaps the extent: k from ceil(x / res - 1/2) to floor(x / res + 1/2)
    first = np.clip(np.ceil((lo - origin) / res - 0.5).astype(np.int64), 0, [w, h])  # (C, 2) column, row
    stop = np.clip(np.floor((hi - origin) / res + 0.5).astype(np.int64) + 1, 0, [w, h])
    (c0, r0), (c1, r1) = first.T, stop.T
    inside = table[r1, c1] - table[r0, c1] - table[r1, c0] + table[r0, c0]
    return (closed & (inside == 0))[comp]


def _write_cache(folder: Path, meta: dict, geometry: dict, render: dict) -> None:
    tmp = folder.with_name(f"{folder.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        np.savez_compressed(tmp / "geometry.npz", **geometry)
        np.savez(tmp / "render.npz", **render)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        try:
            tmp.rename(folder)
        except OSError:  # another process finished the same folder first; its copy is identical
            if not (folder / "meta.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------- using a prepared scene
class MeshSceneGeometry(SceneGeometry):
    """A file scene's geometry; episodes start and end in its largest connected free region."""

    def start_cells(self, radius: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
        # connected where the planner can drive (ESDF >= radius; 4-connected: every step is a planner move)
        labels, n = ndimage.label(self.esdf >= radius)
        if n == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        largest = labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
        return np.nonzero(largest & (self.esdf >= radius + margin))


def _cache_folder(spec: SceneSpec, resolution: float) -> Path:
    """The spec's cache folder, prepared again from the file if it is gone or has another resolution."""
    folder = Path(spec.source["cache"])
    meta = folder / "meta.json"
    if meta.is_file() and abs(json.loads(meta.read_text())["resolution"] - resolution) < 1e-9:
        return folder
    again = prepare_scene(spec.source["path"], SceneFileOptions.from_dict(spec.source["options"]), resolution,
                          folder.parent)
    if again.source["sha256"] != spec.source["sha256"]:
        raise NavcmpoError(f"scene file {spec.source['path']} changed since its scene was recorded "
                           f"(sha256 {spec.source['sha256'][:12]}...); restore it or rebuild with the new file")
    return Path(again.source["cache"])


def scene_geometry(spec: SceneSpec, resolution: float = 0.05) -> SceneGeometry:
    """The geometry of any scene spec: a file's prepared (cached) grid and points, or a procedural one's."""
    return load_geometry(spec, resolution) if spec.source is not None else SceneGeometry.from_spec(spec, resolution)


def load_geometry(spec: SceneSpec, resolution: float) -> MeshSceneGeometry:
    folder = _cache_folder(spec, resolution)
    meta = json.loads((folder / "meta.json").read_text())
    with np.load(folder / "geometry.npz") as data:
        occupancy, points = data["occupancy"], data["points"]
    return MeshSceneGeometry(spec, occupancy, meta["origin"], meta["resolution"], points)


def add_render_mesh(p, client: int, spec: SceneSpec,
                    load_texture: Callable[[np.ndarray], int]) -> list[tuple[int, np.ndarray, np.ndarray, list]]:
    """Create the spec's render mesh as visual bodies in a PyBullet client, cut into RENDER_TILE squares.

    Faces get their own vertices with the face normal (TinyRenderer shades by the given normals), and
    both sides (TinyRenderer culls back faces, and scanned or modelled walls are often single surfaces)
    unless they are faces of a closed solid the camera is always outside of (s<g>, see _one_sided).
    Returns (body, lo (3,), hi (3,), rgba) per body: its bounding box and colour, for view culling
    (navcmpo.sim.camera: a body out of view is hidden, so a frame costs the faces in view). `load_texture`
    makes a texture of the client from an (H, W, 3) uint8 image (navcmpo.sim.camera.Renderer.load_texture).
    """
    folder = Path(spec.source["cache"])
    out = []
    with np.load(folder / "render.npz") as data:
        for g, rgba in enumerate(data["rgba"]):
            v, f = data[f"v{g}"], data[f"f{g}"]
            uv = data[f"uv{g}"] if f"uv{g}" in data else None
            texture = None if uv is None else load_texture(data[f"tex{g}"])
            rgba = [float(c) for c in rgba]
            single = data[f"s{g}"] if f"s{g}" in data else np.zeros(len(f), bool)  # caches of version 1: none
            for idx in _tiles(v, f):
                tri = v[f[idx]]  # (k, 3, 3)
                body = _visual_body(p, client, tri, single[idx], None if uv is None else uv[f[idx]], rgba, texture)
                out.append((body, tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0), rgba))
    return out


def _tiles(v: np.ndarray, f: np.ndarray) -> list[np.ndarray]:
    """Indices of the faces `f` by the RENDER_TILE square their centroid lies in, cut into RENDER_CHUNK pieces."""
    key = np.floor(v[f][:, :, :2].mean(axis=1) / RENDER_TILE).astype(np.int64)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    out = []
    for idx in np.split(order, np.cumsum(np.bincount(inverse))[:-1]):
        out += [idx[a:a + RENDER_CHUNK] for a in range(0, len(idx), RENDER_CHUNK)]
    return out


def _visual_body(p, client: int, tri: np.ndarray, single: np.ndarray, uv, rgba: list, texture) -> int:
    """One visual body of triangles `tri` (k, 3, 3) with face normals, UVs (k, 3, 2) and a texture; faces
    not `single` (k,) also get their reverse side (TinyRenderer culls back faces)."""
    normal, _ = mr.face_normals_areas(tri.astype(np.float64))
    both = ~single
    verts = np.concatenate([tri, tri[both][:, ::-1]]).reshape(-1, 3)
    normals = np.repeat(np.concatenate([normal, -normal[both]]), 3, axis=0)
    kwargs = {"vertices": verts.tolist(), "normals": normals.tolist(), "indices": list(range(len(verts))),
              "rgbaColor": rgba}
    if uv is not None:
        kwargs["uvs"] = np.concatenate([uv, uv[both][:, ::-1]]).reshape(-1, 2).tolist()
    shape = p.createVisualShape(p.GEOM_MESH, physicsClientId=client, **kwargs)
    body = p.createMultiBody(0, -1, shape, [0, 0, 0], physicsClientId=client)
    if texture is not None:
        p.changeVisualShape(body, -1, textureUniqueId=texture, physicsClientId=client)
    return body


# ---------------------------------------------------------------- lists of files
def expand_paths(paths) -> list[Path]:
    """Files from `--scene-file` values: files, folders (their scene files, minus meshes that a URDF/SDF in the
    folder references) and .txt lists (one path a line, relative to the list; # comments)."""
    out: list[Path] = []
    for entry in paths:
        entry = Path(entry)
        if entry.is_dir():
            files = sorted(f for f in entry.iterdir() if f.is_file() and f.suffix.lower() in SUFFIXES)
            used = {r.resolve() for f in files if f.suffix.lower() in (".urdf", ".sdf") for r in references(f)}
            files = [f for f in files if f.resolve() not in used]
            if not files:
                raise NavcmpoError(f"scene folder {entry} holds no scene files ({', '.join(SUFFIXES)}); "
                                   "pass a folder with meshes, URDF or SDF files")
            out += files
        elif entry.suffix.lower() == ".txt" and entry.is_file():
            lines = [ln.split("#")[0].strip() for ln in entry.read_text().splitlines()]
            out += expand_paths([entry.parent / ln for ln in lines if ln])
        else:
            out.append(check_path(entry))
    return list(dict.fromkeys(f.resolve() for f in out))


def check_free_space(geometry: SceneGeometry, robot) -> None:
    """One-line errors for a file scene where the robot cannot drive: no free region, or one too small."""
    from navcmpo.sim.episodes import START_CLEARANCE

    src = geometry.spec.source
    opts = src["options"]
    hint = f"check --scale (file units to metres, now {opts['scale']:g}), --up (now {opts['up']}) and the obstacle band"
    rows, cols = geometry.start_cells(robot.radius, START_CLEARANCE)
    if len(rows) == 0:
        raise NavcmpoError(f"scene file {src['file']}: no free floor wide enough for {robot.name} "
                           f"(radius {robot.radius} m); {hint}")
    extent = geometry.resolution * float(np.hypot(np.ptp(rows), np.ptp(cols)))
    if extent < opts["distance_range"][0]:
        raise NavcmpoError(f"scene file {src['file']}: its largest free region is {extent:.1f} m across, under the "
                           f"start-goal range's {opts['distance_range'][0]:g} m; {hint}, or lower scene_files.distance_range")
    if robot.camera_height >= opts["obstacle_max"]:
        raise NavcmpoError(f"scene file {src['file']}: obstacle_max {opts['obstacle_max']:g} m is below the camera "
                           f"of {robot.name} ({robot.camera_height} m); raise the obstacle band's top")


def prepare_scene_files(cfg, root, robot=None) -> list[SceneSpec]:
    """Specs of the config's scene files (scene_files.paths), prepared under `root`; with `robot`
    (an Embodiment), each is checked to have room for it. Errors come before any output is written."""
    options = SceneFileOptions.from_config(cfg.scene_files)
    specs = [prepare_scene(path, options, cfg.sim.grid_resolution, root) for path in expand_paths(cfg.scene_files.paths)]
    if robot is not None:
        for spec in specs:
            check_free_space(load_geometry(spec, cfg.sim.grid_resolution), robot)
    return specs


def find_scene_files(specs: list[SceneSpec], paths, resolution: float, root) -> list[SceneSpec]:
    """Recorded scene specs (a store's) with every file scene's file found and its preparation at hand.

    A file scene's file is the recorded one while its content hash is the recorded one, else the file
    with that hash (taken under the recorded name, so it may be renamed too) among `paths` (`--scene-file`
    values: files, folders, .txt lists); its cache is the recorded one where it still exists, else it
    is prepared again under `root`. Generated scenes pass unchanged. A file that has moved or changed,
    with no given file of its content, is a one-line error.
    """
    out = []
    for spec in specs:
        src = spec.source
        if src is None:
            out.append(spec)
            continue
        path = Path(src["path"])
        if not (path.is_file() and content_hash(path) == src["sha256"]):
            files = expand_paths(paths) if paths else []
            found = next((f for f in files if content_hash(f, src["file"]) == src["sha256"]), None)
            if found is None:
                state = "was changed" if path.is_file() else "is missing"
                given = "no --scene-file given has its content" if paths else "no --scene-file was given"
                raise NavcmpoError(f"scene file {path} {state} since the store was built (sha256 "
                                   f"{src['sha256'][:12]}...) and {given}; pass the file as it was built with "
                                   "--scene-file PATH (a file, folder or .txt list; matched by content)")
            path = found
        cache = Path(src.get("cache", ""))
        where = cache.parent if (cache / "meta.json").is_file() else Path(root)
        out.append(prepare_scene(path, SceneFileOptions.from_dict(src["options"]), resolution, where))
    return out


def scene_caches(specs: list[SceneSpec]) -> list[str]:
    """The prepared cache folders of the file scenes among `specs`: what a worker on another machine needs."""
    return list(dict.fromkeys(s.source["cache"] for s in specs if s.source is not None))


def scene_parents(specs: list[SceneSpec]) -> list[dict]:
    """Lineage entries of file scenes: the file and its content hash."""
    return [{"schema": "navcmpo.scene_file", "id": s.source["sha256"][:16], "path": s.source["path"],
             "sha256": s.source["sha256"]} for s in specs]
