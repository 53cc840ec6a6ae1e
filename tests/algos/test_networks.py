"""Networks and seeding: the squashed-Gaussian log-prob, twin Q, target updates, action scaling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from algos.common.networks import (
    ActionScale,
    SquashedGaussianActor,
    TwinQ,
    frozen_parameters,
    hard_update,
    mlp,
    parameter_list,
    soft_update,
    squashed_gaussian_log_prob,
    tanh_log_abs_det_jacobian,
    target_copy,
)
from algos.common.seeding import derive_seed, torch_generator, torch_seeded
from suite.errors import SuiteError

# -- mlp ----------------------------------------------------------------------


def test_mlp_layout_and_output_shape():
    network = mlp(5, (7, 9), 3, "tanh")
    linears = [layer for layer in network if isinstance(layer, nn.Linear)]
    shapes = [(layer.in_features, layer.out_features) for layer in linears]
    assert shapes == [(5, 7), (7, 9), (9, 3)]
    assert sum(isinstance(layer, nn.Tanh) for layer in network) == 2
    assert isinstance(network[-1], nn.Linear)  # linear output
    assert network(torch.zeros(4, 5)).shape == (4, 3)
    assert isinstance(mlp(2, (), 1)[0], nn.Linear) and len(mlp(2, (), 1)) == 1
    assert isinstance(mlp(2, (4,), 1, nn.ELU, output_activation="relu")[-1], nn.ReLU)


def test_mlp_unknown_activation_is_refused():
    with pytest.raises(SuiteError, match="unknown activation"):
        mlp(2, (4,), 1, "sigmoidal")


# -- squashed Gaussian log-prob ------------------------------------------------


def _numerical_log_density(action: float, mean: float, std: float, h: float = 1e-6) -> float:
    """log p_A(a) by differencing the CDF of A = tanh(U), U ~ N(mean, std^2), in float64."""

    def cdf(x: float) -> float:
        return 0.5 * (1.0 + math.erf((math.atanh(x) - mean) / (std * math.sqrt(2.0))))

    return math.log((cdf(action + h) - cdf(action - h)) / (2.0 * h))


def test_log_prob_matches_numerical_change_of_variables():
    mean, std = 0.3, 0.7
    pre_tanh = torch.tensor([[-3.0], [-1.0], [0.0], [0.5], [2.5]], dtype=torch.float64)  # (5, 1)
    noise = (pre_tanh - mean) / std
    log_std = torch.full_like(pre_tanh, math.log(std))
    ours = squashed_gaussian_log_prob(noise, log_std, pre_tanh)  # (5,)
    expected = [_numerical_log_density(math.tanh(u), mean, std) for u in pre_tanh[:, 0].tolist()]
    np.testing.assert_allclose(ours.numpy(), expected, atol=1e-5)


def test_log_prob_sums_independent_dimensions_and_matches_torch_distributions():
    mean = torch.tensor([[0.2, -0.4, 1.0]], dtype=torch.float64)
    log_std = torch.tensor([[-0.5, 0.1, 0.3]], dtype=torch.float64)
    pre_tanh = torch.tensor([[0.7, -1.2, 2.0]], dtype=torch.float64)
    noise = (pre_tanh - mean) / log_std.exp()
    ours = squashed_gaussian_log_prob(noise, log_std, pre_tanh)
    numerical = sum(
        _numerical_log_density(math.tanh(u), m, math.exp(s))
        for u, m, s in zip(pre_tanh[0].tolist(), mean[0].tolist(), log_std[0].tolist())
    )
    assert ours.item() == pytest.approx(numerical, abs=1e-5)
    reference = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()),
        [torch.distributions.transforms.TanhTransform()],
    ).log_prob(torch.tanh(pre_tanh))
    assert ours.item() == pytest.approx(reference.sum().item(), abs=1e-8)


def test_tanh_correction_is_finite_where_tanh_saturates():
    pre_tanh = torch.tensor([-30.0, -15.0, 0.0, 15.0, 30.0])  # float32
    naive = torch.log(1.0 - torch.tanh(pre_tanh) ** 2)
    assert torch.isinf(naive[0]) and torch.isinf(naive[-1])  # what the stable form avoids
    stable = tanh_log_abs_det_jacobian(pre_tanh)
    assert torch.all(torch.isfinite(stable))
    # log(1 - tanh(u)^2) = log 4 - 2|u| - 2 log(1 + e^{-2|u|}) -> log 4 - 2|u| for large |u|
    large = pre_tanh.abs() >= 15.0
    np.testing.assert_allclose(
        stable[large].numpy(), (math.log(4.0) - 2.0 * pre_tanh[large].abs()).numpy(), rtol=1e-6
    )
    assert stable[2].item() == 0.0  # log(1 - tanh(0)^2) = 0
    moderate = torch.linspace(-4.0, 4.0, 17, dtype=torch.float64)
    np.testing.assert_allclose(
        tanh_log_abs_det_jacobian(moderate).numpy(),
        torch.log(1.0 - torch.tanh(moderate) ** 2).numpy(),
        atol=1e-10,
    )


def test_squashed_density_integrates_to_one():
    # Monte-Carlo-free check of normalisation: integrate exp(log pi) over a in (-1, 1)
    # with the substitution a = tanh(u), da = (1 - tanh(u)^2) du.
    mean, log_std = 0.8, math.log(0.6)
    pre_tanh = torch.linspace(-1.0, 1.0, 4001, dtype=torch.float64).atanh()[1:-1].unsqueeze(-1)
    noise = (pre_tanh - mean) / math.exp(log_std)
    density = squashed_gaussian_log_prob(noise, torch.full_like(pre_tanh, log_std), pre_tanh).exp()
    actions = torch.tanh(pre_tanh[:, 0])
    assert torch.trapezoid(density, actions).item() == pytest.approx(1.0, abs=2e-3)


# -- actor -------------------------------------------------------------------------


def _actor(**kwargs) -> SquashedGaussianActor:
    with torch_seeded(0):
        return SquashedGaussianActor(3, 2, (16, 16), **kwargs)


def test_actor_sample_is_reproducible_bounded_and_consistent():
    actor = _actor()
    obs = torch.randn(64, 3, generator=torch_generator(1))
    action_1, log_prob_1 = actor.sample(obs, generator=torch_generator(7))
    action_2, log_prob_2 = actor.sample(obs, generator=torch_generator(7))
    assert action_1.shape == (64, 2) and log_prob_1.shape == (64,)
    assert torch.equal(action_1, action_2) and torch.equal(log_prob_1, log_prob_2)
    assert torch.all(action_1.abs() <= 1.0)
    # The log-prob agrees with the density of the action recomputed from mean and log-std.
    mean, log_std = actor(obs)
    pre_tanh = torch.atanh(action_1.double())
    recomputed = squashed_gaussian_log_prob(
        (pre_tanh - mean.double()) / log_std.double().exp(), log_std.double(), pre_tanh
    )
    np.testing.assert_allclose(log_prob_1.detach().numpy(), recomputed.detach().numpy(), atol=1e-3)


def test_sample_action_is_the_action_of_sample_bit_for_bit():
    # Acting uses sample_action: the same noise draw, the same bits, no log-prob.
    actor = _actor()
    obs = torch.randn(16, 3, generator=torch_generator(1))
    generator_1, generator_2 = torch_generator(7), torch_generator(7)
    for _ in range(3):
        action, _ = actor.sample(obs, generator=generator_1)
        with torch.inference_mode():
            alone = actor.sample_action(obs, generator=generator_2)
        assert torch.equal(action, alone)
    assert torch.equal(generator_1.get_state(), generator_2.get_state())


def test_actor_sample_is_reparameterised():
    actor = _actor()
    action, log_prob = actor.sample(torch.zeros(8, 3), generator=torch_generator(0))
    (action.sum() + log_prob.sum()).backward()
    assert actor.mean_head.weight.grad is not None and actor.log_std_head.weight.grad is not None


def test_actor_sampling_leaves_the_global_rng_alone():
    actor = _actor()
    before = torch.get_rng_state()
    actor.sample(torch.zeros(4, 3), generator=torch_generator(0))
    assert torch.equal(torch.get_rng_state(), before)


def test_deterministic_action_is_tanh_of_mean():
    actor = _actor()
    obs = torch.randn(5, 3, generator=torch_generator(2))
    mean, _ = actor(obs)
    assert torch.equal(actor.deterministic(obs), torch.tanh(mean))


def test_log_std_is_clamped():
    actor = _actor(log_std_min=-3.0, log_std_max=1.0)
    with torch.no_grad():
        actor.log_std_head.bias.fill_(50.0)
    assert torch.all(actor(torch.zeros(2, 3))[1] == 1.0)
    with torch.no_grad():
        actor.log_std_head.bias.fill_(-50.0)
    assert torch.all(actor(torch.zeros(2, 3))[1] == -3.0)
    with pytest.raises(SuiteError):
        SquashedGaussianActor(3, 2, log_std_min=1.0, log_std_max=0.0)


def test_actor_without_hidden_layers():
    actor = SquashedGaussianActor(3, 2, ())
    assert actor(torch.zeros(4, 3))[0].shape == (4, 2)


# -- twin Q ------------------------------------------------------------------------


def test_twin_q_heads_are_independent_and_shaped():
    with torch_seeded(0):
        critic = TwinQ(3, 2, (8, 8))
    q1_parameters = {id(p) for p in critic.q1.parameters()}
    assert not q1_parameters & {id(p) for p in critic.q2.parameters()}
    obs, action = torch.randn(6, 3), torch.rand(6, 2)
    q1, q2 = critic(obs, action)
    assert q1.shape == (6,) and q2.shape == (6,)
    assert not torch.equal(q1, q2)
    assert not torch.equal(critic(obs, -action)[0], q1)  # the action is an input
    expected_q1 = critic.q1(torch.cat([obs, action], dim=-1)).squeeze(-1)
    assert torch.equal(q1, expected_q1)


# -- targets -----------------------------------------------------------------------


def test_soft_update_exact_values():
    source, target = nn.Linear(2, 2), nn.Linear(2, 2)
    with torch.no_grad():
        source.weight.fill_(1.0)
        source.bias.fill_(-2.0)
        target.weight.fill_(3.0)
        target.bias.fill_(0.5)
    soft_update(target, source, tau=0.25)
    # (1 - tau) * target + tau * source
    assert torch.allclose(
        target.weight, torch.full((2, 2), 0.75 * 3.0 + 0.25 * 1.0), atol=0, rtol=1e-7
    )
    assert torch.allclose(
        target.bias, torch.full((2,), 0.75 * 0.5 + 0.25 * -2.0), atol=0, rtol=1e-7
    )
    assert torch.all(source.weight == 1.0)  # the source is untouched
    soft_update(target, source, tau=1.0)
    assert torch.equal(target.weight, source.weight) and torch.equal(target.bias, source.bias)


def test_soft_update_on_parameter_lists_equals_the_per_tensor_update():
    with torch_seeded(0):
        source = TwinQ(3, 2, (8, 8))
    by_module, by_list, reference = target_copy(source), target_copy(source), target_copy(source)
    with torch.no_grad():
        for parameter in source.parameters():
            parameter.add_(torch.randn(parameter.shape, generator=torch_generator(3)))
    targets, sources = parameter_list(by_list), parameter_list(source)
    for _ in range(5):
        soft_update(by_module, source, tau=0.005)
        soft_update(targets, sources, tau=0.005)
        with torch.no_grad():
            for target, online in zip(reference.parameters(), source.parameters()):
                target.mul_(1.0 - 0.005).add_(online, alpha=0.005)
    for a, b, c in zip(by_module.parameters(), by_list.parameters(), reference.parameters()):
        assert torch.equal(a, c) and torch.equal(b, c)
    with pytest.raises(ValueError):
        soft_update(targets[:-1], sources, tau=0.005)


def test_target_copy_is_frozen_and_independent_and_hard_update_copies():
    with torch_seeded(0):
        source = TwinQ(2, 1, (4,))
    target = target_copy(source)
    assert all(not p.requires_grad for p in target.parameters())
    assert all(p.requires_grad for p in source.parameters())
    with torch.no_grad():
        for parameter in source.parameters():
            parameter.add_(1.0)
    assert not torch.equal(next(source.parameters()), next(target.parameters()))
    hard_update(target, source)
    assert all(torch.equal(a, b) for a, b in zip(source.parameters(), target.parameters()))


def test_frozen_parameters_restores_requires_grad():
    network = nn.Linear(2, 1)
    network.bias.requires_grad_(False)
    with frozen_parameters(network):
        assert not any(p.requires_grad for p in network.parameters())
    assert network.weight.requires_grad and not network.bias.requires_grad
    with frozen_parameters(parameter_list(network)):  # a listed module alike
        assert not any(p.requires_grad for p in network.parameters())
    assert network.weight.requires_grad and not network.bias.requires_grad


# -- action scaling ------------------------------------------------------------------


def test_action_scale_round_trip_and_identity():
    import gymnasium as gym

    scale = ActionScale.from_space(gym.spaces.Box(np.array([0.0, -2.0]), np.array([1.5, 2.0])))
    assert not scale.is_unit and scale.act_dim == 2
    np.testing.assert_allclose(scale.to_env(np.array([-1.0, 1.0])), [0.0, 2.0])
    np.testing.assert_allclose(scale.to_env(np.array([0.0, 0.0])), [0.75, 0.0])
    unit = np.array([0.3, -0.8], dtype=np.float32)
    np.testing.assert_allclose(scale.to_unit(scale.to_env(unit)), unit, atol=1e-6)
    assert scale.to_env(unit).dtype == np.float32
    identity = ActionScale.from_space(gym.spaces.Box(-1.0, 1.0, (3,)))
    assert identity.is_unit
    assert np.array_equal(identity.to_env(np.array([0.1, 0.2, 0.3])), np.float32([0.1, 0.2, 0.3]))
    with pytest.raises(SuiteError, match="Box"):
        ActionScale.from_space(gym.spaces.Discrete(3))
    with pytest.raises(SuiteError, match="finite"):
        ActionScale.from_space(gym.spaces.Box(-np.inf, np.inf, (2,)))


# -- seeding -------------------------------------------------------------------------


def test_seeded_construction_is_reproducible_and_restores_global_rng():
    torch.manual_seed(1234)
    before = torch.get_rng_state()
    with torch_seeded(5):
        first = TwinQ(3, 2, (8,))
    with torch_seeded(5):
        second = TwinQ(3, 2, (8,))
    with torch_seeded(6):
        third = TwinQ(3, 2, (8,))
    assert torch.equal(torch.get_rng_state(), before)
    assert all(torch.equal(a, b) for a, b in zip(first.parameters(), second.parameters()))
    assert not torch.equal(next(first.parameters()), next(third.parameters()))


def test_derive_seed_follows_the_numpy_rng():
    seeds_a = [derive_seed(np.random.default_rng(3)) for _ in range(2)]
    rng = np.random.default_rng(3)
    seeds_b = [derive_seed(rng), derive_seed(rng)]
    assert seeds_a[0] == seeds_a[1] == seeds_b[0] != seeds_b[1]
    assert 0 <= seeds_b[1] < 2**63
