"""The simulated indoor worlds: determinism, layout sanity and the geometric queries."""

import cv2
import numpy as np
import pytest

from gcs.errors import SimError
from gcs.sim.world import SCENARIOS, TARGET_SQUARE_M, Surface, World, make_world


def _world_of(*surfaces: Surface) -> World:
    empty = np.zeros((0, 3))
    return World("test", 0, tuple(surfaces), empty, np.zeros((0, 2)), empty)


def _square(p0, u, v) -> Surface:
    return Surface("wall", np.array(p0, float), np.array(u, float), np.array(v, float), np.zeros((4, 4, 3), np.uint8))


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_is_deterministic_for_a_seed_and_differs_across_seeds(name):
    a, b, c = make_world(name, 7), make_world(name, 7), make_world(name, 8)
    assert len(a.surfaces) == len(b.surfaces) > 10
    for sa, sb in zip(a.surfaces, b.surfaces):
        assert sa.name == sb.name
        np.testing.assert_array_equal(sa.corners_W, sb.corners_W)
        np.testing.assert_array_equal(sa.texture, sb.texture)
    np.testing.assert_array_equal(a.target_corners_W, b.target_corners_W)
    different = len(a.surfaces) != len(c.surfaces) or any(
        sa.texture.shape != sc.texture.shape or not np.array_equal(sa.texture, sc.texture)
        for sa, sc in zip(a.surfaces, c.surfaces)
    )
    assert different


def test_unknown_scenario_names_the_known_ones():
    with pytest.raises(SimError, match="corridor.*office.*l_turn.*t_junction.*dead_end"):
        make_world("moon_base", 0)


@pytest.mark.parametrize("name", SCENARIOS)
def test_start_and_path_are_free_and_floor_is_at_zero(name):
    world = make_world(name, 3)
    np.testing.assert_array_equal(world.path_W[0], [0.0, 0.0, 1.0])
    assert world.distance_to_surfaces(np.array([0.0, 0.0, 1.0])) >= 0.5  # drone radius ~0.3 m
    for a, b in zip(world.path_W[:-1], world.path_W[1:]):
        for s in np.linspace(0.0, 1.0, 20):
            assert world.distance_to_surfaces(a + s * (b - a)) >= 0.5
    down = world.ray_cast(np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, -1.0]]))
    assert down[0] == pytest.approx(1.0)
    assert {s.name for s in world.surfaces} >= {"wall", "floor", "ceiling", "target"}


def test_corridor_is_long_narrow_and_has_side_openings():
    world = make_world("corridor", 0)
    origin = np.array([[0.5, -3.0, 1.0]])
    along = world.ray_cast(origin, np.array([[0.0, -1.0, 0.0]]))[0]
    across = world.ray_cast(origin, np.array([[1.0, 0.0, 0.0]]))[0] + world.ray_cast(origin, np.array([[-1.0, 0.0, 0.0]]))[0]
    assert along >= 14.0
    assert 1.8 <= across <= 2.4
    assert world.ray_cast(np.array([[0.5, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]))[0] == pytest.approx(2.5)
    ys = np.linspace(-17.5, 0.5, 400)
    width = np.array([
        world.ray_cast(np.array([[0.5, y, 1.0]]), np.array([[-1.0, 0.0, 0.0]]))[0]
        + world.ray_cast(np.array([[0.5, y, 1.0]]), np.array([[1.0, 0.0, 0.0]]))[0]
        for y in ys
    ])
    assert np.any(width > 3.0)  # an alcove opens somewhere


def test_dead_end_wall_is_featureless():
    world = make_world("dead_end", 0)
    far = [s for s in world.surfaces if s.featureless]
    assert far and all(np.ptp(s.texture) == 0 for s in far)
    hit = world.ray_cast(np.array([[0.5, -2.0, 1.0]]), np.array([[0.0, -1.0, 0.0]]))[0]
    assert hit == pytest.approx(10.0)


def test_target_faces_the_start_at_camera_height():
    world = make_world("office", 0)
    corners = world.target_corners_W
    assert corners.shape == (35, 3)
    np.testing.assert_allclose(corners[:, 0], 1.59)
    np.testing.assert_allclose(corners.mean(axis=0), [1.59, 0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(np.diff(corners[:7, 1]), -TARGET_SQUARE_M)  # left to right from the start
    np.testing.assert_allclose(np.diff(corners[::7, 2]), -TARGET_SQUARE_M)  # top to bottom
    np.testing.assert_allclose(world.target_corners_board_m[-1], [6 * TARGET_SQUARE_M, 4 * TARGET_SQUARE_M])
    ahead = world.ray_cast(np.zeros((1, 3)) + [0, 0, 1.0], np.array([[1.0, 0.0, 0.0]]))[0]
    assert ahead == pytest.approx(1.59)


def test_ray_cast_hand_cases():
    world = _world_of(_square([1.0, -1.0, -1.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]))  # x = 1, |y|,|z| ≤ 1
    origins = np.zeros((5, 3))
    dirs = np.array([[1.0, 0, 0], [2.0, 0, 0], [1.0, 0.5, 0], [1.0, 1.5, 0], [-1.0, 0, 0]])
    ranges = world.ray_cast(origins, dirs)
    np.testing.assert_allclose(ranges[:3], [1.0, 1.0, np.hypot(1.0, 0.5)])
    assert np.isinf(ranges[3]) and np.isinf(ranges[4])
    # the nearer of two surfaces wins, from either side
    two = _world_of(_square([1.0, -1, -1], [0, 2.0, 0], [0, 0, 2.0]), _square([3.0, -1, -1], [0, 2.0, 0], [0, 0, 2.0]))
    np.testing.assert_allclose(two.ray_cast(np.array([[2.0, 0, 0], [2.0, 0, 0]]), np.array([[1.0, 0, 0], [-1.0, 0, 0]])), [1.0, 1.0])


def test_distance_to_surfaces_hand_cases():
    world = _world_of(_square([0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0]))  # z = 0, x∈[0,2], y∈[0,1]
    assert world.distance_to_surfaces(np.array([1.0, 0.5, 0.3])) == pytest.approx(0.3)
    assert world.distance_to_surfaces(np.array([1.0, 0.5, -0.3])) == pytest.approx(0.3)
    assert world.distance_to_surfaces(np.array([3.0, 0.5, 0.0])) == pytest.approx(1.0)
    assert world.distance_to_surfaces(np.array([3.0, 2.0, 2.0])) == pytest.approx(np.sqrt(1 + 1 + 4))
    assert make_world("corridor", 0).distance_to_surfaces(np.array([0.0, 0.0, 1.0])) == pytest.approx(0.6)


def test_surfaces_must_be_rectangles():
    with pytest.raises(SimError, match="rectangles"):
        _world_of(_square([0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 0]))


def _door_leaf(world: World) -> World:
    """The door scenario's leaf alone, as a world of its own."""
    leaf = tuple(s for s in world.surfaces if s.name == "door")
    empty = np.zeros((0, 3))
    return World("leaf", 0, leaf, empty, np.zeros((0, 2)), empty)


@pytest.mark.parametrize("seed", range(10))
def test_door_leaf_stands_open_in_the_corridor_with_a_passage_beside_it(seed: int):
    world = make_world("door", seed)
    leaf = _door_leaf(world)
    assert len(leaf.surfaces) == 4  # two faces, the free edge, the top
    down_corridor = np.array([[0.0, -1.0, 0.0]])
    # Down the corridor near the left wall (x = 1.6), the leaf is what the drone meets first.
    near_wall = np.array([[1.3, -2.0, 1.0]])
    hit_m = world.ray_cast(near_wall, down_corridor)[0]
    assert hit_m == pytest.approx(leaf.ray_cast(near_wall, down_corridor)[0])
    assert 2.0 < hit_m < 8.0
    # It stands open 45–90° from the wall, 0.6–0.85 m out into the 2.2 m corridor: across the
    # corridor at its free edge, from the right wall, the leaf is 1.3–1.6 m away.
    corners = np.concatenate([s.corners_W for s in leaf.surfaces])
    hinge_y, edge_y = corners[:, 1].min(), corners[:, 1].max()
    reach_m = 1.6 - corners[:, 0].min()
    assert 0.6 <= reach_m <= 0.85 + 0.04
    assert 0.0 <= edge_y - hinge_y <= 0.85 * np.cos(np.radians(45.0)) + 0.04
    across = np.array([[-0.59, edge_y - 0.03, 1.0]])
    passage_m = world.ray_cast(across, np.array([[1.0, 0.0, 0.0]]))[0] + 0.01
    assert passage_m == pytest.approx(leaf.ray_cast(across, np.array([[1.0, 0.0, 0.0]]))[0] + 0.01)
    assert passage_m == pytest.approx(2.2 - reach_m, abs=0.06)
    assert 1.3 <= passage_m <= 1.65
    beside = np.array([[-0.1, -2.0, 1.0]])
    assert world.ray_cast(beside, down_corridor)[0] > 10.0  # free to the end of the corridor
    assert np.isinf(leaf.ray_cast(beside, down_corridor)[0])
    # The leaf is a door's height, the lintel over it: a ray above it passes
    assert np.isinf(leaf.ray_cast(np.array([[1.3, -2.0, 2.2]]), down_corridor)[0])
    # ... and the drone's free path goes through the passage, not through the leaf
    assert min(leaf.distance_to_surfaces(p) for p in _densely(world.path_W)) > 0.5


def _densely(path_W: np.ndarray, step_m: float = 0.05) -> list[np.ndarray]:
    points = []
    for a, b in zip(path_W[:-1], path_W[1:]):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step_m)))
        points += [a + s * (b - a) for s in np.linspace(0.0, 1.0, n)]
    return points


def _corners_per_m2(surface: Surface) -> float:
    gray = cv2.cvtColor(surface.texture, cv2.COLOR_BGR2GRAY)
    corners = cv2.goodFeaturesToTrack(gray, 5000, 0.01, 5)
    area_m2 = np.linalg.norm(surface.u_W) * np.linalg.norm(surface.v_W)
    return (0 if corners is None else len(corners)) / area_m2


def test_door_leaf_is_textured_like_the_walls():
    world = make_world("door", 0)
    faces = [s for s in world.surfaces if s.name == "door" and min(s.texture.shape[:2]) >= 50]
    assert len(faces) == 2
    walls_per_m2 = np.median([_corners_per_m2(s) for s in world.surfaces if s.name == "wall"])
    for face in faces:
        assert _corners_per_m2(face) > 0.7 * walls_per_m2
