"""Seed-batched CVPO, SPEC 4.6: K runs of :mod:`algos.cvpo` trained as one ensemble.

Symbols: K = members (seeds), B = batch, S = action samples per state
(``action_samples``, :mod:`algos.cvpo`'s K), S' = next-action samples
(``next_action_samples``, its K'), A = action dim, H = Q heads per member.

The equations are :mod:`algos.cvpo`'s (4.6a)-(4.6k), applied to every member
k = 1..K with its own mini-batch, its own samples a ~ pi_old,k, its own
E-step dual (eta_k, lam_k), its own M-step multipliers (alpha_mu,k,
alpha_sigma,k) and its own networks. Expectations are batch means within a
member; the optimised objectives are sums over members,

    (4.6c)  L_Q      = sum_k sum_i MSE(Q_r,k^i, y_r,k) + sum_k sum_i MSE(Q_c,k^i, y_c,k)
    (4.6i)  L_theta  = sum_k -(J_k + alpha_mu,k (kl_mean - KL_mu,k) + alpha_sigma,k (kl_cov - KL_Sigma,k))

so d L / d theta_k = d L_k / d theta_k: member k takes the step its unbatched
run takes on the same batch and samples (to float32 rounding; see *Numerics*).

**The dual** (4.6e) is solved per member by the unbatched
:func:`algos.cvpo.solve_e_step_dual` (scipy, SLSQP by default), warm-started
from that member's previous (eta, lam): K separate solves, so a member's
solution is exactly what the unbatched solver returns for its Q values. Not a
vectorised solver: SLSQP stops where its change in g falls below ``tol``,
which leaves eta determined only to about sqrt(tol) (g is flat at its
minimum), so another solver, or the same one on other iterates, would not
reproduce the unbatched run's eta to float32 rounding. The K solves cost about
1 ms each (a tenth of the batched update).

**Networks.** A :class:`BatchedCholeskyGaussianActor` (the actor and pi_old)
and two :class:`~algos.common.ensemble.BatchedQEnsemble` of H = 2 heads per
member, the reward twin and the cost twin, each with its target. Adams over
stacked tensors are K independent Adams (elementwise; see
:mod:`algos.common.ensemble`): one for the actor, one for both critics with a
parameter group each (their learning rates may differ); torch's single-tensor
Adam, not the fused one, so that a member's run does not depend on K (see
``SeedBatchedCVPO.__init__``).

**Member k is the unbatched run with rng ``rngs[k]``.** From ``rngs[k]``
member k draws what ``CVPO.__init__`` draws from ``rng``, in its order (the
same four draws as SAC: :func:`algos.batched_sac.sac_member_streams`): the
network seed (actor, reward twin, cost twin built under it, so the initial
weights are the unbatched ones bit for bit), the action-noise generator, the
update-noise generator and the replay-sampling generator; warm-up actions are
then drawn from ``rngs[k]`` itself. Per update member k draws, as the
unbatched update does and in its order, its mini-batch from its sampling
generator, then from its update generator the noise of the next actions
a' ~ pi_old(.|s') (B, S', A) and then that of the E-step's actions
a ~ pi_old(.|s) (B, S, A) (``torch.randn`` with its generator, the draws of
:func:`algos.cvpo.sample_actions`); each ``act`` after the warm-up draws
(1, 1, A) from its action generator.

**Order within an update.** As the unbatched one, except that the E-step's
samples and target-critic values are computed before the critic step instead
of after it: they read only pi_old and the target critics, which the critic
step does not change, so the values are the same. That lets one pass of
pi_old cover s' and s.

**The target critics' pass** (:func:`member_target_q_values`), where half of
an unbatched update goes: B (S + S') = 10240 state-action pairs per member
through 4 networks (both twins). It is ``CVPO._q_values``' maths, reorganised:

- the first layer's obs part W_obs s + b is computed once per state and
  broadcast over its samples, so per pair only the action part W_act clip(a)
  is a product (A = 2 columns instead of obs_dim + A = 25);
- each network runs as plain 2-D products on chunks of ``_CHUNK_ROWS`` pairs,
  whose activations stay in the L2 cache between layers (one ``baddbmm`` over
  all K * 4 networks and 8192 pairs at once, 42 MB a layer, ran at a third of
  the speed; chunked ``baddbmm`` over the networks was still 25 % slower than
  per-network ``mm``); a finished member's networks are skipped;
- bias and ReLU in one pass (``aten::_add_relu_``) and the output layer as
  ``mv`` with its bias added once per network (``addmv`` took twice as long).

**The M-step** (:func:`member_m_step_iterations`) evaluates (4.6g-h) from the
statistics of the weighted samples, as :func:`algos.cvpo.m_step_terms` does,
on small matrices stored entry-major (see the section's comment): (K, B, A, A)
ops on 1280 2 x 2 matrices cost 30-140 us each, about their overhead; the
parts that depend only on pi_old are computed once per update
(:class:`OldPolicyTerms`), and L^-1 by forward substitution
(:func:`tril_inverse`) instead of a LAPACK triangular solve per state. The
multipliers (4.6j) are (K,) float64 tensors updated with the unbatched
arithmetic, so no ``.item()`` per iteration and member; a non-finite KL of an
active member raises as the unbatched run does, checked once after the
iterations.

**Numerics.** Member k's warm-up (uniform actions from its rng) is the
unbatched run's bit for bit. Once learning starts, values agree to float32
rounding only: batched products and the reorganised sums above round
differently from the unbatched code (Q values about 1e-7 relative). A
member's run does not depend on the other members, nor on K, bit for bit
(tested for K = 2 and 4): every product and reduction is within a member and
of a size independent of K, torch's elementwise kernels run a tensor's tail
as a partial vector (the same rounding as its body: checked for tanh,
softplus, exp and log), and the optimiser is elementwise; but not the fused
Adam (see ``SeedBatchedCVPO.__init__``). Two places amplify that: KL_Sigma (about 1e-4) is a difference of
O(1) terms, so it is known to about 1e-8 absolute, which alpha_sigma's step
(``alpha_sigma_lr`` = 1000) turns into about 1e-5; and the dual's stopping
point moves with its inputs (above). The tests bound both.

**Lockstep and finished members** as in :class:`algos.batched_sac.SeedBatchedSAC`:
all active members are due the same updates at the same step (a member out of
lockstep is refused); a finished member's actor is copied out at
:meth:`SeedBatchedCVPO.finish` (that is :meth:`SeedBatchedCVPO.policy`), and
its slot goes on computing on its last mini-batch with zero noise, its dual
not solved and its target-critic values not computed (zeros): all of it is
discarded, and nothing crosses members.

**Speed** (one update at the SPEC defaults on nav2d's dims: obs 23, A = 2,
B = 256, S = 32, S' = 8; one torch thread; medians of thread CPU time over
interleaved repeats on the shared 2-core Xeon; ``pytest -m slow -s
tests/algos/test_batched_cvpo.py`` prints them): K = 1 through
:mod:`algos.cvpo` 33-43 ms, K = 5 here 66-86 ms, 1.93-2.00x one unbatched
update in every run (0.39x per member; the absolute times swing with the
machine's other load, the ratio much less). Of the K = 5 update: the target
critics' pass about 40 %, the M-step 33 %, the K dual solves 8 %, the rest
(sampling, pi_old, the critic step, diagnostics) 19 %. Measured on the way
(same session, interleaved): the first batched version (per-network chunked
``mm``, but the M-step as :func:`algos.cvpo.m_step_terms` on (K, B, A, A) with
LAPACK solves) took 2.2x one update; the entry-major M-step took that part
from 30 to 18.5 ms (2.0x); bias + ReLU in one pass and ``mv`` for the output
layer took the critics' pass down 15 %; entry-major sampling and weighted
statistics 1 ms; 2048-row chunks, reused buffers, the pi_old terms hoisted
out of the iterations, one Adam for both critics and zeroing gradients in one
call a few % more (1.88-1.90x); then the single-tensor Adam instead of the
fused one, for K-independence, 3-4 % back. Tried and not kept: the first
layer as one batched product per state with W_obs s + b as a per-state
weight row (10 % slower), one first-layer product for a member's 4 networks
(13 % slower), oneDNN's fused linear + ReLU (slower than ``mm`` + one pass),
the bias folded into the product by a column of ones (no gain). What is left
is mostly the products themselves: the critics' pass does 1.7 GFLOP at K = 5
(about 11 ms at this CPU's 150 GFLOP/s for these shapes), the M-step's 5
actor forward and backward passes about 6 ms.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from algos.batched_sac import (
    MemberBatch,
    MemberStreams,
    lockstep_steps,
    member_critic_losses,
    sac_member_streams,
)
from algos.common.buffers import Batch, ReplayBuffer
from algos.common.ensemble import (
    BatchedLinear,
    BatchedMLP,
    BatchedQEnsemble,
    _activation_function,
    _activation_name,
    _leaves_global_rng,
    build_members,
    member_adam,
    polyak_update_,
)
from algos.common.networks import ActionScale, TwinQ, gradient_steps_due, target_copy
from algos.cvpo import (
    CholeskyGaussianActor,
    CVPOConfig,
    MStepTerms,
    aggregate_twin,
    critic_targets,
    e_step_weights,
    m_step_loss,
    q_cost_limit_for,
    solve_e_step_dual,
    weights_entropy,
    weights_kl_to_uniform,
)
from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition

_LOG_2PI = math.log(2.0 * math.pi)

# x <- relu(x + y) in one pass (an ATen op for the JIT's fusions); None if this torch lacks it.
_ADD_RELU = getattr(torch.ops.aten, "_add_relu_", None)


def _add_relu_(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """x <- relu(x + y), in place (y broadcast), returning x."""
    if _ADD_RELU is not None:
        return _ADD_RELU(x, y)
    return x.add_(y).relu_()


# Rows (state-action pairs) per chunk of the target critics' pass: 2048 x 64
# float32 activations are 1 MB, which stays in this CPU's 2 MB L2 between layers.
_CHUNK_ROWS = 2048

# What CVPO.update() reports, in its order.
CVPO_DIAGNOSTICS = (
    "critic_loss",
    "cost_critic_loss",
    "q_mean",
    "q_cost_mean",
    "eta",
    "lam",
    "dual_iterations",
    "e_step_kl",
    "weights_entropy",
    "weighted_q_cost",
    "q_cost_limit",
    "actor_loss",
    "weighted_log_likelihood",
    "kl_mean",
    "kl_cov",
    "alpha_mu",
    "alpha_sigma",
    "policy_std",
)


# ---------------------------------------------------------------------------
# The policy
# ---------------------------------------------------------------------------


class BatchedCholeskyGaussianActor(nn.Module):
    """K :class:`algos.cvpo.CholeskyGaussianActor`: obs (K, B, obs_dim) -> mean (K, B, A), L (K, B, A, A).

    A batched trunk (activation after its last layer too) feeds one fused head
    of width A + A (A + 1) / 2: columns [:A] are the mean head, [A:] the
    Cholesky head, filled into the lower triangle as the unbatched actor does.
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
        return torch.baddbmm(self.head.bias, features, self.head.weight)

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
    @_leaves_global_rng
    def from_actors(cls, actors: Sequence[CholeskyGaussianActor]) -> BatchedCholeskyGaussianActor:
        """Stack unbatched actors of one layout (weights copied, member k = ``actors[k]``)."""
        if not actors:
            raise SuiteError("from_actors needs at least one actor")
        first = actors[0]
        linears = (
            []
            if isinstance(first.trunk, nn.Identity)
            else [module for module in first.trunk if isinstance(module, nn.Linear)]
        )
        hidden = tuple(linear.out_features for linear in linears)
        obs_dim = linears[0].in_features if linears else first.mean_head.in_features
        activation = _activation_name(first.trunk) if linears else "relu"
        if any(actor.min_std != first.min_std for actor in actors):
            raise SuiteError("from_actors needs actors with one min_std")
        ensemble = cls(len(actors), obs_dim, first.act_dim, hidden, activation, first.min_std)
        with torch.no_grad():
            if ensemble.trunk is not None:
                trunk = BatchedMLP.from_sequentials(
                    [actor.trunk for actor in actors], activation, activation
                )
                ensemble.trunk.load_state_dict(trunk.state_dict())
            means = BatchedLinear.from_linears([actor.mean_head for actor in actors])
            choleskys = BatchedLinear.from_linears([actor.cholesky_head for actor in actors])
            ensemble.head.weight.copy_(torch.cat([means.weight, choleskys.weight], dim=-1))
            ensemble.head.bias.copy_(torch.cat([means.bias, choleskys.bias], dim=-1))
        return ensemble

    @_leaves_global_rng
    def member_actor(self, member: int) -> CholeskyGaussianActor:
        """Member ``member`` as an unbatched :class:`CholeskyGaussianActor` (weights copied)."""
        actor = CholeskyGaussianActor(
            self.obs_dim, self.act_dim, self.hidden, self.activation, self.min_std
        )
        with torch.no_grad():
            if self.trunk is not None:
                actor.trunk.load_state_dict(self.trunk.member_sequential(member).state_dict())
            weight = self.head.weight[member]  # (features, A + A (A + 1) / 2)
            bias = self.head.bias[member, 0]
            actor.mean_head.weight.copy_(weight[:, : self.act_dim].t())
            actor.mean_head.bias.copy_(bias[: self.act_dim])
            actor.cholesky_head.weight.copy_(weight[:, self.act_dim :].t())
            actor.cholesky_head.bias.copy_(bias[self.act_dim :])
        return actor


def member_sample_actions(
    mean: torch.Tensor, scale_tril: torch.Tensor, noise: torch.Tensor
) -> torch.Tensor:
    """:func:`algos.cvpo.sample_actions` with the noise given: a = mean + L noise, unclipped.

    ``mean`` (..., A), ``scale_tril`` (..., A, A), ``noise`` (..., S, A) -> (..., S, A).
    """
    return mean.unsqueeze(-2) + noise @ scale_tril.transpose(-2, -1)


# ---------------------------------------------------------------------------
# The target critics' pass
# ---------------------------------------------------------------------------


def _member_networks(
    ensemble: BatchedQEnsemble, member: int
) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
    """Head h of ``member`` as its layers' (weight (in, out), bias (out,)), h = 0 .. H - 1."""
    heads = []
    for head in range(ensemble.heads):
        index = member * ensemble.heads + head
        heads.append(
            [(layer.weight[index], layer.bias[index, 0]) for layer in ensemble.network.layers]
        )
    return heads


@torch.no_grad()
def member_target_q_values(
    reward_critic: BatchedQEnsemble,
    cost_critic: BatchedQEnsemble,
    groups: Sequence[tuple[torch.Tensor, torch.Tensor]],
    members: Sequence[int],
    *,
    cost_aggregation: str,
    activation: str,
    chunk_rows: int = _CHUNK_ROWS,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """min_i Q_r^i(s, clip(a_j)) and agg_i Q_c^i(s, clip(a_j)) of S actions per state, per member.

    ``groups`` holds (obs (K, N, obs_dim), actions (K, N, S, A)) pairs (their
    N and S may differ); for each, returns (q_reward, q_cost), both (K, N, S).
    ``CVPO._q_values`` for every member in ``members``; the other members' rows
    are zeros. The first layer's obs part is computed once per state.
    """
    outputs = []
    for obs, actions in groups:
        members_count, states, samples, _ = actions.shape
        outputs.append(
            (
                obs.new_zeros(members_count, states, samples),
                obs.new_zeros(members_count, states, samples),
            )
        )
    obs_dim = groups[0][0].shape[-1]
    for member in members:
        clipped = [actions[member].clamp(-1.0, 1.0) for _, actions in groups]  # (N, S, A) each
        for critic, slot, aggregation in (
            (reward_critic, 0, "min"),
            (cost_critic, 1, cost_aggregation),
        ):
            heads = _member_networks(critic, member)
            for group, ((obs, _), member_actions) in enumerate(zip(groups, clipped)):
                values = [
                    _head_values(
                        layers, obs[member], member_actions, obs_dim, activation, chunk_rows
                    )
                    for layers in heads
                ]  # (N, S) each
                q = values[0]
                for other in values[1:]:
                    q = aggregate_twin(q, other, aggregation)
                outputs[group][slot][member] = q
    return outputs


def _head_values(
    layers: list[tuple[torch.Tensor, torch.Tensor]],
    obs: torch.Tensor,
    actions: torch.Tensor,
    obs_dim: int,
    activation: str,
    chunk_rows: int,
) -> torch.Tensor:
    """One Q network on (obs (N, obs_dim), actions (N, S, A) clipped) -> (N, S), in chunks."""
    states, samples, act_dim = actions.shape
    function = _activation_function(activation)
    fused_relu = activation == "relu"
    first_weight, first_bias = layers[0]
    per_state = torch.addmm(first_bias, obs, first_weight[:obs_dim])  # (N, width) W_obs s + b
    action_weight = first_weight[obs_dim:]  # (A, width)
    flat_actions = actions.reshape(states * samples, act_dim)
    result = obs.new_empty(states, samples)
    flat_result = result.view(-1)
    states_per_chunk = max(1, chunk_rows // samples)
    rows_per_chunk = states_per_chunk * samples
    last = len(layers) - 1
    # Activation buffers reused by every chunk (written by out=), so they stay in cache.
    buffers = [obs.new_empty(rows_per_chunk, weight.shape[1]) for weight, _ in layers[:last]]
    output_weight = layers[last][0][:, 0]  # (width,)
    for chunk_actions, chunk_states, chunk_result in zip(
        flat_actions.split(rows_per_chunk),
        per_state.split(states_per_chunk),
        flat_result.split(rows_per_chunk),
    ):
        count = chunk_actions.shape[0]
        if last == 0:
            hidden = torch.mm(chunk_actions, action_weight)
            hidden.view(chunk_states.shape[0], samples, -1).add_(chunk_states.unsqueeze(1))
            chunk_result.copy_(hidden[:, 0])
            continue
        out = buffers[0] if count == rows_per_chunk else buffers[0][:count]
        hidden = torch.mm(chunk_actions, action_weight, out=out)  # (rows, width) W_act clip(a)
        by_state = hidden.view(chunk_states.shape[0], samples, -1)
        if fused_relu:  # one pass instead of an add and a ReLU
            _add_relu_(by_state, chunk_states.unsqueeze(1))
        else:
            hidden = function(by_state.add_(chunk_states.unsqueeze(1)).view_as(hidden))
        for index in range(1, last):
            weight, bias = layers[index]
            out = buffers[index] if count == rows_per_chunk else buffers[index][:count]
            hidden = torch.mm(hidden, weight, out=out)
            hidden = _add_relu_(hidden, bias) if fused_relu else function(hidden.add_(bias))
        # the output layer without its bias (a matrix-vector product: mv is about twice
        # as fast as addmv here); the bias is added once, below
        torch.mv(hidden, output_weight, out=chunk_result)
    if last > 0:
        result.add_(layers[last][1])
    return result


# ---------------------------------------------------------------------------
# The M-step, on small matrices stored entry-major
# ---------------------------------------------------------------------------
#
# The M-step's per-state algebra is on A x A matrices (A = 2 on nav2d) for
# K * B = 1280 states. Stored as (K, B, A, A), each torch op on them is a
# batched product of 1280 tiny matrices or an elementwise op over an inner axis
# of 2, both far slower than their arithmetic (30-140 us an op). Stored
# *entry-major*, (A, A, K, B) for a matrix and (A, K, B) for a vector, entry
# (i, j) of every state is one contiguous (K, B) block, and a product of small
# matrices is a broadcast multiply and a sum over the (short) leading axis:
# vectorised elementwise work over K * B.


def entry_major_matrices(matrices: torch.Tensor) -> torch.Tensor:
    """(..., A, A) -> (A, A, ...), contiguous."""
    return matrices.movedim((-2, -1), (0, 1)).contiguous()


def entry_major_vectors(vectors: torch.Tensor) -> torch.Tensor:
    """(..., A) -> (A, ...), contiguous."""
    return vectors.movedim(-1, 0).contiguous()


def _matmul(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """X Y for entry-major X (A, A, ...) and Y (A, A, ...) or a stack of them (T, A, A, ...)."""
    dims = x.dim()  # [i, j] + the state axes
    return (x.unsqueeze(-dims + 1) * y.unsqueeze(-dims - 1)).sum(dim=-dims)


def _matvec(x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """X v for an entry-major (A, A, ...) matrix and (A, ...) vector."""
    return (x * v.unsqueeze(0)).sum(dim=1)


def _trace_form(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """tr(X M X^T) = sum_ij (X M)_ij X_ij for entry-major X (A, A, ...) and M (A, A, ...)
    or a stack of them (T, A, A, ...) -> (...) or (T, ...)."""
    dims = x.dim()
    return (_matmul(x, m) * x).sum(dim=(-dims, -dims + 1))


def tril_inverse(scale_tril: torch.Tensor) -> torch.Tensor:
    """L^-1 of an entry-major lower-triangular L (A, A, ...) with a nonzero diagonal.

    Forward substitution: row i of X = L^-1 is (e_i - sum_{j<i} L_ij X_j) / L_ii,
    A vectorised steps (differentiable), instead of a LAPACK triangular solve
    per state.
    """
    act_dim = scale_tril.shape[0]
    identity = torch.eye(act_dim, dtype=scale_tril.dtype, device=scale_tril.device)
    extra = (1,) * (scale_tril.dim() - 2)
    rows: list[torch.Tensor] = []
    for i in range(act_dim):
        row = identity[i].view(act_dim, *extra)  # e_i, broadcast over the states
        for j in range(i):
            row = row - scale_tril[i, j] * rows[j]
        rows.append(row / scale_tril[i, i])
    return torch.stack(rows)


@dataclass(frozen=True)
class GaussianEntries:
    """A Gaussian per state, entry-major: mean (A, K, B), L (A, A, K, B), log det L (K, B)."""

    mean: torch.Tensor
    scale_tril: torch.Tensor
    log_det: torch.Tensor

    def narrow(self, start: int, length: int) -> GaussianEntries:
        """States ``start .. start + length - 1`` of every member (views)."""
        return GaussianEntries(
            self.mean.narrow(-1, start, length),
            self.scale_tril.narrow(-1, start, length),
            self.log_det.narrow(-1, start, length),
        )


def sample_entries(gaussian: GaussianEntries, noise: torch.Tensor) -> list[torch.Tensor]:
    """:func:`algos.cvpo.sample_actions` with the noise given, entry-major: a = mean + L noise.

    ``noise`` (K, B, S, A) -> the A action entries, each (K, B, S) (unclipped):
    a_i = mean_i + sum_{j <= i} L_ij noise_j.
    """
    noise = entry_major_vectors(noise)  # (A, K, B, S)
    act_dim = noise.shape[0]
    entries = []
    for i in range(act_dim):
        entry = torch.addcmul(
            gaussian.mean[i].unsqueeze(-1), gaussian.scale_tril[i, 0].unsqueeze(-1), noise[0]
        )
        for j in range(1, i + 1):
            entry.addcmul_(gaussian.scale_tril[i, j].unsqueeze(-1), noise[j])
        entries.append(entry)
    return entries


def weighted_statistics_entries(
    weights: torch.Tensor, actions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`algos.cvpo.weighted_action_statistics`, entry-major, for every member.

    ``weights`` (K, B, S), ``actions`` (A, K, B, S) -> a_bar (A, K, B) and
    C = sum_k q_k (a_k - a_bar)(a_k - a_bar)^T (A, A, K, B).
    """
    weighted_mean = (weights * actions).sum(dim=-1)  # (A, K, B)
    centred = actions - weighted_mean.unsqueeze(-1)  # (A, K, B, S)
    weighted_covariance = (weights * centred.unsqueeze(1) * centred.unsqueeze(0)).sum(dim=-1)
    return weighted_mean, weighted_covariance


@dataclass(frozen=True)
class OldPolicyTerms:
    """The parts of (4.6g-h) that depend only on pi_old and the weighted samples, entry-major.

    With a_bar, C the weights' statistics (:func:`weighted_statistics_entries`),
    d = a_bar - mu_old, X = L^-1 and X_old = L_old^-1, per state:

        sum_k q_k log N(a_k; mu, Sigma_old) = -(tr(X_old C X_old^T) + |X_old a_bar - X_old mu|^2) / 2
                                              - log det L_old - A log(2 pi) / 2
        sum_k q_k log N(a_k; mu_old, Sigma) = -tr(X (C + d d^T) X^T) / 2 - log det L - A log(2 pi) / 2
        KL_mu    = |X_old mu - X_old mu_old|^2 / 2
        KL_Sigma = (tr(X Sigma_old X^T) - A + 2 log det L - 2 log det L_old) / 2

    (:func:`algos.cvpo.expected_log_likelihood` with the covariance or the mean
    held at the old one, and :func:`algos.cvpo.decoupled_gaussian_kl`, since
    C + d d^T = sum_k q_k (a_k - mu_old)(a_k - mu_old)^T and
    |L^-1 L_old|_F^2 = tr(X Sigma_old X^T)). What does not depend on the new
    policy is computed here, once per update: X_old, X_old a_bar, X_old mu_old,
    [C + d d^T, Sigma_old], and the batch means of the constant terms.
    """

    inverse_old: torch.Tensor  # (A, A, K, B) X_old
    standardised_weighted_mean: torch.Tensor  # (A, K, B) X_old a_bar
    standardised_mean_old: torch.Tensor  # (A, K, B) X_old mu_old
    trace_matrices: torch.Tensor  # (2, A, A, K, B): C + d d^T, Sigma_old
    # (K,) mean_s [-tr(X_old C X_old^T) / 2 - log det L_old] - A log(2 pi)
    log_likelihood_constant: torch.Tensor
    kl_cov_constant: torch.Tensor  # (K,) mean_s [-log det L_old] - A / 2

    @classmethod
    def of(
        cls, weights: torch.Tensor, actions: torch.Tensor, old: GaussianEntries
    ) -> OldPolicyTerms:
        """From the E-step's weights (K, B, S), its actions entry-major (A, K, B, S)
        (the samples of ``old``) and pi_old itself."""
        act_dim = actions.shape[0]
        weighted_mean, weighted_covariance = weighted_statistics_entries(weights, actions)
        inverse_old = tril_inverse(old.scale_tril)
        offset = weighted_mean - old.mean  # (A, K, B) d
        trace_old = _trace_form(inverse_old, weighted_covariance)  # (K, B)
        return cls(
            inverse_old=inverse_old,
            standardised_weighted_mean=_matvec(inverse_old, weighted_mean),
            standardised_mean_old=_matvec(inverse_old, old.mean),
            trace_matrices=torch.stack(
                [
                    weighted_covariance + offset.unsqueeze(1) * offset.unsqueeze(0),
                    _matmul(old.scale_tril, old.scale_tril.transpose(0, 1)),
                ]
            ),
            log_likelihood_constant=(-0.5 * trace_old - old.log_det).mean(dim=-1)
            - act_dim * _LOG_2PI,
            kl_cov_constant=-old.log_det.mean(dim=-1) - 0.5 * act_dim,
        )


def member_m_step_terms(old: OldPolicyTerms, new: GaussianEntries) -> MStepTerms:
    """(4.6g-h) J, KL_mu and KL_Sigma per member, each (K,), for the new policy ``new``.

    :func:`algos.cvpo.m_step_terms` member by member (see :class:`OldPolicyTerms`).
    """
    standardised_mean = _matvec(old.inverse_old, new.mean)  # (A, K, B) X_old mu
    inverse = tril_inverse(new.scale_tril)  # (A, A, K, B) X = L^-1
    traces = _trace_form(inverse, old.trace_matrices)  # (2, K, B)
    mean_part = (old.standardised_weighted_mean - standardised_mean).pow(2).sum(dim=0)
    log_likelihood = -0.5 * (mean_part + traces[0]) - new.log_det  # (K, B), less the constant
    kl_mean = (standardised_mean - old.standardised_mean_old).pow(2).sum(dim=0)  # (K, B), x2
    kl_cov = 0.5 * traces[1] + new.log_det  # (K, B), less the constant
    return MStepTerms(
        log_likelihood.mean(dim=-1) + old.log_likelihood_constant,
        0.5 * kl_mean.mean(dim=-1),
        kl_cov.mean(dim=-1) + old.kl_cov_constant,
    )


def member_kl_multiplier_update(
    alpha: torch.Tensor, kl: torch.Tensor, bound: float, *, lr: float, upper: float
) -> torch.Tensor:
    """(4.6j) :func:`algos.cvpo.kl_multiplier_update` per member, in float64: (K,), (K,) -> (K,)."""
    return (alpha + lr * (kl.double() - bound)).clamp(0.0, upper)


def member_m_step_iterations(
    actor: BatchedCholeskyGaussianActor,
    optimizer: torch.optim.Optimizer,
    obs: torch.Tensor,
    old: OldPolicyTerms,
    alpha_mu: torch.Tensor,
    alpha_sigma: torch.Tensor,
    config: CVPOConfig,
    active: Sequence[int],
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """(4.6g-j) :func:`algos.cvpo.m_step_iterations` for every member at once.

    ``obs`` (K, B, obs_dim), ``old`` the E-step's :class:`OldPolicyTerms`;
    ``alpha_mu``, ``alpha_sigma`` (K,) float64. Updates ``actor`` in place;
    returns the new multipliers and (K,) diagnostics, the KLs measured after
    the last step. Raises ``FloatingPointError`` if an ``active`` member's KLs
    were not finite at some iteration, as the unbatched M-step does (checked
    once, after the iterations).
    """
    parameters = [parameter for group in optimizer.param_groups for parameter in group["params"]]
    measured = []
    for _ in range(config.m_step_iterations):
        terms = member_m_step_terms(old, actor.entries(obs))
        # (4.6j) on the KLs at the current parameters, then (4.6i) with the new alphas
        kl_mean, kl_cov = terms.kl_mean.detach(), terms.kl_cov.detach()
        measured.append(kl_mean + kl_cov)
        alpha_mu = member_kl_multiplier_update(
            alpha_mu, kl_mean, config.kl_mean, lr=config.alpha_mu_lr, upper=config.alpha_mu_max
        )
        alpha_sigma = member_kl_multiplier_update(
            alpha_sigma,
            kl_cov,
            config.kl_cov,
            lr=config.alpha_sigma_lr,
            upper=config.alpha_sigma_max,
        )
        loss = m_step_loss(
            terms,
            alpha_mu=alpha_mu.float(),
            alpha_sigma=alpha_sigma.float(),
            kl_mean_bound=config.kl_mean,
            kl_cov_bound=config.kl_cov,
        )  # (K,)
        zero_gradients(parameters)
        loss.sum().backward()
        optimizer.step()
    finite = torch.stack(measured).isfinite().all(dim=0)  # (K,)
    if not bool(finite[list(active)].all()):
        bad = [k for k in active if not bool(finite[k])]
        raise FloatingPointError(f"CVPO's M-step KLs are not finite for members {bad}")
    with torch.no_grad():
        new = actor.entries(obs)
        after = member_m_step_terms(old, new)
        # sqrt(diag(L L^T)): the norms of L's rows, (A, K, B)
        stds = new.scale_tril.pow(2).sum(dim=1).sqrt()
    diagnostics = {
        "actor_loss": loss.detach(),
        "weighted_log_likelihood": terms.weighted_log_likelihood.detach(),
        "kl_mean": after.kl_mean,
        "kl_cov": after.kl_cov,
        "alpha_mu": alpha_mu,
        "alpha_sigma": alpha_sigma,
        "policy_std": stds.mean(dim=(0, 2)),
    }
    return alpha_mu, alpha_sigma, diagnostics


def zero_gradients(parameters: Sequence[torch.Tensor]) -> None:
    """Zero the gradients in place (``zero_grad(set_to_none=False)`` in one fused call,
    without its per-group walk and profiler annotation: about 0.1 ms less a call)."""
    gradients = [parameter.grad for parameter in parameters if parameter.grad is not None]
    if gradients:
        torch._foreach_zero_(gradients)


# ---------------------------------------------------------------------------
# The seed-batched algorithm (suite.types.SeedBatchedAlgorithm)
# ---------------------------------------------------------------------------


class CholeskyActorPolicy:
    """A finished member's final actor as an unbatched algorithm, for held-out evaluation.

    Acts as ``CVPO.act(obs, deterministic=True)`` does (the mean mu(s), scaled
    to the env's box); it does not learn.
    """

    def __init__(self, actor: CholeskyGaussianActor, action_scale: ActionScale) -> None:
        self.actor = actor
        self.action_scale = action_scale

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        if not deterministic:
            raise SuiteError("a batched member's final policy acts deterministically only")
        obs_tensor = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, -1))
        with torch.inference_mode():
            mean, _ = self.actor(obs_tensor)
        return self.action_scale.to_env(mean[0].numpy())

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        raise SuiteError("a batched member's final policy does not learn")

    def update(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])


@dataclass
class _CVPOMember:
    """What one unbatched CVPO holds besides its networks and optimisers."""

    rng: np.random.Generator
    streams: MemberStreams
    buffer: ReplayBuffer
    eta: float
    lam: float
    env_steps: int = 0
    episodes_done: int = 0
    gradient_updates: int = 0
    pending_updates: int = 0
    finished: bool = False
    final_actor: CholeskyGaussianActor | None = None
    last_batch: Batch | None = None


class SeedBatchedCVPO:
    """K seeds of CVPO (SPEC 4.6) in lockstep, as one ensemble (see the module docstring).

    Built as the protocol says: ``SeedBatchedCVPO(observation_space=..., action_space=...,
    task=..., config=CVPOConfig(...), rngs=[...])``; member k is the ``CVPO`` built
    with ``rng=rngs[k]``.
    """

    Config = CVPOConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: CVPOConfig,
        rngs: Sequence[np.random.Generator],
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box):
            raise SuiteError(f"CVPO needs a Box observation space, got {observation_space!r}")
        rngs = list(rngs)
        if not rngs:
            raise SuiteError("a seed batch needs at least one member rng")
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim
        self.q_cost_limit = q_cost_limit_for(config, task)
        self.members = len(rngs)

        # Member k draws from rngs[k] what CVPO.__init__ draws, in its order.
        streams = [sac_member_streams(rng) for rng in rngs]

        def build() -> tuple[CholeskyGaussianActor, TwinQ, TwinQ]:
            # CVPO.__init__'s construction order: the actor, the reward twin, the cost twin.
            actor = CholeskyGaussianActor(
                self.obs_dim, self.act_dim, config.actor_hidden, config.activation, config.min_std
            )
            critic = TwinQ(self.obs_dim, self.act_dim, config.critic_hidden, config.activation)
            cost_critic = TwinQ(self.obs_dim, self.act_dim, config.critic_hidden, config.activation)
            return actor, critic, cost_critic

        unbatched = build_members([stream.network_seed for stream in streams], build)
        self.actor = BatchedCholeskyGaussianActor.from_actors([member[0] for member in unbatched])
        self.critic = BatchedQEnsemble.from_twin_qs(
            [[member[1]] for member in unbatched],
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            activation=config.activation,
        )
        self.cost_critic = BatchedQEnsemble.from_twin_qs(
            [[member[2]] for member in unbatched],
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            activation=config.activation,
        )
        self.actor_target = target_copy(self.actor)  # pi_old
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = target_copy(self.cost_critic)
        self._sources = [
            *self.critic.parameters(),
            *self.cost_critic.parameters(),
            *self.actor.parameters(),
        ]
        self._targets = [
            *self.critic_target.parameters(),
            *self.cost_critic_target.parameters(),
            *self.actor_target.parameters(),
        ]
        # Adam over the stacked tensors is K independent Adams (elementwise), in the
        # unbatched run's implementation: member_adam, not the fused kernel, which made
        # a member's run depend on K (a (K, 1, 5) head bias is all scalar tail at K = 2,
        # partly vectorised at K = 4). It costs about 0.2 ms a step (3-4 % of an update).
        self.actor_optimizer = member_adam(self.actor.parameters(), lr=config.actor_lr)
        # Both critics in one Adam, a parameter group each (their own learning rates):
        # Adam is per parameter, so this is the unbatched run's two Adams, one call.
        self.critic_optimizer = member_adam(
            [
                {"params": list(self.critic.parameters()), "lr": config.critic_lr},
                {"params": list(self.cost_critic.parameters()), "lr": config.cost_critic_lr},
            ])
        self._critic_parameters = [*self.critic.parameters(), *self.cost_critic.parameters()]
        # (4.6j) multipliers per member, float64 as the unbatched Python floats.
        self.alpha_mu = torch.zeros(self.members, dtype=torch.float64)
        self.alpha_sigma = torch.zeros(self.members, dtype=torch.float64)
        self._members = [
            _CVPOMember(
                rng,
                member_streams,
                ReplayBuffer(self.obs_dim, self.act_dim, config.buffer_capacity),
                eta=float(config.initial_eta),
                lam=float(config.initial_lam),
            )
            for rng, member_streams in zip(rngs, streams)
        ]

    # -- the SeedBatchedAlgorithm protocol ---------------------------------------

    def act(self, obs: np.ndarray, active: list[int]) -> np.ndarray:
        """Uniform during a member's warm-up (from its rng), else clip(a), a ~ pi(.|s) with its noise."""
        units = np.zeros((self.members, self.act_dim))
        warmup = self.config.warmup_steps
        learning = [k for k in active if self._members[k].env_steps >= warmup]
        for k in active:
            if self._members[k].env_steps < warmup:
                units[k] = self._members[k].rng.uniform(-1.0, 1.0, size=self.act_dim)
        if learning:
            # The draw CVPO.act makes: sample_actions(..., 1) = randn((1, 1, A)) per member.
            noise = torch.zeros(self.members, 1, 1, self.act_dim)  # the others' rows: unused
            for k in learning:
                noise[k] = torch.randn(
                    (1, 1, self.act_dim), generator=self._members[k].streams.act_generator
                )
            obs_tensor = torch.as_tensor(
                np.asarray(obs, dtype=np.float32).reshape(self.members, 1, self.obs_dim)
            )
            with torch.inference_mode():
                mean, scale_tril = self.actor(obs_tensor)  # (K, 1, A), (K, 1, A, A)
                action = member_sample_actions(mean, scale_tril, noise)  # (K, 1, 1, A)
            sampled = action[:, 0, 0].clamp(-1.0, 1.0).numpy()
            for k in learning:
                units[k] = sampled[k]
        return np.stack([self.action_scale.to_env(unit) for unit in units])

    def observe(
        self, member: int, transition: Transition, finished_episodes: list[EpisodeRecord]
    ) -> None:
        """As ``CVPO.observe``: store (action in the unit box), count, schedule updates."""
        state = self._members[member]
        transition = self.action_scale.unit_transition(transition)
        state.buffer.add(transition)
        state.env_steps += 1
        state.episodes_done += len(finished_episodes)
        state.pending_updates += gradient_steps_due(state.env_steps, self.config)

    def update(self, active: list[int]) -> list[dict[str, float]]:
        """As ``CVPO.update`` for every active member, their updates taken together."""
        reports: list[dict[str, float]] = [{} for _ in range(self.members)]
        active = list(active)
        pending = {k: self._members[k].pending_updates for k in active}
        for k in active:
            self._members[k].pending_updates = 0
        steps = lockstep_steps(pending)
        if steps == 0 or len(self._members[active[0]].buffer) < self.config.batch_size:
            return reports
        totals = torch.zeros(len(CVPO_DIAGNOSTICS), self.members, dtype=torch.float64)
        for _ in range(steps):
            totals += self._update_step(active)
        means = (totals / steps).tolist()
        for k in active:
            reports[k] = {key: means[index][k] for index, key in enumerate(CVPO_DIAGNOSTICS)}
        return reports

    def finish(self, member: int) -> None:
        state = self._members[member]
        state.finished = True
        state.final_actor = self.actor.member_actor(member)

    def policy(self, member: int) -> CholeskyActorPolicy:
        final_actor = self._members[member].final_actor
        if final_actor is None:
            raise SuiteError(f"member {member} has not finished; it has no final policy yet")
        return CholeskyActorPolicy(final_actor, self.action_scale)

    # -- learning ----------------------------------------------------------------

    def _member_batch(self, active: Sequence[int]) -> MemberBatch:
        """An active member samples its own buffer with its own stream (as CVPO does); another
        member's slot gets its last batch again, or zeros if it never learned (discarded)."""
        batches = []
        for k, state in enumerate(self._members):
            if k in active:
                state.last_batch = state.buffer.sample(
                    self.config.batch_size, state.streams.sample_rng
                )
            elif state.last_batch is None:
                state.last_batch = _zero_batch(self.config.batch_size, self.obs_dim, self.act_dim)
            batches.append(state.last_batch)
        return MemberBatch.stack(batches)

    def _noise(self, active: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(K, B, S', A) and (K, B, S, A): each active member's draws from its update
        generator in the unbatched order (next actions, then E-step actions); zeros elsewhere."""
        config = self.config
        shape_next = (config.batch_size, config.next_action_samples, self.act_dim)
        shape_e = (config.batch_size, config.action_samples, self.act_dim)
        noise_next = torch.zeros(self.members, *shape_next)
        noise_e = torch.zeros(self.members, *shape_e)
        for k in active:
            generator = self._members[k].streams.update_generator
            torch.randn(shape_next, generator=generator, out=noise_next[k])
            torch.randn(shape_e, generator=generator, out=noise_e[k])
        return noise_next, noise_e

    def _update_step(self, active: Sequence[int]) -> torch.Tensor:
        """One update of every member; the diagnostics, (len(CVPO_DIAGNOSTICS), K) float64."""
        config = self.config
        batch = self._member_batch(active)
        noise_next, noise_e = self._noise(active)
        batch_size = config.batch_size

        # pi_old on s' and s at once, its samples, and the target critics on all of them
        # (before the critic step, which does not change pi_old or the targets).
        with torch.no_grad():
            policy_old = self.actor_target.entries(
                torch.cat([batch.next_obs, batch.obs], dim=1)
            )  # entry-major, over 2B states
            old = policy_old.narrow(batch_size, batch_size)  # pi_old at s
            next_actions = torch.stack(
                sample_entries(policy_old.narrow(0, batch_size), noise_next), dim=-1
            )  # (K, B, S', A)
            action_entries = sample_entries(old, noise_e)  # A entries, each (K, B, S)
            actions = torch.stack(action_entries, dim=-1)  # (K, B, S, A)
            (next_q_reward, next_q_cost), (q_reward, q_cost) = member_target_q_values(
                self.critic_target,
                self.cost_critic_target,
                [(batch.next_obs, next_actions), (batch.obs, actions)],
                active,
                cost_aggregation=config.cost_aggregation,
                activation=config.activation,
            )
            # (4.6a-b)
            target_reward, target_cost = critic_targets(
                batch.reward, batch.cost, batch.done, next_q_reward, next_q_cost, gamma=config.gamma
            )  # (K, B) each

        # (4.6c) both critics: disjoint graphs, so one backward gives each its own gradients
        q = self.critic(batch.obs, batch.action)  # (K, 2, B)
        cost_q = self.cost_critic(batch.obs, batch.action)  # (K, 2, B)
        loss_critic = member_critic_losses(q, target_reward)  # (K,)
        loss_cost_critic = member_critic_losses(cost_q, target_cost)  # (K,)
        zero_gradients(self._critic_parameters)
        (loss_critic.sum() + loss_cost_critic.sum()).backward()
        self.critic_optimizer.step()

        # (4.6d-f) E-step: each active member's dual by the unbatched solver
        q_reward_numpy, q_cost_numpy = q_reward.numpy(), q_cost.numpy()
        iterations = torch.zeros(self.members, dtype=torch.float64)
        for k in active:
            state = self._members[k]
            dual = solve_e_step_dual(
                q_reward_numpy[k],
                q_cost_numpy[k],
                epsilon=config.epsilon,
                q_cost_limit=self.q_cost_limit,
                lam_max=config.lam_max,
                initial_eta=state.eta,
                initial_lam=state.lam,
                eta_bounds=(config.eta_min, config.eta_max),
                method=config.dual_method,
                max_iterations=config.dual_max_iterations,
                tolerance=config.dual_tolerance,
            )
            state.eta, state.lam = dual.eta, dual.lam
            iterations[k] = dual.iterations
        eta = torch.tensor([state.eta for state in self._members], dtype=torch.float64)
        lam = torch.tensor([state.lam for state in self._members], dtype=torch.float64)
        weights = e_step_weights(
            q_reward, q_cost, eta.float()[:, None, None], lam.float()[:, None, None]
        )  # (K, B, S)

        # (4.6g-j) M-step
        with torch.no_grad():
            old_terms = OldPolicyTerms.of(weights, torch.stack(action_entries), old)
        self.alpha_mu, self.alpha_sigma, m_step = member_m_step_iterations(
            self.actor,
            self.actor_optimizer,
            batch.obs,
            old_terms,
            self.alpha_mu,
            self.alpha_sigma,
            config,
            active,
        )

        # (4.6k) targets: both critics' and pi_old, in one fused call
        polyak_update_(self._targets, self._sources, config.tau)
        for k in active:
            self._members[k].gradient_updates += 1

        with torch.no_grad():
            e_step = {
                "critic_loss": loss_critic.detach(),
                "cost_critic_loss": loss_cost_critic.detach(),
                "q_mean": q.detach().mean(dim=(1, 2)),
                "q_cost_mean": cost_q.detach().mean(dim=(1, 2)),
                "eta": eta,
                "lam": lam,
                "dual_iterations": iterations,
                "e_step_kl": weights_kl_to_uniform(weights).mean(dim=-1),
                "weights_entropy": weights_entropy(weights).mean(dim=-1),
                "weighted_q_cost": (weights * q_cost).sum(dim=-1).mean(dim=-1),
                "q_cost_limit": torch.full((self.members,), self.q_cost_limit, dtype=torch.float64),
            }
            values = {**e_step, **m_step}
            return torch.stack([values[key].double() for key in CVPO_DIAGNOSTICS])

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue every member identically, as a deep copy.

        Holds only tensors, plain containers and numbers (``torch.load(...,
        weights_only=True)`` reads it). A finished member's last mini-batch is
        saved too, so that its (discarded) slot also computes on as before.
        """
        members = []
        for state in self._members:
            last_batch = state.last_batch
            members.append(
                {
                    "buffer": state.buffer.state_dict(),
                    "last_batch": (
                        None
                        if last_batch is None
                        else {
                            field.name: getattr(last_batch, field.name)
                            for field in dataclasses.fields(last_batch)
                        }
                    ),
                    "duals": {"eta": state.eta, "lam": state.lam},
                    "counters": {
                        "env_steps": state.env_steps,
                        "episodes_done": state.episodes_done,
                        "gradient_updates": state.gradient_updates,
                        "pending_updates": state.pending_updates,
                        "finished": state.finished,
                    },
                    "final_actor": (
                        None if state.final_actor is None else state.final_actor.state_dict()
                    ),
                    **state.streams.state(state.rng),
                }
            )
        return copy.deepcopy(
            {
                "actor": self.actor.state_dict(),
                "actor_target": self.actor_target.state_dict(),
                "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "cost_critic": self.cost_critic.state_dict(),
                "cost_critic_target": self.cost_critic_target.state_dict(),
                "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(),
                "alpha_mu": self.alpha_mu,
                "alpha_sigma": self.alpha_sigma,
                "members": members,
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces, config and members)."""
        if len(state["members"]) != self.members:
            raise SuiteError(
                f"a checkpoint of {len(state['members'])} members cannot restore {self.members}"
            )
        self.actor.load_state_dict(state["actor"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.cost_critic.load_state_dict(state["cost_critic"])
        self.cost_critic_target.load_state_dict(state["cost_critic_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.alpha_mu = state["alpha_mu"].clone().to(torch.float64)
        self.alpha_sigma = state["alpha_sigma"].clone().to(torch.float64)
        for member, saved in zip(self._members, state["members"]):
            member.buffer.load_state_dict(saved["buffer"])
            member.eta = float(saved["duals"]["eta"])
            member.lam = float(saved["duals"]["lam"])
            counters = saved["counters"]
            member.env_steps = int(counters["env_steps"])
            member.episodes_done = int(counters["episodes_done"])
            member.gradient_updates = int(counters["gradient_updates"])
            member.pending_updates = int(counters["pending_updates"])
            member.finished = bool(counters["finished"])
            member.last_batch = (
                None if saved["last_batch"] is None else Batch(**saved["last_batch"])
            )
            member.final_actor = None
            if saved["final_actor"] is not None:
                member.final_actor = self.actor.member_actor(0)
                member.final_actor.load_state_dict(saved["final_actor"])
            member.streams.load_state(saved, member.rng)


def _zero_batch(batch_size: int, obs_dim: int, act_dim: int) -> Batch:
    zeros = torch.zeros(batch_size)
    return Batch(
        obs=torch.zeros(batch_size, obs_dim),
        action=torch.zeros(batch_size, act_dim),
        reward=zeros,
        cost=zeros,
        next_obs=torch.zeros(batch_size, obs_dim),
        terminated=zeros,
        truncated=zeros,
    )
