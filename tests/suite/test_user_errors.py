"""Gaps a new user met (issue 17): each is one line naming the problem and the fix, exit 2,
before any job starts."""

import re
import shlex
from pathlib import Path

import pytest

from suite.cli import main

README = Path(__file__).resolve().parents[2] / "README.md"


def _error(capsys) -> str:
    error = capsys.readouterr().err
    assert error.count("\n") == 1, error
    return error


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("activation=foo", "activation must be one of elu, gelu, relu, silu, tanh, got 'foo'"),
        ("actor_hidden=[a]", "SACConfig.actor_hidden expects a list of int"),
        ('actor_hidden=["a"]', "SACConfig.actor_hidden expects a list of int"),
        ("actor_hidden=[true]", "SACConfig.actor_hidden expects a list of int"),
    ],
)
def test_a_bad_setting_fails_before_any_run_is_written(tmp_path, capsys, setting, message):
    db = tmp_path / "r.db"
    argv = ["run", "--task", "nav2d", "--algo", "sac", "--episodes", "1", "--set", setting,
            "--db", str(db)]
    assert main(argv) == 2
    assert message in _error(capsys)
    assert not db.exists()  # nothing started, nothing stored as failed


def test_a_nested_setting_names_its_shape(capsys):
    argv = ["run", "--task", "nav2d", "--algo", "ds-ahp-sac", "--dry-run",
            "--set", 'comparison_matrix=[[1,"x"]]']
    assert main(argv) == 2
    assert "expects a list of lists of float" in _error(capsys)


@pytest.mark.parametrize("command", [["status"], ["leaderboard"]])
@pytest.mark.parametrize("content", [b"not a database at all" * 100, None])
def test_a_file_that_is_not_a_results_database_says_so(tmp_path, capsys, command, content):
    db = tmp_path / "r.db"
    if content is None:  # a real database, truncated
        assert main(["run", "--task", "nav2d", "--algo", "random", "--seeds", "0",
                     "--episodes", "1", "--db", str(db), "--workers", "1"]) == 0
        capsys.readouterr()
        content = db.read_bytes()[:3000]
        for suffix in ("-wal", "-shm"):
            Path(str(db) + suffix).unlink(missing_ok=True)
    db.write_bytes(content)
    assert main([*command, "--db", str(db), "--out", str(tmp_path / "b")]
                if command == ["leaderboard"] else [*command, "--db", str(db)]) == 2
    error = _error(capsys)
    assert "is not a results database" in error and "writable directory" not in error


def test_leaderboard_names_an_unknown_task(tmp_path, capsys):
    db = tmp_path / "r.db"
    assert main(["run", "--task", "nav2d", "--algo", "random", "--seeds", "0", "--episodes", "1",
                 "--db", str(db), "--workers", "1"]) == 0
    capsys.readouterr()
    assert main(["leaderboard", "--db", str(db), "--task", "nav3d"]) == 2
    assert "unknown task 'nav3d' (did you mean 'nav2d'?)" in _error(capsys)


def test_every_suite_run_example_of_the_readme_resolves(tmp_path, capsys):
    examples = re.findall(r"^suite (run [^#\n]*)", README.read_text(), re.MULTILINE)
    assert len(examples) >= 3
    for example in examples:
        argv = [*shlex.split(example), "--dry-run", "--db", str(tmp_path / "r.db")]
        assert main(argv) == 0, example
    capsys.readouterr()
