"""The code version a run records: the commit, '+dirty' where tracked code differs from
it; the boards and bench the suite writes into its own tree do not count."""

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
