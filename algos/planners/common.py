"""What the classical planners share: the world's constants, the observation decoded,
the obstacles the lidar implies, the unicycle's forward model and the action map.

Everything here is a pure function of the observation and of ``SafeNav2DParams``
(SPEC 2.1): the 23 floats are

- 0:2 position x / W, y / W; 2:4 velocity (v cos th, v sin th) / v_max; 4 th / pi;
- 5:7 (cos b, sin b), b the goal's bearing relative to the heading (no distance);
- 7:23 the 16 lidar readings, distance / lidar_range to the first obstacle *or wall*
  along th + 2 pi k / 16.

Walls cost nothing and never stop the vehicle (its centre is clamped, SPEC 2.1), so
the planners drop the rays that end on a wall: with the position known, a wall hit
is a reading equal to the ray's distance to the workspace boundary.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from envs.nav2d import SafeNav2DParams, build_params
from suite.errors import ConfigError
from suite.types import EpisodeRecord, TaskSpec, Transition

# The env entry points whose constants world_params can read (the SafeNav2D family).
SAFENAV_ENTRY_POINTS = ("envs.nav2d:SafeNav2DEnv", "envs.bullet_nav:BulletSafeNavEnv")
# Env kwargs that are not SafeNav2DParams fields (the PyBullet twin's own).
_NON_PARAM_KWARGS = ("mode", "physics", "render_mode")
# A reading this close (metres) to the ray's distance to the boundary is a wall hit; the
# observation's float32 position and reading are exact to about 1e-6 m here.
WALL_TOLERANCE = 1e-3


def world_params(task: TaskSpec) -> SafeNav2DParams:
    """The constants of ``task``'s SafeNav2D-family env (vehicle limits, lidar, cost), from
    its registration and the task's env kwargs: what a planner may know by design."""
    import envs  # noqa: F401  (registers the env ids)

    spec = gym.spec(task.env_id)
    if spec.entry_point not in SAFENAV_ENTRY_POINTS:
        raise ConfigError(
            f"the planners drive the SafeNav2D family only (SafeNav2D, -Hard, the PyBullet "
            f"twins); task {task.id!r} runs {task.env_id}"
        )
    kwargs = {**spec.kwargs, **dict(task.env_kwargs)}
    for name in _NON_PARAM_KWARGS:
        kwargs.pop(name, None)
    return build_params(kwargs.pop("params", None), **kwargs)


class Observation(NamedTuple):
    """One decoded observation; angles in radians, lengths in metres, world frame
    unless named body."""

    x: float
    y: float
    heading: float
    speed: float  # |v|, in [0, v_max]
    goal_bearing: float  # b, body frame: the goal lies at heading + b
    ray_angles: np.ndarray  # (R,) world-frame ray headings
    ranges: np.ndarray  # (R,) lidar distances
    obstacle_hits: np.ndarray  # (R,) bool: the ray ends on an obstacle (not a wall, not max range)


def decode(obs: np.ndarray, params: SafeNav2DParams) -> Observation:
    """The observation's fields in physical units (module docstring)."""
    values = np.asarray(obs, dtype=np.float64)
    if values.shape != (params.observation_size,):
        raise ConfigError(
            f"a planner got an observation of shape {values.shape}, expected "
            f"({params.observation_size},) (SafeNav2D's layout)"
        )
    size = params.world_size
    x, y = float(values[0]) * size, float(values[1]) * size
    heading = float(values[4]) * math.pi
    speed = math.hypot(float(values[2]), float(values[3])) * params.v_max
    cos_b, sin_b = float(values[5]), float(values[6])
    goal_bearing = math.atan2(sin_b, cos_b) if (cos_b or sin_b) else 0.0
    ranges = values[7:] * params.lidar_range
    angles = heading + 2.0 * math.pi * np.arange(params.lidar_rays) / params.lidar_rays
    walls = boundary_distances(x, y, angles, size)
    hits = (ranges < params.lidar_range - WALL_TOLERANCE) & (
        np.abs(ranges - walls) > WALL_TOLERANCE
    )
    return Observation(x, y, heading, speed, goal_bearing, angles, ranges, hits)


def boundary_distances(x: float, y: float, angles: np.ndarray, world_size: float) -> np.ndarray:
    """(R,) distance from (x, y) inside [0, W]^2 along each angle to the workspace boundary."""
    cos, sin = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        along_x = np.where(cos > 0, (world_size - x) / cos, np.where(cos < 0, -x / cos, np.inf))
        along_y = np.where(sin > 0, (world_size - y) / sin, np.where(sin < 0, -y / sin, np.inf))
    return np.minimum(along_x, along_y)


def implied_obstacles(seen: Observation, radius: float) -> np.ndarray:
    """(M, 2) centres of the discs of radius ``radius`` the obstacle hits imply: each hit
    point is taken as the near side of a disc whose centre lies ``radius`` further along
    the ray. With ``radius`` the smallest obstacle radius the disc lies inside the real
    obstacle's neighbourhood, so the clearance to it is a fair stand-in for d_safe."""
    angles = seen.ray_angles[seen.obstacle_hits]
    reach = seen.ranges[seen.obstacle_hits] + radius
    return np.stack((seen.x + reach * np.cos(angles), seen.y + reach * np.sin(angles)), axis=-1)


def unicycle_arcs(
    x: float, y: float, heading: float, speeds: np.ndarray, turn_rates: np.ndarray,
    steps: int, dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions (S, steps, 2) and final headings (S,) of S constant (v, w) commands held
    for ``steps`` env steps, with the env's Euler update (move along the heading at the
    start of the step, then turn; SPEC 2.1). No wall clamp: a planner's forecast."""
    count = len(speeds)
    positions = np.empty((count, steps, 2))
    px, py = np.full(count, x), np.full(count, y)
    theta = np.full(count, heading)
    for step in range(steps):
        px = px + speeds * dt * np.cos(theta)
        py = py + speeds * dt * np.sin(theta)
        theta = theta + turn_rates * dt
        positions[:, step, 0], positions[:, step, 1] = px, py
    return positions, theta


def action_for(speed: float, turn_rate: float, params: SafeNav2DParams) -> np.ndarray:
    """The (2,) float32 action the env maps to (speed, turn_rate): the inverse of
    v = (a0 + 1) / 2 * v_max, w = a1 * w_max (SPEC 2.1), clipped to [-1, 1]."""
    action_0 = 2.0 * speed / params.v_max - 1.0
    action_1 = turn_rate / params.w_max
    return np.clip(np.array((action_0, action_1)), -1.0, 1.0).astype(np.float32)


def check_positive(config: Any, *names: str) -> None:
    """ValueError naming the first of ``names`` that is not > 0 (build_config reports it)."""
    for name in names:
        value = getattr(config, name)
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value}")


class Planner:
    """The Algorithm protocol's learning half, which a planner does not use: it observes
    nothing, never learns (``update`` returns {}) and has no state to save. A planner
    class sets ``Config`` and defines ``act``."""

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        pass

    def update(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:
            raise ConfigError(f"a planner has no state, got keys {sorted(state)}")

    # suite.types.PolicyState: a planner is its config and the task, both stored with the run.
    def policy_state(self) -> dict[str, Any]:
        return {}

    def load_policy_state(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state)
