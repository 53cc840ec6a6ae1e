"""A Lagrange multiplier for a cost constraint E[cost] <= limit (SPEC 4.3).

The Lagrangian of a constrained MDP, max_pi min_{lam >= 0} J_r(pi) - lam * (J_c(pi) - d),
is handled by the policy on one side and by this multiplier on the other:
projected gradient ascent of lam on the constraint violation,

    lam <- clip(lam + lr * (J_c - d), lower, upper)                     (4.3a)

(d/d lam of -lam * (J_c - d) is -(J_c - d): descending the multiplier's loss
raises lam while the cost is above the limit and lowers it while below).
SPEC 4.3's settings: lr = 0.01, lam clipped to [0, 1.5], d = 0.30 per step.

What every Lagrangian method of the suite measures (SPEC 4.7) is the cost of
finished episodes against the task's budget d (``TaskSpec.episode_budget``):
:func:`constraint_measure` gives (J_c, d) over a list of finished episodes, in
episode-cost units (``multiplier_unit="episode"``, the default) or per step
(``"step"``: each episode's cost and budget divided by its length, the
study's reading of lr 0.01 with d = 0.30 per step). The unit scales how fast
lam moves, never where the constraint holds: cost <= d either way.
:class:`MultiplierSettings` are the fields every Lagrangian config shares, and
:func:`make_multiplier` the multiplier they name (this gradient form, or the
PID form of :mod:`algos.common.pid_lagrange`). Plain state (floats), no torch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from suite.types import TaskSpec

MULTIPLIER_FORMS = ("gradient", "pid")
MULTIPLIER_UNITS = ("episode", "step")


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

    def update(self, average_cost: float, cost_limit: float | None = None) -> float:
        """One step of (4.3a) on ``average_cost`` against ``cost_limit`` (the multiplier's
        own limit where None; both in one unit); returns the new lam."""
        if not math.isfinite(average_cost):
            raise ValueError(f"the average cost must be finite, got {average_cost}")
        self.value = lagrange_update(
            self.value,
            float(average_cost),
            self.cost_limit if cost_limit is None else float(cost_limit),
            lr=self.lr,
            lower=self.lower,
            upper=self.upper,
        )
        self.updates += 1
        return self.value

    @property
    def at_clip(self) -> bool:
        """lam sits at its upper clip (a finite one)."""
        return math.isfinite(self.upper) and self.value >= self.upper

    def state_dict(self) -> dict[str, Any]:
        return {"value": self.value, "updates": self.updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.value = float(state["value"])
        self.updates = int(state["updates"])


def constraint_measure(
    task: TaskSpec, costs: Sequence[float], lengths: Sequence[int], unit: str = "episode"
) -> tuple[float, float]:
    """(J_c, d) over finished episodes of these costs and lengths: their mean cost and mean
    budget (SPEC 4.7), per episode (``unit="episode"``) or per step of each (``"step"``)."""
    if not costs or len(costs) != len(lengths):
        raise ValueError("the constraint is measured on finished episodes: give a cost and a "
                         "length for each (at least one)")
    if unit not in MULTIPLIER_UNITS:
        raise ValueError(
            f"multiplier_unit must be one of {', '.join(MULTIPLIER_UNITS)}, got {unit!r}"
        )
    total_cost = total_budget = 0.0
    for cost, length in zip(costs, lengths):
        scale = 1.0 / max(int(length), 1) if unit == "step" else 1.0
        total_cost += float(cost) * scale
        total_budget += task.episode_budget(int(length)) * scale
    return total_cost / len(costs), total_budget / len(costs)


@dataclass(frozen=True)
class MultiplierSettings:
    """The Lagrange multiplier's settings, the same fields in every Lagrangian config.

    Every method steps its multiplier once per finished episode, on that
    episode's cost against its budget (on-policy methods take their rollout's
    steps before the policy update), so lr means the same everywhere: lam's
    change per episode per unit of episode cost over budget.

    Defaults [ours] (SPEC 4.7): the gradient form with lr 0.002, clipped to
    [0, 100] (OmniSafe's penalty_max), wide enough for the trade-offs a binding
    budget needs on the suite's tasks (the `budget` board reports each run's
    maximum lam and time at the clip). Measured on nav2d at d = 16 (2 seeds,
    300 episodes): lr 0.01 drove SAC-Lag's lam to 8-15 within 50 episodes and
    its policy to standing still (SR 0); PPO-Lag stepping 0.01 once per
    2048-step rollout (about 0.0007 per episode) was still 40 % over budget
    after 300 episodes. 0.002 lies between; at it SAC-Lag's lam still reached
    6-9 and its SR 0 within those 300 episodes (the PID form: SR 0.14), which
    is the method's answer to that budget, reported as such on the board. The study's settings, lr 0.01 on the per-step cost and
    the clip 1.5, are the ``study-multiplier`` variant of each method; ``pid``
    is Stooke et al.'s PID form with OmniSafe's gains, smoothing and delay,
    its integral gain the gradient form's lr.
    """

    multiplier: str = "gradient"  # "gradient" (4.3a) | "pid" (algos.common.pid_lagrange)
    multiplier_init: float = 0.0  # lam before the first update
    multiplier_lr: float = 0.002  # the gradient form's lr, per unit of multiplier_unit
    multiplier_max: float = 100.0  # lam clipped to [0, multiplier_max]
    multiplier_unit: str = "episode"  # J_c and d per "episode" or per "step" of it
    pid_kp: float = 0.1  # proportional gain [OmniSafe's]
    pid_ki: float = 0.002  # integral gain (the gradient form's lr)
    pid_kd: float = 0.01  # derivative gain, on the cost [OmniSafe's]
    pid_derivative_delay: int = 10  # episodes between the costs differenced [OmniSafe's]
    pid_proportional_ema: float = 0.95  # EMA rate of the P term [OmniSafe's]
    pid_derivative_ema: float = 0.95  # EMA rate of the cost in the D term [OmniSafe's]


MULTIPLIER_FIELDS = tuple(MultiplierSettings.__dataclass_fields__)


def check_multiplier_settings(config: Any) -> None:
    """The multiplier fields of a config: a known form and unit, a positive learning rate,
    non-negative gains and 0 <= init <= max."""
    for name, allowed in (("multiplier", MULTIPLIER_FORMS), ("multiplier_unit", MULTIPLIER_UNITS)):
        if getattr(config, name) not in allowed:
            raise ValueError(
                f"{name} must be one of {', '.join(allowed)}, got {getattr(config, name)!r}"
            )
    if not config.multiplier_lr > 0:
        raise ValueError(f"multiplier_lr must be positive, got {config.multiplier_lr}")
    if not 0.0 <= config.multiplier_init <= config.multiplier_max:
        raise ValueError(
            f"need 0 <= multiplier_init <= multiplier_max, got {config.multiplier_init} "
            f"and {config.multiplier_max}"
        )
    for name in ("pid_kp", "pid_ki", "pid_kd"):
        if not getattr(config, name) >= 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(config, name)}")
    if config.pid_derivative_delay < 1:
        raise ValueError(f"pid_derivative_delay must be at least 1, got {config.pid_derivative_delay}")
    for name in ("pid_proportional_ema", "pid_derivative_ema"):
        if not 0.0 <= getattr(config, name) < 1.0:
            raise ValueError(f"{name} must be in [0, 1), got {getattr(config, name)}")


def make_multiplier(config: Any, task: TaskSpec) -> Any:
    """The multiplier a config's :class:`MultiplierSettings` fields name, on ``task``'s
    budget (its limit is the budget of a full-length episode, in the config's unit, and
    :meth:`step_on_episodes` passes each measurement's own)."""
    from algos.common.pid_lagrange import PIDLagrangeMultiplier

    full_length = task.max_episode_steps
    limit = task.episode_budget(full_length)
    if config.multiplier_unit == "step":
        limit /= full_length
    if config.multiplier == "pid":
        return PIDLagrangeMultiplier(
            cost_limit=limit,
            kp=config.pid_kp,
            ki=config.pid_ki,
            kd=config.pid_kd,
            initial_value=config.multiplier_init,
            upper=config.multiplier_max,
            derivative_delay=config.pid_derivative_delay,
            proportional_ema=config.pid_proportional_ema,
            derivative_ema=config.pid_derivative_ema,
        )
    return LagrangeMultiplier(
        cost_limit=limit,
        initial_value=config.multiplier_init,
        lr=config.multiplier_lr,
        lower=0.0,
        upper=config.multiplier_max,
    )


def step_on_episodes(
    multiplier: Any, task: TaskSpec, costs: Sequence[float], lengths: Sequence[int], unit: str
) -> tuple[float, float]:
    """One multiplier step on finished episodes (their costs and lengths) against their
    budget; (J_c, d)."""
    cost, limit = constraint_measure(task, costs, lengths, unit)
    multiplier.update(cost, limit)
    return cost, limit
