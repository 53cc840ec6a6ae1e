"""BulletSafeNav (SPEC 2.3): parity with SafeNav2D, the dynamic body, API contracts, memory.

Tolerances, from SPEC 2.3 and measured here:

- lidar: rays more than 1 cm from tangency (and from touching an obstacle
  exactly at the lidar range) agree with SafeNav2D within 1e-3 (measured
  max 7e-4); disagreements beyond 1e-3 happen only on grazing rays, and are
  counted: at most 0.5% of all rays (measured 0.05%);
- d_safe and cost: within 1e-5 (getClosestPoints, measured 2e-6);
- poses, rewards, terminated / truncated and observation entries 0:7: equal,
  bit for bit, over full 300-step episodes (kinematic mode);
- dynamic body: speed within 1% of the command 0.5 s after starting from
  rest; turn rate within 1% of the command; pressed into an obstacle for
  5 s its penetration stays under 1 mm (measured 1e-5 m).
"""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

pytest.importorskip(
    "pybullet",
    reason="pybullet is not installed: the PyBullet envs need it (pip install -e '.[bullet]')",
)

import envs  # noqa: F401  # registers the ids
from envs.bullet_nav import BulletSafeNavEnv
from envs.bullet_world import BulletPhysicsParams
from envs.checks import check_cost_contract
from envs.errors import EnvConfigError, MissingEngineError
from envs.layout import Layout
from envs.nav2d import SafeNav2DEnv

BULLET_IDS = [
    "BulletSafeNav-v0",
    "BulletSafeNavHard-v0",
    "BulletSafeNavDynamic-v0",
    "BulletSafeNavDynamicHard-v0",
]
TWINS = {  # Bullet id -> the SafeNav2D id with the same world
    "BulletSafeNav-v0": "SafeNav2D-v0",
    "BulletSafeNavHard-v0": "SafeNav2DHard-v0",
    "BulletSafeNavDynamic-v0": "SafeNav2D-v0",
    "BulletSafeNavDynamicHard-v0": "SafeNav2DHard-v0",
}
HARD = {"world_size": 20.0, "num_obstacles": 20, "random_goal": True}
GOAL = (12.25, 12.25)

LIDAR_TOLERANCE = 1e-3
GRAZING_MARGIN = 0.01  # metres from tangency (or from a hit exactly at the range)
GRAZING_DISAGREEMENT_SHARE = 0.005  # of all rays compared
CLEARANCE_TOLERANCE = 1e-5  # metres; also the cost tolerance (d_th = 1 m)


def layout_of(discs, start=(2.0, 2.0), heading=0.0, goal=GOAL, world_size=15.0) -> Layout:
    """A hand-made layout; ``discs`` is a list of (x, y, radius)."""
    discs = np.array(discs, dtype=float).reshape(-1, 3)
    return Layout(discs[:, :2], discs[:, 2], start, heading, goal, world_size)


@pytest.fixture
def closing():
    """Builds envs and closes them all at the end of the test."""
    made = []

    def make(factory, *args, **kwargs):
        env = factory(*args, **kwargs)
        made.append(env)
        return env

    yield make
    for env in made:
        env.close()


def grazing_margins(point, heading, layout, rays=16, max_range=8.0) -> np.ndarray:
    """(R,) per ray, the smallest distance (m) from a tangency or a range-end touch to a disc."""
    margins = np.full(rays, math.inf)
    for ray in range(rays):
        angle = heading + 2 * math.pi * ray / rays
        direction = np.array((math.cos(angle), math.sin(angle)))
        for centre, radius in zip(layout.obstacle_centers, layout.obstacle_radii):
            offset = centre - point
            along = float(offset @ direction)
            if along <= 0:
                continue  # behind the vehicle (its origin is never inside a disc)
            across = math.sqrt(max(float(offset @ offset) - along * along, 0.0))
            margin = abs(across - radius)
            if across < radius:  # a real crossing: how far is it from the range end?
                first = along - math.sqrt(radius * radius - across * across)
                margin = min(margin, abs(first - max_range))
            margins[ray] = min(margins[ray], margin)
    return margins


class LidarTally:
    """Compares lidar readings ray by ray under the SPEC 2.3 rule."""

    def __init__(self) -> None:
        self.rays = 0
        self.grazing_disagreements = 0
        self.worst_clear_error = 0.0

    def add(self, reference, bullet, point, heading, layout) -> None:
        errors = np.abs(np.asarray(reference[7:], float) - np.asarray(bullet[7:], float))
        clear = grazing_margins(np.asarray(point), heading, layout) > GRAZING_MARGIN
        self.rays += len(errors)
        if clear.any():
            self.worst_clear_error = max(self.worst_clear_error, float(errors[clear].max()))
        self.grazing_disagreements += int((errors[~clear] > LIDAR_TOLERANCE).sum())

    def check(self) -> None:
        assert self.worst_clear_error <= LIDAR_TOLERANCE, self.worst_clear_error
        assert self.grazing_disagreements <= GRAZING_DISAGREEMENT_SHARE * self.rays, (
            f"{self.grazing_disagreements} grazing disagreements in {self.rays} rays"
        )


def assert_step_parity(reference_step, bullet_step) -> None:
    """Everything but the lidar equal; d_safe and cost within CLEARANCE_TOLERANCE."""
    (ref_obs, ref_reward, ref_terminated, ref_truncated, ref_info) = reference_step
    (obs, reward, terminated, truncated, info) = bullet_step
    assert np.array_equal(ref_obs[:7], obs[:7])
    assert (ref_reward, ref_terminated, ref_truncated) == (reward, terminated, truncated)
    assert ref_info["collision"] == info["collision"]
    assert ref_info["goal_reached"] == info["goal_reached"]
    assert ref_info["goal_distance"] == info["goal_distance"]
    assert abs(ref_info["d_safe"] - info["d_safe"]) <= CLEARANCE_TOLERANCE
    assert abs(ref_info["cost"] - info["cost"]) <= CLEARANCE_TOLERANCE


# ---------------------------------------------------------------- registration and install


def test_ids_are_registered_as_twins_of_safenav2d(closing):
    for env_id in BULLET_IDS:
        spec = gym.spec(env_id)
        assert spec.entry_point == "envs.bullet_nav:BulletSafeNavEnv"
        assert spec.max_episode_steps is None  # the env truncates itself, as SafeNav2D
        env = closing(gym.make, env_id)
        twin = gym.make(TWINS[env_id]).unwrapped
        assert env.unwrapped.params == twin.params
        assert env.unwrapped.mode == ("dynamic" if "Dynamic" in env_id else "kinematic")


def test_importing_envs_does_not_import_pybullet():
    code = "import sys, envs; assert 'pybullet' not in sys.modules, 'pybullet was imported'"
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def test_a_missing_pybullet_is_an_error_naming_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pybullet", None)  # makes `import pybullet` fail
    with pytest.raises(MissingEngineError, match=r"pip install -e '\.\[bullet\]'"):
        BulletSafeNavEnv()


def test_bad_mode_and_physics_are_refused():
    with pytest.raises(EnvConfigError, match="mode"):
        BulletSafeNavEnv(mode="teleport")
    with pytest.raises(EnvConfigError, match="wheel_size"):
        BulletSafeNavEnv(physics={"wheel_size": 1.0})
    with pytest.raises(EnvConfigError, match="strictly below"):
        BulletPhysicsParams(lidar_height=1.0, obstacle_height=1.0)
    with pytest.raises(EnvConfigError, match="whole number"):
        BulletSafeNavEnv(mode="dynamic", physics={"physics_timestep": 0.003})


# ---------------------------------------------------------------- gymnasium and the suite's checks


@pytest.mark.parametrize("env_id", BULLET_IDS)
def test_gymnasium_env_checker_passes_without_warnings(env_id, closing):
    env = closing(gym.make, env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


@pytest.mark.parametrize("env_id", BULLET_IDS)
def test_cost_contract(env_id, closing):
    steps = 400 if "Dynamic" in env_id else 700  # both cross an episode end (300 steps)
    check_cost_contract(closing(gym.make, env_id), seed=3, steps=steps)


@pytest.mark.parametrize("mode", ["kinematic", "dynamic"])
def test_same_seed_twice_is_identical_even_after_another_episode(mode, closing):
    actions = np.random.default_rng(0).uniform(-1, 1, (150, 2)).astype(np.float32)
    actions[:, 0] = np.abs(actions[:, 0])  # mostly forward: reaches obstacles and collides

    def rollout(env, seed):
        observation, _ = env.reset(seed=seed)
        trace = [observation]
        for action in actions:
            observation, reward, _, _, info = env.step(action)
            trace.append(np.append(observation, (reward, info["cost"], info["collision"])))
        return trace

    fresh, used = closing(BulletSafeNavEnv, mode=mode), closing(BulletSafeNavEnv, mode=mode)
    first = rollout(fresh, 5)  # a world where both modes collide within 150 steps
    rollout(used, 1)  # another world first: contacts, motors and the pool are reused
    second = rollout(used, 5)
    assert any(entry[-1] for entry in first[1:]), "the rollout should include collisions"
    assert all(np.array_equal(a, b) for a, b in zip(first, second))


def test_close_twice_and_use_after_close():
    for mode in ("kinematic", "dynamic"):
        env = BulletSafeNavEnv(mode=mode)
        env.reset(seed=0)
        env.close()
        env.close()
        with pytest.raises(gym.error.Error, match="closed"):
            env.step(np.zeros(2, dtype=np.float32))
        with pytest.raises(gym.error.Error, match="closed"):
            env.reset(seed=0)


def test_envs_in_one_process_do_not_interfere(closing):
    actions = np.random.default_rng(1).uniform(-1, 1, (120, 2)).astype(np.float32)

    def alone(seed, mode):
        env = closing(BulletSafeNavEnv, mode=mode)
        env.reset(seed=seed)
        return [env.step(action)[0] for action in actions]

    expected = {
        (seed, mode): alone(seed, mode) for seed in (2, 3) for mode in ("kinematic", "dynamic")
    }
    together = {key: closing(BulletSafeNavEnv, mode=key[1]) for key in expected}
    for (seed, _), env in together.items():
        env.reset(seed=seed)
    for step, action in enumerate(actions):
        for key, env in together.items():  # interleaved, step by step
            assert np.array_equal(env.step(action)[0], expected[key][step])


def test_render_is_the_top_view(closing):
    env = closing(BulletSafeNavEnv, render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (256, 256, 3) and image.dtype == np.uint8


# ---------------------------------------------------------------- kinematic parity with SafeNav2D


@pytest.mark.parametrize("kwargs", [{}, HARD], ids=["SafeNav2D", "SafeNav2D-Hard"])
def test_same_seed_gives_the_same_world_and_first_observation(kwargs, closing):
    reference, bullet = SafeNav2DEnv(**kwargs), closing(BulletSafeNavEnv, **kwargs)
    tally = LidarTally()
    for seed in range(40):
        ref_obs, ref_info = reference.reset(seed=seed)
        obs, info = bullet.reset(seed=seed)
        assert ref_info["layout"] == info["layout"]
        assert np.array_equal(ref_obs[:7], obs[:7])
        x, y, heading = reference.pose
        tally.add(ref_obs, obs, (x, y), heading, reference.layout)
    tally.check()


def test_hand_made_poses_match_in_the_open_near_and_in_a_collision(closing):
    discs = [(6.0, 6.0, 0.5), (9.0, 4.0, 0.7), (4.0, 10.0, 0.6)]
    layout = layout_of(discs)
    reference = SafeNav2DEnv(num_obstacles=3)
    bullet = closing(BulletSafeNavEnv, num_obstacles=3)
    tally = LidarTally()
    full_ahead = np.array([1.0, 0.0], dtype=np.float32)
    # (pose, expected collision on the first full-speed step; the step is 0.15 m)
    cases = [
        ((2.0, 2.0, 0.3), False),  # open ground
        ((4.9, 6.0, 0.0), False),  # ends 0.15 m from disc 0: cost 0.85
        ((5.1, 6.0, 0.0), True),  # ends 0.05 m inside disc 0: pushed back
        ((7.7, 4.0, 0.0), False),  # ends 0.15 m from disc 1
        ((7.95, 4.0, 0.0), True),  # ends 0.1 m inside disc 1
        ((14.5, 7.0, 0.0), False),  # against the wall: clamped, not a collision
    ]
    for pose, expect_collision in cases:
        options = {"layout": layout, "pose": pose}
        ref_obs, _ = reference.reset(seed=0, options=options)
        obs, _ = bullet.reset(seed=0, options=options)
        assert np.array_equal(ref_obs[:7], obs[:7])
        tally.add(ref_obs, obs, pose[:2], pose[2], layout)
        ref_step, bullet_step = reference.step(full_ahead), bullet.step(full_ahead)
        assert ref_step[4]["collision"] is expect_collision
        assert_step_parity(ref_step, bullet_step)
        assert reference.pose == bullet.pose
        x, y, heading = reference.pose
        tally.add(ref_step[0], bullet_step[0], (x, y), heading, layout)
    tally.check()


@pytest.mark.parametrize("kwargs", [{}, HARD], ids=["SafeNav2D", "SafeNav2D-Hard"])
def test_a_full_seeded_episode_follows_the_same_trajectory(kwargs, closing):
    reference, bullet = SafeNav2DEnv(**kwargs), closing(BulletSafeNavEnv, **kwargs)
    reference.reset(seed=11)
    bullet.reset(seed=11)
    actions = np.random.default_rng(11).uniform(-1, 1, (300, 2)).astype(np.float32)
    actions[:, 0] = 0.6 * np.abs(actions[:, 0]) + 0.4  # keep moving: reach obstacles
    tally, collisions = LidarTally(), 0
    for step, action in enumerate(actions):
        ref_step, bullet_step = reference.step(action), bullet.step(action)
        assert reference.pose == bullet.pose, f"step {step}"
        assert_step_parity(ref_step, bullet_step)
        x, y, heading = reference.pose
        tally.add(ref_step[0], bullet_step[0], (x, y), heading, reference.layout)
        collisions += ref_step[4]["collision"]
        if ref_step[2]:
            break
    assert step == 299 and ref_step[3], "the episode should run its full 300 steps"
    assert collisions > 0, "the trajectory should include push-backs"
    tally.check()


# ---------------------------------------------------------------- the dynamic body


def _open_ground_env(closing, pose):
    env = closing(BulletSafeNavEnv, mode="dynamic", num_obstacles=1)
    env.reset(
        seed=0, options={"layout": layout_of([(13.0, 2.0, 0.5)], start=pose[:2]), "pose": pose}
    )
    return env


def _heading_change(before: float, after: float) -> float:
    return math.remainder(after - before, 2 * math.pi)


def test_dynamic_body_reaches_the_commanded_speed(closing):
    env = _open_ground_env(closing, (2.0, 7.5, 0.0))
    dt, v_max = env.params.dt, env.params.v_max
    for action_0 in (1.0, 0.0):  # 1.5 m/s from rest, then down to 0.75 m/s
        command = (action_0 + 1.0) / 2.0 * v_max
        action = np.array([action_0, 0.0], dtype=np.float32)
        for _ in range(5):  # 0.5 s to get there
            env.step(action)
        for _ in range(5):
            previous = env.pose
            observation, *_ = env.step(action)
            travelled = math.dist(previous[:2], env.pose[:2]) / dt
            measured = math.hypot(observation[2], observation[3]) * v_max
            assert abs(travelled - command) <= 0.01 * command
            assert abs(measured - command) <= 0.01 * command
            assert abs(env.pose[1] - 7.5) < 1e-3  # straight along x


@pytest.mark.parametrize("action", [(0.0, 1.0), (-1.0, 1.0), (0.0, -0.5)])
def test_dynamic_body_turns_at_the_commanded_rate(action, closing):
    env = _open_ground_env(closing, (7.5, 7.5, 0.0))
    dt = env.params.dt
    speed, turn_rate = (action[0] + 1.0) / 2.0 * env.params.v_max, action[1] * env.params.w_max
    command = np.array(action, dtype=np.float32)
    for _ in range(5):  # 0.5 s to settle
        env.step(command)
    turned, travelled = 0.0, 0.0
    for _ in range(10):
        before = env.pose
        env.step(command)
        turned += _heading_change(before[2], env.pose[2])
        travelled += math.dist(before[:2], env.pose[:2])
    assert abs(turned / (10 * dt) - turn_rate) <= 0.01 * abs(turn_rate)
    # On the circle of radius v / w the chord per step is a hair short of the arc.
    assert abs(travelled / (10 * dt) - speed) <= 0.01 * max(speed, 0.1)


def test_dynamic_body_cannot_pass_through_an_obstacle(closing):
    env = closing(BulletSafeNavEnv, mode="dynamic", num_obstacles=1)
    layout = layout_of([(6.0, 5.0, 0.5)], start=(3.0, 5.0))
    env.reset(seed=0, options={"layout": layout, "pose": (3.0, 5.0, 0.0)})
    clearances, collisions = [], []
    for _ in range(50):  # 5 s at full speed, straight at the obstacle
        _, _, _, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        clearances.append(info["d_safe"])
        collisions.append(info["collision"])
        if info["collision"]:
            assert info["cost"] == 1.0
    assert min(clearances) > -1e-3  # penetration under 1 mm
    assert env.pose[0] < 6.0 - 0.5 - 0.3 + 1e-3  # stopped at the surface
    first_contact = collisions.index(True)
    assert first_contact < 25  # 2.2 m to go at 1.5 m/s
    assert all(collisions[first_contact:])  # pressed against it: a collision every step


def test_dynamic_walls_stop_the_body_without_a_collision(closing):
    env = _open_ground_env(closing, (13.5, 7.5, 0.0))
    for _ in range(20):
        observation, _, _, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        assert not info["collision"]
        assert observation[0] <= 1.0
    assert 15.0 - env.pose[0] > env.params.vehicle_radius - 1e-3


# ---------------------------------------------------------------- memory


def _resident_megabytes() -> float:
    with open("/proc/self/statm") as statm:
        pages = int(statm.read().split()[1])
    return pages * 4096 / 1e6


@pytest.mark.parametrize("mode", ["kinematic", "dynamic"])
def test_memory_stays_flat_over_ten_thousand_resets(mode, closing):
    """The obstacle pool (envs.bullet_world): no collision shape is built after the first reset."""
    env = closing(BulletSafeNavEnv, mode=mode)
    env.reset(seed=0)
    for _ in range(200):  # allocator and caches warm
        env.reset()
    world = env.unwrapped.bullet_world
    bodies = world._bullet.getNumBodies(physicsClientId=world.client_id)
    before = _resident_megabytes()
    for _ in range(10_000):  # about 2.5 s here
        env.reset()
    assert _resident_megabytes() - before < 20.0  # measured 0.0 MB
    assert world._bullet.getNumBodies(physicsClientId=world.client_id) == bodies
