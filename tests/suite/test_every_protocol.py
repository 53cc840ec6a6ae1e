"""`--protocol all` (issue 15): every protocol's jobs as one grid, each job once, and every
board of the store written in the committed layout by one `suite leaderboard` call."""

from __future__ import annotations

import argparse

from suite.cli import main, selected_jobs
from suite.registry import PROTOCOLS
from suite.runner import resolve, task_to_dict
from suite.store import ResultsStore
from tasks.protocols import Entry
from tests.leaderboard.stores import write_run


def _selection(**values) -> argparse.Namespace:
    defaults = {"protocol": None, "task": None, "algo": None, "seeds": None, "variant": None,
                "episodes": None, "set": [], "cost_limit": None, "selection_required": True}
    return argparse.Namespace(**{**defaults, **values})


def test_all_is_the_union_of_every_protocols_jobs_each_once():
    title, jobs = selected_jobs(_selection(protocol="all"))
    union = {job for protocol in PROTOCOLS for job in protocol.jobs()}
    assert title == "every protocol"
    assert len(jobs) == len(set(jobs)) == len(union)
    assert set(jobs) == union
    # main's SAC runs are the budget protocol's fixed SAC runs: one job, not two
    main_sac = next(job for job in PROTOCOLS.get("main").jobs() if job.algorithm == "sac")
    assert main_sac in PROTOCOLS.get("budget").jobs() and jobs.count(main_sac) == 1
    _, seeds = selected_jobs(_selection(protocol="all", seeds="0"))
    assert {job.seed for job in seeds} == {0}


def test_leaderboard_all_writes_each_protocol_with_runs_and_the_all_runs_board(
    tmp_path, capsys
):
    db = tmp_path / "r.db"
    with ResultsStore.open(db) as store:
        for job in PROTOCOLS.get("matrix").jobs()[:2]:  # two runs of one protocol
            resolved = resolve(job)
            write_run(store, resolved.key, task_to_dict(resolved.task), [True] * 6, [0] * 6)
    out = tmp_path / "boards"
    assert main(["leaderboard", "--protocol", "all", "--db", str(db), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "protocol matrix: 2 of 9 runs" in printed
    assert "protocol main: no runs yet, no board" in printed
    assert (out / "matrix" / "index.html").exists() and (out / "index.html").exists()
    assert not (out / "main").exists()
    assert "cross-engine: no board" in printed  # one task has runs: nothing to set beside it
    assert Entry("ds-ahp-sac", "matrix-mild").label in (out / "matrix" / "leaderboard.md").read_text()


def test_leaderboard_all_refuses_a_task_or_a_budget(tmp_path, capsys):
    db = tmp_path / "r.db"
    ResultsStore.open(db).close()
    assert main(["leaderboard", "--protocol", "all", "--db", str(db), "--task", "nav2d"]) == 2
    assert "drop --task" in capsys.readouterr().err
