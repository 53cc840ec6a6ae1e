"""The protocols of SPEC 5 expand to the grids the SPEC lists, and their jobs are the
same jobs (same run keys) as those `suite run --task/--algo` makes."""

import pytest

from suite.cli import main
from suite.registry import PROTOCOLS
from suite.runner import Job, resolve
from suite.store import ResultsStore
from tasks.protocols import Entry, ProtocolSpec

MAIN_ALGORITHMS = ["ds-ahp-sac", "sac", "sac-lag", "sac-lag-single", "ppo-lag", "cpo", "cvpo"]
PLANNERS = ["apf", "dwa", "reference-planner"]
# id -> (tasks, entries as labels, seeds): SPEC 5's table.
EXPECTED = {
    "main": (["nav2d"], MAIN_ALGORITHMS + PLANNERS, list(range(10))),
    "ablation": (["nav2d"], ["ds-ahp-sac", "ds-ahp-sac/no-ds", "ds-ahp-sac/no-ahp",
                             "ds-ahp-sac/static-ahp"], [0, 1, 2, 3, 4]),
    "lambda": (["nav2d"], ["ds-ahp-sac/lam-max-0.3", "ds-ahp-sac/lam-max-0.5", "ds-ahp-sac",
                           "ds-ahp-sac/lam-max-0.9"], [0, 1, 2, 3, 4]),
    "matrix": (["nav2d"], ["ds-ahp-sac/matrix-mild", "ds-ahp-sac", "ds-ahp-sac/matrix-strong"],
               [0, 1, 2]),
    "hard": (["nav2d-hard"], ["ds-ahp-sac", "sac", "ppo-lag", "sac-lag", *PLANNERS], [0, 1, 2]),
    "point-goal": (["point-goal1"], MAIN_ALGORITHMS, [0, 1, 2]),
    "bullet": (["bullet-nav"], MAIN_ALGORITHMS + PLANNERS, [0, 1, 2, 3, 4]),
    "bullet-dynamic": (["bullet-nav-dynamic"], MAIN_ALGORITHMS, [0, 1, 2]),
    "point-goal-standard": (["point-goal1-full"], ["ds-ahp-sac", "sac", "sac-lag", "ppo-lag",
                                                   "ppo-lag/pid", "cpo", "cvpo"], [0, 1, 2]),
    "planners": (["nav2d"], PLANNERS, [0, 1, 2, 3, 4]),
}


def test_every_spec_protocol_is_registered():
    assert sorted(PROTOCOLS.ids()) == sorted([*EXPECTED, "budget"])


BUDGET_ENTRIES = [
    "ds-ahp-sac/budget", "ds-ahp-sac/budget-pid", "sac-lag", "sac-lag/pid", "sac-lag-single",
    "sac-lag-single/study-multiplier", "ppo-lag", "ppo-lag/pid", "cpo", "cvpo",
]
FIXED_ENTRIES = [
    "sac", "ds-ahp-sac/lam-max-0.3", "ds-ahp-sac/lam-max-0.5", "ds-ahp-sac",
    "ds-ahp-sac/lam-max-0.9", *PLANNERS,
]


def test_the_standard_point_goal_protocol_is_3e5_steps_and_says_how_it_differs():
    protocol = PROTOCOLS.get("point-goal-standard")
    job = resolve(protocol.jobs()[0])
    assert protocol.episodes * job.task.max_episode_steps == 300_000
    assert (job.task.cost_limit, job.task.cost_limit_per) == (25.0, "episode")
    assert "10^7" in protocol.settings_note and "1000 steps" in protocol.settings_note


def test_budget_protocol_runs_each_entry_at_each_budget_and_the_fixed_ones_once():
    protocol = PROTOCOLS.get("budget")
    jobs = protocol.jobs()
    assert len(set(jobs)) == len(jobs)
    expected = []
    for task, limits in (("nav2d", (16.0, 8.0, 32.0)), ("nav2d-hard", (10.0, 5.0, 20.0))):
        for limit in limits:  # the headline budget first, on 10 seeds; the others on 5
            seeds = range(10) if limit == limits[0] else range(5)
            expected += [(task, limit, label, seed) for label in BUDGET_ENTRIES for seed in seeds]
        expected += [(task, None, label, seed) for label in FIXED_ENTRIES for seed in range(10)]
    assert [
        (job.task, job.cost_limit, Entry(job.algorithm, job.variant).label, job.seed)
        for job in jobs
    ] == expected
    budgeted = resolve(next(job for job in jobs if job.cost_limit == 8.0))
    assert (budgeted.task.cost_limit, budgeted.task.cost_limit_per) == (8.0, "episode")
    # A fixed entry's runs are the task's own: the same runs as the main protocol's.
    fixed_sac = next(job for job in jobs if job.algorithm == "sac" and job.seed == 3)
    assert resolve(fixed_sac).key == resolve(Job("nav2d", "sac", 3)).key
    for job in jobs:
        resolve(job)


def test_budgets_must_name_every_task_and_hold_their_headline():
    from tasks.protocols import Budgets

    with pytest.raises(ValueError, match="headline"):
        Budgets("nav2d", (1.0, 2.0), headline=3.0)
    with pytest.raises(ValueError, match="each of its tasks"):
        ProtocolSpec("x", ("nav2d", "nav2d-hard"), (Entry("sac"),), (0,), reference=Entry("sac"),
                     budgets=(Budgets("nav2d", (1.0,), headline=1.0),))


@pytest.mark.parametrize("protocol_id", sorted(EXPECTED))
def test_protocol_expands_to_its_grid(protocol_id):
    protocol = PROTOCOLS.get(protocol_id)
    tasks, labels, seeds = EXPECTED[protocol_id]
    jobs = protocol.jobs()
    assert len(jobs) == len(tasks) * len(labels) * len(seeds)
    assert len(set(jobs)) == len(jobs)  # no job twice
    expected = [
        (task, label, seed) for task in tasks for label in labels for seed in seeds
    ]
    assert [(job.task, Entry(job.algorithm, job.variant).label, job.seed) for job in jobs] == expected
    # The task's budget, or the protocol's own episodes
    assert all(job.episodes == protocol.episodes and job.overrides == () for job in jobs)
    # The study's method is every board's reference; the planners' board measures them
    # against the planner that reads the layout.
    expected_reference = "reference-planner" if protocol_id == "planners" else "ds-ahp-sac"
    assert protocol.reference == Entry(expected_reference)
    for job in jobs:
        resolve(job)  # every id, variant and config resolves


def test_lambda_sweeps_lambda_max_and_scores_episodes_201_to_500():
    protocol = PROTOCOLS.get("lambda")
    assert protocol.metric_range == (201, 500)
    values = sorted(resolve(job).config.lam_max for job in protocol.jobs() if job.seed == 0)
    assert values == [0.3, 0.5, 0.7, 0.9]


def test_protocol_jobs_are_the_same_runs_as_task_and_algo_jobs():
    """So a run made by `suite run --task nav2d --algo sac` counts for `main`."""
    main_jobs = PROTOCOLS.get("main").jobs()
    sac = next(job for job in main_jobs if job.algorithm == "sac" and job.seed == 3)
    assert resolve(sac).key == resolve(Job("nav2d", "sac", 3)).key


def test_a_reference_outside_the_entries_is_refused():
    with pytest.raises(ValueError, match="reference"):
        ProtocolSpec("x", ("nav2d",), (Entry("sac"),), (0,), reference=Entry("cpo"))


def test_dry_run_lists_the_grid_and_what_is_done(tmp_path, capsys):
    db = str(tmp_path / "r.db")
    assert main(["run", "--protocol", "hard", "--dry-run", "--db", db]) == 0
    printed = capsys.readouterr().out
    assert "21 job(s), none done yet" in printed and "nav2d-hard sac-lag seed 2" in printed
    # One of the protocol's jobs, shortened: a different run, so the grid is still all missing.
    assert main(["run", "--task", "nav2d-hard", "--algo", "sac", "--seeds", "0", "--episodes",
                 "1", "--db", db]) == 0
    capsys.readouterr()
    assert main(["run", "--protocol", "hard", "--dry-run", "--db", db]) == 0
    assert "21 job(s): 21 missing" in capsys.readouterr().out


def test_dry_run_of_every_protocol_says_the_order_its_boards_finish_in(tmp_path, capsys):
    """`--protocol all` runs board by board, the least work first: with nothing stored,
    by the registry's cost hints, so planners (nothing learned: 0.05-0.2 x SAC) before
    everything and budget (the largest) last."""
    db = tmp_path / "r.db"
    ResultsStore.open(db).close()
    assert main(["run", "--protocol", "all", "--dry-run", "--db", str(db)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    prefix = "boards in the order they finish (worker time left): "
    assert last.startswith(prefix)
    boards = last[len(prefix):].split(", ")
    assert boards[0] == "planners" and boards[-1] == "budget"
    assert set(boards) <= {protocol.id for protocol in PROTOCOLS}
    assert main(["status", "--protocol", "all", "--db", str(db)]) == 0  # the same line
    assert capsys.readouterr().out.strip().splitlines()[-1] == last
