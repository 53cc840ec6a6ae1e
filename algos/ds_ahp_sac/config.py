"""DS-AHP-SAC's settings (:class:`DSAHPSACConfig`): the SAC family's, the critic's, the
curriculum's, the tiered AHP replay's and (no-ds, budget) the multiplier's."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from algos.common.ahp import ahp_weights
from algos.common.lagrange import MultiplierSettings, check_multiplier_settings
from algos.common.networks import LOG_STD_MAX, LOG_STD_MIN
from algos.common.sac_family import TWIN_AGGREGATIONS, SACConfig
from algos.common.schedules import check_beta_schedule, check_curriculum
from algos.common.tiered_replay import (
    REWARD_PERCENTILE,
    REWARD_WINDOW,
    TD_EMA_RATE,
    TIER_CAPACITY,
    TIER_NAMES,
    WEIGHT_INTERVAL,
    WEIGHTINGS,
)

SAFETY_AGGREGATIONS = TWIN_AGGREGATIONS
CRITIC_MODES = ("dual-stream", "single-stream-lagrangian")
SAFETY_WEIGHTS = ("curriculum", "budget")

# SPEC 4.2: A_u1, rows and columns A, B, C, D (safety urgency of the tiers).
SPEC_COMPARISON_MATRIX: tuple[tuple[float, ...], ...] = (
    (1.0, 3.0, 1 / 5, 1 / 7),
    (1 / 3, 1.0, 1 / 7, 1 / 9),
    (5.0, 7.0, 1.0, 1 / 3),
    (7.0, 9.0, 3.0, 1.0),
)


# The fields DS-AHP-SAC shares with SAC (all but SAC's single replay capacity);
# they are checked by SACConfig's own rules, so the rules live in one place.
_SAC_FIELDS = tuple(
    field.name for field in dataclasses.fields(SACConfig) if field.name != "buffer_capacity"
)


@dataclass(frozen=True)
class DSAHPSACConfig(MultiplierSettings):
    """DS-AHP-SAC settings. Defaults: SPEC 4's shared defaults and SPEC 4.2, unless marked [ours];
    the multiplier's (of no-ds and budget) are :class:`MultiplierSettings`' (SPEC 4.7).

    Variants are overrides of these fields: ``no-ds`` is
    ``critic="single-stream-lagrangian"``, ``no-ahp`` is
    ``replay_weighting="uniform-tiers"``, ``static-ahp`` is ``static_criteria=True``,
    ``budget`` is ``safety_weight="budget"``.
    """

    # -- the SAC family (SPEC 4, shared defaults; same meaning as in SACConfig) --
    actor_hidden: tuple[int, ...] = (128, 128)  # actor MLP widths
    critic_hidden: tuple[int, ...] = (64, 64)  # each of the four Q networks' MLP widths
    activation: str = "relu"  # hidden activation of every MLP [ours]
    actor_lr: float = 3e-4  # Adam learning rate of the actor
    critic_lr: float = 3e-4  # Adam learning rate of both critic streams
    alpha_lr: float = 3e-4  # Adam learning rate of log_alpha
    gamma: float = 0.99  # discount, of both streams
    tau: float = 0.005  # polyak rate of both streams' targets (4.2f)
    batch_size: int = 256  # mini-batch size
    warmup_steps: int = 1000  # env steps of uniform random actions before learning
    update_every: int = 4  # env steps between gradient updates after the warm-up
    gradient_steps: int = 1  # gradient steps each time an update is due [ours]
    autotune_alpha: bool = True  # (4.2e); False holds alpha at initial_alpha
    initial_alpha: float = 1.0  # [ours, as SAC]
    target_entropy: float | None = None  # None means -|A|
    log_std_min: float = LOG_STD_MIN  # [ours]
    log_std_max: float = LOG_STD_MAX  # its upper clamp

    # -- the critic (4.2a-d) --
    critic: str = "dual-stream"  # "dual-stream" | "single-stream-lagrangian" (no-ds)
    safety_aggregation: str = "min"  # agg of (4.2b) and (4.2d): "min" | "mean" | "max"

    # -- the curriculum lambda_t (4.2g), on progress p in [0, 1] --
    lam_min: float = 0.1  # lambda_t up to T1
    lam_max: float = 0.7  # lambda_t from T2 on (the `lambda` protocol sweeps it)
    lam_ramp_start: float = 0.2  # T1 / T [ours]
    lam_ramp_end: float = 0.6  # T2 / T [ours]
    # "curriculum": lambda_t alone (the study's); "budget": max(lambda_t, lam) with lam a
    # Lagrange multiplier on the task's budget [ours, SPEC 4.7]
    safety_weight: str = "curriculum"

    # -- the tiered replay and its AHP weights (4.2h-j) --
    tier_capacity: int = TIER_CAPACITY  # FIFO capacity of each of the four tiers
    reward_window: int = REWARD_WINDOW  # r30 over this many most recent transitions
    reward_percentile: float = REWARD_PERCENTILE  # the "30" of r30
    comparison_matrix: tuple[tuple[float, ...], ...] = SPEC_COMPARISON_MATRIX  # A_u1, rows/cols A-D
    ahp_method: str = "geometric-mean"  # u1 from A_u1: "geometric-mean" (SPEC) | "eigenvector"
    td_ema_rate: float = TD_EMA_RATE  # u2's EMA rate [ours]
    weight_interval: int = WEIGHT_INTERVAL  # gradient steps between recomputations of W
    beta1_initial: float = 0.6  # beta1 at p = 0 [ours]
    beta1_final: float = 0.2  # beta1 at p = 1 [ours]
    beta3_initial: float = 0.1  # beta3 at p = 0 [ours]
    beta3_final: float = 0.3  # beta3 at p = 1 [ours]; beta2 = 1 - beta1 - beta3
    replay_weighting: str = "ahp"  # "ahp" | "uniform-tiers" (no-ahp: equal odds per non-empty tier)
    static_criteria: bool = False  # static-ahp: beta1-3 frozen at their p = 0 values
    importance_weights: bool = False  # (4.2j) weight the critic MSEs; off as in the study
    importance_exponent: float = 1.0  # the exponent of (4.2j) [ours]: 1 corrects fully

    def __post_init__(self) -> None:
        # The SAC-family fields follow SACConfig's rules (its replay capacity is not ours).
        SACConfig(
            **{name: getattr(self, name) for name in _SAC_FIELDS},
            buffer_capacity=max(int(self.batch_size), 1),
        )
        # A matrix from the command line arrives as lists; keep it hashable and frozen.
        try:
            matrix = tuple(tuple(float(value) for value in row) for row in self.comparison_matrix)
        except (TypeError, ValueError) as error:
            raise ValueError(
                f"comparison_matrix must be a 4 x 4 table of numbers: {error}"
            ) from None
        object.__setattr__(self, "comparison_matrix", matrix)
        if len(matrix) != len(TIER_NAMES) or any(len(row) != len(TIER_NAMES) for row in matrix):
            raise ValueError(
                f"comparison_matrix must be 4 x 4 (tiers {', '.join(TIER_NAMES)}), "
                f"got rows of lengths {[len(row) for row in matrix]}"
            )
        # Refuses a non-reciprocal or inconsistent (CR >= 0.1) matrix with a ConfigError.
        ahp_weights(matrix, method=self.ahp_method)
        for name, allowed in (
            ("critic", CRITIC_MODES),
            ("safety_aggregation", SAFETY_AGGREGATIONS),
            ("replay_weighting", WEIGHTINGS),
            ("safety_weight", SAFETY_WEIGHTS),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )
        check_curriculum(
            lam_min=self.lam_min,
            lam_max=self.lam_max,
            ramp_start=self.lam_ramp_start,
            ramp_end=self.lam_ramp_end,
        )
        check_beta_schedule(
            beta1_initial=self.beta1_initial,
            beta1_final=self.beta1_final,
            beta3_initial=self.beta3_initial,
            beta3_final=self.beta3_final,
        )
        for name in ("tier_capacity", "reward_window", "weight_interval"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not 0.0 <= self.reward_percentile <= 100.0:
            raise ValueError(f"reward_percentile must be in [0, 100], got {self.reward_percentile}")
        if not 0.0 < self.td_ema_rate <= 1.0:
            raise ValueError(f"td_ema_rate must be in (0, 1], got {self.td_ema_rate}")
        if self.importance_exponent < 0:
            raise ValueError(f"importance_exponent must be >= 0, got {self.importance_exponent}")
        check_multiplier_settings(self)
        if self.safety_weight == "budget" and not self.dual_stream:
            raise ValueError(
                "safety_weight='budget' weighs the safety stream: it needs critic='dual-stream' "
                "(no-ds already has a multiplier as its weight)"
            )

    @property
    def dual_stream(self) -> bool:
        return self.critic == "dual-stream"

    @property
    def has_multiplier(self) -> bool:
        """no-ds (the multiplier is the weight) and budget (it raises lambda_t) have one."""
        return not self.dual_stream or self.safety_weight == "budget"
