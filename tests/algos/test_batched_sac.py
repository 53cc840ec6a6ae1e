"""Seed-batched SAC update: member k takes the unbatched SAC step; the loss maths by member."""

from __future__ import annotations

import copy
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from algos.batched_sac import (
    BatchedSACLearner,
    MemberBatch,
    member_actor_losses,
    member_critic_losses,
    member_soft_critic_targets,
    member_temperature_gradients,
    member_temperature_losses,
)
from algos.common.ensemble import keep_freed_memory
from algos.sac import (
    SAC,
    SACConfig,
    actor_loss,
    critic_loss,
    soft_critic_target,
    temperature_loss,
)
from suite.types import TaskSpec, Transition

TASK = TaskSpec(id="batched-sac", env_id="batched-sac", episodes=10)
OBS_DIM, ACT_DIM = 5, 2
SMALL = {
    "actor_hidden": (16, 16),
    "critic_hidden": (16, 16),
    "batch_size": 32,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "alpha_lr": 3e-3,
    "tau": 0.05,
}


def _spaces(obs_dim=OBS_DIM, act_dim=ACT_DIM):
    return (
        gym.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32),
        gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
    )


def _filled_sac(seed: int, config: SACConfig, obs_dim=OBS_DIM, transitions=200) -> SAC:
    observation_space, action_space = _spaces(obs_dim)
    sac = SAC(
        observation_space=observation_space,
        action_space=action_space,
        task=TASK,
        config=config,
        rng=np.random.default_rng(seed),
    )
    data = np.random.default_rng(1000 + seed)
    for _ in range(transitions):
        sac.buffer.add(
            Transition(
                obs=data.uniform(-1, 1, obs_dim).astype(np.float32),
                action=data.uniform(-1, 1, ACT_DIM).astype(np.float32),
                reward=float(data.normal()),
                cost=float(data.random() < 0.1),
                next_obs=data.uniform(-1, 1, obs_dim).astype(np.float32),
                terminated=bool(data.random() < 0.1),
                truncated=bool(data.random() < 0.05),
            )
        )
    return sac


def _learner_and_sacs(seeds, config, obs_dim=OBS_DIM):
    sacs = [_filled_sac(seed, config, obs_dim) for seed in seeds]
    learner, streams = BatchedSACLearner.from_rngs(
        obs_dim=obs_dim,
        act_dim=ACT_DIM,
        config=config,
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )
    return learner, streams, sacs


def _batches_sac_will_draw(sac: SAC, steps: int):
    """The mini-batches SAC's next ``steps`` gradient steps sample (its rng, copied)."""
    rng = copy.deepcopy(sac._sample_rng)
    return [sac.buffer.sample(sac.config.batch_size, rng) for _ in range(steps)]


def _assert_member_equals_sac(learner, k, sac, atol=1e-5):
    for a, b in zip(
        learner.actor.member_actor(k).parameters(), sac.actor.parameters(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=atol)
    for source, twin in ((learner.critic, sac.critic), (learner.critic_target, sac.critic_target)):
        for a, b in zip(source.member_twin_q(k).parameters(), twin.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=atol)
    torch.testing.assert_close(
        learner.log_alpha[k].detach(), sac.temperature.log_alpha.detach(), rtol=1e-4, atol=atol
    )


# -- the loss maths ----------------------------------------------------------------


def test_member_losses_equal_sacs_losses_member_by_member():
    generator = torch.Generator().manual_seed(0)
    K, B = 3, 11
    reward, next_log_prob, log_prob = (torch.randn(K, B, generator=generator) for _ in range(3))
    done = (torch.rand(K, B, generator=generator) < 0.3).float()
    next_q, q = torch.randn(K, 2, B, generator=generator), torch.randn(K, 2, B, generator=generator)
    alpha = torch.tensor([0.1, 0.5, 2.0])
    log_alpha = alpha.log()
    target = member_soft_critic_targets(reward, done, next_q, next_log_prob, gamma=0.9, alpha=alpha)
    critic = member_critic_losses(q, target)
    actor = member_actor_losses(log_prob, q, alpha)
    temperature = member_temperature_losses(log_alpha, log_prob, -2.0)
    for k in range(K):
        expected_target = soft_critic_target(
            reward[k],
            done[k],
            next_q[k, 0],
            next_q[k, 1],
            next_log_prob[k],
            gamma=0.9,
            alpha=alpha[k],
        )
        torch.testing.assert_close(target[k], expected_target)
        torch.testing.assert_close(critic[k], critic_loss(q[k, 0], q[k, 1], target[k]))
        torch.testing.assert_close(actor[k], actor_loss(log_prob[k], q[k, 0], q[k, 1], alpha[k]))
        torch.testing.assert_close(
            temperature[k], temperature_loss(log_alpha[k], log_prob[k], -2.0)
        )


def test_temperature_gradient_is_the_autograd_gradient():
    log_prob = torch.randn(4, 9, generator=torch.Generator().manual_seed(1))
    log_alpha = torch.tensor([0.0, -1.0, 0.5, 2.0], requires_grad=True)
    member_temperature_losses(log_alpha, log_prob, -2.0).sum().backward()
    torch.testing.assert_close(member_temperature_gradients(log_prob, -2.0), log_alpha.grad)


# -- the learner against algos/sac.py --------------------------------------------


def test_learner_members_start_as_sac_with_the_same_seed():
    config = SACConfig(**SMALL)
    learner, streams, sacs = _learner_and_sacs([7, 8], config)
    for k, sac in enumerate(sacs):
        for a, b in zip(
            learner.actor.member_actor(k).parameters(), sac.actor.parameters(), strict=True
        ):
            assert torch.equal(a, b)
        for a, b in zip(
            learner.critic.member_twin_q(k).parameters(), sac.critic.parameters(), strict=True
        ):
            assert torch.equal(a, b)
        # the streams are SAC's streams
        assert torch.equal(
            streams[k].update_generator.get_state(), sac._update_generator.get_state()
        )
        assert torch.equal(streams[k].act_generator.get_state(), sac._act_generator.get_state())
        assert streams[k].sample_rng.bit_generator.state == sac._sample_rng.bit_generator.state


@pytest.mark.parametrize("seeds", [(5,), (5, 6, 7)], ids=["K=1", "K=3"])
def test_batched_steps_equal_unbatched_sac_steps_on_the_same_batches(seeds):
    config = SACConfig(**SMALL)
    learner, _, sacs = _learner_and_sacs(seeds, config)
    steps = 5
    batches = [_batches_sac_will_draw(sac, steps) for sac in sacs]
    for step in range(steps):
        diagnostics = learner.gradient_step(MemberBatch.stack([member[step] for member in batches]))
        for k, sac in enumerate(sacs):
            expected = sac._gradient_step()
            for key in ("critic_loss", "actor_loss", "alpha", "alpha_loss", "entropy", "q_mean"):
                assert diagnostics[key].shape == (len(seeds),)
                assert float(diagnostics[key][k]) == pytest.approx(
                    expected[key], rel=1e-4, abs=1e-5
                )
    for k, sac in enumerate(sacs):
        _assert_member_equals_sac(learner, k, sac)
    assert learner.gradient_updates == steps


def test_learner_never_draws_from_the_global_rng():
    config = SACConfig(**SMALL)
    sacs = [_filled_sac(seed, config) for seed in (1, 2)]
    state = torch.random.get_rng_state()
    learner, _ = BatchedSACLearner.from_rngs(
        obs_dim=OBS_DIM,
        act_dim=ACT_DIM,
        config=config,
        rngs=[np.random.default_rng(1), np.random.default_rng(2)],
    )
    batch = MemberBatch.stack([sac.buffer.sample(32, np.random.default_rng(0)) for sac in sacs])
    learner.gradient_step(batch)
    assert torch.equal(torch.random.get_rng_state(), state)


def test_fixed_temperature_stays_fixed():
    config = SACConfig(**SMALL, autotune_alpha=False, initial_alpha=0.0)
    learner, _, sacs = _learner_and_sacs([1, 2], config)
    batch = MemberBatch.stack([sac.buffer.sample(32, np.random.default_rng(0)) for sac in sacs])
    diagnostics = learner.gradient_step(batch)
    assert "alpha_loss" not in diagnostics and learner.alpha_optimizer is None
    assert torch.equal(learner.alpha, torch.zeros(2))


def test_batched_learner_is_deterministic():
    config = SACConfig(**SMALL)
    runs = []
    for _ in range(2):
        learner, _, sacs = _learner_and_sacs([3, 4], config)
        rngs = [np.random.default_rng(9), np.random.default_rng(10)]
        for _ in range(4):
            learner.gradient_step(
                MemberBatch.stack(
                    [sac.buffer.sample(32, rng) for sac, rng in zip(sacs, rngs, strict=True)]
                )
            )
        runs.append(
            [
                p.detach().clone()
                for p in (*learner.actor.parameters(), *learner.critic.parameters())
            ]
            + [learner.log_alpha.detach().clone()]
        )
    for a, b in zip(*runs, strict=True):
        assert torch.equal(a, b)


# -- timing (not a timed test: it reports, it does not assert a speed) ------------


def _median_ms(function, repeats: int, clock) -> float:
    samples = []
    for _ in range(repeats):
        start = clock()
        function()
        samples.append(clock() - start)
    return float(np.median(samples) * 1e3)


@pytest.mark.slow
def test_report_batched_step_timings(capsys):
    """One SAC gradient step at the SPEC defaults on nav2d's dims (obs 23, act 2,
    actor [128, 128], critics [64, 64], batch 256), one thread: K = 1 through
    ``algos/sac.py`` against K = 5 through the batched learner, interleaved.
    Run with ``pytest -m slow -s tests/algos/test_batched_sac.py``. It calls
    ``keep_freed_memory`` (process-wide), as a batched run should."""
    keep_freed_memory()
    config = SACConfig()
    obs_dim, members = 23, 5
    sac = _filled_sac(0, config, obs_dim=obs_dim, transitions=1000)
    fixed = sac.buffer.sample(config.batch_size, np.random.default_rng(0))
    sac.buffer.sample = lambda batch_size, rng: fixed  # time the update, not the sampling
    one, _, _ = _learner_and_sacs([0], config, obs_dim=obs_dim)
    learner, _, sacs = _learner_and_sacs(range(members), config, obs_dim=obs_dim)
    batch = MemberBatch.stack(
        [s.buffer.sample(config.batch_size, np.random.default_rng(1)) for s in sacs]
    )
    batch_one = MemberBatch.stack([fixed])
    steps = {
        "K=1 algos/sac.py": sac._gradient_step,
        "K=1 batched": lambda: one.gradient_step(batch_one),
        f"K={members} batched": lambda: learner.gradient_step(batch),
    }
    for function in steps.values():
        for _ in range(20):
            function()
    wall = {name: [] for name in steps}
    cpu = {name: [] for name in steps}
    for _ in range(200):
        for name, function in steps.items():
            wall[name].append(_median_ms(function, 1, time.perf_counter))
            cpu[name].append(_median_ms(function, 1, time.thread_time))
    base_wall, base_cpu = np.median(wall["K=1 algos/sac.py"]), np.median(cpu["K=1 algos/sac.py"])
    with capsys.disabled():
        for name in steps:
            w, c = np.median(wall[name]), np.median(cpu[name])
            print(
                f"\n{name:18s} wall {w:6.2f} ms ({w / base_wall:4.2f}x)  "
                f"thread cpu {c:6.2f} ms ({c / base_cpu:4.2f}x)"
            )
