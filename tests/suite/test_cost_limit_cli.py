"""`--cost-limit D` (SPEC 4.7): a per-episode budget in the run key, known to pool workers."""

import pytest

from suite.cli import main
from suite.store import ResultsStore


def test_a_budget_reaches_both_workers_and_makes_runs_of_their_own(tmp_path, capsys):
    db = str(tmp_path / "r.db")
    grid = ["--task", "nav2d", "--algo", "sac-lag,ppo-lag", "--seeds", "0-1", "--episodes", "3",
            "--db", db]
    assert main(["run", *grid, "--cost-limit", "15", "--workers", "2"]) == 0
    assert "4 run(s) finished" in capsys.readouterr().out
    assert main(["run", *grid, "--workers", "2"]) == 0  # the task's own limit: other runs
    assert "4 run(s) finished, 0 already done" in capsys.readouterr().out
    with ResultsStore.open(db) as store:
        runs = store.runs()
    budgeted = {run.key for run in runs if run.task_spec["cost_limit_per"] == "episode"}
    own = {run.key for run in runs if run.task_spec["cost_limit_per"] == "step"}
    assert len(budgeted) == len(own) == 4 and not budgeted & own
    assert {run.task_spec["cost_limit"] for run in runs} == {15.0, 0.30}
    # The budgeted runs held their multiplier to 15 per episode: status finds them done.
    assert main(["status", *grid, "--cost-limit", "15"]) == 0
    assert "4 done" in capsys.readouterr().out


@pytest.mark.parametrize("command", ["run", "status", "leaderboard"])
@pytest.mark.parametrize("value", ["-1", "abc", "nan"])
def test_a_bad_budget_is_one_line_and_exit_2(tmp_path, capsys, command, value):
    db = tmp_path / "r.db"
    if command != "run":
        ResultsStore.open(db).close()  # an empty store, so the budget is what fails
    selection = [] if command == "leaderboard" else ["--task", "nav2d", "--algo", "sac"]
    assert main([command, *selection, "--db", str(db), f"--cost-limit={value}"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: --cost-limit must be") and "\n" not in error
