"""Networks of the on-policy methods (SPEC 4.4 PPO-Lagrangian, 4.5 CPO): a diagonal
Gaussian policy and a state-value network.

The policy is pi(a|s) = N(a; mu(s), diag(sigma^2)), with mu an MLP and
log sigma a free parameter vector, independent of the state, as in Schulman
et al.'s TRPO/PPO, Achiam et al.'s CPO and OmniSafe. For a (B, A) batch:

    log pi(a|s) = sum_j [ -(a_j - mu_j)^2 / (2 sigma_j^2) - log sigma_j - log(2 pi) / 2 ]
    H(pi(.|s))  = sum_j [ log sigma_j + (1 + log(2 pi)) / 2 ]
    KL(p || q)  = sum_j [ log sigma_q,j - log sigma_p,j
                          + (sigma_p,j^2 + (mu_p,j - mu_q,j)^2) / (2 sigma_q,j^2) - 1/2 ]

the last in closed form, which is what CPO's trust region and its Fisher
matrix (the Hessian of the mean KL, :mod:`algos.common.conjugate_gradient`)
are built on.

Actions are **clipped**, not squashed [ours, and the published methods'
choice]: the policy samples an unbounded Gaussian action, the algorithms
store that sample (its log-prob, entropy and KL are the Gaussian's, exactly,
in closed form) and only the action handed to the environment is clipped to
[-1, 1] and mapped onto the action box (:class:`ActionScale`). A tanh squash
would need the change-of-variables term in every log-prob and would leave
the entropy without a closed form, and it would not be the Gaussian policy
the PPO and CPO papers (and the reference implementations: Spinning Up,
safety-starter-agents, OmniSafe, Stable-Baselines3) analyse. The price is
that mass beyond the box is folded onto its faces: the environment cannot
tell apart actions past a bound, so the gradient carries no signal there.

Initialisation [ours, as CleanRL and Stable-Baselines3 do for PPO]:
orthogonal weights with gain sqrt(2) in the hidden layers, 0.01 on the
policy's mean output (so the initial policy is nearly state-independent and
centred) and 1 on the value output; zero biases; log sigma starts at
``log_std_init``. Sampling draws its noise from a given ``torch.Generator``,
never the global RNG, so a run is reproducible from its seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from algos.common.networks import Activation, mlp

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

# [ours, as OmniSafe's Gaussian actors]: sigma = exp(-0.5) ~ 0.61 at the start,
# so most early actions fall inside [-1, 1] without being clipped.
DEFAULT_LOG_STD_INIT = -0.5


# ---------------------------------------------------------------------------
# Diagonal Gaussian maths (pure; B = batch, A = action dimension)
# ---------------------------------------------------------------------------


def gaussian_log_prob(
    action: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """log N(action; mean, diag(exp(log_std)^2)) summed over the action axis: (B, A) -> (B,)."""
    standardized = (action - mean) * torch.exp(-log_std)  # (B, A)
    return (-0.5 * standardized.pow(2) - log_std - _HALF_LOG_2PI).sum(dim=-1)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """The entropy of a diagonal Gaussian, sum_j (log sigma_j + (1 + log 2 pi) / 2): (..., A) -> (...)."""
    return (log_std + 0.5 + _HALF_LOG_2PI).sum(dim=-1)


def gaussian_kl(
    mean_p: torch.Tensor,
    log_std_p: torch.Tensor,
    mean_q: torch.Tensor,
    log_std_q: torch.Tensor,
) -> torch.Tensor:
    """KL(p || q) of two diagonal Gaussians in closed form, summed over actions: (B, A) -> (B,)."""
    variance_p = torch.exp(2.0 * log_std_p)
    variance_q = torch.exp(2.0 * log_std_q)
    per_dimension = (
        log_std_q - log_std_p + (variance_p + (mean_p - mean_q).pow(2)) / (2.0 * variance_q) - 0.5
    )  # (B, A)
    return per_dimension.sum(dim=-1)


# ---------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------


def orthogonal_init(network: nn.Module, *, output_gain: float) -> None:
    """Orthogonal weights (gain sqrt(2), ``output_gain`` on the last Linear), zero biases."""
    linears = [module for module in network.modules() if isinstance(module, nn.Linear)]
    for index, linear in enumerate(linears):
        gain = output_gain if index == len(linears) - 1 else math.sqrt(2.0)
        nn.init.orthogonal_(linear.weight, gain=gain)
        nn.init.zeros_(linear.bias)


class GaussianPolicy(nn.Module):
    """pi(a|s) = N(mu(s), diag(exp(log_std)^2)) with a state-independent ``log_std`` parameter."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (128, 128),
        activation: Activation = "tanh",
        log_std_init: float = DEFAULT_LOG_STD_INIT,
        *,
        twice_differentiable: bool = False,
    ) -> None:
        """``twice_differentiable``: the mean network as per-layer autograd nodes, for
        second derivatives (CPO's Fisher-vector products); else one node (the same
        numbers, faster)."""
        super().__init__()
        self.mean_network = mlp(
            obs_dim, tuple(hidden), act_dim, activation,
            once_differentiable=not twice_differentiable,
        )
        orthogonal_init(self.mean_network, output_gain=0.01)
        self.log_std = nn.Parameter(torch.full((int(act_dim),), float(log_std_init)))
        self.act_dim = int(act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean and log-std of pi(.|s), both (B, A) (the log-std broadcast over the batch)."""
        mean = self.mean_network(obs)  # (B, A)
        return mean, self.log_std.expand_as(mean)

    def sample(
        self, obs: torch.Tensor, *, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """An (unclipped) action a = mu + sigma * noise with noise from ``generator``, and
        log pi(a|s): (B, A) and (B,)."""
        mean, log_std = self(obs)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        action = mean + torch.exp(log_std) * noise  # (B, A)
        return action, gaussian_log_prob(action, mean, log_std)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(a|s), (B,)."""
        mean, log_std = self(obs)
        return gaussian_log_prob(action, mean, log_std)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        """H(pi(.|s)), (B,) (the same for every state)."""
        _, log_std = self(obs)
        return gaussian_entropy(log_std)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The mean action mu(s), (B, A), before clipping."""
        return self.mean_network(obs)


def policy_kl(
    old_mean: torch.Tensor, old_log_std: torch.Tensor, policy: GaussianPolicy, obs: torch.Tensor
) -> torch.Tensor:
    """KL(pi_old(.|s) || pi(.|s)) per state, (B,), with the old policy given by its
    (detached) mean and log-std (B, A); gradients flow into ``policy`` only."""
    mean, log_std = policy(obs)
    return gaussian_kl(old_mean, old_log_std, mean, log_std)


class ValueNetwork(nn.Module):
    """V(s), an MLP to one output: (B, obs_dim) -> (B,)."""

    def __init__(
        self, obs_dim: int, hidden: Sequence[int] = (64, 64), activation: Activation = "tanh"
    ) -> None:
        super().__init__()
        self.network = mlp(obs_dim, tuple(hidden), 1, activation)
        orthogonal_init(self.network, output_gain=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.network(obs).squeeze(-1)
