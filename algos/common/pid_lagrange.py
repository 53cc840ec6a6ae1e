"""The PID Lagrange multiplier (Stooke, Achiam and Abbeel 2020, "Responsive Safety in
Reinforcement Learning by PID Lagrangian Methods", Algorithm 2).

Plain gradient ascent on the multiplier (:mod:`algos.common.lagrange`) is an
integral-only controller: lam follows the accumulated constraint violation,
so it lags, overshoots and oscillates. The PID form adds a proportional term
(react to the violation now) and a derivative term on the cost (react when
the cost rises, before the limit is crossed). At each update k, with J_k the
measured cost and d the limit:

    Delta_k = J_k - d                                                    (PID-1)
    P_k     = ema_p(Delta)_k                                             (PID-2)
    I_k     = max(0, I_{k-1} + Delta_k)                                  (PID-3)
    D_k     = max(0, ema_d(J)_k - ema_d(J)_{k - delay})                  (PID-4)
    lam_k   = clip(Kp * P_k + Ki * I_k + Kd * D_k, 0, upper)             (PID-5)

With no smoothing (``proportional_ema = derivative_ema = 0``) and
``derivative_delay = 1`` this is the paper's Algorithm 2 exactly:
P_k = Delta_k and D_k = (J_k - J_{k-1})_+. The derivative acts on the cost,
not on the error, and only upwards (the ``_+``), as in the paper. The
exponential moving averages ema_x(v)_k = a * ema_x(v)_{k-1} + (1 - a) * v_k
and the longer delay are the smoothing options the paper's experiments
(and OmniSafe's ``PIDLagrangian``) use on noisy per-iteration costs.

[ours] Two initialisation details the paper leaves open: the moving averages
start at the first measurement (not at 0, which biases them), and the first
update has no derivative term (Algorithm 2's J_prev = 0 would read the whole
first cost as a rise). ``initial_value`` is lam before the first update; the
integral starts at initial_value / Ki so that lam continues from it.

With Kp = Kd = 0 the update is lam_k = Ki * max(0, I_{k-1} + Delta_k), which
is gradient ascent with learning rate Ki, projected at 0 (before the cap).

The interface matches :class:`algos.common.lagrange.LagrangeMultiplier`:
``value``, ``update(average_cost) -> lam``, ``state_dict``, ``load_state_dict``.
Plain floats; no torch.
"""

from __future__ import annotations

import math
from typing import Any


def pid_multiplier(
    proportional: float,
    integral: float,
    derivative: float,
    *,
    kp: float,
    ki: float,
    kd: float,
    upper: float,
) -> float:
    """(PID-5) lam = clip(Kp * P + Ki * I + Kd * D, 0, upper)."""
    return min(max(kp * proportional + ki * integral + kd * derivative, 0.0), upper)


class PIDLagrangeMultiplier:
    """lam from a PID controller on the measured cost against ``cost_limit`` (PID-1..5)."""

    def __init__(
        self,
        *,
        cost_limit: float,
        kp: float,
        ki: float,
        kd: float,
        initial_value: float = 0.0,
        upper: float = math.inf,
        derivative_delay: int = 1,
        proportional_ema: float = 0.0,
        derivative_ema: float = 0.0,
    ) -> None:
        for name, gain in (("kp", kp), ("ki", ki), ("kd", kd)):
            if not gain >= 0.0:
                raise ValueError(f"the PID gain {name} must be >= 0, got {gain}")
        if derivative_delay < 1:
            raise ValueError(f"derivative_delay must be at least 1, got {derivative_delay}")
        for name, rate in (
            ("proportional_ema", proportional_ema),
            ("derivative_ema", derivative_ema),
        ):
            if not 0.0 <= rate < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {rate}")
        if not 0.0 <= initial_value <= upper:
            raise ValueError(f"the initial multiplier {initial_value} is outside [0, {upper}]")
        self.cost_limit = float(cost_limit)
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.upper = float(upper)
        self.derivative_delay = int(derivative_delay)
        self.proportional_ema = float(proportional_ema)
        self.derivative_ema = float(derivative_ema)

        self.value = float(initial_value)  # lam
        self.integral = self.value / self.ki if self.ki > 0 else 0.0  # I
        self.proportional = 0.0  # P, ema_p(Delta)
        self.derivative = 0.0  # D
        self.smoothed_cost: float | None = None  # ema_d(J); None before the first update
        # ema_d(J) of the last ``derivative_delay`` updates, oldest first.
        self.cost_history: list[float] = []
        self.updates = 0

    def update(self, average_cost: float, cost_limit: float | None = None) -> float:
        """One controller step (PID-1..5) on the measured cost against ``cost_limit`` (the
        controller's own limit where None); returns the new lam."""
        if not math.isfinite(average_cost):
            raise ValueError(f"the average cost must be finite, got {average_cost}")
        cost = float(average_cost)
        limit = self.cost_limit if cost_limit is None else float(cost_limit)
        delta = cost - limit  # (PID-1)
        first = self.smoothed_cost is None
        if first:
            self.proportional = delta
            self.smoothed_cost = cost
        else:
            rate = self.proportional_ema
            self.proportional = rate * self.proportional + (1.0 - rate) * delta  # (PID-2)
            rate = self.derivative_ema
            self.smoothed_cost = rate * self.smoothed_cost + (1.0 - rate) * cost
        self.integral = max(0.0, self.integral + delta)  # (PID-3)
        reference = self.cost_history[0] if self.cost_history else self.smoothed_cost
        self.derivative = max(0.0, self.smoothed_cost - reference)  # (PID-4)
        self.cost_history.append(self.smoothed_cost)
        if len(self.cost_history) > self.derivative_delay:
            self.cost_history.pop(0)
        self.value = pid_multiplier(
            self.proportional,
            self.integral,
            self.derivative,
            kp=self.kp,
            ki=self.ki,
            kd=self.kd,
            upper=self.upper,
        )  # (PID-5)
        self.updates += 1
        return self.value

    @property
    def at_clip(self) -> bool:
        """lam sits at its upper clip (a finite one)."""
        return math.isfinite(self.upper) and self.value >= self.upper

    def state_dict(self) -> dict[str, Any]:
        return {
            "value": self.value,
            "integral": self.integral,
            "proportional": self.proportional,
            "derivative": self.derivative,
            "smoothed_cost": self.smoothed_cost,
            "cost_history": list(self.cost_history),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.value = float(state["value"])
        self.integral = float(state["integral"])
        self.proportional = float(state["proportional"])
        self.derivative = float(state["derivative"])
        smoothed = state["smoothed_cost"]
        self.smoothed_cost = None if smoothed is None else float(smoothed)
        self.cost_history = [float(value) for value in state["cost_history"]]
        self.updates = int(state["updates"])
