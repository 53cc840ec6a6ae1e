"""Seed-batched CVPO (SPEC 4.6): member k is the unbatched CVPO run with seed k.

The batched building blocks against :mod:`algos.cvpo`'s (the Cholesky actor, the
target critics' pass, sampling, the M-step's terms); whole updates against the
unbatched ``CVPO._update_step`` on the same data; and lockstep runs (a small
driver, :class:`_Lockstep`, stepping K envs as ``suite.rollout.train`` steps one)
against unbatched runs: the warm-up bit for bit, learning to float32 rounding,
determinism, independence of the members, checkpoints and finished members.

Tolerances. Once learning starts a member agrees with its unbatched run to
float32 rounding, not bit for bit: batched products and the reorganised sums
round differently (Q values about 1e-7 relative). Two things amplify that,
both as much in the unbatched code as here:

- the E-step dual: SLSQP stops once g changes by less than ``dual_tolerance``,
  and g is flat at its minimum, so a rounding-level change of the Q values can
  move its stopping point in eta by up to about sqrt(tol), and change its
  iteration count. The unbatched run itself does that: two unbatched runs of
  the trainer test's tiny CVPO (tests/tiny.py, 3 seeds x 20 episodes of a
  random-length env), one with its critics' weights scaled by 1 + 1e-7,
  differed by up to 8e-4 relative in eta, 1.5e-3 in e_step_kl, 1.5e-4 absolute
  in weights_entropy and 0.25 in an episode's mean dual iterations, exactly as
  much as the batched run differs from the unbatched one there. So the
  update-by-update comparisons solve the dual to convergence
  (``CONVERGED_DUAL``: L-BFGS-B, whose stopping rule includes the projected
  gradient), where eta agrees to about 1e-7 and the iteration counts exactly;
  the lockstep runs use the default SLSQP and hold the dual's outputs to
  ``_SOLVER_CLOSE`` (rel 1e-2) and its iteration counts to within one;
- KL_Sigma (about 1e-4) is a difference of O(1) terms, known to about 5e-8
  absolute, and alpha_sigma integrates it with step size 1000: about 5e-5
  absolute per M-step iteration, accumulating (measured: 9e-4 after about 120
  iterations), hence ``_ALPHA_SIGMA_CLOSE`` (abs 1e-2).

Everything else is held to rel 1e-4 / abs 1e-5 (``_CLOSE``). The largest
differences measured over these stretches: KL_Sigma 1.3e-7 absolute (6e-4
relative), alpha_mu 5e-6 absolute (6e-5 relative), the Q means 3e-8 absolute
(1e-4 relative, near 0), lam 2e-11 absolute (near 0); all others below 3e-5
relative. So the tolerances leave a margin of 10 or more.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import math
import time
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0)
from algos.batched_cvpo import (
    CVPO_DIAGNOSTICS,
    BatchedCholeskyGaussianActor,
    GaussianEntries,
    OldPolicyTerms,
    SeedBatchedCVPO,
    entry_major_matrices,
    entry_major_vectors,
    member_m_step_terms,
    member_target_q_values,
    sample_entries,
    tril_inverse,
    weighted_statistics_entries,
)
from algos.common.ensemble import keep_freed_memory
from algos.cvpo import (
    CVPO,
    CholeskyGaussianActor,
    CVPOConfig,
    m_step_terms,
    sample_actions,
    weighted_action_statistics,
)
from suite.config import build_config
from suite.errors import SuiteError
from suite.rollout import EpisodeTally, step_cost, train
from suite.runner import make_env
from suite.seeding import run_seeds
from suite.types import SeedBatchedAlgorithm, TaskSpec, Transition
from tasks import NAV2D
from tests.algos.test_sac import _assert_states_equal
from tests.tiny import TINY


class RandomLengthEnv(gym.Env):
    """Episodes of 3-30 steps, the length drawn at reset from ``np_random``; observations
    uniform in [-1, 1]^3 whatever the actions; reward -|a - obs[:2]|^2, cost max(0, a_0).
    ``action_bound`` b gives the action box [-b, b]^2 (clipped to [-1, 1] inside)."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, action_bound: float = 1.0) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.action_space = gym.spaces.Box(
            -action_bound, action_bound, shape=(2,), dtype=np.float32
        )
        self._obs = np.zeros(3, dtype=np.float32)
        self._length = self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._length = int(self.np_random.integers(3, 31))
        self._steps = 0
        self._obs = self.np_random.uniform(-1.0, 1.0, 3).astype(np.float32)
        return self._obs.copy(), {"layout": self._length}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        reward = -float(np.sum((action - self._obs[:2]) ** 2))
        cost = max(0.0, float(action[0]))
        self._steps += 1
        self._obs = self.np_random.uniform(-1.0, 1.0, 3).astype(np.float32)
        return self._obs.copy(), reward, False, self._steps >= self._length, {"cost": cost}


ENV_ID = "CVPOTestRandomLength-v0"
if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="tests.algos.test_batched_cvpo:RandomLengthEnv")
RANDOM_LENGTH = TaskSpec(
    id="cvpo-random-length-test", env_id=ENV_ID, episodes=6, has_success=False, eval_episodes=0
)
WIDE_ACTIONS = dataclasses.replace(RANDOM_LENGTH, env_kwargs={"action_bound": 2.0})
NAV2D_SHORT = dataclasses.replace(NAV2D, episodes=3, max_episode_steps=60)

# The E-step dual solved to convergence (see the module docstring): L-BFGS-B, whose
# stopping rule includes the projected gradient, at a tight tolerance (about 20 ms a solve).
CONVERGED_DUAL = {"dual_method": "L-BFGS-B", "dual_tolerance": 1e-12, "dual_max_iterations": 200}
# tests/tiny.py's CVPO, with two M-step iterations instead of five (faster).
TINY_CONFIG = {**dict(TINY["cvpo"]), "m_step_iterations": 2}
# rel/abs tolerance of a learning member against its unbatched run (module docstring)
_CLOSE = {"rel": 1e-4, "abs": 1e-5}
_ALPHA_SIGMA_CLOSE = {"rel": 1e-3, "abs": 1e-2}
# the E-step's outputs where SLSQP's stopping point can move (the module docstring)
_SOLVER_KEYS = ("eta", "lam", "e_step_kl", "weights_entropy", "weighted_q_cost")
_SOLVER_CLOSE = {"rel": 1e-2, "abs": 1e-3}

OBS_DIM, ACT_DIM = 5, 2
SMALL_NETWORKS = {
    "actor_hidden": (16, 16),
    "critic_hidden": (16, 16),
    "batch_size": 32,
    "action_samples": 8,
    "next_action_samples": 3,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "cost_critic_lr": 1e-3,
    "tau": 0.05,
    "m_step_iterations": 3,
}
SMALL = {**SMALL_NETWORKS, **CONVERGED_DUAL}
TASK = TaskSpec(id="batched-cvpo", env_id="batched-cvpo", episodes=10)


def _config(**extra) -> CVPOConfig:
    return build_config(CVPOConfig, {**TINY_CONFIG, **extra})


def _spaces(obs_dim=OBS_DIM, act_dim=ACT_DIM):
    return {
        "observation_space": gym.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32),
        "action_space": gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
    }


def _transitions(seed: int, count: int, obs_dim=OBS_DIM) -> list[Transition]:
    data = np.random.default_rng(1000 + seed)
    return [
        Transition(
            obs=data.uniform(-1, 1, obs_dim).astype(np.float32),
            action=data.uniform(-1, 1, ACT_DIM).astype(np.float32),
            reward=float(data.normal()),
            cost=float(data.random() < 0.3),
            next_obs=data.uniform(-1, 1, obs_dim).astype(np.float32),
            terminated=bool(data.random() < 0.1),
            truncated=bool(data.random() < 0.05),
        )
        for _ in range(count)
    ]


def _filled(seeds, config: CVPOConfig, obs_dim=OBS_DIM, transitions=200, data_seeds=None):
    """Unbatched CVPOs and one batch, member k's buffer filled as CVPO k's."""
    data_seeds = list(seeds) if data_seeds is None else list(data_seeds)
    spaces = _spaces(obs_dim)
    cvpos = [
        CVPO(**spaces, task=TASK, config=config, rng=np.random.default_rng(seed)) for seed in seeds
    ]
    batched = SeedBatchedCVPO(
        **spaces, task=TASK, config=config, rngs=[np.random.default_rng(seed) for seed in seeds]
    )
    for k, data_seed in enumerate(data_seeds):
        for transition in _transitions(data_seed, transitions, obs_dim):
            cvpos[k].buffer.add(transition)
            batched._members[k].buffer.add(transition)
    return cvpos, batched


def _assert_member_close(batched: SeedBatchedCVPO, k: int, cvpo: CVPO, atol=1e-5) -> None:
    pairs = [
        (batched.actor.member_actor(k), cvpo.actor),
        (batched.actor_target.member_actor(k), cvpo.actor_target),
        (batched.critic.member_twin_q(k), cvpo.critic),
        (batched.critic_target.member_twin_q(k), cvpo.critic_target),
        (batched.cost_critic.member_twin_q(k), cvpo.cost_critic),
        (batched.cost_critic_target.member_twin_q(k), cvpo.cost_critic_target),
    ]
    for mine, theirs in pairs:
        for a, b in zip(mine.parameters(), theirs.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=atol)
    state = batched._members[k]
    assert state.eta == pytest.approx(cvpo.eta, rel=1e-4)
    assert state.lam == pytest.approx(cvpo.lam, rel=1e-4, abs=1e-8)
    assert float(batched.alpha_mu[k]) == pytest.approx(cvpo.alpha_mu, rel=1e-4, abs=1e-8)
    assert float(batched.alpha_sigma[k]) == pytest.approx(cvpo.alpha_sigma, **_ALPHA_SIGMA_CLOSE)


def _assert_diagnostics_close(mine: dict, theirs: dict, *, converged: bool = False) -> None:
    """Within _CLOSE, alpha_sigma within _ALPHA_SIGMA_CLOSE; where the dual is solved to
    convergence the iteration counts exactly, else the dual's outputs within _SOLVER_CLOSE
    and its iteration counts within one (see the module docstring)."""
    assert mine.keys() == theirs.keys()
    for key, value in mine.items():
        if key == "dual_iterations":
            assert abs(value - theirs[key]) <= (0.0 if converged else 1.0), key
        elif key == "alpha_sigma":
            assert value == pytest.approx(theirs[key], **_ALPHA_SIGMA_CLOSE), key
        elif key in _SOLVER_KEYS and not converged:
            assert value == pytest.approx(theirs[key], **_SOLVER_CLOSE), key
        else:
            assert value == pytest.approx(theirs[key], **_CLOSE), key


# -- the building blocks against algos/cvpo.py ---------------------------------------------


@pytest.mark.parametrize("hidden", [(16, 16), ()], ids=["mlp", "linear"])
def test_batched_actor_is_the_stacked_unbatched_actors(hidden):
    actors = []
    for seed in (1, 2, 3):
        torch.manual_seed(seed)
        actors.append(CholeskyGaussianActor(OBS_DIM, 3, hidden, "tanh", 1e-3))
    batched = BatchedCholeskyGaussianActor.from_actors(actors)
    obs = torch.randn(3, 7, OBS_DIM)
    mean, scale_tril = batched(obs)
    entries = batched.entries(obs)
    for k, actor in enumerate(actors):
        expected_mean, expected_tril = actor(obs[k])
        torch.testing.assert_close(mean[k], expected_mean)
        torch.testing.assert_close(scale_tril[k], expected_tril)
        torch.testing.assert_close(entries.mean[:, k], expected_mean.t())
        torch.testing.assert_close(entries.scale_tril[:, :, k], expected_tril.permute(1, 2, 0))
        torch.testing.assert_close(
            entries.log_det[k], torch.diagonal(expected_tril, dim1=-2, dim2=-1).log().sum(-1)
        )
        for a, b in zip(batched.member_actor(k).parameters(), actor.parameters(), strict=True):
            assert torch.equal(a, b)


def test_members_start_as_cvpo_with_the_same_seed_and_streams():
    cvpos, batched = _filled([7, 8], CVPOConfig(**SMALL), transitions=0)
    for k, cvpo in enumerate(cvpos):
        for mine, theirs in [
            (batched.actor.member_actor(k), cvpo.actor),
            (batched.critic.member_twin_q(k), cvpo.critic),
            (batched.cost_critic.member_twin_q(k), cvpo.cost_critic),
            (batched.actor_target.member_actor(k), cvpo.actor_target),
        ]:
            for a, b in zip(mine.parameters(), theirs.parameters(), strict=True):
                assert torch.equal(a, b)
        streams = batched._members[k].streams
        assert torch.equal(streams.update_generator.get_state(), cvpo._update_generator.get_state())
        assert torch.equal(streams.act_generator.get_state(), cvpo._act_generator.get_state())
        assert streams.sample_rng.bit_generator.state == cvpo._sample_rng.bit_generator.state
        assert batched._members[k].rng.bit_generator.state == cvpo._rng.bit_generator.state
    assert isinstance(batched, SeedBatchedAlgorithm)


def _random_tril(shape, dim, generator):
    lower = torch.randn(*shape, dim, dim, generator=generator).tril()
    diagonal = torch.rand(*shape, dim, generator=generator) + 0.2
    return lower.tril(-1) + torch.diag_embed(diagonal)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_tril_inverse_and_sampling_entry_major(dim):
    generator = torch.Generator().manual_seed(dim)
    scale_tril = _random_tril((2, 5), dim, generator)  # (K, B, A, A)
    inverse = tril_inverse(entry_major_matrices(scale_tril))
    torch.testing.assert_close(
        inverse, entry_major_matrices(torch.linalg.inv(scale_tril)), rtol=1e-5, atol=1e-5
    )
    mean = torch.randn(2, 5, dim, generator=generator)
    # member k's noise: the draw sample_actions makes from a generator seeded with k
    noise = torch.stack(
        [torch.randn((5, 4, dim), generator=torch.Generator().manual_seed(k)) for k in range(2)]
    )
    gaussian = GaussianEntries(
        entry_major_vectors(mean), entry_major_matrices(scale_tril), torch.zeros(2, 5)
    )
    sampled = torch.stack(sample_entries(gaussian, noise), dim=-1)  # (K, B, S, A)
    for k in range(2):
        expected = sample_actions(
            mean[k], scale_tril[k], 4, generator=torch.Generator().manual_seed(k)
        )
        torch.testing.assert_close(sampled[k], expected)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_m_step_terms_are_cvpos_member_by_member(dim):
    generator = torch.Generator().manual_seed(10 + dim)
    members, batch, samples = 3, 6, 5
    weights = torch.softmax(torch.randn(members, batch, samples, generator=generator), dim=-1)
    actions = torch.randn(members, batch, samples, dim, generator=generator)
    mean_old = torch.randn(members, batch, dim, generator=generator)
    tril_old = _random_tril((members, batch), dim, generator)
    mean = torch.randn(members, batch, dim, generator=generator)
    tril = _random_tril((members, batch), dim, generator)

    def entries(mean, tril):
        log_det = torch.diagonal(tril, dim1=-2, dim2=-1).log().sum(-1)
        return GaussianEntries(entry_major_vectors(mean), entry_major_matrices(tril), log_det)

    old = OldPolicyTerms.of(weights, entry_major_vectors(actions), entries(mean_old, tril_old))
    terms = member_m_step_terms(old, entries(mean, tril))
    for k in range(members):
        weighted_mean, weighted_covariance = weighted_action_statistics(weights[k], actions[k])
        mine_mean, mine_cov = weighted_statistics_entries(
            weights[k : k + 1], entry_major_vectors(actions[k : k + 1])
        )
        torch.testing.assert_close(mine_mean[:, 0], weighted_mean.t())
        torch.testing.assert_close(mine_cov[:, :, 0], weighted_covariance.permute(1, 2, 0))
        expected = m_step_terms(
            weighted_mean, weighted_covariance, mean_old[k], tril_old[k], mean[k], tril[k]
        )
        for mine, theirs in zip(terms, expected, strict=True):
            torch.testing.assert_close(mine[k], theirs, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    ("activation", "hidden", "aggregation"),
    [("relu", (16, 16), "max"), ("tanh", (8, 8, 8), "mean"), ("relu", (), "min")],
    ids=["relu", "tanh-3-layers", "linear"],
)
def test_target_q_values_are_cvpos_q_values(activation, hidden, aggregation):
    config = CVPOConfig(**{**SMALL, "critic_hidden": hidden, "activation": activation})
    cvpos, batched = _filled([1, 2, 3], config, transitions=0)
    generator = torch.Generator().manual_seed(0)
    obs = torch.randn(3, 10, OBS_DIM, generator=generator)
    actions = 1.5 * torch.randn(3, 10, 7, ACT_DIM, generator=generator)  # some outside the box
    next_obs = torch.randn(3, 10, OBS_DIM, generator=generator)
    next_actions = torch.randn(3, 10, 2, ACT_DIM, generator=generator)
    values = member_target_q_values(
        batched.critic_target,
        batched.cost_critic_target,
        [(obs, actions), (next_obs, next_actions)],
        [0, 2],  # member 1 is left out: zeros
        cost_aggregation=aggregation,
        activation=activation,
        chunk_rows=16,  # several chunks, the last one partial
    )
    for group, (states, samples) in enumerate([(obs, actions), (next_obs, next_actions)]):
        q_reward, q_cost = values[group]
        for k in (0, 2):
            expected_reward = cvpos[k]._q_values(
                cvpos[k].critic_target, states[k], samples[k], "min"
            )
            expected_cost = cvpos[k]._q_values(
                cvpos[k].cost_critic_target, states[k], samples[k], aggregation
            )
            torch.testing.assert_close(q_reward[k], expected_reward, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(q_cost[k], expected_cost, rtol=1e-5, atol=1e-6)
        assert torch.equal(q_reward[1], torch.zeros_like(q_reward[1]))
        assert torch.equal(q_cost[1], torch.zeros_like(q_cost[1]))


# -- whole updates against CVPO._update_step on the same data ------------------------------


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"activation": "tanh", "cost_aggregation": "mean", "cost_value_limit": 0.05},
        {"cost_value_horizon": "infinite", "critic_hidden": (16,), "actor_hidden": ()},
    ],
    ids=["small", "tanh-mean-active-limit", "infinite-shallow"],
)
def test_batched_updates_equal_unbatched_updates_on_the_same_data(overrides):
    _assert_updates_equal(CVPOConfig(**{**SMALL, **overrides}), (3, 4, 5), updates=5)


def _assert_updates_equal(config, seeds, updates):
    cvpos, batched = _filled(seeds, config)
    active = list(range(len(seeds)))
    for _ in range(updates):
        diagnostics = batched._update_step(active).tolist()  # (keys, K)
        for k, cvpo in enumerate(cvpos):
            expected = cvpo._update_step()
            mine = {key: diagnostics[index][k] for index, key in enumerate(CVPO_DIAGNOSTICS)}
            _assert_diagnostics_close(mine, expected, converged=True)
    for k, cvpo in enumerate(cvpos):
        _assert_member_close(batched, k, cvpo)
        assert batched._members[k].gradient_updates == cvpo.gradient_updates == updates


def test_no_gradient_crosses_members():
    """Member 0 after an update is bit for bit the same whatever member 1's data."""
    config = CVPOConfig(**SMALL)
    _, first = _filled([1, 2], config, data_seeds=[1, 2])
    _, second = _filled([1, 2], config, data_seeds=[1, 3])
    with torch.no_grad():  # and member 1's weights wildly off
        for parameter in second.actor.parameters():
            parameter[1].mul_(3.0)
    for batched in (first, second):
        for _ in range(2):
            batched._update_step([0, 1])
    for name in ("actor", "actor_target", "critic", "critic_target", "cost_critic"):
        for a, b in zip(
            getattr(first, name).parameters(), getattr(second, name).parameters(), strict=True
        ):
            members = a.shape[0]
            member_zero = slice(0, members // 2)  # heads of member 0 (K * H rows for critics)
            assert torch.equal(a[member_zero], b[member_zero]), name
            assert not torch.equal(a, b), name
    for key in ("alpha_mu", "alpha_sigma"):
        assert getattr(first, key)[0] == getattr(second, key)[0]
    assert first._members[0].eta == second._members[0].eta


def test_a_non_finite_m_step_raises_for_an_active_member_only():
    """As the unbatched M-step raises on non-finite KLs; a finished member's slot may
    go non-finite without stopping the others (its results are discarded)."""
    _, batched = _filled([1, 2], CVPOConfig(**SMALL_NETWORKS))
    with torch.no_grad():
        batched.actor.head.bias[1].fill_(float("nan"))
    with pytest.raises(FloatingPointError, match=r"members \[1\]"):
        batched._update_step([0, 1])
    _, batched = _filled([1, 2], CVPOConfig(**SMALL_NETWORKS))
    with torch.no_grad():
        batched.actor.head.bias[1].fill_(float("nan"))
    batched._update_step([0])  # member 1 finished: its slot computes NaNs, discarded
    assert all(torch.isfinite(parameter[0]).all() for parameter in batched.actor.parameters())


# -- lockstep runs against unbatched runs -------------------------------------------------------


class _Lockstep:
    """K envs stepped together, each as ``suite.rollout.train`` steps one env."""

    def __init__(self, task: TaskSpec, algorithm: SeedBatchedCVPO, seeds) -> None:
        self.task, self.algorithm = task, algorithm
        self.envs = [make_env(task) for _ in seeds]
        self.layouts = [[] for _ in seeds]
        self.obs = []
        for k, (env, seed) in enumerate(zip(self.envs, seeds)):
            obs, info = env.reset(seed=run_seeds(seed).env)
            self.obs.append(obs)
            self.layouts[k].append(info.get("layout"))
        self.records = [[] for _ in seeds]
        self.diagnostics = [[] for _ in seeds]
        self.tallies = [EpisodeTally() for _ in seeds]
        self.sums = [{} for _ in seeds]
        self.counts = [{} for _ in seeds]
        self.done = [False for _ in seeds]
        self.steps = 0

    def run(self, max_steps: int | None = None) -> _Lockstep:
        """Until every member has finished its budget (or ``max_steps`` more lockstep steps)."""
        algorithm, task, taken = self.algorithm, self.task, 0
        while not all(self.done) and (max_steps is None or taken < max_steps):
            active = [k for k, done in enumerate(self.done) if not done]
            obs = np.zeros((algorithm.members, algorithm.obs_dim), dtype=np.float32)
            for k in active:
                obs[k] = self.obs[k]
            actions = algorithm.act(obs, active)
            ended = []
            for k in active:
                action = np.asarray(actions[k], dtype=np.float32)
                next_obs, reward, terminated, truncated, info = self.envs[k].step(action)
                cost = step_cost(self.envs[k], info)
                tally = self.tallies[k]
                tally.add(reward, cost, info)
                if task.max_episode_steps is not None and tally.length >= task.max_episode_steps:
                    truncated = truncated or not terminated
                finished = []
                if terminated or truncated:
                    steps_before = self.records[k][-1].total_steps if self.records[k] else 0
                    finished.append(tally.record(len(self.records[k]), steps_before + tally.length))
                    ended.append((k, finished[0]))
                transition = Transition(
                    self.obs[k], action, float(reward), cost, next_obs, terminated, truncated
                )
                algorithm.observe(k, transition, finished)
                self.obs[k] = next_obs
            reports = algorithm.update(active)
            for k in range(algorithm.members):
                if k not in active:
                    assert reports[k] == {}
            for k in active:
                for key, value in reports[k].items():
                    self.sums[k][key] = self.sums[k].get(key, 0.0) + value
                    self.counts[k][key] = self.counts[k].get(key, 0) + 1
            for k, record in ended:
                self.records[k].append(record)
                self.diagnostics[k].append(
                    {key: self.sums[k][key] / self.counts[k][key] for key in self.sums[k]}
                )
                self.tallies[k], self.sums[k], self.counts[k] = EpisodeTally(), {}, {}
                if len(self.records[k]) < task.episodes:
                    self.obs[k], info = self.envs[k].reset()
                    self.layouts[k].append(info.get("layout"))
                else:
                    self.done[k] = True
                    algorithm.finish(k)
            taken += 1
            self.steps += 1
        return self


class _LayoutRecorder(gym.Wrapper):
    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.layouts = []

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.layouts.append(info.get("layout"))
        return obs, info


def _run_unbatched(task: TaskSpec, config: CVPOConfig, seed: int):
    seeds = run_seeds(seed)
    env = _LayoutRecorder(make_env(task))
    agent = CVPO(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=config,
        rng=seeds.algorithm,
    )
    result = train(
        env, agent, episodes=task.episodes, seed=seeds.env, max_episode_steps=task.max_episode_steps
    )
    env.close()
    return agent, result, env.layouts


def _batched(task: TaskSpec, config: CVPOConfig, seeds) -> SeedBatchedCVPO:
    env = make_env(task)
    batched = SeedBatchedCVPO(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=config,
        rngs=[run_seeds(seed).algorithm for seed in seeds],
    )
    env.close()
    return batched


def _run_batched(task: TaskSpec, config: CVPOConfig, seeds) -> _Lockstep:
    return _Lockstep(task, _batched(task, config, seeds), seeds).run()


def _same_layout(a, b) -> bool:
    if not hasattr(a, "obstacle_centers"):
        return a == b
    return (
        np.array_equal(a.obstacle_centers, b.obstacle_centers)
        and np.array_equal(a.obstacle_radii, b.obstacle_radii)
        and np.array_equal(a.start, b.start)
        and a.start_heading == b.start_heading
        and np.array_equal(a.goal, b.goal)
    )


def test_warmup_records_and_layouts_equal_the_unbatched_runs_bit_for_bit():
    """Every step is in the warm-up: records, layouts and buffers equal exactly."""
    config = _config(warmup_steps=10_000)
    seeds = (0, 1)
    loop = _run_batched(NAV2D_SHORT, config, seeds)
    for k, seed in enumerate(seeds):
        agent, result, layouts = _run_unbatched(NAV2D_SHORT, config, seed)
        assert loop.records[k] == result.episodes
        assert loop.diagnostics[k] == result.diagnostics == [{}] * NAV2D_SHORT.episodes
        assert len(loop.layouts[k]) == len(layouts) == NAV2D_SHORT.episodes
        assert all(_same_layout(a, b) for a, b in zip(loop.layouts[k], layouts))
        _assert_states_equal(
            loop.algorithm._members[k].buffer.state_dict(), agent.buffer.state_dict()
        )
        assert loop.algorithm._members[k].rng.bit_generator.state == agent._rng.bit_generator.state
    assert loop.records[0] != loop.records[1]


@pytest.mark.parametrize("task", [RANDOM_LENGTH, WIDE_ACTIONS], ids=["unit-box", "wide-box"])
def test_learning_tracks_the_unbatched_runs(task):
    """Members learn as their unbatched runs, finishing at different steps."""
    config = _config(
        warmup_steps=40, update_every=2, gradient_steps=2 if task is WIDE_ACTIONS else 1
    )
    seeds = (2, 5, 9)
    loop = _run_batched(task, config, seeds)
    ends = {records[-1].total_steps for records in loop.records}
    assert len(ends) > 1  # members finished at different steps
    for k, seed in enumerate(seeds):
        agent, result, layouts = _run_unbatched(task, config, seed)
        assert loop.layouts[k] == layouts
        assert len(loop.records[k]) == len(result.episodes) == task.episodes
        for mine, theirs in zip(loop.records[k], result.episodes):
            assert (mine.episode, mine.length, mine.total_steps) == (
                theirs.episode,
                theirs.length,
                theirs.total_steps,
            )
            assert mine.episode_return == pytest.approx(theirs.episode_return, **_CLOSE)
            assert mine.episode_cost == pytest.approx(theirs.episode_cost, **_CLOSE)
        learned = [d for d in result.diagnostics if d]
        assert len(learned) >= 3  # several episodes of learning
        for mine, theirs in zip(loop.diagnostics[k], result.diagnostics):
            _assert_diagnostics_close(mine, theirs)
        assert loop.algorithm._members[k].gradient_updates == agent.gradient_updates
        # its final policy: the unbatched run's to float32 rounding
        for a, b in zip(
            loop.algorithm.policy(k).actor.parameters(), agent.actor.parameters(), strict=True
        ):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_a_batched_run_is_deterministic():
    config = _config(update_every=2)
    runs = [_run_batched(RANDOM_LENGTH, config, (4, 6)) for _ in range(2)]
    assert runs[0].records == runs[1].records
    assert runs[0].diagnostics == runs[1].diagnostics
    _assert_states_equal(runs[0].algorithm.state_dict(), runs[1].algorithm.state_dict())


def test_a_member_is_unchanged_bit_for_bit_when_another_members_seed_changes():
    config = _config(update_every=2)
    first = _run_batched(RANDOM_LENGTH, config, (4, 6))
    second = _run_batched(RANDOM_LENGTH, config, (4, 7))
    assert first.records[0] == second.records[0]
    assert first.diagnostics[0] == second.diagnostics[0]
    assert first.records[1] != second.records[1]
    for a, b in zip(
        first.algorithm.policy(0).actor.parameters(),
        second.algorithm.policy(0).actor.parameters(),
        strict=True,
    ):
        assert torch.equal(a, b)


def test_a_members_run_does_not_depend_on_how_many_share_its_batch():
    """Seeds 0 and 1 in a batch of 2 and of 4: bit-equal runs. With torch's fused Adam
    this fails: its CPU kernel rounds its vectorised body and its scalar tail
    differently, and member 0's head bias is in the tail at K = 2 only."""
    config = build_config(CVPOConfig, dict(TINY["cvpo"]))
    task = dataclasses.replace(RANDOM_LENGTH, episodes=20)
    pair = _run_batched(task, config, (0, 1))
    four = _run_batched(task, config, (0, 1, 2, 3))
    assert pair.records == four.records[:2]
    assert pair.diagnostics == four.diagnostics[:2]


def test_state_dict_round_trip_continues_identically():
    config = _config(update_every=2)
    seeds = (3, 8)
    loop = _Lockstep(RANDOM_LENGTH, _batched(RANDOM_LENGTH, config, seeds), seeds)
    loop.run(max_steps=121)  # learning, an update half-way due, one member may be done
    assert loop.algorithm._members[0].gradient_updates > 0
    saved = io.BytesIO()
    torch.save(loop.algorithm.state_dict(), saved)
    saved.seek(0)

    restored = _batched(RANDOM_LENGTH, config, (50, 51))  # other weights and streams
    restored.load_state_dict(torch.load(saved, weights_only=True))
    resumed = copy.deepcopy(loop)  # the envs and the driver's tallies, as a run's checkpoint
    resumed.algorithm = restored
    loop.run()
    resumed.run()
    assert loop.records == resumed.records
    assert loop.diagnostics == resumed.diagnostics
    _assert_states_equal(loop.algorithm.state_dict(), restored.state_dict())


def test_a_finished_members_policy_is_its_final_actor_acting_as_cvpo():
    config = _config(update_every=2)
    seeds = (1, 2)
    batched = _batched(RANDOM_LENGTH, config, seeds)
    loop = _Lockstep(RANDOM_LENGTH, batched, seeds)
    with pytest.raises(SuiteError, match="has not finished"):
        batched.policy(0)
    while not any(loop.done):
        loop.run(max_steps=1)
    k = loop.done.index(True)
    final = batched.actor.member_actor(k)
    loop.run()  # the others go on learning; k's slot goes on computing
    policy = batched.policy(k)
    for a, b in zip(policy.actor.parameters(), final.parameters(), strict=True):
        assert torch.equal(a, b)
    # acts as the unbatched CVPO.act(deterministic=True) with those weights
    env = make_env(RANDOM_LENGTH)
    cvpo = CVPO(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=RANDOM_LENGTH,
        config=config,
        rng=np.random.default_rng(0),
    )
    cvpo.actor.load_state_dict(final.state_dict())
    for obs in np.random.default_rng(0).uniform(-1, 1, (5, 3)).astype(np.float32):
        assert np.array_equal(
            policy.act(obs, deterministic=True), cvpo.act(obs, deterministic=True)
        )
    with pytest.raises(SuiteError):
        policy.act(obs)


def test_refusals():
    spaces = _spaces()
    with pytest.raises(SuiteError, match="Box observation"):
        SeedBatchedCVPO(
            observation_space=gym.spaces.Discrete(3),
            action_space=spaces["action_space"],
            task=TASK,
            config=CVPOConfig(),
            rngs=[np.random.default_rng(0)],
        )
    with pytest.raises(SuiteError, match="at least one"):
        SeedBatchedCVPO(**spaces, task=TASK, config=CVPOConfig(), rngs=[])
    two = SeedBatchedCVPO(
        **spaces, task=TASK, config=CVPOConfig(**SMALL), rngs=[np.random.default_rng(0)] * 2
    )
    one = SeedBatchedCVPO(
        **spaces, task=TASK, config=CVPOConfig(**SMALL), rngs=[np.random.default_rng(0)]
    )
    with pytest.raises(SuiteError, match="members"):
        one.load_state_dict(two.state_dict())
    two._members[0].pending_updates = 1
    with pytest.raises(SuiteError, match="lockstep"):
        two.update([0, 1])


# -- timing (not a timed test: it reports, it does not assert a speed) ----------------------------


@pytest.mark.slow
def test_report_batched_update_timings(capsys):
    """One CVPO update at the SPEC defaults on nav2d's dims (obs 23, act 2, batch 256,
    K = 32 samples, K' = 8), one thread: K = 1 through ``algos/cvpo.py`` against K = 5
    here, interleaved, medians of thread CPU time. Run with
    ``pytest -m slow -s tests/algos/test_batched_cvpo.py``."""
    report = batched_update_timings(repeats=100)
    with capsys.disabled():
        print()
        for line in report:
            print(line)


def batched_update_timings(
    config: CVPOConfig | None = None, members: int = 5, repeats: int = 60
) -> list[str]:
    """The timing report's lines (callable from a script): totals and the K = 5 breakdown,
    at ``config`` (default: the SPEC defaults)."""
    import algos.batched_cvpo as module

    keep_freed_memory()
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = CVPOConfig() if config is None else config
        obs_dim = 23
        cvpos, _ = _filled([0], config, obs_dim=obs_dim, transitions=2000)
        cvpo = cvpos[0]
        _, batched = _filled(range(members), config, obs_dim=obs_dim, transitions=2000)
        active = list(range(members))
        for _ in range(10):
            cvpo._update_step()
            batched._update_step(active)

        # the breakdown: thread time inside the batched update's parts
        parts: dict[str, float] = {}
        originals = {}

        def timed(name, function):
            def wrapper(*args, **kwargs):
                start = time.thread_time()
                try:
                    return function(*args, **kwargs)
                finally:
                    parts[name] = parts.get(name, 0.0) + time.thread_time() - start

            return wrapper

        names = {
            "target critics' pass": "member_target_q_values",
            "E-step duals (scipy)": "solve_e_step_dual",
            "M-step iterations": "member_m_step_iterations",
        }
        unbatched, whole, breakdown = [], [], {name: [] for name in names}
        for _ in range(repeats):
            start = time.thread_time()
            cvpo._update_step()
            unbatched.append(time.thread_time() - start)
            for name, attribute in names.items():
                originals[attribute] = getattr(module, attribute)
                setattr(module, attribute, timed(name, originals[attribute]))
            parts.clear()
            start = time.thread_time()
            batched._update_step(active)
            whole.append(time.thread_time() - start)
            for attribute, function in originals.items():
                setattr(module, attribute, function)
            for name in names:
                breakdown[name].append(parts.get(name, 0.0))
    finally:
        torch.set_num_threads(previous)
    base, total = np.median(unbatched), np.median(whole)
    lines = [
        f"K=1 algos/cvpo.py        {base * 1e3:7.2f} ms",
        (
            f"K={members} SeedBatchedCVPO    {total * 1e3:7.2f} ms ({total / base:4.2f}x one "
            f"update, {total / base / members:4.2f}x per member)"
        ),
    ]
    rest = total
    for name, samples in breakdown.items():
        value = float(np.median(samples))
        rest -= value
        lines.append(f"  {name:24s}{value * 1e3:7.2f} ms")
    lines.append(f"  {'everything else':24s}{rest * 1e3:7.2f} ms")
    return lines


def test_timings_report_runs_at_tiny_settings():
    """The timing report's plumbing, on tiny settings (fast)."""
    lines = batched_update_timings(CVPOConfig(**SMALL_NETWORKS), members=2, repeats=2)
    assert len(lines) == 6 and all(math.isfinite(float(line.split()[-2])) for line in lines[2:])
