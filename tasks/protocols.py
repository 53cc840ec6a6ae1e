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
class Budgets:
    """The per-episode budgets d a protocol holds one task's constrained entries to (SPEC 4.7);
    ``headline`` is one of ``limits``, the budget its headline comparison is read at."""

    task: str
    limits: tuple[float, ...]
    headline: float

    def __post_init__(self) -> None:
        if self.headline not in self.limits:
            raise ValueError(f"budgets of {self.task!r}: headline {self.headline} is not a limit")
        if any(not limit >= 0 for limit in self.limits):
            raise ValueError(f"budgets of {self.task!r}: every limit must be >= 0")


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
    # A budget protocol (SPEC 4.7): each task's ``entries`` run at each of its budgets
    # (Job.cost_limit), on ``headline_seeds`` at the headline budget and ``seeds`` at the
    # others; ``fixed_entries`` (methods that consume no budget: SAC, fixed penalties)
    # run once on ``headline_seeds`` at the task's own limit and are scored at each budget.
    budgets: tuple[Budgets, ...] = ()
    fixed_entries: tuple[Entry, ...] = ()
    headline_seeds: tuple[int, ...] = ()
    # Where a published reference exists: how this protocol's settings differ from the
    # common published ones (shown on its board, so nobody compares across settings).
    settings_note: str = ""

    def __post_init__(self) -> None:
        if self.reference not in self.entries:
            raise ValueError(f"protocol {self.id!r}: reference {self.reference} is not an entry")
        budgeted = {budgets.task for budgets in self.budgets}
        if budgeted and budgeted != set(self.tasks):
            raise ValueError(f"protocol {self.id!r}: budgets must name each of its tasks once")
        if (self.fixed_entries or self.headline_seeds) and not self.budgets:
            raise ValueError(f"protocol {self.id!r}: fixed entries and headline seeds need budgets")

    def task_budgets(self, task: str) -> Budgets | None:
        return next((budgets for budgets in self.budgets if budgets.task == task), None)

    def budget_seeds(self, task: str, limit: float | None) -> tuple[int, ...]:
        """The seeds of ``task``'s entries at budget ``limit`` (None: a fixed entry's runs)."""
        budgets = self.task_budgets(task)
        if budgets is None:
            return self.seeds
        if limit is None or limit == budgets.headline:
            return self.headline_seeds or self.seeds
        return self.seeds

    def jobs(self) -> list:
        """Every job of the grid, in table order (task, entry, seed); in a budget protocol,
        per task the headline budget first, then the other budgets, then the fixed entries."""
        from suite.jobs import Job

        jobs = []
        for task in self.tasks:
            budgets = self.task_budgets(task)
            if budgets is None:
                jobs += [
                    Job(task, entry.algorithm, seed, entry.variant, self.episodes)
                    for entry in self.entries
                    for seed in self.seeds
                ]
                continue
            others = [limit for limit in budgets.limits if limit != budgets.headline]
            for limit in (budgets.headline, *others):
                jobs += [
                    Job(task, entry.algorithm, seed, entry.variant, self.episodes,
                        cost_limit=limit)
                    for entry in self.entries
                    for seed in self.budget_seeds(task, limit)
                ]
            jobs += [
                Job(task, entry.algorithm, seed, entry.variant, self.episodes)
                for entry in self.fixed_entries
                for seed in self.budget_seeds(task, None)
            ]
        return jobs


def _entries(*labels: str) -> tuple[Entry, ...]:
    return tuple(Entry(*label.split("/", 1)) for label in labels)


DS_AHP_SAC = Entry("ds-ahp-sac")
# SPEC 5 `main`: the study's method and the six baselines (both SAC-Lagrangian forms).
MAIN_ENTRIES = _entries("ds-ahp-sac", "sac", "sac-lag", "sac-lag-single", "ppo-lag", "cpo", "cvpo")
FIVE_SEEDS = (0, 1, 2, 3, 4)
TEN_SEEDS = tuple(range(10))
# The classical planners (algos.planners, issue 16): what navigation without learning
# achieves on the SafeNav2D worlds, and the reference planner's estimate of the least cost
# the world allows. Yardsticks on the boards, never compared (leaderboard: row.planner).
PLANNER_ENTRIES = _entries("apf", "dwa", "reference-planner")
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

# main has 10 seeds where the study ran 5: with 5, DS-AHP-SAC's lower episode cost than
# SAC's came out at p 0.0005, 0.32 and 0.03 in three runs of the grid (issue 14).
MAIN = ProtocolSpec(
    id="main",
    tasks=("nav2d",),
    entries=MAIN_ENTRIES + PLANNER_ENTRIES,
    seeds=TEN_SEEDS,
    reference=DS_AHP_SAC,
    description="SafeNav2D: DS-AHP-SAC against the six baselines, 10 seeds (the study ran 5), "
    "500 episodes; the classical planners beside them",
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
    entries=_entries("ds-ahp-sac", "sac", "ppo-lag", "sac-lag") + PLANNER_ENTRIES,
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
    settings_note="The study's setting, not the published SafetyPointGoal1-v0 one: 300-step "
    "episodes (published: 1000), a per-step limit of 0.3, i.e. up to 90 hazard steps per "
    "episode (published: 25 per 1000-step episode), and 3.6 x 10^4 env steps per run "
    "(published: about 10^6 off-policy, 10^7 on-policy). For the standard setting see the "
    "point-goal-standard board.",
)
BULLET = ProtocolSpec(
    id="bullet",
    tasks=("bullet-nav",),
    entries=MAIN_ENTRIES + PLANNER_ENTRIES,
    seeds=FIVE_SEEDS,
    reference=DS_AHP_SAC,
    description="the PyBullet world (kinematic vehicle): as main, 5 seeds, 500 episodes",
    claims=SAFER_THAN_BASELINES,
)
BULLET_DYNAMIC = ProtocolSpec(
    id="bullet-dynamic",
    tasks=("bullet-nav-dynamic",),
    entries=MAIN_ENTRIES,
    seeds=THREE_SEEDS,
    reference=DS_AHP_SAC,
    description="the PyBullet world with a physical differential-drive vehicle (wheel motors, "
    "contacts that stop it): as main, 3 seeds, 500 episodes",
    claims=SAFER_THAN_BASELINES,
)
# SafetyPointGoal1 at its standard setting: 1000-step episodes, episode cost <= 25;
# 300 episodes = 3 x 10^5 env steps per run (issue 15).
POINT_GOAL_STANDARD = ProtocolSpec(
    id="point-goal-standard",
    tasks=("point-goal1-full",),
    # CVPO too: it trains at about 110 env steps/s (suite bench, nav2d), so a batch of its
    # 3 seeds of 3 x 10^5 steps is an estimated 2 h here, within one session's grid.
    entries=_entries("ds-ahp-sac", "sac", "sac-lag", "ppo-lag", "ppo-lag/pid", "cpo", "cvpo"),
    seeds=THREE_SEEDS,
    reference=DS_AHP_SAC,
    episodes=300,
    description="SafetyPointGoal1 (MuJoCo) at the standard setting: 1000-step episodes, "
    "budget 25 per episode, 300 episodes (3 x 10^5 env steps) per run, 3 seeds, metrics "
    "over the last 100 episodes",
    claims=SAFER_WITHOUT_SUCCESS,
    settings_note="Against the published SafetyPointGoal1-v0 results (Safety-Gymnasium's and "
    "OmniSafe's benchmarks): the same episode length (1000 steps) and cost limit (25 per "
    "episode), but 3 x 10^5 env steps per run where those train off-policy methods for about "
    "10^6 and on-policy ones for about 10^7, with their own network sizes and "
    "normalisations. The numbers here are therefore early-training figures, not comparable "
    "with the published curves' end points.",
)
# The classical planners alone (issue 16): what a method that learns nothing reaches on
# the reference task, with the grid-search reference planner as the yardstick. Their
# rows are also on main, hard, bullet and budget, beside the learners.
PLANNERS = ProtocolSpec(
    id="planners",
    tasks=("nav2d",),
    entries=PLANNER_ENTRIES,
    seeds=FIVE_SEEDS,
    reference=Entry("reference-planner"),
    description="SafeNav2D: the potential field, the dynamic window and the reference planner "
    "(a grid search under the task's own cost), 5 seeds of 500 episodes, nothing learned",
)

# SPEC 4.7 `budget`: three per-episode budgets per task that bind for SAC, about 0.2x,
# 0.4x and 0.8x of its measured final-window episode cost (nav2d 41.0, 5 seeds of the
# main board; nav2d-hard 23.5, 3 seeds of the hard board; code 0c5885a), rounded.
BUDGET_ENTRIES = _entries(
    "ds-ahp-sac/budget",
    # Its PID form too, as every Lagrangian method has: at d = 16 (seeds 0-4) the plain
    # multiplier, stepped on early episodes' cost of about 60, peaked at 8.7 on average
    # and ended at 6.9, ten times the curriculum's 0.7, and SR fell to 0.39.
    "ds-ahp-sac/budget-pid",
    "sac-lag",
    "sac-lag/pid",
    "sac-lag-single",
    "sac-lag-single/study-multiplier",
    "ppo-lag",
    "ppo-lag/pid",
    "cpo",
    "cvpo",
)
BUDGET = ProtocolSpec(
    id="budget",
    tasks=("nav2d", "nav2d-hard"),
    entries=BUDGET_ENTRIES,
    seeds=FIVE_SEEDS,
    reference=Entry("ds-ahp-sac", "budget"),
    budgets=(
        Budgets("nav2d", (8.0, 16.0, 32.0), headline=16.0),
        Budgets("nav2d-hard", (5.0, 10.0, 20.0), headline=10.0),
    ),
    # The unconstrained reference and the study's fixed-penalty method at each lambda_max
    # (the `lambda` protocol's settings): their runs consume no budget.
    fixed_entries=_entries(
        "sac", "ds-ahp-sac/lam-max-0.3", "ds-ahp-sac/lam-max-0.5", "ds-ahp-sac",
        "ds-ahp-sac/lam-max-0.9",
    ) + PLANNER_ENTRIES,
    headline_seeds=TEN_SEEDS,
    description="SafeNav2D and -Hard at three per-episode budgets that bind for SAC (about "
    "0.2x, 0.4x, 0.8x its episode cost): every constrained method, 5 seeds (10 at the middle "
    "budget); SAC and DS-AHP-SAC's lambda_max runs as the unconstrained and fixed-penalty "
    "references",
)

PROTOCOLS = (MAIN, ABLATION, LAMBDA, MATRIX, HARD, POINT_GOAL, BULLET, BULLET_DYNAMIC,
             POINT_GOAL_STANDARD, PLANNERS, BUDGET)
