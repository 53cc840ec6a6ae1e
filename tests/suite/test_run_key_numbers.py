"""A run's stored numbers depend on its run key alone: not on --seed-batch, --workers,
checkpointing, or which other seeds share its batch (`suite run` end to end)."""

from __future__ import annotations

import pytest

from suite.cli import main
from suite.store import ResultsStore
from tests.tiny import TINY

# nav2d, 12 episodes of tiny SAC: learning from step 64, in every episode.
SETTINGS = [f"--set={key}={list(value) if isinstance(value, tuple) else value}"
            for key, value in TINY["sac"]]


def _seed_zero(db) -> tuple:
    with ResultsStore.open(db) as store:
        (run,) = [row for row in store.runs() if row.key.seed == 0]
        return run.execution, store.episodes(run.run_id), store.evals(run.run_id), (
            store.diagnostics(run.run_id)
        )


def _run(folder, name: str, *options: str) -> tuple:
    db = folder / f"{name}.db"
    argv = ["run", "--task", "nav2d", "--algo", "sac", "--episodes", "12", *SETTINGS,
            "--db", str(db), *options]
    assert main(argv) == 0
    return _seed_zero(db)


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    """Seed 0 by itself: one job, a batch of one, inline, no checkpoints."""
    return _run(tmp_path_factory.mktemp("alone"), "alone", "--seeds", "0", "--seed-batch", "1",
                "--workers", "1", "--checkpoint-every", "0")


@pytest.mark.parametrize(
    "name, options, execution",
    [
        ("batch of three", ["--seeds", "0-2", "--workers", "1"], "seed-batch of 3"),
        ("two workers", ["--seeds", "0-2", "--workers", "2"], "seed-batch of 2"),
        ("checkpoints every 3", ["--seeds", "0", "--seed-batch", "1", "--checkpoint-every", "3"],
         "single"),
        ("two workers, one per batch", ["--seeds", "0-1", "--workers", "2", "--seed-batch", "1"],
         "single"),
    ],
)
def test_seed_zero_is_stored_with_the_same_numbers_however_it_ran(
    alone, tmp_path, name, options, execution
):
    other = _run(tmp_path, "other", *options)
    assert (alone[0], other[0]) == ("single", execution)  # it did run another way
    assert len(alone[1]) == 12 and alone[3]  # twelve episodes, learning recorded
    assert alone[1:] == other[1:]
