"""The cross-engine view: the same methods on the NumPy, PyBullet and MuJoCo worlds, side by side.

One column per task of :data:`CROSS_ENGINE_TASKS` that has runs, one row per
method (``entry_label``: 'sac', 'ds-ahp-sac/no-ahp'): every finished learner
run of the stores held to its task's own budget (rows of other per-episode
budgets and the planners' rows are left out). Written into ``out_dir``:

- ``cross_engine.md`` and ``index.html`` (the same tables, the page
  self-contained, :func:`leaderboard.html.html_page`): one table per metric,
  each cell the IQM over seeds with its 95% stratified-bootstrap CI and the
  number of seeds; per method Welch's t-test of nav2d against bullet-nav (the
  kinematic PyBullet world shares nav2d's layouts and dynamics, so a method
  should score the same on both) and of bullet-nav against bullet-nav-dynamic
  (what the physical vehicle changes); and Kendall's tau between each pair of tasks
  of the methods' mean SR and episode cost;
- ``cross_engine.csv``: one line per method x task x metric;
- ``cross_engine.png``: SR and episode cost per task, IQM and CI per method.

The page is a board of the layout (``leaderboard.boards``, kind ``cross-engine``,
in ROOT/cross-engine): it links to the other boards and they to it.
"""

from __future__ import annotations

import csv
import io
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from leaderboard.aggregate import (
    LeaderboardRow,
    MetricStatistics,
    Summary,
    budget_of,
    collect,
    entry_label,
    same_budget,
)
from leaderboard.boards import CROSS_ENGINE, Board, layout_boards, navigation, refresh_navigation
from leaderboard.build import LeaderboardFiles, make_out_dir
from leaderboard.html import html_page
from leaderboard.plots import pyplot
from leaderboard.render import SPURIOUS_FOOTNOTE, SPURIOUS_MARK, TaskSection
from leaderboard.stats import iqm, stratified_bootstrap_ci, welch_t_test
from leaderboard.table import (
    METRIC_DIGITS,
    METRIC_TITLES,
    NO_RUNS,
    Table,
    format_interval,
    format_p_value,
    markdown_table,
)
from suite.errors import SuiteError
from suite.store import ResultsStore
from suite.types import TaskSpec
from tasks.protocols import MAIN_ENTRIES

# The tasks of the view, in column order, with their engine and the protocol that runs them.
CROSS_ENGINE_TASKS = (
    "nav2d", "bullet-nav", "bullet-nav-dynamic", "nav2d-hard", "point-goal1", "point-goal1-full",
)
ENGINES = {
    "nav2d": "NumPy", "nav2d-hard": "NumPy", "bullet-nav": "PyBullet",
    "bullet-nav-dynamic": "PyBullet", "point-goal1": "MuJoCo", "point-goal1-full": "MuJoCo",
}
TASK_PROTOCOLS = {
    "nav2d": "main", "bullet-nav": "bullet", "bullet-nav-dynamic": "bullet-dynamic",
    "nav2d-hard": "hard", "point-goal1": "point-goal", "point-goal1-full": "point-goal-standard",
}
# One table per metric, in this order; SR and VR only on the tasks with a success condition.
CROSS_METRICS = ("sr", "cost", "return", "vr", "cost_rate")
SUCCESS_ONLY = ("sr", "vr")
PAIRED_METRICS = ("sr", "cost")
ALPHA = 0.05
RANK_METRICS = ("sr", "cost")
MIN_RANK_METHODS = 3  # Kendall's tau only over at least this many common methods
FIGURE = "cross_engine.png"
FIGURE_METRICS = ("sr", "cost")
CSV_COLUMNS = ("method", "task", "metric", "iqm", "ci_low", "ci_high", "mean", "std", "seeds")
SECTION_METRICS, SECTION_ENGINES, SECTION_RANKS = "metrics", "engines", "ranks"


@dataclass(frozen=True)
class TaskPair:
    """Two tasks whose per-method difference the page tests (Welch), and why it matters."""

    first: str
    second: str
    section: str  # the page section's id
    why: str


# Welch's test per method: the NumPy world against its kinematic PyBullet twin (which should
# change nothing), and that twin against the physical vehicle (what the physics changes).
TASK_PAIRS = (
    TaskPair("nav2d", "bullet-nav", SECTION_ENGINES,
             "bullet-nav is nav2d in PyBullet with the kinematic vehicle: the same layouts and "
             "dynamics, so a method should score the same on both."),
    TaskPair("bullet-nav", "bullet-nav-dynamic", "physics",
             "bullet-nav-dynamic is bullet-nav's world with a physical vehicle (wheel motors, "
             "contacts that stop it): the difference is what the physics does to a method."),
)


@dataclass(frozen=True)
class Cell:
    """One method's one metric on one task: its seeds' values, their IQM and 95% CI."""

    method: str
    task: str
    metric: str
    values: np.ndarray  # one finite value per seed
    iqm: float
    ci_low: float
    ci_high: float
    spurious: bool = False  # a VR beside a mean SR below 0.05 (SPEC 3)

    @property
    def seeds(self) -> int:
        return int(self.values.size)

    @property
    def mean(self) -> float:
        return float(self.values.mean()) if self.values.size else math.nan

    @property
    def std(self) -> float:
        return float(self.values.std(ddof=1)) if self.values.size > 1 else math.nan

    def text(self) -> str:
        """'0.98 [0.96, 1.00] (5 seeds)'; a spuriously safe VR '0.010 [0.000, 0.020] † (5 seeds)'."""
        summary = Summary(self.mean, self.std, self.seeds, self.seeds)
        statistics = MetricStatistics(summary, self.iqm, self.ci_low, self.ci_high, math.nan)
        mark = f" {SPURIOUS_MARK}" if self.spurious else ""  # as the board's headline table
        seeds = f"{self.seeds} seed" + ("" if self.seeds == 1 else "s")
        return f"{format_interval(self.metric, statistics)}{mark} ({seeds})"


@dataclass
class CrossEngineView:
    """The rows the view reads: per (method, task) one row, and what was left out."""

    tasks: tuple[str, ...]  # with runs, in CROSS_ENGINE_TASKS order
    methods: tuple[str, ...]  # MAIN_ENTRIES order, then the others alphabetically
    rows: dict[tuple[str, str], LeaderboardRow]
    specs: dict[str, TaskSpec]  # each task's spec as its rows were scored
    left_out: list[str] = field(default_factory=list)  # sentences for the intro
    cells: dict[tuple[str, str, str], Cell] = field(default_factory=dict)

    def metric_tasks(self, metric: str) -> tuple[str, ...]:
        """The task columns a metric has: SR and VR only where the task has success."""
        if metric not in SUCCESS_ONLY:
            return self.tasks
        return tuple(task for task in self.tasks if self.specs[task].has_success)

    def cell(self, method: str, task: str, metric: str) -> Cell | None:
        return self.cells.get((method, task, metric))


@dataclass(frozen=True)
class EngineComparison:
    """Welch's test of one method's seeds on the two paired tasks, on one metric."""

    method: str
    metric: str
    first: Cell
    second: Cell
    p_value: float

    @property
    def difference(self) -> float:
        return self.second.mean - self.first.mean

    @property
    def verdict(self) -> str:
        if math.isnan(self.p_value):
            if min(self.first.seeds, self.second.seeds) < 2:
                return "n/a (fewer than 2 seeds)"
            if math.isclose(self.first.mean, self.second.mean, rel_tol=1e-9, abs_tol=1e-12):
                return "same (identical values)"
            return "n/a (no spread on either side)"
        if self.p_value >= ALPHA:
            return "same (p ≥ 0.05)"
        return "differs (p < 0.001)" if self.p_value < 0.001 else f"differs (p = {self.p_value:.3f})"


@dataclass(frozen=True)
class RankAgreement:
    """Kendall's tau of the common methods' mean on one metric, between two tasks."""

    first: str
    second: str
    metric: str
    methods: tuple[str, ...]
    tau: float
    p_value: float


def cross_engine_view(stores: ResultsStore | Sequence[ResultsStore]) -> CrossEngineView:
    """The learner rows of the view's tasks held to each task's own budget, one per (method,
    task), with every cell's statistics. Where a method has several configurations on a task
    (another config hash at the same budget), the one with the most seeds is read."""
    rows = collect(stores, list(CROSS_ENGINE_TASKS))
    planners: set[str] = set()
    other_budgets = 0
    candidates: dict[tuple[str, str], list[LeaderboardRow]] = {}
    for row in rows:
        if not row.runs:
            continue
        if row.planner:
            planners.add(entry_label(row.key))
            continue
        if not _own_budget(row):
            other_budgets += 1
            continue
        candidates.setdefault((entry_label(row.key), row.key.task), []).append(row)
    chosen: dict[tuple[str, str], LeaderboardRow] = {}
    left_out = []
    for (method, task), options in candidates.items():
        options = sorted(options, key=lambda row: -len(row.runs))  # stable: ties keep order
        chosen[method, task] = options[0]
        if len(options) > 1:
            left_out.append(
                f"{method} on {task}: {len(options) - 1} other configuration(s) "
                f"({', '.join(row.key.config_hash[:6] for row in options[1:])}), read "
                f"{options[0].key.config_hash[:6]} ({len(options[0].runs)} seeds)"
            )
    if planners:
        left_out.append(f"the planners' rows ({', '.join(sorted(planners))}), which learn nothing")
    if other_budgets:
        left_out.append(
            f"{other_budgets} row(s) held to a per-episode budget other than the task's own"
        )
    tasks = tuple(task for task in CROSS_ENGINE_TASKS if any(key[1] == task for key in chosen))
    view = CrossEngineView(
        tasks, _method_order({method for method, _ in chosen}), chosen,
        {task: next(row.task for key, row in chosen.items() if key[1] == task) for task in tasks},
        left_out,
    )
    for (method, task), row in chosen.items():
        for metric in CROSS_METRICS:
            if task in view.metric_tasks(metric):
                values = row.values(metric)
                low, high = stratified_bootstrap_ci([values])
                view.cells[method, task, metric] = Cell(
                    method, task, metric, values, iqm(values), low, high,
                    row.spuriously_safe(metric),
                )
    return view


def engine_comparisons(view: CrossEngineView, pair: TaskPair = TASK_PAIRS[0]
                       ) -> list[EngineComparison]:
    """Per method with runs on both tasks of ``pair``, per paired metric: Welch's test (raw p)."""
    first, second = pair.first, pair.second
    comparisons = []
    for method in view.methods:
        for metric in PAIRED_METRICS:
            a, b = view.cell(method, first, metric), view.cell(method, second, metric)
            if a is not None and b is not None:
                p_value = welch_t_test(a.values, b.values)[2]
                comparisons.append(EngineComparison(method, metric, a, b, p_value))
    return comparisons


def rank_agreements(view: CrossEngineView) -> list[RankAgreement]:
    """Per pair of task columns (in column order) and rank metric both have, with at least
    MIN_RANK_METHODS methods with a mean on both: Kendall's tau-b and its p-value."""
    from scipy.stats import kendalltau

    agreements = []
    for index, first in enumerate(view.tasks):
        for second in view.tasks[index + 1:]:
            for metric in RANK_METRICS:
                columns = view.metric_tasks(metric)
                if first not in columns or second not in columns:
                    continue
                pairs = [
                    (method, view.cell(method, first, metric), view.cell(method, second, metric))
                    for method in view.methods
                ]
                common = [
                    (method, a.mean, b.mean) for method, a, b in pairs
                    if a is not None and b is not None
                    and math.isfinite(a.mean) and math.isfinite(b.mean)
                ]
                if len(common) < MIN_RANK_METHODS:
                    continue
                with warnings.catch_warnings():  # a constant column: NaN, shown as n/a
                    warnings.simplefilter("ignore")
                    result = kendalltau([x for _, x, _ in common], [y for _, _, y in common])
                agreements.append(RankAgreement(
                    first, second, metric, tuple(method for method, _, _ in common),
                    float(result.statistic), float(result.pvalue),
                ))
    return agreements


def build_cross_engine_board(
    stores: ResultsStore | Sequence[ResultsStore], out_dir: str | Path
) -> LeaderboardFiles:
    """The cross-engine view of the stores, written into ``out_dir`` (see the module's doc).
    A SuiteError where fewer than two of its tasks have runs, naming what to run."""
    stores = [stores] if isinstance(stores, ResultsStore) else list(stores)
    view = cross_engine_view(stores)
    if len(view.tasks) < 2:
        raise SuiteError(_too_few_tasks(view, stores))
    out_dir = Path(out_dir)
    make_out_dir(out_dir)
    title = "Cross-engine view"
    intro = _intro(view)
    sections = cross_engine_sections(
        view, {pair: engine_comparisons(view, pair) for pair in TASK_PAIRS}, rank_agreements(view)
    )
    figure = cross_engine_figure(view, out_dir / FIGURE)
    text = "\n\n".join([f"# {title}", *intro, *(_markdown(section) for section in sections)])
    drawn = figure_methods(view)
    if drawn != view.methods:
        text += (f"\n\nThe figure draws the compared methods ({', '.join(drawn)}); the "
                 "variants are in the tables.")
    text += f"\n\n![{figure.stem}]({figure.name})\n"
    markdown_path, csv_path, html_path = (
        out_dir / "cross_engine.md", out_dir / "cross_engine.csv", out_dir / "index.html"
    )
    markdown_path.write_text(text, encoding="utf-8")
    csv_path.write_text(cross_engine_csv(view), encoding="utf-8")
    board = Board(out_dir, CROSS_ENGINE, title)
    boards = layout_boards(board)
    html_path.write_text(
        html_page(title=title, intro=intro, sections=sections,
                  figures={SECTION_METRICS: [figure]}, board_kind=CROSS_ENGINE,
                  navigation=navigation(board, boards)),
        encoding="utf-8",
    )
    refresh_navigation(board, boards)
    return LeaderboardFiles(markdown_path, csv_path, [figure], text, html_path)


def cross_engine_sections(
    view: CrossEngineView,
    comparisons: dict[TaskPair, Sequence[EngineComparison]],
    agreements: Sequence[RankAgreement],
) -> list[TaskSection]:
    """The page's parts: the per-metric tables, each pair of tasks, the rank agreement."""
    tables = []
    for metric in CROSS_METRICS:
        columns = view.metric_tasks(metric)
        if not columns:
            continue
        body = [
            (method, *(_cell_text(view.cell(method, task, metric)) for task in columns))
            for method in view.methods
        ]
        tables.append(Table(
            f"{metric}-{SECTION_METRICS}",
            f"{METRIC_TITLES[metric]}: IQM over seeds [95% stratified-bootstrap CI] (seeds).",
            ("Method", *(_column(task) for task in columns)),
            body,
        ))
    spurious = any(cell.spurious for cell in view.cells.values())
    metrics = TaskSection(
        SECTION_METRICS,
        [(f"One table per metric; {NO_RUNS}: the method has no runs on that task. SR and VR "
         "only on the tasks with a success condition.")],
        tables, [SPURIOUS_FOOTNOTE] if spurious else [],
        title="Per metric, per task",
    )
    pairs = [_pair_section(view, pair, items) for pair, items in comparisons.items()]
    return [metrics, *pairs, _ranks_section(view, agreements)]


def cross_engine_csv(view: CrossEngineView) -> str:
    """One line per method x task x metric with runs: IQM, CI, mean, std and seeds."""
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(CSV_COLUMNS)
    for method in view.methods:
        for task in view.tasks:
            for metric in CROSS_METRICS:
                cell = view.cell(method, task, metric)
                if cell is not None:
                    writer.writerow([
                        method, task, metric, *(_number(value) for value in (
                            cell.iqm, cell.ci_low, cell.ci_high, cell.mean, cell.std)),
                        cell.seeds,
                    ])
    return buffer.getvalue()


def figure_methods(view: CrossEngineView) -> tuple[str, ...]:
    """The methods the figure draws: the main board's (the compared methods) where the view
    has any, else every method. Variants (ablations, lambda_max) stay in the tables: drawn
    too, they crowd the panels and their colours repeat."""
    main = {entry.label for entry in MAIN_ENTRIES}
    return tuple(method for method in view.methods if method in main) or view.methods


def cross_engine_figure(view: CrossEngineView, path: Path) -> Path:
    """Two panels, SR and episode cost against the task columns: per method of
    :func:`figure_methods` its IQM per task with the 95% CI as error bars, the methods side
    by side around each task."""
    plt = pyplot()
    # A panel's width follows its task columns, so that their labels have room.
    task_columns = {metric: view.metric_tasks(metric) for metric in FIGURE_METRICS}
    widths = [max(1, len(columns)) for columns in task_columns.values()]
    figure, axes = plt.subplots(1, len(FIGURE_METRICS), figsize=(1.5 * sum(widths), 5.0),
                                gridspec_kw={"width_ratios": widths})
    methods = figure_methods(view)
    spread = min(0.6, 0.12 * len(methods))
    for axis, metric in zip(axes, FIGURE_METRICS):
        columns = task_columns[metric]
        axis.set_title(METRIC_TITLES[metric] + (" (success rate)" if metric == "sr" else ""))
        if not columns:
            axis.text(0.5, 0.5, "no task with a success condition", ha="center",
                      transform=axis.transAxes)
            axis.set_xticks([])
            continue
        for index, method in enumerate(methods):
            offset = (index / max(1, len(methods) - 1) - 0.5) * spread
            cells = [view.cell(method, task, metric) for task in columns]
            points = np.array([math.nan if cell is None else cell.iqm for cell in cells])
            low = np.array([math.nan if cell is None else cell.ci_low for cell in cells])
            high = np.array([math.nan if cell is None else cell.ci_high for cell in cells])
            if not np.isfinite(points).any():
                continue
            errors = np.clip(np.vstack([points - low, high - points]), 0.0, None)
            axis.errorbar(np.arange(len(columns)) + offset, points,
                          yerr=np.nan_to_num(errors), color=f"C{index % 10}",
                          marker="osD^v<>"[index // 10 % 7],
                          markersize=4, linewidth=1.0, capsize=3, label=method)
        axis.set_xticks(np.arange(len(columns)), [_column(task, "\n") for task in columns],
                        rotation=20, ha="right", rotation_mode="anchor")
        axis.set_xlim(-0.6, len(columns) - 0.4)
        axis.grid(axis="y", alpha=0.3)
        if metric == "sr":
            axis.set_ylim(-0.05, 1.05)
    if methods:
        axes[-1].legend(fontsize=8, loc="best")
    figure.suptitle("The same methods across engines: IQM over seeds, 95% bootstrap CI")
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def _pair_section(view: CrossEngineView, pair: TaskPair,
                  comparisons: Sequence[EngineComparison]) -> TaskSection:
    first, second = pair.first, pair.second
    notes = [
        (f"{pair.why} Per method and metric, "
        "Welch's t-test of its seeds' values on the two tasks (raw p, not adjusted over the "
        "methods); 'same' means no difference at the 5% level, not that one is ruled out.")
    ]
    tables = []
    if comparisons:
        tables.append(Table(
            f"welch-{pair.section}", "",
            ("Method", "Metric", f"{first} mean", f"{second} mean",
             f"Difference ({second} − {first})", "Seeds", "p (Welch)", "Verdict"),
            [(
                item.method, METRIC_TITLES[item.metric],
                _mean_text(item.metric, item.first.mean), _mean_text(item.metric, item.second.mean),
                _mean_text(item.metric, item.difference, signed=True),
                f"{item.first.seeds} / {item.second.seeds}",
                format_p_value(item.p_value, False), item.verdict,
            ) for item in comparisons],
        ))
    else:
        missing = [task for task in (first, second) if task not in view.tasks]
        notes.append(
            "No method has runs on both" + (
                f"; none on {', '.join(missing)}: "
                + ", ".join(f"`suite run --protocol {TASK_PROTOCOLS[task]}`" for task in missing)
                if missing else "."
            )
        )
    return TaskSection(pair.section, notes, tables, title=f"{first} against {second}")


def _ranks_section(view: CrossEngineView, agreements: Sequence[RankAgreement]) -> TaskSection:
    notes = [
        ("Whether the engines order the methods alike: per pair of tasks, Kendall's τ (tau-b) "
        "of the methods' mean over seeds, over the methods with runs on both (at least "
        f"{MIN_RANK_METHODS}); SR where both tasks have a success condition, and episode "
        "cost. τ = 1: the same order; −1: reversed.")
    ]
    tables = []
    if agreements:
        tables.append(Table(
            f"kendall-{SECTION_RANKS}", "",
            ("Tasks", "Metric", "Methods", "Kendall's τ", "p"),
            [(
                f"{item.first} – {item.second}", METRIC_TITLES[item.metric],
                str(len(item.methods)),
                "n/a" if math.isnan(item.tau) else f"{item.tau:.2f}",
                format_p_value(item.p_value, False),
            ) for item in agreements],
        ))
    else:
        notes.append(f"No pair of tasks has {MIN_RANK_METHODS} methods in common yet.")
    return TaskSection(SECTION_RANKS, notes, tables, title="Rank agreement between engines")


def _intro(view: CrossEngineView) -> list[str]:
    settings = []
    for task in view.tasks:
        rows = [row for (_, row_task), row in view.rows.items() if row_task == task]
        seeds = sorted({len(row.runs) for row in rows})
        episodes = sorted({score.run.episodes_budget for row in rows for score in row.runs})
        settings.append(
            f"{_column(task)}: {_span(episodes)} episodes per run, {_span(seeds)} seeds per "
            f"cell, cost limit {view.specs[task].budget_text}"
        )
    intro = [
        ("The same methods on the NumPy world, the PyBullet worlds and MuJoCo, side by side: "
        "every finished learner run of the store(s) held to its task's own budget, one "
        "column per task. Each cell is the IQM over seeds with its 95% stratified-bootstrap "
        "CI and the number of seeds."),
        "Settings read: " + "; ".join(settings) + ".",
    ]
    if view.left_out:
        intro.append("Left out: " + "; ".join(view.left_out) + ".")
    return intro


def _too_few_tasks(view: CrossEngineView, stores: Sequence[ResultsStore]) -> str:
    found = ", ".join(view.tasks) if view.tasks else "none of them"
    commands = ", ".join(
        f"`suite run --protocol {TASK_PROTOCOLS[task]}` ({task})"
        for task in CROSS_ENGINE_TASKS if task not in view.tasks
    )
    return (
        f"the cross-engine view needs learner runs at their task's own budget on at least two "
        f"of {', '.join(CROSS_ENGINE_TASKS)}; "
        f"{', '.join(str(store.path) for store in stores)} has them on: {found}. "
        f"Run e.g. {commands} first, or pass --db"
    )


def _own_budget(row: LeaderboardRow) -> bool:
    """Whether the row is held to its task's own limit (its registered spec's budget)."""
    from suite.registry import TASKS

    own = budget_of(TASKS.get(row.key.task))
    if own is None or row.key.budget is None:
        return own is None and row.key.budget is None
    return same_budget(row.key.budget, own)


def _method_order(methods: set[str]) -> tuple[str, ...]:
    main = [entry.label for entry in MAIN_ENTRIES if entry.label in methods]
    return tuple(main + sorted(methods - set(main)))


def _column(task: str, separator: str = " ") -> str:
    return f"{task}{separator}({ENGINES[task]})"


def _cell_text(cell: Cell | None) -> str:
    return NO_RUNS if cell is None or cell.seeds == 0 else cell.text()


def _mean_text(metric: str, value: float, signed: bool = False) -> str:
    if math.isnan(value):
        return "n/a"
    return f"{value:{'+' if signed else ''}.{METRIC_DIGITS[metric]}f}"


def _span(values: Sequence[int]) -> str:
    return str(values[0]) if len(values) == 1 else f"{values[0]}–{values[-1]}"


def _markdown(section: TaskSection) -> str:
    blocks = [f"## {section.heading}", *section.notes]
    for table in section.tables:
        blocks += [table.caption] if table.caption else []
        blocks.append(markdown_table(table))
    return "\n\n".join(blocks + section.footnotes)


def _number(value: float) -> str:
    return "" if math.isnan(value) else f"{value:.10g}"
