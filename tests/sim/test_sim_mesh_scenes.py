"""Scenes from files: occupancy, ESDF, geodesics, points and rendering of a room built here (tests/sim/rooms.py)."""

import json
import math

import numpy as np
import pytest
import trimesh

from navcmpo.errors import NavcmpoError
from navcmpo.sim import mesh_scenes
from navcmpo.sim.camera import Renderer
from navcmpo.sim.geometry import SceneGeometry
from navcmpo.sim.mesh_raster import lattice
from navcmpo.sim.mesh_scenes import SceneFileOptions, expand_paths, load_geometry, prepare_scene
from navcmpo.sim.robots import get_robot
from tests.sim.rooms import room_boxes, write_room

RES = 0.05


def prepared(tmp_path, name="room.ply", options=SceneFileOptions(), **room):
    path = write_room(tmp_path / name, **room)
    spec = prepare_scene(path, options, RES, tmp_path / "cache")
    return spec, load_geometry(spec, RES)


def occupied(geom, xy) -> bool:
    rc = geom.world_to_cell(np.asarray(xy, float))
    return not geom.inside(rc) or bool(geom.occupancy[tuple(rc)])


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return prepared(tmp_path_factory.mktemp("room"))


def test_occupancy_cells(room):
    spec, geom = room
    assert spec.family == "custom" and spec.source["file"] == "room.ply" and len(spec.source["sha256"]) == 64
    assert isinstance(geom, SceneGeometry)
    for xy in [(5.0, 1.0), (5.0, 5.0), (7.5, 3.0), (7.05, 2.6), (1.5, 4.5), (-0.1, 3.0), (10.1, 3.0), (3.0, 6.1)]:
        assert occupied(geom, xy), xy  # walls, the pillar (inside too), the table top overhang, the outer walls
    for xy in [(5.0, 3.0), (2.0, 1.0), (2.0, 3.0), (8.5, 3.0), (0.1, 0.1)]:
        assert not occupied(geom, xy), xy  # the doorway, under the beam (above the band), open floor
    outside = geom.cell_to_world(np.array([0, 0]))
    assert occupied(geom, outside)  # beyond the floor
    # a wall's footprint is at most a cell wider on each side than the wall itself (cells it touches)
    row = geom.world_to_cell(np.array([0.0, 1.5]))[0]
    xs = geom.cell_to_world(np.stack([np.full(geom.occupancy.shape[1], row), np.arange(geom.occupancy.shape[1])], 1))[:, 0]
    wall = xs[geom.occupancy[row] & (xs > 4.0) & (xs < 6.0)]
    assert 4.85 <= wall.min() <= 4.9 + 1e-9 and 5.1 - 1e-9 <= wall.max() <= 5.15


def test_esdf_at_known_points(room):
    _, geom = room
    for xy, dist in [((2.0, 1.0), 1.0), ((0.5, 3.0), 0.5), ((6.0, 3.0), 1.0), ((9.2, 5.5), 0.5)]:
        assert geom.esdf_at(np.array(xy)) == pytest.approx(dist, abs=RES), xy
    assert geom.esdf_at(np.array([7.5, 3.0])) < -0.4  # inside the pillar: negative, about half its width


def test_geodesic_around_the_pillar(room):
    _, geom = room
    field = geom.geodesic(np.array([9.0, 3.0]), 0.05)
    d = float(field.distance_at(np.array([6.0, 3.0])))
    # around a corner of the 1 x 1 m pillar: 2 * hypot(1, 0.5) + 1 = 3.24 m for a point; a little more inflated
    assert 3.15 < d < 3.45
    d_door = float(field.distance_at(np.array([2.0, 3.0])))
    assert d_door > 7.0 and np.isfinite(d_door)  # through the doorway, around the pillar


def test_rendered_depth_matches_the_wall_distance(room):
    spec, _ = room
    robot = get_robot("dingo")
    r = Renderer(32, 32, 0.1, 5.0)
    try:
        r.set_scene(spec)
        rgb, depth = r.render(np.array([2.5, 2.0, math.pi]), robot)  # facing the wall at x = 0
        # the camera sits camera_forward ahead of the base: the wall is 2.5 - 0.15 m along the optical axis
        assert depth[16, 16] == pytest.approx(2.5 - robot.camera_forward, abs=0.02)
        rgb, depth = r.render(np.array([5.5, 3.0, 0.0]), robot)  # facing the red pillar 1.5 m ahead
        assert depth[16, 16] == pytest.approx(1.5 - robot.camera_forward, abs=0.02)
        red = rgb[16, 16].astype(int)
        assert red[0] > red[1] + 40 and red[0] > red[2] + 40  # the file's face colour
    finally:
        r.close()


def test_bodies_out_of_view_are_hidden_and_the_images_stay_the_same(room):
    spec, geom = room
    robot = get_robot("go2")  # body sway: the culling follows the swaying camera
    culled, full = Renderer(24, 32, 0.1, 5.0), Renderer(24, 32, 0.1, 5.0)
    try:
        culled.set_scene(spec)
        full.set_scene(spec)
        full._culler = None  # every body drawn every frame
        assert len(culled._culler.ids) > 10  # the 10 x 6 m room in 2 m tiles
        rng = np.random.default_rng(0)
        rows, cols = geom.start_cells(robot.radius, 0.2)
        hidden = []
        for k in range(12):
            i = rng.integers(len(rows))
            x, y = geom.cell_to_world(np.array([rows[i], cols[i]]))
            pose = np.array([x, y, rng.uniform(-math.pi, math.pi)])
            a, b = culled.render(pose, robot, 0.3 * k), full.render(pose, robot, 0.3 * k)
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]), pose
            hidden.append(1 - culled._culler.shown.mean())
        assert min(hidden) > 0.1  # every view leaves tiles out (behind the camera at least)
    finally:
        culled.close()
        full.close()


def test_closed_solids_outside_the_free_floor_are_drawn_one_sided(tmp_path, room, monkeypatch):
    from navcmpo.sim.mesh_raster import closed_solids

    box = trimesh.creation.box(extents=[1, 1, 1])
    sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[0, 1, 2]], process=False)
    tri = np.concatenate([box.triangles, box.triangles[:, ::-1] + 3, sheet.triangles + 6])  # outward, inside-out, open
    comp, closed, lo, hi = closed_solids(tri)
    assert closed[comp].tolist() == [True] * 12 + [False] * 13
    np.testing.assert_allclose([lo[comp[0]], hi[comp[0]]], [[-0.5, -0.5], [0.5, 0.5]])
    spec, geom = room
    with np.load(f"{spec.source['cache']}/render.npz") as data:
        one = {tuple(np.round(data[f"v{g}"][data[f"f{g}"]].reshape(-1, 3).mean(axis=0), 1)): bool(data[f"s{g}"].all())
               for g in range(len(data["rgba"]))}
    pillar = next(v for k, v in one.items() if abs(k[0] - 7.5) < 0.2 and abs(k[1] - 3.0) < 0.2)
    assert pillar and not all(one.values())  # the pillar one-sided; the floor slab (free floor above it) is not
    # the same images as with every face drawn from both sides
    monkeypatch.setattr(mesh_scenes, "_one_sided", lambda tri, *args: np.zeros(len(tri), bool))
    monkeypatch.setattr(mesh_scenes, "CACHE_VERSION", -1)  # a cache of its own
    both = prepare_scene(spec.source["path"], SceneFileOptions(), RES, tmp_path / "cache")
    robot = get_robot("dingo")
    a, b = Renderer(24, 32), Renderer(24, 32)
    try:
        a.set_scene(spec)
        b.set_scene(both)
        for pose in ([2.5, 2.0, math.pi], [5.5, 3.0, 0.0], [8.8, 1.0, 2.0], [3.0, 4.8, -0.7]):
            ra, rb = a.render(np.array(pose), robot), b.render(np.array(pose), robot)
            assert np.array_equal(ra[0], rb[0]) and np.array_equal(ra[1], rb[1]), pose
    finally:
        a.close()
        b.close()


def test_up_axis_and_scale(tmp_path, room):
    _, geom = room
    _, y_up = prepared(tmp_path, "room_y.ply", SceneFileOptions(up="y"), up="y")
    assert np.array_equal(y_up.occupancy, geom.occupancy) and y_up.origin == pytest.approx(geom.origin)
    spec, wrong = prepared(tmp_path, "room_y.ply", SceneFileOptions(up="z"), up="y")
    assert wrong.occupancy.shape != geom.occupancy.shape  # read Z-up, the room stands on its side
    _, cm = prepared(tmp_path, "room_cm.obj", SceneFileOptions(scale=0.01), scale=0.01)
    assert np.array_equal(cm.occupancy, geom.occupancy)


def test_floor_is_detected_and_moved_to_zero(tmp_path, room):
    _, geom = room
    spec, high = prepared(tmp_path, "high.ply", offset=(0.0, 0.0, 3.0))
    meta = json.loads((tmp_path / "cache" / spec.source["cache"].split("/")[-1] / "meta.json").read_text())
    assert meta["floor_height"] == pytest.approx(3.0) and not meta["added_floor"]
    assert np.array_equal(high.occupancy, geom.occupancy)
    assert high.points[:, 2].min() >= 0.1 - 1e-6 and high.points[:, 2].max() <= 1.0 + 1e-6


def test_mesh_without_floor_gets_one(tmp_path, room):
    _, geom = room
    spec, nofloor = prepared(tmp_path, "nofloor.ply", floor=False)
    meta = json.loads((tmp_path / "cache" / spec.source["cache"].split("/")[-1] / "meta.json").read_text())
    assert meta["added_floor"] and meta["floor_height"] == pytest.approx(0.0)
    for xy in [(5.0, 3.0), (2.0, 1.0), (8.5, 3.0)]:
        assert not occupied(nofloor, xy)
    for xy in [(5.0, 1.0), (7.5, 3.0), (1.5, 4.5)]:
        assert occupied(nofloor, xy)


def test_non_watertight_and_disconnected_parts(tmp_path, room):
    _, geom = room
    parts = []
    for m in room_boxes():  # open boxes: every face pointing up above 2 m removed
        keep = ~((m.face_normals[:, 2] > 0.9) & (m.triangles_center[:, 2] > 2.0))
        parts.append(trimesh.Trimesh(m.vertices, m.faces[keep], process=False))
    mesh = trimesh.util.concatenate(parts)
    assert not mesh.is_watertight and len(mesh.split(only_watertight=False)) > 5
    mesh.export(tmp_path / "open.stl")
    spec = prepare_scene(tmp_path / "open.stl", SceneFileOptions(), RES, tmp_path / "cache")
    assert np.array_equal(load_geometry(spec, RES).occupancy, geom.occupancy)


def test_obstacle_points_lie_on_the_band(room):
    _, geom = room
    pts = geom.points
    assert len(pts) > 1000 and pts[:, 2].min() >= 0.1 - 1e-6 and pts[:, 2].max() <= 1.0 + 1e-6
    pillar = pts[(np.abs(pts[:, 0] - 7.5) <= 0.5 + 1e-6) & (np.abs(pts[:, 1] - 3.0) <= 0.5 + 1e-6)]
    assert len(pillar) > 100
    beam = pts[(pts[:, 1] > 0.9) & (pts[:, 1] < 1.1) & (pts[:, 0] > 0.5) & (pts[:, 0] < 4.5)]
    assert len(beam) == 0  # the beam is above the band


def test_largest_region_only(tmp_path):
    # a closed 1.2 x 1.2 m pen in a corner of the room: free inside but out of reach, so occupied
    pen = [trimesh.creation.box(extents=e, transform=trimesh.transformations.translation_matrix(c))
           for e, c in [([1.4, 0.1, 1], [9.2, 4.45, 0.5]), ([1.4, 0.1, 1], [9.2, 5.75, 0.5]),
                        ([0.1, 1.4, 1], [8.55, 5.1, 0.5]), ([0.1, 1.4, 1], [9.85, 5.1, 0.5])]]
    trimesh.util.concatenate(room_boxes() + pen).export(tmp_path / "pen.ply")
    spec = prepare_scene(tmp_path / "pen.ply", SceneFileOptions(), RES, tmp_path / "cache")
    geom = load_geometry(spec, RES)
    assert occupied(geom, (9.2, 5.1)) and not occupied(geom, (2.0, 3.0)) and not occupied(geom, (8.3, 5.1))
    rows, cols = geom.start_cells(0.3, 0.2)
    xy = geom.cell_to_world(np.stack([rows, cols], 1))
    assert not ((np.abs(xy[:, 0] - 9.2) < 0.5) & (np.abs(xy[:, 1] - 5.1) < 0.5)).any()
    # both halves of the room: connected through the 1 m doorway for a 0.3 m robot, though the doorway
    # itself is narrower than radius + margin
    assert xy[:, 0].min() < 1.0 and xy[:, 0].max() > 9.0
    assert not ((np.abs(xy[:, 0] - 5.0) < 0.2) & (np.abs(xy[:, 1] - 3.0) < 0.5)).any()
    small = geom.start_cells(0.55, 0.0)  # too wide for the doorway: one half only
    assert np.ptp(geom.cell_to_world(np.stack(small, 1))[:, 0]) < 5.0


def test_cache_is_reused_and_keyed_by_content(tmp_path):
    path = write_room(tmp_path / "room.ply")
    a = prepare_scene(path, SceneFileOptions(), RES, tmp_path / "cache")
    stamp = (tmp_path / "cache" / a.source["cache"].split("/")[-1] / "meta.json").stat().st_mtime_ns
    b = prepare_scene(path, SceneFileOptions(), RES, tmp_path / "cache")
    assert a.to_json() == b.to_json()
    assert (tmp_path / "cache" / a.source["cache"].split("/")[-1] / "meta.json").stat().st_mtime_ns == stamp
    write_room(path, offset=(1.0, 0.0, 0.0))
    c = prepare_scene(path, SceneFileOptions(), RES, tmp_path / "cache")
    assert c.source["sha256"] != a.source["sha256"] and c.source["cache"] != a.source["cache"]
    assert len(list((tmp_path / "cache").iterdir())) == 2  # no temporary folder left


def test_decimated_render_keeps_the_full_occupancy(tmp_path, room, monkeypatch):
    _, geom = room
    monkeypatch.setattr(mesh_scenes, "RENDER_FACES", 60)
    spec, small = prepared(tmp_path, "dec.ply")
    meta = json.loads((tmp_path / "cache" / spec.source["cache"].split("/")[-1] / "meta.json").read_text())
    assert meta["render_faces"] <= 60 < meta["faces"] and meta["render_cluster_m"] > 0
    assert np.array_equal(small.occupancy, geom.occupancy)


def test_textured_mesh_renders_its_texture(tmp_path):
    from PIL import Image

    image = np.zeros((8, 8, 3), np.uint8)
    image[:, :, 2] = 230  # blue
    wall = trimesh.Trimesh([[0, -2, 0], [0, 2, 0], [0, 2, 2], [0, -2, 2]], [[0, 1, 2], [0, 2, 3]], process=False)
    wall.visual = trimesh.visual.TextureVisuals(uv=[[0, 0], [1, 0], [1, 1], [0, 1]], image=Image.fromarray(image))
    scene = trimesh.util.concatenate([wall, *room_boxes()[-1:]])  # the wall on a floor
    scene.export(tmp_path / "tex.glb")
    spec = prepare_scene(tmp_path / "tex.glb", SceneFileOptions(), RES, tmp_path / "cache")
    r = Renderer(16, 16)
    try:
        r.set_scene(spec)
        rgb, _ = r.render(np.array([2.0, 0.0, math.pi]), get_robot("dingo"))
    finally:
        r.close()
    px = rgb[8, 8].astype(int)
    assert px[2] > px[0] + 60 and px[2] > px[1] + 60


def test_urdf_places_meshes_and_primitives(tmp_path, room):
    _, geom = room
    write_room(tmp_path / "room.obj")
    (tmp_path / "scene.urdf").write_text("""<robot name="scene">
  <link name="base">
    <inertial><origin xyz="0.5 0.2 0"/><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
    <visual><origin xyz="1 0 0"/><geometry><mesh filename="room.obj"/></geometry></visual>
  </link>
  <link name="crate">
    <visual><origin xyz="0 0 0.25"/><geometry><box size="0.6 0.6 0.5"/></geometry></visual>
  </link>
  <joint name="fix" type="fixed"><parent link="base"/><child link="crate"/><origin xyz="3 1.5 0"/></joint>
</robot>""")
    spec = prepare_scene(tmp_path / "scene.urdf", SceneFileOptions(), RES, tmp_path / "cache")
    urdf = load_geometry(spec, RES)
    assert urdf.origin[0] == pytest.approx(geom.origin[0] + 1.0)  # the mesh moved 1 m along x, link frame kept
    assert occupied(urdf, (6.0, 1.0)) and not occupied(urdf, (6.0, 3.0)) and occupied(urdf, (8.5, 3.0))
    assert occupied(urdf, (3.0, 1.5)) and not occupied(urdf, (3.0, 2.4))  # the crate at its joint's place


def test_folders_and_lists(tmp_path):
    write_room(tmp_path / "a.ply")
    write_room(tmp_path / "b.obj")
    (tmp_path / "notes.md").write_text("not a scene")
    (tmp_path / "list.txt").write_text("# scenes\nb.obj\n\na.ply\n")
    assert [p.name for p in expand_paths([tmp_path])] == ["a.ply", "b.obj"]
    assert [p.name for p in expand_paths([tmp_path / "list.txt"])] == ["b.obj", "a.ply"]
    with pytest.raises(NavcmpoError, match="holds no scene files"):
        (tmp_path / "empty").mkdir()
        expand_paths([tmp_path / "empty"])


@pytest.mark.parametrize("name, text, fragment", [
    ("missing.obj", None, "does not exist"),
    ("scene.xyz", "1 2 3\n", "format .xyz is not read"),
    ("empty.obj", "v 0 0 0\nv 1 0 0\n", "has no triangles"),
    ("nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "NaN or infinite"),
    ("broken.urdf", '<robot name="r"><link name="b"><visual><geometry><mesh filename="gone.obj"/></geometry>'
                    "</visual></link></robot>", "references mesh 'gone.obj', which does not exist"),
])
def test_bad_files_are_one_line_errors(tmp_path, name, text, fragment):
    if text is not None:
        (tmp_path / name).write_text(text)
    with pytest.raises(NavcmpoError) as err:
        prepare_scene(tmp_path / name, SceneFileOptions(), RES, tmp_path / "cache")
    message = str(err.value)
    assert fragment in message and name in message and "\n" not in message
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").iterdir())


def test_a_scale_too_small_for_the_robot(tmp_path, tiny_cfg):
    write_room(tmp_path / "room.ply")
    cfg = tiny_cfg.model_copy(deep=True)
    cfg.scene_files.paths = [str(tmp_path / "room.ply")]
    cfg.scene_files.scale = 0.05  # a 0.5 x 0.3 m room
    with pytest.raises(NavcmpoError, match=r"room.ply: no free floor wide enough for dingo .*--scale"):
        mesh_scenes.prepare_scene_files(cfg, tmp_path / "cache", get_robot("dingo"))
    cfg.scene_files.scale = 1.0
    assert len(mesh_scenes.prepare_scene_files(cfg, tmp_path / "cache", get_robot("dingo"))) == 1


def test_lattice_covers_every_triangle_point():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    tri = rng.uniform(-2, 2, (60, 3, 3))
    tri[:10, 2] = tri[:10, 0] + 1e-5  # slivers
    tri[10:20, :, 2] = 0.0
    pts = np.concatenate(list(lattice(tri, 0.05, budget=5000)))
    u = rng.random((60, 500, 2))
    u[u.sum(-1) > 1] = 1 - u[u.sum(-1) > 1]
    q = tri[:, None, 0] + u[..., :1] * (tri[:, None, 1] - tri[:, None, 0]) + u[..., 1:] * (tri[:, None, 2] - tri[:, None, 0])
    assert cKDTree(pts).query(q.reshape(-1, 3))[0].max() <= 0.05
