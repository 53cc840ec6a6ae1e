"""Seed-batched networks: member k is the unbatched network, alone in its gradients and optimiser."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from algos.common.ensemble import (
    BatchedLinear,
    BatchedMLP,
    BatchedQEnsemble,
    BatchedSquashedGaussianActor,
    build_members,
    member_noise,
)
from algos.common.networks import (
    SquashedGaussianActor,
    TwinQ,
    frozen_parameters,
    mlp,
)
from algos.common.seeding import torch_generator, torch_seeded
from suite.errors import SuiteError

OBS_DIM, ACT_DIM, BATCH = 7, 2, 16
SEEDS = (3, 1, 4)  # K = 3 members
ATOL = 1e-6


def _sac_members(seeds=SEEDS, actor_hidden=(16, 16), critic_hidden=(8, 8), activation="relu"):
    """SAC's construction, per seed: the actor, then the twin Q, under torch_seeded."""
    return build_members(
        seeds,
        lambda: (
            SquashedGaussianActor(OBS_DIM, ACT_DIM, actor_hidden, activation),
            TwinQ(OBS_DIM, ACT_DIM, critic_hidden, activation),
        ),
    )


def _inputs(members: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch_generator(seed)
    obs = torch.randn(members, BATCH, OBS_DIM, generator=generator)  # (K, B, obs_dim)
    action = torch.rand(members, BATCH, ACT_DIM, generator=generator) * 2 - 1  # (K, B, act_dim)
    return obs, action


def _ensembles(members):
    actor = BatchedSquashedGaussianActor.from_actors([actor for actor, _ in members])
    critic = BatchedQEnsemble.from_twin_qs(
        [[critic] for _, critic in members], obs_dim=OBS_DIM, act_dim=ACT_DIM
    )
    return actor, critic


# -- initialisation -------------------------------------------------------------


def test_member_k_starts_from_the_unbatched_init_of_its_seed():
    actor, critic = _ensembles(_sac_members())
    for k, seed in enumerate(SEEDS):
        with torch_seeded(seed):  # exactly what SAC.__init__ does with its network seed
            unbatched_actor = SquashedGaussianActor(OBS_DIM, ACT_DIM, (16, 16))
            unbatched_critic = TwinQ(OBS_DIM, ACT_DIM, (8, 8))
        for name, tensor in actor.member_actor(k).state_dict().items():
            assert torch.equal(tensor, unbatched_actor.state_dict()[name]), name
        for name, tensor in critic.member_twin_q(k).state_dict().items():
            assert torch.equal(tensor, unbatched_critic.state_dict()[name]), name


def test_build_members_leaves_the_global_rng_alone_and_is_reproducible():
    state = torch.random.get_rng_state()
    first = _sac_members()
    assert torch.equal(torch.random.get_rng_state(), state)
    second = _sac_members()
    for (actor_a, critic_a), (actor_b, critic_b) in zip(first, second, strict=True):
        for a, b in zip(
            [*actor_a.parameters(), *critic_a.parameters()],
            [*actor_b.parameters(), *critic_b.parameters()],
            strict=True,
        ):
            assert torch.equal(a, b)
    # different seeds, different members
    assert not torch.equal(first[0][0].mean_head.weight, first[1][0].mean_head.weight)


def test_stacking_and_exporting_members_leave_the_global_rng_alone():
    members = _sac_members()
    state = torch.random.get_rng_state()
    actor, critic = _ensembles(members)
    actor.member_actor(0)
    critic.member_twin_q(1)
    BatchedMLP.from_sequentials([critic_.q1 for _, critic_ in members]).member_sequential(2)
    assert torch.equal(torch.random.get_rng_state(), state)


def test_default_init_has_nn_linear_bounds_and_shapes():
    layer = BatchedLinear(4, 9, 5)
    assert layer.weight.shape == (4, 9, 5) and layer.bias.shape == (4, 1, 5)
    bound = 1 / 9**0.5
    assert layer.weight.abs().max() <= bound and layer.bias.abs().max() <= bound
    with pytest.raises(SuiteError):
        BatchedLinear(0, 3, 3)


# -- forward --------------------------------------------------------------------


def test_batched_linear_and_mlp_forward_equal_the_unbatched_members():
    torch.manual_seed(0)
    linears = [nn.Linear(OBS_DIM, 5) for _ in SEEDS]
    layer = BatchedLinear.from_linears(linears)
    obs, _ = _inputs(len(SEEDS))
    out = layer(obs)  # (K, B, 5)
    networks = [mlp(OBS_DIM, (6, 4), 3, "tanh") for _ in SEEDS]
    ensemble = BatchedMLP.from_sequentials(networks, "tanh")
    mlp_out = ensemble(obs)  # (K, B, 3)
    for k in range(len(SEEDS)):
        torch.testing.assert_close(out[k], linears[k](obs[k]), rtol=0, atol=ATOL)
        torch.testing.assert_close(mlp_out[k], networks[k](obs[k]), rtol=0, atol=ATOL)
        for a, b in zip(
            ensemble.member_sequential(k).parameters(), networks[k].parameters(), strict=True
        ):
            assert torch.equal(a, b)


def test_actor_forward_sample_and_deterministic_equal_the_unbatched_members():
    members = _sac_members()
    actor, _ = _ensembles(members)
    obs, _ = _inputs(len(SEEDS))
    mean, log_std = actor(obs)  # (K, B, act_dim) each
    action, log_prob = actor.sample(obs, generators=[torch_generator(10 + k) for k in range(3)])
    deterministic = actor.deterministic(obs)
    assert action.shape == (3, BATCH, ACT_DIM) and log_prob.shape == (3, BATCH)
    for k, (unbatched, _) in enumerate(members):
        unbatched_mean, unbatched_log_std = unbatched(obs[k])
        torch.testing.assert_close(mean[k], unbatched_mean, rtol=0, atol=ATOL)
        torch.testing.assert_close(log_std[k], unbatched_log_std, rtol=0, atol=ATOL)
        unbatched_action, unbatched_log_prob = unbatched.sample(
            obs[k], generator=torch_generator(10 + k)
        )
        torch.testing.assert_close(action[k], unbatched_action, rtol=0, atol=ATOL)
        torch.testing.assert_close(log_prob[k], unbatched_log_prob, rtol=0, atol=1e-5)
        torch.testing.assert_close(deterministic[k], unbatched.deterministic(obs[k]))


@pytest.mark.parametrize(("hidden", "activation"), [((), "relu"), ((6,), "tanh")])
def test_actor_without_hidden_layers_and_with_tanh_round_trips(hidden, activation):
    actors = build_members(
        SEEDS, lambda: SquashedGaussianActor(OBS_DIM, ACT_DIM, hidden, activation)
    )
    ensemble = BatchedSquashedGaussianActor.from_actors(actors)
    obs, _ = _inputs(len(SEEDS))
    mean, log_std = ensemble(obs)
    for k, actor in enumerate(actors):
        expected_mean, expected_log_std = actor(obs[k])
        torch.testing.assert_close(mean[k], expected_mean, rtol=0, atol=ATOL)
        torch.testing.assert_close(log_std[k], expected_log_std, rtol=0, atol=ATOL)
        exported = ensemble.member_actor(k)
        for a, b in zip(exported.parameters(), actor.parameters(), strict=True):
            assert torch.equal(a, b)
    with pytest.raises(SuiteError):
        BatchedSquashedGaussianActor.from_actors(
            [
                SquashedGaussianActor(OBS_DIM, ACT_DIM, (4,)),
                SquashedGaussianActor(OBS_DIM, ACT_DIM, (4,), log_std_min=-5.0),
            ]
        )


def test_member_noise_is_each_generators_unbatched_draw():
    noise = member_noise([torch_generator(s) for s in SEEDS], (BATCH, ACT_DIM))
    for k, seed in enumerate(SEEDS):
        assert torch.equal(noise[k], torch.randn((BATCH, ACT_DIM), generator=torch_generator(seed)))
    actor, _ = _ensembles(_sac_members())
    with pytest.raises(SuiteError):
        actor.sample(_inputs(3)[0], generators=[torch_generator(0)])


@pytest.mark.parametrize("streams", [1, 2], ids=["sac-twin", "ds-ahp-sac-four-heads"])
def test_q_heads_equal_the_unbatched_twin_qs(streams):
    twins = [[TwinQ(OBS_DIM, ACT_DIM, (8, 8)) for _ in range(streams)] for _ in SEEDS]
    critic = BatchedQEnsemble.from_twin_qs(twins, obs_dim=OBS_DIM, act_dim=ACT_DIM)
    assert critic.heads == 2 * streams
    obs, action = _inputs(len(SEEDS))
    q = critic(obs, action)  # (K, H, B)
    assert q.shape == (3, 2 * streams, BATCH)
    for k, member in enumerate(twins):
        for stream, twin in enumerate(member):
            q1, q2 = twin(obs[k], action[k])
            torch.testing.assert_close(q[k, 2 * stream], q1, rtol=0, atol=ATOL)
            torch.testing.assert_close(q[k, 2 * stream + 1], q2, rtol=0, atol=ATOL)
            exported = critic.member_twin_q(k, 2 * stream)
            for a, b in zip(exported.parameters(), twin.parameters(), strict=True):
                assert torch.equal(a, b)


def test_from_constructors_refuse_mismatched_networks():
    with pytest.raises(SuiteError):
        BatchedMLP.from_sequentials([mlp(3, (4,), 1), mlp(3, (5,), 1)])
    with pytest.raises(SuiteError):
        BatchedMLP.from_sequentials([mlp(3, (4,), 1, "tanh")], "relu")
    with pytest.raises(SuiteError):
        BatchedQEnsemble.from_twin_qs([[TwinQ(3, 2, (4,))]], obs_dim=4, act_dim=2)
    with pytest.raises(SuiteError):
        BatchedQEnsemble.from_twin_qs(
            [[TwinQ(3, 2, (4,))], [TwinQ(3, 2, (4,)), TwinQ(3, 2, (4,))]], obs_dim=3, act_dim=2
        )


# -- gradients: no member reaches another ----------------------------------------


def _member_loss_gradients(parameters, loss):
    return torch.autograd.grad(loss, parameters, allow_unused=False)


@pytest.mark.parametrize("network", ["actor", "critic-twin", "critic-four-heads"])
def test_the_loss_of_member_j_gives_no_gradient_to_any_other_member(network):
    obs, action = _inputs(len(SEEDS))
    action = action.clone().requires_grad_()
    if network == "actor":
        ensemble, _ = _ensembles(_sac_members())

        def output():
            sampled, log_prob = ensemble.sample(
                obs, generators=[torch_generator(k) for k in range(3)]
            )
            return sampled.sum(-1) + log_prob  # (K, B)
    else:
        heads = 2 if network == "critic-twin" else 4
        ensemble = BatchedQEnsemble(len(SEEDS), heads, OBS_DIM, ACT_DIM, (8, 8))

        def output():
            return ensemble(obs, action).sum(1)  # (K, B)

    parameters = list(ensemble.parameters())
    for j in range(len(SEEDS)):
        inputs = parameters + ([action] if network != "actor" else [])
        gradients = _member_loss_gradients(inputs, output()[j].square().mean())
        for gradient in gradients:
            # Every parameter (and the action input) has the member axis first;
            # a fused Q ensemble stacks K * H members, member j owning a block of H.
            per_member = gradient.reshape(len(SEEDS), -1)
            for k in range(len(SEEDS)):
                if k == j:
                    assert per_member[k].abs().sum() > 0
                else:
                    assert torch.count_nonzero(per_member[k]) == 0


def test_gradients_of_the_summed_loss_equal_each_members_unbatched_gradients():
    members = _sac_members()
    actor, critic = _ensembles(members)
    obs, action = _inputs(len(SEEDS))
    target = torch.randn(len(SEEDS), BATCH, generator=torch_generator(5))  # (K, B)
    q = critic(obs, action)  # (K, 2, B)
    ((q - target[:, None]).square().mean(-1).sum()).backward()
    mean, log_std = actor(obs)
    (mean.square().mean(dim=(1, 2)) + log_std.mean(dim=(1, 2))).sum().backward()
    for k, (unbatched_actor, unbatched_critic) in enumerate(members):
        q1, q2 = unbatched_critic(obs[k], action[k])
        (nn.functional.mse_loss(q1, target[k]) + nn.functional.mse_loss(q2, target[k])).backward()
        unbatched_mean, unbatched_log_std = unbatched_actor(obs[k])
        (unbatched_mean.square().mean() + unbatched_log_std.mean()).backward()
        critic_grads = critic.network.layers
        for layer, (linear1, linear2) in zip(
            critic_grads,
            zip(
                [m for m in unbatched_critic.q1 if isinstance(m, nn.Linear)],
                [m for m in unbatched_critic.q2 if isinstance(m, nn.Linear)],
                strict=True,
            ),
            strict=True,
        ):
            for head, linear in enumerate((linear1, linear2)):
                member = 2 * k + head
                torch.testing.assert_close(layer.weight.grad[member], linear.weight.grad.t())
                torch.testing.assert_close(layer.bias.grad[member, 0], linear.bias.grad)
        trunk = [m for m in unbatched_actor.trunk if isinstance(m, nn.Linear)]
        for layer, linear in zip(actor.trunk.layers, trunk, strict=True):
            torch.testing.assert_close(layer.weight.grad[k], linear.weight.grad.t())
            torch.testing.assert_close(layer.bias.grad[k, 0], linear.bias.grad)
        head_grad = actor.head.weight.grad[k]  # (features, 2 act_dim)
        torch.testing.assert_close(
            head_grad[:, :ACT_DIM], unbatched_actor.mean_head.weight.grad.t()
        )
        torch.testing.assert_close(
            head_grad[:, ACT_DIM:], unbatched_actor.log_std_head.weight.grad.t()
        )


def test_in_place_activations_are_safe_under_autograd():
    for activation in ("relu", "tanh"):
        networks = [mlp(OBS_DIM, (6, 5), 2, activation, activation) for _ in SEEDS]
        ensemble = BatchedMLP.from_sequentials(networks, activation, activation)
        obs, _ = _inputs(len(SEEDS))
        obs.requires_grad_()
        (grad_batched,) = torch.autograd.grad(ensemble(obs).square().sum(), obs)
        for k, network in enumerate(networks):
            (grad,) = torch.autograd.grad(network(obs[k]).square().sum(), obs)
            torch.testing.assert_close(grad_batched[k], grad[k])


# -- optimiser: one Adam over the stack is K Adams --------------------------------


@pytest.mark.parametrize(
    "options",
    [{}, {"fused": True}, {"foreach": True}, {"weight_decay": 0.1}, {"amsgrad": True}],
    ids=["default", "fused", "foreach", "weight-decay", "amsgrad"],
)
def test_adam_over_the_stacked_tensors_equals_independent_adams(options):
    members = _sac_members()
    _, critic = _ensembles(members)
    unbatched = [twin for _, twin in members]
    optimizer = torch.optim.Adam(critic.parameters(), lr=1e-2, **options)
    unbatched_optimizers = [
        torch.optim.Adam(twin.parameters(), lr=1e-2, **options) for twin in unbatched
    ]
    for step in range(4):
        obs, action = _inputs(len(SEEDS), seed=step)
        # member k's loss scaled by 10^k: very different gradient magnitudes
        # would leak through any cross-member normalisation
        scale = torch.tensor([1.0, 10.0, 100.0])
        optimizer.zero_grad()
        (critic(obs, action).square().mean(dim=(1, 2)) * scale).sum().backward()
        optimizer.step()
        for k, (twin, unbatched_optimizer) in enumerate(
            zip(unbatched, unbatched_optimizers, strict=True)
        ):
            unbatched_optimizer.zero_grad()
            q1, q2 = twin(obs[k], action[k])
            ((torch.stack([q1, q2]).square().mean(-1).mean()) * scale[k]).backward()
            unbatched_optimizer.step()
    for k, twin in enumerate(unbatched):
        exported = critic.member_twin_q(k)
        for a, b in zip(exported.parameters(), twin.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_frozen_parameters_works_on_an_ensemble():
    _, critic = _ensembles(_sac_members())
    obs, action = _inputs(len(SEEDS))
    action.requires_grad_()
    with frozen_parameters(critic):
        critic(obs, action).sum().backward()
    assert action.grad is not None
    assert all(parameter.grad is None for parameter in critic.parameters())
    assert all(parameter.requires_grad for parameter in critic.parameters())


def test_batched_forward_is_deterministic():
    obs, action = _inputs(len(SEEDS))
    first = _ensembles(_sac_members())
    second = _ensembles(_sac_members())
    assert torch.equal(first[1](obs, action), second[1](obs, action))
    gens = [[torch_generator(k) for k in range(3)] for _ in range(2)]
    a = first[0].sample(obs, generators=gens[0])
    b = second[0].sample(obs, generators=gens[1])
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
