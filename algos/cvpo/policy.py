"""CVPO's policy, one member's and K members' stacked, and a finished member's final policy.

[As the original's CholeskyGaussianActor] a Gaussian with a state-dependent
mean mu(s) = tanh(.) and a full covariance Sigma(s) = L L^T, L(s) lower
triangular with diagonal softplus(.) + ``min_std``. Action bounds by
**clipping** [ours]: a sample a ~ pi is unbounded and is what the E-step and
the M-step's likelihoods use; the env, the replay buffer and every critic see
clip(a), so Q(s, a) means Q(s, clip(a)) exactly and no critic is ever asked
about an action outside the box. The mean is kept inside the box by the tanh.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from algos.common.ensemble import (
    BatchedLinear,
    BatchedMLP,
    copy_member_of_two_head_actors,
    leaves_global_rng,
    stack_two_head_actors,
    trunk_layout,
)
from algos.common.networks import Activation, Linear, mlp
from algos.common.products import batched_affine
from algos.common.sac_family import DeterministicActorPolicy
from algos.cvpo.entry_major import GaussianEntries
from suite.errors import SuiteError


class CholeskyGaussianActor(nn.Module):
    """One member's pi(a|s) = N(mu(s), L(s) L(s)^T), mu = tanh(.) in the unit box, L lower triangular.

    A shared MLP trunk feeds a mean head (A outputs) and a Cholesky head
    (A (A + 1) / 2 outputs filling the lower triangle); the diagonal of L is
    softplus(.) + ``min_std`` > 0, the entries below it are free. Members are
    built as this module (so a member's initial weights follow from its network
    seed alone) and stacked into a :class:`BatchedCholeskyGaussianActor`; a
    finished member's final policy is this module again.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (128, 128),
        activation: Activation = "relu",
        min_std: float = 1e-4,
    ) -> None:
        super().__init__()
        hidden = tuple(hidden)
        if hidden:
            self.trunk: nn.Module = mlp(
                obs_dim, hidden[:-1], hidden[-1], activation, output_activation=activation
            )
            features = hidden[-1]
        else:
            self.trunk = nn.Identity()
            features = obs_dim
        self.act_dim = int(act_dim)
        self.min_std = float(min_std)
        self.mean_head = Linear(features, self.act_dim)
        self.cholesky_head = Linear(features, self.act_dim * (self.act_dim + 1) // 2)
        rows, columns = torch.tril_indices(self.act_dim, self.act_dim)
        self.register_buffer("_rows", rows, persistent=False)
        self.register_buffer("_columns", columns, persistent=False)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean (B, A) and the Cholesky factor L (B, A, A) of pi(.|s)."""
        features = self.trunk(obs)  # (B, hidden[-1])
        mean = torch.tanh(self.mean_head(features))  # (B, A)
        entries = self.cholesky_head(features)  # (B, A (A + 1) / 2)
        lower = entries.new_zeros(entries.shape[0], self.act_dim, self.act_dim)
        lower[:, self._rows, self._columns] = entries  # fill the lower triangle
        diagonal = F.softplus(torch.diagonal(lower, dim1=-2, dim2=-1)) + self.min_std  # (B, A)
        scale_tril = torch.tril(lower, diagonal=-1) + torch.diag_embed(diagonal)  # (B, A, A)
        return mean, scale_tril


class BatchedCholeskyGaussianActor(nn.Module):
    """K :class:`CholeskyGaussianActor`: obs (K, B, obs_dim) -> mean (K, B, A), L (K, B, A, A).

    A batched trunk (activation after its last layer too) feeds one fused head
    of width A + A (A + 1) / 2: columns [:A] are the mean head, [A:] the
    Cholesky head, filled into the lower triangle as one member's actor does.
    """

    def __init__(
        self,
        members: int,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (128, 128),
        activation: str = "relu",
        min_std: float = 1e-4,
    ) -> None:
        super().__init__()
        hidden = tuple(int(width) for width in hidden)
        self.members = int(members)
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.hidden = hidden
        self.activation = activation
        self.min_std = float(min_std)
        self.trunk: BatchedMLP | None = (
            BatchedMLP(members, obs_dim, hidden[:-1], hidden[-1], activation, activation)
            if hidden
            else None
        )
        features = hidden[-1] if hidden else obs_dim
        self.head = BatchedLinear(members, features, act_dim + act_dim * (act_dim + 1) // 2)
        rows, columns = torch.tril_indices(self.act_dim, self.act_dim)
        self.register_buffer("_rows", rows, persistent=False)
        self.register_buffer("_columns", columns, persistent=False)
        # where the diagonal entries sit among the Cholesky head's outputs
        self.register_buffer(
            "_diagonal_positions", (rows == columns).nonzero()[:, 0], persistent=False
        )

    def heads(self, obs: torch.Tensor) -> torch.Tensor:
        """The fused head's outputs (K, B, A + A (A + 1) / 2), before tanh and softplus."""
        features = obs if self.trunk is None else self.trunk(obs)  # (K, B, features)
        return batched_affine(features, self.head.weight, self.head.bias)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean (K, B, A) and the Cholesky factor L (K, B, A, A) of each member's pi(.|s)."""
        heads = self.heads(obs)
        act_dim = self.act_dim
        mean = torch.tanh(heads[..., :act_dim])  # (K, B, A)
        entries = heads[..., act_dim:]  # (K, B, A (A + 1) / 2)
        lower = entries.new_zeros(*entries.shape[:-1], act_dim, act_dim)
        lower[..., self._rows, self._columns] = entries  # fill the lower triangle
        diagonal = F.softplus(torch.diagonal(lower, dim1=-2, dim2=-1)) + self.min_std  # (K, B, A)
        scale_tril = torch.tril(lower, diagonal=-1) + torch.diag_embed(diagonal)  # (K, B, A, A)
        return mean, scale_tril

    def entries(self, obs: torch.Tensor) -> GaussianEntries:
        """What :meth:`forward` gives, entry-major (see :func:`entry_major_matrices`), with log det L."""
        act_dim = self.act_dim
        columns = self.heads(obs).movedim(-1, 0).contiguous()  # (A + A (A + 1) / 2, K, B)
        mean = torch.tanh(columns[:act_dim])  # (A, K, B)
        diagonal = (
            F.softplus(columns[act_dim + self._diagonal_positions]) + self.min_std
        )  # (A, K, B)
        zero = columns.new_zeros(columns.shape[1:])
        blocks = [zero] * (act_dim * act_dim)
        for position, (row, column) in enumerate(zip(self._rows.tolist(), self._columns.tolist())):
            blocks[row * act_dim + column] = (
                diagonal[row] if row == column else columns[act_dim + position]
            )
        scale_tril = torch.stack(blocks).view(act_dim, act_dim, *columns.shape[1:])
        return GaussianEntries(mean, scale_tril, diagonal.log().sum(dim=0))

    @classmethod
    @leaves_global_rng
    def from_actors(cls, actors: Sequence[CholeskyGaussianActor]) -> BatchedCholeskyGaussianActor:
        """Stack actors of one layout (weights copied, member k = ``actors[k]``)."""
        if not actors:
            raise SuiteError("from_actors needs at least one actor")
        first = actors[0]
        hidden, obs_dim, activation = trunk_layout(first.trunk, first.mean_head)
        if any(actor.min_std != first.min_std for actor in actors):
            raise SuiteError("from_actors needs actors with one min_std")
        ensemble = cls(len(actors), obs_dim, first.act_dim, hidden, activation, first.min_std)
        stack_two_head_actors(ensemble, actors, "cholesky_head")
        return ensemble

    @leaves_global_rng
    def member_actor(self, member: int) -> CholeskyGaussianActor:
        """Member ``member`` as a :class:`CholeskyGaussianActor` (weights copied)."""
        actor = CholeskyGaussianActor(
            self.obs_dim, self.act_dim, self.hidden, self.activation, self.min_std
        )
        copy_member_of_two_head_actors(self, member, actor, "cholesky_head")
        return actor


def sample_actions(
    mean: torch.Tensor, scale_tril: torch.Tensor, noise: torch.Tensor
) -> torch.Tensor:
    """a = mean + L noise, unclipped: ``mean`` (..., A), ``scale_tril`` (..., A, A),
    ``noise`` (..., S, A) standard normal -> (..., S, A)."""
    return mean.unsqueeze(-2) + noise @ scale_tril.transpose(-2, -1)


class CholeskyActorPolicy(DeterministicActorPolicy):
    """A finished member's final actor as an unbatched algorithm, for held-out evaluation.

    Acts with the mean mu(s), scaled to the env's box; it does not learn.
    """

    def unit_action(self, obs: torch.Tensor) -> np.ndarray:
        mean, _ = self.actor(obs)
        return mean[0].numpy()
