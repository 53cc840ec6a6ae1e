"""The PID Lagrange multiplier (Stooke et al. 2020, Algorithm 2), by hand."""

from __future__ import annotations

import math

import pytest

from algos.common.lagrange import lagrange_update
from algos.common.pid_lagrange import PIDLagrangeMultiplier, pid_multiplier


def test_algorithm_2_by_hand():
    pid = PIDLagrangeMultiplier(cost_limit=10.0, kp=0.5, ki=0.1, kd=0.2)
    assert pid.value == 0.0
    expected = [
        # cost, (P, I, D), lam = 0.5 P + 0.1 I + 0.2 D, clipped at 0
        (12.0, (2.0, 2.0, 0.0), 1.2),  # the first update has no derivative term [ours]
        (15.0, (5.0, 7.0, 3.0), 3.8),  # D = (15 - 12)_+
        (9.0, (-1.0, 6.0, 0.0), 0.1),  # the cost fell: D = (9 - 15)_+ = 0
        (9.0, (-1.0, 5.0, 0.0), 0.0),
        (4.0, (-6.0, 0.0, 0.0), 0.0),  # I is projected at 0; lam = (-3)_+ = 0
    ]
    for cost, (proportional, integral, derivative), lam in expected:
        assert pid.update(cost) == pytest.approx(lam)
        assert (pid.proportional, pid.integral, pid.derivative) == pytest.approx(
            (proportional, integral, derivative)
        )
    assert pid.updates == 5


def test_the_derivative_acts_on_the_cost_not_on_the_error():
    # Same costs, two limits: the errors differ by a constant, the D terms do not.
    costs = [3.0, 5.0, 8.0, 6.0]
    derivatives = []
    for limit in (0.0, 100.0):
        pid = PIDLagrangeMultiplier(cost_limit=limit, kp=0.0, ki=0.0, kd=1.0)
        derivatives.append([(pid.update(cost), pid.derivative)[1] for cost in costs])
    assert derivatives[0] == derivatives[1] == [0.0, 2.0, 3.0, 0.0]


def test_smoothing_and_delay():
    pid = PIDLagrangeMultiplier(
        cost_limit=10.0,
        kp=1.0,
        ki=0.0,
        kd=1.0,
        derivative_delay=2,
        proportional_ema=0.5,
        derivative_ema=0.5,
    )
    # k1: P = 2, ema(J) = 12, D = 0                      -> 2
    # k2: P = .5 * 2 + .5 * 6 = 4, ema(J) = 14, D = 14 - 12 = 2 -> 6
    # k3: P = .5 * 4 + .5 * 6 = 5, ema(J) = 15, D = 15 - 12 (two updates back) = 3 -> 8
    assert [pid.update(cost) for cost in (12.0, 16.0, 16.0)] == pytest.approx([2.0, 6.0, 8.0])
    assert pid.cost_history == pytest.approx([14.0, 15.0])


def test_rises_while_over_the_limit_and_falls_to_its_floor_while_under():
    pid = PIDLagrangeMultiplier(cost_limit=90.0, kp=0.1, ki=0.01, kd=0.01, upper=100.0)
    over = [pid.update(150.0) for _ in range(20)]
    assert over == sorted(over) and over[-1] > over[0] > 0.0  # the integral keeps it rising
    under = [pid.update(10.0) for _ in range(200)]
    assert under[-1] == 0.0 and pid.integral == 0.0  # the floor, and no wind-up below it


def test_upper_cap_and_initial_value():
    capped = PIDLagrangeMultiplier(cost_limit=0.0, kp=10.0, ki=10.0, kd=10.0, upper=1.5)
    assert capped.update(100.0) == 1.5
    pid = PIDLagrangeMultiplier(cost_limit=10.0, kp=1.0, ki=0.1, kd=0.0, initial_value=0.5)
    assert pid.value == 0.5 and pid.integral == pytest.approx(5.0)
    assert pid.update(10.0) == pytest.approx(0.5)  # on the limit, lam stays where it started
    assert pid_multiplier(1.0, 2.0, 3.0, kp=1.0, ki=1.0, kd=1.0, upper=math.inf) == 6.0
    assert pid_multiplier(-5.0, 0.0, 0.0, kp=1.0, ki=1.0, kd=1.0, upper=math.inf) == 0.0


def test_integral_only_is_projected_gradient_ascent():
    # Kp = Kd = 0: lam_k = Ki * max(0, I + Delta) = max(0, lam + Ki * Delta).
    pid = PIDLagrangeMultiplier(cost_limit=5.0, kp=0.0, ki=0.02, kd=0.0)
    lam = 0.0
    for cost in (9.0, 7.0, 1.0, 0.0, 0.0, 12.0, 5.5, 2.0):
        lam = lagrange_update(lam, cost, 5.0, lr=0.02, lower=0.0, upper=math.inf)
        assert pid.update(cost) == pytest.approx(lam, abs=1e-12)


def test_state_dict_round_trip_continues_identically():
    settings = {
        "cost_limit": 10.0,
        "kp": 0.3,
        "ki": 0.05,
        "kd": 0.2,
        "derivative_delay": 3,
        "derivative_ema": 0.3,
    }
    pid = PIDLagrangeMultiplier(**settings)
    for cost in (12.0, 18.0, 11.0, 25.0):
        pid.update(cost)
    restored = PIDLagrangeMultiplier(**settings)
    restored.load_state_dict(pid.state_dict())
    for cost in (30.0, 2.0, 14.0, 14.0, 3.0):
        assert restored.update(cost) == pid.update(cost)
    assert restored.state_dict() == pid.state_dict()
    fresh = PIDLagrangeMultiplier(**settings)
    fresh.load_state_dict(PIDLagrangeMultiplier(**settings).state_dict())
    assert fresh.smoothed_cost is None


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"kp": -1.0}, "kp"),
        ({"derivative_delay": 0}, "derivative_delay"),
        ({"proportional_ema": 1.0}, "proportional_ema"),
        ({"initial_value": 2.0, "upper": 1.0}, "initial"),
    ],
)
def test_bad_settings_are_refused(overrides, message):
    settings = {"cost_limit": 1.0, "kp": 0.1, "ki": 0.1, "kd": 0.1, **overrides}
    with pytest.raises(ValueError, match=message):
        PIDLagrangeMultiplier(**settings)
    pid = PIDLagrangeMultiplier(cost_limit=1.0, kp=0.1, ki=0.1, kd=0.1)
    with pytest.raises(ValueError, match="finite"):
        pid.update(math.nan)
