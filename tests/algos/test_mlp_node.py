"""algos.common.mlp_node and its users: a whole MLP as one autograd node gives the per-layer
graph's numbers bit for bit (forward, input gradient, every weight and bias gradient), for
the batched and the unbatched networks, ReLU and tanh, a width-1 output and a broadcast
incoming gradient; it refuses a second derivative; and FlatAdam's direct step is Adam's.

The node runs the kernels the per-layer graph runs, in its order, so the comparison is
exact on any CPU (no tolerance to derive); these tests are in the Makefile's float-path set.
"""

import pytest
import torch
from torch import nn

from algos.common.ensemble import BatchedMLP, BatchedQEnsemble, BatchedSquashedGaussianActor
from algos.common.flat import FlatAdam, FlatParameters, flat_adam
from algos.common.mlp_node import mlp_apply
from algos.common.networks import MLP, mlp
from algos.common.policies import GaussianPolicy
from algos.common.products import batched_affine


def _per_layer_batched(network: BatchedMLP, x: torch.Tensor) -> torch.Tensor:
    """BatchedMLP's forward as it was before the node: a product node and an activation
    node per layer."""
    functions = {"relu": torch.relu_, "tanh": torch.tanh_}
    last = len(network.layers) - 1
    for index, layer in enumerate(network.layers):
        x = batched_affine(x, layer.weight, layer.bias)
        if index < last:
            x = functions[network.activation](x)
    if network.output_activation is not None:
        x = functions[network.output_activation](x)
    return x


def _gradients(forward, x: torch.Tensor, parameters, reduce):
    x = x.detach().clone().requires_grad_(True)
    for parameter in parameters:
        parameter.grad = None
    out = forward(x)
    reduce(out).backward()
    return [out.detach().clone(), x.grad.clone(), *(p.grad.clone() for p in parameters)]


def _assert_identical(got, expected):
    assert len(got) == len(expected)
    for index, (a, b) in enumerate(zip(got, expected)):
        assert a.shape == b.shape and torch.equal(a, b), f"tensor {index} differs"


# A loss with an ordinary gradient, and a mean, whose gradient reaches the network as a
# stride-0 broadcast (the bias sum must read it as the per-layer graph does).
REDUCTIONS = {
    "weighted": lambda out: (out * torch.linspace(-1.0, 2.0, out.shape[-1])).square().sum(),
    "mean": lambda out: out.mean(),
}


@pytest.mark.parametrize("reduction", sorted(REDUCTIONS))
@pytest.mark.parametrize(
    ("activation", "output_activation", "out_dim"),
    [("relu", None, 1), ("relu", "relu", 7), ("tanh", None, 1), ("tanh", "tanh", 3)],
)
def test_the_batched_node_is_the_per_layer_graph_bit_for_bit(
    activation, output_activation, out_dim, reduction
):
    torch.manual_seed(0)
    network = BatchedMLP(3, 9, (16, 12), out_dim, activation, output_activation)
    x = torch.randn(3, 40, 9)
    parameters = list(network.parameters())
    reduce = REDUCTIONS[reduction]
    _assert_identical(
        _gradients(network, x, parameters, reduce),
        _gradients(lambda x: _per_layer_batched(network, x), x, parameters, reduce),
    )


@pytest.mark.parametrize("reduction", sorted(REDUCTIONS))
@pytest.mark.parametrize(("activation", "out_dim"), [("relu", 1), ("tanh", 1), ("tanh", 4)])
def test_the_unbatched_node_is_the_per_layer_graph_bit_for_bit(activation, out_dim, reduction):
    torch.manual_seed(1)
    network = mlp(11, (32, 32), out_dim, activation)
    assert isinstance(network, MLP)
    per_layer = nn.Sequential(*network)  # the same modules, run one by one
    x = torch.randn(64, 11)
    parameters = list(network.parameters())
    reduce = REDUCTIONS[reduction]
    _assert_identical(
        _gradients(network, x, parameters, reduce),
        _gradients(per_layer, x, parameters, reduce),
    )


def test_the_critic_and_the_actor_take_the_node_with_the_same_numbers():
    torch.manual_seed(2)
    critic = BatchedQEnsemble(2, 2, 5, 2, (8, 8))
    obs, action = torch.randn(2, 30, 5), torch.randn(2, 30, 2, requires_grad=True)
    q = critic(obs, action)
    q.square().sum().backward()
    grads = [action.grad.clone(), *(p.grad.clone() for p in critic.parameters())]
    action.grad = None
    for parameter in critic.parameters():
        parameter.grad = None
    inputs = torch.cat([obs.unsqueeze(1).expand(2, 2, 30, 5),
                        action.unsqueeze(1).expand(2, 2, 30, 2)], dim=-1).view(4, 30, 7)
    reference = _per_layer_batched(critic.network, inputs).view(2, 2, 30)
    reference.square().sum().backward()
    assert torch.equal(q, reference)
    _assert_identical(grads, [action.grad, *(p.grad for p in critic.parameters())])

    actor = BatchedSquashedGaussianActor(2, 5, 2, (16, 16))
    mean, log_std = actor(obs)
    features = _per_layer_batched(actor.trunk, obs)
    heads = batched_affine(features, actor.head.weight, actor.head.bias)
    assert torch.equal(mean, heads[..., :2])
    assert torch.equal(log_std, heads[..., 2:].clamp(actor.log_std_min, actor.log_std_max))


def test_an_activation_the_node_does_not_cover_runs_layer_by_layer():
    network = BatchedMLP(2, 4, (6,), 1, "elu")
    assert network.layer_activations() is None
    assert network(torch.randn(2, 3, 4)).shape == (2, 3, 1)
    assert mlp(4, (6,), 1, "elu")._fused is None  # an MLP that runs layer by layer


def test_the_node_refuses_a_second_derivative_and_cpos_policy_keeps_the_per_layer_graph():
    network = mlp(3, (5,), 2, "tanh")
    x = torch.randn(4, 3)
    (gradient,) = torch.autograd.grad(network(x).square().sum(), network[0].weight,
                                      create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        gradient.sum().backward()
    policy = GaussianPolicy(3, 2, (5,), twice_differentiable=True)
    assert type(policy.mean_network) is nn.Sequential
    mean, _ = policy(x)
    (gradient,) = torch.autograd.grad(mean.square().sum(), policy.mean_network[0].weight,
                                      create_graph=True)
    gradient.sum().backward()  # differentiates twice


def test_mlp_apply_takes_weights_in_either_layout():
    torch.manual_seed(3)
    weight, bias = torch.randn(6, 4), torch.randn(6)
    x = torch.randn(5, 4)
    assert torch.equal(mlp_apply(x, [weight], [bias], [None], transposed=True),
                       mlp_apply(x, [weight.t().contiguous()], [bias], [None]))


def _adam_run(optimizer_class, steps: int = 6):
    torch.manual_seed(4)
    layers = [nn.Linear(7, 5), nn.Linear(5, 1)]
    groups = [FlatParameters(layer.parameters()) for layer in layers]
    if optimizer_class is FlatAdam:
        optimizer = flat_adam((groups[0], 3e-3), (groups[1], 1e-2))
    else:
        optimizer = torch.optim.Adam([{"params": [groups[0].parameter], "lr": 3e-3},
                                      {"params": [groups[1].parameter], "lr": 1e-2}], fused=True)
    x = torch.randn(9, 7)
    for _ in range(steps):
        for group in groups:
            group.zero_grad()
        layers[1](torch.relu(layers[0](x))).square().mean().backward()
        optimizer.step()
    return [group.data.clone() for group in groups], optimizer


def test_flat_adams_direct_step_is_torchs_fused_adam_bit_for_bit():
    direct, optimizer = _adam_run(FlatAdam)
    reference, reference_optimizer = _adam_run(torch.optim.Adam)
    _assert_identical(direct, reference)
    state, reference_state = optimizer.state_dict(), reference_optimizer.state_dict()
    for key in state["state"]:
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(state["state"][key][name], reference_state["state"][key][name])
