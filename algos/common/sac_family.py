"""What SAC, DS-AHP-SAC, both SAC-Lagrangians and CVPO share (SPEC 4.1-4.3, 4.6).

Every off-policy learner has a member axis K (one seed is K = 1) and is trained
by :func:`suite.batched.train_seed_batched`. Here, once:

- the SAC config fields and their checks (:class:`SACConfig`);
- the loss maths of a reward twin and a cost twin, as pure functions that
  reduce over the last axis (the batch), so the same function serves (B,)
  inputs and (K, B) inputs: (4.1a)-(4.1d) and the twin aggregation;
- the per-member bookkeeping: the random streams a member draws in its order
  (:class:`MemberStreams`), the stacked mini-batch (:class:`MemberBatch`), the
  update schedule's lockstep check, and a finished member's final policy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from algos.common.buffers import DEFAULT_CAPACITY, Batch
from algos.common.networks import LOG_STD_MAX, LOG_STD_MIN, ActionScale, SquashedGaussianActor
from algos.common.seeding import derive_seed, load_streams_state, streams_state, torch_generator
from suite.errors import SuiteError
from suite.types import EpisodeRecord, Transition

TWIN_AGGREGATIONS = ("min", "mean", "max")

# ---------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SACConfig:
    """SAC settings; the defaults are SPEC 4's shared defaults unless marked [ours]."""

    actor_hidden: tuple[int, ...] = (128, 128)  # actor MLP widths
    critic_hidden: tuple[int, ...] = (64, 64)  # each Q network's MLP widths
    activation: str = "relu"  # hidden activation of every MLP [ours]
    actor_lr: float = 3e-4  # Adam learning rate of the actor
    critic_lr: float = 3e-4  # Adam learning rate of the twin critics
    alpha_lr: float = 3e-4  # Adam learning rate of log_alpha
    gamma: float = 0.99  # discount
    tau: float = 0.005  # polyak rate of the target critics (4.1e)
    batch_size: int = 256  # mini-batch size
    warmup_steps: int = 1000  # env steps of uniform random actions; learning starts after them
    update_every: int = 4  # env steps between gradient updates after the warm-up
    gradient_steps: int = 1  # gradient steps each time an update is due [ours]
    autotune_alpha: bool = True  # tune alpha by (4.1d); False holds it at initial_alpha
    initial_alpha: float = 1.0  # alpha at the start [ours, as Stable-Baselines3]
    target_entropy: float | None = None  # H_target; None means -|A|
    log_std_min: float = LOG_STD_MIN  # clamp of the actor's log-std [ours]
    log_std_max: float = LOG_STD_MAX
    buffer_capacity: int = DEFAULT_CAPACITY  # replay capacity (FIFO)

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("actor_lr", "critic_lr", "alpha_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("batch_size", "update_every", "gradient_steps", "buffer_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.buffer_capacity < self.batch_size:
            raise ValueError(
                f"buffer_capacity {self.buffer_capacity} is below batch_size {self.batch_size}"
            )
        if self.initial_alpha < 0 or (self.autotune_alpha and self.initial_alpha == 0):
            raise ValueError(
                f"initial_alpha must be > 0 (>= 0 with autotune_alpha=False), got {self.initial_alpha}"
            )
        if any(width < 1 for width in (*self.actor_hidden, *self.critic_hidden)):
            raise ValueError("hidden widths must be positive")


# ---------------------------------------------------------------------------
# Loss maths: pure functions; ... is any leading shape ((K,) for K members, or none),
# B the batch (the last axis, over which expectations are means), H the twin heads
# ---------------------------------------------------------------------------


def bellman_target(
    reward: torch.Tensor, done: torch.Tensor, next_value: torch.Tensor, *, gamma: float
) -> torch.Tensor:
    """y = reward + gamma * (1 - done) * next_value, all (..., B).

    ``done`` must be the terminated flag only: a truncated step bootstraps.
    """
    return reward + gamma * (1.0 - done) * next_value


def aggregate_twin(q1: torch.Tensor, q2: torch.Tensor, aggregation: str) -> torch.Tensor:
    """min, mean or max of a twin pair, elementwise (any shape)."""
    if aggregation == "min":
        return torch.minimum(q1, q2)
    if aggregation == "mean":
        return 0.5 * (q1 + q2)
    if aggregation == "max":
        return torch.maximum(q1, q2)
    raise ValueError(f"unknown aggregation {aggregation!r}; choose one of {TWIN_AGGREGATIONS}")


def soft_critic_target(
    reward: torch.Tensor,
    done: torch.Tensor,
    next_q1: torch.Tensor,
    next_q2: torch.Tensor,
    next_log_prob: torch.Tensor,
    *,
    gamma: float,
    alpha: float | torch.Tensor,
) -> torch.Tensor:
    """(4.1a) the clipped double-Q soft target y, (..., B).

    ``next_q1``/``next_q2`` are the target critics at (s', a') with a' ~ pi(.|s'),
    ``next_log_prob`` is log pi(a'|s'); all (..., B); ``alpha`` a float or (..., 1).
    Call it under ``torch.no_grad()``.
    """
    next_value = torch.minimum(next_q1, next_q2) - alpha * next_log_prob
    return bellman_target(reward, done, next_value, gamma=gamma)


def twin_critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(4.1b) sum over heads of MSE(Q^i, y): q (..., H, B), target (..., B) detached -> (...)."""
    return (q - target.unsqueeze(-2)).square().mean(dim=-1).sum(dim=-1)


def actor_loss(log_prob: torch.Tensor, q: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """(4.1c) E[alpha log pi(a~|s) - Q(s, a~)]: log_prob, q (..., B) (q already aggregated
    over the twin), alpha (..., 1) or a float -> (...)."""
    return (alpha * log_prob - q).mean(dim=-1)


def temperature_loss(
    log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float
) -> torch.Tensor:
    """(4.1d) E[-log_alpha (log pi + H_target)]: log_alpha (...), log_prob (..., B) detached.

    Its gradient in log_alpha is -(E[log pi] + H_target) = entropy - H_target:
    descent lowers alpha when the policy's entropy is above the target.
    """
    return -(log_alpha.unsqueeze(-1) * (log_prob + target_entropy)).mean(dim=-1)


def temperature_gradient(log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """d L_alpha / d log_alpha of (4.1d) in closed form, (...): it is linear in log_alpha,
    so its gradient needs no graph, which saves an autograd pass per step."""
    return -(log_prob + target_entropy).mean(dim=-1)


# ---------------------------------------------------------------------------
# Per-member bookkeeping
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class MemberBatch:
    """One mini-batch per member, stacked: float32 tensors with a leading member axis K."""

    obs: torch.Tensor  # (K, B, obs_dim)
    action: torch.Tensor  # (K, B, act_dim)
    reward: torch.Tensor  # (K, B)
    cost: torch.Tensor  # (K, B)
    next_obs: torch.Tensor  # (K, B, obs_dim)
    terminated: torch.Tensor  # (K, B)
    truncated: torch.Tensor  # (K, B)

    @property
    def done(self) -> torch.Tensor:
        """The bootstrap mask: terminated only (a truncated step bootstraps), (K, B)."""
        return self.terminated

    @classmethod
    def stack(cls, batches: Sequence[Batch]) -> MemberBatch:
        """Member k's batch is ``batches[k]`` (all of one size)."""
        if not batches:
            raise SuiteError("MemberBatch.stack needs at least one batch")
        return cls(
            obs=torch.stack([batch.obs for batch in batches]),
            action=torch.stack([batch.action for batch in batches]),
            reward=torch.stack([batch.reward for batch in batches]),
            cost=torch.stack([batch.cost for batch in batches]),
            next_obs=torch.stack([batch.next_obs for batch in batches]),
            terminated=torch.stack([batch.terminated for batch in batches]),
            truncated=torch.stack([batch.truncated for batch in batches]),
        )


@dataclass(frozen=True)
class MemberStreams:
    """A member's random streams, drawn from its rng by :func:`member_streams`."""

    network_seed: int
    act_generator: torch.Generator
    update_generator: torch.Generator
    sample_rng: np.random.Generator

    def state(self, rng: np.random.Generator) -> dict[str, Any]:
        """These streams and the member's own ``rng``, for a checkpoint (streams_state's keys)."""
        return streams_state(
            rng=rng,
            sample_rng=self.sample_rng,
            act_generator=self.act_generator,
            update_generator=self.update_generator,
        )

    def load_state(self, saved: dict[str, Any], rng: np.random.Generator) -> None:
        """Restore what :meth:`state` saved (``saved`` may hold other keys too)."""
        load_streams_state(
            saved,
            rng=rng,
            sample_rng=self.sample_rng,
            act_generator=self.act_generator,
            update_generator=self.update_generator,
        )


def member_streams(rng: np.random.Generator) -> MemberStreams:
    """A member's streams from its algorithm rng, always in this order: the network
    seed, the action-noise and update-noise generators, the replay-sampling stream
    (the warm-up's uniform actions come from ``rng`` itself)."""
    network_seed = derive_seed(rng)
    act_generator = torch_generator(derive_seed(rng))
    update_generator = torch_generator(derive_seed(rng))
    sample_rng = np.random.default_rng(derive_seed(rng))
    return MemberStreams(network_seed, act_generator, update_generator, sample_rng)


def lockstep_steps(pending: dict[int, int]) -> int:
    """The number of updates due, which lockstep makes the same for every active member."""
    counts = set(pending.values())
    if len(counts) > 1:
        raise SuiteError(f"seed-batched members fell out of lockstep: updates due {pending}")
    return counts.pop() if counts else 0


class DeterministicActorPolicy:
    """A finished member's final actor as an unbatched algorithm, for held-out evaluation.

    Acts with tanh of the mean, scaled to the env's box; it does not learn. Any
    squashed-Gaussian member (SAC, the SAC-Lagrangians, DS-AHP-SAC) can use it.
    """

    def __init__(self, actor: SquashedGaussianActor, action_scale: ActionScale) -> None:
        self.actor = actor
        self.action_scale = action_scale

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        if not deterministic:
            raise SuiteError("a member's final policy acts deterministically only")
        obs_tensor = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, -1))
        with torch.inference_mode():
            unit = self.actor.deterministic(obs_tensor)[0].numpy()
        return self.action_scale.to_env(unit)

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        raise SuiteError("a member's final policy does not learn")

    def update(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
