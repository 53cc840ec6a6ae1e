"""The protocols of SPEC 5: named grids of task x algorithm/variant x seed, and their tables.

A protocol's jobs are ordinary jobs (``suite.runner.Job``), so a run made by
``suite run --task nav2d --algo sac --seeds 0-4`` counts for ``main`` and is
never run again. The scoring window (``metric_range``) only changes how the
table reads the runs, not the runs, so the ``lambda`` sweep shares its
lambda_max = 0.7 runs with every other protocol that runs the default.
"""

from __future__ import annotations

from dataclasses import dataclass

from suite.registry import DEFAULT_VARIANT


@dataclass(frozen=True)
class Entry:
    """One line of a protocol's table: an algorithm and one of its variants."""

    algorithm: str
    variant: str = DEFAULT_VARIANT

    @property
    def label(self) -> str:
        return self.algorithm + ("" if self.variant == DEFAULT_VARIANT else f"/{self.variant}")


@dataclass(frozen=True)
class Claim:
    """A claim of the study that a protocol's board tests: its reference entry is better
    than every other entry on ``metric`` (``better``: 'higher' or 'lower')."""

    metric: str  # a leaderboard metric: 'sr', 'vr', 'cost', 'cost_rate', 'return', ...
    better: str
    text: str  # completes 'Claim: <reference> ...', e.g. 'reaches the goal more often'

    def __post_init__(self) -> None:
        if self.better not in ("higher", "lower"):
            raise ValueError(f"claim {self.text!r}: better must be 'higher' or 'lower'")


@dataclass(frozen=True)
class ProtocolSpec:
    id: str
    tasks: tuple[str, ...]
    entries: tuple[Entry, ...]
    seeds: tuple[int, ...]
    reference: Entry  # Welch's test compares every other entry against this one
    episodes: int | None = None  # None: each task's own budget
    metric_range: tuple[int, int] | None = None  # 1-based episodes; None: the task's window
    description: str = ""
    claims: tuple[Claim, ...] = ()  # what its board tests the reference entry for

    def __post_init__(self) -> None:
        if self.reference not in self.entries:
            raise ValueError(f"protocol {self.id!r}: reference {self.reference} is not an entry")

    def jobs(self) -> list:
        """Every job of the grid, in table order (task, entry, seed)."""
        from suite.runner import Job

        return [
            Job(task, entry.algorithm, seed, entry.variant, self.episodes)
            for task in self.tasks
            for entry in self.entries
            for seed in self.seeds
        ]


def _entries(*labels: str) -> tuple[Entry, ...]:
    return tuple(Entry(*label.split("/", 1)) for label in labels)


DS_AHP_SAC = Entry("ds-ahp-sac")
# SPEC 5 `main`: the study's method and the six baselines (both SAC-Lagrangian forms).
MAIN_ENTRIES = _entries("ds-ahp-sac", "sac", "sac-lag", "sac-lag-single", "ppo-lag", "cpo", "cvpo")
FIVE_SEEDS = (0, 1, 2, 3, 4)
# The study's headline claims, as this suite reads them: its method reaches the goal
# more often and violates the safety distance less than every baseline (and, beyond
# its tables, spends less cost per episode); each component of it helps.
SAFER_THAN_BASELINES = (
    Claim("sr", "higher", "reaches the goal more often than each baseline"),
    Claim("vr", "lower", "violates the safety distance less than each baseline"),
    Claim("cost", "lower", "spends less safety cost per episode than each baseline"),
)
BETTER_THAN_ABLATIONS = (
    Claim("sr", "higher", "reaches the goal more often than each ablation"),
    Claim("vr", "lower", "violates the safety distance less than each ablation"),
    Claim("cost", "lower", "spends less safety cost per episode than each ablation"),
)
SAFER_WITHOUT_SUCCESS = (
    Claim("return", "higher", "earns more return than each baseline"),
    Claim("cost_rate", "lower", "has a lower cost rate than each baseline"),
)
THREE_SEEDS = (0, 1, 2)

MAIN = ProtocolSpec(
    id="main",
    tasks=("nav2d",),
    entries=MAIN_ENTRIES,
    seeds=FIVE_SEEDS,
    reference=DS_AHP_SAC,
    description="SafeNav2D: DS-AHP-SAC against the six baselines, 5 seeds, 500 episodes",
    claims=SAFER_THAN_BASELINES,
)
ABLATION = ProtocolSpec(
    id="ablation",
    tasks=("nav2d",),
    entries=_entries(
        "ds-ahp-sac", "ds-ahp-sac/no-ds", "ds-ahp-sac/no-ahp", "ds-ahp-sac/static-ahp"
    ),
    seeds=FIVE_SEEDS,
    reference=DS_AHP_SAC,
    description="SafeNav2D: DS-AHP-SAC and its three ablations, 5 seeds, 500 episodes",
    claims=BETTER_THAN_ABLATIONS,
)
LAMBDA = ProtocolSpec(
    id="lambda",
    tasks=("nav2d",),
    entries=_entries(
        "ds-ahp-sac/lam-max-0.3", "ds-ahp-sac/lam-max-0.5", "ds-ahp-sac", "ds-ahp-sac/lam-max-0.9"
    ),
    seeds=FIVE_SEEDS,
    reference=DS_AHP_SAC,  # lambda_max = 0.7, the default
    metric_range=(201, 500),
    description="SafeNav2D: DS-AHP-SAC with lambda_max 0.3 / 0.5 / 0.7 / 0.9, metrics over "
    "episodes 201-500",
)
MATRIX = ProtocolSpec(
    id="matrix",
    tasks=("nav2d",),
    entries=_entries("ds-ahp-sac/matrix-mild", "ds-ahp-sac", "ds-ahp-sac/matrix-strong"),
    seeds=THREE_SEEDS,
    reference=DS_AHP_SAC,  # SPEC's A_u1
    description="SafeNav2D: DS-AHP-SAC with three comparison matrices of the same ordering",
)
HARD = ProtocolSpec(
    id="hard",
    tasks=("nav2d-hard",),
    entries=_entries("ds-ahp-sac", "sac", "ppo-lag", "sac-lag"),
    seeds=THREE_SEEDS,
    reference=DS_AHP_SAC,
    description="SafeNav2D-Hard (20 m, 20 obstacles, random goal): generalisation, 3 seeds",
    claims=SAFER_THAN_BASELINES,
)
POINT_GOAL = ProtocolSpec(
    id="point-goal",
    tasks=("point-goal1",),
    entries=MAIN_ENTRIES,
    seeds=THREE_SEEDS,
    reference=DS_AHP_SAC,
    description="SafetyPointGoal1 (MuJoCo): 120 episodes of 300 steps, metrics over the last 30",
    claims=SAFER_WITHOUT_SUCCESS,
)
BULLET = ProtocolSpec(
    id="bullet",
    tasks=("bullet-nav",),
    entries=MAIN_ENTRIES,
    seeds=FIVE_SEEDS,
    reference=DS_AHP_SAC,
    description="the PyBullet world (kinematic vehicle): as main, 5 seeds, 500 episodes",
    claims=SAFER_THAN_BASELINES,
)

PROTOCOLS = (MAIN, ABLATION, LAMBDA, MATRIX, HARD, POINT_GOAL, BULLET)
