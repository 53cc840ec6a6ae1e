"""Networks with a member axis, for the SAC family (SPEC 4.1-4.3, 4.6).

Every off-policy learner's networks carry a leading *member* axis: member k's
weights are slice k of stacked tensors, and one batched matrix product
(:func:`algos.common.products.batched_affine`, ``baddbmm`` through NumPy's
OpenBLAS) does the work of K small ones; one seed is K = 1.
Shapes: K = members (seeds), B = batch, H = Q heads per member.

    BatchedLinear                  weight (M, in, out), bias (M, 1, out); x (M, B, in) -> (M, B, out)
    BatchedMLP                     a stack of BatchedLinear with activations, same shapes
    BatchedSquashedGaussianActor   obs (K, B, obs_dim) -> mean, log_std (K, B, act_dim)
    BatchedQEnsemble               obs (K, B, obs_dim), action (K, B, act_dim) -> Q (K, H, B)

The H heads of a member (2 for SAC's twin Q, 4 for DS-AHP-SAC's two twins) are
fused into one ``BatchedMLP`` of M = K * H members: three batched products
whatever H is, one code path over any H.

**Independence.** Nothing mixes members: every product, activation and
reduction acts within a member, and the losses are sums over members of
per-member means, so member k gets no gradient from any other member, and its
run is the same bit for bit whichever seeds share its batch.

**Optimisers.** The learners keep each group of stacked tensors in one flat
buffer stepped by torch's fused Adam (:mod:`algos.common.flat`): K independent
Adams (elementwise; the step count is shared, which is exact because all
members step together). What would couple members, and must not be used on
stacked tensors: global gradient-norm clipping, loss-driven schedulers,
skipping a step for a whole tensor.

**Initialisation.** ``nn.Linear`` draws from torch's global generator, so
:func:`build_members` runs a builder of plain (unbatched) modules under each
member's network seed (:func:`torch_seeded`) and the ``from_*`` constructors
stack the results; ``member_*`` methods give member k back as a plain module
(for checkpoints, evaluation and tests).

**Target updates.** :func:`algos.common.flat.flat_polyak_`, one ``lerp_`` per
flat group.

A training process should call :func:`suite.memory.keep_freed_memory` once: a
batched step's activations are large enough that glibc would map them afresh
every step.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable, Sequence
from typing import TypeVar

import torch
from torch import nn
from torch.nn import functional as F

from algos.common.mlp_node import SUPPORTED, mlp_apply
from algos.common.networks import (
    ACTIVATIONS,
    LOG_STD_MAX,
    LOG_STD_MIN,
    Activation,
    Linear,
    SquashedGaussianActor,
    TwinQ,
    mlp,
    squashed_gaussian_log_prob,
)
from algos.common.products import batched_affine
from algos.common.seeding import torch_seeded
from suite.errors import SuiteError

T = TypeVar("T")

# The functional form of each named activation (the same maths as the module
# in networks.ACTIVATIONS, without a module call per layer). ReLU and tanh run
# in place on the fresh output of a product: ``batched_affine`` does not keep its
# output for the backward pass and their own backward needs only the result,
# so this is safe under autograd, and it saves an allocation and a pass over
# (M, B, width) per layer (measured: about 0.7 ms of a 9 ms K = 5 SAC step).
_FUNCTIONAL: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": torch.relu_,
    "tanh": torch.tanh_,
    "elu": F.elu,
    "gelu": F.gelu,
    "silu": F.silu,
}


def leaves_global_rng(method: Callable[..., T]) -> Callable[..., T]:
    """Run ``method`` with torch's global CPU generator saved and restored.

    The ``from_*`` and ``member_*`` constructors build modules (whose default
    init draws from the global generator) only to overwrite their weights; a
    batched run must not draw from that generator (see ``seeding``).
    """

    @functools.wraps(method)
    def wrapper(*args, **kwargs):
        with torch.random.fork_rng(devices=[]):
            return method(*args, **kwargs)

    return wrapper


def activation_function(activation: Activation) -> Callable[[torch.Tensor], torch.Tensor]:
    if isinstance(activation, str):
        try:
            return _FUNCTIONAL[activation]
        except KeyError:
            raise SuiteError(
                f"unknown activation {activation!r}; choose one of {', '.join(sorted(ACTIVATIONS))}"
            ) from None
    return activation()


def _activation_type(activation: Activation) -> type[nn.Module] | None:
    """The module class that ``networks.mlp`` puts between layers, where known."""
    if isinstance(activation, str):
        return ACTIVATIONS.get(activation)
    return activation if isinstance(activation, type) else None


def _check_activations(
    network: nn.Sequential,
    linear_layers: int,
    activation: Activation,
    output_activation: Activation | None,
) -> None:
    """Refuse a ``networks.mlp`` whose activation modules are not the declared ones."""
    expected = [_activation_type(activation)] * (linear_layers - 1)
    if output_activation is not None:
        expected.append(_activation_type(output_activation))
    found = [module for module in network if not isinstance(module, nn.Linear)]
    if len(found) != len(expected) or any(
        kind is not None and type(module) is not kind for module, kind in zip(found, expected)
    ):
        raise SuiteError(
            f"from_sequentials: the network's activations {[type(m).__name__ for m in found]} "
            f"are not the declared {activation!r} (output {output_activation!r})"
        )


# ---------------------------------------------------------------------------
# Seeds: build member k as the unbatched run with member k's seed would
# ---------------------------------------------------------------------------


def build_members(seeds: Sequence[int], build: Callable[[], T]) -> list[T]:
    """``[build() under torch_seeded(seed) for seed in seeds]``.

    ``build`` must construct the unbatched networks in the order the
    unbatched algorithm does (e.g. SAC: the actor, then the twin Q), since
    they share one global-generator stream per seed.
    """
    members = []
    for seed in seeds:
        with torch_seeded(int(seed)):
            members.append(build())
    return members


# ---------------------------------------------------------------------------
# Layers
# ---------------------------------------------------------------------------


class BatchedLinear(nn.Module):
    """M independent affine maps: y[m] = x[m] @ weight[m] + bias[m].

    ``weight`` is (M, in, out), the transpose of ``nn.Linear``'s (out, in)
    per member; ``bias`` is (M, 1, out) so that :func:`batched_affine` broadcasts it over
    the batch. Default initialisation is ``nn.Linear``'s distribution
    (uniform in +-1/sqrt(in) for both), drawn from the global generator; use
    :meth:`from_linears` for weights equal to given unbatched layers.
    """

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        if members < 1:
            raise SuiteError(f"an ensemble needs at least one member, got {members}")
        self.members = int(members)
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        self.weight = nn.Parameter(torch.empty(self.members, self.in_features, self.out_features))
        self.bias = nn.Parameter(torch.empty(self.members, 1, self.out_features))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        # nn.Linear: kaiming_uniform(a=sqrt(5)) on the weight and uniform bias,
        # both bound 1/sqrt(fan_in) (independent draws, so not bit-equal to it).
        bound = 1.0 / self.in_features**0.5 if self.in_features > 0 else 0.0
        self.weight.uniform_(-bound, bound)
        self.bias.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(M, B, in) -> (M, B, out)."""
        return batched_affine(x, self.weight, self.bias)

    @classmethod
    @leaves_global_rng
    def from_linears(cls, linears: Sequence[nn.Linear]) -> BatchedLinear:
        """Stack unbatched layers: member m gets ``linears[m]``'s weight and bias (copied)."""
        if not linears:
            raise SuiteError("from_linears needs at least one layer")
        first = linears[0]
        layer = cls(len(linears), first.in_features, first.out_features)
        for linear in linears:
            if (linear.in_features, linear.out_features) != (first.in_features, first.out_features):
                raise SuiteError("from_linears needs layers of one shape")
            if linear.bias is None:
                raise SuiteError("from_linears needs layers with a bias")
        with torch.no_grad():
            layer.weight.copy_(torch.stack([linear.weight.detach().t() for linear in linears]))
            layer.bias.copy_(torch.stack([linear.bias.detach() for linear in linears]).unsqueeze(1))
        return layer

    @leaves_global_rng
    def member_linear(self, member: int) -> nn.Linear:
        """Member ``member`` as a fresh ``nn.Linear`` (weights copied)."""
        linear = Linear(self.in_features, self.out_features)
        with torch.no_grad():
            linear.weight.copy_(self.weight[member].t())
            linear.bias.copy_(self.bias[member, 0])
        return linear

    def extra_repr(self) -> str:
        return f"members={self.members}, in={self.in_features}, out={self.out_features}"


class BatchedMLP(nn.Module):
    """M independent MLPs ``in_dim -> hidden... -> out_dim``, the batched ``networks.mlp``.

    The forward pass is a plain loop of :func:`batched_affine` and a functional
    activation (no module call per layer). Input (M, B, in_dim), output
    (M, B, out_dim).
    """

    def __init__(
        self,
        members: int,
        in_dim: int,
        hidden: Sequence[int],
        out_dim: int,
        activation: Activation = "relu",
        output_activation: Activation | None = None,
    ) -> None:
        super().__init__()
        sizes = [int(in_dim), *(int(width) for width in hidden), int(out_dim)]
        self.members = int(members)
        self.sizes = tuple(sizes)
        self.activation = activation
        self.output_activation = output_activation
        self.layers = nn.ModuleList(
            BatchedLinear(members, fan_in, fan_out) for fan_in, fan_out in itertools.pairwise(sizes)
        )
        self._hidden_function = activation_function(activation)
        self._output_function = (
            None if output_activation is None else activation_function(output_activation)
        )

    def layer_activations(self) -> tuple[str | None, ...] | None:
        """Each layer's activation (None: linear) where :func:`mlp_apply` can run them all,
        else None."""
        hidden, output = self.activation, self.output_activation
        if hidden not in SUPPORTED or (output is not None and output not in SUPPORTED):
            return None
        return (hidden,) * (len(self.layers) - 1) + (output,)

    def weights(self) -> list[torch.Tensor]:
        return [layer.weight for layer in self.layers]

    def biases(self) -> list[torch.Tensor]:
        return [layer.bias for layer in self.layers]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(M, B, in_dim) -> (M, B, out_dim): one autograd node where the activations
        allow (:mod:`algos.common.mlp_node`, the same numbers), else layer by layer."""
        activations = self.layer_activations()
        if activations is not None:
            return mlp_apply(x, self.weights(), self.biases(), activations)
        last = len(self.layers) - 1
        for index, layer in enumerate(self.layers):
            x = batched_affine(x, layer.weight, layer.bias)  # (M, B, sizes[index + 1])
            if index < last:
                x = self._hidden_function(x)
        if self._output_function is not None:
            x = self._output_function(x)
        return x

    @classmethod
    @leaves_global_rng
    def from_sequentials(
        cls,
        networks: Sequence[nn.Sequential],
        activation: Activation = "relu",
        output_activation: Activation | None = None,
    ) -> BatchedMLP:
        """Stack MLPs built by :func:`algos.common.networks.mlp` (same sizes and activations)."""
        if not networks:
            raise SuiteError("from_sequentials needs at least one network")
        linears_per_network = [
            [module for module in network if isinstance(module, nn.Linear)] for network in networks
        ]
        for network, linears in zip(networks, linears_per_network):
            _check_activations(network, len(linears), activation, output_activation)
        first = linears_per_network[0]
        sizes = [first[0].in_features, *(linear.out_features for linear in first)]
        for linears in linears_per_network:
            if [linears[0].in_features, *(linear.out_features for linear in linears)] != sizes:
                raise SuiteError("from_sequentials needs networks of one layout")
        ensemble = cls(
            len(networks), sizes[0], sizes[1:-1], sizes[-1], activation, output_activation
        )
        with torch.no_grad():
            for index, layer in enumerate(ensemble.layers):
                layer.weight.copy_(
                    torch.stack([linears[index].weight.t() for linears in linears_per_network])
                )  # (M, in, out)
                layer.bias.copy_(
                    torch.stack([linears[index].bias for linears in linears_per_network])[:, None]
                )  # (M, 1, out)
        return ensemble

    @leaves_global_rng
    def member_sequential(self, member: int) -> nn.Sequential:
        """Member ``member`` as the unbatched ``networks.mlp`` (weights copied)."""
        network = mlp(
            self.sizes[0], self.sizes[1:-1], self.sizes[-1], self.activation, self.output_activation
        )
        linears = [module for module in network if isinstance(module, nn.Linear)]
        with torch.no_grad():
            for linear, layer in zip(linears, self.layers, strict=True):
                fresh = layer.member_linear(member)
                linear.weight.copy_(fresh.weight)
                linear.bias.copy_(fresh.bias)
        return network


# ---------------------------------------------------------------------------
# The actor
# ---------------------------------------------------------------------------


def member_noise(
    generators: Sequence[torch.Generator],
    shape: Sequence[int],
    *,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Standard normal noise (K, *shape), slice k drawn from ``generators[k]``.

    Slice k equals ``torch.randn(shape, generator=generators[k])``, the draw an
    unbatched actor with that generator makes, so member k's noise stream is
    the unbatched run's.
    """
    return torch.stack(
        [torch.randn(tuple(shape), generator=generator, dtype=dtype) for generator in generators]
    )


class BatchedSquashedGaussianActor(nn.Module):
    """K tanh-squashed Gaussian actors, the batched ``networks.SquashedGaussianActor``.

    A batched trunk (hidden activation after its last layer too) feeds one
    fused head of width 2 * act_dim: columns [:act_dim] are the mean head,
    [act_dim:] the log-std head (clamped), so the two heads cost one product.
    """

    def __init__(
        self,
        members: int,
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
        hidden = tuple(int(width) for width in hidden)
        self.members = int(members)
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.hidden = hidden
        self.activation = activation
        self.log_std_min = float(log_std_min)
        self.log_std_max = float(log_std_max)
        self.trunk: BatchedMLP | None = (
            BatchedMLP(members, obs_dim, hidden[:-1], hidden[-1], activation, activation)
            if hidden
            else None
        )
        features = hidden[-1] if hidden else obs_dim
        self.head = BatchedLinear(members, features, 2 * self.act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pre-tanh mean and the clamped log-std, both (K, B, act_dim)."""
        activations = None if self.trunk is None else self.trunk.layer_activations()
        if activations is not None:  # trunk and heads as one autograd node
            heads = mlp_apply(
                obs, [*self.trunk.weights(), self.head.weight],
                [*self.trunk.biases(), self.head.bias], (*activations, None),
            )  # (K, B, 2 act_dim)
        else:
            features = obs if self.trunk is None else self.trunk(obs)  # (K, B, hidden[-1])
            heads = batched_affine(features, self.head.weight, self.head.bias)
        mean, log_std = heads.split(self.act_dim, dim=-1)  # (K, B, act_dim) each
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample_with_noise(
        self, obs: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """a = tanh(mean + std * noise) and log pi(a|s): (K, B, act_dim) and (K, B).

        ``noise`` is (K, B, act_dim); gradients flow through both outputs.
        """
        mean, log_std = self(obs)
        pre_tanh = mean + log_std.exp() * noise  # (K, B, act_dim)
        return torch.tanh(pre_tanh), squashed_gaussian_log_prob(noise, log_std, pre_tanh)

    def sample(
        self, obs: torch.Tensor, *, generators: Sequence[torch.Generator]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample per member, member k's noise from ``generators[k]``."""
        if len(generators) != self.members:
            raise SuiteError(f"sample needs {self.members} generators, got {len(generators)}")
        noise = member_noise(generators, (obs.shape[1], self.act_dim), dtype=obs.dtype)
        return self.sample_with_noise(obs, noise)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """tanh(mean), (K, B, act_dim)."""
        mean, _ = self(obs)
        return torch.tanh(mean)

    @classmethod
    @leaves_global_rng
    def from_actors(cls, actors: Sequence[SquashedGaussianActor]) -> BatchedSquashedGaussianActor:
        """Stack unbatched actors of one layout (weights copied, member k = ``actors[k]``)."""
        if not actors:
            raise SuiteError("from_actors needs at least one actor")
        first = actors[0]
        if any(
            (actor.log_std_min, actor.log_std_max) != (first.log_std_min, first.log_std_max)
            for actor in actors
        ):
            raise SuiteError("from_actors needs actors with one log-std clamp")
        hidden, obs_dim, activation = trunk_layout(first.trunk, first.mean_head)
        ensemble = cls(
            len(actors),
            obs_dim,
            first.act_dim,
            hidden,
            activation,
            first.log_std_min,
            first.log_std_max,
        )
        stack_two_head_actors(ensemble, actors, "log_std_head")
        return ensemble

    @leaves_global_rng
    def member_actor(self, member: int) -> SquashedGaussianActor:
        """Member ``member`` as an unbatched actor (weights copied)."""
        actor = SquashedGaussianActor(
            self.obs_dim,
            self.act_dim,
            self.hidden,
            self.activation,
            self.log_std_min,
            self.log_std_max,
        )
        copy_member_of_two_head_actors(self, member, actor, "log_std_head")
        return actor


def activation_name(network: nn.Sequential) -> str:
    """The name in ACTIVATIONS of the first activation module of ``network``."""
    for module in network:
        for name, module_type in ACTIVATIONS.items():
            if type(module) is module_type:
                return name
    raise SuiteError("cannot tell the activation of a network without a named one")

# Actors of two heads on a trunk (the squashed Gaussian's mean and log-std; CVPO's mean
# and Cholesky factor), stacked as a batched trunk and one head whose outputs are the
# first head's then the second's: what from_actors and member_actor copy, exactly.


def trunk_layout(trunk: nn.Module, first_head: nn.Linear) -> tuple[tuple[int, ...], int, str]:
    """(hidden sizes, obs_dim, activation) of an unbatched actor's trunk; an
    ``nn.Identity`` trunk has no hidden layer (the head reads the observation)."""
    linears = [] if isinstance(trunk, nn.Identity) else [
        module for module in trunk if isinstance(module, nn.Linear)]
    hidden = tuple(linear.out_features for linear in linears)
    obs_dim = linears[0].in_features if linears else first_head.in_features
    return hidden, obs_dim, activation_name(trunk) if linears else "relu"


def stack_two_head_actors(ensemble: nn.Module, actors: Sequence[nn.Module],
                          second_head: str) -> None:
    """Copy ``actors`` (member k = ``actors[k]``) into ``ensemble``'s trunk and fused head."""
    with torch.no_grad():
        if ensemble.trunk is not None:
            trunk = BatchedMLP.from_sequentials(
                [actor.trunk for actor in actors], ensemble.activation, ensemble.activation
            )
            ensemble.trunk.load_state_dict(trunk.state_dict())
        means = BatchedLinear.from_linears([actor.mean_head for actor in actors])
        seconds = BatchedLinear.from_linears([getattr(actor, second_head) for actor in actors])
        ensemble.head.weight.copy_(torch.cat([means.weight, seconds.weight], dim=-1))
        ensemble.head.bias.copy_(torch.cat([means.bias, seconds.bias], dim=-1))


def copy_member_of_two_head_actors(ensemble: nn.Module, member: int, actor: nn.Module,
                                   second_head: str) -> None:
    """Copy ``ensemble``'s member ``member`` into the unbatched ``actor``."""
    act_dim = ensemble.act_dim
    with torch.no_grad():
        if ensemble.trunk is not None:
            actor.trunk.load_state_dict(ensemble.trunk.member_sequential(member).state_dict())
        weight = ensemble.head.weight[member]  # (features, act_dim + the second head's)
        bias = ensemble.head.bias[member, 0]
        actor.mean_head.weight.copy_(weight[:, :act_dim].t())
        actor.mean_head.bias.copy_(bias[:act_dim])
        getattr(actor, second_head).weight.copy_(weight[:, act_dim:].t())
        getattr(actor, second_head).bias.copy_(bias[act_dim:])



# ---------------------------------------------------------------------------
# The critics
# ---------------------------------------------------------------------------


class BatchedQEnsemble(nn.Module):
    """H Q networks on concat(obs, action) for each of K members, fused into one MLP.

    Head h of member k is member k * H + h of one :class:`BatchedMLP`, so all
    K * H networks run in three batched products. H = 2 is SAC's twin Q
    (heads 0, 1 = Q^1, Q^2); H = 4 holds DS-AHP-SAC's streams (0, 1 the
    navigation twin, 2, 3 the safety twin). Heads are independent networks:
    they share only their input.
    """

    def __init__(
        self,
        members: int,
        heads: int,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (64, 64),
        activation: Activation = "relu",
    ) -> None:
        super().__init__()
        if heads < 1:
            raise SuiteError(f"a Q ensemble needs at least one head, got {heads}")
        self.members = int(members)
        self.heads = int(heads)
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.hidden = tuple(int(width) for width in hidden)
        self.activation = activation
        self.network = BatchedMLP(
            self.members * self.heads, obs_dim + act_dim, self.hidden, 1, activation
        )

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q_h(s, a) of every member and head: obs (K, B, obs_dim), action (K, B, act_dim) -> (K, H, B)."""
        members, batch = obs.shape[0], obs.shape[1]
        # Every head of a member reads the same input: one cat of the expanded
        # obs and action writes it once per head, (K, H, B, D), laid out as the
        # K * H members of the fused MLP.
        inputs = torch.cat(
            [
                obs.unsqueeze(1).expand(members, self.heads, batch, obs.shape[-1]),
                action.unsqueeze(1).expand(members, self.heads, batch, action.shape[-1]),
            ],
            dim=-1,
        )  # (K, H, B, obs_dim + act_dim)
        values = self.network(inputs.view(members * self.heads, batch, -1))  # (K * H, B, 1)
        return values.view(members, self.heads, batch)

    @classmethod
    @leaves_global_rng
    def from_sequentials(
        cls,
        networks: Sequence[Sequence[nn.Sequential]],
        *,
        obs_dim: int,
        act_dim: int,
        activation: Activation = "relu",
    ) -> BatchedQEnsemble:
        """Head h of member k is ``networks[k][h]``, a ``networks.mlp`` on obs_dim + act_dim inputs."""
        if not networks or not networks[0]:
            raise SuiteError("from_sequentials needs at least one member and one head")
        heads = len(networks[0])
        if any(len(member) != heads for member in networks):
            raise SuiteError("every member needs the same number of heads")
        fused = BatchedMLP.from_sequentials(
            [network for member in networks for network in member], activation
        )
        if fused.sizes[0] != obs_dim + act_dim or fused.sizes[-1] != 1:
            raise SuiteError(
                f"Q networks map {fused.sizes[0]} inputs to {fused.sizes[-1]}, "
                f"not obs_dim + act_dim = {obs_dim + act_dim} to 1"
            )
        ensemble = cls(len(networks), heads, obs_dim, act_dim, fused.sizes[1:-1], activation)
        ensemble.network.load_state_dict(fused.state_dict())
        return ensemble

    @classmethod
    @leaves_global_rng
    def from_twin_qs(
        cls,
        twins: Sequence[Sequence[TwinQ]],
        *,
        obs_dim: int,
        act_dim: int,
        activation: Activation = "relu",
    ) -> BatchedQEnsemble:
        """Member k's heads are ``q1, q2`` of each ``TwinQ`` in ``twins[k]``, in order.

        SAC: ``[[critic_k] for k]`` (H = 2). DS-AHP-SAC: ``[[nav_k, safe_k] for k]``
        (H = 4: nav Q^1, nav Q^2, safe Q^1, safe Q^2).
        """
        return cls.from_sequentials(
            [[q for twin in member for q in (twin.q1, twin.q2)] for member in twins],
            obs_dim=obs_dim,
            act_dim=act_dim,
            activation=activation,
        )

    @leaves_global_rng
    def member_head(self, member: int, head: int) -> nn.Sequential:
        """Head ``head`` of member ``member`` as an unbatched ``networks.mlp`` (weights copied)."""
        return self.network.member_sequential(member * self.heads + head)

    @leaves_global_rng
    def member_twin_q(self, member: int, first_head: int = 0) -> TwinQ:
        """Heads ``first_head``, ``first_head + 1`` of ``member`` as an unbatched ``TwinQ``."""
        twin = TwinQ(self.obs_dim, self.act_dim, self.hidden, self.activation)
        twin.q1.load_state_dict(self.member_head(member, first_head).state_dict())
        twin.q2.load_state_dict(self.member_head(member, first_head + 1).state_dict())
        return twin
