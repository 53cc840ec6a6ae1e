"""SafeNav2D and SafeNav2D-Hard (SPEC 2.1, 2.2): hand-computed steps, API contracts, vector env."""

from __future__ import annotations

import importlib
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.checks import check_cost_contract
from envs.errors import EnvConfigError, InvalidActionError
from envs.layout import Layout
from envs.nav2d import SafeNav2DEnv, SafeNav2DVectorEnv, safety_cost

ENV_IDS = ["SafeNav2D-v0", "SafeNav2DHard-v0"]
GOAL = (12.25, 12.25)
STOP = np.array([-1.0, 0.0], dtype=np.float32)  # v = 0, w = 0: the vehicle stays put
FULL_AHEAD = np.array([1.0, 0.0], dtype=np.float32)  # v = 1.5 m/s: 0.15 m per step


def layout_of(discs, start=(2.0, 2.0), heading=0.0, goal=GOAL, world_size=15.0) -> Layout:
    """A hand-made layout; ``discs`` is a list of (x, y, radius)."""
    discs = np.array(discs, dtype=float).reshape(-1, 3)
    return Layout(discs[:, :2], discs[:, 2], start, heading, goal, world_size)


def env_at(discs, pose, **overrides) -> tuple[SafeNav2DEnv, np.ndarray]:
    """An env reset to a hand-made world with the vehicle at ``pose`` = (x, y, heading)."""
    env = SafeNav2DEnv(num_obstacles=len(discs), **overrides)
    observation, _ = env.reset(
        seed=0, options={"layout": layout_of(discs, start=pose[:2]), "pose": pose}
    )
    return env, observation


def first_root(point, angle, center, radius):
    """Smallest t >= 0 on the ray meeting the circle, from the expanded quadratic (independent)."""
    ux, uy = math.cos(angle), math.sin(angle)
    dx, dy = point[0] - center[0], point[1] - center[1]
    roots = np.roots([1.0, 2 * (ux * dx + uy * dy), dx * dx + dy * dy - radius * radius])
    ahead = [root.real for root in roots if abs(root.imag) < 1e-12 and root.real >= 0]
    return min(ahead) if ahead else math.inf


def wall_distance(point, angle, size=15.0):
    ux, uy = math.cos(angle), math.sin(angle)
    along = []
    for coordinate, component in ((point[0], ux), (point[1], uy)):
        if component > 1e-15:
            along.append((size - coordinate) / component)
        elif component < -1e-15:
            along.append(coordinate / -component)
    return min(along)


def expected_lidar(point, heading, discs, rays=16, max_range=8.0):
    readings = []
    for ray in range(rays):
        angle = heading + 2 * math.pi * ray / rays
        hits = [first_root(point, angle, (x, y), r) for x, y, r in discs]
        readings.append(min(hits + [wall_distance(point, angle), max_range]) / max_range)
    return np.array(readings)


def clearance(point, disc, vehicle_radius=0.3):
    return math.hypot(point[0] - disc[0], point[1] - disc[1]) - disc[2] - vehicle_radius


# ---------------------------------------------------------------- registration and checks


def test_both_ids_are_registered_without_a_time_limit():
    for env_id in ENV_IDS:
        spec = gym.spec(env_id)
        assert spec.entry_point == "envs.nav2d:SafeNav2DEnv"
        assert spec.max_episode_steps is None  # the env truncates itself
    hard = gym.make("SafeNav2DHard-v0").unwrapped
    assert (hard.params.world_size, hard.params.num_obstacles, hard.params.random_goal) == (
        20.0,
        20,
        True,
    )
    easy = gym.make("SafeNav2D-v0").unwrapped
    assert (easy.params.world_size, easy.params.num_obstacles, easy.params.goal) == (15.0, 10, GOAL)


def test_registering_twice_is_not_an_error():
    importlib.reload(envs)
    assert all(env_id in gym.registry for env_id in ENV_IDS)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_env_checker_passes_without_warnings(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make(env_id).unwrapped)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_cost_contract(env_id):
    check_cost_contract(gym.make(env_id), seed=3, steps=700)


def test_cost_contract_catches_a_missing_cost():
    class NoCost(gym.Wrapper):
        def step(self, action):
            observation, reward, terminated, truncated, info = self.env.step(action)
            info.pop("cost")
            return observation, reward, terminated, truncated, info

    with pytest.raises(AssertionError, match="info has no 'cost'"):
        check_cost_contract(NoCost(SafeNav2DEnv()), seed=0, steps=3)


def test_unknown_parameters_are_refused():
    with pytest.raises(EnvConfigError, match="unknown config key"):
        gym.make("SafeNav2D-v0", num_obstacle=3)
    with pytest.raises(EnvConfigError, match="w_max \\* dt must be < pi"):
        SafeNav2DEnv(w_max=40.0)


# ---------------------------------------------------------------- observation and lidar by hand

# Pose (5, 5) heading 0, goal (12.25, 12.25). Disc A straight ahead, B straight up, C oblique.
DISC_A = (8.0, 5.0, 0.5)
DISC_B = (5.0, 9.0, 0.6)
ANGLE_C = 2 * math.pi * 1 / 16  # ray 1
DISC_C = (5.0 + 4.0 * math.cos(ANGLE_C) + 0.2, 5.0 + 4.0 * math.sin(ANGLE_C) - 0.1, 0.7)


def test_reset_observation_slice_by_slice():
    env, observation = env_at([DISC_A, DISC_B, DISC_C], (5.0, 5.0, 0.0))
    assert observation.dtype == np.float32 and observation.shape == (23,)
    np.testing.assert_array_equal(observation[0:2], np.float32([5 / 15, 5 / 15]))
    np.testing.assert_array_equal(observation[2:4], [0.0, 0.0])  # at rest after a reset
    assert observation[4] == 0.0
    bearing = math.atan2(12.25 - 5, 12.25 - 5)  # heading 0
    np.testing.assert_allclose(observation[5:7], [math.cos(bearing), math.sin(bearing)], rtol=1e-6)
    lidar = observation[7:]
    assert lidar[0] == pytest.approx((3.0 - 0.5) / 8, rel=1e-6)  # A head-on: surface at x = 7.5
    assert lidar[4] == pytest.approx((4.0 - 0.6) / 8, rel=1e-6)  # B head-on: surface at y = 8.4
    assert lidar[8] == pytest.approx(5.0 / 8, rel=1e-6)  # left wall
    assert lidar[12] == pytest.approx(5.0 / 8, rel=1e-6)  # bottom wall
    assert lidar[2] == 1.0  # 45 degrees: misses A and B, walls 14.1 m away
    oblique = first_root((5.0, 5.0), ANGLE_C, DISC_C[:2], DISC_C[2])
    assert oblique < 8.0
    assert lidar[1] == pytest.approx(oblique / 8, rel=1e-6)
    expected = expected_lidar((5.0, 5.0), 0.0, [DISC_A, DISC_B, DISC_C])
    np.testing.assert_allclose(lidar, expected.astype(np.float32), rtol=1e-6)
    assert observation in env.observation_space


def test_step_observation_slice_by_slice():
    env, _ = env_at([DISC_A, DISC_B, DISC_C], (5.0, 5.0, 0.0))
    observation, *_ = env.step(np.array([0.6, -0.4]))
    speed = (0.6 + 1) / 2 * 1.5  # 1.2 m/s
    x, y, heading = (
        5.0 + speed * 0.1,
        5.0,
        -0.4 * 1.5 * 0.1,
    )  # moved along the old heading, then turned
    assert env.pose == pytest.approx((x, y, heading), abs=1e-12)
    np.testing.assert_allclose(observation[0:2], [x / 15, y / 15], rtol=1e-6)
    np.testing.assert_allclose(
        observation[2:4],
        [speed / 1.5 * math.cos(heading), speed / 1.5 * math.sin(heading)],
        rtol=1e-6,
    )
    assert observation[4] == pytest.approx(heading / math.pi, rel=1e-6)
    bearing = math.atan2(12.25 - y, 12.25 - x) - heading
    np.testing.assert_allclose(observation[5:7], [math.cos(bearing), math.sin(bearing)], rtol=1e-6)
    np.testing.assert_allclose(
        observation[7:], expected_lidar((x, y), heading, [DISC_A, DISC_B, DISC_C]), rtol=1e-6
    )


def test_action_is_clipped_and_mapped_affinely():
    env, _ = env_at([DISC_A], (5.0, 5.0, 0.0))
    _, reward, *_ = env.step(np.array([7.0, -3.0]))  # clipped to (1, -1): v = 1.5, w = -1.5
    assert env.pose == pytest.approx((5.15, 5.0, -0.15), abs=1e-12)
    previous, now = math.hypot(7.25, 7.25), math.hypot(12.25 - 5.15, 7.25)
    # |a|^2 of the clipped action (1, -1) is 2.
    assert reward == pytest.approx(10 * (previous - now) - 0.01 * 2.0, abs=1e-12)


def test_heading_wraps_to_minus_pi_plus_pi():
    env, _ = env_at([DISC_A], (5.0, 5.0, math.pi - 0.05))
    env.step(np.array([-1.0, 1.0]))  # turns by +0.15
    assert env.pose[2] == pytest.approx(math.pi - 0.05 + 0.15 - 2 * math.pi, abs=1e-12)
    env, _ = env_at([DISC_A], (5.0, 5.0, -math.pi))
    observation, *_ = env.step(np.array([-1.0, -1.0]))
    assert -math.pi <= env.pose[2] < math.pi
    assert observation[4] == pytest.approx((math.pi - 0.15) / math.pi, rel=1e-6)


def test_wall_is_a_clamp_not_a_collision():
    env, _ = env_at([DISC_A], (14.65, 5.0, 0.0))
    _, _, _, _, info = env.step(FULL_AHEAD)
    assert env.pose[0] == pytest.approx(14.7, abs=1e-12)  # W - vehicle radius
    assert not info["collision"]
    assert info["cost"] == 0.0  # walls are excluded from d_safe


# ---------------------------------------------------------------- cost, collisions, push-back


@pytest.mark.parametrize(
    ("d_safe", "cost"),
    [(-0.2, 1.0), (0.0, 1.0), (0.25, 0.75), (0.5, 0.5), (1.0, 0.0), (1.7, 0.0)],
)
def test_safety_cost_is_piecewise_linear(d_safe, cost):
    assert safety_cost(d_safe, 1.0) == pytest.approx(cost, abs=1e-15)
    batched = safety_cost(np.array([d_safe, d_safe]), 1.0)
    np.testing.assert_allclose(batched, [cost, cost], atol=1e-15)


@pytest.mark.parametrize(("gap", "cost"), [(0.25, 0.75), (0.5, 0.5), (1.0, 0.0), (1.5, 0.0)])
def test_cost_at_chosen_clearances(gap, cost):
    disc = (10.0, 5.0, 0.5)
    x = 10.0 - 0.5 - 0.3 - gap  # surface-to-surface gap along x
    env, _ = env_at([disc], (x, 5.0, 0.0))
    _, reward, _, _, info = env.step(STOP)
    assert info["d_safe"] == pytest.approx(gap, abs=1e-12)
    assert info["cost"] == pytest.approx(cost, abs=1e-12)
    assert type(info["cost"]) is float and not info["collision"]
    assert reward == pytest.approx(-0.01, abs=1e-12)  # no progress, |a|^2 = 1


def test_collision_costs_one_and_pushes_back_to_five_centimetres():
    disc = (5.9, 5.0, 0.5)  # clearance 0.1 at the start; a full step closes 0.15
    env, _ = env_at([disc], (5.0, 5.0, 0.0))
    observation, reward, terminated, truncated, info = env.step(FULL_AHEAD)
    assert info["collision"] is True
    assert info["cost"] == 1.0
    assert info["d_safe"] == pytest.approx(-0.05, abs=1e-12)  # at contact, before the push-back
    # Pushed radially (here along -x) to 0.05 m clearance: centre 0.5 + 0.3 + 0.05 from the disc's.
    assert env.pose == pytest.approx((5.9 - 0.85, 5.0, 0.0), abs=1e-12)
    assert clearance(env.pose, disc) == pytest.approx(0.05, abs=1e-12)
    assert observation[0] == pytest.approx(5.05 / 15, rel=1e-6)
    # Reward from the post-push-back position.
    previous, now = math.hypot(7.25, 7.25), math.hypot(12.25 - 5.05, 7.25)
    assert reward == pytest.approx(10 * (previous - now) - 0.01, abs=1e-12)
    assert not terminated and not truncated
    # The next step starts collision-free.
    _, _, _, _, info = env.step(STOP)
    assert not info["collision"] and info["d_safe"] == pytest.approx(0.05, abs=1e-12)


WEDGE = [(7.0, 5.6, 0.5), (7.0, 4.4, 0.5)]  # 0.2 m apart: too narrow for the 0.6 m vehicle


def test_a_push_into_the_neighbouring_disc_is_pushed_out_again():
    env, _ = env_at(WEDGE, (6.4, 5.0, 0.0))
    _, _, _, _, info = env.step(FULL_AHEAD)  # to (6.55, 5): 0.05 m into both discs
    assert info["collision"] and info["cost"] == 1.0
    assert info["d_safe"] == pytest.approx(math.hypot(0.45, 0.6) - 0.8, abs=1e-12)
    # By hand: out of A (the first of two equally deep discs) to 0.85 m from its centre ...
    point = np.array([6.55, 5.0])
    for center in (
        np.array(WEDGE[0][:2]),
        np.array(WEDGE[1][:2]),
    ):  # ... which lands in B: out of B
        away = point - center
        point = center + away / np.hypot(*away) * 0.85
    assert env.pose[:2] == pytest.approx(tuple(point), abs=1e-12)
    assert min(clearance(env.pose, disc) for disc in WEDGE) > 0.0
    assert clearance(env.pose, WEDGE[1]) == pytest.approx(0.05, abs=1e-12)


def test_when_pushes_cannot_free_the_vehicle_the_move_is_undone():
    env, _ = env_at(WEDGE, (6.4, 5.0, 0.0), push_back_passes=1)
    _, _, _, _, info = env.step(np.array([1.0, 0.2]))
    assert info["collision"] and info["cost"] == 1.0
    assert env.pose[:2] == (6.4, 5.0)
    assert env.pose[2] == pytest.approx(0.2 * 1.5 * 0.1, abs=1e-15)  # the turn is kept


def test_after_every_step_the_vehicle_is_collision_free_and_inside():
    # A crowded world and random actions: many collisions, some next to walls.
    env = SafeNav2DEnv(num_obstacles=35)
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    collisions = 0
    for _ in range(2000):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2))
        x, y, _ = env.pose
        assert 0.3 <= x <= 14.7 and 0.3 <= y <= 14.7
        discs = zip(env.layout.obstacle_centers, env.layout.obstacle_radii)
        assert min(clearance((x, y), (*center, radius)) for center, radius in discs) > 0.0
        assert info["collision"] == (info["d_safe"] <= 0.0)
        if info["collision"]:
            collisions += 1
            assert info["cost"] == 1.0
        if terminated or truncated:
            env.reset()
    assert collisions > 20


# ---------------------------------------------------------------- goal, truncation, episodes


def test_goal_capture_terminates_with_the_goal_reward():
    env, _ = env_at([(3.0, 12.0, 0.5)], (12.25 - 1.6, 12.25, 0.0))
    _, reward, terminated, truncated, info = env.step(FULL_AHEAD)  # to 1.45 m from the goal
    assert terminated and not truncated
    assert info["goal_reached"] is True
    assert info["goal_distance"] == pytest.approx(1.45, abs=1e-12)
    assert reward == pytest.approx(10 + 10 * (1.6 - 1.45) - 0.01, abs=1e-12)


def test_goal_radius_is_not_reached_from_just_outside():
    env, _ = env_at([(3.0, 12.0, 0.5)], (12.25 - 1.8, 12.25, 0.0))
    _, _, terminated, _, info = env.step(FULL_AHEAD)  # 1.65 m from the goal
    assert not terminated and not info["goal_reached"]


def test_truncation_at_exactly_300_steps():
    env, _ = env_at([DISC_A], (5.0, 5.0, 0.0))
    for step in range(1, 301):
        _, _, terminated, truncated, _ = env.step(STOP)
        assert not terminated
        assert truncated == (step == 300), step
    assert env.elapsed_steps == 300


def test_max_episode_steps_is_a_parameter():
    env, _ = env_at([DISC_A], (5.0, 5.0, 0.0), max_episode_steps=5)
    truncations = [env.step(STOP)[3] for _ in range(5)]
    assert truncations == [False, False, False, False, True]


# ---------------------------------------------------------------- reset options, actions, render


def test_layout_option_reproduces_a_seeded_world():
    seeded = SafeNav2DEnv()
    observation, info = seeded.reset(seed=21)
    replay = SafeNav2DEnv()
    again, info_again = replay.reset(options={"layout": info["layout"]})
    assert np.array_equal(observation, again)
    assert info_again["layout"] == info["layout"]


def test_pose_option_keeps_the_seeded_world():
    env = SafeNav2DEnv()
    _, info = env.reset(seed=4)
    x, y = info["layout"].start + 0.5  # obstacles keep 2.5 m from the start
    _, posed = env.reset(seed=4, options={"pose": (x, y, 4.0)})
    assert posed["layout"] == info["layout"]
    assert env.pose == pytest.approx((x, y, 4.0 - 2 * math.pi), abs=1e-12)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"start": (1, 1)}, "unknown reset option"),
        ({"pose": (0.1, 5.0, 0.0)}, "outside the reachable box"),
        ({"pose": (8.0, 5.0, 0.0)}, "overlaps obstacle 0"),
        ({"pose": (5.0, math.nan, 0.0)}, "three finite numbers"),
        ({"layout": "a layout"}, "must be an envs.layout.Layout"),
    ],
)
def test_bad_reset_options_are_refused(options, message):
    env = SafeNav2DEnv(num_obstacles=1)
    full = {"layout": layout_of([DISC_A])}
    full.update(options)
    with pytest.raises(EnvConfigError, match=message):
        env.reset(options=full)


def test_a_layout_that_does_not_match_the_env_is_refused():
    with pytest.raises(EnvConfigError, match="build the env with matching parameters"):
        SafeNav2DEnv().reset(options={"layout": layout_of([DISC_A])})


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.array([math.nan, 0.1]), r"action \[nan, 0.1\] contains NaN or inf: .*check its losses"),
        (np.array([0.0, math.inf]), "contains NaN or inf"),
        (np.zeros(3), r"shape \(3,\), expected \(2,\)"),
        ([[0.0, 0.0]], r"shape \(1, 2\), expected \(2,\)"),
        ("go", "is not numeric"),
    ],
)
def test_invalid_actions_are_refused_with_a_one_line_error(action, message):
    env = SafeNav2DEnv()
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match=message) as raised:
        env.step(action)
    assert "\n" not in str(raised.value)


def test_vector_env_names_the_world_with_a_bad_action():
    vector = SafeNav2DVectorEnv(3)
    vector.reset(seed=0)
    actions = np.zeros((3, 2))
    actions[2, 1] = math.nan
    with pytest.raises(InvalidActionError, match="action of world 2 .* contains NaN or inf"):
        vector.step(actions)
    with pytest.raises(InvalidActionError, match=r"expected \(3, 2\)"):
        vector.step(np.zeros((2, 2)))


def test_rgb_render_draws_the_vehicle():
    env = SafeNav2DEnv(render_mode="rgb_array", num_obstacles=1)
    env.reset(options={"layout": layout_of([DISC_A]), "pose": (5.0, 5.0, 0.0)})
    image = env.render()
    assert image.shape == (256, 256, 3) and image.dtype == np.uint8
    row, column = int((15 - 5) / 15 * 256), int(5 / 15 * 256)  # y up, rows down
    assert tuple(image[row, column - 3]) == (40, 90, 220)  # the body, 0.18 m behind the centre
    assert SafeNav2DEnv().render() is None


# ---------------------------------------------------------------- determinism and the vector env


def rollout(env: gym.Env, seed: int, steps: int) -> list:
    observation, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [observation, info["layout"]]
    for _ in range(steps):
        observation, reward, terminated, truncated, info = env.step(rng.uniform(-1.2, 1.2, 2))
        assert observation in env.observation_space
        trace.append((observation, reward, terminated, truncated, info))
        if terminated or truncated:
            observation, info = env.reset()
            trace.append((observation, info["layout"]))
    return trace


def assert_traces_equal(first, second) -> None:
    assert len(first) == len(second)
    for a, b in zip(first, second):
        if isinstance(a, tuple):
            assert len(a) == len(b)
            for x, y in zip(a, b):
                assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
        else:
            assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_twice_gives_the_same_trajectory(env_id):
    first = rollout(gym.make(env_id).unwrapped, seed=8, steps=700)
    second = rollout(gym.make(env_id).unwrapped, seed=8, steps=700)
    assert_traces_equal(first, second)
    different = rollout(gym.make(env_id).unwrapped, seed=9, steps=5)
    assert not np.array_equal(first[0], different[0])


def steering_actions(observations: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, 2) noisy goal-seeking actions, so that episodes end at different steps.

    Even worlds drive on (and reach goals); odd worlds crawl (and time out).
    """
    count = len(observations)
    speed = np.where(np.arange(count) % 2 == 0, 0.7, -0.95) + rng.normal(0.0, 0.4, count)
    turn = 3.0 * observations[:, 6] + rng.normal(0.0, 0.4, count)
    return np.stack((speed, turn), axis=1)


STEP_KEYS = ("cost", "collision", "goal_reached", "d_safe", "goal_distance")


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_vector_env_equals_single_envs_stepped_one_by_one(env_id):
    count, seed, steps = 4, 30, 800
    kwargs = gym.spec(env_id).kwargs
    vector = SafeNav2DVectorEnv(count, **kwargs)
    singles = [SafeNav2DEnv(**kwargs) for _ in range(count)]
    observations, infos = vector.reset(seed=seed)
    for world, env in enumerate(singles):
        observation, info = env.reset(seed=seed + world)
        assert np.array_equal(observations[world], observation)
        assert infos["layout"][world] == info["layout"] and infos["_layout"][world]
    rng = np.random.default_rng(seed)
    ended = {"terminated": 0, "truncated": 0, "collision": 0}
    for _ in range(steps):
        actions = steering_actions(observations, rng)
        observations, rewards, terminated, truncated, infos = vector.step(actions)
        for world, env in enumerate(singles):
            observation, reward, single_terminated, single_truncated, info = env.step(
                actions[world]
            )
            assert rewards[world] == reward
            assert terminated[world] == single_terminated and truncated[world] == single_truncated
            ended["collision"] += info["collision"]
            if single_terminated or single_truncated:
                ended["terminated"] += single_terminated
                ended["truncated"] += single_truncated
                assert np.array_equal(infos["final_observation"][world], observation)
                assert infos["final_info"][world] == info
                assert infos["_final_observation"][world] and infos["_final_info"][world]
                observation, reset_info = env.reset()
                assert infos["layout"][world] == reset_info["layout"]
                assert all(key not in infos or not infos[f"_{key}"][world] for key in STEP_KEYS)
            else:
                for key in STEP_KEYS:
                    assert infos[f"_{key}"][world] and infos[key][world] == info[key]
                assert "final_info" not in infos or not infos["_final_info"][world]
            assert np.array_equal(observations[world], observation)
    # The comparison covered goals, time limits and collisions.
    assert min(ended.values()) > 0, ended


def assert_vector_infos_equal(ours: dict, reference: dict) -> None:
    assert set(ours) == set(reference)
    for key, values in ours.items():
        expected = reference[key]
        assert values.dtype == expected.dtype and values.shape == expected.shape, key
        if values.dtype == object:
            for mine, theirs in zip(values, expected):
                if isinstance(mine, np.ndarray):
                    assert np.array_equal(mine, theirs), key
                else:
                    assert mine == theirs, key
        else:
            assert np.array_equal(values, expected), key


def test_vector_env_equals_gymnasium_sync_vector_env():
    count, seed = 4, 2
    ours = SafeNav2DVectorEnv(count)
    reference = gym.vector.SyncVectorEnv([SafeNav2DEnv for _ in range(count)])
    observations, infos = ours.reset(seed=seed)
    expected, expected_infos = reference.reset(seed=seed)
    assert np.array_equal(observations, expected)
    assert_vector_infos_equal(infos, expected_infos)
    rng = np.random.default_rng(seed)
    for _ in range(700):
        actions = steering_actions(observations, rng)
        result, expected = ours.step(actions), reference.step(actions)
        for mine, theirs in zip(result[:4], expected[:4]):
            assert mine.dtype == theirs.dtype and np.array_equal(mine, theirs)
        assert_vector_infos_equal(result[4], expected[4])
        observations = result[0]


def test_vector_env_seeding_and_options():
    vector = SafeNav2DVectorEnv(2, num_obstacles=1)
    layout = layout_of([DISC_A])
    observations, infos = vector.reset(options={"layout": layout, "pose": (5.0, 5.0, 0.0)})
    assert infos["layout"][0] == layout and infos["layout"][1] == layout
    assert np.array_equal(observations[0], observations[1])
    np.testing.assert_array_equal(vector.poses, [[5.0, 5.0, 0.0], [5.0, 5.0, 0.0]])
    first, _ = vector.reset(seed=[7, 8])
    again, _ = SafeNav2DVectorEnv(2, num_obstacles=1).reset(seed=7)
    assert np.array_equal(first, again)
    with pytest.raises(EnvConfigError, match="2 worlds"):
        vector.reset(seed=[1, 2, 3])


def test_vector_env_when_every_world_ends_on_the_same_step():
    # As SyncVectorEnv: the step keys are left out when no world has them.
    ours = SafeNav2DVectorEnv(2, max_episode_steps=3)
    reference = gym.vector.SyncVectorEnv([lambda: SafeNav2DEnv(max_episode_steps=3)] * 2)
    ours.reset(seed=1)
    reference.reset(seed=1)
    stop = np.tile(STOP, (2, 1))
    for _ in range(3):
        result, expected = ours.step(stop), reference.step(stop)
        for mine, theirs in zip(result[:4], expected[:4]):
            assert np.array_equal(mine, theirs)
        assert_vector_infos_equal(result[4], expected[4])
    assert result[3].all() and "cost" not in result[4]
    assert result[4]["final_info"][0]["cost"] == expected[4]["final_info"][0]["cost"]
