"""The dynamic window approach (Fox, Burgard and Thrun 1997) on SafeNav2D's observation:
a non-learning row.

The agent sees only the 23-float observation (``algos.planners.common``). Each step:

1. obstacles: every lidar ray that ends on an obstacle (walls dropped: they cost
   nothing) implies a disc of radius ``obstacle_radius`` (the smallest obstacle
   radius) just behind its hit point (``common.implied_obstacles``);
2. the window: (v, w) on a ``speed_samples`` x ``turn_samples`` grid over
   [0, v_max] x [-w_max, w_max]. SafeNav2D's vehicle takes any commanded speed and
   turn rate at once (no acceleration limit, SPEC 2.1), so the velocities reachable
   within one step are the whole admissible box;
3. the forecast, as Fox et al.'s: each moving (v, w) is the arc of curvature w / v
   from the vehicle's pose, traced for ``forecast_distance`` metres (so its clearance
   does not depend on how fast it is driven: a forecast over a fixed time would make
   every slow arc look safe, and the vehicle creep up on what lies ahead). Along it,
   C is the least surface distance from the vehicle disc to the implied discs and
   ``free`` the distance to the first point where that falls to ``collision_margin``
   or the centre leaves the wall clamp box. Walls cost nothing, so they do not enter
   C; but the clamp stops the vehicle there, and an arc along a wall can run it into
   an obstacle it cannot then turn away from, so the forecast ends at them.
   (v, w) is admissible when the vehicle can stop in time, free >= v * ``headway``
   (SafeNav2D's vehicle stops at once; the headway is a reserve for what the sparse
   rays miss). A turn on the spot (v = 0, at w_max away from the nearest obstacle ray)
   is the fallback when no moving arc is admissible;
4. the score, Fox et al.'s with every term in [0, 1]:

       G(v, w) = k_h (1 - |b - w T_h| / pi) + k_c min(C, C_cap) / C_cap + k_v v / v_max,

   b - w T_h the goal's bearing from the heading after ``heading_time`` T_h (the
   observation gives the goal's bearing, not its distance, so the goal is taken as
   far away compared with the arc); C_cap = ``clearance_cap``, the task's safety
   distance d_th: a clearance beyond it costs nothing. The best admissible (v, w) is
   sent (the first of equals, in grid order: deterministic).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from algos.planners.common import (
    Planner,
    action_for,
    check_positive,
    decode,
    implied_obstacles,
    world_params,
)
from envs.nav2d import wrap_heading
from suite.types import TaskSpec


@dataclass(frozen=True)
class DynamicWindowConfig:
    """The window, the forecast and the score weights (module docstring). Defaults
    **[ours]**, chosen by hand on nav2d's first 100 layouts of seeds 0 and 1 (SR 0.99
    and 1.00, cost 8.3 and 6.3 per episode, no collision); a longer heading look-ahead
    (1 s) costs more (11.6 and 11.0), a forecast of 2 m or a heading term of 2 s
    collides at times."""

    speed_samples: int = 7  # v in linspace(0, v_max, n): 0 (a turn on the spot) included
    turn_samples: int = 21  # w in linspace(-w_max, w_max, n): odd, so w = 0 is a sample
    forecast_distance: float = 3.0  # metres of each arc traced for its clearance
    forecast_step: float = 0.1  # metres between the traced points
    headway: float = 1.0  # seconds: admissible when the free distance is >= v * headway
    heading_time: float = 0.5  # T_h, seconds: the heading term's look-ahead
    heading_weight: float = 1.0  # k_h
    clearance_weight: float = 2.0  # k_c
    speed_weight: float = 0.5  # k_v
    # C_cap, metres: the clearance term is full from here on; the task's d_th (SPEC 2.1).
    clearance_cap: float = 1.0
    collision_margin: float = 0.05  # metres of clearance that count as a collision ahead
    obstacle_radius: float = 0.4  # the implied discs' radius: SafeNav2D's smallest obstacle

    def __post_init__(self) -> None:
        for name in ("speed_samples", "turn_samples"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 2):
                raise ValueError(f"{name} must be an integer >= 2, got {value}")
        check_positive(
            self, "forecast_distance", "forecast_step", "headway", "heading_time",
            "clearance_cap", "collision_margin", "obstacle_radius",
        )
        for name in ("heading_weight", "clearance_weight", "speed_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def trace_arcs(
    x: float, y: float, heading: float, curvatures: np.ndarray, distances: np.ndarray
) -> np.ndarray:
    """(S, D, 2) points at arc lengths ``distances`` (D,) along the arcs of ``curvatures``
    (S,) from the pose: the chord of length s sinc(k s / 2) at heading + k s / 2 (exact
    for a circle, and a straight line at k = 0)."""
    half_turn = 0.5 * curvatures[:, None] * distances[None, :]  # (S, D)
    chord = distances[None, :] * np.sinc(half_turn / np.pi)  # numpy's sinc is sin(pi x)/(pi x)
    direction = heading + half_turn
    return np.stack((x + chord * np.cos(direction), y + chord * np.sin(direction)), axis=-1)


def arc_clearances(
    points: np.ndarray, centres: np.ndarray, reach: float
) -> np.ndarray:
    """(S, D) surface clearance at every traced point (S, D, 2) to the implied discs
    (M, 2) (``reach`` = disc radius + vehicle radius); inf with no disc."""
    if not len(centres):
        return np.full(points.shape[:2], np.inf)
    offsets = points[:, :, None, :] - centres  # (S, D, M, 2)
    return np.sqrt(np.einsum("sdmk,sdmk->sdm", offsets, offsets)).min(axis=2) - reach


def window_scores(
    speeds: np.ndarray, turn_rates: np.ndarray, clearances: np.ndarray, inside: np.ndarray,
    distances: np.ndarray, goal_bearing: float, v_max: float, config: DynamicWindowConfig,
) -> np.ndarray:
    """(S,) G(v, w) of the module docstring for the moving arcs (``clearances`` (S, D)
    along each, at arc lengths ``distances`` (D,); ``inside`` (S, D) whether the point is
    inside the wall clamp box), -inf for the inadmissible ones."""
    blocked = (clearances <= config.collision_margin) | ~inside  # (S, D)
    free = np.where(blocked.any(axis=1), distances[np.argmax(blocked, axis=1)], np.inf)
    least = clearances.min(axis=1)
    heading = 1.0 - np.abs(wrap_heading(goal_bearing - turn_rates * config.heading_time)) / math.pi
    score = (config.heading_weight * heading
             + config.clearance_weight * np.minimum(least, config.clearance_cap)
             / config.clearance_cap
             + config.speed_weight * speeds / v_max)
    return np.where(free >= speeds * config.headway, score, -np.inf)


class DynamicWindow(Planner):
    """``dwa``: the best-scoring admissible (v, w) of the window (module docstring)."""

    Config = DynamicWindowConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.spaces.Box,
        task: TaskSpec,
        config: DynamicWindowConfig,
        rng: np.random.Generator,
    ) -> None:
        self.config = config
        self.params = params = world_params(task)
        speeds = np.linspace(0.0, params.v_max, config.speed_samples)
        turns = np.linspace(-params.w_max, params.w_max, config.turn_samples)
        grid_speeds, grid_turns = np.meshgrid(speeds[1:], turns, indexing="ij")
        self._speeds, self._turns = grid_speeds.ravel(), grid_turns.ravel()  # (S,) moving
        self._curvatures = self._turns / self._speeds  # (S,)
        count = max(1, math.ceil(config.forecast_distance / config.forecast_step))
        self._distances = np.linspace(config.forecast_distance / count,
                                      config.forecast_distance, count)  # (D,)
        self._spot_turns = turns  # the fallback: v = 0

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        params, config = self.params, self.config
        seen = decode(obs, params)
        centres = implied_obstacles(seen, config.obstacle_radius)
        points = trace_arcs(seen.x, seen.y, seen.heading, self._curvatures, self._distances)
        clearances = arc_clearances(
            points, centres, config.obstacle_radius + params.vehicle_radius
        )
        low, high = params.centre_bounds
        inside = ((points >= low) & (points <= high)).all(axis=-1)  # (S, D)
        scores = window_scores(
            self._speeds, self._turns, clearances, inside, self._distances,
            seen.goal_bearing, params.v_max, config,
        )
        if np.isfinite(scores).any():
            best = int(np.argmax(scores))
            return action_for(float(self._speeds[best]), float(self._turns[best]), params)
        # Nothing safe moves: turn on the spot, away from the nearest obstacle ray (to the
        # left when it is dead ahead), until an arc opens.
        nearest = int(np.argmin(np.where(seen.obstacle_hits, seen.ranges, np.inf)))
        side = wrap_heading(seen.ray_angles[nearest] - seen.heading)
        return action_for(0.0, -params.w_max if side > 0.0 else params.w_max, params)
