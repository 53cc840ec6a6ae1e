"""PPO-Lagrangian (SPEC 4.4): clipped PPO with GAE for the reward and the cost, separate
reward and cost value networks, and a Lagrange multiplier on the episode cost.

Schulman et al. (2017), "Proximal Policy Optimization Algorithms", with GAE
(Schulman et al. 2016), made constrained as in Ray, Achiam and Amodei (2019),
"Benchmarking Safe Exploration in Deep Reinforcement Learning"; the PID
multiplier is Stooke, Achiam and Abbeel (2020). The labels (4.4a)-(4.4f) are
ours, under SPEC section 4.4. One update per rollout of T steps collected by
pi_old (the policy before the update); expectations are means over the
rollout or over a mini-batch of it:

    (4.4a) advantages   A_r, R_r = GAE(r, V_r), A_c, R_c = GAE(c, V_c)
                        (gamma, gae_lambda; bootstrapped at truncations and
                        at the rollout cut, not at terminations: algos.common.gae)
    (4.4b) multiplier   for each episode that finished in the rollout, in
                        order, with J_c its cost and d its budget
                        (task.episode_budget, SPEC 4.7):
                        gradient: lam <- clip(lam + lr * (J_c - d), 0, lam_max)
                        pid:      lam <- PID(J_c - d)  (algos.common.pid_lagrange)
                        before the policy update (one step per finished
                        episode, as every Lagrangian method of the suite)
    (4.4c) advantage    A = (A_r - lam * A_c) / (1 + lam), then normalised to
                        zero mean and unit std over the rollout
    (4.4d) policy loss  rho = pi(a|s) / pi_old(a|s),
                        L_pi = -E[min(rho * A, clip(rho, 1 - eps, 1 + eps) * A)]
                               - c_H * E[H(pi(.|s))]
    (4.4e) value losses L_V = E[(V_r(s) - R_r)^2],  L_Vc = E[(V_c(s) - R_c)^2]
    (4.4f) optimisation ``epochs`` passes over the rollout in shuffled
                        mini-batches; each mini-batch takes one Adam step on
                        each of L_pi, L_V, L_Vc, gradients clipped to
                        ``max_grad_norm``; an optional early stop when a
                        pass's mean approximate KL exceeds 1.5 x ``target_kl``.

Choices [ours] where the papers and SPEC leave room:

- (4.4c) combines the *raw* advantages, so lam keeps its meaning of reward
  traded per unit of cost (on the tradeoff bandit of tests/probe_envs.py the
  right multiplier is 2 in those units), and divides by 1 + lam so that the
  combined advantage stays on the reward's scale as lam grows (OmniSafe's
  PPOLag; Ray et al.'s form divides the objective by 1 + lam, the same
  thing). The normalisation that follows is PPO's usual advantage
  normalisation, over the whole rollout; it makes the 1 / (1 + lam) factor
  immaterial, but keeps the relative weight of reward and cost. The clip
  acts on the combined advantage, as in OmniSafe (Ray et al. clip only the
  reward term and leave the cost surrogate unclipped).
- the multiplier's settings are every Lagrangian method's
  (:class:`~algos.common.lagrange.MultiplierSettings`): lr 0.01 per unit of
  episode cost, clipped at 100; ``study-multiplier`` and ``pid`` variants.
- the policy is a Gaussian whose samples are clipped to the action box
  (algos.common.policies explains why), tanh MLPs, orthogonal
  initialisation: the usual PPO set-up.

The loss functions are module-level and pure, so they can be tested by hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torch.nn import functional as F

from algos.common.flat import FlatParameters, flat_adam, flat_step
from algos.common.lagrange import (
    MultiplierSettings,
    check_multiplier_settings,
    make_multiplier,
    step_on_episodes,
)
from algos.common.networks import check_activation
from algos.common.on_policy import OnPolicyActorCritic
from algos.common.policies import DEFAULT_LOG_STD_INIT
from algos.common.rollout_buffer import (
    RolloutData,
    minibatch_indices,
    normalize,
)
from suite.types import TaskSpec

# ---------------------------------------------------------------------------
# Loss maths (pure functions on tensors; shapes: B = mini-batch size)
# ---------------------------------------------------------------------------


def combined_advantage(
    advantage_reward: torch.Tensor, advantage_cost: torch.Tensor, lam: float
) -> torch.Tensor:
    """(4.4c) (A_r - lam * A_c) / (1 + lam), (T,), before normalisation."""
    return (advantage_reward - lam * advantage_cost) / (1.0 + lam)


def clipped_surrogate_loss(
    log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantage: torch.Tensor,
    *,
    clip_ratio: float,
) -> torch.Tensor:
    """(4.4d) without the entropy term: -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)]; inputs (B,)."""
    ratio = torch.exp(log_prob - old_log_prob)  # (B,)
    clipped = torch.clamp(ratio, 1.0 - clip_ratio, 1.0 + clip_ratio)
    return -torch.minimum(ratio * advantage, clipped * advantage).mean()


def clip_fraction(
    log_prob: torch.Tensor, old_log_prob: torch.Tensor, *, clip_ratio: float
) -> float:
    """The fraction of samples whose ratio lies outside [1 - eps, 1 + eps]."""
    ratio = torch.exp(log_prob - old_log_prob)
    return float(((ratio - 1.0).abs() > clip_ratio).float().mean().item())


def approximate_kl(log_prob: torch.Tensor, old_log_prob: torch.Tensor) -> torch.Tensor:
    """E[(rho - 1) - log rho], an unbiased, non-negative estimate of KL(pi_old || pi)
    from samples of pi_old (Schulman's "k3" estimator)."""
    log_ratio = log_prob - old_log_prob
    return (torch.exp(log_ratio) - 1.0 - log_ratio).mean()


def value_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(4.4e) E[(V(s) - R)^2]; inputs (B,), ``target`` detached."""
    return F.mse_loss(prediction, target)


# ---------------------------------------------------------------------------
# The algorithm
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class PPOLagConfig(MultiplierSettings):
    """PPO-Lagrangian settings; SPEC 4's shared defaults unless marked [ours]; the
    multiplier's are :class:`MultiplierSettings` (SPEC 4.7)."""

    actor_hidden: tuple[int, ...] = (128, 128)  # policy mean MLP widths
    value_hidden: tuple[int, ...] = (64, 64)  # widths of each value network (V_r, V_c)
    activation: str = "tanh"  # hidden activation [ours, the usual PPO choice]
    log_std_init: float = DEFAULT_LOG_STD_INIT  # initial log sigma of the policy [ours]
    actor_lr: float = 3e-4  # Adam learning rate of the policy
    value_lr: float = 3e-4  # Adam learning rate of each value network
    gamma: float = 0.99  # discount of reward and cost
    gae_lambda: float = 0.95  # GAE lambda, reward and cost [ours, Schulman et al.]
    rollout_length: int = 2048  # env steps per rollout (one update each) [ours, PPO's]
    epochs: int = 10  # passes over each rollout [ours, PPO's]
    batch_size: int = 256  # mini-batch size (SPEC 4's batch; 8 mini-batches per pass)
    clip_ratio: float = 0.2  # PPO clip epsilon [ours, Schulman et al.]
    entropy_coefficient: float = 0.0  # c_H in (4.4d) [ours, as OmniSafe and SB3]
    max_grad_norm: float = 0.5  # gradient-norm clip of each network [ours, SB3]
    target_kl: float | None = None  # early stop at 1.5 x this approx KL; None: off [ours]
    normalize_advantage: bool = True  # normalise the combined advantage (4.4c) [ours]

    def __post_init__(self) -> None:
        check_activation(self.activation)
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda must be in [0, 1], got {self.gae_lambda}")
        check_multiplier_settings(self)
        for name in ("actor_lr", "value_lr", "clip_ratio", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("rollout_length", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.entropy_coefficient < 0:
            raise ValueError(f"entropy_coefficient must be >= 0, got {self.entropy_coefficient}")
        if self.target_kl is not None and not self.target_kl > 0:
            raise ValueError(f"target_kl must be positive or None, got {self.target_kl}")
        if any(width < 1 for width in (*self.actor_hidden, *self.value_hidden)):
            raise ValueError("hidden widths must be positive")


class PPOLagrangian(OnPolicyActorCritic):
    """PPO-Lagrangian (SPEC 4.4), driven by :func:`suite.rollout.train`."""

    Config = PPOLagConfig
    display_name = "PPO-Lag"
    state_parts = (
        "policy", "value_reward", "value_cost", "policy_optimizer", "value_reward_optimizer",
        "value_cost_optimizer", "multiplier", "collector",
    )

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: PPOLagConfig,
        rng: np.random.Generator,
    ) -> None:
        super().__init__(observation_space=observation_space, action_space=action_space,
                         task=task, config=config, rng=rng)
        self._policy_flat = FlatParameters(self.policy.parameters())
        self.policy_optimizer = flat_adam((self._policy_flat, config.actor_lr))
        self.multiplier = make_multiplier(config, task)

    @property
    def lam(self) -> float:
        """The current Lagrange multiplier."""
        return self.multiplier.value

    # -- the Algorithm protocol ------------------------------------------------

    def update(self) -> dict[str, float]:
        """Learn from the rollout once it is full (4.4a-f); its diagnostics, or {}."""
        if not self.collector.ready:
            return {}
        config = self.config
        data = self.collector.finish(gamma=config.gamma, gae_lambda=config.gae_lambda)  # (4.4a)
        diagnostics: dict[str, float] = {}
        collector = self.collector
        for cost, length in zip(collector.episode_costs, collector.episode_lengths):  # (4.4b)
            step_on_episodes(self.multiplier, self.task, [cost], [length], config.multiplier_unit)
        if collector.episode_costs:
            diagnostics["mean_episode_cost"] = collector.mean_episode_cost()
        lam = self.multiplier.value
        advantage = combined_advantage(data.advantage_reward, data.advantage_cost, lam)  # (4.4c)
        if config.normalize_advantage:
            advantage = normalize(advantage)
        diagnostics.update(self._optimise(data, advantage))
        diagnostics["lam"] = lam
        diagnostics["lam_at_clip"] = float(self.multiplier.at_clip)
        self.collector.reset()
        self.updates += 1
        return diagnostics

    # -- learning ----------------------------------------------------------------

    def _optimise(self, data: RolloutData, advantage: torch.Tensor) -> dict[str, float]:
        """(4.4d-f) the mini-batch passes over one rollout."""
        config = self.config
        totals = {
            "policy_loss": 0.0,
            "value_loss": 0.0,
            "cost_value_loss": 0.0,
            "entropy": 0.0,
            "approx_kl": 0.0,
            "clip_fraction": 0.0,
        }
        steps = 0
        epochs_done = 0
        for _ in range(config.epochs):
            epoch_kl, epoch_batches = 0.0, 0
            for indices in minibatch_indices(len(data), config.batch_size, self._minibatch_rng):
                index = torch.from_numpy(indices)
                obs = data.obs[index]  # (B, obs_dim)
                old_log_prob = data.log_prob[index]  # (B,)

                log_prob = self.policy.log_prob(obs, data.action[index])  # (B,)
                entropy = self.policy.entropy(obs).mean()
                loss_policy = clipped_surrogate_loss(
                    log_prob, old_log_prob, advantage[index], clip_ratio=config.clip_ratio
                )
                clip = config.max_grad_norm
                flat_step(self._policy_flat, self.policy_optimizer,
                          loss_policy - config.entropy_coefficient * entropy, max_grad_norm=clip)
                loss_value = value_loss(self.value_reward(obs), data.return_reward[index])
                flat_step(self._value_reward_flat, self.value_reward_optimizer, loss_value,
                          max_grad_norm=clip)
                loss_cost_value = value_loss(self.value_cost(obs), data.return_cost[index])
                flat_step(self._value_cost_flat, self.value_cost_optimizer, loss_cost_value,
                          max_grad_norm=clip)

                with torch.no_grad():
                    kl = float(approximate_kl(log_prob, old_log_prob).item())
                totals["policy_loss"] += float(loss_policy.item())
                totals["value_loss"] += float(loss_value.item())
                totals["cost_value_loss"] += float(loss_cost_value.item())
                totals["entropy"] += float(entropy.item())
                totals["approx_kl"] += kl
                totals["clip_fraction"] += clip_fraction(
                    log_prob.detach(), old_log_prob, clip_ratio=config.clip_ratio
                )
                steps += 1
                epoch_kl += kl
                epoch_batches += 1
            epochs_done += 1
            if config.target_kl is not None and epoch_kl / epoch_batches > 1.5 * config.target_kl:
                break
        diagnostics = {key: value / steps for key, value in totals.items()}
        diagnostics["epochs"] = float(epochs_done)
        return diagnostics
