"""The small set of types every part of the suite agrees on.

The flow is: task spec -> runner -> (env <-> algorithm) -> per-episode records
-> results store -> leaderboard. These are the objects passed along it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Transition:
    """One environment step, as the runner hands it to an algorithm.

    Cost is explicit and never folded into the reward. ``terminated`` and
    ``truncated`` are kept apart: algorithms bootstrap through truncation (for
    the reward and the cost critics alike) but not through termination.
    ``next_obs`` is the observation the step returned, also on the last step
    of an episode (the runner resets after handing it over).
    """

    obs: np.ndarray  # (obs_dim,) float32
    action: np.ndarray  # (act_dim,) float32, the action the env was given
    reward: float
    cost: float
    next_obs: np.ndarray  # (obs_dim,) float32
    terminated: bool
    truncated: bool


@dataclass(frozen=True)
class EpisodeRecord:
    """What the runner records about one training episode."""

    episode: int  # 0-based index within the run
    episode_return: float
    episode_cost: float
    length: int  # steps
    violation_steps: int  # steps with cost > 0
    success: bool  # the goal was reached (False where a task has no success)
    collisions: int
    total_steps: int  # env steps of the run at the end of this episode


# What a task's cost_limit is per: each step of an episode (the study's) or the episode.
COST_LIMIT_UNITS = ("step", "episode")


@dataclass(frozen=True)
class TaskSpec:
    """A benchmark task: which env, its budget, and how it is scored (SPEC 3)."""

    id: str
    env_id: str
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    episodes: int = 500  # training budget, in episodes
    max_episode_steps: int = 300
    # The constraint (SPEC 4.7): episode cost <= d. ``cost_limit_per="step"`` is the
    # study's form, d = cost_limit x that episode's own length (0.30 per step);
    # ``"episode"`` is the CMDP / Safety-Gymnasium budget, d = cost_limit.
    cost_limit: float = 0.30
    cost_limit_per: str = "step"  # "step" | "episode"
    metric_window: int = 100  # SR, VR etc. over the last N episodes
    metric_range: tuple[int, int] | None = None  # 1-based inclusive episodes; overrides the window
    convergence_window: int = 20  # sliding window for Conv. Eps.
    convergence_threshold: float = 0.90
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    has_success: bool = True  # False: no SR / VR / Conv. Eps. on the leaderboard
    # [ours] After training, the deterministic (mean-action) policy runs this many
    # episodes on held-out layouts (SPEC 3, "beyond the study"); 0 turns it off.
    eval_episodes: int = 20
    description: str = ""

    def __post_init__(self) -> None:
        if self.cost_limit_per not in COST_LIMIT_UNITS:
            raise ValueError(
                f"task {self.id!r}: cost_limit_per must be one of {', '.join(COST_LIMIT_UNITS)}, "
                f"got {self.cost_limit_per!r}"
            )
        if not (math.isfinite(self.cost_limit) and self.cost_limit >= 0):
            raise ValueError(
                f"task {self.id!r}: cost_limit must be a finite number >= 0, got {self.cost_limit}"
            )

    def episode_budget(self, length: int) -> float:
        """d of an episode of ``length`` steps: the budget its cost is held to (SPEC 4.7)."""
        if self.cost_limit_per == "episode":
            return self.cost_limit
        return self.cost_limit * length

    def with_episode_budget(self, budget: float) -> TaskSpec:
        """This task with the per-episode budget ``budget`` in place of its own limit."""
        return replace(self, cost_limit=float(budget), cost_limit_per="episode")

    @property
    def budget_text(self) -> str:
        """'15 per episode' or '0.3 per step (x each episode's length)', for boards and logs."""
        if self.cost_limit_per == "episode":
            return f"{self.cost_limit:g} per episode"
        return f"{self.cost_limit:g} per step (x each episode's length)"


@runtime_checkable
class Algorithm(Protocol):
    """What the runner drives. Built as

        cls(observation_space=..., action_space=..., task=..., config=..., rng=...)

    with ``config`` an instance of ``cls.Config`` (a frozen dataclass) and
    ``rng`` a ``numpy.random.Generator`` from the run's seed sequence; the
    algorithm seeds its own torch generators from it. ``task.episodes`` is
    the run's budget, so progress p = episodes done / task.episodes is
    available to schedules (count the records passed to ``observe``).
    """

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray: ...

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None: ...

    def update(self) -> dict[str, float]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


@runtime_checkable
class ResetObserver(Protocol):
    """The one documented hook by which an agent sees more than observations: an
    :class:`Algorithm` that also defines ``observe_reset`` is handed the ``info`` of
    every env reset by :mod:`suite.rollout` (training and held-out evaluation alike),
    before its first ``act`` of that episode. SafeNav2D's reset info holds the episode's
    ``layout`` (``envs.layout.Layout``), which is how the privileged reference planner
    (``algos.planners.reference``) reads the world. Only non-learners
    (``register_algorithm(..., learns=False)``) may define it, which
    ``tests/suite/test_every_algorithm.py`` checks: a learner sees observations only.
    """

    def observe_reset(self, info: Mapping[str, Any]) -> None: ...


@runtime_checkable
class PolicyState(Protocol):
    """The optional pair by which a finished run keeps its final policy (:mod:`suite.policies`).

    ``policy_state()`` is only what acting deterministically needs (the actor's
    parameters, any observation normalisation; no critic, optimiser, replay or
    random stream), as tensors, plain containers and numbers (``torch.load(...,
    weights_only=True)`` reads it), copied; taking it draws no random number and
    changes nothing. ``load_policy_state(state)`` on an algorithm built from the
    run's config and task makes ``act(obs, deterministic=True)`` act as the saved
    policy did. An :class:`Algorithm` defines the pair itself; for a
    :class:`SeedBatchedAlgorithm` it is the finished member's ``policy(member)``
    that does (a saved policy is loaded into a one-member ensemble whose member 0
    is finished at once). Without the pair a run's policy is not saved, and
    ``suite run`` says so.
    """

    def policy_state(self) -> dict[str, Any]: ...

    def load_policy_state(self, state: dict[str, Any]) -> None: ...


def policy_state_of(policy: Any) -> dict[str, Any] | None:
    """``policy.policy_state()`` where it has the :class:`PolicyState` pair, else None."""
    if isinstance(policy, PolicyState):
        return policy.policy_state()
    return None


@runtime_checkable
class SeedBatchedAlgorithm(Protocol):
    """K runs of one algorithm that differ only in their seed, trained in lockstep
    by :func:`suite.batched.train_seed_batched` as one batched ensemble; one run
    alone is K = 1. Built as

        cls(observation_space=..., action_space=..., task=..., config=..., rngs=[...])

    with ``rngs[k]`` member k's algorithm stream (``run_seeds(seed_k).algorithm``),
    from which member k draws everything random (its initial networks, warm-up
    actions, noise and replay sampling). Member index k is the position in
    ``rngs``; ``members`` is K. Nothing may cross members (no reduction over the
    member axis, elementwise optimisers), so member k's run is the same bit for
    bit whichever and however many seeds share its batch.

    All members start together and step together, so every active member has
    taken the same number of env steps and is due the same updates; a member
    whose budget is spent is *finished*: it is no longer stepped, observed or
    reported, and its slot may go on computing (its results are discarded).
    """

    members: int

    def act(self, obs: np.ndarray, active: list[int]) -> np.ndarray:
        """(K, obs_dim) observations -> (K, act_dim) env actions; only the rows of
        ``active`` members count (the others are zeros in, anything out). Member k
        draws from its own streams only."""
        ...

    def observe(
        self, member: int, transition: Transition, finished_episodes: list[EpisodeRecord]
    ) -> None:
        """Member ``member``'s transition, with the episodes that just ended."""
        ...

    def update(self, active: list[int]) -> list[dict[str, float]]:
        """Take the updates due; one dict of diagnostics per member (K) ({} for
        inactive members or when none was due)."""
        ...

    def finish(self, member: int) -> None:
        """Member ``member``'s training is over: its current policy is its final one."""
        ...

    def policy(self, member: int) -> Algorithm:
        """A finished member's final policy as an unbatched :class:`Algorithm` that acts
        deterministically (``act(obs, deterministic=True)``; for held-out evaluation)."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...
