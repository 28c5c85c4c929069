"""Scenes and geometry: occupancy of a known layout, ESDF at known points, geodesics, points."""

import math

import numpy as np
import pytest

from navcmpo.errors import NavcmpoError
from navcmpo.sim.geometry import SceneGeometry
from navcmpo.sim.scenes import FAMILIES, SceneSpec, generate_scene


def box(cx, cy, sx, sy, h=1.0, yaw=0.0, role="clutter"):
    return {"kind": "box", "center": [cx, cy], "size": [sx, sy], "yaw": yaw, "height": h, "color": [0.5, 0.2, 0.2],
            "role": role}


def room_with_block():
    """A 10 x 6 m area (no perimeter walls) with a 2 x 1 m block centred at (5, 3)."""
    return SceneSpec("cluttered-easy", 0, (0.0, 0.0, 10.0, 6.0), [box(5.0, 3.0, 2.0, 1.0)])


def test_occupancy_matches_layout():
    g = SceneGeometry.from_spec(room_with_block(), resolution=0.05)
    centres = g.cell_to_world(np.stack(np.indices(g.occupancy.shape), -1))
    x, y = centres[..., 0], centres[..., 1]
    inside_block = (np.abs(x - 5.0) <= 1.0) & (np.abs(y - 3.0) <= 0.5)
    outside = (x < 0) | (x > 10) | (y < 0) | (y > 6)
    assert np.array_equal(g.occupancy, inside_block | outside)
    assert g.occupancy.sum() - outside.sum() == pytest.approx(2.0 / 0.05**2, rel=0.06)


def test_esdf_at_known_points():
    g = SceneGeometry.from_spec(room_with_block(), resolution=0.05)
    # 1 m left of the block face, 1.2 m above it, at a corner diagonal, inside, and near the area edge.
    pts = np.array([[3.0, 3.0], [5.0, 4.7], [6.0 + 0.6, 3.5 + 0.8], [5.0, 3.0], [0.5, 1.0]])
    want = np.array([1.0, 1.2, 1.0, -0.5, 0.5])
    np.testing.assert_allclose(g.esdf_at(pts), want, atol=0.04)
    assert g.esdf_at(np.array([-1.0, 3.0])) < 0  # outside the scene reads as occupied


def test_geodesic_straight_and_around_a_wall():
    free = SceneGeometry.from_spec(SceneSpec("home", 0, (0.0, 0.0, 10.0, 6.0), []), resolution=0.05)
    d = free.geodesic((8.0, 3.0), radius=0.3).distance_at(np.array([[2.0, 3.0], [2.0, 1.0], [3.0, 5.0]]))
    np.testing.assert_allclose(d, [6.0, math.dist((2, 1), (8, 3)), math.dist((3, 5), (8, 3))], rtol=0.03)
    # A wall from y=0 to y=4.5 at x=5 forces a detour through the 1.5 m gap at the top.
    wall = SceneSpec("home", 0, (0.0, 0.0, 10.0, 6.0), [box(5.0, 2.25, 0.2, 4.5, role="wall")])
    g = SceneGeometry.from_spec(wall, resolution=0.05)
    field = g.geodesic((8.0, 3.0), radius=0.3)
    corner = (5.0, 4.5 + 0.3)  # the inflated wall end: a lower bound of the detour over it
    detour = math.dist((2.0, 3.0), corner) + math.dist(corner, (8.0, 3.0))
    assert detour <= field.distance_at(np.array([2.0, 3.0])) <= 1.04 * detour
    assert np.isinf(field.distance_at(np.array([5.0, 2.0])))  # inside the wall
    assert np.isinf(g.geodesic((8.0, 3.0), radius=0.8).distance_at(np.array([2.0, 3.0])))  # gap too narrow


def test_points_lie_on_obstacle_surfaces():
    spec = room_with_block()
    g = SceneGeometry.from_spec(spec)
    pts = g.points
    assert pts.dtype == np.float32 and pts.shape[1] == 3
    on_face = np.isclose(np.abs(pts[:, 0] - 5.0), 1.0, atol=1e-5) | np.isclose(np.abs(pts[:, 1] - 3.0), 0.5, atol=1e-5)
    assert on_face.all() and (pts[:, 2] > 0).all() and (pts[:, 2] <= 1.0 + 1e-6).all()
    assert g.to_trimesh().bounds[1][2] == pytest.approx(1.0)


@pytest.mark.parametrize("family", FAMILIES)
def test_families_deterministic_and_serialisable(family):
    a, b = generate_scene(family, 3), generate_scene(family, 3)
    assert a.to_json() == b.to_json() != generate_scene(family, 4).to_json()
    assert SceneSpec.from_json(a.to_json()) == a
    g = SceneGeometry.from_spec(a)
    assert 0.02 < g.occupancy[g.esdf > -1].mean() < 0.5


def test_families_have_their_character():
    rooms = generate_scene("home", 0)
    aisles = generate_scene("commercial", 0)
    easy, hard = generate_scene("cluttered-easy", 0), generate_scene("cluttered-hard", 0)
    assert sum(o["role"] == "wall" for o in rooms.obstacles) > 6
    assert sum(o["role"] == "shelf" for o in aisles.obstacles) >= 6
    assert len(hard.obstacles) > 1.5 * len(easy.obstacles)


def test_unknown_family_lists_valid_ones():
    with pytest.raises(NavcmpoError, match="valid: cluttered-easy, cluttered-hard, home, commercial"):
        generate_scene("office", 0)
