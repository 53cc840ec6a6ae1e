"""Speed benchmarks: `suite bench`, and a few scripts for one question each.

`suite bench` measures env, update and training throughput in one run. Timings
on a shared machine move with its load, so every figure is the median over
repeats, taken in one process beside a **baseline** measured in the same run:
env steps per second of one unwrapped ``SafeNav2D-v0`` with random actions, at
the start and again at the end (at least 3 repeats each; its value is the
median of both sets, and the two halves are reported, so drift shows). A rate's
ratio is ``median / baseline``: for an env, its speed relative to the NumPy
reference; for updates, updates per baseline env step (0.01: one update costs
as much as 100 env steps); for training, the fraction of raw env speed that
training keeps. Compare ratios across runs and machines, not absolute figures.
Nothing here is asserted on in tests. Torch runs on one thread, as the runner
sets it for every job.

The sections (``--only``), each in its module:

- ``envs`` (:mod:`suite.bench.envs`): every registered env, single and vector;
- ``algos`` and ``train`` (:mod:`suite.bench.learners`): learned updates per
  second, and env steps per second of training, learning included;
- ``batch`` (:mod:`suite.bench.batch`): K seeds as one seed batch against one
  seed (ratios, no baseline ratio);
- ``floor`` (:mod:`suite.bench.floor`): each update against the time of its
  matrix products at this CPU's rate (times, no baseline ratio);
- ``numerics`` (:mod:`suite.bench.numerics`): the pinned kernels against this
  CPU's own, in paired fresh processes (ratios, no baseline ratio).

:mod:`suite.bench.core` holds what they share (budgets, rows, the timing loop),
:mod:`suite.bench.run` plans and runs them, :mod:`suite.bench.report` writes
``bench.csv`` and ``bench.md``. Imports go one way: core, then the sections,
then run and report.

The scripts, run as ``python -m suite.bench.NAME`` (``--help`` for their options),
print a table and write nothing:

- ``env_targets``: SafeNav2D, single and vector env, at fixed work per repeat,
  against the speed targets;
- ``bullet``: SafeNav2D against BulletSafeNav, kinematic and dynamic;
- ``safety_gym``: SafetyPointGoal1 beside SafeNav2D, with reset times and the
  random policy's cost rate;
- ``compare_stores``: two results stores run against run (SR, VR, held-out SR,
  Welch's p), e.g. a protocol trained twice.
"""

from suite.bench.core import DEFAULT_BUDGET, QUICK_BUDGET, BenchReport, Budget, Row
from suite.bench.report import (
    CSV_COLUMNS,
    BenchProgress,
    check_writable,
    csv_text,
    markdown,
    read_csv_rows,
    write_report,
)
from suite.bench.run import SECTIONS, parse_sections, plan, run_bench

__all__ = [
    "CSV_COLUMNS",
    "DEFAULT_BUDGET",
    "QUICK_BUDGET",
    "SECTIONS",
    "BenchProgress",
    "BenchReport",
    "Budget",
    "Row",
    "check_writable",
    "csv_text",
    "markdown",
    "parse_sections",
    "plan",
    "read_csv_rows",
    "run_bench",
    "write_report",
]
