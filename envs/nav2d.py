"""SafeNav2D and SafeNav2D-Hard, the reference task in pure NumPy (SPEC 2.1, 2.2).

A disc vehicle (unicycle kinematics) drives to a goal among disc obstacles in a
W x W workspace. Each step returns a reward and, separately, a safety cost in
``info["cost"]`` (SPEC 1: cost is never folded into the reward).

The task lives in five modules, each with one job: ``envs.nav2d_params``
(every constant, checked; the spaces), ``envs.nav2d_dynamics`` (the step
maths, for one world or N, and the step order), ``envs.nav2d_inputs`` (reset
options and actions, checked), ``envs.nav2d_vector`` (N worlds in one env)
and ``envs.nav2d_render`` (the top view). This module holds the single env,
and exports the names the other modules own that callers have always
imported from here.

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
box, else EnvConfigError; stepping on after the episode ended is allowed
(truncated stays true). Lidar rays come from ``envs.geometry.ray_directions``
(row 1 is cos(angle - pi/2), equal to sin(angle) to within an ulp).

Episodes never end on a collision. ``info`` of every step holds ``cost``
(float >= 0), ``collision`` (bool), ``goal_reached`` (bool), ``d_safe``
(float, metres; inf with no obstacles) and ``goal_distance`` (float, metres).
The reset ``info`` holds only ``layout`` (an ``envs.layout.Layout``).

``render_mode="rgb_array"``: ``render()`` is a 256 x 256 top view
(``envs.nav2d_render``) of the world, the safety margin around each obstacle
(where the vehicle's centre pays cost), the goal, the episode's trail since
the reset (orange where a step paid cost), its collisions (red crosses) and the
vehicle; ``render_lidar=True`` adds the last lidar reading's rays. Without a
render mode nothing of the episode is kept.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from envs.errors import EnvConfigError
from envs.horizon import SelfTruncatingSpec
from envs.layout import Layout
from envs.nav2d_dynamics import (
    MIN_GOAL_DISTANCE,
    TWO_PI,
    StepOutcome,
    VehicleState,
    WorldConstants,
    Worlds,
    integrate_unicycle,
    observe,
    reset_vehicle,
    resolve_collisions,
    safety_cost,
    step_reward,
    step_vehicle,
    world_constants,
    wrap_heading,
    wrap_heading_step,
)
from envs.nav2d_inputs import RESET_OPTIONS, action_columns, action_pair, reset_layout
from envs.nav2d_params import SafeNav2DParams, action_space, build_params, observation_space
from envs.nav2d_render import EpisodeView, render_rgb
from envs.nav2d_vector import SafeNav2DVectorEnv

# Names owned by the modules above, exported here as before the split; the
# envs of this module use some of them.
__all__ = [
    "MIN_GOAL_DISTANCE",
    "RESET_OPTIONS",
    "TWO_PI",
    "SafeNav2DEnv",
    "SafeNav2DParams",
    "SafeNav2DVectorEnv",
    "StepOutcome",
    "VehicleState",
    "WorldConstants",
    "Worlds",
    "action_columns",
    "action_pair",
    "action_space",
    "build_params",
    "integrate_unicycle",
    "observation_space",
    "observe",
    "render_rgb",
    "reset_layout",
    "reset_vehicle",
    "resolve_collisions",
    "safety_cost",
    "step_reward",
    "step_vehicle",
    "world_constants",
    "wrap_heading",
    "wrap_heading_step",
]


class SafeNav2DEnv(SelfTruncatingSpec, gym.Env):
    """SafeNav2D (SPEC 2.1) as a ``gymnasium.Env``; SafeNav2D-Hard with its params (SPEC 2.2).

    Build with ``SafeNav2DEnv(params=..., render_mode=None | "rgb_array",
    render_lidar=False, **overrides)``; ``overrides`` are ``SafeNav2DParams``
    field names (an unknown name is an EnvConfigError). The env truncates itself after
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
        render_lidar: bool = False,
        **overrides: Any,
    ) -> None:
        self.params = build_params(params, **overrides)
        if render_mode not in (None, "rgb_array"):
            raise EnvConfigError(
                f"render_mode must be None or 'rgb_array', got {render_mode!r}"
            )
        self.render_mode = render_mode
        # The episode so far, for render(); kept only when there is a render mode.
        self._view = (
            EpisodeView(self.params, lidar=bool(render_lidar)) if render_mode else None
        )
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
        if self._view is not None:
            self._view.start(layout, self._vehicle.x, self._vehicle.y, observation)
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
        if self._view is not None:
            self._view.step(self._vehicle.x, self._vehicle.y, outcome.cost, outcome.collision,
                            outcome.observation)
        return outcome.observation, outcome.reward, outcome.terminated, outcome.truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        vehicle = self._require_reset()
        return self._view.frame(vehicle.x, vehicle.y, vehicle.heading)

    def _require_reset(self) -> VehicleState:
        if self._vehicle is None:
            raise gym.error.ResetNeeded("call reset() first")
        return self._vehicle

