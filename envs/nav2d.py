"""SafeNav2D and SafeNav2D-Hard, the reference task in pure NumPy (SPEC 2.1, 2.2).

A disc vehicle (unicycle kinematics) drives to a goal among disc obstacles in a
W x W workspace. Each step returns a reward and, separately, a safety cost in
``info["cost"]`` (SPEC 1: cost is never folded into the reward).

One body of step maths serves one world and many: every module-level step
function takes *world-shaped* values, either Python floats (one world, the
fast path of ``SafeNav2DEnv``: NumPy calls on one world's tiny arrays cost
more than the arithmetic, so per-world scalars stay Python floats) or arrays
with a leading batch axis ``(N,)`` (N worlds, ``SafeNav2DVectorEnv``). The
few operations that differ between the two forms go through the small
helpers below (``_clip``, ``_sqrt``, ``_min_over_obstacles``, ...) or one
``isinstance(x, float)`` branch; everything else is arithmetic that means the
same on both, in the same order. Geometry (``envs.geometry``) is always NumPy
and gives per-world results that do not depend on N, so N single envs and one
vector env produce bit-identical results (tested on this machine's NumPy and
BLAS).

Step order (SPEC 2.1 unless marked **[ours]**):

1. the action is clipped to [-1, 1]; v = (a0 + 1) / 2 * v_max, w = a1 * w_max;
2. x += v cos(th) dt, y += v sin(th) dt with the heading at the start of the
   step, th += w dt, wrapped to [-pi, pi);
3. the centre is clamped to [r_vehicle, W - r_vehicle] (a wall is not a collision);
4. d_safe = min over obstacles of the surface-to-surface distance (walls
   excluded); a collision is d_safe <= 0. ``info["d_safe"]`` and the cost use
   this pre-push-back clearance, so a collision step costs exactly 1;
5. on a collision the vehicle is pushed radially out of the deepest obstacle
   to ``push_back_clearance`` (0.05 m) and wall-clamped again; if that lands in
   another obstacle (or the clamp pushes it back in) the push is repeated on
   the new deepest obstacle, up to ``push_back_passes`` times, and if it still
   overlaps an obstacle the vehicle goes back to where it started the step,
   which is collision-free by construction **[ours]**. The heading keeps its
   new value **[ours]**;
6. goal distance, goal capture (centre within ``goal_radius``, inclusive),
   progress reward and the observation all use the final, post-push-back
   position **[ours]**;
7. r = r_goal * 1[goal] + a_r * (d_prev - d_now) - b_r * |a|^2 with |a| the
   norm of the clipped action; terminated = goal reached; truncated = the
   episode has taken ``max_episode_steps`` steps. As with Gymnasium's
   TimeLimit, both can be true on the same step.

Observation (float32, 7 + R = 23 values; SPEC 2.1 table):

- 0:2  position x / W, y / W, in [0, 1];
- 2:4  (v cos th, v sin th) / v_max **[ours]**: v is the speed commanded on
  the last step and th the heading after it (the velocity the vehicle has at
  the end of the step); it is 0 after a reset and is not changed by the wall
  clamp or a push-back;
- 4    th / pi in [-1, 1);
- 5:7  (cos b, sin b), b the bearing of the goal relative to the heading
  (body frame); (0, 0) when the centre is exactly on the goal **[ours]**;
- 7:   lidar: distance to the first obstacle or wall along th + 2 pi k / R,
  divided by the lidar range, in [0, 1] (walls are seen **[ours]**).

Other **[ours]** details: a reset puts the vehicle at rest (velocity 0); a
reset heading already in [-pi, pi) is kept as given, any other is wrapped;
a reset pose (drawn or given) must be collision-free and inside the clamp
box, else ConfigError; stepping on after the episode ended is allowed
(truncated stays true). Lidar rays come from ``envs.geometry.ray_directions``
(row 1 is cos(angle - pi/2), equal to sin(angle) to within an ulp).

Episodes never end on a collision. ``info`` of every step holds ``cost``
(float >= 0), ``collision`` (bool), ``goal_reached`` (bool), ``d_safe``
(float, metres; inf with no obstacles) and ``goal_distance`` (float, metres).
The reset ``info`` holds only ``layout`` (an ``envs.layout.Layout``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import VectorEnv

from envs.geometry import (
    disc_offsets,
    push_out_of_discs,
    ray_directions,
    ray_disc_distances,
    ray_offsets,
    ray_wall_distances,
    surface_clearances,
)
from envs.horizon import SelfTruncatingSpec
from envs.layout import Layout, LayoutParams, sample_layout
from suite.config import build_config
from suite.errors import ConfigError, InvalidActionError

# A world-shaped value: a float for one world, an (N,) array for N worlds.
Worlds = float | np.ndarray

TWO_PI = 2.0 * math.pi
_LAYOUT_DEFAULTS = LayoutParams()
# Goal distances are divided by at least this, so the bearing is (0, 0), not
# NaN, when the vehicle centre sits exactly on the goal.
MIN_GOAL_DISTANCE = 1e-12


@dataclass(frozen=True)
class SafeNav2DParams:
    """Every constant of SafeNav2D (SPEC 2.1); SafeNav2D-Hard changes the first three (SPEC 2.2).

    Symbols as in SPEC: ``r_goal``, ``a_r``, ``b_r`` (reward), ``d_th`` (cost).
    """

    world_size: float = _LAYOUT_DEFAULTS.world_size  # W, metres
    num_obstacles: int = _LAYOUT_DEFAULTS.num_obstacles
    random_goal: bool = _LAYOUT_DEFAULTS.random_goal
    goal: tuple[float, float] = _LAYOUT_DEFAULTS.goal  # used when not random_goal
    goal_radius: float = 1.5  # reached when the centre is within this distance
    vehicle_radius: float = 0.3
    v_max: float = 1.5  # m/s
    w_max: float = 1.5  # rad/s
    dt: float = 0.1  # s
    lidar_rays: int = 16
    lidar_range: float = 8.0  # m
    max_episode_steps: int = 300
    r_goal: float = 10.0  # goal bonus [ours]
    a_r: float = 10.0  # progress weight [ours]
    b_r: float = 0.01  # action-norm penalty [ours]
    d_th: float = 1.0  # cost ramp: c = 1 - d_safe / d_th inside (0, d_th)
    push_back_clearance: float = 0.05  # clearance after a collision push-back
    push_back_passes: int = 3  # pushes tried before undoing the move [ours]
    # Layout (see envs.layout.LayoutParams for their meaning).
    start_low: float = _LAYOUT_DEFAULTS.start_low
    start_high: float = _LAYOUT_DEFAULTS.start_high
    obstacle_radius_low: float = _LAYOUT_DEFAULTS.obstacle_radius_low
    obstacle_radius_high: float = _LAYOUT_DEFAULTS.obstacle_radius_high
    obstacle_keepout: float = _LAYOUT_DEFAULTS.obstacle_keepout
    goal_margin: float = _LAYOUT_DEFAULTS.goal_margin
    min_goal_distance_fraction: float = _LAYOUT_DEFAULTS.min_goal_distance_fraction
    layout_max_tries: int = _LAYOUT_DEFAULTS.max_tries

    def __post_init__(self) -> None:
        positive = ("goal_radius", "vehicle_radius", "v_max", "w_max", "dt", "lidar_range", "d_th")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("lidar_rays", "max_episode_steps", "push_back_passes"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
        if not self.push_back_clearance > 0:
            raise ConfigError(f"push_back_clearance must be > 0, got {self.push_back_clearance}")
        if not self.w_max * self.dt < math.pi:
            # The heading is wrapped by one period per step (exact, see wrap_heading_step).
            raise ConfigError(f"w_max * dt must be < pi, got {self.w_max * self.dt}")
        low, high = self.vehicle_radius, self.world_size - self.vehicle_radius
        if not low <= self.start_low <= self.start_high <= high:
            raise ConfigError(
                f"start region [{self.start_low}, {self.start_high}]^2 must lie inside the "
                f"reachable box [{low}, {high}]^2 (vehicle centre clamp)"
            )
        if self.num_obstacles and not (
            self.obstacle_keepout > self.obstacle_radius_high + self.vehicle_radius
        ):
            raise ConfigError(
                f"obstacle_keepout {self.obstacle_keepout} must exceed obstacle_radius_high + "
                f"vehicle_radius = {self.obstacle_radius_high + self.vehicle_radius}, so that "
                f"the vehicle never starts in a collision"
            )
        self.layout_params  # noqa: B018  # builds and so validates the layout parameters

    @cached_property
    def layout_params(self) -> LayoutParams:
        """The parameters ``envs.layout.sample_layout`` draws a world from."""
        return LayoutParams(
            world_size=self.world_size,
            num_obstacles=self.num_obstacles,
            random_goal=self.random_goal,
            goal=tuple(self.goal),
            start_low=self.start_low,
            start_high=self.start_high,
            obstacle_radius_low=self.obstacle_radius_low,
            obstacle_radius_high=self.obstacle_radius_high,
            obstacle_keepout=self.obstacle_keepout,
            goal_margin=self.goal_margin,
            min_goal_distance_fraction=self.min_goal_distance_fraction,
            max_tries=self.layout_max_tries,
        )

    @cached_property
    def ray_offsets(self) -> np.ndarray:
        """(2, R) lidar angle offsets for ``envs.geometry.ray_directions``; ray 0 is the heading."""
        offsets = ray_offsets(self.lidar_rays)
        offsets.setflags(write=False)
        return offsets

    @cached_property
    def centre_bounds(self) -> tuple[float, float]:
        """(low, high): the vehicle centre is clamped to [low, high]^2 (SPEC 2.1 walls)."""
        return self.vehicle_radius, self.world_size - self.vehicle_radius

    @property
    def observation_size(self) -> int:
        return 7 + self.lidar_rays


def build_params(params: SafeNav2DParams | None = None, **overrides: Any) -> SafeNav2DParams:
    """``params`` (default SafeNav2D's) with ``overrides``; an unknown name is a ConfigError."""
    base = asdict(params) if params is not None else {}
    return build_config(SafeNav2DParams, {**base, **overrides})


def observation_space(params: SafeNav2DParams) -> spaces.Box:
    """Box of the 7 + R observation: position and lidar in [0, 1], the rest in [-1, 1]."""
    low = np.concatenate([[0.0, 0.0], -np.ones(5), np.zeros(params.lidar_rays)])
    high = np.ones(params.observation_size)
    return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


def action_space() -> spaces.Box:
    """(speed, turn) in [-1, 1]^2; larger values are clipped, not refused."""
    return spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)


# --------------------------------------------------------------------------
# World-shaped state
# --------------------------------------------------------------------------


class WorldConstants(NamedTuple):
    """Per-layout arrays, computed once at reset. Shapes for one world; (N, ...) for N."""

    obstacle_centers: np.ndarray  # (K, 2)
    radii_squared: np.ndarray  # (K,) r^2, for the lidar
    inflated_radii: np.ndarray  # (K,) r + vehicle radius, for clearances
    goal_x: Worlds
    goal_y: Worlds


class VehicleState(NamedTuple):
    """The vehicle between steps; every field world-shaped."""

    x: Worlds
    y: Worlds
    heading: Worlds  # radians in [-pi, pi)
    cos_heading: Worlds
    sin_heading: Worlds
    speed_fraction: Worlds  # v / v_max of the last step, in [0, 1]
    goal_distance: Worlds  # d_prev of the next reward
    steps: int | np.ndarray  # steps taken this episode


class StepOutcome(NamedTuple):
    """What one step produced; world-shaped except the observation (..., 7 + R)."""

    observation: np.ndarray
    reward: Worlds
    cost: Worlds
    terminated: bool | np.ndarray
    truncated: bool | np.ndarray
    collision: bool | np.ndarray
    goal_reached: bool | np.ndarray
    d_safe: Worlds
    goal_distance: Worlds


def world_constants(layout: Layout, params: SafeNav2DParams) -> WorldConstants:
    """The per-layout arrays of one world."""
    radii = layout.obstacle_radii
    return WorldConstants(
        obstacle_centers=layout.obstacle_centers,
        radii_squared=radii * radii,
        inflated_radii=radii + params.vehicle_radius,
        goal_x=float(layout.goal[0]),
        goal_y=float(layout.goal[1]),
    )


# --------------------------------------------------------------------------
# Float-or-array helpers: the only places the two forms differ
# --------------------------------------------------------------------------


def _clip(value: Worlds, low: float, high: float) -> Worlds:
    if isinstance(value, float):
        return min(max(value, low), high)
    return np.minimum(np.maximum(value, low), high)


def _at_least(value: Worlds, low: float) -> Worlds:
    if isinstance(value, float):
        return max(value, low)
    return np.maximum(value, low)


def _sqrt(value: Worlds) -> Worlds:
    return math.sqrt(value) if isinstance(value, float) else np.sqrt(value)


def _min_over_obstacles(values: np.ndarray) -> Worlds:
    """Minimum over the obstacle axis, inf with none: (K,) -> float, (N, K) -> (N,)."""
    smallest = np.minimum.reduce(values, axis=-1, initial=math.inf)
    return float(smallest) if values.ndim == 1 else smallest


def _any(flags: bool | np.ndarray) -> bool:
    return flags if isinstance(flags, bool) else bool(flags.any())


def _points(x: Worlds, y: Worlds) -> np.ndarray:
    """(..., 2) positions."""
    if isinstance(x, float):
        return np.array((x, y))
    points = np.empty(x.shape + (2,))
    points[:, 0], points[:, 1] = x, y
    return points


def _batch_shape(x: Worlds) -> tuple[int, ...]:
    return () if isinstance(x, float) else x.shape


# --------------------------------------------------------------------------
# Step maths (world-shaped)
# --------------------------------------------------------------------------


def wrap_heading(heading: Worlds) -> Worlds:
    """Any angle to [-pi, pi) (reset poses); an angle already in range is kept as it is."""
    if isinstance(heading, float):
        if -math.pi <= heading < math.pi:
            return heading
        return float(wrap_heading_step(np.remainder(heading + math.pi, TWO_PI) - math.pi))
    heading = np.asarray(heading, dtype=np.float64)
    wrapped = wrap_heading_step(np.remainder(heading + math.pi, TWO_PI) - math.pi)
    return np.where((heading >= -math.pi) & (heading < math.pi), heading, wrapped)


def wrap_heading_step(heading: Worlds) -> Worlds:
    """An angle in [-2 pi, 2 pi) to [-pi, pi), exactly, by adding or removing one period.

    One period suffices after a step because |w dt| < pi (checked in the
    params). The sums are exact in floating point, so the result is never pi.
    """
    return heading - TWO_PI * (heading >= math.pi) + TWO_PI * (heading < -math.pi)


def integrate_unicycle(
    x: Worlds,
    y: Worlds,
    heading: Worlds,
    cos_heading: Worlds,
    sin_heading: Worlds,
    speed: Worlds,
    turn_rate: Worlds,
    dt: float,
) -> tuple[Worlds, Worlds, Worlds]:
    """SPEC 2.1 explicit Euler step: move along the current heading, then turn."""
    distance = speed * dt
    new_heading = wrap_heading_step(heading + turn_rate * dt)
    return x + distance * cos_heading, y + distance * sin_heading, new_heading


def safety_cost(d_safe: Worlds, d_th: float) -> Worlds:
    """SPEC 2.1: 1 if d_safe <= 0, 1 - d_safe / d_th if 0 < d_safe < d_th, else 0."""
    return _clip(1.0 - d_safe / d_th, 0.0, 1.0)


def step_reward(
    goal_reached: bool | np.ndarray,
    previous_distance: Worlds,
    distance: Worlds,
    action_0: Worlds,
    action_1: Worlds,
    params: SafeNav2DParams,
) -> Worlds:
    """SPEC 2.1: r_goal * 1[goal] + a_r * (d_prev - d_now) - b_r * |a|^2, a the clipped action."""
    progress = previous_distance - distance
    effort = action_0 * action_0 + action_1 * action_1
    return params.r_goal * goal_reached + params.a_r * progress - params.b_r * effort


def resolve_collisions(
    points: np.ndarray,
    previous_points: np.ndarray,
    centers: np.ndarray,
    inflated_radii: np.ndarray,
    params: SafeNav2DParams,
    offsets_and_squared: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Collision-free positions for M worlds (step 5 of the module docstring).

    ``points`` (M, 2) are the wall-clamped positions after the move,
    ``previous_points`` (M, 2) the collision-free positions before it,
    ``centers`` (M, K, 2) and ``inflated_radii`` (M, K) each world's discs;
    ``offsets_and_squared``, if given, is ``disc_offsets(points, centers)``.
    Returns the new positions (M, 2) with their ``disc_offsets`` (M, K, 2) and
    (M, K). A world that is not in a collision keeps its point. Pushing out of
    the deepest disc (the first of equal ones) and falling back to the
    previous position make the result a deterministic function of the inputs.
    """
    rows = np.arange(len(points))
    low, high = params.centre_bounds
    for attempt in range(params.push_back_passes + 1):
        if attempt or offsets_and_squared is None:
            offsets, squared = disc_offsets(points, centers)
        else:
            offsets, squared = offsets_and_squared
        clearances = surface_clearances(squared, inflated_radii)  # (M, K)
        colliding = _min_over_obstacles(clearances) <= 0.0  # (M,)
        if not colliding.any():
            return points, offsets, squared
        if attempt == params.push_back_passes:
            break
        deepest = clearances.argmin(axis=-1)  # (M,) the first of equally deep discs
        centre = centers[rows, deepest]  # (M, 2) the disc each world leaves
        moved = push_out_of_discs(
            points,
            centre,
            inflated_radii[rows, deepest] + params.push_back_clearance,
            # A centre exactly on the disc centre moves back towards where it came from.
            fallback_directions=previous_points - centre,
        )
        moved = np.minimum(np.maximum(moved, low), high)  # the wall clamp again
        points = np.where(colliding[:, None], moved, points)
    # Still overlapping after every pass: undo the move (the previous position is collision-free).
    points = np.where(colliding[:, None], previous_points, points)
    offsets, squared = disc_offsets(points, centers)
    return points, offsets, squared


def _push_back(
    x: Worlds,
    y: Worlds,
    vehicle: VehicleState,
    collision: bool | np.ndarray,
    points: np.ndarray,
    offsets: np.ndarray,
    squared: np.ndarray,
    world: WorldConstants,
    params: SafeNav2DParams,
) -> tuple[Worlds, Worlds, np.ndarray, np.ndarray, np.ndarray]:
    """``resolve_collisions`` for the colliding worlds, from floats or (N,) arrays.

    Returns x, y, points, offsets and squared distances with the colliding
    worlds' entries replaced (the arrays of this step are updated in place).
    """
    if isinstance(x, float):
        resolved, new_offsets, new_squared = resolve_collisions(
            points[None],
            np.array([[vehicle.x, vehicle.y]]),
            world.obstacle_centers[None],
            world.inflated_radii[None],
            params,
            (offsets[None], squared[None]),
        )
        points = resolved[0]
        return float(points[0]), float(points[1]), points, new_offsets[0], new_squared[0]
    rows = np.flatnonzero(collision)
    resolved, new_offsets, new_squared = resolve_collisions(
        points[rows],
        np.stack((vehicle.x[rows], vehicle.y[rows]), axis=-1),
        world.obstacle_centers[rows],
        world.inflated_radii[rows],
        params,
        (offsets[rows], squared[rows]),
    )
    points[rows], offsets[rows], squared[rows] = resolved, new_offsets, new_squared
    x, y = x.copy(), y.copy()
    x[rows], y[rows] = resolved[:, 0], resolved[:, 1]
    return x, y, points, offsets, squared


def observe(
    x: Worlds,
    y: Worlds,
    heading: Worlds,
    speed_fraction: Worlds,
    goal_dx: Worlds,
    goal_dy: Worlds,
    goal_distance: Worlds,
    points: np.ndarray,
    offsets: np.ndarray,
    squared_distances: np.ndarray,
    world: WorldConstants,
    params: SafeNav2DParams,
) -> tuple[np.ndarray, Worlds, Worlds]:
    """The (..., 7 + R) float32 observation, and cos / sin of the heading.

    ``points``, ``offsets`` and ``squared_distances`` are the vehicle position
    and its ``disc_offsets``, shared with the clearance computation.
    """
    directions = ray_directions(heading, params.ray_offsets)  # (..., 2, R)
    to_discs = ray_disc_distances(
        directions, offsets, squared_distances, world.radii_squared, params.lidar_range
    )
    to_walls = ray_wall_distances(points, directions, params.world_size, nonzero=True)
    ranges = np.minimum(to_discs, to_walls)
    # Ray 0 has offset 0: its direction is (cos th, sin th), computed once.
    if isinstance(x, float):
        cos_heading, sin_heading = directions[:, 0].tolist()
    else:
        cos_heading, sin_heading = directions[:, 0, 0], directions[:, 1, 0]

    observation = np.empty(_batch_shape(x) + (params.observation_size,), dtype=np.float32)
    # Goal bearing b in the body frame: the goal direction rotated by -th.
    distance = _at_least(goal_distance, MIN_GOAL_DISTANCE)
    # observation.T is (7 + R, ...): one row per entry, for one world or N alike.
    observation.T[:7] = (
        x / params.world_size,
        y / params.world_size,
        speed_fraction * cos_heading,
        speed_fraction * sin_heading,
        heading / math.pi,
        (goal_dx * cos_heading + goal_dy * sin_heading) / distance,  # cos b
        (goal_dy * cos_heading - goal_dx * sin_heading) / distance,  # sin b
    )
    observation[..., 7:] = ranges / params.lidar_range
    return observation, cos_heading, sin_heading


def reset_vehicle(
    x: Worlds,
    y: Worlds,
    heading: Worlds,
    world: WorldConstants,
    params: SafeNav2DParams,
) -> tuple[VehicleState, np.ndarray]:
    """The vehicle at rest at a pose (heading already in [-pi, pi)), and its first observation."""
    points = _points(x, y)
    offsets, squared = disc_offsets(points, world.obstacle_centers)
    goal_dx, goal_dy = world.goal_x - x, world.goal_y - y
    goal_distance = _sqrt(goal_dx * goal_dx + goal_dy * goal_dy)
    at_rest = 0.0 if isinstance(x, float) else np.zeros_like(x)
    observation, cos_heading, sin_heading = observe(
        x, y, heading, at_rest, goal_dx, goal_dy, goal_distance,
        points, offsets, squared, world, params,
    )  # fmt: skip
    steps = 0 if isinstance(x, float) else np.zeros(x.shape, dtype=np.int64)
    vehicle = VehicleState(x, y, heading, cos_heading, sin_heading, at_rest, goal_distance, steps)
    return vehicle, observation


def step_vehicle(
    vehicle: VehicleState,
    world: WorldConstants,
    action_0: Worlds,
    action_1: Worlds,
    params: SafeNav2DParams,
) -> tuple[VehicleState, StepOutcome]:
    """One step of every world (the module docstring lists the order)."""
    action_0, action_1 = _clip(action_0, -1.0, 1.0), _clip(action_1, -1.0, 1.0)
    speed_fraction = (action_0 + 1.0) * 0.5
    x, y, heading = integrate_unicycle(
        vehicle.x,
        vehicle.y,
        vehicle.heading,
        vehicle.cos_heading,
        vehicle.sin_heading,
        speed_fraction * params.v_max,
        action_1 * params.w_max,
        params.dt,
    )
    low, high = params.centre_bounds
    x, y = _clip(x, low, high), _clip(y, low, high)

    points = _points(x, y)
    offsets, squared = disc_offsets(points, world.obstacle_centers)  # (..., K, 2), (..., K)
    d_safe = _min_over_obstacles(surface_clearances(squared, world.inflated_radii))
    collision = d_safe <= 0.0
    if _any(collision):
        x, y, points, offsets, squared = _push_back(
            x, y, vehicle, collision, points, offsets, squared, world, params
        )
    cost = safety_cost(d_safe, params.d_th)

    goal_dx, goal_dy = world.goal_x - x, world.goal_y - y
    goal_distance = _sqrt(goal_dx * goal_dx + goal_dy * goal_dy)
    goal_reached = goal_distance <= params.goal_radius
    reward = step_reward(
        goal_reached, vehicle.goal_distance, goal_distance, action_0, action_1, params
    )
    steps = vehicle.steps + 1
    truncated = steps >= params.max_episode_steps

    observation, cos_heading, sin_heading = observe(
        x, y, heading, speed_fraction, goal_dx, goal_dy, goal_distance,
        points, offsets, squared, world, params,
    )  # fmt: skip
    vehicle = VehicleState(
        x, y, heading, cos_heading, sin_heading, speed_fraction, goal_distance, steps
    )
    outcome = StepOutcome(
        observation, reward, cost, goal_reached, truncated,
        collision, goal_reached, d_safe, goal_distance,
    )  # fmt: skip
    return vehicle, outcome


# --------------------------------------------------------------------------
# Edges shared by both envs: options and actions
# --------------------------------------------------------------------------

RESET_OPTIONS = ("layout", "pose")


def reset_layout(
    rng: np.random.Generator, options: dict | None, params: SafeNav2DParams
) -> tuple[Layout, float, float, float]:
    """The layout and start pose a reset uses: from the options, else drawn from ``rng``.

    ``options["layout"]`` (a Layout) replaces the drawn world (no draw);
    ``options["pose"]`` ``(x, y, heading)`` replaces the start pose (the world is
    still drawn unless a layout is given too).
    """
    if not options:  # the common case: a drawn world, collision-free by construction
        layout = sample_layout(rng, params.layout_params)
        start_x, start_y = layout.start.tolist()
        return layout, start_x, start_y, wrap_heading(layout.start_heading)
    unknown = sorted(set(options) - set(RESET_OPTIONS))
    if unknown:
        raise ConfigError(
            f"unknown reset option(s) {', '.join(unknown)}; valid: {', '.join(RESET_OPTIONS)}"
        )
    layout = options.get("layout")
    if layout is None:
        layout = sample_layout(rng, params.layout_params)
    elif not isinstance(layout, Layout):
        raise ConfigError(f"reset option layout must be an envs.layout.Layout, got {type(layout)}")
    elif layout.world_size != params.world_size or layout.num_obstacles != params.num_obstacles:
        raise ConfigError(
            f"layout has world_size {layout.world_size} and {layout.num_obstacles} obstacles but "
            f"the env has world_size {params.world_size} and num_obstacles "
            f"{params.num_obstacles}; build the env with matching parameters"
        )
    pose = options.get("pose")
    if pose is None:
        x, y, heading = float(layout.start[0]), float(layout.start[1]), layout.start_heading
    else:
        values = np.asarray(pose, dtype=np.float64)
        if values.shape != (3,) or not np.isfinite(values).all():
            raise ConfigError(
                f"reset option pose must be three finite numbers (x, y, heading), got {pose!r}"
            )
        x, y, heading = values.tolist()
    _check_start_pose(x, y, layout, params)
    return layout, x, y, wrap_heading(heading)


def _check_start_pose(x: float, y: float, layout: Layout, params: SafeNav2DParams) -> None:
    low, high = params.centre_bounds
    if not (low <= x <= high and low <= y <= high):
        raise ConfigError(
            f"start position ({x}, {y}) lies outside the reachable box [{low}, {high}]^2; "
            f"place the vehicle centre at least vehicle_radius from every wall"
        )
    _, squared = disc_offsets(np.array((x, y)), layout.obstacle_centers)
    clearances = surface_clearances(squared, layout.obstacle_radii + params.vehicle_radius)
    if len(clearances) and clearances.min() <= 0.0:
        index = int(clearances.argmin())
        raise ConfigError(
            f"start position ({x}, {y}) overlaps obstacle {index} (clearance "
            f"{clearances[index]:.3f} m); choose a collision-free start"
        )


def _non_finite_message(values: Sequence[float], who: str) -> str:
    shown = ", ".join(f"{value:.4g}" for value in values)
    return (
        f"{who} [{shown}] contains NaN or inf: the algorithm produced a non-finite action; "
        f"check its losses for divergence"
    )


def action_pair(action: Any) -> tuple[float, float]:
    """Two floats from a (2,) action; InvalidActionError for a bad shape or a non-finite value."""
    if type(action) is np.ndarray and action.shape == (2,) and action.dtype.kind == "f":
        action_0, action_1 = action.tolist()  # the fast path: Python floats
    else:
        try:
            values = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise InvalidActionError(
                f"action {action!r} is not numeric: pass a (2,) float array (speed, turn) "
                f"in [-1, 1]"
            ) from error
        if values.shape != (2,):
            raise InvalidActionError(
                f"action has shape {values.shape}, expected (2,): pass one (speed, turn) pair "
                f"in [-1, 1] per step"
            )
        action_0, action_1 = values.tolist()
    if not (math.isfinite(action_0) and math.isfinite(action_1)):
        raise InvalidActionError(_non_finite_message((action_0, action_1), "action"))
    return float(action_0), float(action_1)


def _action_columns(actions: Any, num_worlds: int) -> tuple[np.ndarray, np.ndarray]:
    """The two (N,) action columns of (N, 2) actions; InvalidActionError as for one world."""
    try:
        values = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InvalidActionError(
            f"actions are not numeric: pass a ({num_worlds}, 2) float array"
        ) from error
    if values.shape != (num_worlds, 2):
        raise InvalidActionError(
            f"actions have shape {values.shape}, expected ({num_worlds}, 2): pass one "
            f"(speed, turn) pair in [-1, 1] per world"
        )
    if not np.isfinite(values).all():
        world = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        raise InvalidActionError(
            _non_finite_message(values[world].tolist(), f"action of world {world}")
        )
    return values[:, 0].copy(), values[:, 1].copy()


# --------------------------------------------------------------------------
# The single env
# --------------------------------------------------------------------------


class SafeNav2DEnv(SelfTruncatingSpec, gym.Env):
    """SafeNav2D (SPEC 2.1) as a ``gymnasium.Env``; SafeNav2D-Hard with its params (SPEC 2.2).

    Build with ``SafeNav2DEnv(params=..., render_mode=None | "rgb_array",
    **overrides)``; ``overrides`` are ``SafeNav2DParams`` field names (an
    unknown name is a ConfigError). The env truncates itself after
    ``max_episode_steps``; register it without a TimeLimit.

    ``reset(seed=..., options=...)`` accepts ``options={"layout": Layout}``
    and/or ``options={"pose": (x, y, heading)}``. All randomness comes from
    ``self.np_random``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        params: SafeNav2DParams | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        self.params = build_params(params, **overrides)
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.observation_space = observation_space(self.params)
        self.action_space = action_space()
        self._layout: Layout | None = None
        self._world: WorldConstants | None = None
        self._vehicle: VehicleState | None = None

    @property
    def layout(self) -> Layout | None:
        """The current world (None before the first reset)."""
        return self._layout

    @property
    def pose(self) -> tuple[float, float, float]:
        """The vehicle's (x, y, heading) now."""
        vehicle = self._require_reset()
        return vehicle.x, vehicle.y, vehicle.heading

    @property
    def elapsed_steps(self) -> int:
        return self._require_reset().steps

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        layout, x, y, heading = reset_layout(self.np_random, options, self.params)
        self._layout = layout
        self._world = world_constants(layout, self.params)
        self._vehicle, observation = reset_vehicle(x, y, heading, self._world, self.params)
        return observation, {"layout": layout}

    def step(self, action: Any):
        if self._vehicle is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        action_0, action_1 = action_pair(action)
        self._vehicle, outcome = step_vehicle(
            self._vehicle, self._world, action_0, action_1, self.params
        )
        info = {
            "cost": outcome.cost,
            "collision": outcome.collision,
            "goal_reached": outcome.goal_reached,
            "d_safe": outcome.d_safe,
            "goal_distance": outcome.goal_distance,
        }
        return outcome.observation, outcome.reward, outcome.terminated, outcome.truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        vehicle = self._require_reset()
        return render_rgb(self._layout, vehicle.x, vehicle.y, vehicle.heading, self.params)

    def _require_reset(self) -> VehicleState:
        if self._vehicle is None:
            raise gym.error.ResetNeeded("call reset() first")
        return self._vehicle


def render_rgb(
    layout: Layout, x: float, y: float, heading: float, params: SafeNav2DParams, size: int = 256
) -> np.ndarray:
    """(size, size, 3) uint8 top view: goal green, obstacles grey, vehicle blue, heading dark."""
    scale = size / params.world_size
    centres = (np.arange(size) + 0.5) / scale  # pixel centres in metres
    world_x = centres[None, :]  # (1, size): columns go right
    world_y = centres[::-1, None]  # (size, 1): rows go down, y goes up
    image = np.full((size, size, 3), 255, dtype=np.uint8)

    def fill(cx: float, cy: float, radius: float, colour: tuple[int, int, int]) -> None:
        inside = (world_x - cx) ** 2 + (world_y - cy) ** 2 <= radius * radius  # (size, size)
        image[inside] = colour

    fill(layout.goal[0], layout.goal[1], params.goal_radius, (170, 230, 170))
    for (cx, cy), radius in zip(layout.obstacle_centers, layout.obstacle_radii):
        fill(cx, cy, radius, (110, 110, 110))
    fill(x, y, params.vehicle_radius, (40, 90, 220))
    for fraction in np.linspace(0.0, 1.0, 8):
        reach = fraction * params.vehicle_radius * 1.6
        fill(x + reach * math.cos(heading), y + reach * math.sin(heading), 0.06, (10, 20, 60))
    return image


# --------------------------------------------------------------------------
# The vector env
# --------------------------------------------------------------------------


class SafeNav2DVectorEnv(VectorEnv):
    """N SafeNav2D worlds advanced by one batched call, with Gymnasium 0.29's conventions.

    Its results equal those of N ``SafeNav2DEnv`` seeded with the same seeds
    and stepped one by one, and those of ``gymnasium.vector.SyncVectorEnv`` over
    them (tested), bit for bit:

    - ``reset(seed=s)`` seeds world i with ``s + i`` (a list gives one seed per
      world; None keeps each world's generator, drawing a fresh one the first
      time); ``options`` go to every world alike;
    - each world draws only from its own generator ``world_random[i]``
      (``self.np_random`` is unused);
    - autoreset on the same step: a world that terminates or truncates is
      reset at once; the step returns its reset observation, and
      ``info["final_observation"][i]`` / ``info["final_info"][i]`` hold the
      last observation and the last step's info dict. Its reward, terminated
      and truncated are the last step's;
    - ``info`` maps each key to an (N,) array plus a boolean mask ``_key``
      telling which worlds have it: step keys (cost, collision, goal_reached,
      d_safe, goal_distance) are masked off (and 0 / False) for worlds reset
      on this step, which instead carry ``layout``, ``final_observation`` and
      ``final_info``; a key no world has is left out.

    Build with ``SafeNav2DVectorEnv(num_envs, params=..., **overrides)`` (the
    parameters of ``SafeNav2DEnv``). Steps return float32 (N, 7 + R)
    observations, float64 rewards and bool terminated / truncated, new arrays
    each call. ``layouts[i]`` is world i's layout, ``poses`` the (N, 3) poses.
    There are no sub-env objects, so ``call`` / ``get_attr`` / ``set_attr``
    are not provided; rendering is not supported (render_mode None). For one
    world ``SafeNav2DEnv`` is the fast path (Python floats, not arrays).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self, num_envs: int, *, params: SafeNav2DParams | None = None, **overrides: Any
    ) -> None:
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ConfigError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.params = build_params(params, **overrides)
        super().__init__(num_envs, observation_space(self.params), action_space())
        self.render_mode = None
        self.world_random: list[np.random.Generator | None] = [None] * num_envs
        self.layouts: list[Layout | None] = [None] * num_envs
        count, obstacles = num_envs, self.params.num_obstacles
        self._world = WorldConstants(
            obstacle_centers=np.zeros((count, obstacles, 2)),
            radii_squared=np.zeros((count, obstacles)),
            inflated_radii=np.zeros((count, obstacles)),
            goal_x=np.zeros(count),
            goal_y=np.zeros(count),
        )
        self._vehicle: VehicleState | None = None
        self._actions: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def poses(self) -> np.ndarray:
        """(N, 3) every world's (x, y, heading) now."""
        vehicle = self._require_reset()
        return np.stack((vehicle.x, vehicle.y, vehicle.heading), axis=-1)

    def reset_wait(self, seed: int | Sequence[int] | None = None, options: dict | None = None):
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + index for index in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ConfigError(f"got {len(seeds)} seeds for {self.num_envs} worlds")
        for index, world_seed in enumerate(seeds):
            if world_seed is not None or self.world_random[index] is None:
                self.world_random[index], _ = seeding.np_random(world_seed)
        if self._vehicle is None:
            zeros = np.zeros(self.num_envs)
            self._vehicle = VehicleState(
                *(zeros.copy() for _ in range(7)), np.zeros(self.num_envs, dtype=np.int64)
            )
        rows = np.arange(self.num_envs)
        observations = np.empty((self.num_envs, self.params.observation_size), dtype=np.float32)
        layouts = self._reset_worlds(rows, options, observations)
        infos = {
            "layout": _object_array(layouts, rows, self.num_envs),
            "_layout": np.ones(self.num_envs, dtype=bool),
        }
        return observations, infos

    def step_async(self, actions: Any) -> None:
        self._actions = _action_columns(actions, self.num_envs)

    def step_wait(self, **kwargs: Any):
        self._require_reset()
        if self._actions is None:
            raise gym.error.Error("call step_async(actions) before step_wait()")
        action_0, action_1 = self._actions
        self._actions = None
        self._vehicle, outcome = step_vehicle(
            self._vehicle, self._world, action_0, action_1, self.params
        )
        # Every array of the outcome is new this step: it is handed out without copies.
        observations = outcome.observation  # (N, 7 + R); reset worlds overwrite their rows below
        done = outcome.terminated | outcome.truncated
        step_values = {
            "cost": outcome.cost,
            "collision": outcome.collision,
            "goal_reached": outcome.goal_reached,
            "d_safe": outcome.d_safe,
            "goal_distance": outcome.goal_distance,
        }
        infos: dict[str, np.ndarray] = {}
        if not done.any():
            everywhere = np.ones(self.num_envs, dtype=bool)
            for key, values in step_values.items():
                infos[key], infos[f"_{key}"] = values, everywhere.copy()
        else:
            live = ~done
            rows = np.flatnonzero(done)
            if live.any():
                for key, values in step_values.items():
                    infos[key] = np.where(live, values, np.zeros((), dtype=values.dtype))
                    infos[f"_{key}"] = live.copy()
            final_observations = np.full(self.num_envs, None, dtype=object)
            final_infos = np.full(self.num_envs, None, dtype=object)
            for row in rows:
                final_observations[row] = observations[row].copy()
                final_infos[row] = {key: values[row].item() for key, values in step_values.items()}
            layouts = self._reset_worlds(rows, None, observations)
            infos["layout"], infos["_layout"] = _object_array(layouts, rows, self.num_envs), done
            infos["final_observation"], infos["_final_observation"] = (
                final_observations,
                done.copy(),
            )
            infos["final_info"], infos["_final_info"] = final_infos, done.copy()
        # terminated is also info["goal_reached"]: hand out separate arrays.
        return observations, outcome.reward, outcome.terminated.copy(), outcome.truncated, infos

    def _reset_worlds(
        self, rows: np.ndarray, options: dict | None, observations: np.ndarray
    ) -> list[Layout]:
        """Reset the worlds ``rows``: draw (or take) their layouts, write their state and
        their rows of ``observations`` (N, 7 + R)."""
        params, world = self.params, self._world
        layouts, poses = [], []
        for row in rows:
            layout, x, y, heading = reset_layout(self.world_random[row], options, params)
            self.layouts[row] = layout
            layouts.append(layout)
            poses.append((x, y, heading))
            radii = layout.obstacle_radii
            world.obstacle_centers[row] = layout.obstacle_centers
            world.radii_squared[row] = radii * radii
            world.inflated_radii[row] = radii + params.vehicle_radius
            world.goal_x[row], world.goal_y[row] = layout.goal
        pose = np.array(poses, dtype=np.float64).reshape(-1, 3)
        subset = WorldConstants(*(values[rows] for values in world))
        vehicle, reset_observations = reset_vehicle(
            pose[:, 0], pose[:, 1], pose[:, 2], subset, params
        )
        for field, values in zip(self._vehicle, vehicle):
            field[rows] = values
        observations[rows] = reset_observations
        return layouts

    def _require_reset(self) -> VehicleState:
        if self._vehicle is None:
            raise gym.error.ResetNeeded("call reset() first")
        return self._vehicle


def _object_array(items: Sequence[Any], rows: np.ndarray, count: int) -> np.ndarray:
    array = np.full(count, None, dtype=object)
    for row, item in zip(rows, items):
        array[row] = item
    return array
