"""Schedules over training progress p in [0, 1] (SPEC 4.2).

Budgets are in episodes, so **[ours]** p = episodes completed / episode
budget (:func:`progress`), and the points T1, T2 of the curriculum are read
as fractions of the budget T on that scale.

    curriculum   lambda_t = lam_min                                        p <= T1
                          = lam_min + (p - T1) / (T2 - T1) * (lam_max - lam_min)   T1 < p < T2
                          = lam_max                                        p >= T2
    beta         beta1(p) = beta1_initial + p * (beta1_final - beta1_initial)
                 beta3(p) = beta3_initial + p * (beta3_final - beta3_initial)
                 beta2(p) = 1 - beta1(p) - beta3(p)

Pure functions of floats; the algorithms hold the parameters in their configs.
"""

from __future__ import annotations


def progress(episodes_done: int, episode_budget: int) -> float:
    """p = episodes_done / episode_budget, clamped to [0, 1]."""
    if episode_budget < 1:
        raise ValueError(f"the episode budget must be at least 1, got {episode_budget}")
    return min(max(episodes_done / episode_budget, 0.0), 1.0)


def linear(p: float, initial: float, final: float) -> float:
    """initial + p * (final - initial)."""
    return initial + p * (final - initial)


def curriculum_lambda(
    p: float, *, lam_min: float, lam_max: float, ramp_start: float, ramp_end: float
) -> float:
    """lambda_t: ``lam_min`` until ``ramp_start`` (T1), linear to ``lam_max`` at ``ramp_end`` (T2), then constant.

    With ``ramp_start == ramp_end`` it is a step from lam_min to lam_max there
    (lam_max from that point on).
    """
    if p < ramp_start:
        return lam_min
    if p >= ramp_end:
        return lam_max
    return lam_min + (p - ramp_start) / (ramp_end - ramp_start) * (lam_max - lam_min)


def check_curriculum(*, lam_min: float, lam_max: float, ramp_start: float, ramp_end: float) -> None:
    """ValueError unless 0 <= lam_min <= lam_max and 0 <= ramp_start <= ramp_end <= 1."""
    if not 0.0 <= lam_min <= lam_max:
        raise ValueError(f"need 0 <= lam_min <= lam_max, got lam_min={lam_min}, lam_max={lam_max}")
    if not 0.0 <= ramp_start <= ramp_end <= 1.0:
        raise ValueError(
            f"need 0 <= lam_ramp_start <= lam_ramp_end <= 1, got {ramp_start} and {ramp_end}"
        )


def beta_weights(
    p: float,
    *,
    beta1_initial: float,
    beta1_final: float,
    beta3_initial: float,
    beta3_final: float,
) -> tuple[float, float, float]:
    """(beta1, beta2, beta3) at progress p; they sum to 1."""
    beta1 = linear(p, beta1_initial, beta1_final)
    beta3 = linear(p, beta3_initial, beta3_final)
    return beta1, 1.0 - beta1 - beta3, beta3


def check_beta_schedule(
    *, beta1_initial: float, beta1_final: float, beta3_initial: float, beta3_final: float
) -> None:
    """ValueError unless beta1, beta2, beta3 all lie in [0, 1] for every p in [0, 1].

    Each beta is affine in p, so checking p = 0 and p = 1 covers the interval.
    """
    for p in (0.0, 1.0):
        betas = beta_weights(
            p,
            beta1_initial=beta1_initial,
            beta1_final=beta1_final,
            beta3_initial=beta3_initial,
            beta3_final=beta3_final,
        )
        # beta1 and beta3 are the ones given, so they are reported first; then beta2.
        for name, value in (("beta1", betas[0]), ("beta3", betas[2]), ("beta2", betas[1])):
            # A little slack: 1 - 0.6 - 0.4 is -5.6e-17 in floating point.
            if not -1e-12 <= value <= 1.0 + 1e-12:
                raise ValueError(
                    f"{name} = {value:g} at p = {p:g} is outside [0, 1] "
                    f"(beta1 {beta1_initial:g} -> {beta1_final:g}, beta3 {beta3_initial:g} -> "
                    f"{beta3_final:g}, beta2 = 1 - beta1 - beta3)"
                )
