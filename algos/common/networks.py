"""Networks shared by the SAC family (SPEC 4.1-4.3): MLPs, the tanh-squashed
Gaussian actor, twin Q critics, target copies and soft (polyak) updates.

Actors work in the unit box [-1, 1]^act_dim. :class:`ActionScale` maps those
actions to a Box action space with other finite bounds and back; for the
suite's envs (Box(-1, 1)) it is the identity.

The squashed Gaussian: u = mean + std * noise, noise ~ N(0, I), a = tanh(u), so

    log pi(a|s) = sum_j [ log N(u_j; mean_j, std_j) - log(1 - tanh(u_j)^2) ]

with the change-of-variables term in the stable form

    log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2 u)),

which stays finite where tanh(u) rounds to +-1 in float32.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from algos.common.mlp_node import mlp_apply
from algos.common.products import linear
from suite.errors import SuiteError

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
}

Activation = str | Callable[[], nn.Module]

# Defaults of the log-std clamp (as in Spinning Up and Stable-Baselines3).
LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0

_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def check_activation(activation: str) -> None:
    """A config's activation name is one of ACTIVATIONS (checked when the config is built,
    so a bad ``--set activation=...`` fails before any job starts)."""
    if activation not in ACTIVATIONS:
        raise ValueError(
            f"activation must be one of {', '.join(sorted(ACTIVATIONS))}, got {activation!r}"
        )


def _activation_factory(activation: Activation) -> Callable[[], nn.Module]:
    if isinstance(activation, str):
        try:
            return ACTIVATIONS[activation]
        except KeyError:
            raise SuiteError(
                f"unknown activation {activation!r}; choose one of {', '.join(sorted(ACTIVATIONS))}"
            ) from None
    return activation


class Linear(nn.Linear):
    """``nn.Linear`` (same parameters, initialisation and state dict) with its products
    through NumPy's OpenBLAS (:mod:`algos.common.products`): under the pinned numerics,
    AVX2 code that gives the same numbers on every AVX2 CPU, where torch's MKL branch
    is SSE2."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return linear(x, self.weight, self.bias)


class MLP(nn.Sequential):
    """The layers of :func:`mlp` (an ``nn.Sequential``: same modules, same state dict) whose
    forward, where every activation is ReLU or tanh, is one autograd node
    (:mod:`algos.common.mlp_node`: the same numbers, less overhead). That node
    differentiates once: a network that is differentiated twice (CPO's policy, for
    its Fisher-vector products) is built with ``mlp(..., once_differentiable=False)``."""

    def __init__(self, *layers: nn.Module) -> None:
        super().__init__(*layers)
        self._fused = _fused_layout(layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self._fused is None or x.dim() != 2:
            return super().forward(x)
        linears, activations = self._fused
        return mlp_apply(
            x, [layer.weight for layer in linears], [layer.bias for layer in linears],
            activations, transposed=True,
        )


def _fused_layout(layers) -> tuple[list[Linear], tuple[str | None, ...]] | None:
    """(the Linear layers, each one's activation) if the node can run ``layers``, else None."""
    names = {nn.ReLU: "relu", nn.Tanh: "tanh"}
    linears: list[Linear] = []
    activations: list[str | None] = []
    for layer in layers:
        if type(layer) is Linear and layer.bias is not None:
            linears.append(layer)
            activations.append(None)
        elif type(layer) in names and activations and activations[-1] is None:
            activations[-1] = names[type(layer)]
        else:
            return None
    return (linears, tuple(activations)) if linears else None


def mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    activation: Activation = "relu",
    output_activation: Activation | None = None,
    *,
    once_differentiable: bool = True,
) -> nn.Sequential:
    """Linear layers ``in_dim -> hidden[0] -> ... -> out_dim`` with ``activation`` between them.

    ``activation`` is a name from :data:`ACTIVATIONS` or a module factory
    (``nn.ReLU``). The output layer is linear unless ``output_activation`` is given.
    An :class:`MLP` (one autograd node) unless ``once_differentiable`` is False.
    """
    make_activation = _activation_factory(activation)
    sizes = [int(in_dim), *(int(width) for width in hidden), int(out_dim)]
    layers: list[nn.Module] = []
    for index, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
        layers.append(Linear(fan_in, fan_out))
        if index < len(sizes) - 2:
            layers.append(make_activation())
    if output_activation is not None:
        layers.append(_activation_factory(output_activation)())
    return MLP(*layers) if once_differentiable else nn.Sequential(*layers)


def tanh_log_abs_det_jacobian(pre_tanh: torch.Tensor) -> torch.Tensor:
    """Elementwise log|d tanh(u)/du| = log(1 - tanh(u)^2), in the stable form."""
    return 2.0 * (_LOG_2 - pre_tanh - F.softplus(-2.0 * pre_tanh))


def squashed_gaussian_log_prob(
    noise: torch.Tensor, log_std: torch.Tensor, pre_tanh: torch.Tensor
) -> torch.Tensor:
    """log pi(tanh(u)) for u = mean + exp(log_std) * noise, summed over the action axis.

    ``noise``, ``log_std`` and ``pre_tanh`` are (B, act_dim); the result is (B,).
    The Gaussian density is written with ``noise`` directly (rather than
    (u - mean) / std), which is exact and avoids dividing by a tiny std.
    """
    gaussian = -0.5 * noise.pow(2) - log_std - _HALF_LOG_2PI  # (B, act_dim)
    return (gaussian - tanh_log_abs_det_jacobian(pre_tanh)).sum(dim=-1)  # (B,)


class SquashedGaussianActor(nn.Module):
    """pi(a|s): a Gaussian over pre-tanh actions with state-dependent mean and log-std.

    A shared MLP trunk feeds two linear heads, the mean and the log-std; the
    log-std is clamped to [log_std_min, log_std_max]. Actions lie in (-1, 1)^act_dim.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (128, 128),
        activation: Activation = "relu",
        log_std_min: float = LOG_STD_MIN,
        log_std_max: float = LOG_STD_MAX,
    ) -> None:
        super().__init__()
        if not log_std_min < log_std_max:
            raise SuiteError(f"log_std_min {log_std_min} must be below log_std_max {log_std_max}")
        hidden = tuple(hidden)
        if hidden:
            self.trunk: nn.Module = mlp(
                obs_dim, hidden[:-1], hidden[-1], activation, output_activation=activation
            )
            features = hidden[-1]
        else:
            self.trunk = nn.Identity()
            features = obs_dim
        self.mean_head = Linear(features, act_dim)
        self.log_std_head = Linear(features, act_dim)
        self.act_dim = int(act_dim)
        self.log_std_min = float(log_std_min)
        self.log_std_max = float(log_std_max)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pre-tanh mean and the clamped log-std, both (B, act_dim)."""
        features = self.trunk(obs)  # (B, hidden[-1])
        mean = self.mean_head(features)  # (B, act_dim)
        log_std = self.log_std_head(features).clamp(self.log_std_min, self.log_std_max)
        return mean, log_std

    def sample(
        self, obs: torch.Tensor, *, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample a = tanh(mean + std * noise) and its log-prob.

        The noise comes from ``generator`` (never the global RNG). Returns the
        action (B, act_dim) and log pi(a|s) (B,); gradients flow through both.
        """
        noise, log_std, pre_tanh = self._perturbed(obs, generator)
        return torch.tanh(pre_tanh), squashed_gaussian_log_prob(noise, log_std, pre_tanh)

    def sample_action(self, obs: torch.Tensor, *, generator: torch.Generator) -> torch.Tensor:
        """The action of :meth:`sample` alone, (B, act_dim): the same noise draw and
        the same bits, without the log-prob, which acting does not use (it took
        about 40% of the time of one action on nav2d)."""
        _, _, pre_tanh = self._perturbed(obs, generator)
        return torch.tanh(pre_tanh)

    def _perturbed(
        self, obs: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """noise ~ N(0, I) from ``generator``, log_std and u = mean + std * noise, (B, act_dim) each."""
        mean, log_std = self(obs)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        pre_tanh = mean + log_std.exp() * noise  # (B, act_dim)
        return noise, log_std, pre_tanh

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(mean), (B, act_dim)."""
        mean, _ = self(obs)
        return torch.tanh(mean)


class TwinQ(nn.Module):
    """Two independent Q networks Q^1, Q^2 on concat(obs, action), for clipped double-Q."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (64, 64),
        activation: Activation = "relu",
    ) -> None:
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, hidden, 1, activation)
        self.q2 = mlp(obs_dim + act_dim, hidden, 1, activation)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Q^1(s, a) and Q^2(s, a), each (B,)."""
        inputs = torch.cat([obs, action], dim=-1)  # (B, obs_dim + act_dim)
        return self.q1(inputs).squeeze(-1), self.q2(inputs).squeeze(-1)


def target_copy(network: nn.Module) -> nn.Module:
    """A frozen deep copy of ``network`` to serve as its target (no gradients)."""
    target = copy.deepcopy(network)
    target.requires_grad_(False)
    return target


# A module, or its parameters listed once: walking a module's parameters costs
# ~14 us for a TwinQ, which a gradient step would otherwise pay at each use.
Parameters = nn.Module | Sequence[torch.Tensor]


def parameter_list(parameters: Parameters) -> list[torch.Tensor]:
    """The parameters of a module, or the given tensors, as a list."""
    if isinstance(parameters, nn.Module):
        return list(parameters.parameters())
    return list(parameters)


@torch.no_grad()
def soft_update(target: Parameters, source: Parameters, tau: float) -> None:
    """Polyak update of the parameters: target <- (1 - tau) * target + tau * source."""
    targets, sources = parameter_list(target), parameter_list(source)
    if len(targets) != len(sources):
        raise ValueError(f"target has {len(targets)} parameters, source {len(sources)}")
    # The same mul_ then add_ on each tensor as a loop over them (on CPU the
    # foreach ops are that loop, in C++), without a Python call per tensor.
    torch._foreach_mul_(targets, 1.0 - tau)
    torch._foreach_add_(targets, sources, alpha=tau)


@torch.no_grad()
def hard_update(target: nn.Module, source: nn.Module) -> None:
    """Copy the parameters of ``source`` into ``target``."""
    for target_parameter, source_parameter in zip(
        target.parameters(), source.parameters(), strict=True
    ):
        target_parameter.copy_(source_parameter)


@contextmanager
def frozen_parameters(*modules: Parameters) -> Iterator[None]:
    """Turn off gradients for the modules' parameters inside the block.

    Used for the actor step: the actor loss goes through the critic, whose
    weight gradients are not wanted there (and would cost a backward pass).
    """
    saved = [
        (parameter, parameter.requires_grad)
        for module in modules
        for parameter in parameter_list(module)
    ]
    for parameter, _ in saved:
        parameter.requires_grad_(False)
    try:
        yield
    finally:
        for parameter, requires_grad in saved:
            parameter.requires_grad_(requires_grad)


def optimizer_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """zero_grad (gradients set to None), backward, step."""
    # What zero_grad(set_to_none=True) does, without its profiler annotation:
    # that costs ~8 us a call, nearly all of it, and a SAC step makes three.
    for group in optimizer.param_groups:
        for parameter in group["params"]:
            parameter.grad = None
    loss.backward()
    optimizer.step()


class ActionScale:
    """Affine map between the actor's unit box [-1, 1]^act_dim and a Box action space."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low = np.asarray(low, dtype=np.float32)
        self.high = np.asarray(high, dtype=np.float32)
        if self.low.shape != self.high.shape or self.low.ndim != 1:
            raise SuiteError(f"action bounds must be 1-D of one shape, got {low!r} and {high!r}")
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            raise SuiteError("the action space needs finite bounds for a squashed actor")
        if not np.all(self.high > self.low):
            raise SuiteError(f"action bounds need high > low, got {low!r} and {high!r}")
        self.is_unit = bool(np.all(self.low == -1.0) and np.all(self.high == 1.0))
        self._half_range = (self.high - self.low) / 2.0  # (act_dim,)

    @classmethod
    def from_space(cls, space: gym.Space) -> ActionScale:
        """The scale of a 1-D Box with finite bounds; anything else is refused."""
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise SuiteError(
                f"this algorithm needs a 1-D Box action space with finite bounds, got {space!r}"
            )
        return cls(space.low, space.high)

    @property
    def act_dim(self) -> int:
        return int(self.low.shape[0])

    def to_env(self, unit_action: np.ndarray) -> np.ndarray:
        """[-1, 1] -> [low, high], float32."""
        unit_action = np.asarray(unit_action, dtype=np.float32)
        if self.is_unit:
            return unit_action
        return (self.low + (unit_action + 1.0) * self._half_range).astype(np.float32)

    def to_unit(self, env_action: np.ndarray) -> np.ndarray:
        """[low, high] -> [-1, 1] (clipped), float32."""
        env_action = np.asarray(env_action, dtype=np.float32)
        if self.is_unit:
            return env_action
        unit = (env_action - self.low) / self._half_range - 1.0
        return np.clip(unit, -1.0, 1.0).astype(np.float32)

    def unit_transition(self, transition: Any) -> Any:
        """The transition with its action in the unit box, as off-policy replays store it
        (the transition itself where the env's box is the unit box)."""
        if self.is_unit:
            return transition
        return dataclasses.replace(transition, action=self.to_unit(transition.action))


class SpaceSizes(NamedTuple):
    """What a learner reads off its spaces."""

    action_scale: ActionScale
    obs_dim: int
    act_dim: int


def space_sizes(algorithm: str, observation_space: gym.Space,
                action_space: gym.Space) -> SpaceSizes:
    """The action scale and the flat observation and action sizes of a Box observation
    space and a 1-D Box action space; a SuiteError naming ``algorithm`` otherwise."""
    if not isinstance(observation_space, gym.spaces.Box):
        raise SuiteError(f"{algorithm} needs a Box observation space, got {observation_space!r}")
    action_scale = ActionScale.from_space(action_space)
    return SpaceSizes(action_scale, int(np.prod(observation_space.shape)), action_scale.act_dim)


def gradient_steps_due(env_steps: int, config: Any) -> int:
    """The off-policy schedule (SAC and its kin, CVPO): ``config.gradient_steps`` at
    every ``config.update_every``-th env step from ``config.warmup_steps`` on, else 0."""
    if env_steps >= config.warmup_steps and env_steps % config.update_every == 0:
        return config.gradient_steps
    return 0
