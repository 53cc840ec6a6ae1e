"""SafeNav2D's vector env: N worlds advanced by one batched call of the step maths.

The conventions (seeding, autoreset, info masks) are Gymnasium 0.29's, so that
it can stand in for ``gymnasium.vector.SyncVectorEnv`` over N ``SafeNav2DEnv``;
the class docstring lists them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import VectorEnv

from envs.errors import EnvConfigError
from envs.layout import Layout
from envs.nav2d_dynamics import VehicleState, WorldConstants, reset_vehicle, step_vehicle
from envs.nav2d_inputs import action_columns, reset_layout
from envs.nav2d_params import SafeNav2DParams, action_space, build_params, observation_space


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
            raise EnvConfigError(f"num_envs must be an integer >= 1, got {num_envs!r}")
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
                raise EnvConfigError(f"got {len(seeds)} seeds for {self.num_envs} worlds")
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
        self._actions = action_columns(actions, self.num_envs)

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
