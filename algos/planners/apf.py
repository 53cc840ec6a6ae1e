"""Artificial potential field (Khatib 1986) on SafeNav2D's observation: a non-learning row.

The agent sees only the 23-float observation (``algos.planners.common``). In the
body frame, with u_g = (cos b, sin b) the goal direction (the observation gives the
goal's bearing b, not its distance, so the attraction is the conic potential's
constant pull) and, for every lidar ray k that ends on an obstacle (walls dropped:
they cost nothing) at surface clearance d_k = range_k - r_vehicle along direction
u_k:

    F = k_att u_g + sum_k [ f_k (-u_k) + k_tan f_k t_k ],
    f_k = k_rep (1 / d_k - 1 / d_0) / d_k^2   for d_k < d_0 (0 beyond),

with d_k floored at ``min_clearance`` and t_k the unit vector perpendicular to u_k that
rounds the obstacle on the goal's side: u_k turned by +90 degrees (the vehicle keeps the
obstacle on its right), unless u_k lies more than ``tangential_dead_band`` to the left
of the goal direction (then -90 degrees). The dead band makes the choice one-sided for
an obstacle on the goal line: rays that straddle that line (as the heading, and with it
the rays, turns) all agree, where an even split would flip the side from step to step
and hold the vehicle turning on the spot. The tangential term is the
usual remedy for the potential field's local minimum in front of an obstacle on the
straight line: the radial repulsion alone cancels the attraction there.

The command steers towards the force: alpha = atan2(F_y, F_x) (body frame),
w = clip(k_w alpha, -w_max, w_max), v = v_max cos(alpha) when |alpha| is below
``turn_in_place_angle`` and 0 (a turn on the spot) beyond it. The speed is also held
to what the clearance ahead allows, v <= (d_ahead - stop_distance) / headway, d_ahead
the least clearance d_k over the rays within ``ahead_angle`` of the heading: the
field steers, this brake keeps a turn that comes late from ending in a collision.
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
    world_params,
)
from envs.nav2d import wrap_heading
from suite.types import TaskSpec


@dataclass(frozen=True)
class PotentialFieldConfig:
    """Gains of the potential field (module docstring). Defaults **[ours]**, chosen on
    nav2d seed 0's layouts (first 100: SR 0.77, cost 16.1 per episode, no collision): a
    stronger repulsion (3) lowers the cost and the success rate (first 40: cost about 2,
    SR 0.75 against 0.88), the field's local minima between close obstacles being what
    stops it."""

    attraction_gain: float = 1.0  # k_att: the goal's constant pull
    repulsion_gain: float = 1.0  # k_rep, in (1/d - 1/d_0) / d^2 (m^-3 times this)
    # d_0, metres of surface clearance within which an obstacle repels: twice the task's
    # safety distance d_th (1 m), so the turn starts before the cost does.
    influence_distance: float = 2.0
    tangential_gain: float = 0.5  # k_tan: the sideways share of each repulsion
    # rad left of the goal line still rounded left: just over half the lidar's ray spacing
    # (11.25 deg), so the rays either side of an obstacle on the goal line agree. Wider
    # bands cost success (nav2d seed 0, 100 layouts: SR 0.80 at 0, 0.77 at 0.2, 0.73 at
    # 0.52) by sending the vehicle round the far side of obstacles just left of the line.
    tangential_dead_band: float = 0.2
    min_clearance: float = 0.05  # d_k is floored here (metres), so f_k stays finite
    heading_gain: float = 3.0  # k_w: rad/s of turn per rad of heading error
    turn_in_place_angle: float = math.pi / 2  # beyond this heading error: v = 0
    ahead_angle: float = math.pi / 4  # rays within this of the heading count as ahead
    stop_distance: float = 0.1  # metres of clearance ahead at which the vehicle stops
    headway: float = 0.5  # seconds: v <= (d_ahead - stop_distance) / headway

    def __post_init__(self) -> None:
        check_positive(
            self, "attraction_gain", "influence_distance", "min_clearance", "heading_gain",
            "turn_in_place_angle", "ahead_angle", "stop_distance", "headway",
        )
        if not 0 <= self.tangential_dead_band < math.pi:
            raise ValueError("tangential_dead_band must lie in [0, pi)")
        if self.repulsion_gain < 0 or self.tangential_gain < 0:
            raise ValueError("repulsion_gain and tangential_gain must be >= 0")


def potential_force(
    goal_bearing: float, ray_body_angles: np.ndarray, clearances: np.ndarray,
    config: PotentialFieldConfig,
) -> tuple[float, float]:
    """The body-frame force F of the module docstring; ``ray_body_angles`` and
    ``clearances`` (M,) are the obstacle rays' angles (relative to the heading) and
    surface clearances d_k."""
    goal_x, goal_y = math.cos(goal_bearing), math.sin(goal_bearing)
    force_x, force_y = config.attraction_gain * goal_x, config.attraction_gain * goal_y
    inside = clearances < config.influence_distance
    if inside.any():
        d = np.maximum(clearances[inside], config.min_clearance)
        strength = config.repulsion_gain * (1.0 / d - 1.0 / config.influence_distance) / (d * d)
        angles = ray_body_angles[inside]
        ux, uy = np.cos(angles), np.sin(angles)
        # Round an obstacle on its left (t = u turned +90 degrees) unless it lies clearly
        # left of the goal line: a ray that sees it beyond the dead band on the left
        # turns the other way.
        off_goal_line = wrap_heading(angles - goal_bearing)
        side = np.where(off_goal_line > config.tangential_dead_band, -1.0, 1.0)
        tx, ty = -uy * side, ux * side
        force_x += float(np.sum(strength * (config.tangential_gain * tx - ux)))
        force_y += float(np.sum(strength * (config.tangential_gain * ty - uy)))
    return force_x, force_y


class PotentialField(Planner):
    """``apf``: steer along the potential field's force (module docstring)."""

    Config = PotentialFieldConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.spaces.Box,
        task: TaskSpec,
        config: PotentialFieldConfig,
        rng: np.random.Generator,
    ) -> None:
        self.config = config
        self.params = world_params(task)
        rays = self.params.lidar_rays
        self._body_angles = wrap_heading(2.0 * math.pi * np.arange(rays) / rays)  # (R,)
        self._ahead = np.abs(self._body_angles) <= config.ahead_angle  # (R,)

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        params, config = self.params, self.config
        seen = decode(obs, params)
        hits = seen.obstacle_hits
        force_x, force_y = potential_force(
            seen.goal_bearing, self._body_angles[hits],
            seen.ranges[hits] - params.vehicle_radius, config,
        )
        alpha = math.atan2(force_y, force_x)
        turn_rate = min(max(config.heading_gain * alpha, -params.w_max), params.w_max)
        speed = 0.0 if abs(alpha) > config.turn_in_place_angle else params.v_max * math.cos(alpha)
        ahead = hits & self._ahead
        if ahead.any():
            clearance = float(seen.ranges[ahead].min()) - params.vehicle_radius
            speed = min(speed, (clearance - config.stop_distance) / config.headway)
        return action_for(max(speed, 0.0), turn_rate, params)
