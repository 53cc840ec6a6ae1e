"""BulletSafeNav: SafeNav2D and SafeNav2D-Hard built in PyBullet (SPEC 2.3).

The same task as ``envs.nav2d`` (SPEC 2.1, 2.2: parameters, layouts, reward,
cost, observation, info keys, episode rules), with the world in a physics
engine (``envs.bullet_world``: walls, a pool of cylinder obstacles, the
vehicle). The same seed gives the same layout as SafeNav2D: both draw it with
``envs.layout.sample_layout`` from ``self.np_random``, through the reference's
own reset-option handling.

Two modes (``mode=``):

- ``"kinematic"`` (default): the vehicle pose comes from SafeNav2D's own
  step maths (``integrate_unicycle``, the wall clamp, ``resolve_collisions``
  for the push-back, ``safety_cost``, ``step_reward``, in the reference's
  order, see ``envs.nav2d_dynamics``); only the lidar (``rayTestBatch``) and
  the clearance d_safe (``getClosestPoints``) come from Bullet. The collision
  flag is Bullet's d_safe <= 0, and the push-back (exact disc geometry) runs
  when it is set. Differences from SafeNav2D are therefore Bullet's (sizes
  measured in SPEC 2.3): lidar readings within 1e-3 of exact geometry, except
  rays that graze an obstacle within about 2 mm, which can report a false
  hit; d_safe within a few 1e-6 m, so the collision flag agrees except that
  close to contact. Poses, rewards and every other observation entry are
  SafeNav2D's bit for bit (tested).
- ``"dynamic"``: the vehicle is a differential-drive body
  (``BulletPhysicsParams``) moved by two wheel velocity motors. The action
  maps to (v, w) as in SafeNav2D, then to wheel speeds (v -+ w track / 2) /
  wheel radius; one step runs 24 physics sub-steps of 1/240 s. Walls and
  obstacles are physical: nothing is clamped or pushed back, a collision is a
  contact that stops the body. **[ours]** Definitions in this mode:

  - d_safe is ``getClosestPoints`` between the chassis and each obstacle at
    the end of the control step (as SafeNav2D judges the end of its move).
    The chassis rests tipped onto a caster by 0.3 degrees, which widens its
    footprint by under 1 mm at its top and bottom edges;
  - a collision is d_safe <= ``contact_tolerance`` (1 mm): the chassis
    touches or penetrates an obstacle. Bullet keeps a contact within about
    1e-4 m of the surface, on either side, so a test at exactly 0 would
    flicker. The cost of a collision step is 1, as in SPEC 2.1, and
    ``info["d_safe"]`` is the measured clearance (so it may be up to 1 mm
    above 0 on a collision step);
  - observation 2:4 is the measured base velocity (vx, vy) / v_max, clipped
    to [-1, 1]; 4 is the measured yaw / pi; positions are the base's, clipped
    to [0, 1] after dividing by W (walls keep the centre a radius inside);
  - reward, goal capture and truncation as SafeNav2D, from the measured pose.

Observation, action and info are SafeNav2D's (23 float32 values; ``info``
holds cost, collision, goal_reached, d_safe and goal_distance on every step,
and only ``layout`` at reset). Each env owns one headless Bullet client;
``close()`` disconnects it and may be called more than once.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from envs.bullet_world import BulletPhysicsParams, BulletWorld
from envs.episode_replay import EpisodeReplay, ReplayablePickle
from envs.errors import EnvConfigError
from envs.geometry import ray_directions
from envs.horizon import SelfTruncatingSpec
from envs.layout import Layout

# SafeNav2D's step maths, parameters and input checks, from the modules that own
# them, so that both envs move alike and accept and refuse exactly the same inputs
# with the same messages.
from envs.nav2d import render_rgb
from envs.nav2d_dynamics import (
    MIN_GOAL_DISTANCE,  # the bearing is (0, 0) on the goal, as in SafeNav2D
    VehicleState,
    integrate_unicycle,
    resolve_collisions,
    safety_cost,
    step_reward,
    wrap_heading,
)
from envs.nav2d_inputs import action_pair, reset_layout
from envs.nav2d_params import SafeNav2DParams, action_space, build_params, observation_space
from envs.params import params_from_kwargs

MODES = ("kinematic", "dynamic")


class BulletSafeNavEnv(ReplayablePickle, SelfTruncatingSpec, gym.Env):
    """SafeNav2D in PyBullet (SPEC 2.3) as a ``gymnasium.Env``; see the module docstring.

    Build with ``BulletSafeNavEnv(mode="kinematic" | "dynamic", params=...,
    physics=..., render_mode=None | "rgb_array", **overrides)``: ``overrides``
    are ``SafeNav2DParams`` field names (as for ``SafeNav2DEnv``, so the 15 m
    and 20 m twins take the kwargs of SafeNav2D-v0 and SafeNav2DHard-v0) and
    ``physics`` a ``BulletPhysicsParams`` or a dict of its fields. The env
    truncates itself after ``max_episode_steps``. ``reset`` takes the options
    of ``SafeNav2DEnv`` (``layout``, ``pose``).

    It pickles mid-episode (``envs.episode_replay``: rebuilt and its episode
    replayed), so seed batches of it checkpoint. For that an episode must not
    depend on the ones before it: every reset of the dynamic world restores
    the engine state saved when it was built (contact points and their warm
    start included, which would otherwise carry over); the kinematic world
    holds no state but the poses a reset sets.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        mode: str = "kinematic",
        params: SafeNav2DParams | None = None,
        physics: BulletPhysicsParams | dict[str, Any] | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        if mode not in MODES:
            raise EnvConfigError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise EnvConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.params = build_params(params, **overrides)
        if isinstance(physics, BulletPhysicsParams):
            physics = asdict(physics)
        self.physics = params_from_kwargs(BulletPhysicsParams, physics or {})
        self.mode = mode
        self.render_mode = render_mode
        self._arguments = {"mode": mode, "params": self.params, "physics": asdict(self.physics),
                           "render_mode": render_mode}
        self._replay = EpisodeReplay()
        self.observation_space = observation_space(self.params)
        self.action_space = action_space()
        self._layout: Layout | None = None
        self._vehicle: VehicleState | None = None
        self._centers: np.ndarray | None = None  # (1, K, 2) the layout's discs, for the push-back
        self._inflated_radii: np.ndarray | None = None  # (1, K) radius + vehicle radius
        self._world: BulletWorld | None = None  # built last: nothing above can leave it open
        self._world = BulletWorld(
            world_size=self.params.world_size,
            num_obstacles=self.params.num_obstacles,
            vehicle_radius=self.params.vehicle_radius,
            lidar_range=self.params.lidar_range,
            dt=self.params.dt,
            physics=self.physics,
            dynamic=mode == "dynamic",
        )

    # ------------------------------------------------------------------ state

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

    @property
    def bullet_world(self) -> BulletWorld:
        """The Bullet side (client id, bodies, queries); for tests and tools."""
        if self._world is None or not self._world.connected:
            raise gym.error.Error("the env is closed")
        return self._world

    # ------------------------------------------------------------------ gymnasium API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        world = self.bullet_world
        self._replay.begin(seed, None if seed is not None else self.replay_generators(), options)
        if self.mode == "dynamic":  # nothing of the last episode carries over
            world.restore_fresh_state()
        layout, x, y, heading = reset_layout(self.np_random, options, self.params)
        self._layout = layout
        self._centers = layout.obstacle_centers[None]
        self._inflated_radii = (layout.obstacle_radii + self.params.vehicle_radius)[None]
        world.place_obstacles(layout.obstacle_centers, layout.obstacle_radii)
        world.place_vehicle(x, y, heading)
        goal_dx, goal_dy = float(layout.goal[0]) - x, float(layout.goal[1]) - y
        goal_distance = math.sqrt(goal_dx * goal_dx + goal_dy * goal_dy)
        # At rest (speed 0), as SafeNav2D after a reset.
        observation, cos_heading, sin_heading = self._observe(
            x, y, heading, 0.0, None, goal_dx, goal_dy, goal_distance
        )
        self._vehicle = VehicleState(x, y, heading, cos_heading, sin_heading, 0.0, goal_distance, 0)
        return observation, {"layout": layout}

    def step(self, action: Any):
        if self._vehicle is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        self.bullet_world  # noqa: B018  # a closed env says so, not a Bullet error
        action_0, action_1 = action_pair(action)
        self._replay.record(action)
        # SPEC 2.1 mapping, as SafeNav2D's step_vehicle.
        action_0, action_1 = min(max(action_0, -1.0), 1.0), min(max(action_1, -1.0), 1.0)
        speed_fraction = (action_0 + 1.0) * 0.5
        if self.mode == "kinematic":
            x, y, heading, d_safe, collision = self._move_kinematic(speed_fraction, action_1)
            velocity = None  # SafeNav2D's: the commanded speed along the new heading
        else:
            x, y, heading, d_safe, collision, velocity = self._move_dynamic(
                speed_fraction, action_1
            )
        params, vehicle = self.params, self._vehicle
        # A collision step costs 1 (SPEC 2.1); only the dynamic mode's contact
        # tolerance can flag one at a clearance just above 0.
        cost = 1.0 if collision else safety_cost(d_safe, params.d_th)
        goal_dx, goal_dy = float(self._layout.goal[0]) - x, float(self._layout.goal[1]) - y
        goal_distance = math.sqrt(goal_dx * goal_dx + goal_dy * goal_dy)
        goal_reached = goal_distance <= params.goal_radius
        reward = step_reward(
            goal_reached, vehicle.goal_distance, goal_distance, action_0, action_1, params
        )
        steps = vehicle.steps + 1
        truncated = steps >= params.max_episode_steps
        observation, cos_heading, sin_heading = self._observe(
            x, y, heading, speed_fraction, velocity, goal_dx, goal_dy, goal_distance
        )
        self._vehicle = VehicleState(
            x, y, heading, cos_heading, sin_heading, speed_fraction, goal_distance, steps
        )
        info = {
            "cost": cost,
            "collision": collision,
            "goal_reached": goal_reached,
            "d_safe": d_safe,
            "goal_distance": goal_distance,
        }
        return observation, reward, goal_reached, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        vehicle = self._require_reset()
        return render_rgb(self._layout, vehicle.x, vehicle.y, vehicle.heading, self.params)

    def close(self) -> None:
        """Disconnect the Bullet client; safe to call more than once."""
        if self._world is not None:
            self._world.close()

    def __del__(self) -> None:
        # An env dropped without close() must not keep its client (each holds its
        # own world, and a process has a bounded number of them).
        # No contextlib here: at interpreter shutdown module globals may already be None.
        try:
            self.close()
        except Exception:  # noqa: BLE001, S110  # nothing left to report to
            pass

    # ------------------------------------------------------------------ the two motions

    def _move_kinematic(
        self, speed_fraction: float, action_1: float
    ) -> tuple[float, float, float, float, bool]:
        """SafeNav2D's move, with d_safe from Bullet (steps 2-5 of ``envs.nav2d_dynamics``).

        Returns x, y, heading, d_safe (before the push-back) and the collision flag.
        """
        params, vehicle, world = self.params, self._vehicle, self._world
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
        x, y = min(max(x, low), high), min(max(y, low), high)
        world.place_vehicle(x, y, heading)
        d_safe = min(world.obstacle_clearances(), default=math.inf)
        collision = d_safe <= 0.0
        if collision:
            # SafeNav2D's push-back, on the exact discs. Within a few 1e-6 m of
            # contact Bullet and the exact geometry may disagree; where Bullet
            # alone sees a collision this leaves the point where it is.
            resolved, _, _ = resolve_collisions(
                np.array([[x, y]]),
                np.array([[vehicle.x, vehicle.y]]),
                self._centers,
                self._inflated_radii,
                params,
            )
            x, y = resolved[0].tolist()
            world.place_vehicle(x, y, heading)  # the lidar casts from the pushed-back pose
        return x, y, heading, d_safe, collision

    def _move_dynamic(
        self, speed_fraction: float, action_1: float
    ) -> tuple[float, float, float, float, bool, tuple[float, float]]:
        """One physics control step (module docstring, dynamic mode).

        Returns x, y, heading, d_safe, the collision flag and the observed
        velocity (vx, vy) / v_max, clipped to [-1, 1].
        """
        params, world = self.params, self._world
        world.drive(speed_fraction * params.v_max, action_1 * params.w_max)
        world.advance()
        x, y, heading, velocity_x, velocity_y = world.vehicle_state()
        heading = wrap_heading(heading)  # atan2 may give +pi; SafeNav2D's headings are in [-pi, pi)
        d_safe = min(world.obstacle_clearances(), default=math.inf)
        velocity = (
            min(max(velocity_x / params.v_max, -1.0), 1.0),
            min(max(velocity_y / params.v_max, -1.0), 1.0),
        )
        collision = d_safe <= self.physics.contact_tolerance
        return x, y, heading, d_safe, collision, velocity

    # ------------------------------------------------------------------ observation

    def _observe(
        self,
        x: float,
        y: float,
        heading: float,
        speed_fraction: float,
        velocity: tuple[float, float] | None,
        goal_dx: float,
        goal_dy: float,
        goal_distance: float,
    ) -> tuple[np.ndarray, float, float]:
        """The 7 + R float32 observation (SPEC 2.1 table), and cos / sin of the heading.

        ``velocity`` None gives SafeNav2D's velocity entries, speed_fraction *
        (cos, sin) of the heading (kinematic mode, and any reset); otherwise
        they are the given measured (vx, vy) / v_max. Every entry but the
        lidar is ``envs.nav2d_dynamics.observe``'s arithmetic in its order.
        """
        params = self.params
        directions = ray_directions(heading, params.ray_offsets)  # (2, R); ray 0 is the heading
        cos_heading, sin_heading = directions[:, 0].tolist()
        if velocity is None:
            velocity = (speed_fraction * cos_heading, speed_fraction * sin_heading)
        position_x, position_y = x / params.world_size, y / params.world_size
        if self.mode == "dynamic":
            position_x, position_y = min(max(position_x, 0.0), 1.0), min(max(position_y, 0.0), 1.0)
        distance = max(goal_distance, MIN_GOAL_DISTANCE)
        observation = np.empty(params.observation_size, dtype=np.float32)
        observation[:7] = (
            position_x,
            position_y,
            velocity[0],
            velocity[1],
            heading / math.pi,
            (goal_dx * cos_heading + goal_dy * sin_heading) / distance,  # cos b
            (goal_dy * cos_heading - goal_dx * sin_heading) / distance,  # sin b
        )
        observation[7:] = self._world.lidar_fractions(x, y, directions)
        return observation, cos_heading, sin_heading

    def _require_reset(self) -> VehicleState:
        if self._vehicle is None:
            raise gym.error.ResetNeeded("call reset() first")
        return self._vehicle
