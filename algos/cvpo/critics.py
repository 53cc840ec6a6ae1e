"""CVPO's policy evaluation (SPEC 4.6): both critics' targets, and the target critics' pass.

Both twins take one Adam step each per update (in :mod:`algos.cvpo.learner`);
done = terminated (a truncated step is bootstrapped through, for both
critics), clip(a) clips an action to the unit box, a'_j ~ pi_old(.|s'):

    (4.6a) next value   V_r(s') = (1/S') sum_j min_i Q_r_targ^i(s', clip(a'_j)),
                        V_c(s') = (1/S') sum_j agg_i Q_c_targ^i(s', clip(a'_j)),
                        j = 1..S' (``next_action_samples``)
    (4.6b) targets      y_r = r + gamma (1 - done) V_r(s'),  y_c = c + gamma (1 - done) V_c(s')
    (4.6c) losses       sum_i MSE(Q_r^i(s, a), y_r),  sum_i MSE(Q_c^i(s, a), y_c)

agg is ``cost_aggregation``. The same target critics also score the E-step's
S samples per state (:func:`target_q_values` takes both groups in one call).

Why the target pass is written by hand: B (S + S') state-action pairs per
member through four networks (both twins) is the largest part of an update.
The first layer's obs part is computed once per state and broadcast over its
samples, and each network runs as plain 2-D products on chunks that stay in
cache (the measurements: docs/benchmarks.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from algos.common.ensemble import BatchedQEnsemble, activation_function
from algos.common.products import product_into
from algos.common.sac_family import aggregate_twin, bellman_target

# ---------------------------------------------------------------------------
# Policy evaluation (4.6a-b): ... is any leading shape ((K,) for K members, or none)
# ---------------------------------------------------------------------------


def expected_next_value(next_q: torch.Tensor) -> torch.Tensor:
    """(4.6a) V(s') as the mean over the S' sampled next actions: (..., B, S') -> (..., B)."""
    return next_q.mean(dim=-1)


def critic_targets(
    reward: torch.Tensor,
    cost: torch.Tensor,
    done: torch.Tensor,
    next_q_reward: torch.Tensor,
    next_q_cost: torch.Tensor,
    *,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(4.6b) y_r and y_c, each (..., B), from the per-sample next-state values (..., B, S').

    ``done`` must be the terminated flag only: a truncated step bootstraps.
    """
    target_reward = bellman_target(reward, done, expected_next_value(next_q_reward), gamma=gamma)
    target_cost = bellman_target(cost, done, expected_next_value(next_q_cost), gamma=gamma)
    return target_reward, target_cost


# ---------------------------------------------------------------------------
# The target critics' pass
# ---------------------------------------------------------------------------

# x <- relu(x + y) in one pass (an ATen op for the JIT's fusions); None if this torch lacks it.
_ADD_RELU = getattr(torch.ops.aten, "_add_relu_", None)

# Rows (state-action pairs) per chunk of the target critics' pass: 2048 x 64
# float32 activations are 1 MB, which stays in a 2 MB L2 cache between layers.
_CHUNK_ROWS = 2048


def _add_relu_(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """x <- relu(x + y), in place (y broadcast), returning x."""
    if _ADD_RELU is not None:
        return _ADD_RELU(x, y)
    return x.add_(y).relu_()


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
def target_q_values(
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
    N and S may differ); for each, returns (q_reward, q_cost), both (K, N, S),
    for every member in ``members``; the other members' rows are zeros (a
    finished member's networks are skipped).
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
    """One Q network on (obs (N, obs_dim), actions (N, S, A) clipped) -> (N, S), in chunks.

    The first layer's obs part W_obs s + b is computed once per state and
    broadcast over its samples, so per pair only W_act clip(a) is a product.
    """
    states, samples, act_dim = actions.shape
    function = activation_function(activation)
    fused_relu = activation == "relu"
    first_weight, first_bias = layers[0]
    per_state = product_into(
        obs, first_weight[:obs_dim], obs.new_empty(obs.shape[0], first_weight.shape[1])
    ).add_(first_bias)  # (N, width) W_obs s + b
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
            hidden = product_into(
                chunk_actions, action_weight, chunk_actions.new_empty(count, action_weight.shape[1])
            )
            hidden.view(chunk_states.shape[0], samples, -1).add_(chunk_states.unsqueeze(1))
            chunk_result.copy_(hidden[:, 0])
            continue
        out = buffers[0] if count == rows_per_chunk else buffers[0][:count]
        hidden = product_into(chunk_actions, action_weight, out)  # (rows, width) W_act clip(a)
        by_state = hidden.view(chunk_states.shape[0], samples, -1)
        if fused_relu:  # one pass instead of an add and a ReLU
            _add_relu_(by_state, chunk_states.unsqueeze(1))
        else:
            hidden = function(by_state.add_(chunk_states.unsqueeze(1)).view_as(hidden))
        for index in range(1, last):
            weight, bias = layers[index]
            out = buffers[index] if count == rows_per_chunk else buffers[index][:count]
            hidden = product_into(hidden, weight, out)
            hidden = _add_relu_(hidden, bias) if fused_relu else function(hidden.add_(bias))
        # the output layer without its bias (a matrix-vector product, faster than
        # addmv here); the bias is added once, below
        product_into(hidden, output_weight, chunk_result)
    if last > 0:
        result.add_(layers[last][1])
    return result
