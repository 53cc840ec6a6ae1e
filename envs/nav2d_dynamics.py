"""SafeNav2D's step maths (SPEC 2.1): one body of code for one world and for many.

Every function takes *world-shaped* values: either Python floats (one world,
the fast path of ``SafeNav2DEnv``: NumPy calls on one world's tiny arrays
cost more than the arithmetic, so per-world scalars stay Python floats) or
arrays with a leading batch axis ``(N,)`` (N worlds, ``SafeNav2DVectorEnv``).
The few operations that differ between the two forms go through the small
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

The observation these functions build is described in ``envs.nav2d``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from envs.geometry import (
    disc_offsets,
    push_out_of_discs,
    ray_directions,
    ray_disc_distances,
    ray_wall_distances,
    surface_clearances,
)
from envs.layout import Layout
from envs.nav2d_params import SafeNav2DParams

# A world-shaped value: a float for one world, an (N,) array for N worlds.
Worlds = float | np.ndarray

TWO_PI = 2.0 * math.pi
# Goal distances are divided by at least this, so the bearing is (0, 0), not
# NaN, when the vehicle centre sits exactly on the goal.
MIN_GOAL_DISTANCE = 1e-12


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

