"""The on-policy rollout buffer shared by PPO-Lagrangian (SPEC 4.4) and CPO (SPEC 4.5).

:class:`RolloutBuffer` holds one rollout of T steps collected by the current
policy: the observation, the action as sampled (before it is clipped to the
action box, so that its log-prob is the policy's), the reward and the cost,
log pi_old(a_t|s_t) taken when acting, the terminated and truncated flags,
the next observation, and the reward and cost values V_r(s_t), V_c(s_t) with
the bootstrap values V_r, V_c of the next observation where an episode was
truncated or the rollout cut it. :meth:`RolloutBuffer.compute` turns them
into GAE advantages and returns of both signals (:mod:`algos.common.gae`).

:class:`RolloutCollector` is the act/observe half of an on-policy algorithm,
shared by composition (not inheritance): it samples actions, caches their
log-probs for ``observe``, fills the buffer, keeps the episodes that finished
in the rollout, and at the end evaluates the value networks on the whole
rollout in two batched passes (the values cannot change during a rollout:
the networks only learn in ``update``).

:func:`normalize` (zero mean, unit std) and :func:`center` (zero mean) are
the advantage transforms; :func:`minibatch_indices` shuffles a rollout into
mini-batches from a NumPy generator, so the order is reproducible.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from algos.common.gae import compute_gae
from algos.common.networks import ActionScale
from algos.common.seeding import set_torch_generator_state, torch_generator_state
from suite.types import EpisodeRecord, Transition

# The per-step arrays, in storage order.
_FIELDS = (
    "obs",
    "action",
    "reward",
    "cost",
    "log_prob",
    "terminated",
    "truncated",
    "next_obs",
    "value_reward",
    "value_cost",
    "bootstrap_value_reward",
    "bootstrap_value_cost",
)


@dataclass(frozen=True)
class RolloutData:
    """A finished rollout with its advantages and returns, as float32 tensors (T steps)."""

    obs: torch.Tensor  # (T, obs_dim)
    action: torch.Tensor  # (T, act_dim) the sampled (unclipped) action
    log_prob: torch.Tensor  # (T,) log pi_old(a|s) at collection
    reward: torch.Tensor  # (T,)
    cost: torch.Tensor  # (T,)
    value_reward: torch.Tensor  # (T,) V_r(s) under the networks of the rollout
    value_cost: torch.Tensor  # (T,) V_c(s)
    advantage_reward: torch.Tensor  # (T,) raw GAE advantages, not normalised
    advantage_cost: torch.Tensor  # (T,)
    return_reward: torch.Tensor  # (T,) TD(lambda) targets of V_r
    return_cost: torch.Tensor  # (T,) TD(lambda) targets of V_c

    def __len__(self) -> int:
        return int(self.reward.shape[0])


class RolloutBuffer:
    """One rollout of at most ``capacity`` steps, filled by :meth:`add`, emptied by :meth:`reset`."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        if capacity < 1:
            raise ValueError(f"the rollout length must be positive, got {capacity}")
        self.capacity = int(capacity)
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.obs = np.zeros((self.capacity, self.obs_dim), dtype=np.float32)
        self.action = np.zeros((self.capacity, self.act_dim), dtype=np.float32)
        self.reward = np.zeros(self.capacity, dtype=np.float32)
        self.cost = np.zeros(self.capacity, dtype=np.float32)
        self.log_prob = np.zeros(self.capacity, dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=bool)
        self.truncated = np.zeros(self.capacity, dtype=bool)
        self.next_obs = np.zeros((self.capacity, self.obs_dim), dtype=np.float32)
        # NaN means "not supplied yet": compute() refuses NaN values, and GAE a NaN
        # bootstrap where it needs one, so nothing missing passes as a silent 0.
        self.value_reward = np.full(self.capacity, np.nan, dtype=np.float32)
        self.value_cost = np.full(self.capacity, np.nan, dtype=np.float32)
        self.bootstrap_value_reward = np.full(self.capacity, np.nan, dtype=np.float32)
        self.bootstrap_value_cost = np.full(self.capacity, np.nan, dtype=np.float32)
        self._size = 0

    def __len__(self) -> int:
        return self._size

    @property
    def full(self) -> bool:
        return self._size == self.capacity

    def add(
        self,
        *,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        cost: float,
        log_prob: float,
        terminated: bool,
        truncated: bool,
        next_obs: np.ndarray,
    ) -> None:
        """Append one step (its values come later, from :meth:`set_values`)."""
        if self.full:
            raise RuntimeError("the rollout buffer is full: compute() and reset() it first")
        index = self._size
        self.obs[index] = obs
        self.action[index] = action
        self.reward[index] = reward
        self.cost[index] = cost
        self.log_prob[index] = log_prob
        self.terminated[index] = terminated
        self.truncated[index] = truncated
        self.next_obs[index] = next_obs
        self._size += 1

    def set_values(
        self,
        *,
        value_reward: np.ndarray,
        value_cost: np.ndarray,
        bootstrap_value_reward: np.ndarray,
        bootstrap_value_cost: np.ndarray,
    ) -> None:
        """V_r(s_t), V_c(s_t) and V_r(s_{t+1}), V_c(s_{t+1}) (of each step's next_obs), each (T,)."""
        size = self._size
        for name, values in (
            ("value_reward", value_reward),
            ("value_cost", value_cost),
            ("bootstrap_value_reward", bootstrap_value_reward),
            ("bootstrap_value_cost", bootstrap_value_cost),
        ):
            values = np.asarray(values, dtype=np.float32).reshape(-1)
            if values.shape != (size,):
                raise ValueError(f"{name} has shape {values.shape}, the rollout {size} steps")
            getattr(self, name)[:size] = values

    def compute(self, *, gamma: float, gae_lambda: float) -> RolloutData:
        """GAE advantages and returns of the reward and the cost over the stored steps."""
        if self._size == 0:
            raise RuntimeError("the rollout buffer is empty")
        size = self._size
        for name in ("value_reward", "value_cost"):
            if not np.all(np.isfinite(getattr(self, name)[:size])):
                raise ValueError(f"{name} is missing or not finite: call set_values() first")
        terminated, truncated = self.terminated[:size], self.truncated[:size]
        advantage_reward, return_reward = compute_gae(
            self.reward[:size],
            self.value_reward[:size],
            self.bootstrap_value_reward[:size],
            terminated,
            truncated,
            gamma=gamma,
            gae_lambda=gae_lambda,
        )
        advantage_cost, return_cost = compute_gae(
            self.cost[:size],
            self.value_cost[:size],
            self.bootstrap_value_cost[:size],
            terminated,
            truncated,
            gamma=gamma,
            gae_lambda=gae_lambda,
        )

        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.array(array, dtype=np.float32))

        return RolloutData(
            obs=tensor(self.obs[:size]),
            action=tensor(self.action[:size]),
            log_prob=tensor(self.log_prob[:size]),
            reward=tensor(self.reward[:size]),
            cost=tensor(self.cost[:size]),
            value_reward=tensor(self.value_reward[:size]),
            value_cost=tensor(self.value_cost[:size]),
            advantage_reward=tensor(advantage_reward),
            advantage_cost=tensor(advantage_cost),
            return_reward=tensor(return_reward),
            return_cost=tensor(return_cost),
        )

    def reset(self) -> None:
        """Empty the buffer for the next rollout."""
        for name in (
            "value_reward",
            "value_cost",
            "bootstrap_value_reward",
            "bootstrap_value_cost",
        ):
            getattr(self, name).fill(np.nan)
        self._size = 0

    def state_dict(self) -> dict[str, Any]:
        """The filled part as torch tensors (survives ``torch.load(weights_only=True)``)."""
        state: dict[str, Any] = {
            "capacity": self.capacity,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "size": self._size,
        }
        for name in _FIELDS:
            state[name] = torch.from_numpy(getattr(self, name)[: self._size].copy())
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        shape = (state["capacity"], state["obs_dim"], state["act_dim"])
        if shape != (self.capacity, self.obs_dim, self.act_dim):
            raise ValueError(
                f"rollout state has (capacity, obs_dim, act_dim) = {shape}, "
                f"this buffer {(self.capacity, self.obs_dim, self.act_dim)}"
            )
        self.reset()
        size = int(state["size"])
        for name in _FIELDS:
            array = getattr(self, name)
            array[:size] = np.asarray(state[name]).reshape(array[:size].shape)
        self._size = size


# ---------------------------------------------------------------------------
# Collecting a rollout from the runner's act / observe calls
# ---------------------------------------------------------------------------


class StochasticPolicy(Protocol):
    """What the collector needs of a policy (:class:`algos.common.policies.GaussianPolicy`)."""

    def sample(
        self, obs: torch.Tensor, *, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]: ...

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class _PendingStep:
    """What act() computed for the step observe() is about to receive."""

    obs: np.ndarray  # (obs_dim,)
    action: np.ndarray  # (act_dim,) unclipped sample
    log_prob: float


class RolloutCollector:
    """Fills a :class:`RolloutBuffer` from ``act`` / ``observe``; :attr:`ready` once it is full.

    ``act`` samples a ~ pi(.|s) with noise from ``generator`` and hands the
    environment clip(a, -1, 1) mapped onto the action box; the unclipped a
    and log pi(a|s) wait in a cache for ``observe``, which checks that its
    transition starts from the same observation. A deterministic ``act`` (the
    clipped mean) consumes no randomness and leaves the cache alone.
    """

    def __init__(
        self,
        *,
        policy: StochasticPolicy,
        value_reward: nn.Module,
        value_cost: nn.Module,
        action_scale: ActionScale,
        obs_dim: int,
        rollout_length: int,
        generator: torch.Generator,
    ) -> None:
        self.policy = policy
        self.value_reward = value_reward
        self.value_cost = value_cost
        self.action_scale = action_scale
        self.obs_dim = int(obs_dim)
        self.generator = generator
        self.buffer = RolloutBuffer(rollout_length, self.obs_dim, action_scale.act_dim)
        self.episode_costs: list[float] = []  # of the episodes finished in this rollout
        self.episode_lengths: list[int] = []
        self._pending: _PendingStep | None = None

    @property
    def ready(self) -> bool:
        return self.buffer.full

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        obs_tensor = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, self.obs_dim))
        with torch.no_grad():
            if deterministic:
                unit = self.policy.deterministic(obs_tensor)[0].numpy()
                return self.action_scale.to_env(np.clip(unit, -1.0, 1.0))
            action, log_prob = self.policy.sample(obs_tensor, generator=self.generator)
        sample = action[0].numpy().astype(np.float32)  # (act_dim,)
        self._pending = _PendingStep(
            obs=obs_tensor[0].numpy().copy(), action=sample, log_prob=float(log_prob[0])
        )
        return self.action_scale.to_env(np.clip(sample, -1.0, 1.0))

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        pending, self._pending = self._pending, None
        if pending is None:
            raise RuntimeError("observe() needs a stochastic act() on the same observation first")
        obs = np.asarray(transition.obs, dtype=np.float32).reshape(self.obs_dim)
        if not np.array_equal(obs, pending.obs):
            raise RuntimeError(
                "observe() got a transition that does not start from the observation "
                "passed to the last act()"
            )
        if self.buffer.full:
            raise RuntimeError("the rollout is full: update() must learn from it first")
        self.buffer.add(
            obs=obs,
            action=pending.action,
            reward=float(transition.reward),
            cost=float(transition.cost),
            log_prob=pending.log_prob,
            terminated=bool(transition.terminated),
            truncated=bool(transition.truncated),
            next_obs=np.asarray(transition.next_obs, dtype=np.float32).reshape(self.obs_dim),
        )
        for record in finished_episodes:
            self.episode_costs.append(float(record.episode_cost))
            self.episode_lengths.append(int(record.length))

    def finish(self, *, gamma: float, gae_lambda: float) -> RolloutData:
        """Evaluate V_r, V_c on the rollout (and on the next observations, for the
        bootstraps) and return its advantages and returns. Call :meth:`reset` after learning."""
        size = len(self.buffer)
        obs = torch.from_numpy(self.buffer.obs[:size].copy())  # (T, obs_dim)
        next_obs = torch.from_numpy(self.buffer.next_obs[:size].copy())  # (T, obs_dim)
        with torch.no_grad():
            self.buffer.set_values(
                value_reward=self.value_reward(obs).numpy(),
                value_cost=self.value_cost(obs).numpy(),
                bootstrap_value_reward=self.value_reward(next_obs).numpy(),
                bootstrap_value_cost=self.value_cost(next_obs).numpy(),
            )
        return self.buffer.compute(gamma=gamma, gae_lambda=gae_lambda)

    def mean_episode_cost(self) -> float | None:
        """The mean cost of the episodes that finished in this rollout; None if none did."""
        return float(np.mean(self.episode_costs)) if self.episode_costs else None

    def reset(self) -> None:
        self.buffer.reset()
        self.episode_costs.clear()
        self.episode_lengths.clear()

    def state_dict(self) -> dict[str, Any]:
        """The rollout so far and the sampling generator (checkpoints fall between steps,
        so there is no pending act to save)."""
        return {
            "buffer": self.buffer.state_dict(),
            "episode_costs": list(self.episode_costs),
            "episode_lengths": list(self.episode_lengths),
            "generator": torch_generator_state(self.generator),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.buffer.load_state_dict(state["buffer"])
        self.episode_costs = [float(value) for value in state["episode_costs"]]
        self.episode_lengths = [int(value) for value in state["episode_lengths"]]
        set_torch_generator_state(self.generator, state["generator"])
        self._pending = None


# ---------------------------------------------------------------------------
# Advantage transforms and mini-batches
# ---------------------------------------------------------------------------


def normalize(values: torch.Tensor, epsilon: float = 1e-8) -> torch.Tensor:
    """(x - mean) / (std + epsilon) over the whole tensor; a single value maps to 0."""
    if values.numel() < 2:
        return values - values.mean()
    return (values - values.mean()) / (values.std() + epsilon)


def center(values: torch.Tensor) -> torch.Tensor:
    """x - mean: removes the baseline but keeps the unit (used for cost advantages)."""
    return values - values.mean()


def minibatch_indices(size: int, batch_size: int, rng: np.random.Generator) -> Iterator[np.ndarray]:
    """A random permutation of range(size) cut into consecutive mini-batches.

    Every index appears exactly once per pass; the last batch is shorter when
    ``batch_size`` does not divide ``size``; a ``batch_size`` at or above
    ``size`` gives one full batch.
    """
    if size < 1 or batch_size < 1:
        raise ValueError(f"size and batch_size must be positive, got {size} and {batch_size}")
    permutation = rng.permutation(size)
    for start in range(0, size, batch_size):
        yield permutation[start : start + batch_size]
