"""Grids under faults: killed with SIGKILL part-way and started again, a grid finishes
only what is missing, with exactly one row per job and nothing finished run twice; a
job that raises is recorded with its traceback and the others complete."""

import os
import signal
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest

from algos.random_policy import RandomPolicy
from suite.cli import main
from suite.driver import run_jobs
from suite.executors import LocalExecutor
from suite.progress import RunProgress
from suite.registry import ALGORITHMS, register_algorithm
from suite.runner import Job, execute, resolve
from suite.status import job_statuses
from suite.store import ResultsStore
from tests.tiny import TINY

SEEDS = "0-3"
EPISODES = 4
# Tiny SAC (tests/tiny.py, TINY["sac"]) through the CLI: each job takes a few seconds.
GRID = ["run", "--task", "nav2d", "--algo", "sac", "--seeds", SEEDS, "--episodes", str(EPISODES),
        "--set", "warmup_steps=64", "--set", "batch_size=32", "--set", "actor_hidden=[16]",
        "--set", "critic_hidden=[16]", "--checkpoint-every", "1", "--workers", "2",
        # One job per unit, so runs finish one at a time and the kill can land between
        # them (seed batches finish together; their resume: tests/suite/test_seed_batch_runner.py).
        "--seed-batch", "1"]


# `suite` as a user starts it (it listens to SIGINT even where a shell's background job,
# which CI may be, inherits SIGINT ignored: the last test below).
SUITE = [sys.executable, "-m", "suite.cli"]


def _start(command: list[str]) -> subprocess.Popen:
    """The grid in its own session, so a signal to its group reaches the pool's workers."""
    return subprocess.Popen(
        command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )


def _kill(process: subprocess.Popen) -> None:
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:  # it had already ended
        pass
    process.wait()


def _done_runs(db) -> dict[int, float]:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as connection:
            rows = connection.execute("SELECT run_id, finished_at FROM runs WHERE status='done'")
            return dict(rows.fetchall())
    except sqlite3.OperationalError:  # not created yet
        return {}


@pytest.mark.parametrize("signal_number", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_killed_grid_rerun_finishes_only_what_is_missing(tmp_path, signal_number):
    """SIGKILL: a crash or an OOM kill; SIGINT: Ctrl-C, sent to the whole process group
    as a terminal does."""
    db = tmp_path / "grid.db"
    command = [*SUITE, *GRID, "--db", str(db)]
    process = _start(command)
    try:
        deadline = time.monotonic() + 240
        while not _done_runs(db) and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.1)
        finished_before_kill = _done_runs(db)
        if signal_number == signal.SIGINT:
            os.killpg(process.pid, signal.SIGINT)
            assert process.wait(timeout=60) == 130  # it said how to resume, and left
    finally:
        _kill(process)
    assert 1 <= len(finished_before_kill) < 4, "the grid must be killed part-way"

    assert main([*GRID, "--db", str(db)]) == 0  # started again

    with ResultsStore.open(db) as store:
        runs = store.runs(status=None)
        assert sorted(run.key.seed for run in runs) == [0, 1, 2, 3]  # one row per job
        assert all(run.status == "done" for run in runs)
        for run in runs:
            assert [record.episode for record in store.episodes(run.run_id)] == list(
                range(EPISODES)
            )
    # The runs finished before the kill were kept, not run again.
    after = _done_runs(db)
    assert {run_id: after[run_id] for run_id in finished_before_kill} == finished_before_kill
    # No checkpoint is left behind once every run is stored.
    assert not list((tmp_path / "grid.db.checkpoints").glob("*.pt"))


def test_a_resumed_grid_job_matches_the_uninterrupted_job(tmp_path):
    """A job killed after its checkpoint resumes from it inside a grid run."""
    db = tmp_path / "grid.db"
    argv = [*GRID[:6], "0", *GRID[7:], "--db", str(db)]  # one seed
    job = resolve(Job("nav2d", "sac", 0, episodes=EPISODES, overrides=TINY["sac"]))
    command = [*SUITE, *argv]
    process = _start(command)
    checkpoint_summary = None
    try:
        deadline = time.monotonic() + 240
        directory = tmp_path / "grid.db.checkpoints"
        while time.monotonic() < deadline and process.poll() is None:
            summaries = list(directory.glob("*.json"))
            if summaries:
                checkpoint_summary = summaries[0]
                break
            time.sleep(0.05)
    finally:
        _kill(process)
    assert checkpoint_summary is not None, "the job never checkpointed before it ended"
    with ResultsStore.open(db) as store:
        (status,) = job_statuses([job], store, str(tmp_path / "grid.db.checkpoints"))
        assert status.state == "interrupted" and status.checkpoint_episodes >= 1
    assert main(argv) == 0
    with ResultsStore.open(db) as store:
        (run,) = store.runs()
        assert store.episodes(run.run_id) == execute(job.job).episodes


class CrashingPolicy(RandomPolicy):
    """A bug: raises in its update after 10 steps."""

    steps = 0

    def update(self):
        self.steps += 1
        if self.steps > 10:
            raise RuntimeError("a bug in the update")
        return {}


if "crashing-policy" not in ALGORITHMS.ids():
    register_algorithm("crashing-policy", "tests.suite.test_grid_faults:CrashingPolicy",
                       description="test only")


def test_a_failing_job_is_recorded_with_its_traceback_and_the_rest_complete(tmp_path):
    jobs = [Job("nav2d", "crashing-policy", 0, episodes=2),
            Job("nav2d", "random", 0, episodes=2), Job("nav2d", "random", 1, episodes=2)]
    with ResultsStore.open(tmp_path / "r.db") as store:
        with RunProgress() as progress:
            summary = run_jobs([resolve(job) for job in jobs], store, LocalExecutor(1), progress)
        assert [job.algorithm for job, _ in summary.failed] == ["crashing-policy"]
        assert len(summary.finished) == 2
        (failed,) = store.runs(status="failed")
        assert "RuntimeError: a bug in the update" in failed.error
        assert "in update" in failed.error and "Traceback" in failed.error
        statuses = job_statuses([resolve(job) for job in jobs], store)
        assert [status.state for status in statuses] == ["failed", "done", "done"]
        assert statuses[0].error == "RuntimeError: a bug in the update"
        # Run again: the failed job is retried (and fails again), the done ones are not.
        with RunProgress() as progress:
            again = run_jobs([resolve(job) for job in jobs], store, LocalExecutor(1), progress)
        assert len(again.skipped) == 2 and len(again.failed) == 1
        assert len(store.runs(status=None)) == 3
    assert np.isfinite(failed.started_at)


def test_a_grid_started_with_sigint_ignored_still_stops_on_sigint(tmp_path):
    """As a shell's background job starts: SIGINT ignored. `suite run` listens again."""
    db = tmp_path / "r.db"
    grid = [sys.executable, "-m", "suite.cli", "run", "--task", "nav2d", "--algo", "random",
            "--seeds", "0", "--episodes", "100000", "--workers", "1", "--db", str(db)]
    # `trap "" INT` is what a shell does for a background job: the exec'd grid inherits it.
    command = ["sh", "-c", 'trap "" INT; exec "$@"', "sh", *grid]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not _running(db):
            time.sleep(0.2)
        assert _running(db), "the run never started"
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 130
        assert "interrupted: finished runs are saved in" in process.stderr.read()
    finally:
        _kill(process)


def _running(db) -> bool:
    try:
        with sqlite3.connect(db) as connection:
            return bool(connection.execute("SELECT 1 FROM runs WHERE status='running'").fetchall())
    except sqlite3.Error:
        return False


def test_a_done_runs_leftover_checkpoint_is_removed_when_the_grid_runs_again(tmp_path):
    """A kill between storing a run and removing its checkpoint leaves the file; the next
    `suite run` skips the done run and removes it."""
    from suite.checkpoints import CheckpointDir, default_checkpoint_dir

    db = tmp_path / "grid.db"
    assert main([*GRID, "--db", str(db)]) == 0
    with ResultsStore.open(db) as store:
        key = store.runs(status="done")[0].key
    leftover = CheckpointDir(default_checkpoint_dir(db)).path(key)
    leftover.parent.mkdir(parents=True, exist_ok=True)
    leftover.write_bytes(b"left by a kill")
    assert main([*GRID, "--db", str(db)]) == 0
    assert not leftover.exists()
