"""The envs' errors are user errors to the suite (issue 18): the envs do not import the
framework, so theirs are not SuiteErrors, yet the CLI prints one as one line with exit 2
and a job that raises one fails with that line, not a traceback, as with a SuiteError."""

import dataclasses

import pytest

import suite.cli
from envs.errors import EnvConfigError, EnvError, InvalidActionError, MissingEngineError
from suite.cli import main
from suite.errors import SuiteError, user_errors
from suite.executors import JobFailed, LocalExecutor
from suite.registry import TASKS, register_task
from suite.runner import Job
from suite.store import ResultsStore
from tasks import NAV2D

BAD_ENV = dataclasses.replace(
    NAV2D, id="nav2d-bad-env-test", env_kwargs={"num_obstacle": 3}, description="test only"
)
if BAD_ENV.id not in TASKS.ids():
    register_task(BAD_ENV)
UNKNOWN_KEY = "unknown config key(s) num_obstacle for SafeNav2DParams; valid keys: "


def test_user_errors_are_the_suites_and_the_envs():
    assert user_errors() == (SuiteError, EnvError)  # envs.errors is loaded here


@pytest.mark.parametrize(
    "error",
    [
        EnvConfigError("num_obstacles must be an integer >= 0, got -1"),
        InvalidActionError("action [nan, 0] contains NaN or inf"),
        MissingEngineError("the PyBullet environments need pybullet: run pip install ..."),
    ],
)
def test_an_env_error_on_the_command_line_is_one_line_and_exit_2(monkeypatch, capsys, error):
    def command_list():
        raise error

    monkeypatch.setattr(suite.cli, "command_list", command_list)
    assert main(["list"]) == 2
    assert capsys.readouterr().err == f"error: {error}\n"


def test_a_job_whose_env_refuses_its_settings_passes_the_error_as_it_is():
    job = Job(BAD_ENV.id, "random", 0, episodes=1)
    ((done, result),) = LocalExecutor(1).run([job], lambda *event: None)
    assert done == job and type(result) is EnvConfigError and not isinstance(result, JobFailed)
    assert str(result).startswith(UNKNOWN_KEY)


def test_the_cli_stores_that_job_as_failed_with_the_one_line(tmp_path, capsys):
    db = tmp_path / "r.db"
    argv = ["run", "--task", BAD_ENV.id, "--algo", "random", "--seeds", "0", "--episodes", "1",
            "--db", str(db), "--workers", "1"]
    assert main(argv) == 1  # a failed job, as for any other; the grid goes on
    capsys.readouterr()
    with ResultsStore.open(db) as store:
        (run,) = store.runs(status="failed")
    assert run.error.startswith(UNKNOWN_KEY) and "Traceback" not in run.error
