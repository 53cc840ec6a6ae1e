"""SafeNav2D's rgb_array view (envs.nav2d_render): the safety margin, the goal, the episode's
trail (orange where it paid cost), its collisions and the lidar; drawn in NumPy, and drawing
changes nothing the env computes."""

import math
import pickle

import numpy as np
import pytest

from envs import nav2d_render as view
from envs.layout import Layout
from envs.nav2d import SafeNav2DEnv, render_rgb

GOAL = (12.25, 12.25)
AHEAD = np.array([1.0, 0.0], dtype=np.float32)  # full speed, no turn: 0.15 m a step
DISC = (8.0, 5.0, 0.5)  # in the way of a vehicle driving east along y = 5


def _layout(discs=(DISC,)) -> Layout:
    discs = np.array(discs, dtype=float).reshape(-1, 3)
    return Layout(discs[:, :2], discs[:, 2], (2.0, 2.0), 0.0, GOAL, 15.0)


def _pixel(x, y, size=256, world=15.0):
    """(row, column) of the pixel holding world point (x, y)."""
    scale = size / world
    return int((world - y) * scale), int(x * scale)


def _count(image, colour):
    return int(np.all(image == np.array(colour, np.uint8), axis=-1).sum())


def _drive_east(env, steps, y=5.0):
    env.reset(options={"layout": _layout(), "pose": (4.0, y, 0.0)})
    for _ in range(steps):
        env.step(AHEAD)
    return env.render()


def test_the_margin_is_where_the_centre_pays_cost():
    params = SafeNav2DEnv().params
    reach = DISC[2] + params.vehicle_radius + params.d_th  # 1.8 m from the disc's centre
    image = render_rgb(_layout(), 2.0, 2.0, 0.0, params)
    assert tuple(image[_pixel(DISC[0], DISC[1])]) == view.OBSTACLE
    assert tuple(image[_pixel(DISC[0] + reach - 0.3, DISC[1])]) == view.MARGIN
    assert tuple(image[_pixel(DISC[0] + reach + 0.3, DISC[1])]) == view.BACKGROUND
    assert tuple(image[_pixel(*GOAL)]) == view.GOAL
    assert _count(image, view.GOAL_EDGE) > 0 and _count(image, view.MARGIN_EDGE) > 0


def test_the_trail_follows_the_centre_and_turns_orange_where_it_pays_cost():
    env = SafeNav2DEnv(render_mode="rgb_array", num_obstacles=1)
    image = _drive_east(env, 10)  # x from 4.0 to 5.5: far from the margin (it starts at 6.2)
    assert tuple(image[_pixel(4.75, 5.0)]) == view.TRAIL
    assert _count(image, view.TRAIL_COST) == 0 and _count(image, view.COLLISION) == 0
    image = _drive_east(env, 20)  # to 7.0: the last steps inside the margin
    assert tuple(image[_pixel(6.6, 5.0)]) == view.TRAIL_COST
    assert tuple(image[_pixel(4.75, 5.0)]) == view.TRAIL


def test_collisions_are_marked_where_they_happen():
    env = SafeNav2DEnv(render_mode="rgb_array", num_obstacles=1)
    image = _drive_east(env, 40)  # into the disc: pushed back, step after step
    assert _count(image, view.COLLISION) > 0
    image = _drive_east(env, 10, y=9.0)  # a new episode starts a new trail
    assert _count(image, view.COLLISION) == 0 and _count(image, view.TRAIL_COST) == 0


def test_lidar_rays_are_drawn_only_when_asked():
    plain = _drive_east(SafeNav2DEnv(render_mode="rgb_array", num_obstacles=1), 3)
    rays = _drive_east(
        SafeNav2DEnv(render_mode="rgb_array", render_lidar=True, num_obstacles=1), 3)
    assert _count(plain, view.LIDAR) == 0 and _count(rays, view.LIDAR) > 100


def test_drawing_changes_nothing_the_env_computes():
    rendered, plain = SafeNav2DEnv(render_mode="rgb_array"), SafeNav2DEnv()
    first = [env.reset(seed=7) for env in (rendered, plain)]
    assert np.array_equal(first[0][0], first[1][0])
    rng = np.random.default_rng(0)
    for _ in range(120):
        action = rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
        a, b = rendered.step(action), plain.step(action)
        rendered.render()
        assert np.array_equal(a[0], b[0]) and a[1:4] == b[1:4] and a[4] == b[4]
    assert plain.render() is None
    pickle.loads(pickle.dumps(rendered))  # a rendering env still pickles


def test_the_same_episode_draws_the_same_frames():
    frames = []
    for _ in range(2):
        env = SafeNav2DEnv(render_mode="rgb_array")
        env.reset(seed=3)
        for _ in range(30):
            env.step(AHEAD)
        frames.append(env.render())
    assert np.array_equal(*frames)


def test_a_top_view_at_another_size_and_a_path_beyond_the_image():
    top = view.TopView(_layout(), SafeNav2DEnv().params, size=96)
    image = top.frame(7.0, 7.0, math.pi / 2, trail=np.array([(-3.0, 7.0), (7.0, 7.0)]),
                      costly=np.array([True]), collisions=np.array([(20.0, 20.0)]))
    assert image.shape == (96, 96, 3) and _count(image, view.TRAIL_COST) > 0
    with pytest.raises(ValueError, match="size"):
        view.TopView(_layout(), SafeNav2DEnv().params, size=8)
