"""The lockstep loop: every run of an off-policy algorithm, one seed or a seed batch.

:func:`train_seed_batched` runs K jobs that differ only in their seed as K
*members* of the algorithm's class (a :class:`suite.types.SeedBatchedAlgorithm`,
registered with ``batched=True``; e.g. :class:`algos.sac.SAC`): network
weights with a leading member axis, one environment per member
(``runner.make_env``, so any task's env), one replay per member, and per
member its own random streams and optimiser state. One job alone is K = 1
(:func:`suite.runner.execute` calls this). It returns one :class:`JobResult`
per job.

**Member k is the run with its seed, whatever shares its batch.** Everything
random is drawn from ``run_seeds(job.seed)``:

- the env is seeded once, at its first reset, with ``seeds.env``; later
  resets are unseeded; ``task.max_episode_steps`` truncates as in
  :func:`suite.rollout.train`;
- the algorithm stream ``seeds.algorithm`` is member k's ``rngs[k]``;
- after the run, the deterministic policy is evaluated on a fresh env seeded
  with ``seeds.evaluation`` for ``task.eval_episodes`` episodes, through
  :func:`suite.rollout.evaluate`.

Members never mix, so member k's records are bit-identical in a batch of one
or of any K, beside any other seeds (tested for every batched algorithm).

**Lockstep.** Every loop iteration steps each unfinished member's env once,
then calls the batched ``update``. Since all members start together and
each steps once per iteration, an unfinished member's env-step count is the
iteration count, so a schedule in env steps (SAC's: uniform actions for
``warmup_steps`` steps, then ``gradient_steps`` gradient steps every
``update_every`` env steps once the buffer holds a batch) is the same for
all of them: each member learns exactly when it would alone.

**Finished members.** A member that has completed its episode budget stops
stepping and learning. The ensemble keeps computing it (for SAC its slot is fed
its last mini-batch again), and everything that computation produces is
discarded: its policy was copied out when it finished (``finish``; that copy
is what is evaluated), and its records,
diagnostics and streams are no longer touched. This is exact for the others
(nothing mixes members; Adam is elementwise) and simple; its cost is the
wasted share of each step after the first member finishes (budgets are in
episodes, and episodes end early at the goal, so members finish at
different steps). Shrinking the ensemble instead would need slicing every
stacked tensor and Adam state.

**Per-episode diagnostics** are those of :func:`suite.rollout.train`: per
member, the mean over the updates in that episode of what ``update`` returned.

**Checkpoints.** With ``options.checkpoint_dir`` a batch saves itself about
every ``options.checkpoint_every`` episodes per member (when the members
have finished K times that many episodes since the last save), between two
lockstep steps. Members are mid-episode then, so the checkpoint holds each
member's env itself (pickled), its episode in progress, its records so far,
and the algorithm's ``state_dict``. An env that cannot be pickled
(:func:`env_snapshots_supported`) is saved by its generator's state instead,
which holds all of it only between episodes: a batch of one of it saves just
after a reset (the planner runs such tasks one seed per batch while
checkpoints are on). A resumed batch continues to the result the
uninterrupted batch reaches.
"""

from __future__ import annotations

import dataclasses
import functools
import pickle
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from suite.checkpoints import CheckpointDir
from suite.errors import SuiteError
from suite.jobs import Job
from suite.memory import keep_freed_memory
from suite.registry import ALGORITHMS, TASKS
from suite.resolved import (
    JobResult,
    ResolvedJob,
    RunOptions,
    make_env,
    require_pinned_numerics,
    resolve,
    state_checksum,
)
from suite.rollout import (
    EpisodeTally,
    TrainResult,
    check_action,
    env_rng_state,
    evaluate,
    set_env_rng_state,
    step_cost,
)
from suite.seeding import RunSeeds, run_seeds
from suite.types import (
    EpisodeRecord,
    SeedBatchedAlgorithm,
    TaskSpec,
    Transition,
    policy_state_of,
)

# Called after every episode of every member with (that member's job, record,
# diagnostics of the episode, env steps per second of that member so far).
BatchedEpisodeCallback = Callable[[Job, EpisodeRecord, dict[str, float], float], None]


def seed_batched_class(algorithm_id: str) -> type | None:
    """The algorithm's class where it has a member axis, or None (an unbatched algorithm)."""
    entry = ALGORITHMS.get(algorithm_id)
    return entry.load() if entry.batched else None


def seed_batched_algorithms() -> list[str]:
    """The ids of the algorithms that can be seed-batched."""
    return [
        entry_id
        for entry_id in ALGORITHMS.ids()
        if ALGORITHMS.get(entry_id).batched
    ]


@functools.cache
def env_snapshots_supported(task_id: str) -> bool:
    """Whether the task's env pickles mid-episode, so a batch of it can checkpoint
    (every built-in env does: the PyBullet and MuJoCo ones as their episode's replay,
    ``envs.episode_replay``; a plugin's env may not)."""
    env = make_env(TASKS.get(task_id))
    try:
        env.reset(seed=0)
        pickle.loads(pickle.dumps(env))
        return True
    except Exception:  # noqa: BLE001  (any failure means: no snapshots)
        return False
    finally:
        env.close()


def _as_bytes_tensor(value: Any) -> torch.Tensor:
    """A picklable value as a uint8 tensor (checkpoints hold tensors and plain values)."""
    return torch.frombuffer(bytearray(pickle.dumps(value)), dtype=torch.uint8)


def batch_label(jobs: Sequence[Job]) -> str:
    seeds = ",".join(str(job.seed) for job in jobs)
    return f"{jobs[0].label.rsplit(' seed ', 1)[0]} seeds {seeds}"


def check_seed_batch(jobs: Sequence[Job]) -> list[ResolvedJob]:
    """Resolve ``jobs`` and refuse any that cannot train as one seed batch.

    They must be at least one, of an algorithm with a seed-batched class, and
    equal except for their (distinct) seeds: same task, algorithm, variant,
    episode budget and overrides.
    """
    jobs = list(jobs)
    if not jobs:
        raise SuiteError("a seed batch needs at least one job")
    first = jobs[0]
    if seed_batched_class(first.algorithm) is None:
        raise SuiteError(
            f"{first.algorithm} cannot be seed-batched; batched algorithms: "
            f"{', '.join(seed_batched_algorithms())}"
        )
    for job in jobs[1:]:
        for job_field in dataclasses.fields(job):  # every field but the seed, whatever Job gains
            name = job_field.name
            if name != "seed" and getattr(job, name) != getattr(first, name):
                raise SuiteError(
                    f"a seed batch's jobs may differ only in their seed, but {job.label} has "
                    f"{name} {getattr(job, name)!r} and {first.label} {getattr(first, name)!r}"
                )
    seeds = [job.seed for job in jobs]
    if len(set(seeds)) != len(seeds):
        raise SuiteError(f"a seed batch needs distinct seeds, got {seeds}")
    return [resolve(job) for job in jobs]


@dataclass
class _Member:
    """One seed's part of a batched run: its env and records (the algorithm holds the rest)."""

    job: Job | None  # None: trained by train_lockstep, outside any job
    seeds: RunSeeds | None
    env: gym.Env
    obs: np.ndarray
    episodes: list[EpisodeRecord] = field(default_factory=list)
    diagnostics: list[dict[str, float]] = field(default_factory=list)
    env_steps: int = 0
    finished: bool = False
    wall_seconds: float = 0.0
    tally: EpisodeTally = field(default_factory=EpisodeTally)  # the episode in progress
    sums: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    # Checkpoints by episode (an env that cannot be pickled): the env generator's
    # state before the last reset; None where the env itself is saved.
    env_rng: dict[str, Any] | None = None

    def start_episode(self, obs: np.ndarray) -> None:
        self.obs = obs
        self.tally = EpisodeTally()
        self.sums, self.counts = {}, {}

    def snapshot(self) -> dict[str, Any]:
        """Everything of this member a checkpoint holds (tensors and plain values only).

        The env itself, pickled; or, for an env that cannot be pickled (a batch of
        one, saved just after a reset), its generator's state before that reset."""
        if self.env_rng is not None:
            env = {"env_rng": _as_bytes_tensor(self.env_rng)}
        else:
            env = {"env": _as_bytes_tensor(self.env)}
        return {
            "episodes": [dataclasses.astuple(record) for record in self.episodes],
            "diagnostics": self.diagnostics,
            "env_steps": self.env_steps,
            "finished": self.finished,
            "wall_seconds": self.wall_seconds,
            "tally": dataclasses.asdict(self.tally),
            "sums": dict(self.sums),
            "counts": dict(self.counts),
            "obs": torch.as_tensor(np.asarray(self.obs)).clone(),
            **env,
        }

    def restore(self, saved: dict[str, Any]) -> None:
        if "env_rng" in saved:
            # The env as it was: built by its seeded first reset, its generator put back
            # to where it stood before the episode in progress began, then that reset.
            self.env_rng = pickle.loads(saved["env_rng"].numpy().tobytes())
            set_env_rng_state(self.env, self.env_rng)
            self.env.reset()
        else:
            self.env.close()
            self.env = pickle.loads(saved["env"].numpy().tobytes())
        self.episodes = [EpisodeRecord(*values) for values in saved["episodes"]]
        self.diagnostics = list(saved["diagnostics"])
        self.env_steps = int(saved["env_steps"])
        self.finished = bool(saved["finished"])
        self.wall_seconds = float(saved["wall_seconds"])
        self.tally = EpisodeTally(**saved["tally"])
        self.sums, self.counts = dict(saved["sums"]), dict(saved["counts"])
        self.obs = saved["obs"].numpy().copy()


def train_seed_batched(
    jobs: Sequence[Job],
    on_episode: BatchedEpisodeCallback | None = None,
    options: RunOptions | None = None,
) -> list[JobResult]:
    """Train ``jobs`` (one algorithm, differing only in seed) as one batched ensemble.

    Returns one :class:`JobResult` per job, in order: its training records and
    per-episode diagnostics, its env steps, its held-out evaluation, and as
    ``wall_seconds`` the batched run's wall time until that member finished
    training (the members share the process, so these overlap).
    """
    options = options or RunOptions()
    require_pinned_numerics()
    resolved = check_seed_batch(jobs)
    batched_class = seed_batched_class(resolved[0].job.algorithm)
    # As execute(): one thread, so CPU runs with the same seeds are bit-identical.
    torch.set_num_threads(1)
    keep_freed_memory()  # batched steps reuse freed blocks
    task, config = resolved[0].task, resolved[0].config
    keys = [item.key for item in resolved]
    checkpoints = (
        CheckpointDir(options.checkpoint_dir)
        if options.checkpoint_dir and options.checkpoint_every > 0
        else None
    )
    # An env that cannot be pickled is saved by its generator's state, which is all
    # there is to save only between two episodes: a batch of one checkpoints then.
    by_episode = checkpoints is not None and not env_snapshots_supported(resolved[0].job.task)
    if by_episode and len(resolved) > 1:
        raise SuiteError(
            f"{task.id}'s env cannot be pickled, so a seed batch of it cannot checkpoint; "
            "run its seeds one per batch (--seed-batch 1) or without checkpoints "
            "(--checkpoint-every 0)"
        )
    resume = checkpoints.load_batch(keys, options.code_version) if checkpoints else None
    start = time.perf_counter()
    seeds = [run_seeds(item.job.seed) for item in resolved]
    members: list[_Member] = []
    try:
        for item, member_seeds in zip(resolved, seeds):
            env = make_env(task)
            members.append(_Member(item.job, member_seeds, env, np.zeros(0)))
            obs, _ = env.reset(seed=member_seeds.env)  # seeded once, as train() does
            members[-1].obs = obs
            if by_episode:
                members[-1].env_rng = {}  # set at every later reset
        algorithm: SeedBatchedAlgorithm = batched_class(
            observation_space=members[0].env.observation_space,
            action_space=members[0].env.action_space,
            task=task,
            config=config,
            rngs=[member_seeds.algorithm for member_seeds in seeds],
        )
        prior_seconds = 0.0
        if resume is not None:
            algorithm.load_state_dict(resume["algorithm"])
            for member, saved in zip(members, resume["members"]):
                member.restore(saved)
            prior_seconds = float(resume["elapsed"])

        def save() -> None:
            assert checkpoints is not None
            checkpoints.save_batch(
                keys,
                options.code_version,
                {
                    "algorithm": algorithm.state_dict(),
                    "members": [member.snapshot() for member in members],
                    "elapsed": prior_seconds + time.perf_counter() - start,
                },
                [len(member.episodes) for member in members],
            )

        _train_lockstep(
            members,
            algorithm,
            task,
            on_episode,
            start - prior_seconds,
            checkpoint_every=options.checkpoint_every if checkpoints else 0,
            on_checkpoint=save,
        )
    finally:
        for member in members:
            member.env.close()

    results = []
    execution = "single" if len(members) == 1 else f"seed-batch of {len(members)}"
    for k, member in enumerate(members):
        evals: list[EpisodeRecord] = []
        if task.eval_episodes > 0:
            # As execute(): a fresh env on the run's held-out evaluation layouts.
            eval_env = make_env(task)
            try:
                evals = evaluate(
                    eval_env,
                    algorithm.policy(k),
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
                execution,
                state_checksum(algorithm.policy(k).state_dict()),
                # The member's final policy, the one just evaluated (suite.policies).
                policy_state_of(algorithm.policy(k)) if options.save_policy else None,
            )
        )
    return results


def train_lockstep(
    envs: Sequence[gym.Env],
    algorithm: SeedBatchedAlgorithm,
    *,
    episodes: int,
    seeds: Sequence[int],
    max_episode_steps: int | None = None,
) -> list[TrainResult]:
    """The lockstep loop without jobs, store or checkpoints: member k of ``algorithm``
    trains on ``envs[k]`` (seeded with ``seeds[k]`` at its first reset) for
    ``episodes`` episodes; one :class:`~suite.rollout.TrainResult` per member.
    For envs that are not registered tasks (the tests' probe envs) and scripts."""
    if len(envs) != algorithm.members or len(seeds) != algorithm.members:
        raise SuiteError(
            f"{algorithm.members} member(s) need as many envs and seeds, "
            f"got {len(envs)} and {len(seeds)}"
        )
    members = []
    for env, seed in zip(envs, seeds):
        obs, _ = env.reset(seed=seed)
        members.append(_Member(None, None, env, obs))
    # Only the budget and the truncation of a task are read by the loop.
    task = TaskSpec(
        id="lockstep", env_id="", episodes=episodes, max_episode_steps=max_episode_steps
    )
    _train_lockstep(
        members, algorithm, task, None, time.perf_counter(),
        checkpoint_every=0, on_checkpoint=lambda: None,
    )
    return [
        TrainResult(member.episodes, member.diagnostics, member.env_steps, member.wall_seconds)
        for member in members
    ]


def _train_lockstep(
    members: list[_Member],
    algorithm: SeedBatchedAlgorithm,
    task: TaskSpec,
    on_episode: BatchedEpisodeCallback | None,
    start: float,
    *,
    checkpoint_every: int,
    on_checkpoint: Callable[[], None],
) -> None:
    episodes, max_episode_steps = task.episodes, task.max_episode_steps
    who = type(algorithm).__name__
    obs_dim = int(np.prod(members[0].env.observation_space.shape))
    action_space = members[0].env.action_space
    obs = np.zeros((len(members), obs_dim), dtype=np.float32)  # finished members' rows: zero
    since_checkpoint = 0  # episodes finished (over all members) since the last save
    while True:
        active = [index for index, member in enumerate(members) if not member.finished]
        if not active:
            return
        for k in active:
            obs[k] = np.asarray(members[k].obs, dtype=np.float32).reshape(obs_dim)
        actions = algorithm.act(obs, active)
        # -- step every active member's env and hand it its transition
        ended: list[tuple[int, EpisodeRecord]] = []
        for k in active:
            member = members[k]
            action = np.asarray(actions[k], dtype=np.float32)
            check_action(action, action_space, who, member.env_steps)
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
            finished: list[EpisodeRecord] = []
            if terminated or truncated:
                finished.append(member.tally.record(len(member.episodes), member.env_steps))
                ended.append((k, finished[0]))
            algorithm.observe(
                k,
                Transition(
                    obs=member.obs,
                    action=action,
                    reward=float(reward),
                    cost=cost,
                    next_obs=next_obs,
                    terminated=bool(terminated),
                    truncated=bool(truncated),
                ),
                finished,
            )
            member.obs = next_obs
        # -- learn: the updates due, for every active member at once
        for k, report in enumerate(algorithm.update(active)):
            member = members[k]
            for key, value in report.items():
                member.sums[key] = member.sums.get(key, 0.0) + float(value)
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
                if member.env_rng is not None:
                    member.env_rng = env_rng_state(member.env)
                next_obs, _ = member.env.reset()
                member.start_episode(next_obs)
            else:
                member.finished = True
                algorithm.finish(k)  # its policy now is its final one
                obs[k] = 0.0
        since_checkpoint += len(ended)
        if (
            checkpoint_every
            and since_checkpoint >= checkpoint_every * len(members)
            and not all(member.finished for member in members)
        ):
            since_checkpoint = 0
            on_checkpoint()
