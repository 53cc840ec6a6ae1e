"""The per-member bookkeeping of every lockstep off-policy algorithm, written once.

SAC, DS-AHP-SAC, both SAC-Lagrangians and CVPO train K seeds together (one seed
is K = 1): the learner holds every member's networks on a member axis, and each
member keeps its own :class:`Member`: random streams, replay, counters, an
optional Lagrange multiplier and, once finished, its final actor.
:class:`LockstepMembers` is what they share on top of that: warm-up actions
and action noise, observing a transition, the update schedule, finishing,
the final policy, and the members' part of a checkpoint. An algorithm adds
its learner, its mini-batches and its gradient step.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from algos.common.lagrange import step_on_episodes
from algos.common.networks import ActionScale, gradient_steps_due
from algos.common.sac_family import (
    DeterministicActorPolicy,
    MemberBatch,
    MemberStreams,
    lockstep_steps,
)
from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition

COUNTERS = ("env_steps", "episodes_done", "gradient_updates", "pending_updates")


# Finished episodes a member remembers (cost, length): what CVPO's cost-value limit reads.
RECENT_EPISODES = 20


def member_rngs(algorithm: str, rngs: Sequence[np.random.Generator]) -> list[np.random.Generator]:
    """A seed batch's generators, one per member, as a list; at least one."""
    rngs = list(rngs)
    if not rngs:
        raise SuiteError(f"{algorithm} needs at least one member (one rng per member)")
    return rngs


@dataclass
class Member:
    """What one member holds besides its slice of the networks."""

    rng: np.random.Generator  # its warm-up actions; its streams were drawn from it
    streams: MemberStreams
    replay: Any  # ReplayBuffer or TieredReplay: add, len, state_dict, load_state_dict
    multiplier: Any = None  # a LagrangeMultiplier or PIDLagrangeMultiplier, where it has one
    env_steps: int = 0  # transitions observed
    episodes_done: int = 0  # finished episodes observed
    gradient_updates: int = 0  # gradient steps taken
    pending_updates: int = 0  # gradient steps due at the next update()
    finished: bool = False
    final_actor: nn.Module | None = field(default=None, repr=False)
    average_cost: float | None = None  # the last cost its multiplier stepped on
    recent_episodes: list[tuple[float, int]] = field(default_factory=list)  # (cost, length)

    def remember(self, record: EpisodeRecord) -> None:
        """Keep a finished episode's cost and length (the last RECENT_EPISODES)."""
        self.recent_episodes.append((float(record.episode_cost), int(record.length)))
        del self.recent_episodes[:-RECENT_EPISODES]

    def state(self) -> dict[str, Any]:
        """Replay, counters, multiplier, final actor and streams, for a checkpoint."""
        return {
            "replay": self.replay.state_dict(),
            "counters": {
                **{name: getattr(self, name) for name in COUNTERS},
                "finished": self.finished,
                "average_cost": self.average_cost,
                "recent_episodes": [list(item) for item in self.recent_episodes],
            },
            "multiplier": None if self.multiplier is None else self.multiplier.state_dict(),
            "final_actor": None if self.final_actor is None else self.final_actor.state_dict(),
            **self.streams.state(self.rng),
        }

    def load_state(self, saved: dict[str, Any], final_actor: nn.Module) -> None:
        """Restore :meth:`state`; ``final_actor`` (the member's actor layout) takes the saved
        final weights where the member had finished."""
        self.replay.load_state_dict(saved["replay"])
        counters = saved["counters"]
        for name in COUNTERS:
            setattr(self, name, int(counters[name]))
        self.finished = bool(counters["finished"])
        average_cost = counters["average_cost"]
        self.average_cost = None if average_cost is None else float(average_cost)
        self.recent_episodes = [
            (float(cost), int(length)) for cost, length in counters["recent_episodes"]
        ]
        if self.multiplier is not None:
            self.multiplier.load_state_dict(saved["multiplier"])
        self.final_actor = None
        if saved["final_actor"] is not None:
            final_actor.load_state_dict(saved["final_actor"])
            final_actor.requires_grad_(False)
            self.final_actor = final_actor
        self.streams.load_state(saved, self.rng)


class LockstepMembers:
    """The part of a lockstep off-policy algorithm that is the same for all of them.

    A subclass sets ``config`` (warmup_steps and the update schedule's fields),
    ``action_scale``, ``obs_dim``, ``act_dim``, ``learner`` (with ``actor``:
    a member-axis actor with ``member_actor(k)``), ``member_states`` and, where
    it learns from uniform replays, ``stacked_batch``; it writes
    :meth:`gradient_step` (or :meth:`update`), and :meth:`sample_units` where
    its actor is not a squashed Gaussian.
    """

    config: Any
    task: TaskSpec
    action_scale: ActionScale
    obs_dim: int
    act_dim: int
    learner: Any
    member_states: list[Member]
    stacked_batch: StackedBatch | None = None  # a finished member's slot is zeroed
    policy_class: type = DeterministicActorPolicy  # a finished member's final policy

    @property
    def members(self) -> int:
        return len(self.member_states)

    # -- acting ------------------------------------------------------------------

    def act(self, obs: np.ndarray, active: Sequence[int]) -> np.ndarray:
        """(K, obs_dim) -> (K, act_dim) env actions: uniform during a member's warm-up (from
        its rng), else a sample of pi(.|s) with its own action noise; zeros for the others."""
        units = np.zeros((self.members, self.act_dim), dtype=np.float32)
        learning = []
        for k in active:
            member = self.member_states[k]
            if member.env_steps < self.config.warmup_steps:
                # float64 draws, rounded to float32 as to_env would.
                units[k] = member.rng.uniform(-1.0, 1.0, size=self.act_dim)
            else:
                learning.append(k)
        if learning:
            obs_tensor = torch.as_tensor(
                np.asarray(obs, dtype=np.float32).reshape(self.members, 1, self.obs_dim)
            )
            sampled = self.sample_units(obs_tensor, learning)
            units[learning] = sampled[learning]
        return self.action_scale.to_env(units)

    def action_noise(self, learning: Iterable[int], shape: tuple[int, ...]) -> torch.Tensor:
        """(K, *shape) standard normal noise: member k's rows from its action generator for
        each k in ``learning``, zeros (unused) for the others."""
        noise = torch.zeros(self.members, *shape)
        for k in learning:
            torch.randn(shape, generator=self.member_states[k].streams.act_generator, out=noise[k])
        return noise

    def sample_units(self, obs: torch.Tensor, learning: list[int]) -> np.ndarray:
        """(K, 1, obs_dim) -> (K, act_dim) unit-box actions a = tanh(mean + std * noise)."""
        noise = self.action_noise(learning, (1, self.act_dim))
        with torch.inference_mode():
            mean, log_std = self.learner.actor(obs)  # (K, 1, act_dim) each
            # The sampled action without its log-prob, which acting does not need.
            return torch.tanh(mean + log_std.exp() * noise)[:, 0].numpy()

    # -- observing and the update schedule ---------------------------------------------

    def observe(
        self, member: int, transition: Transition, finished_episodes: list[EpisodeRecord]
    ) -> None:
        """Store the transition (action in the unit box), count, step the member's multiplier
        (where it has one) once on each finished episode against its budget, schedule updates."""
        state = self.member_states[member]
        state.replay.add(self.action_scale.unit_transition(transition))
        state.env_steps += 1
        state.episodes_done += len(finished_episodes)
        for record in finished_episodes:
            state.remember(record)
            if state.multiplier is not None:
                step_multiplier(state, self.task, record, self.config.multiplier_unit)
        state.pending_updates += gradient_steps_due(state.env_steps, self.config)

    def take_due_steps(self, active: Sequence[int]) -> int:
        """The gradient steps due now, the same for every active member; their counts reset."""
        pending = {k: self.member_states[k].pending_updates for k in active}
        for k in active:
            self.member_states[k].pending_updates = 0
        return lockstep_steps(pending)

    def can_learn(self, active: Sequence[int]) -> bool:
        """Whether the active members hold a mini-batch: all or none, in lockstep."""
        holding = [k for k in active if len(self.member_states[k].replay) >= self.config.batch_size]
        if holding and len(holding) != len(active):
            raise SuiteError(
                f"seed-batched members fell out of lockstep: of members {list(active)} only "
                f"{holding} hold a batch; all must learn together"
            )
        return bool(holding)

    # -- learning ----------------------------------------------------------------------

    def update(self, active: Sequence[int]) -> list[dict[str, float]]:
        """The gradient steps due, for every active member at once; per member the mean of
        its steps' diagnostics, or {} where none was taken."""
        active = list(active)
        steps = self.take_due_steps(active)
        if steps == 0 or not self.can_learn(active):
            return [{} for _ in range(self.members)]
        return mean_reports(
            self.members, active, (self.gradient_step(active) for _ in range(steps))
        )

    def gradient_step(self, active: list[int]) -> dict[int, dict[str, float]]:
        """One gradient step of every member; the diagnostics of the active ones."""
        raise NotImplementedError

    # -- the end of a member's training --------------------------------------------------

    def finish(self, member: int) -> None:
        """Member ``member``'s training is over: its actor now is its final policy."""
        state = self.member_states[member]
        if state.finished:
            return
        state.finished = True
        actor = self.learner.actor.member_actor(member)
        actor.requires_grad_(False)
        state.final_actor = actor
        if self.stacked_batch is not None:
            self.stacked_batch.clear(member)

    def policy(self, member: int) -> Any:
        """A finished member's final policy, deterministic, as an unbatched algorithm."""
        actor = self.member_states[member].final_actor
        if actor is None:
            raise SuiteError(f"member {member} has not finished; it has no final policy yet")
        return self.policy_class(actor, self.action_scale)

    # -- checkpoints ---------------------------------------------------------------

    def members_state(self) -> list[dict[str, Any]]:
        return [state.state() for state in self.member_states]

    def load_members_state(self, saved: list[dict[str, Any]]) -> None:
        if len(saved) != self.members:
            raise SuiteError(f"a checkpoint of {len(saved)} members cannot restore {self.members}")
        for k, (state, member_saved) in enumerate(zip(self.member_states, saved)):
            state.load_state(member_saved, self.learner.actor.member_actor(k))
        if self.stacked_batch is not None:  # an unfinished slot is drawn before it is read
            self.stacked_batch.clear()


def step_multiplier(state: Member, task: TaskSpec, record: EpisodeRecord, unit: str) -> None:
    """One step of the member's multiplier on a finished episode's cost against its budget
    (SPEC 4.7, in ``unit``); the cost is kept for its diagnostics."""
    state.average_cost, _ = step_on_episodes(
        state.multiplier, task, [record.episode_cost], [record.length], unit
    )


def multiplier_report(multiplier: Any) -> dict[str, float]:
    """A multiplier's diagnostics: lam and whether it sits at its clip (the board's time at
    the clip is the mean of the latter)."""
    return {"lam": float(multiplier.value), "lam_at_clip": float(multiplier.at_clip)}


# The fields of a stacked mini-batch, as ReplayBuffer names its arrays (float32; bool).
_FLOAT_FIELDS = ("obs", "action", "reward", "cost", "next_obs")
_FLAG_FIELDS = ("terminated", "truncated")


class StackedBatch:
    """One stacked mini-batch of uniform replays, reused every gradient step: member k's
    rows are slot k of each array, and the tensors of :attr:`batch` share their memory.
    A slot that is not drawn keeps what it held (zeros after :meth:`clear`)."""

    def __init__(self, members: int, batch_size: int, obs_dim: int, act_dim: int) -> None:
        self.batch_size = batch_size
        self.arrays = {
            "obs": np.zeros((members, batch_size, obs_dim), dtype=np.float32),
            "action": np.zeros((members, batch_size, act_dim), dtype=np.float32),
            "reward": np.zeros((members, batch_size), dtype=np.float32),
            "cost": np.zeros((members, batch_size), dtype=np.float32),
            "next_obs": np.zeros((members, batch_size, obs_dim), dtype=np.float32),
            "terminated": np.zeros((members, batch_size), dtype=np.float32),
            "truncated": np.zeros((members, batch_size), dtype=np.float32),
        }
        self.batch = MemberBatch(
            **{name: torch.from_numpy(array) for name, array in self.arrays.items()}
        )

    def draw(self, member_states: Sequence[Member], active: Iterable[int]) -> MemberBatch:
        """Member k's mini-batch into slot k for each active k, drawn from its replay with its
        sampling stream."""
        arrays, batch_size = self.arrays, self.batch_size
        for k in active:
            state = member_states[k]
            replay = state.replay
            indices = replay.sample_indices(batch_size, state.streams.sample_rng)
            for name in _FLOAT_FIELDS:  # gathered straight into slot k (indices are in range)
                np.take(getattr(replay, name), indices, axis=0, out=arrays[name][k], mode="clip")
            for name in _FLAG_FIELDS:  # bool flags as the 0/1 float32 masks of Batch
                arrays[name][k] = getattr(replay, name)[indices]
        return self.batch

    def clear(self, member: int | None = None) -> None:
        """Zeros in slot ``member`` (every slot where None)."""
        for array in self.arrays.values():
            if member is None:
                array[...] = 0.0
            else:
                array[member] = 0.0


def mean_reports(
    members: int, active: Sequence[int], steps: Iterable[dict[int, dict[str, float]]]
) -> list[dict[str, float]]:
    """Per member, the mean of its diagnostics over ``steps`` (each: member -> values);
    {} for members not in ``active``."""
    totals: dict[int, dict[str, float]] = {k: {} for k in active}
    count = 0
    for step in steps:
        count += 1
        for k, values in step.items():
            member_totals = totals[k]
            for key, value in values.items():
                member_totals[key] = member_totals.get(key, 0.0) + value
    reports: list[dict[str, float]] = [{} for _ in range(members)]
    for k in active:
        reports[k] = {key: value / count for key, value in totals[k].items()} if count else {}
    return reports
