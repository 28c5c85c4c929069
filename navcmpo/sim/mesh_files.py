"""Reading scene files into triangle parts: meshes through trimesh, URDF / SDF through PyBullet.

A `Part` is a piece of surface with one appearance: a colour, a texture with
per-vertex UVs, or per-face colours (vertex colours are averaged per face).
URDF and SDF files are loaded by PyBullet, which resolves their kinematic
tree; the mesh geometry of every visual shape (collision shapes when a body
has no visual ones) is then read with trimesh and placed at its world pose.
Coordinates are the file's own (units and up axis unchanged); `content_hash`
covers the file and the files it references, so an edited mesh or texture
gives a new hash. Shapes: V vertices, F faces.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navcmpo.errors import NavcmpoError

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
ROBOT_SUFFIXES = (".urdf", ".sdf")
SUFFIXES = MESH_SUFFIXES + ROBOT_SUFFIXES
_GEOM_SPHERE, _GEOM_BOX, _GEOM_CYLINDER, _GEOM_MESH, _GEOM_CAPSULE = 2, 3, 4, 5, 7  # pybullet.GEOM_*
_SCHEMES = ("package://", "model://", "file://")


@dataclass
class Part:
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    rgba: np.ndarray  # (4,) float in [0, 1]
    uv: np.ndarray | None = None  # (V, 2), with `texture`
    texture: np.ndarray | None = None  # (H, W, 3) uint8
    face_rgba: np.ndarray | None = None  # (F, 4) float in [0, 1]

    def transformed(self, matrix: np.ndarray) -> "Part":
        v = self.vertices @ matrix[:3, :3].T + matrix[:3, 3]
        faces = self.faces if np.linalg.det(matrix[:3, :3]) > 0 else self.faces[:, ::-1]  # keep the winding outward
        return Part(v, faces, self.rgba, self.uv, self.texture, self.face_rgba)


def check_path(path) -> Path:
    """The file as a Path, or a one-line error for a missing file or a format nobody reads."""
    path = Path(path)
    if not path.is_file():
        raise NavcmpoError(f"scene file {path} does not exist; pass an existing mesh, URDF or SDF file")
    if path.suffix.lower() not in SUFFIXES:
        raise NavcmpoError(f"scene file {path}: format {path.suffix or '(no suffix)'} is not read; "
                           f"use one of {', '.join(SUFFIXES)}")
    return path


def load_parts(path) -> list[Part]:
    """All triangle parts of a scene file, in the file's coordinates; errors on empty or non-finite meshes."""
    path = check_path(path)
    if path.suffix.lower() in ROBOT_SUFFIXES:
        parts = _load_with_pybullet(path)
    else:
        parts = _load_mesh(path, np.ones(3))
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        raise NavcmpoError(f"scene file {path} has no triangles (an empty mesh or a point cloud); "
                           "pass a mesh with faces")
    bad = sum(int((~np.isfinite(p.vertices)).any(axis=1).sum()) for p in parts)
    if bad:
        raise NavcmpoError(f"scene file {path} has {bad} vertices that are NaN or infinite; "
                           "repair the mesh (remove those vertices) and try again")
    return parts


def content_hash(path, name: str | None = None) -> str:
    """sha256 (hex) over the file and the files it references (materials, textures, meshes), with their names;
    `name` stands for the file's own name (the hash it had under that name, for a renamed file)."""
    path = check_path(path)
    h = hashlib.sha256()
    for file in [path, *references(path)]:
        h.update((name if file == path and name is not None else file.name).encode())
        with open(file, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------- meshes
def _load_mesh(path: Path, scale: np.ndarray) -> list[Part]:
    import trimesh

    try:
        # process=False keeps the file's vertices as they are (NaNs are reported, not silently merged away)
        scene = trimesh.load(str(path), force="scene", process=False)
    except Exception as exc:
        raise NavcmpoError(f"scene file {path} cannot be read ({type(exc).__name__}: {exc})".splitlines()[0]
                           + "; check that it is a valid mesh file") from exc
    parts = []
    for mesh in scene.dump(concatenate=False) if hasattr(scene, "dump") else [scene]:
        if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces):
            parts.append(_part(mesh, scale))
    return parts


def _part(mesh, scale: np.ndarray) -> Part:
    v = np.asarray(mesh.vertices, dtype=np.float64) * scale
    f = np.asarray(mesh.faces, dtype=np.int64)
    vis = mesh.visual
    if vis.kind == "texture":
        mat = vis.material
        rgba = np.asarray(getattr(mat, "main_color", [178, 178, 178, 255]), dtype=np.float64) / 255
        image = getattr(mat, "image", None)
        if image is None:
            image = getattr(mat, "baseColorTexture", None)
        uv = getattr(vis, "uv", None)
        if image is not None and uv is not None and len(uv) == len(v):
            return Part(v, f, np.ones(4), np.asarray(uv, dtype=np.float64), np.asarray(image.convert("RGB")))
        return Part(v, f, rgba)
    if vis.kind in ("vertex", "face"):
        return Part(v, f, np.ones(4), face_rgba=np.asarray(vis.face_colors, dtype=np.float64) / 255)
    return Part(v, f, np.array([0.7, 0.7, 0.7, 1.0]))


# ---------------------------------------------------------------- URDF / SDF
@contextlib.contextmanager
def _quiet():
    """Silence PyBullet's C-level prints (they would mix into the CLI's tables on stdout)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


def _load_with_pybullet(path: Path) -> list[Part]:
    import pybullet as p

    _xml_meshes(path)  # names a missing mesh before PyBullet fails with a vaguer message
    with _quiet():
        cid = p.connect(p.DIRECT)
    try:
        with _quiet():
            try:
                if path.suffix.lower() == ".urdf":
                    bodies = [p.loadURDF(str(path), useFixedBase=True, physicsClientId=cid)]
                else:
                    bodies = list(p.loadSDF(str(path), physicsClientId=cid))
            except p.error as exc:
                raise NavcmpoError(f"scene file {path}: PyBullet cannot load it ({exc}); "
                                   "check the file and the meshes it references") from exc
        parts = []
        for body in bodies:
            parts += _body_parts(p, cid, body, path.parent)
        return parts
    finally:
        p.disconnect(cid)


def _body_parts(p, cid: int, body: int, base_dir: Path) -> list[Part]:
    """A body's visual shapes at their world poses; its collision shapes when it has no visual ones."""
    visual = p.getVisualShapeData(body, physicsClientId=cid)
    out = []
    if visual:
        # visual frames are relative to the URDF link frame
        for shape in visual:
            frame = _link_frame(p, cid, body, shape[1]) @ _matrix(shape[5], shape[6])
            for part in _shape_parts(shape[2], shape[3], shape[4], base_dir):
                part.rgba = part.rgba * np.asarray(shape[7])
                if part.face_rgba is not None:
                    part.face_rgba = part.face_rgba * np.asarray(shape[7])
                out.append(part.transformed(frame))
        return out
    for link in range(-1, p.getNumJoints(body, physicsClientId=cid)):
        for shape in p.getCollisionShapeData(body, link, physicsClientId=cid):
            # collision frames are relative to the link's centre of mass
            frame = _com_frame(p, cid, body, link) @ _matrix(shape[5], shape[6])
            out += [part.transformed(frame) for part in _shape_parts(shape[2], shape[3], shape[4], base_dir)]
    return out


def _shape_parts(kind: int, dims, filename: bytes, base_dir: Path) -> list[Part]:
    import trimesh

    grey = np.array([0.7, 0.7, 0.7, 1.0])
    if kind == _GEOM_MESH:
        name = filename.decode() if isinstance(filename, bytes) else str(filename)
        file = Path(name) if Path(name).is_absolute() else base_dir / name
        return _load_mesh(file, np.asarray(dims[:3], dtype=np.float64))
    if kind == _GEOM_BOX:
        mesh = trimesh.creation.box(extents=dims[:3])
    elif kind == _GEOM_SPHERE:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=dims[0])
    elif kind == _GEOM_CYLINDER:
        mesh = trimesh.creation.cylinder(radius=dims[1], height=dims[0], sections=24)
    elif kind == _GEOM_CAPSULE:
        mesh = trimesh.creation.capsule(height=dims[0], radius=dims[1], count=[16, 8])
    else:  # planes (infinite) and heightfields have no bounded surface: the scene's floor stands in for them
        return []
    return [Part(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64), grey)]


def _matrix(pos, orn) -> np.ndarray:
    import pybullet as p

    out = np.eye(4)
    out[:3, :3] = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    out[:3, 3] = pos
    return out


def _com_frame(p, cid: int, body: int, link: int) -> np.ndarray:
    if link < 0:
        return _matrix(*p.getBasePositionAndOrientation(body, physicsClientId=cid))
    state = p.getLinkState(body, link, physicsClientId=cid)
    return _matrix(state[0], state[1])


def _link_frame(p, cid: int, body: int, link: int) -> np.ndarray:
    if link >= 0:
        state = p.getLinkState(body, link, physicsClientId=cid)
        return _matrix(state[4], state[5])
    # the base's pose is its centre of mass; its link frame sits at the inverse of the inertial offset
    info = p.getDynamicsInfo(body, -1, physicsClientId=cid)
    return _com_frame(p, cid, body, -1) @ np.linalg.inv(_matrix(info[3], info[4]))


# ---------------------------------------------------------------- references
def _resolve(ref: str, base_dir: Path) -> Path | None:
    """A referenced file relative to the referring file's folder (URI schemes tried from its parents)."""
    for scheme in _SCHEMES:
        if ref.startswith(scheme):
            rest = Path(ref[len(scheme):])
            for root in [base_dir, *base_dir.parents[:3]]:
                for cand in (root / rest, root / Path(*rest.parts[1:]) if len(rest.parts) > 1 else None):
                    if cand is not None and cand.is_file():
                        return cand
            return None
    cand = Path(ref) if Path(ref).is_absolute() else base_dir / ref
    return cand if cand.is_file() else None


def _xml_meshes(path: Path) -> list[Path]:
    """The mesh files a URDF / SDF references; a one-line error naming the first missing one."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise NavcmpoError(f"scene file {path} is not valid XML ({exc}); fix the file") from exc
    refs = [m.get("filename") for m in root.iter("mesh") if m.get("filename")]
    refs += [(u.text or "").strip() for m in root.iter("mesh") for u in m.iter("uri")]
    out = []
    for ref in refs:
        found = _resolve(ref, path.parent)
        if found is None:
            raise NavcmpoError(f"scene file {path} references mesh {ref!r}, which does not exist; "
                               f"put it where the file points (relative to {path.parent}) or fix the path")
        out.append(found)
    return out


def references(path: Path) -> list[Path]:
    """Existing files that `path` references (sorted, unique): meshes of a URDF/SDF, materials and textures."""
    suffix = path.suffix.lower()
    found: list[Path] = []
    if suffix in ROBOT_SUFFIXES:
        for mesh in _xml_meshes(path):
            found += [mesh, *references(mesh)]
    elif suffix == ".obj":
        for lib in _text_refs(path, r"^\s*mtllib\s+(.+?)\s*$"):
            found += [lib, *_text_refs(lib, r"^\s*map_\w+\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$")]
    elif suffix == ".gltf":
        try:
            doc = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            doc = {}
        uris = [item.get("uri", "") for key in ("buffers", "images") for item in doc.get(key, [])]
        found += [f for f in (_resolve(u, path.parent) for u in uris if u and not u.startswith("data:")) if f]
    return sorted(set(found))


def _text_refs(path: Path, pattern: str) -> list[Path]:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return []
    names = re.findall(pattern, text, flags=re.MULTILINE)
    return [f for f in (_resolve(n, path.parent) for n in names) if f]
