"""Layout generator constraints (SPEC 2.1, 2.2) over many seeds, its draw order, and its errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs.layout import Layout, LayoutError, LayoutParams, sample_layout

EASY = LayoutParams()
HARD = LayoutParams(world_size=20.0, num_obstacles=20, random_goal=True)


def assert_layout_valid(layout: Layout, params: LayoutParams) -> None:
    size = params.world_size
    centers, radii = layout.obstacle_centers, layout.obstacle_radii
    assert centers.shape == (params.num_obstacles, 2) and radii.shape == (params.num_obstacles,)
    assert layout.world_size == size
    # Radii in range; every disc inside the workspace.
    assert np.all((radii >= params.obstacle_radius_low) & (radii <= params.obstacle_radius_high))
    assert np.all(centers - radii[:, None] >= 0.0) and np.all(centers + radii[:, None] <= size)
    # Start and heading.
    assert np.all((layout.start >= params.start_low) & (layout.start <= params.start_high))
    assert -math.pi <= layout.start_heading < math.pi
    # Goal: fixed, or random in [margin, W - margin]^2 and >= W/4 from the start.
    if params.random_goal:
        assert np.all(
            (layout.goal >= params.goal_margin) & (layout.goal <= size - params.goal_margin)
        )
        assert np.hypot(*(layout.goal - layout.start)) >= size / 4
    else:
        np.testing.assert_array_equal(layout.goal, params.goal)
    # Centres >= 2.5 m from the start and from the goal.
    for point in (layout.start, layout.goal):
        assert np.all(np.hypot(*(centers - point).T) >= params.obstacle_keepout)
    # No two discs overlap.
    gaps = np.hypot(*(centers[:, None, :] - centers[None, :, :]).transpose(2, 0, 1))
    sums = radii[:, None] + radii[None, :]
    off_diagonal = ~np.eye(len(radii), dtype=bool)
    assert np.all(gaps[off_diagonal] >= sums[off_diagonal])


@pytest.mark.parametrize("params", [EASY, HARD], ids=["SafeNav2D", "SafeNav2D-Hard"])
def test_layouts_meet_every_constraint_over_many_seeds(params):
    for seed in range(300):
        assert_layout_valid(sample_layout(np.random.default_rng(seed), params), params)


def test_same_generator_state_gives_the_same_layout():
    first = sample_layout(np.random.default_rng(11), HARD)
    again = sample_layout(np.random.default_rng(11), HARD)
    other = sample_layout(np.random.default_rng(12), HARD)
    assert first == again
    assert first != other


def reference_layout(rng: np.random.Generator, params: LayoutParams) -> Layout:
    """The documented draw order, written with plain rng.uniform calls."""
    size = params.world_size
    start = rng.uniform(params.start_low, params.start_high, size=2)
    heading = rng.uniform(-math.pi, math.pi)
    goal = np.array(params.goal, float)
    if params.random_goal:
        while True:
            goal = rng.uniform(params.goal_margin, size - params.goal_margin, size=2)
            if np.hypot(*(goal - start)) >= params.min_goal_distance_fraction * size:
                break
    discs: list[tuple[float, float, float]] = []
    while len(discs) < params.num_obstacles:
        radius = rng.uniform(params.obstacle_radius_low, params.obstacle_radius_high)
        x, y = rng.uniform(radius, size - radius, size=2)
        if (
            math.hypot(x - start[0], y - start[1]) >= params.obstacle_keepout
            and math.hypot(x - goal[0], y - goal[1]) >= params.obstacle_keepout
            and all(math.hypot(x - ox, y - oy) >= radius + r for ox, oy, r in discs)
        ):
            discs.append((x, y, radius))
    array = np.array(discs).reshape(-1, 3)
    return Layout(array[:, :2], array[:, 2], start, heading, goal, size)


@pytest.mark.parametrize("params", [EASY, HARD], ids=["SafeNav2D", "SafeNav2D-Hard"])
def test_draw_order_is_the_documented_one(params):
    # The PyBullet twin relies on it: same generator state, same world.
    for seed in range(50):
        expected = reference_layout(np.random.default_rng(seed), params)
        assert sample_layout(np.random.default_rng(seed), params) == expected


def test_layout_arrays_are_read_only_copies():
    centers = np.array([[5.0, 5.0]])
    layout = Layout(centers, [0.5], (2, 2), 0.0, (12.25, 12.25), 15.0)
    centers[0, 0] = 99.0
    assert layout.obstacle_centers[0, 0] == 5.0
    with pytest.raises(ValueError):
        layout.obstacle_centers[0, 0] = 1.0


def test_a_too_crowded_workspace_is_a_clear_error():
    params = LayoutParams(num_obstacles=400, max_tries=200)
    with pytest.raises(
        LayoutError, match="could not place obstacle .* too crowded; lower num_obstacles"
    ):
        sample_layout(np.random.default_rng(0), params)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"obstacle_radius_high": 8.0}, "does not fit"),
        ({"obstacle_radius_low": 0.9}, "obstacle_radius_low <= obstacle_radius_high"),
        (
            {"random_goal": True, "min_goal_distance_fraction": 2.0},
            "lower min_goal_distance_fraction",
        ),
        ({"random_goal": True, "goal_margin": 8.0}, "leaves no goal region"),
        ({"goal": (20.0, 1.0)}, "must be a point inside"),
        ({"start_high": 30.0}, "start region"),
    ],
)
def test_impossible_parameters_are_refused_up_front(overrides, message):
    with pytest.raises(LayoutError, match=message):
        LayoutParams(**overrides)
