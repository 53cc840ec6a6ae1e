"""What SAC, DS-AHP-SAC, both SAC-Lagrangians and CVPO share (SPEC 4.1-4.3, 4.6).

Every off-policy learner has a member axis K (one seed is K = 1) and is trained
by :func:`suite.batched.train_seed_batched`. Here, once:

- the SAC config fields and their checks (:class:`SACConfig`);
- the loss maths of a reward twin and a cost twin, as pure functions that
  reduce over the last axis (the batch), so the same function serves (B,)
  inputs and (K, B) inputs: (4.1a)-(4.1d) and the twin aggregation;
- what a member is made of: the random streams it draws in its order
  (:class:`MemberStreams`), the stacked mini-batch (:class:`MemberBatch`), the
  update schedule's lockstep check, and a finished member's final policy
  (the bookkeeping over them: :mod:`algos.common.members`);
- the trained tensors of SAC, DS-AHP-SAC and both SAC-Lagrangians, their
  optimiser steps and their state (:class:`SACFamilyLearner`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from algos.common.buffers import DEFAULT_CAPACITY, Batch
from algos.common.ensemble import BatchedQEnsemble, BatchedSquashedGaussianActor, build_members
from algos.common.flat import FlatParameters, flat_adam, flat_polyak_
from algos.common.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    ActionScale,
    SquashedGaussianActor,
    TwinQ,
    check_activation,
    target_copy,
)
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
    log_std_max: float = LOG_STD_MAX  # its upper clamp
    buffer_capacity: int = DEFAULT_CAPACITY  # replay capacity (FIFO)

    def __post_init__(self) -> None:
        check_activation(self.activation)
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
            unit = self.unit_action(obs_tensor)
        return self.action_scale.to_env(unit)

    def unit_action(self, obs: torch.Tensor) -> np.ndarray:
        """(1, obs_dim) -> (act_dim,) the deterministic action in the unit box: tanh(mean)."""
        return self.actor.deterministic(obs)[0].numpy()

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        raise SuiteError("a member's final policy does not learn")

    def update(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])

    # suite.types.PolicyState: the actor is all that acting needs.
    def policy_state(self) -> dict[str, Any]:
        return {"actor": copy.deepcopy(self.actor.state_dict())}

    def load_policy_state(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])


# ---------------------------------------------------------------------------
# The learner's trained tensors
# ---------------------------------------------------------------------------


class SACFamilyLearner:
    """What every SAC-family learner (SAC, DS-AHP-SAC, both SAC-Lagrangians) holds for
    its K members: a squashed-Gaussian actor, a critic ensemble of ``twins`` twin Qs
    per member (heads 2 t, 2 t + 1 for twin t) and its target copy, and log alpha
    (K,); each group one flat buffer with its fused Adam (:mod:`algos.common.flat`).

    Member k's actor, then its twins in order, are initialised under
    ``torch_seeded`` from ``network_seeds[k]``; it draws its update noise from
    ``update_generators[k]``. A subclass writes the gradient step of its losses
    with :meth:`critic_step`, :meth:`actor_step`, :meth:`temperature_step` and
    :meth:`update_target`.
    """

    def __init__(
        self,
        *,
        obs_dim: int,
        act_dim: int,
        config: SACConfig,
        network_seeds: Sequence[int],
        update_generators: Sequence[torch.Generator] | None,
        twins: int,
    ) -> None:
        if not network_seeds or (
            update_generators is not None and len(network_seeds) != len(update_generators)
        ):
            raise SuiteError(
                "a learner needs at least one member: one network seed (and one generator) each"
            )
        self.config = config
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.members = len(network_seeds)
        # None: the caller draws the step's noise and passes it in (DS-AHP-SAC).
        self.update_generators = None if update_generators is None else list(update_generators)

        def build() -> tuple[SquashedGaussianActor, list[TwinQ]]:
            actor = SquashedGaussianActor(
                obs_dim, act_dim, config.actor_hidden, config.activation,
                config.log_std_min, config.log_std_max,
            )
            return actor, [
                TwinQ(obs_dim, act_dim, config.critic_hidden, config.activation)
                for _ in range(twins)
            ]

        built = build_members(network_seeds, build)
        self.actor = BatchedSquashedGaussianActor.from_actors([actor for actor, _ in built])
        self.critic = BatchedQEnsemble.from_twin_qs(
            [member_twins for _, member_twins in built],
            obs_dim=obs_dim, act_dim=act_dim, activation=config.activation,
        )
        self.critic_target = target_copy(self.critic)
        self._critic_parameters = list(self.critic.parameters())
        # alpha_k = exp(log_alpha[k]), (K,).
        initial = math.log(config.initial_alpha) if config.initial_alpha > 0 else -math.inf
        self.log_alpha = torch.full(
            (self.members,), initial, dtype=torch.float32, requires_grad=config.autotune_alpha
        )
        # Adam is elementwise, so over the stacked members it is K independent Adams.
        self._actor_flat = FlatParameters(self.actor.parameters())
        self._critic_flat = FlatParameters(self._critic_parameters)
        self._target_flat = FlatParameters(self.critic_target.parameters(), gradients=False)
        self._alpha_flat = FlatParameters([self.log_alpha]) if config.autotune_alpha else None
        self.actor_optimizer = flat_adam((self._actor_flat, config.actor_lr))
        self.critic_optimizer = flat_adam((self._critic_flat, config.critic_lr))
        self.alpha_optimizer = (
            None if self._alpha_flat is None else flat_adam((self._alpha_flat, config.alpha_lr))
        )
        self.target_entropy = (
            -float(act_dim) if config.target_entropy is None else float(config.target_entropy)
        )
        self.gradient_updates = 0

    @classmethod
    def from_rngs(
        cls, *, obs_dim: int, act_dim: int, config: SACConfig, rngs: Sequence[np.random.Generator]
    ) -> tuple[Any, list[MemberStreams]]:
        """A learner whose member k is built from ``rngs[k]``, and the members' streams."""
        streams = [member_streams(rng) for rng in rngs]
        learner = cls(
            obs_dim=obs_dim,
            act_dim=act_dim,
            config=config,
            network_seeds=[stream.network_seed for stream in streams],
            update_generators=[stream.update_generator for stream in streams],
        )
        return learner, streams

    @property
    def autotune_alpha(self) -> bool:
        return self.alpha_optimizer is not None

    @property
    def alpha(self) -> torch.Tensor:
        """alpha per member, detached, (K,)."""
        return self.log_alpha.detach().exp()

    def critic_step(self, loss: torch.Tensor) -> None:
        """Zero the critics' gradients, backpropagate ``loss`` (K,) summed, step their Adam."""
        self._critic_flat.zero_grad()
        loss.sum().backward()
        self.critic_optimizer.step()

    def actor_step(self, loss: torch.Tensor) -> None:
        """The same for the actor; call it with the critics frozen
        (``frozen_parameters(self._critic_parameters)``)."""
        self._actor_flat.zero_grad()
        loss.sum().backward()
        self.actor_optimizer.step()

    def temperature_step(self, log_prob: torch.Tensor) -> torch.Tensor | None:
        """(4.1d) alpha by its closed-form gradient at ``log_prob`` (K, B), detached;
        the loss before the step (K,), or None when alpha is fixed."""
        if self.alpha_optimizer is None:
            return None
        loss = temperature_loss(self.log_alpha.detach(), log_prob, self.target_entropy)
        self.log_alpha.grad.copy_(temperature_gradient(log_prob, self.target_entropy))
        self.alpha_optimizer.step()
        return loss

    def update_target(self) -> None:
        """(4.1e) the target critics' polyak step."""
        flat_polyak_(self._target_flat, self._critic_flat, self.config.tau)

    def end_step(self, log_prob: torch.Tensor) -> dict[str, torch.Tensor]:
        """The end of a gradient step, after the actor's: alpha (4.1d) at the actor's
        ``log_prob`` (K, B), then the targets (4.1e). Diagnostics, (K,) each: the
        entropy, and alpha's loss before its step where alpha learns."""
        log_prob = log_prob.detach()
        diagnostics = {}
        alpha_loss = self.temperature_step(log_prob)
        if alpha_loss is not None:
            diagnostics["alpha_loss"] = alpha_loss
        self.update_target()
        self.gradient_updates += 1
        diagnostics["entropy"] = -log_prob.mean(dim=-1)
        return diagnostics

    def networks_state(self) -> dict[str, Any]:
        """The trained tensors and optimiser states (not copied)."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "log_alpha": self.log_alpha.detach(),
            "alpha_optimizer": (
                None if self.alpha_optimizer is None else self.alpha_optimizer.state_dict()
            ),
            "gradient_updates": self.gradient_updates,
        }

    def load_networks_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`networks_state` gave."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        if self.alpha_optimizer is not None:
            self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        self.gradient_updates = int(state["gradient_updates"])
