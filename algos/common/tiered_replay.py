"""DS-AHP-SAC's tiered replay with dynamic AHP weights (SPEC 4.2, "Tiered replay", "AHP weights").

Four FIFO tiers (each a :class:`~algos.common.buffers.ReplayBuffer`, 2.5e5
transitions by default) hold the transitions by their cost c and reward r,
against r30, the 30th percentile of the rewards of the most recent 2000
transitions:

    tier A   c = 0 and r >= r30   safe and efficient
    tier B   c = 0 and r <  r30   safe but inefficient
    tier C   c > 0 and r >= r30   approaching danger
    tier D   c > 0 and r <  r30   collision-like

**[ours]** The window includes the incoming transition: its reward enters
the window first (pushing out the oldest once 2000 are held), then r30 is
the percentile of the window and the transition is classified against it.
So the very first transition has r30 = r and lands in A or C, and r30 is
always defined when a transition is classified. The percentile is NumPy's
default (``method="linear"``): with the window sorted, x_(0) <= ... <= x_(m-1),
r30 = x_(h) interpolated linearly at h = 0.30 (m - 1) (:func:`linear_percentile`).
c = 0 means exactly 0 (costs are >= 0 by the env contract; c <= 0 counts as 0).

A mini-batch of size B draws its tier counts (n_A, n_B, n_C, n_D) ~
Multinomial(B, W), then each tier's rows uniformly (with replacement) from
that tier, and keeps each row's tier index so that its TD error updates the
right tier's EMA. The tier weights are

    (4.2i)  W_k = beta1(p) u1_k + beta2(p) u2_k + beta3(p) u3_k

over the non-empty tiers (an empty tier has W_k = 0 and every criterion is
renormalised over the others), with

    u1  safety urgency: the AHP weights of the comparison matrix (:mod:`algos.common.ahp`)
    u2  information value: proportional to each tier's EMA of |TD error|
    u3  scarcity: proportional to 1 / n_k

and beta1, beta2, beta3 from :func:`algos.common.schedules.beta_weights`. W is
recomputed at the 1st, 101st, 201st, ... draw (every ``weight_interval``
gradient steps, one draw per step) and held in between.

**[ours]** u2's EMA: after each draw, a tier's EMA moves by the rate 0.05
towards the mean |TD error| of that tier's rows in the batch (one EMA step per
tier per batch, whatever its row count); the first batch that holds a tier
sets its EMA to that mean. A tier never sampled takes the mean of the
sampled tiers' EMAs (1.0 when none is sampled yet). If the EMAs of the
non-empty tiers sum to 0, u2 is uniform over them.

Variants (SPEC 4.2, ablations): ``static_criteria`` freezes the criteria
weights (beta1, beta2, beta3) at their p = 0 values (``static-ahp``; u2 and
u3 still follow the data); ``weighting="uniform-tiers"`` samples every
non-empty tier with equal probability (``no-ahp``).

Importance weights (off by default, the study's choice): with
P(i) = W_k / n_k, the probability that one draw picks transition i of tier k,
and N = sum_k n_k,

    (4.2j)  w_i = (N * P(i))^(-exponent) / max_j (N * P(j))^(-exponent)

over the batch (the prioritised-replay correction of Schaul et al. 2016;
N * P(i) = 1 under uniform replay, so w = 1 there).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from algos.common.buffers import Batch, ReplayBuffer, gather_batch
from algos.common.schedules import beta_weights
from suite.types import Transition

TIER_NAMES = ("A", "B", "C", "D")
NUM_TIERS = len(TIER_NAMES)
TIER_CAPACITY = 250_000  # SPEC 4.2: 2.5e5 per tier
REWARD_WINDOW = 2000  # SPEC 4.2: r30 over the most recent 2000 transitions
REWARD_PERCENTILE = 30.0
TD_EMA_RATE = 0.05  # [ours]
WEIGHT_INTERVAL = 100  # SPEC 4.2: W recomputed every 100 gradient steps
UNSAMPLED_TD_DEFAULT = 1.0  # [ours] u2's EMA for every tier before any is sampled
WEIGHTINGS = ("ahp", "uniform-tiers")


# ---------------------------------------------------------------------------
# Pure parts
# ---------------------------------------------------------------------------


def classify_tier(reward: float, cost: float, r30: float) -> int:
    """The tier index (0 = A, 1 = B, 2 = C, 3 = D) of a transition with ``reward`` and ``cost``."""
    safe = cost <= 0.0
    efficient = reward >= r30
    if safe:
        return 0 if efficient else 1
    return 2 if efficient else 3


def renormalise(scores: np.ndarray, nonempty: np.ndarray) -> np.ndarray:
    """``scores`` zeroed on empty tiers and scaled to sum 1 over the others, (4,).

    Negative scores (floating-point dust) count as 0. Where the non-empty
    scores sum to 0, the result is uniform over the non-empty tiers; with no
    non-empty tier it is all zeros.
    """
    masked = np.where(nonempty, np.maximum(np.asarray(scores, dtype=np.float64), 0.0), 0.0)
    total = masked.sum()
    if total > 0 and np.isfinite(total):
        return masked / total
    count = int(np.count_nonzero(nonempty))
    return nonempty / count if count else np.zeros(len(masked))


def effective_td_ema(td_ema: np.ndarray, sampled: np.ndarray) -> np.ndarray:
    """The EMAs with unsampled tiers set to the mean of the sampled ones (1.0 if none), (4,)."""
    td_ema = np.asarray(td_ema, dtype=np.float64)
    sampled = np.asarray(sampled, dtype=bool)
    default = float(td_ema[sampled].mean()) if sampled.any() else UNSAMPLED_TD_DEFAULT
    return np.where(sampled, td_ema, default)


def criteria_scores(
    safety_urgency: np.ndarray, td_ema: np.ndarray, sampled: np.ndarray, sizes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u1, u2, u3), each (4,), zero on empty tiers and summing to 1 over the others."""
    sizes = np.asarray(sizes, dtype=np.float64)
    nonempty = sizes > 0
    u1 = renormalise(safety_urgency, nonempty)
    u2 = renormalise(effective_td_ema(td_ema, sampled), nonempty)
    u3 = renormalise(np.divide(1.0, sizes, out=np.zeros_like(sizes), where=nonempty), nonempty)
    return u1, u2, u3


def tier_weights(
    u1: np.ndarray, u2: np.ndarray, u3: np.ndarray, betas: Sequence[float], nonempty: np.ndarray
) -> np.ndarray:
    """(4.2i) W = beta1 u1 + beta2 u2 + beta3 u3, renormalised over the non-empty tiers, (4,)."""
    beta1, beta2, beta3 = betas
    return renormalise(beta1 * u1 + beta2 * u2 + beta3 * u3, nonempty)


def importance_weights(
    tiers: np.ndarray, weights: np.ndarray, sizes: np.ndarray, exponent: float
) -> np.ndarray:
    """(4.2j) w_i = (N P(i))^-exponent / max_j, P(i) = W_k / n_k for row i of tier k; (B,)."""
    sizes = np.asarray(sizes, dtype=np.float64)
    probability = np.asarray(weights, dtype=np.float64)[tiers] / sizes[tiers]  # (B,)
    raw = (sizes.sum() * probability) ** (-float(exponent))  # (B,)
    return raw / raw.max()


def linear_percentile(sorted_values: Sequence[float], percentile: float) -> float:
    """The ``percentile`` of ascending ``sorted_values`` by linear interpolation.

    NumPy's default (``method="linear"``), written out: h = q / 100 * (m - 1),
    x_(floor h) + (h - floor h) * (x_(floor h + 1) - x_(floor h)), with NumPy's
    two-sided form of the interpolation so that the result matches
    ``numpy.percentile`` to the last bit.
    """
    count = len(sorted_values)
    if count == 0:
        return float("nan")
    position = percentile / 100.0 * (count - 1)
    below = min(math.floor(position), count - 1)
    above = min(below + 1, count - 1)
    fraction = position - below
    low, high = float(sorted_values[below]), float(sorted_values[above])
    difference = high - low
    return low + difference * fraction if fraction < 0.5 else high - difference * (1.0 - fraction)


class RewardWindow:
    """The rewards of the most recent ``size`` transitions and their percentile.

    A ring keeps them in arrival order (so the oldest is known) and a sorted
    list keeps them in value order (so the percentile costs an index, not a
    sort): about 2 us per reward for 2000 of them, against 50 us for
    ``numpy.percentile`` over the window.
    """

    def __init__(self, size: int = REWARD_WINDOW, percentile: float = REWARD_PERCENTILE) -> None:
        if size < 1:
            raise ValueError(f"the reward window needs at least 1 reward, got {size}")
        if not 0.0 <= percentile <= 100.0:
            raise ValueError(f"the percentile must be in [0, 100], got {percentile}")
        self.size = int(size)
        self.percentile = float(percentile)
        self._ring: list[float] = []  # arrival order once full: oldest at self._position
        self._sorted: list[float] = []
        self._position = 0

    def __len__(self) -> int:
        return len(self._ring)

    def add(self, reward: float) -> None:
        reward = float(reward)
        if math.isnan(reward):
            raise ValueError("a NaN reward cannot be ranked")
        if len(self._ring) < self.size:
            self._ring.append(reward)
        else:
            oldest = self._ring[self._position]
            del self._sorted[bisect.bisect_left(self._sorted, oldest)]
            self._ring[self._position] = reward
            self._position = (self._position + 1) % self.size
        bisect.insort(self._sorted, reward)

    def values(self) -> np.ndarray:
        """The rewards in the window, oldest first, (m,)."""
        return np.array(self._ring[self._position :] + self._ring[: self._position])

    def value(self) -> float:
        """The percentile of the window (linear interpolation); NaN when it is empty."""
        return linear_percentile(self._sorted, self.percentile)

    def state_dict(self) -> dict[str, Any]:
        return {"rewards": torch.from_numpy(self.values().astype(np.float64))}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        rewards = np.asarray(state["rewards"], dtype=np.float64).tolist()
        if len(rewards) > self.size:
            raise ValueError(
                f"reward window state holds {len(rewards)} rewards, this window {self.size}"
            )
        self._ring = rewards  # oldest first
        self._sorted = sorted(rewards)
        self._position = 0


# ---------------------------------------------------------------------------
# The replay
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TieredBatch:
    """A mini-batch with each row's tier and, if switched on, its importance weight."""

    batch: Batch  # B rows, tier A's first, then B's, C's, D's
    tiers: np.ndarray  # (B,) int64 tier index of each row (0 = A ... 3 = D)
    weights: torch.Tensor | None  # (B,) float32 importance weights, or None when off


class TieredReplay:
    """Four FIFO tiers A-D, sampled in proportion to the dynamic AHP weights W (SPEC 4.2)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        *,
        safety_urgency: Sequence[float],
        tier_capacity: int = TIER_CAPACITY,
        reward_window: int = REWARD_WINDOW,
        reward_percentile: float = REWARD_PERCENTILE,
        td_ema_rate: float = TD_EMA_RATE,
        weight_interval: int = WEIGHT_INTERVAL,
        beta1_initial: float = 0.6,
        beta1_final: float = 0.2,
        beta3_initial: float = 0.1,
        beta3_final: float = 0.3,
        weighting: str = "ahp",
        static_criteria: bool = False,
        use_importance_weights: bool = False,
        importance_exponent: float = 1.0,
    ) -> None:
        safety_urgency = np.asarray(safety_urgency, dtype=np.float64)
        if safety_urgency.shape != (NUM_TIERS,) or np.any(safety_urgency < 0):
            raise ValueError(f"safety_urgency must be 4 weights >= 0, got {safety_urgency!r}")
        if weighting not in WEIGHTINGS:
            raise ValueError(f"unknown tier weighting {weighting!r}; choose one of {WEIGHTINGS}")
        if not 0.0 < td_ema_rate <= 1.0:
            raise ValueError(f"td_ema_rate must be in (0, 1], got {td_ema_rate}")
        if weight_interval < 1:
            raise ValueError(f"weight_interval must be at least 1, got {weight_interval}")
        self.safety_urgency = safety_urgency  # u1 before renormalisation, (4,)
        self.buffers = [ReplayBuffer(obs_dim, act_dim, tier_capacity) for _ in TIER_NAMES]
        self.reward_window = RewardWindow(reward_window, reward_percentile)
        self.td_ema_rate = float(td_ema_rate)
        self.weight_interval = int(weight_interval)
        self._beta_schedule = {
            "beta1_initial": beta1_initial,
            "beta1_final": beta1_final,
            "beta3_initial": beta3_initial,
            "beta3_final": beta3_final,
        }
        self.weighting = weighting
        self.static_criteria = bool(static_criteria)
        self.use_importance_weights = bool(use_importance_weights)
        self.importance_exponent = float(importance_exponent)

        self.td_ema = np.zeros(NUM_TIERS)  # (4,) meaningful where ``td_sampled``
        self.td_sampled = np.zeros(NUM_TIERS, dtype=bool)
        self.weights = np.zeros(NUM_TIERS)  # W, (4,), set at the first draw
        self.betas = self.betas_at(0.0)  # the betas of the latest W
        self.draws = 0  # mini-batches drawn (one per gradient step)
        self.r30 = float("nan")  # the threshold the latest transition was classified against

    # -- storing -------------------------------------------------------------------

    def __len__(self) -> int:
        return sum(len(buffer) for buffer in self.buffers)

    @property
    def sizes(self) -> np.ndarray:
        """(n_A, n_B, n_C, n_D), int64."""
        return np.array([len(buffer) for buffer in self.buffers], dtype=np.int64)

    def add(self, transition: Transition) -> int:
        """Store ``transition`` in its tier (the window includes it first); returns the tier index."""
        self.reward_window.add(float(transition.reward))
        self.r30 = self.reward_window.value()
        tier = classify_tier(float(transition.reward), float(transition.cost), self.r30)
        self.buffers[tier].add(transition)
        return tier

    # -- the weights -----------------------------------------------------------------

    def betas_at(self, p: float) -> tuple[float, float, float]:
        """(beta1, beta2, beta3) at progress ``p`` (at p = 0 always, with ``static_criteria``)."""
        return beta_weights(0.0 if self.static_criteria else p, **self._beta_schedule)

    def criteria(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u1, u2, u3) now, each (4,)."""
        return criteria_scores(self.safety_urgency, self.td_ema, self.td_sampled, self.sizes)

    def compute_weights(self, p: float) -> tuple[np.ndarray, tuple[float, float, float]]:
        """W at progress ``p`` from the tiers' current state, and the betas used; (4,)."""
        betas = self.betas_at(p)
        nonempty = self.sizes > 0
        if self.weighting == "uniform-tiers":
            return renormalise(np.ones(NUM_TIERS), nonempty), betas
        return tier_weights(*self.criteria(), betas, nonempty), betas

    def effective_td_ema(self) -> np.ndarray:
        """The EMAs u2 uses (unsampled tiers defaulted), (4,)."""
        return effective_td_ema(self.td_ema, self.td_sampled)

    # -- sampling ----------------------------------------------------------------------

    def sample(self, batch_size: int, rng: np.random.Generator, *, progress: float) -> TieredBatch:
        """A mini-batch of ``batch_size`` rows, tier counts ~ Multinomial(batch_size, W).

        Every ``weight_interval``-th call (the first included) recomputes W at
        ``progress`` first; the calls in between use the W held.
        """
        counts, indices = self.draw_indices(batch_size, rng, progress=progress)
        parts = [
            (buffer, rows)
            for buffer, rows in zip(self.buffers, indices, strict=True)
            if rows is not None
        ]
        tier_index = np.repeat(np.arange(NUM_TIERS, dtype=np.int64), counts)  # (B,)
        weights = None
        if self.use_importance_weights:
            weights = torch.from_numpy(
                importance_weights(tier_index, self.weights, self.sizes, self.importance_exponent)
            ).float()
        return TieredBatch(gather_batch(parts), tier_index, weights)

    def draw_indices(
        self, batch_size: int, rng: np.random.Generator, *, progress: float
    ) -> tuple[np.ndarray, list[np.ndarray | None]]:
        """The draws of :meth:`sample`, without its gather (DS-AHP-SAC gathers every
        member's rows into one stacked batch with :meth:`gather_into`).

        Recomputes W every ``weight_interval``-th draw (the first included) at
        ``progress``, counts the draw, then draws from ``rng``, in this order, the
        tier counts (4,) ~ Multinomial(batch_size, W) and each non-empty count's
        storage indices in its tier (None where a count is 0).
        """
        if len(self) == 0:
            raise ValueError("cannot sample from an empty tiered replay")
        if self.draws % self.weight_interval == 0:
            self.weights, self.betas = self.compute_weights(progress)
        self.draws += 1
        counts = rng.multinomial(int(batch_size), self.weights)  # (4,)
        indices = [
            buffer.sample_indices(int(count), rng) if count > 0 else None
            for buffer, count in zip(self.buffers, counts, strict=True)
        ]
        return counts, indices

    def gather_into(
        self,
        counts: np.ndarray,
        indices: Sequence[np.ndarray | None],
        out: dict[str, np.ndarray],
    ) -> None:
        """Write the rows of a :meth:`draw_indices` draw, tier by tier, into ``out``.

        ``out`` maps a Transition's field names (any subset) to (B, ...) float32
        arrays, e.g. one member's slot of a stacked batch; the episode-end flags
        become 0.0 / 1.0 as in ``gather_batch``. The rows are those
        :meth:`sample` would gather, in its order; ``np.take`` writes them in
        place, so no per-draw batch is built.
        """
        start = 0
        for buffer, count, rows in zip(self.buffers, counts, indices, strict=True):
            if rows is None:
                continue
            end = start + int(count)
            for name, array in out.items():
                source, target = getattr(buffer, name), array[start:end]
                if source.dtype == target.dtype:
                    np.take(source, rows, axis=0, out=target, mode="clip")  # rows are in range
                else:
                    target[...] = source[rows]  # bool flags -> float32
            start = end

    def update_td_errors_by_counts(self, counts: np.ndarray, td_errors: np.ndarray) -> None:
        """:meth:`update_td_errors` for a draw's rows, which come tier by tier in ``counts``' order.

        Each tier's rows are one slice: the same elements, in the same order, as
        ``update_td_errors``' boolean selection, hence the same float64 means and
        EMA steps bit for bit, without its ``np.unique`` and masks. ``counts``
        (4,), ``td_errors`` (B,).
        """
        td_errors = np.abs(np.asarray(td_errors, dtype=np.float64))
        start = 0
        for tier, count in enumerate(counts):
            if count == 0:
                continue
            end = start + int(count)
            # np.mean is this sum (pairwise, float64) over the count, without its wrapper.
            batch_mean = float(td_errors[start:end].sum()) / int(count)
            if self.td_sampled[tier]:
                self.td_ema[tier] += self.td_ema_rate * (batch_mean - self.td_ema[tier])
            else:
                self.td_ema[tier] = batch_mean
                self.td_sampled[tier] = True
            start = end

    def update_td_errors(self, tiers: np.ndarray, td_errors: np.ndarray) -> None:
        """Move each sampled tier's EMA towards the mean |TD error| of its rows; (B,) each."""
        tiers = np.asarray(tiers, dtype=np.int64)
        td_errors = np.abs(np.asarray(td_errors, dtype=np.float64))
        if tiers.shape != td_errors.shape:
            raise ValueError(f"tiers {tiers.shape} and TD errors {td_errors.shape} differ in shape")
        for tier in np.unique(tiers):
            batch_mean = float(td_errors[tiers == tier].mean())
            if self.td_sampled[tier]:
                self.td_ema[tier] += self.td_ema_rate * (batch_mean - self.td_ema[tier])
            else:
                self.td_ema[tier] = batch_mean
                self.td_sampled[tier] = True

    # -- reporting and checkpoints --------------------------------------------------------

    def diagnostics(self) -> dict[str, float]:
        """beta1-3 and W_k of the latest W, size_k, r30, and the EMAs u2 uses (td_ema_k)."""
        values = {f"beta{index + 1}": float(beta) for index, beta in enumerate(self.betas)}
        ema = self.effective_td_ema()
        for tier, name in enumerate(TIER_NAMES):
            values[f"W_{name}"] = float(self.weights[tier])
            values[f"size_{name}"] = float(len(self.buffers[tier]))
            values[f"td_ema_{name}"] = float(ema[tier])
        values["r30"] = self.r30
        return values

    def state_dict(self) -> dict[str, Any]:
        return {
            "tiers": [buffer.state_dict() for buffer in self.buffers],
            "reward_window": self.reward_window.state_dict(),
            "td_ema": torch.from_numpy(self.td_ema.copy()),
            "td_sampled": torch.from_numpy(self.td_sampled.copy()),
            "weights": torch.from_numpy(self.weights.copy()),
            "betas": list(self.betas),
            "draws": self.draws,
            "r30": self.r30,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for buffer, tier_state in zip(self.buffers, state["tiers"], strict=True):
            buffer.load_state_dict(tier_state)
        self.reward_window.load_state_dict(state["reward_window"])
        self.td_ema = np.asarray(state["td_ema"], dtype=np.float64).copy()
        self.td_sampled = np.asarray(state["td_sampled"], dtype=bool).copy()
        self.weights = np.asarray(state["weights"], dtype=np.float64).copy()
        self.betas = tuple(float(beta) for beta in state["betas"])
        self.draws = int(state["draws"])
        self.r30 = float(state["r30"])
