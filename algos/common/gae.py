"""Generalised advantage estimation (Schulman et al. 2016, "High-Dimensional Continuous
Control Using Generalized Advantage Estimation"), for the reward and the cost alike.

Over a rollout of T steps t = 0 .. T-1 with values V(s_t):

    delta_t = x_t + gamma * (1 - terminated_t) * V(s_{t+1}) - V(s_t)              (GAE-1)
    A_t     = delta_t + gamma * gae_lambda * (1 - end_t) * A_{t+1}                 (GAE-2)
    R_t     = A_t + V(s_t)          (the TD(gae_lambda) return, the value target)  (GAE-3)

where x is the reward or the cost, and ``end_t`` marks the last step of an
episode inside the rollout: a termination, a truncation (time limit), or the
rollout's last step (the cut). The recursion never runs across an end, so two
episodes that sit back to back in the rollout do not leak into each other.

What V(s_{t+1}) is depends on how step t ended:

- not an end: the value of the next stored step, V(s_{t+1}) = values[t + 1];
- terminated: irrelevant (multiplied by zero): a terminal state has no future;
- truncated, or cut by the end of the rollout: the episode goes on past what
  was collected, so its value is bootstrapped with V(s_T), the value of the
  step's own next observation, which the caller supplies as a
  ``bootstrap_value`` (the Stable-Baselines3 treatment of timeouts).

All functions are pure, on 1-D NumPy arrays, computed in float64.
"""

from __future__ import annotations

import numpy as np


def episode_ends(terminated: np.ndarray, truncated: np.ndarray) -> np.ndarray:
    """end_t of (GAE-2): terminated or truncated, and always the rollout's last step. (T,) bool."""
    terminated = np.asarray(terminated, dtype=bool)
    truncated = np.asarray(truncated, dtype=bool)
    if terminated.shape != truncated.shape or terminated.ndim != 1:
        raise ValueError(
            f"terminated and truncated must be 1-D of one shape, got {terminated.shape} "
            f"and {truncated.shape}"
        )
    ends = terminated | truncated
    if ends.size:
        ends[-1] = True  # the rollout cut
    return ends


def next_state_values(
    values: np.ndarray,
    bootstrap_values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
) -> np.ndarray:
    """V(s_{t+1}) for every step, (T,) float64, and 0 after a termination.

    ``values`` (T,) are V(s_t). ``bootstrap_values`` (T,) hold V(next_obs) and
    are read only at the steps that need them: truncated ones and a final step
    that neither terminated nor was truncated. Elsewhere they may be anything,
    NaN included; a NaN (or inf) where one is needed is an error, so a missing
    bootstrap can never pass as a silent 0.
    """
    values = np.asarray(values, dtype=np.float64)
    bootstrap_values = np.asarray(bootstrap_values, dtype=np.float64)
    terminated = np.asarray(terminated, dtype=bool)
    if not values.shape == bootstrap_values.shape == terminated.shape:
        raise ValueError(
            f"values {values.shape}, bootstrap_values {bootstrap_values.shape} and "
            f"terminated {terminated.shape} must have one shape"
        )
    ends = episode_ends(terminated, truncated)
    needs_bootstrap = ends & ~terminated  # truncations and the cut
    missing = needs_bootstrap & ~np.isfinite(bootstrap_values)
    if missing.any():
        raise ValueError(
            f"no finite bootstrap value at step(s) {np.flatnonzero(missing).tolist()}: a truncated "
            "step, and a last step cut mid-episode, need V(next_obs)"
        )
    following = np.zeros_like(values)
    following[:-1] = values[1:]  # V(s_{t+1}) within an episode
    result = np.where(needs_bootstrap, bootstrap_values, following)
    return np.where(terminated, 0.0, result)  # np.where, not a product: 0 * NaN is NaN


def gae_advantages(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    ends: np.ndarray,
    *,
    gamma: float,
    gae_lambda: float,
) -> np.ndarray:
    """(GAE-1, GAE-2) the advantages A_t, (T,) float64.

    ``rewards`` (the reward or the cost), ``values`` = V(s_t), ``next_values``
    = V(s_{t+1}) (as :func:`next_state_values` builds them), ``terminated``
    and ``ends`` (as :func:`episode_ends` builds them), all (T,).
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    next_values = np.asarray(next_values, dtype=np.float64)
    not_terminated = 1.0 - np.asarray(terminated, dtype=np.float64)
    continues = 1.0 - np.asarray(ends, dtype=np.float64)
    if not rewards.shape == values.shape == next_values.shape == continues.shape:
        raise ValueError("rewards, values, next_values, terminated and ends must have one shape")
    deltas = rewards + gamma * not_terminated * next_values - values  # (T,) (GAE-1)
    advantages = np.zeros_like(deltas)
    running = 0.0
    for t in range(deltas.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * gae_lambda * continues[t] * running  # (GAE-2)
        advantages[t] = running
    return advantages


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    bootstrap_values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    *,
    gamma: float,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns (GAE-1..3) of one signal over a rollout; both (T,) float64.

    ``rewards`` is the reward or the cost of each step, ``values`` its V(s_t),
    ``bootstrap_values`` V(next_obs) where an episode was truncated or cut (see
    :func:`next_state_values`), ``terminated`` and ``truncated`` the flags of
    each step. The last step is treated as the end of the collected stretch.
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if not 0.0 <= gae_lambda <= 1.0:
        raise ValueError(f"gae_lambda must be in [0, 1], got {gae_lambda}")
    values = np.asarray(values, dtype=np.float64)
    next_values = next_state_values(values, bootstrap_values, terminated, truncated)
    ends = episode_ends(terminated, truncated)
    advantages = gae_advantages(
        rewards, values, next_values, terminated, ends, gamma=gamma, gae_lambda=gae_lambda
    )
    return advantages, advantages + values  # (GAE-3)
