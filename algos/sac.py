"""Soft Actor-Critic (SAC), SPEC 4.1: the unconstrained reference. It ignores cost.

Haarnoja et al. (2018), "Soft Actor-Critic Algorithms and Applications": a
tanh-squashed Gaussian actor pi, twin critics Q^1, Q^2 with target copies,
clipped double-Q targets, and an auto-tuned temperature alpha. The labels
(4.1a)-(4.1e) are ours, under SPEC section 4.1; expectations are batch means
over a uniform replay mini-batch (s, a, r, s', done), done = terminated (a
truncated step is bootstrapped through):

    (4.1a) critic target   a' ~ pi(.|s'),
                           y = r + gamma * (1 - done) * (min_i Q_targ^i(s', a') - alpha * log pi(a'|s'))
    (4.1b) critic loss     L_Q = sum_i MSE(Q^i(s, a), y)
    (4.1c) actor loss      L_pi = E[alpha * log pi(a~|s) - min_i Q^i(s, a~)],
                           a~ = tanh(mean(s) + std(s) * noise), reparameterised
    (4.1d) temperature     L_alpha = E[-log_alpha * (log pi(a~|s) + H_target)],  H_target = -|A|
    (4.1e) target update   theta_targ <- (1 - tau) * theta_targ + tau * theta

One gradient step does (4.1a-b) on the critics, then (4.1c) on the actor
against the updated critics, then (4.1d), then (4.1e). Steps start after the
warm-up (uniform random actions) and come every ``update_every`` env steps.

The loss functions are module-level and pure so that DS-AHP-SAC (SPEC 4.2)
and SAC-Lagrangian (SPEC 4.3) can import them: a cost critic's target is
``bellman_target(cost, done, torch.minimum(q1, q2), gamma=gamma)`` (no
entropy term), and a penalised actor loss is ``actor_loss(...) + lam *
penalty.mean()``, since the expectation is linear.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch.nn import functional as F

from algos.common.buffers import DEFAULT_CAPACITY, ReplayBuffer
from algos.common.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    ActionScale,
    SquashedGaussianActor,
    TwinQ,
    frozen_parameters,
    gradient_steps_due,
    optimizer_step,
    parameter_list,
    soft_update,
    target_copy,
)
from algos.common.seeding import (
    derive_seed,
    load_streams_state,
    streams_state,
    torch_generator,
    torch_seeded,
)
from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition

# ---------------------------------------------------------------------------
# Loss maths (pure functions on tensors; shapes: B = batch size)
# ---------------------------------------------------------------------------


def bellman_target(
    reward: torch.Tensor, done: torch.Tensor, next_value: torch.Tensor, *, gamma: float
) -> torch.Tensor:
    """y = reward + gamma * (1 - done) * next_value, all (B,).

    ``done`` must be the terminated flag only: a truncated step bootstraps.
    """
    return reward + gamma * (1.0 - done) * next_value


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
    """(4.1a) the clipped double-Q soft target y, (B,).

    ``next_q1``/``next_q2`` are the target critics at (s', a') with a' ~ pi(.|s'),
    ``next_log_prob`` is log pi(a'|s'); all (B,). Call it under ``torch.no_grad()``.
    """
    next_value = torch.minimum(next_q1, next_q2) - alpha * next_log_prob  # (B,)
    return bellman_target(reward, done, next_value, gamma=gamma)


def critic_loss(q1: torch.Tensor, q2: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(4.1b) MSE(Q^1, y) + MSE(Q^2, y); ``q1``, ``q2``, ``target`` (B,), ``target`` detached."""
    return F.mse_loss(q1, target) + F.mse_loss(q2, target)


def actor_loss(
    log_prob: torch.Tensor,
    q1: torch.Tensor,
    q2: torch.Tensor,
    alpha: float | torch.Tensor,
) -> torch.Tensor:
    """(4.1c) E[alpha * log pi(a~|s) - min_i Q^i(s, a~)] for reparameterised a~; inputs (B,)."""
    return (alpha * log_prob - torch.minimum(q1, q2)).mean()


def temperature_loss(
    log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float
) -> torch.Tensor:
    """(4.1d) E[-log_alpha * (log pi + H_target)]; ``log_prob`` (B,) detached.

    Its gradient in log_alpha is -(E[log pi] + H_target) = entropy - H_target:
    descent lowers alpha when the policy's entropy is above the target and
    raises it when below.
    """
    return -(log_alpha * (log_prob + target_entropy)).mean()


class Temperature:
    """The entropy temperature alpha = exp(log_alpha), tuned by (4.1d) or held fixed.

    Shared by the SAC family (SAC, DS-AHP-SAC, SAC-Lagrangian).
    """

    def __init__(
        self, *, initial_alpha: float, target_entropy: float, lr: float, autotune: bool
    ) -> None:
        # log(0) = -inf gives alpha = 0 exactly (allowed only when fixed).
        log_alpha = math.log(initial_alpha) if initial_alpha > 0 else -math.inf
        self.log_alpha = torch.tensor(log_alpha, dtype=torch.float32, requires_grad=autotune)
        self.target_entropy = float(target_entropy)
        self.autotune = bool(autotune)
        self.optimizer = torch.optim.Adam([self.log_alpha], lr=lr) if autotune else None

    @property
    def alpha(self) -> torch.Tensor:
        """alpha as a detached scalar tensor."""
        return self.log_alpha.detach().exp()

    def update(self, log_prob: torch.Tensor) -> float | None:
        """One step of (4.1d) on a batch of log pi (B,); returns the loss, or None if fixed."""
        if self.optimizer is None:
            return None
        loss = temperature_loss(self.log_alpha, log_prob.detach(), self.target_entropy)
        optimizer_step(self.optimizer, loss)
        return float(loss.item())

    def state_dict(self) -> dict[str, Any]:
        optimizer = None if self.optimizer is None else self.optimizer.state_dict()
        return copy.deepcopy({"log_alpha": self.log_alpha.detach(), "optimizer": optimizer})

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        if self.optimizer is not None:
            self.optimizer.load_state_dict(state["optimizer"])


# ---------------------------------------------------------------------------
# The algorithm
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


class SAC:
    """Soft Actor-Critic (SPEC 4.1), driven by :func:`suite.rollout.train`."""

    Config = SACConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: SACConfig,
        rng: np.random.Generator,
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box):
            raise SuiteError(f"SAC needs a Box observation space, got {observation_space!r}")
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim

        # Every random stream fans out from ``rng``: warm-up actions use it
        # directly; networks, action noise, update noise and replay sampling
        # get seeds drawn from it here, once.
        self._rng = rng
        network_seed = derive_seed(rng)
        self._act_generator = torch_generator(derive_seed(rng))
        self._update_generator = torch_generator(derive_seed(rng))
        self._sample_rng = np.random.default_rng(derive_seed(rng))

        with torch_seeded(network_seed):
            self.actor = SquashedGaussianActor(
                self.obs_dim,
                self.act_dim,
                config.actor_hidden,
                config.activation,
                config.log_std_min,
                config.log_std_max,
            )
            self.critic = TwinQ(self.obs_dim, self.act_dim, config.critic_hidden, config.activation)
        self.critic_target = target_copy(self.critic)
        # Listed once for every gradient step's freeze and polyak update (see
        # networks.Parameters); load_state_dict copies into these same tensors.
        self._critic_parameters = parameter_list(self.critic)
        self._critic_target_parameters = parameter_list(self.critic_target)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        target_entropy = (
            -float(self.act_dim) if config.target_entropy is None else config.target_entropy
        )
        self.temperature = Temperature(
            initial_alpha=config.initial_alpha,
            target_entropy=target_entropy,
            lr=config.alpha_lr,
            autotune=config.autotune_alpha,
        )
        self.buffer = ReplayBuffer(self.obs_dim, self.act_dim, config.buffer_capacity)

        self.env_steps = 0  # transitions observed
        self.episodes_done = 0  # finished episodes observed
        self.gradient_updates = 0  # gradient steps taken
        self._pending_updates = 0  # gradient steps due at the next update()

    # -- the Algorithm protocol ------------------------------------------------

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        """An env action: tanh(mean) if ``deterministic``, uniform during warm-up, else pi(.|s)."""
        # inference_mode, not no_grad: acting never needs autograd's bookkeeping.
        if deterministic:
            with torch.inference_mode():
                unit = self.actor.deterministic(self._obs_tensor(obs))[0].numpy()
        elif self.env_steps < self.config.warmup_steps:
            unit = self._rng.uniform(-1.0, 1.0, size=self.act_dim)
        else:
            with torch.inference_mode():
                action = self.actor.sample_action(
                    self._obs_tensor(obs), generator=self._act_generator
                )
            unit = action[0].numpy()
        return self.action_scale.to_env(unit)

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        """Store the transition (action in the unit box) and schedule updates."""
        transition = self.action_scale.unit_transition(transition)
        self.buffer.add(transition)
        self.env_steps += 1
        self.episodes_done += len(finished_episodes)
        self._pending_updates += gradient_steps_due(self.env_steps, self.config)

    def update(self) -> dict[str, float]:
        """Take the gradient steps that are due; their mean diagnostics, or {} if none."""
        steps, self._pending_updates = self._pending_updates, 0
        if steps == 0 or len(self.buffer) < self.config.batch_size:
            return {}
        totals: dict[str, float] = {}
        for _ in range(steps):
            for key, value in self._gradient_step().items():
                totals[key] = totals.get(key, 0.0) + value
        return {key: value / steps for key, value in totals.items()}

    # -- learning ----------------------------------------------------------------

    def _gradient_step(self) -> dict[str, float]:
        config = self.config
        batch = self.buffer.sample(config.batch_size, self._sample_rng)
        alpha = self.temperature.alpha  # () detached, fixed for this step

        # (4.1a-b) critics
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(
                batch.next_obs, generator=self._update_generator
            )  # (B, act_dim), (B,)
            next_q1, next_q2 = self.critic_target(batch.next_obs, next_action)  # (B,) each
            target = soft_critic_target(
                batch.reward,
                batch.done,
                next_q1,
                next_q2,
                next_log_prob,
                gamma=config.gamma,
                alpha=alpha,
            )  # (B,)
        q1, q2 = self.critic(batch.obs, batch.action)  # (B,) each
        loss_critic = critic_loss(q1, q2, target)
        optimizer_step(self.critic_optimizer, loss_critic)

        # (4.1c) actor, through the updated critics (their weights frozen here)
        with frozen_parameters(self._critic_parameters):
            action, log_prob = self.actor.sample(batch.obs, generator=self._update_generator)
            q1_pi, q2_pi = self.critic(batch.obs, action)  # (B,) each
            loss_actor = actor_loss(log_prob, q1_pi, q2_pi, alpha)
            optimizer_step(self.actor_optimizer, loss_actor)

        # (4.1d) temperature, (4.1e) targets
        loss_alpha = self.temperature.update(log_prob)
        soft_update(self._critic_target_parameters, self._critic_parameters, config.tau)
        self.gradient_updates += 1

        diagnostics = {
            "critic_loss": float(loss_critic.item()),
            "actor_loss": float(loss_actor.item()),
            "alpha": float(alpha.item()),
            "entropy": float(-log_prob.detach().mean().item()),
            "q_mean": float(0.5 * (q1.detach().mean() + q2.detach().mean()).item()),
        }
        if loss_alpha is not None:
            diagnostics["alpha_loss"] = loss_alpha
        return diagnostics

    def _obs_tensor(self, obs: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, self.obs_dim))

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training identically, as a deep copy.

        Holds only tensors, plain containers and numbers, so it survives
        ``torch.save`` / ``torch.load(..., weights_only=True)``.
        """
        return copy.deepcopy(
            {
                "actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(),
                "temperature": self.temperature.state_dict(),
                "buffer": self.buffer.state_dict(),
                "counters": {
                    "env_steps": self.env_steps,
                    "episodes_done": self.episodes_done,
                    "gradient_updates": self.gradient_updates,
                    "pending_updates": self._pending_updates,
                },
                **streams_state(
                    rng=self._rng,
                    sample_rng=self._sample_rng,
                    act_generator=self._act_generator,
                    update_generator=self._update_generator,
                ),
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces and config)."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.temperature.load_state_dict(state["temperature"])
        self.buffer.load_state_dict(state["buffer"])
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.episodes_done = int(counters["episodes_done"])
        self.gradient_updates = int(counters["gradient_updates"])
        self._pending_updates = int(counters["pending_updates"])
        load_streams_state(
            state,
            rng=self._rng,
            sample_rng=self._sample_rng,
            act_generator=self._act_generator,
            update_generator=self._update_generator,
        )
