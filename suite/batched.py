"""Seed-batched training: K seeds of SAC (SPEC 4.1) in one process, as one ensemble.

:func:`train_seed_batched` runs K jobs that differ only in their seed as K
*members*: network weights with a leading member axis
(:class:`algos.batched_sac.BatchedSACLearner`), one environment per member
(``runner.make_env``, so any task's env), one :class:`ReplayBuffer` per
member, and per member its own random streams and optimiser state. It
returns one :class:`JobResult` per job, with the meaning of
:func:`suite.runner.execute`'s.

**Member k is the unbatched run with its seed.** Everything random is drawn
as the unbatched job draws it from ``run_seeds(job.seed)``:

- the env is seeded once, at its first reset, with ``seeds.env``; later
  resets are unseeded; ``task.max_episode_steps`` truncates as in
  :func:`suite.rollout.train`;
- the algorithm stream ``seeds.algorithm`` gives, in ``SAC.__init__``'s order
  (:func:`algos.batched_sac.sac_member_streams`), the network seed (member
  k's initial weights are bit-equal to the unbatched SAC's), the action-noise
  generator, the update-noise generator and the replay-sampling generator;
  the warm-up's uniform actions are then drawn from the stream itself;
- after the run, the deterministic policy is evaluated on a fresh env seeded
  with ``seeds.evaluation`` for ``task.eval_episodes`` episodes, through
  :func:`suite.rollout.evaluate`.

So during the warm-up (no learning) member k's transitions, records and
layouts equal the unbatched run's bit for bit. Once learning starts they
agree to float32 rounding only: the batched products and the fused Adam of
the learner round differently from SAC's unbatched ones (see
:mod:`algos.common.ensemble`, "Numerics"), and a trajectory may drift from
the unbatched one as those differences grow. Members never mix: member k's
run does not depend on the other members' seeds, data or results (tested
bit for bit).

**Lockstep.** Every loop iteration steps each unfinished member's env once,
then takes one batched update when one is due. Since all members start
together and each steps once per iteration, an unfinished member's env-step
count is the iteration count, so SAC's schedule (uniform actions for
``warmup_steps`` steps; from step ``warmup_steps`` on, ``gradient_steps``
gradient steps every ``update_every`` env steps, once the buffer holds a
batch) is the same for all of them: each member learns exactly when its
unbatched run would.

**Finished members.** A member that has completed its episode budget stops
stepping and learning. The ensemble keeps computing it (its slot is fed its
last mini-batch again, and its action noise is zero), and everything that
computation produces is discarded: its policy was copied out as an unbatched
actor when it finished (that copy is what is evaluated), and its records,
diagnostics and streams are no longer touched. This is exact for the others
(nothing mixes members; Adam is elementwise) and simple; its cost is the
wasted share of each step after the first member finishes (budgets are in
episodes, and episodes end early at the goal, so members finish at
different steps). Shrinking the ensemble instead would need slicing every
stacked tensor and Adam state.

**Per-episode diagnostics** are those of :func:`suite.rollout.train`: per
member, the mean over the updates in that episode of what SAC's ``update()``
would return (the mean over its gradient steps when several are due).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch

from algos.batched_sac import BatchedSACLearner, MemberBatch, MemberStreams
from algos.common.buffers import Batch, ReplayBuffer
from algos.common.ensemble import keep_freed_memory
from algos.common.networks import ActionScale, SquashedGaussianActor
from algos.sac import SAC, SACConfig
from suite.errors import SuiteError
from suite.rollout import EpisodeTally, check_action, evaluate, step_cost
from suite.runner import Job, JobResult, ResolvedJob, make_env, resolve
from suite.seeding import RunSeeds, run_seeds
from suite.types import EpisodeRecord, Transition

# The algorithms that can be seed-batched (their registry ids).
SEED_BATCHED_ALGORITHMS = ("sac",)

# SAC's diagnostics, in the order ``SAC.update()`` reports them.
_DIAGNOSTICS = ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "alpha_loss")

# Called after every episode of every member with (that member's job, record,
# diagnostics of the episode, env steps per second of that member so far).
BatchedEpisodeCallback = Callable[[Job, EpisodeRecord, dict[str, float], float], None]


def check_seed_batch(jobs: Sequence[Job]) -> list[ResolvedJob]:
    """Resolve ``jobs`` and refuse any that cannot train as one seed batch.

    They must be at least one, of a seed-batched algorithm, and equal except
    for their (distinct) seeds: same task, algorithm, variant, episode budget
    and overrides.
    """
    jobs = list(jobs)
    if not jobs:
        raise SuiteError("a seed batch needs at least one job")
    first = jobs[0]
    if first.algorithm not in SEED_BATCHED_ALGORITHMS:
        raise SuiteError(
            f"{first.algorithm} cannot be seed-batched; batched algorithms: "
            f"{', '.join(SEED_BATCHED_ALGORITHMS)}"
        )
    for job in jobs[1:]:
        for name in ("task", "algorithm", "variant", "episodes", "overrides"):
            if getattr(job, name) != getattr(first, name):
                raise SuiteError(
                    f"a seed batch's jobs may differ only in their seed, but {job.label} has "
                    f"{name} {getattr(job, name)!r} and {first.label} {getattr(first, name)!r}"
                )
    seeds = [job.seed for job in jobs]
    if len(set(seeds)) != len(seeds):
        raise SuiteError(f"a seed batch needs distinct seeds, got {seeds}")
    resolved = [resolve(job) for job in jobs]
    if resolved[0].algorithm_class is not SAC:
        raise SuiteError(f"{first.algorithm} does not resolve to SAC; it cannot be seed-batched")
    return resolved


class SACMemberPolicy:
    """One member's policy as an unbatched algorithm, for :func:`suite.rollout.evaluate`.

    Acts as ``SAC.act(obs, deterministic=True)`` does, on an unbatched copy
    of the member's actor; it does not learn.
    """

    def __init__(self, actor: SquashedGaussianActor, action_scale: ActionScale) -> None:
        self.actor = actor
        self.action_scale = action_scale

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        if not deterministic:
            raise SuiteError("a batched member's policy view acts deterministically only")
        obs_tensor = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, -1))
        with torch.no_grad():
            unit = self.actor.deterministic(obs_tensor)[0].numpy()
        return self.action_scale.to_env(unit)

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        raise SuiteError("a batched member's policy view does not learn")

    def update(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])


@dataclass
class _Member:
    """One seed's part of a batched run: its env, streams, replay and records."""

    job: Job
    seeds: RunSeeds
    env: gym.Env
    streams: MemberStreams
    buffer: ReplayBuffer
    obs: np.ndarray
    episodes: list[EpisodeRecord] = field(default_factory=list)
    diagnostics: list[dict[str, float]] = field(default_factory=list)
    env_steps: int = 0
    finished: bool = False
    final_actor: SquashedGaussianActor | None = None
    wall_seconds: float = 0.0
    last_batch: Batch | None = None
    tally: EpisodeTally = field(default_factory=EpisodeTally)  # the episode in progress
    sums: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def start_episode(self, obs: np.ndarray) -> None:
        self.obs = obs
        self.tally = EpisodeTally()
        self.sums, self.counts = {}, {}


def train_seed_batched(
    jobs: Sequence[Job], on_episode: BatchedEpisodeCallback | None = None
) -> list[JobResult]:
    """Train the SAC jobs ``jobs`` (differing only in seed) as one batched ensemble.

    Returns one :class:`JobResult` per job, in order: its training records and
    per-episode diagnostics, its env steps, its held-out evaluation, and as
    ``wall_seconds`` the batched run's wall time until that member finished
    training (the members share the process, so these overlap).
    """
    resolved = check_seed_batch(jobs)
    # As execute(): one thread, so CPU runs with the same seeds are bit-identical.
    torch.set_num_threads(1)
    keep_freed_memory()  # algos.common.ensemble: batched steps reuse freed blocks
    task, config = resolved[0].task, resolved[0].config
    assert isinstance(config, SACConfig)
    start = time.perf_counter()
    seeds = [run_seeds(item.job.seed) for item in resolved]
    envs: list[gym.Env] = []
    members: list[_Member] = []
    try:
        envs.extend(make_env(task) for _ in resolved)
        env = envs[0]
        if not isinstance(env.observation_space, gym.spaces.Box):
            raise SuiteError(f"SAC needs a Box observation space, got {env.observation_space!r}")
        action_scale = ActionScale.from_space(env.action_space)
        obs_dim = int(np.prod(env.observation_space.shape))
        act_dim = action_scale.act_dim
        # Member k draws from its algorithm stream what SAC.__init__ draws, in its order.
        learner, streams = BatchedSACLearner.from_rngs(
            obs_dim=obs_dim,
            act_dim=act_dim,
            config=config,
            rngs=[member_seeds.algorithm for member_seeds in seeds],
        )
        for item, member_seeds, member_env, member_streams in zip(resolved, seeds, envs, streams):
            obs, _ = member_env.reset(seed=member_seeds.env)  # seeded once, as train() does
            members.append(
                _Member(
                    job=item.job,
                    seeds=member_seeds,
                    env=member_env,
                    streams=member_streams,
                    buffer=ReplayBuffer(obs_dim, act_dim, config.buffer_capacity),
                    obs=obs,
                )
            )
        _train_lockstep(
            members,
            learner,
            action_scale,
            task.episodes,
            task.max_episode_steps,
            on_episode,
            start,
        )
    finally:
        for env in envs:
            env.close()

    results = []
    for member in members:
        evals: list[EpisodeRecord] = []
        if task.eval_episodes > 0:
            # As execute(): a fresh env on the run's held-out evaluation layouts.
            eval_env = make_env(task)
            try:
                assert member.final_actor is not None
                evals = evaluate(
                    eval_env,
                    SACMemberPolicy(member.final_actor, action_scale),
                    episodes=task.eval_episodes,
                    seed=member.seeds.evaluation,
                    max_episode_steps=task.max_episode_steps,
                )
            finally:
                eval_env.close()
        results.append(
            JobResult(
                member.job,
                member.episodes,
                member.diagnostics,
                member.wall_seconds,
                member.env_steps,
                evals,
            )
        )
    return results


def _train_lockstep(
    members: list[_Member],
    learner: BatchedSACLearner,
    action_scale: ActionScale,
    episodes: int,
    max_episode_steps: int | None,
    on_episode: BatchedEpisodeCallback | None,
    start: float,
) -> None:
    config = learner.config
    act_dim = action_scale.act_dim
    step = 0  # env steps of every unfinished member so far
    while True:
        active = [index for index, member in enumerate(members) if not member.finished]
        if not active:
            return
        # -- act: uniform during the warm-up (from the member's own stream), else
        # one batched actor forward with each member's own noise stream.
        if step < config.warmup_steps:
            units = {k: members[k].seeds.algorithm.uniform(-1.0, 1.0, size=act_dim) for k in active}
        else:
            units = _policy_actions(members, learner, active, act_dim)
        # -- step every active member's env, store its transition
        ended: list[tuple[int, EpisodeRecord]] = []
        for k in active:
            member = members[k]
            action = np.asarray(action_scale.to_env(units[k]), dtype=np.float32)
            check_action(action, member.env.action_space, "SAC", member.env_steps)
            next_obs, reward, terminated, truncated, info = member.env.step(action)
            cost = step_cost(member.env, info)
            member.tally.add(reward, cost, info)
            if (
                max_episode_steps is not None
                and member.tally.length >= max_episode_steps
                and not terminated
            ):
                truncated = True
            member.env_steps += 1
            if terminated or truncated:
                ended.append((k, member.tally.record(len(member.episodes), member.env_steps)))
            # As SAC.observe: the action is stored in the unit box.
            stored = action if action_scale.is_unit else action_scale.to_unit(action)
            member.buffer.add(
                Transition(
                    obs=member.obs,
                    action=stored,
                    reward=float(reward),
                    cost=cost,
                    next_obs=next_obs,
                    terminated=bool(terminated),
                    truncated=bool(truncated),
                )
            )
            member.obs = next_obs
        step += 1
        # -- learn: SAC's schedule, the same step for every active member (lockstep)
        if (
            step >= config.warmup_steps
            and step % config.update_every == 0
            and len(members[active[0]].buffer) >= config.batch_size
        ):
            totals: dict[int, dict[str, float]] = {k: {} for k in active}
            for _ in range(config.gradient_steps):
                diagnostics = learner.gradient_step(_member_batch(members, config))
                values = {
                    key: diagnostics[key].tolist() for key in _DIAGNOSTICS if key in diagnostics
                }
                for k in active:
                    for key, per_member in values.items():
                        totals[k][key] = totals[k].get(key, 0.0) + per_member[k]
            for k in active:
                member = members[k]
                for key, value in totals[k].items():
                    member.sums[key] = member.sums.get(key, 0.0) + value / config.gradient_steps
                    member.counts[key] = member.counts.get(key, 0) + 1
        # -- episodes that ended: record, report, reset or finish
        for k, record in ended:
            member = members[k]
            diagnostics = {key: member.sums[key] / member.counts[key] for key in member.sums}
            member.episodes.append(record)
            member.diagnostics.append(diagnostics)
            elapsed = time.perf_counter() - start
            member.wall_seconds = elapsed
            if on_episode is not None:
                on_episode(member.job, record, diagnostics, member.env_steps / max(elapsed, 1e-9))
            if len(member.episodes) < episodes:
                obs, _ = member.env.reset()
                member.start_episode(obs)
            else:
                # Its policy now is its final one; the ensemble's slot is dead from here.
                member.finished = True
                member.final_actor = learner.actor.member_actor(k)


def _policy_actions(
    members: list[_Member], learner: BatchedSACLearner, active: list[int], act_dim: int
) -> dict[int, np.ndarray]:
    """pi(.|s) for every active member in one batched forward, (act_dim,) each."""
    obs = np.zeros((len(members), 1, learner.obs_dim), dtype=np.float32)  # (K, 1, obs_dim)
    noise = torch.zeros(len(members), 1, act_dim)  # (K, 1, act_dim); finished members: zero
    for k in active:
        obs[k, 0] = np.asarray(members[k].obs, dtype=np.float32).reshape(learner.obs_dim)
        # The draw SAC.act makes: randn((1, act_dim)) from the member's action generator.
        noise[k] = torch.randn((1, act_dim), generator=members[k].streams.act_generator)
    with torch.no_grad():
        action, _ = learner.actor.sample_with_noise(torch.from_numpy(obs), noise)
    return {k: action[k, 0].numpy() for k in active}


def _member_batch(members: list[_Member], config: SACConfig) -> MemberBatch:
    """One mini-batch per member: an unfinished member samples its own buffer with its own
    stream (as SAC does); a finished member's slot gets its last batch again, or, if it
    never learned, one drawn from its buffer without touching its streams (discarded)."""
    batches = []
    for member in members:
        if not member.finished:
            member.last_batch = member.buffer.sample(config.batch_size, member.streams.sample_rng)
        elif member.last_batch is None:
            member.last_batch = member.buffer.sample(config.batch_size, np.random.default_rng(0))
        batches.append(member.last_batch)
    return MemberBatch.stack(batches)
