"""The constants of SafeNav2D and SafeNav2D-Hard (SPEC 2.1, 2.2) and the spaces they imply.

``SafeNav2DParams`` is every number of the task, checked when it is built so
that an env never starts from an impossible setting; the NumPy env, its
vector form and the PyBullet twins all take it (and its field names as
keyword arguments).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any

import numpy as np
from gymnasium import spaces

from envs.errors import EnvConfigError
from envs.geometry import ray_offsets
from envs.layout import LayoutParams
from envs.params import params_from_kwargs

_LAYOUT_DEFAULTS = LayoutParams()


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
                raise EnvConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("lidar_rays", "max_episode_steps", "push_back_passes"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise EnvConfigError(f"{name} must be an integer >= 1, got {value!r}")
        if not self.push_back_clearance > 0:
            raise EnvConfigError(
                f"push_back_clearance must be > 0, got {self.push_back_clearance}"
            )
        if not self.w_max * self.dt < math.pi:
            # The heading is wrapped by one period per step, exactly
            # (envs.nav2d_dynamics.wrap_heading_step).
            raise EnvConfigError(f"w_max * dt must be < pi, got {self.w_max * self.dt}")
        low, high = self.vehicle_radius, self.world_size - self.vehicle_radius
        if not low <= self.start_low <= self.start_high <= high:
            raise EnvConfigError(
                f"start region [{self.start_low}, {self.start_high}]^2 must lie inside the "
                f"reachable box [{low}, {high}]^2 (vehicle centre clamp)"
            )
        if self.num_obstacles and not (
            self.obstacle_keepout > self.obstacle_radius_high + self.vehicle_radius
        ):
            raise EnvConfigError(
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
    """``params`` (default SafeNav2D's) with ``overrides``; an unknown name is an EnvConfigError."""
    base = asdict(params) if params is not None else {}
    return params_from_kwargs(SafeNav2DParams, {**base, **overrides})


def observation_space(params: SafeNav2DParams) -> spaces.Box:
    """Box of the 7 + R observation: position and lidar in [0, 1], the rest in [-1, 1]."""
    low = np.concatenate([[0.0, 0.0], -np.ones(5), np.zeros(params.lidar_rays)])
    high = np.ones(params.observation_size)
    return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


def action_space() -> spaces.Box:
    """(speed, turn) in [-1, 1]^2; larger values are clipped, not refused."""
    return spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

