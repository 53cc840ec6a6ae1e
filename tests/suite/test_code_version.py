"""The code version a run records: the newest commit of the code a run runs, '+dirty'
where that code differs from it; commits and edits elsewhere (docs, tests, the boards the
suite writes into its own tree) leave it as it was."""

import shutil
import subprocess

import pytest

from suite import runner


def _git(root, *args: str) -> str:
    return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                          check=True).stdout.strip()


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_a_rebuilt_board_leaves_the_version_clean_and_edited_code_does_not(tmp_path):
    (tmp_path / "suite").mkdir()
    (tmp_path / "leaderboard" / "results" / "main").mkdir(parents=True)
    code = tmp_path / "suite" / "runner.py"
    board = tmp_path / "leaderboard" / "results" / "main" / "leaderboard.md"
    code.write_text("x = 1\n")
    board.write_text("# Protocol main\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    commit = _git(tmp_path, "rev-parse", "--short", "HEAD")
    assert runner._source_version(tmp_path) == commit
    board.write_text("# Protocol main, rebuilt\n")
    (tmp_path / "notes.txt").write_text("untracked\n")
    assert runner._source_version(tmp_path) == commit
    code.write_text("x = 2\n")
    assert runner._source_version(tmp_path) == commit + "+dirty"


def _commit(root, message: str) -> str:
    _git(root, "add", ".")
    _git(root, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", message)
    return _git(root, "rev-parse", "--short", "HEAD")


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_a_commit_outside_the_run_code_keeps_the_version_and_one_inside_moves_it(tmp_path):
    for path in ("suite/runner.py", "docs/spec.md", "leaderboard/grids/boards/part-0001.db.xz"):
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text("1\n")
    _git(tmp_path, "init", "-q")
    code_commit = _commit(tmp_path, "code")
    (tmp_path / "docs" / "spec.md").write_text("2\n")
    (tmp_path / "leaderboard" / "grids" / "boards" / "part-0002.db.xz").write_text("2\n")
    later = _commit(tmp_path, "docs and a grid part")
    assert later != code_commit
    # The code a run runs is that of code_commit: its checkpoints still resume.
    assert runner._source_version(tmp_path) == code_commit
    (tmp_path / "suite" / "runner.py").write_text("2\n")
    assert runner._source_version(tmp_path) == code_commit + "+dirty"
    moved = _commit(tmp_path, "code again")
    assert moved != code_commit and runner._source_version(tmp_path) == moved
