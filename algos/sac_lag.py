"""SAC-Lagrangian, SPEC 4.3: SAC under a cost constraint, with a Lagrange multiplier.

The constrained MDP of SPEC 1, max_pi J_r(pi) subject to J_c(pi) <= d, as the
saddle point max_pi min_{lam >= 0} J_r(pi) - lam (J_c(pi) - d): SAC (SPEC 4.1,
:mod:`algos.sac`) on the policy side and projected gradient ascent on lam.
Two forms, chosen by ``critic`` (both on the leaderboard):

``sac-lag``, ``critic="separate-cost-critic"`` (the common form, with a cost
critic of its own as in OmniSafe's SACLag, here a twin like the reward's): a twin
reward critic Q_r^1, Q_r^2 and a twin cost critic Q_c^1, Q_c^2, each pair with
its own target copy. The labels (4.3a)-(4.3g) are ours, under SPEC section 4.3;
done = terminated (a truncated step is bootstrapped through, by both critics),
expectations are batch means over a uniform replay mini-batch, a' ~ pi(.|s'),
a~ ~ pi(.|s) reparameterised:

    (4.3a) reward target   y_r = r + gamma (1 - done) (min_i Q_r_targ^i(s', a') - alpha log pi(a'|s'))
    (4.3b) cost target     y_c = c + gamma (1 - done) agg_i Q_c_targ^i(s', a')          (no entropy term)
    (4.3c) critic losses   L_r = sum_i MSE(Q_r^i, y_r),  L_c = sum_i MSE(Q_c^i, y_c)
    (4.3d) actor loss      L_pi = E[alpha log pi(a~|s) - min_i Q_r^i(s, a~) + lam agg_i Q_c^i(s, a~)]
    (4.3e) temperature     (4.1d), H_target = -|A|; targets polyak, tau, each pair separately (4.1e)

``sac-lag-single``, ``critic="penalised-reward"`` (the study's form): one twin
critic on the penalised reward, and SAC's actor loss on it:

    (4.3f) penalised target y = (r - lam c) + gamma (1 - done) (min_i Q_targ^i(s', a') - alpha log pi(a'|s'))
           critic loss      L_Q = sum_i MSE(Q^i, y);  actor loss (4.1c) on Q

The multiplier, the same in both forms (:mod:`algos.common.lagrange`):

    (4.3g) lam <- clip(lam + lr (J_c - d), 0, lam_max),  lr = 0.01, lam_max = 1.5,
           d = ``task.cost_limit`` = 0.30 per step

**[ours]** J_c, the "average cost", is the cost rate of each finished episode
(its cost / its length, the unit of the per-step limit d): one multiplier step
per finished episode (``multiplier_cost="episode"``); ``"batch"`` steps it
after every gradient step on the mini-batch's mean cost instead. This is the
rule and these are the settings of DS-AHP-SAC's ``no-ds`` ablation (SPEC 4.2:
"the critic, multiplier and settings of sac-lag-single"), and the shared
pieces are imported from :mod:`algos.ds_ahp_sac` rather than written twice
(``penalised_reward``, the cost target (4.3b) = (4.2b), the actor loss (4.3d) =
(4.2d) with lam in place of lambda_t). A gradient step uses the multiplier's
value at its start, for the critic target and the actor alike.

agg is ``cost_aggregation``, for (4.3b) and (4.3d) alike, so the actor is scored
by the statistic its critic was trained to estimate. **[ours]** The default
is "max": the actor *minimises* lam Q_c, so errors in Q_c are exploited
downwards (the mirror image of the over-estimation that clipped double-Q's
min corrects in Q_r), and the max of the twin is the pessimistic, safe-side
estimate. "min" is the study's choice for its safety stream (SPEC 4.2; the
``cost-min`` variant of ``sac-lag``) and "mean" sits between.

One gradient step does (4.3c) (or 4.3f) on the critics, then (4.3d) (or
4.1c) on the actor against the updated critics, then the temperature, then
the targets. Steps start after the warm-up (uniform random actions) and come
every ``update_every`` env steps, as in SAC.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from algos.common.buffers import DEFAULT_CAPACITY, Batch, ReplayBuffer
from algos.common.lagrange import LagrangeMultiplier
from algos.common.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    ActionScale,
    SquashedGaussianActor,
    TwinQ,
    frozen_parameters,
    gradient_steps_due,
    optimizer_step,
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
from algos.ds_ahp_sac import (
    dual_stream_actor_loss,
    penalised_reward,
    safety_target,
)
from algos.sac import SACConfig, Temperature, actor_loss, critic_loss, soft_critic_target
from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition

CRITIC_MODES = ("separate-cost-critic", "penalised-reward")
COST_AGGREGATIONS = ("min", "mean", "max")
MULTIPLIER_COSTS = ("episode", "batch")

# ---------------------------------------------------------------------------
# Loss maths (pure functions on tensors; shapes: B = batch size)
# ---------------------------------------------------------------------------


def cost_target(
    cost: torch.Tensor,
    done: torch.Tensor,
    next_cost_q1: torch.Tensor,
    next_cost_q2: torch.Tensor,
    *,
    gamma: float,
    aggregation: str = "max",
) -> torch.Tensor:
    """(4.3b) y_c = c + gamma (1 - done) agg(Q_c_targ^1, Q_c_targ^2)(s', a'); no entropy term.

    All (B,); ``done`` is the terminated flag only. The same expression as
    DS-AHP-SAC's safety target (4.2b), which computes it. Call under no_grad.
    """
    return safety_target(
        cost, done, next_cost_q1, next_cost_q2, gamma=gamma, aggregation=aggregation
    )


def penalised_target(
    reward: torch.Tensor,
    cost: torch.Tensor,
    done: torch.Tensor,
    next_q1: torch.Tensor,
    next_q2: torch.Tensor,
    next_log_prob: torch.Tensor,
    *,
    gamma: float,
    alpha: float | torch.Tensor,
    lam: float,
) -> torch.Tensor:
    """(4.3f) SAC's soft clipped double-Q target (4.1a) on the penalised reward r - lam c; (B,).

    The target of DS-AHP-SAC's ``no-ds`` single stream, built from the same
    two functions. Call under no_grad.
    """
    return soft_critic_target(
        penalised_reward(reward, cost, lam),
        done,
        next_q1,
        next_q2,
        next_log_prob,
        gamma=gamma,
        alpha=alpha,
    )


def lagrangian_actor_loss(
    log_prob: torch.Tensor,
    q1: torch.Tensor,
    q2: torch.Tensor,
    cost_q1: torch.Tensor,
    cost_q2: torch.Tensor,
    *,
    alpha: float | torch.Tensor,
    lam: float,
    aggregation: str = "max",
) -> torch.Tensor:
    """(4.3d) E[alpha log pi - min(Q_r^1, Q_r^2) + lam agg(Q_c^1, Q_c^2)] at a~; inputs (B,).

    SAC's actor loss (4.1c) plus lam times the mean aggregated cost value: the
    expression of DS-AHP-SAC's (4.2d), with the Lagrange multiplier as the weight.
    """
    return dual_stream_actor_loss(
        log_prob, q1, q2, cost_q1, cost_q2, alpha=alpha, lam=lam, aggregation=aggregation
    )


def episode_cost_rate(record: EpisodeRecord) -> float:
    """(4.3g)'s J_c for one finished episode: its cost per step (cost / length), as the limit."""
    return record.episode_cost / max(record.length, 1)


@dataclass(frozen=True)
class CriticLosses:
    """The critic losses of one mini-batch and the diagnostics they give."""

    reward: torch.Tensor  # () L_r of (4.3c), or L_Q of (4.3f) on the penalised reward
    cost: torch.Tensor | None  # () L_c of (4.3c); None with the penalised-reward critic
    q_mean: float  # mean of Q^1, Q^2 over the batch
    q_cost_mean: float | None  # mean of Q_c^1, Q_c^2; None with the penalised-reward critic


# ---------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------

_SAC_FIELDS = tuple(field.name for field in dataclasses.fields(SACConfig))


@dataclass(frozen=True)
class SACLagrangianConfig:
    """SAC-Lagrangian settings. Defaults: SPEC 4's shared defaults and SPEC 4.3, unless [ours].

    This is ``sac-lag`` (``critic="separate-cost-critic"``);
    :class:`SACLagrangianSingleConfig` is ``sac-lag-single``, the same fields
    with ``critic="penalised-reward"``.
    """

    # -- the SAC family (SPEC 4, shared defaults; same meaning as in SACConfig) --
    actor_hidden: tuple[int, ...] = (128, 128)  # actor MLP widths
    critic_hidden: tuple[int, ...] = (64, 64)  # each Q network's MLP widths (reward and cost)
    activation: str = "relu"  # hidden activation of every MLP [ours]
    actor_lr: float = 3e-4  # Adam learning rate of the actor
    critic_lr: float = 3e-4  # Adam learning rate of the reward and the cost critics
    alpha_lr: float = 3e-4  # Adam learning rate of log_alpha
    gamma: float = 0.99  # discount, of the reward and the cost critics
    tau: float = 0.005  # polyak rate of both critics' targets (4.3e)
    batch_size: int = 256  # mini-batch size
    warmup_steps: int = 1000  # env steps of uniform random actions before learning
    update_every: int = 4  # env steps between gradient updates after the warm-up
    gradient_steps: int = 1  # gradient steps each time an update is due [ours]
    autotune_alpha: bool = True  # (4.3e); False holds alpha at initial_alpha
    initial_alpha: float = 1.0  # [ours, as SAC]
    target_entropy: float | None = None  # H_target; None means -|A|
    log_std_min: float = LOG_STD_MIN  # clamp of the actor's log-std [ours]
    log_std_max: float = LOG_STD_MAX
    buffer_capacity: int = DEFAULT_CAPACITY  # replay capacity (FIFO), 5e5

    # -- the critic (4.3a-f) --
    critic: str = "separate-cost-critic"  # "separate-cost-critic" (sac-lag) | "penalised-reward"
    cost_aggregation: str = "max"  # agg of (4.3b) and (4.3d): "min" | "mean" | "max" [ours]

    # -- the Lagrange multiplier (4.3g); the settings of DS-AHP-SAC's no-ds --
    multiplier_init: float = 0.0  # lam at the start [ours]
    multiplier_lr: float = 0.01  # SPEC 4.3
    multiplier_max: float = 1.5  # lam clipped to [0, multiplier_max], SPEC 4.3
    multiplier_cost: str = "episode"  # J_c: "episode" (cost rate per episode) | "batch" [ours]

    def __post_init__(self) -> None:
        # The SAC-family fields follow SACConfig's rules, so the rules live in one place.
        SACConfig(**{name: getattr(self, name) for name in _SAC_FIELDS})
        for name, allowed in (
            ("critic", CRITIC_MODES),
            ("cost_aggregation", COST_AGGREGATIONS),
            ("multiplier_cost", MULTIPLIER_COSTS),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )
        if not self.multiplier_lr > 0:
            raise ValueError(f"multiplier_lr must be positive, got {self.multiplier_lr}")
        if not 0.0 <= self.multiplier_init <= self.multiplier_max:
            raise ValueError(
                f"need 0 <= multiplier_init <= multiplier_max, got {self.multiplier_init} "
                f"and {self.multiplier_max}"
            )

    @property
    def separate_cost_critic(self) -> bool:
        return self.critic == "separate-cost-critic"


@dataclass(frozen=True)
class SACLagrangianSingleConfig(SACLagrangianConfig):
    """``sac-lag-single``: :class:`SACLagrangianConfig` with the penalised-reward critic (4.3f).

    A separate class only so that the registry's id ``sac-lag-single`` has
    its own defaults; ``cost_aggregation`` is unused by this critic.
    """

    critic: str = "penalised-reward"


# ---------------------------------------------------------------------------
# The algorithm
# ---------------------------------------------------------------------------


class SACLagrangian:
    """SAC-Lagrangian (SPEC 4.3), either form by ``config.critic``; run by ``suite.rollout``."""

    Config = SACLagrangianConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: SACLagrangianConfig,
        rng: np.random.Generator,
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box):
            raise SuiteError(
                f"SAC-Lagrangian needs a Box observation space, got {observation_space!r}"
            )
        if not isinstance(config, SACLagrangianConfig):
            raise SuiteError(
                f"SAC-Lagrangian needs a SACLagrangianConfig, got {type(config).__name__}"
            )
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim

        # Every random stream fans out from ``rng``, as in SAC: warm-up actions
        # use it directly; networks, action noise, update noise and replay
        # sampling get seeds drawn from it here, once.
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
            # The reward critic (on r - lam c in the penalised form), then the cost critic.
            self.critic = TwinQ(self.obs_dim, self.act_dim, config.critic_hidden, config.activation)
            self.cost_critic = (
                TwinQ(self.obs_dim, self.act_dim, config.critic_hidden, config.activation)
                if config.separate_cost_critic
                else None
            )
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = (
            None if self.cost_critic is None else target_copy(self.cost_critic)
        )
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        self.cost_critic_optimizer = (
            None
            if self.cost_critic is None
            else torch.optim.Adam(self.cost_critic.parameters(), lr=config.critic_lr)
        )
        target_entropy = (
            -float(self.act_dim) if config.target_entropy is None else config.target_entropy
        )
        self.temperature = Temperature(
            initial_alpha=config.initial_alpha,
            target_entropy=target_entropy,
            lr=config.alpha_lr,
            autotune=config.autotune_alpha,
        )
        self.multiplier = LagrangeMultiplier(
            cost_limit=task.cost_limit,
            initial_value=config.multiplier_init,
            lr=config.multiplier_lr,
            lower=0.0,
            upper=config.multiplier_max,
        )
        self.buffer = ReplayBuffer(self.obs_dim, self.act_dim, config.buffer_capacity)

        self.env_steps = 0  # transitions observed
        self.episodes_done = 0  # finished episodes observed
        self.gradient_updates = 0  # gradient steps taken
        self.average_cost: float | None = None  # the last J_c given to the multiplier (4.3g)
        self._pending_updates = 0  # gradient steps due at the next update()

    @property
    def lam(self) -> float:
        """The Lagrange multiplier's current value."""
        return self.multiplier.value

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
        """Store the transition (action in the unit box), step the multiplier, schedule updates.

        With ``multiplier_cost="episode"`` each finished episode's cost rate
        steps the multiplier once (4.3g), warm-up episodes included.
        """
        transition = self.action_scale.unit_transition(transition)
        self.buffer.add(transition)
        self.env_steps += 1
        self.episodes_done += len(finished_episodes)
        if self.config.multiplier_cost == "episode":
            for record in finished_episodes:
                self._step_multiplier(episode_cost_rate(record))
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

    def critic_losses(
        self, batch: Batch, *, alpha: torch.Tensor | float, lam: float
    ) -> CriticLosses:
        """(4.3a-c), or (4.3f) with the penalised-reward critic, on ``batch``; with their graphs.

        The targets come from the target critics and one a' ~ pi(.|s'), shared
        by both critics, under no_grad: L_r reaches only the reward critic's
        parameters and L_c only the cost critic's.
        """
        config = self.config
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(
                batch.next_obs, generator=self._update_generator
            )  # (B, act_dim), (B,)
            next_q1, next_q2 = self.critic_target(batch.next_obs, next_action)  # (B,) each
            if self.cost_critic is None:  # (4.3f)
                target = penalised_target(
                    batch.reward,
                    batch.cost,
                    batch.done,
                    next_q1,
                    next_q2,
                    next_log_prob,
                    gamma=config.gamma,
                    alpha=alpha,
                    lam=lam,
                )  # (B,)
            else:  # (4.3a)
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
        reward_loss = critic_loss(q1, q2, target)
        q_mean = float(0.5 * (q1.detach().mean() + q2.detach().mean()))
        if self.cost_critic is None:
            return CriticLosses(reward_loss, None, q_mean, None)

        with torch.no_grad():  # (4.3b)
            next_cost_q1, next_cost_q2 = self.cost_critic_target(batch.next_obs, next_action)
            target_cost = cost_target(
                batch.cost,
                batch.done,
                next_cost_q1,
                next_cost_q2,
                gamma=config.gamma,
                aggregation=config.cost_aggregation,
            )  # (B,)
        cost_q1, cost_q2 = self.cost_critic(batch.obs, batch.action)  # (B,) each
        cost_loss = critic_loss(cost_q1, cost_q2, target_cost)
        q_cost_mean = float(0.5 * (cost_q1.detach().mean() + cost_q2.detach().mean()))
        return CriticLosses(reward_loss, cost_loss, q_mean, q_cost_mean)

    def policy_loss(
        self, obs: torch.Tensor, *, alpha: torch.Tensor | float, lam: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(4.3d), or SAC's (4.1c) with the penalised-reward critic; returns (loss, log pi (B,))."""
        action, log_prob = self.actor.sample(obs, generator=self._update_generator)
        q1, q2 = self.critic(obs, action)  # (B,) each
        if self.cost_critic is None:
            return actor_loss(log_prob, q1, q2, alpha), log_prob
        cost_q1, cost_q2 = self.cost_critic(obs, action)  # (B,) each
        loss = lagrangian_actor_loss(
            log_prob,
            q1,
            q2,
            cost_q1,
            cost_q2,
            alpha=alpha,
            lam=lam,
            aggregation=self.config.cost_aggregation,
        )
        return loss, log_prob

    def _gradient_step(self) -> dict[str, float]:
        config = self.config
        batch = self.buffer.sample(config.batch_size, self._sample_rng)
        alpha = self.temperature.alpha  # () detached, fixed for this step
        lam = self.lam  # fixed for this step

        # (4.3c) or (4.3f): the critics
        losses = self.critic_losses(batch, alpha=alpha, lam=lam)
        optimizer_step(self.critic_optimizer, losses.reward)
        if losses.cost is not None:
            optimizer_step(self.cost_critic_optimizer, losses.cost)

        # (4.3d) or (4.1c): the actor, through the updated critics (their weights frozen here)
        with frozen_parameters(*self._critics()):
            loss_actor, log_prob = self.policy_loss(batch.obs, alpha=alpha, lam=lam)
            optimizer_step(self.actor_optimizer, loss_actor)

        # (4.3e) temperature and targets
        loss_alpha = self.temperature.update(log_prob)
        soft_update(self.critic_target, self.critic, config.tau)
        if self.cost_critic is not None:
            soft_update(self.cost_critic_target, self.cost_critic, config.tau)
        if config.multiplier_cost == "batch":
            self._step_multiplier(float(batch.cost.mean()))
        self.gradient_updates += 1

        diagnostics = {
            "lam": float(lam),
            "critic_loss": float(losses.reward.item()),
            "actor_loss": float(loss_actor.item()),
            "alpha": float(alpha.item()),
            "entropy": float(-log_prob.detach().mean().item()),
            "q_mean": losses.q_mean,
        }
        if losses.cost is not None:
            diagnostics["cost_critic_loss"] = float(losses.cost.item())
            diagnostics["q_cost_mean"] = float(losses.q_cost_mean)
        if self.average_cost is not None:
            diagnostics["average_cost"] = self.average_cost
        if loss_alpha is not None:
            diagnostics["alpha_loss"] = loss_alpha
        return diagnostics

    def _step_multiplier(self, average_cost: float) -> None:
        self.average_cost = float(average_cost)
        self.multiplier.update(self.average_cost)

    def _critics(self) -> list[TwinQ]:
        return [self.critic] if self.cost_critic is None else [self.critic, self.cost_critic]

    def _obs_tensor(self, obs: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, self.obs_dim))

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training identically, as a deep copy.

        Holds only tensors, plain containers and numbers, so it survives
        ``torch.save`` / ``torch.load(..., weights_only=True)``.
        """
        state = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "temperature": self.temperature.state_dict(),
            "multiplier": self.multiplier.state_dict(),
            "buffer": self.buffer.state_dict(),
            "counters": {
                "env_steps": self.env_steps,
                "episodes_done": self.episodes_done,
                "gradient_updates": self.gradient_updates,
                "pending_updates": self._pending_updates,
                "average_cost": self.average_cost,
            },
            **streams_state(
                rng=self._rng,
                sample_rng=self._sample_rng,
                act_generator=self._act_generator,
                update_generator=self._update_generator,
            ),
        }
        if self.cost_critic is not None:
            state["cost_critic"] = self.cost_critic.state_dict()
            state["cost_critic_target"] = self.cost_critic_target.state_dict()
            state["cost_critic_optimizer"] = self.cost_critic_optimizer.state_dict()
        return copy.deepcopy(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces and config)."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        if self.cost_critic is not None:
            self.cost_critic.load_state_dict(state["cost_critic"])
            self.cost_critic_target.load_state_dict(state["cost_critic_target"])
            self.cost_critic_optimizer.load_state_dict(state["cost_critic_optimizer"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.temperature.load_state_dict(state["temperature"])
        self.multiplier.load_state_dict(state["multiplier"])
        self.buffer.load_state_dict(state["buffer"])
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.episodes_done = int(counters["episodes_done"])
        self.gradient_updates = int(counters["gradient_updates"])
        self._pending_updates = int(counters["pending_updates"])
        average_cost = counters["average_cost"]
        self.average_cost = None if average_cost is None else float(average_cost)
        load_streams_state(
            state,
            rng=self._rng,
            sample_rng=self._sample_rng,
            act_generator=self._act_generator,
            update_generator=self._update_generator,
        )


class SACLagrangianSingle(SACLagrangian):
    """``sac-lag-single``: the same algorithm, its ``Config`` defaulting to the penalised reward.

    It adds nothing: the registry builds an id's config from its class's
    ``Config``, so a second id with other defaults needs a second name.
    """

    Config = SACLagrangianSingleConfig
