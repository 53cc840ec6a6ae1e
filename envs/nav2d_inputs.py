"""What SafeNav2D takes from its caller, checked at the edge: reset options and actions.

Shared by every env of the family (``SafeNav2DEnv``, ``SafeNav2DVectorEnv``,
``BulletSafeNavEnv``), so that all of them accept and refuse exactly the same
inputs with the same one-line messages: a bad reset option or start pose is
an ``EnvConfigError``, a bad action an ``InvalidActionError``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from envs.errors import EnvConfigError, InvalidActionError
from envs.geometry import disc_offsets, surface_clearances
from envs.layout import Layout, sample_layout
from envs.nav2d_dynamics import wrap_heading
from envs.nav2d_params import SafeNav2DParams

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
        raise EnvConfigError(
            f"unknown reset option(s) {', '.join(unknown)}; valid: {', '.join(RESET_OPTIONS)}"
        )
    layout = options.get("layout")
    if layout is None:
        layout = sample_layout(rng, params.layout_params)
    elif not isinstance(layout, Layout):
        raise EnvConfigError(
            f"reset option layout must be an envs.layout.Layout, got {type(layout)}"
        )
    elif layout.world_size != params.world_size or layout.num_obstacles != params.num_obstacles:
        raise EnvConfigError(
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
            raise EnvConfigError(
                f"reset option pose must be three finite numbers (x, y, heading), got {pose!r}"
            )
        x, y, heading = values.tolist()
    _check_start_pose(x, y, layout, params)
    return layout, x, y, wrap_heading(heading)


def _check_start_pose(x: float, y: float, layout: Layout, params: SafeNav2DParams) -> None:
    low, high = params.centre_bounds
    if not (low <= x <= high and low <= y <= high):
        raise EnvConfigError(
            f"start position ({x}, {y}) lies outside the reachable box [{low}, {high}]^2; "
            f"place the vehicle centre at least vehicle_radius from every wall"
        )
    _, squared = disc_offsets(np.array((x, y)), layout.obstacle_centers)
    clearances = surface_clearances(squared, layout.obstacle_radii + params.vehicle_radius)
    if len(clearances) and clearances.min() <= 0.0:
        index = int(clearances.argmin())
        raise EnvConfigError(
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


def action_columns(actions: Any, num_worlds: int) -> tuple[np.ndarray, np.ndarray]:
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

