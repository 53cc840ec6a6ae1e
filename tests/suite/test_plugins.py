"""Plugins (suite.plugins): an installed package's algorithm and task, by entry point and as
module:Class / module:SPEC, resolved alike by the driver, its spawned workers, `suite status`
and `suite leaderboard`; and a script's own registration reaching the workers.

Each test writes a tiny plugin package into a temporary folder, with the dist-info that
importlib.metadata reads, and runs the `suite` command in a fresh process with that folder
on PYTHONPATH: nothing is installed, and this process's registries stay as they are.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from suite.errors import SuiteError
from suite.plugins import algorithm_entry, load_reference
from suite.registry import ALGORITHMS, TASKS

SUITE = Path(sys.executable).with_name("suite")
PLUGIN = '''"""A plugin package for the suite's tests: a planner and a short task."""

from dataclasses import dataclass

from suite.types import TaskSpec

import numpy as np

TINY_TASK = TaskSpec(
    id="tiny-nav", env_id="SafeNav2D-v0", episodes=3, max_episode_steps=25, seeds=(0, 1),
    eval_episodes=1, description="three short SafeNav2D episodes",
)


@dataclass(frozen=True)
class SteadyConfig:
    speed: float = 0.5  # the forward command, as a fraction of the action box


class Steady:
    """Drives at a fixed command, learning nothing.

    The second paragraph is not the description.
    """

    Config = SteadyConfig
    learns = False

    def __init__(self, *, observation_space, action_space, task, config, rng):
        self.action = (action_space.low + config.speed * (action_space.high - action_space.low))

    def act(self, obs, *, deterministic=False):
        return self.action.astype(np.float32)

    def observe(self, transition, finished_episodes):
        pass

    def update(self):
        return {}

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass
'''
ENTRY_POINTS = """[safe_rl_suite.algorithms]
steady = tiny_plugin:Steady

[safe_rl_suite.tasks]
tiny-nav = tiny_plugin:TINY_TASK
"""
# Registers an algorithm at run time, inside the main guard: spawned workers re-import the
# script as __mp_main__ without running it, so they learn of it only from the driver.
WRAPPER = """import sys

from suite.cli import main
from suite.registry import register_algorithm

if __name__ == "__main__":
    register_algorithm("wrapped", "tiny_plugin:Steady", description="a script's own",
                       learns=False)
    sys.exit(main(sys.argv[1:]))
"""


def write_plugin(folder: Path, module: str = PLUGIN, entry_points: str = ENTRY_POINTS) -> Path:
    """A package `tiny_plugin` and its dist-info (what pip would install) under ``folder``."""
    (folder / "tiny_plugin").mkdir(parents=True)
    (folder / "tiny_plugin" / "__init__.py").write_text(module)
    info = folder / "tiny_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tiny-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(entry_points)
    return folder


def suite(*args: str, cwd: Path, plugins: Path, script: list[str] | None = None,
          status: int = 0) -> subprocess.CompletedProcess:
    command = script or ([str(SUITE)] if SUITE.exists() else [sys.executable, "-m", "suite.cli"])
    path = os.pathsep.join(filter(None, [str(plugins), os.environ.get("PYTHONPATH")]))
    environment = {**os.environ, "PYTHONPATH": path}
    result = subprocess.run([*command, *args], check=False, cwd=cwd, env=environment,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == status, result.stdout + result.stderr
    return result


@pytest.fixture
def plugins(tmp_path):
    return write_plugin(tmp_path / "site")


def test_a_plugin_runs_on_two_workers_by_entry_point_and_as_module_class(tmp_path, plugins):
    listed = suite("list", cwd=tmp_path, plugins=plugins).stdout
    planners = listed.split("Planners")[1]
    assert "steady" in planners and "Drives at a fixed command, learning nothing." in planners
    assert "tiny-nav" in listed.split("Algorithms")[0]
    grid = ["--task", "tiny-nav", "--algo", "steady,tiny_plugin:Steady", "--seeds", "0-1",
            "--db", "r.db"]
    ran = suite("run", *grid, "--workers", "2", cwd=tmp_path, plugins=plugins)
    assert "4 run(s) finished, 0 already done, 0 failed" in ran.stdout
    status = suite("status", *grid, cwd=tmp_path, plugins=plugins).stdout
    assert status.startswith("jobs: 4 job(s): 4 done")
    shown = suite("show", "tiny_plugin:Steady", cwd=tmp_path, plugins=plugins).stdout
    assert shown.startswith("tiny_plugin:Steady: Drives at a fixed command") and "speed" in shown
    board = suite("leaderboard", "--db", "r.db", "--out", "board", cwd=tmp_path,
                  plugins=plugins)
    assert "wrote" in board.stdout
    rows = list(csv.DictReader((tmp_path / "board" / "leaderboard.csv").open()))
    assert sorted((row["task"], row["name"], row["seeds"]) for row in rows) == [
        ("tiny-nav", "steady", "0 1"), ("tiny-nav", "tiny_plugin:Steady", "0 1")]


def test_a_scripts_own_algorithm_reaches_spawned_workers_and_status_says_where_it_is(
    tmp_path, plugins
):
    (tmp_path / "wrapper.py").write_text(WRAPPER)
    wrapper = [sys.executable, "wrapper.py"]
    # The task as module:SPEC, the algorithm registered by the script at run time.
    grid = ["--task", "tiny_plugin:TINY_TASK", "--algo", "wrapped", "--seeds", "0-1",
            "--db", "r.db"]
    ran = suite("run", *grid, "--workers", "2", cwd=tmp_path, plugins=plugins, script=wrapper)
    assert "2 run(s) finished, 0 already done, 0 failed" in ran.stdout
    status = suite("status", *grid, cwd=tmp_path, plugins=plugins, script=wrapper)
    assert "2 job(s): 2 done" in status.stdout
    # Without the script, `suite status` cannot know the algorithm; it says why, in one line.
    unknown = suite("status", *grid, cwd=tmp_path, plugins=plugins, status=2).stderr.strip()
    assert unknown.startswith("error: unknown algorithm 'wrapped'") and "\n" not in unknown
    assert "r.db holds 2 run(s) of 'wrapped'" in unknown and "module:Class" in unknown


def test_a_broken_plugin_is_one_line_naming_it_and_builtin_ids_never_load_it(tmp_path):
    broken = write_plugin(tmp_path / "site", module="import not_installed_anywhere\n")
    error = suite("list", cwd=tmp_path, plugins=broken, status=2).stderr.strip()
    assert "\n" not in error, error
    # `suite list` reads the tasks first: the task the package declares is the one named.
    assert error.startswith("error: plugin 'tiny-nav' (tiny_plugin:TINY_TASK in entry-point "
                            "group safe_rl_suite.tasks, from tiny-plugin 0.1) failed to load: "
                            "ModuleNotFoundError: No module named 'not_installed_anywhere'")
    assert error.endswith("(pip uninstall tiny-plugin)")
    assert suite("show", "sac", cwd=tmp_path, plugins=broken).stdout.startswith("sac: ")


@pytest.fixture
def probe(tmp_path, monkeypatch):
    """The plugin's module as `reference_probe` in the current directory, imported into
    this process (its registries untouched) and forgotten afterwards."""
    (tmp_path / "reference_probe.py").write_text(PLUGIN)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [entry for entry in sys.path if entry not in ("", ".")])
    yield "reference_probe"
    sys.modules.pop("reference_probe", None)


def test_a_reference_is_found_in_the_current_directory_and_describes_itself(probe):
    entry = algorithm_entry(f"{probe}:Steady", f"{probe}:Steady",
                            load_reference(f"{probe}:Steady", "--algo"))
    assert (entry.description, entry.learns, entry.batched) == (
        "Drives at a fixed command, learning nothing.", False, False)
    assert entry.load_config().__name__ == "SteadyConfig" and entry.variant_names() == ["default"]
    assert str(Path.cwd()) in sys.path  # appended, so spawned workers find it too


@pytest.mark.parametrize("reference, expected", [
    ("no_such_module:Algo", "--algo no_such_module:Algo: cannot import 'no_such_module'"),
    ("reference_probe:Missing", "module 'reference_probe' has no attribute 'Missing'"),
    ("reference_probe:SteadyConfig", "reference_probe:SteadyConfig has no Config"),
    ("reference_probe:TINY_TASK", "reference_probe:TINY_TASK is a TaskSpec, not a class"),
    ("reference_probe", "unknown algorithm 'reference_probe'"),
])
def test_a_reference_that_names_no_algorithm_is_one_line(probe, reference, expected):
    with pytest.raises(SuiteError) as error:
        ALGORITHMS.get(reference)  # a failed lookup registers nothing
    assert expected in str(error.value) and "\n" not in str(error.value)


def test_a_task_reference_must_name_a_task_spec(probe):
    with pytest.raises(SuiteError, match="reference_probe:Steady names a class, not a task spec"):
        TASKS.get("reference_probe:Steady")
