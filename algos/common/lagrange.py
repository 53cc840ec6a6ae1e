"""A Lagrange multiplier for a cost constraint E[cost] <= limit (SPEC 4.3).

The Lagrangian of a constrained MDP, max_pi min_{lam >= 0} J_r(pi) - lam * (J_c(pi) - d),
is handled by the policy on one side and by this multiplier on the other:
projected gradient ascent of lam on the constraint violation,

    lam <- clip(lam + lr * (J_c - d), lower, upper)                     (4.3a)

(d/d lam of -lam * (J_c - d) is -(J_c - d): descending the multiplier's loss
raises lam while the cost is above the limit and lowers it while below).
SPEC 4.3's settings: lr = 0.01, lam clipped to [0, 1.5], d = 0.30 per step.

What J_c is, the "average cost", is the caller's choice and must be in the
same unit as the limit: the SAC family passes a per-step cost (the cost rate
of each finished episode, or the mean cost of a mini-batch); an on-policy
method may pass the mean episode cost against ``TaskSpec.episode_cost_limit``.
Plain state (floats), so it needs no torch.
"""

from __future__ import annotations

import math
from typing import Any


def lagrange_update(
    lam: float, average_cost: float, cost_limit: float, *, lr: float, lower: float, upper: float
) -> float:
    """(4.3a) one projected gradient-ascent step of the multiplier."""
    return min(max(lam + lr * (average_cost - cost_limit), lower), upper)


class LagrangeMultiplier:
    """lam >= 0, raised while the average cost exceeds ``cost_limit`` and lowered while below it."""

    def __init__(
        self,
        *,
        cost_limit: float,
        initial_value: float = 0.0,
        lr: float = 0.01,
        lower: float = 0.0,
        upper: float = math.inf,
    ) -> None:
        if not lr > 0:
            raise ValueError(f"the multiplier's learning rate must be positive, got {lr}")
        if not 0.0 <= lower <= upper:
            raise ValueError(f"need 0 <= lower <= upper for the multiplier, got [{lower}, {upper}]")
        if not lower <= initial_value <= upper:
            raise ValueError(
                f"the multiplier's initial value {initial_value} is outside [{lower}, {upper}]"
            )
        self.cost_limit = float(cost_limit)
        self.lr = float(lr)
        self.lower = float(lower)
        self.upper = float(upper)
        self.value = float(initial_value)  # lam
        self.updates = 0

    def update(self, average_cost: float) -> float:
        """One step of (4.3a) on ``average_cost`` (in the limit's unit); returns the new lam."""
        if not math.isfinite(average_cost):
            raise ValueError(f"the average cost must be finite, got {average_cost}")
        self.value = lagrange_update(
            self.value,
            float(average_cost),
            self.cost_limit,
            lr=self.lr,
            lower=self.lower,
            upper=self.upper,
        )
        self.updates += 1
        return self.value

    def state_dict(self) -> dict[str, Any]:
        return {"value": self.value, "updates": self.updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.value = float(state["value"])
        self.updates = int(state["updates"])


def check_multiplier_settings(config: Any) -> None:
    """The multiplier fields of a config (``multiplier_lr``, ``multiplier_init``,
    ``multiplier_max``): a positive learning rate and 0 <= init <= max."""
    if not config.multiplier_lr > 0:
        raise ValueError(f"multiplier_lr must be positive, got {config.multiplier_lr}")
    if not 0.0 <= config.multiplier_init <= config.multiplier_max:
        raise ValueError(
            f"need 0 <= multiplier_init <= multiplier_max, got {config.multiplier_init} "
            f"and {config.multiplier_max}"
        )


def multiplier_from_settings(config: Any, cost_limit: float) -> LagrangeMultiplier:
    """A member's multiplier in [0, multiplier_max], from its config's multiplier fields."""
    return LagrangeMultiplier(
        cost_limit=cost_limit,
        initial_value=config.multiplier_init,
        lr=config.multiplier_lr,
        lower=0.0,
        upper=config.multiplier_max,
    )
