"""The suite's own env checks, beyond Gymnasium's ``check_env`` (DESIGN, Interfaces).

``check_cost_contract`` runs an env with random actions and asserts the cost
contract every algorithm relies on: ``info["cost"]`` is on every step (never
read as a silent 0), a Python float, finite and >= 0; the SafeNav2D info keys
are present with their types; the reset info carries no cost.
"""

from __future__ import annotations

import math

import gymnasium as gym

# Keys every SafeNav2D-family step info must carry, with their Python types (SPEC 2.1).
STEP_INFO_TYPES: dict[str, type] = {
    "cost": float,
    "collision": bool,
    "goal_reached": bool,
    "d_safe": float,
    "goal_distance": float,
}


def check_cost_contract(
    env: gym.Env,
    *,
    seed: int,
    steps: int,
    info_types: dict[str, type] | None = None,
) -> None:
    """Step ``env`` ``steps`` times with seeded random actions; AssertionError on a breach.

    ``info_types`` defaults to ``STEP_INFO_TYPES``; an env without SafeNav2D's
    keys passes ``{"cost": float}``. Episodes that end are reset and continued.
    """
    info_types = STEP_INFO_TYPES if info_types is None else info_types
    _, info = env.reset(seed=seed)
    _check_reset_info(info, "reset(seed=...)")
    env.action_space.seed(seed)
    for step in range(steps):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        where = f"step {step}"
        for key, expected in info_types.items():
            assert key in info, f"{where}: info has no {key!r} (keys: {sorted(info)})"
            value = info[key]
            # bool is a subclass of int, never of float; numpy scalars are refused on purpose.
            assert type(value) is expected, (
                f"{where}: info[{key!r}] is {type(value).__name__} {value!r}, expected a Python "
                f"{expected.__name__}"
            )
        cost = info["cost"]
        assert math.isfinite(cost), f"{where}: info['cost'] is {cost}, expected a finite value"
        assert cost >= 0.0, f"{where}: info['cost'] is {cost}, expected >= 0"
        if terminated or truncated:
            _, info = env.reset()
            _check_reset_info(info, f"reset() after {where}")


def _check_reset_info(info: dict, where: str) -> None:
    assert isinstance(info, dict), f"{where}: info is {type(info).__name__}, expected a dict"
    assert "cost" not in info, (
        f"{where}: reset info carries a cost ({info['cost']!r}); a reset has none"
    )
