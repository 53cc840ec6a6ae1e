"""Hand-computed checks of envs.geometry (SPEC 2.1: lidar on discs and walls, clearances)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs.geometry import (
    cast_rays,
    disc_offsets,
    push_out_of_discs,
    ray_directions,
    ray_disc_distances,
    ray_offsets,
    ray_wall_distances,
    surface_clearances,
)

WORLD = 15.0
RANGE = 8.0


def directions_at(*angles: float) -> np.ndarray:
    """(2, R) exact-as-possible unit vectors for the given absolute angles."""
    return np.array([[math.cos(a) for a in angles], [math.sin(a) for a in angles]])


def one_ray(point, angle, centers, radii, world=WORLD, max_range=RANGE) -> float:
    return float(
        cast_rays(
            np.array(point, float),
            directions_at(angle),
            np.array(centers, float).reshape(-1, 2),
            np.array(radii, float),
            world,
            max_range,
        )[0]
    )


def first_root(point, angle, center, radius) -> float | None:
    """Smallest t >= 0 with |p + t u - c| = r, from the expanded polynomial (independent route)."""
    px, py = point
    cx, cy = center
    ux, uy = math.cos(angle), math.sin(angle)
    # |p - c + t u|^2 = r^2  ->  t^2 + 2 t (u . (p - c)) + |p - c|^2 - r^2 = 0
    b = 2 * (ux * (px - cx) + uy * (py - cy))
    c = (px - cx) ** 2 + (py - cy) ** 2 - radius**2
    roots = [root.real for root in np.roots([1.0, b, c]) if abs(root.imag) < 1e-12]
    ahead = [t for t in roots if t >= 0]
    return min(ahead) if ahead else None


def test_ray_hits_a_disc_head_on_at_the_gap_to_its_surface():
    # From (5, 5) along +x, a disc of radius 1 centred at (8, 5): surface at x = 7.
    assert one_ray((5, 5), 0.0, [(8, 5)], [1.0]) == pytest.approx(2.0, abs=1e-12)


@pytest.mark.parametrize(
    ("angle", "expected"),
    [(0.0, 10.0), (math.pi / 2, 6.0), (math.pi, 5.0), (-math.pi / 2, 9.0)],
)
def test_ray_hits_the_wall_it_faces(angle, expected):
    # From (5, 9) in the empty 15 m square: right wall 10 m, top 6 m, left 5 m, bottom 9 m.
    assert one_ray((5, 9), angle, [], [], max_range=20.0) == pytest.approx(expected, abs=1e-12)


def test_wall_distance_along_a_diagonal():
    # From (1, 2) at 45 degrees the ray meets the top wall (y = 15) first: t = 13 * sqrt(2).
    got = ray_wall_distances(np.array([1.0, 2.0]), directions_at(math.pi / 4), WORLD)
    assert got[0] == pytest.approx(13.0 * math.sqrt(2.0), abs=1e-12)


def test_axis_aligned_rays_give_no_warning(recwarn):
    # Exactly zero direction components (a ray parallel to an axis) must not divide by zero.
    directions = np.array([[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]])
    got = ray_wall_distances(np.array([4.0, 6.0]), directions, WORLD)
    np.testing.assert_allclose(got, [11.0, 9.0, 4.0, 6.0], atol=1e-12)
    assert not recwarn.list


def test_readings_are_capped_at_the_range():
    assert one_ray((5, 5), 0.0, [(14, 5)], [0.5]) == RANGE  # surface 8.5 m away
    assert one_ray((5, 5), 0.0, [], []) == RANGE  # wall 10 m away


@pytest.mark.parametrize("angle", [0.3, 0.55, -2.2, 2.9])
def test_oblique_ray_matches_the_independently_solved_quadratic(angle):
    point, center, radius = (
        (4.0, 5.0),
        (4.0 + 3.0 * math.cos(angle) + 0.4, 5.0 + 3.0 * math.sin(angle) - 0.3),
        0.9,
    )
    expected = first_root(point, angle, center, radius)
    assert expected is not None and expected < RANGE
    assert one_ray(point, angle, [center], [radius]) == pytest.approx(expected, abs=1e-10)


def test_a_tangent_ray_touches_and_a_slightly_offset_ray_misses():
    # Disc of radius 1 at (8, 6): the ray y = 5 from (5, 5) touches it at (8, 5)
    # (b = 3, |o|^2 - r^2 = 9: the discriminant is exactly 0).
    assert one_ray((5, 5), 0.0, [(8, 6)], [1.0]) == 3.0
    # Lifted by 1 mm it misses, and the ray reaches the right wall.
    assert one_ray((5, 5), 0.0, [(8, 6.001)], [1.0], max_range=20.0) == pytest.approx(10.0)


def test_discs_behind_the_origin_are_not_seen():
    assert one_ray((5, 5), 0.0, [(3, 5)], [1.0], max_range=20.0) == pytest.approx(10.0)


def test_a_ray_starting_inside_a_disc_does_not_see_that_disc():
    # As Bullet's ray test (SPEC 2.3); the wall (x = 15) is still seen.
    assert one_ray((5, 5), 0.0, [(5.2, 5)], [1.0], max_range=20.0) == pytest.approx(10.0)


def test_the_nearer_of_two_discs_on_a_ray_wins():
    assert one_ray((5, 5), 0.0, [(11, 5), (8, 5)], [1.0, 0.5]) == pytest.approx(2.5, abs=1e-12)


def test_surface_clearance_is_centre_distance_minus_both_radii():
    _, squared = disc_offsets(np.array([0.0, 0.0]), np.array([[3.0, 4.0], [0.0, 1.0]]))
    clearances = surface_clearances(squared, np.array([1.0, 0.5]) + 0.5)
    np.testing.assert_allclose(clearances, [5.0 - 1.5, 1.0 - 1.0], atol=1e-15)


def test_ray_directions_are_unit_vectors_with_ray_zero_along_the_heading():
    offsets = ray_offsets(16)
    directions = ray_directions(0.7, offsets)
    assert directions.shape == (2, 16)
    np.testing.assert_allclose(np.hypot(directions[0], directions[1]), 1.0, atol=1e-15)
    np.testing.assert_allclose(directions[:, 0], [math.cos(0.7), math.sin(0.7)], atol=1e-15)
    angles = 0.7 + 2 * math.pi * np.arange(16) / 16
    np.testing.assert_allclose(directions, [np.cos(angles), np.sin(angles)], atol=1e-15)
    assert np.all(directions != 0.0)  # also at heading 0, where sin would be exactly 0
    assert np.all(ray_directions(0.0, offsets) != 0.0)


def test_batched_worlds_equal_one_world_at_a_time_bit_for_bit():
    rng = np.random.default_rng(3)
    count, discs, rays = 150, 10, 16  # more worlds than one block (see _BLOCK_ELEMENTS)
    points = rng.uniform(1, 14, (count, 2))
    centers = rng.uniform(0, 15, (count, discs, 2))
    radii = rng.uniform(0.4, 0.8, (count, discs))
    headings = rng.uniform(-math.pi, math.pi, count)
    offsets = ray_offsets(rays)
    batched = cast_rays(points, ray_directions(headings, offsets), centers, radii, WORLD, RANGE)
    for world in range(count):
        alone = cast_rays(
            points[world],
            ray_directions(float(headings[world]), offsets),
            centers[world],
            radii[world],
            WORLD,
            RANGE,
        )
        assert np.array_equal(batched[world], alone)


def test_batched_lidar_matches_a_per_ray_quadratic():
    rng = np.random.default_rng(7)
    points = rng.uniform(2, 13, (20, 2))
    centers = rng.uniform(0, 15, (20, 6, 2))
    radii = rng.uniform(0.4, 0.8, (20, 6))
    headings = rng.uniform(-math.pi, math.pi, 20)
    got = cast_rays(points, ray_directions(headings, ray_offsets(16)), centers, radii, WORLD, RANGE)
    for world in range(20):
        for ray in range(16):
            angle = headings[world] + 2 * math.pi * ray / 16
            hits = [
                first_root(points[world], angle, centers[world, k], radii[world, k])
                for k in range(6)
                if np.hypot(*(points[world] - centers[world, k])) > radii[world, k]
            ]
            wall = ray_wall_distances(points[world], directions_at(angle), WORLD)[0]
            expected = min([t for t in hits if t is not None] + [wall, RANGE])
            assert got[world, ray] == pytest.approx(expected, abs=1e-9)


def test_push_out_moves_radially_to_the_asked_distance():
    moved = push_out_of_discs(
        np.array([[5.3, 5.4], [2.0, 2.0]]),
        np.array([[5.0, 5.0], [2.0, 2.0]]),  # the second point sits on its centre
        np.array([1.0, 0.5]),
        fallback_directions=np.array([[1.0, 0.0], [0.0, -3.0]]),
    )
    np.testing.assert_allclose(moved[0], [5.0 + 0.6, 5.0 + 0.8], atol=1e-15)
    np.testing.assert_allclose(moved[1], [2.0, 1.5], atol=1e-15)


def test_disc_hits_without_discs_read_the_range():
    got = ray_disc_distances(
        directions_at(0.0, 1.0), np.zeros((0, 2)), np.zeros(0), np.zeros(0), RANGE
    )
    np.testing.assert_array_equal(got, [RANGE, RANGE])
