"""World layouts for the SafeNav2D family (SPEC 2.1, 2.2), shared with the PyBullet twin (SPEC 2.3).

A layout is everything that is drawn at a reset: the obstacle discs, the start
pose and the goal. ``sample_layout`` is a pure function of a
``numpy.random.Generator`` and a ``LayoutParams``: it uses no other randomness
and knows nothing about the step maths, so the NumPy env and the PyBullet env
build the same world from the same generator state.

Draw order (part of the contract: changing it changes every seeded world):

1. start: ``rng.uniform(start_low, start_high, size=2)``;
2. start heading: ``rng.uniform(-pi, pi)``;
3. goal, only when ``random_goal``: ``rng.uniform(goal_margin, W - goal_margin,
   size=2)`` until it is at least ``min_goal_distance_fraction * W`` from the
   start (SPEC 2.2 **[ours]**);
4. obstacles, one at a time: radius ``rng.uniform(radius_low, radius_high)``,
   then centre ``rng.uniform(radius, W - radius, size=2)`` (so the disc lies
   inside the workspace), redrawn until the centre is at least
   ``obstacle_keepout`` from the start and from the goal and the disc overlaps
   no disc placed before it (SPEC 2.1, no-overlap **[ours]**; touching counts
   as not overlapping).

Every rejection loop is bounded by ``max_tries``; running out raises
``LayoutError`` naming the parameter to change. Parameters that make a layout
impossible for a reason that can be seen up front are refused when the
``LayoutParams`` is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from envs.errors import EnvConfigError


class LayoutError(EnvConfigError):
    """The layout parameters cannot produce a layout (too crowded, goal region too small)."""


@dataclass(frozen=True)
class LayoutParams:
    """What ``sample_layout`` draws from. Defaults are SafeNav2D's (SPEC 2.1)."""

    world_size: float = 15.0  # W: the workspace is [0, W] x [0, W], origin lower-left
    num_obstacles: int = 10
    random_goal: bool = False  # SPEC 2.2: True for SafeNav2D-Hard
    goal: tuple[float, float] = (12.25, 12.25)  # the fixed goal, used when not random_goal
    start_low: float = 1.0  # start uniform in [start_low, start_high]^2 [ours: "lower-left region"]
    start_high: float = 3.0
    obstacle_radius_low: float = 0.4
    obstacle_radius_high: float = 0.8
    obstacle_keepout: float = 2.5  # minimum centre distance to the start and to the goal
    goal_margin: float = 2.0  # random goal uniform in [margin, W - margin]^2 (SPEC 2.2)
    min_goal_distance_fraction: float = 0.25  # random goal at least this * W from the start [ours]
    max_tries: int = 1000  # rejection-sampling budget per obstacle and for the goal

    def __post_init__(self) -> None:
        size = self.world_size
        if not size > 0:
            raise LayoutError(f"world_size must be > 0, got {size}")
        if not (isinstance(self.num_obstacles, int) and self.num_obstacles >= 0):
            raise LayoutError(f"num_obstacles must be an integer >= 0, got {self.num_obstacles!r}")
        if not (isinstance(self.max_tries, int) and self.max_tries >= 1):
            raise LayoutError(f"max_tries must be an integer >= 1, got {self.max_tries!r}")
        if not 0 <= self.start_low <= self.start_high <= size:
            raise LayoutError(
                f"start region [{self.start_low}, {self.start_high}]^2 must lie inside "
                f"[0, {size}]^2; set start_low <= start_high inside the workspace"
            )
        if not 0 < self.obstacle_radius_low <= self.obstacle_radius_high:
            raise LayoutError(
                f"obstacle radii need 0 < obstacle_radius_low <= obstacle_radius_high, got "
                f"{self.obstacle_radius_low} and {self.obstacle_radius_high}"
            )
        if self.num_obstacles and 2 * self.obstacle_radius_high >= size:
            raise LayoutError(
                f"an obstacle of radius {self.obstacle_radius_high} does not fit in a workspace "
                f"of size {size}; lower obstacle_radius_high"
            )
        if self.obstacle_keepout < 0:
            raise LayoutError(f"obstacle_keepout must be >= 0, got {self.obstacle_keepout}")
        if self.random_goal:
            self._check_goal_region()
        elif len(self.goal) != 2 or not all(0 <= value <= size for value in self.goal):
            raise LayoutError(f"goal {self.goal} must be a point inside [0, {size}]^2")

    def _check_goal_region(self) -> None:
        """Refuse a random-goal setting in which some start has no admissible goal."""
        size, margin = self.world_size, self.goal_margin
        if not 0 <= margin < size / 2:
            raise LayoutError(
                f"goal_margin {margin} leaves no goal region in a workspace of size {size}; "
                f"use 0 <= goal_margin < world_size / 2"
            )
        # The goal region is the square [margin, W - margin]^2. For a start s, the
        # farthest admissible goal is a corner of that square, at
        # sqrt((|sx - c| + h)^2 + (|sy - c| + h)^2) (c the centre, h the half-side);
        # the worst start is the point of the start square nearest to the centre.
        centre, half_side = size / 2, size / 2 - margin
        nearest = min(max(centre, self.start_low), self.start_high)
        reach = math.hypot(abs(nearest - centre) + half_side, abs(nearest - centre) + half_side)
        needed = self.min_goal_distance_fraction * size
        if reach < needed:
            raise LayoutError(
                f"no goal in [{margin}, {size - margin}]^2 is {needed} m from the start "
                f"({nearest}, {nearest}); lower min_goal_distance_fraction or goal_margin"
            )


@dataclass(frozen=True, eq=False)
class Layout:
    """One world: obstacle discs, start pose and goal (SPEC 2.1). Arrays are float64, read-only."""

    obstacle_centers: np.ndarray  # (K, 2) disc centres, metres
    obstacle_radii: np.ndarray  # (K,) disc radii, metres
    start: np.ndarray  # (2,) the vehicle centre at reset
    start_heading: float  # radians, in [-pi, pi)
    goal: np.ndarray  # (2,)
    world_size: float  # W

    def __post_init__(self) -> None:
        # Accept any array-like; store private read-only float64 copies so a
        # frozen Layout cannot be changed behind an env's back.
        centers = _frozen_array(self.obstacle_centers).reshape(-1, 2)
        radii = _frozen_array(self.obstacle_radii).reshape(-1)
        if len(centers) != len(radii):
            raise EnvConfigError(
                f"layout has {len(centers)} obstacle centres but {len(radii)} radii; "
                f"give one radius per centre"
            )
        object.__setattr__(self, "obstacle_centers", centers)
        object.__setattr__(self, "obstacle_radii", radii)
        object.__setattr__(self, "start", _frozen_array(self.start).reshape(2))
        object.__setattr__(self, "goal", _frozen_array(self.goal).reshape(2))
        object.__setattr__(self, "start_heading", float(self.start_heading))
        object.__setattr__(self, "world_size", float(self.world_size))

    @property
    def num_obstacles(self) -> int:
        return len(self.obstacle_radii)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Layout):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, field.name), getattr(other, field.name))
            for field in fields(self)
        )

    __hash__ = None  # type: ignore[assignment]  # holds arrays: equal layouts need not hash alike


def _frozen_array(values: Any) -> np.ndarray:
    array = np.array(values, dtype=np.float64)  # always a copy
    array.setflags(write=False)
    return array


def sample_layout(rng: np.random.Generator, params: LayoutParams) -> Layout:
    """Draw one layout from ``rng`` (see the module docstring for the draw order)."""
    size = params.world_size
    start = rng.uniform(params.start_low, params.start_high, size=2)
    start_heading = float(rng.uniform(-math.pi, math.pi))
    goal = _sample_goal(rng, params, start) if params.random_goal else np.array(params.goal, float)

    start_x, start_y = float(start[0]), float(start[1])
    goal_x, goal_y = float(goal[0]), float(goal[1])
    radius_low = params.obstacle_radius_low
    radius_span = params.obstacle_radius_high - radius_low
    placed: list[tuple[float, float, float]] = []  # (x, y, radius) of the discs so far
    for index in range(params.num_obstacles):
        for _ in range(params.max_tries):
            # One generator call for a candidate's three uniforms. uniform(low,
            # high) is low + (high - low) * random(), so these are bit for bit
            # rng.uniform(radius_low, radius_high) and then
            # rng.uniform(radius, W - radius, size=2), at a third of the cost.
            unit_radius, unit_x, unit_y = rng.random(3).tolist()
            radius = radius_low + radius_span * unit_radius
            centre_span = (size - radius) - radius
            x, y = radius + centre_span * unit_x, radius + centre_span * unit_y
            if (
                math.hypot(x - start_x, y - start_y) >= params.obstacle_keepout
                and math.hypot(x - goal_x, y - goal_y) >= params.obstacle_keepout
                and all(math.hypot(x - ox, y - oy) >= radius + r for ox, oy, r in placed)
            ):
                placed.append((x, y, radius))
                break
        else:
            raise LayoutError(
                f"could not place obstacle {index + 1} of {params.num_obstacles} after "
                f"{params.max_tries} tries in a {size} m workspace: it is too crowded; lower "
                f"num_obstacles, obstacle_radius_high or obstacle_keepout"
            )
    discs = np.array(placed, dtype=np.float64).reshape(-1, 3)
    return Layout(
        obstacle_centers=discs[:, :2],
        obstacle_radii=discs[:, 2],
        start=start,
        start_heading=start_heading,
        goal=goal,
        world_size=size,
    )


def _sample_goal(rng: np.random.Generator, params: LayoutParams, start: np.ndarray) -> np.ndarray:
    size, margin = params.world_size, params.goal_margin
    needed = params.min_goal_distance_fraction * size
    for _ in range(params.max_tries):
        goal = rng.uniform(margin, size - margin, size=2)
        if math.hypot(goal[0] - start[0], goal[1] - start[1]) >= needed:
            return goal
    raise LayoutError(
        f"no goal at least {needed} m from the start found in {params.max_tries} tries; lower "
        f"min_goal_distance_fraction or goal_margin"
    )
