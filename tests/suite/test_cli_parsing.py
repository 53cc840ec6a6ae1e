import pytest

from suite.cli import main, parse_overrides, parse_seeds
from suite.errors import SuiteError


@pytest.mark.parametrize(
    "text, seeds",
    [("3", [3]), ("0-4", [0, 1, 2, 3, 4]), ("0,2,5", [0, 2, 5]), ("0-2,7", [0, 1, 2, 7])],
)
def test_seed_ranges(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["0-x", "4-1", "", "a", "-1", "1,,2"])
def test_malformed_seed_ranges_are_refused(text):
    with pytest.raises(SuiteError, match="seed"):
        parse_seeds(text)


def test_malformed_override():
    assert parse_overrides(["lr=1e-3"]) == (("lr", "1e-3"),)
    with pytest.raises(SuiteError, match="--set key=value"):
        parse_overrides(["lr"])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "--task", "nav2x", "--algo", "random"], "unknown task 'nav2x' (did you mean 'nav2d'?)"),
        (["run", "--task", "nav2d", "--algo", "sax"], "unknown algorithm 'sax'"),
        (["run", "--task", "nav2d", "--algo", "random", "--seeds", "0-x"], "malformed seed range"),
        (["run", "--task", "nav2d", "--algo", "random", "--variant", "nope"], "unknown variant 'nope'"),
        (["run", "--task", "nav2d", "--algo", "ds-ahp-sac/nope"], "unknown variant 'nope'"),
        (["run", "--task", "nav2d", "--algo", "ds-ahp-sac/budget", "--variant", "no-ahp"],
         "names its variant already; drop --variant no-ahp"),
        (["run", "--task", "nav2d", "--algo", "random", "--set", "foo=1"], "unknown config key(s) foo"),
        (["run", "--task", "nav2d", "--algo", "random", "--episodes", "0"], "--episodes must be at least 1"),
        (["run", "--task", "nav2d", "--algo", "random", "--bogus"], "unrecognized arguments: --bogus"),
        (["leaderboard", "--db", "/nonexistent/x.db"], "no results database"),
    ],
)
def test_bad_input_is_one_line_with_exit_2_and_no_database(argv, message, tmp_path, capsys):
    db = tmp_path / "r.db"
    if argv[0] == "run":
        argv = [*argv, "--db", str(db)]
    assert main(argv) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: ") and message in error
    assert len(error.splitlines()) == 1
    assert not db.exists()  # nothing was created or written


def test_unwritable_database_path(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    argv = ["run", "--task", "nav2d", "--algo", "random", "--episodes", "1", "--db", str(blocker / "r.db")]
    assert main(argv) == 2
    assert "cannot open the results database" in capsys.readouterr().err


def test_an_algo_names_its_variant_as_the_boards_do(tmp_path, capsys):
    db = str(tmp_path / "r.db")
    argv = ["run", "--task", "nav2d", "--seeds", "0", "--dry-run", "--db", db, "--algo"]
    assert main([*argv, "ds-ahp-sac/budget-pid,sac"]) == 0
    named = capsys.readouterr().out
    assert main([*argv, "ds-ahp-sac", "--variant", "budget-pid"]) == 0
    with_flag = capsys.readouterr().out
    assert "nav2d ds-ahp-sac/budget-pid seed 0" in named and "nav2d sac seed 0" in named
    assert "nav2d ds-ahp-sac/budget-pid seed 0" in with_flag
