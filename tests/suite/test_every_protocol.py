"""`--protocol all` (issue 15): every protocol's jobs as one grid, each job once, and every
board of the store written in the committed layout by one `suite leaderboard` call."""

from __future__ import annotations

import argparse

import pytest

from suite.cli import main, selected_jobs
from suite.jobs import Job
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


def _board_files(folder):
    return {path.name: path.read_bytes() for path in folder.iterdir() if path.is_file()}


# Its one-run stores leave some board rows without a cost: a board drawn from them must
# not warn (the Pareto figure's mean of no values once did).
@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_the_all_runs_board_keeps_no_copy_of_the_protocol_boards_records(tmp_path, capsys):
    """Every run is a protocol's (two of matrix, one of main): the all-runs board names the
    protocol boards' records instead of copying them, and they rebuild it exactly."""
    db = tmp_path / "r.db"
    with ResultsStore.open(db) as store:
        for job in [*PROTOCOLS.get("matrix").jobs()[:2], PROTOCOLS.get("main").jobs()[0]]:
            resolved = resolve(job)
            write_run(store, resolved.key, task_to_dict(resolved.task), [True, False] * 3,
                      [0, 2, 1, 0, 3, 1])
    out = tmp_path / "boards"
    out.mkdir()
    (out / "records.db.xz").write_bytes(b"from an earlier write")  # stale: removed
    assert main(["leaderboard", "--protocol", "all", "--db", str(db), "--out", str(out)]) == 0
    assert not (out / "records.db.xz").exists()
    # main's first run is also ablation's, budget's and lambda's: each board has its records
    boards = [protocol.id for protocol in PROTOCOLS if (out / protocol.id).is_dir()]
    assert boards == ["ablation", "budget", "lambda", "main", "matrix"]
    assert all((out / board / "records.db.xz").exists() for board in boards)
    command = " ".join(["suite leaderboard", *(f"--db {out / board / 'records.db.xz'}"
                                                for board in boards), f"--out {out}"])
    text = (out / "leaderboard.md").read_text(encoding="utf-8")
    assert f"so it keeps none of its own; `{command}` rebuilds it." in text
    capsys.readouterr()
    rebuilt = tmp_path / "rebuilt"
    assert main(["leaderboard", *command.split()[2:-2], "--out", str(rebuilt)]) == 0
    built, again = _board_files(out), _board_files(rebuilt)
    assert set(again) - set(built) == {"records.db.xz"}  # a plain build keeps its records
    for name in set(built) - {"leaderboard.md", "index.html"}:
        assert again[name] == built[name], name
    sentence = next(line for line in text.split("\n\n") if "keeps none of its own" in line)
    assert again["leaderboard.md"].decode() == text.replace(f"{sentence}\n\n", "")


def test_the_all_runs_board_keeps_its_records_where_a_run_is_no_protocols(tmp_path):
    db = tmp_path / "r.db"
    with ResultsStore.open(db) as store:
        resolved = resolve(PROTOCOLS.get("matrix").jobs()[0])
        write_run(store, resolved.key, task_to_dict(resolved.task), [True] * 6, [0] * 6)
        outside = resolve(Job("nav2d", "sac", 0, episodes=6))  # no protocol runs 6 episodes
        write_run(store, outside.key, task_to_dict(outside.task), [True] * 6, [1] * 6)
    out = tmp_path / "boards"
    assert main(["leaderboard", "--protocol", "all", "--db", str(db), "--out", str(out)]) == 0
    assert (out / "records.db.xz").exists()
    assert "keeps none of its own" not in (out / "leaderboard.md").read_text(encoding="utf-8")
