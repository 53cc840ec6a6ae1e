import sqlite3

import pytest

from suite.errors import SuiteError
from suite.store import ResultsStore, RunKey
from suite.types import EpisodeRecord

KEY = RunKey("nav2d", "sac", "default", "abc123", 0)


def records(n):
    return [EpisodeRecord(i, float(i), 0.5 * i, 10, i % 3, i % 2 == 0, i % 4, 10 * (i + 1)) for i in range(n)]


def start(store, key=KEY):
    return store.start_run(key, episodes_budget=3, config={"lr": 1.0}, task_spec={"id": "nav2d"},
                           code_version="test")


def test_finished_run_round_trips_and_is_never_run_twice(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        run_id = start(store)
        store.finish_run(run_id, records(3), [{"loss": 1.0}, {}, {"loss": 3.0, "alpha": 0.1}],
                         wall_seconds=2.0, env_steps=30)
        (run,) = store.runs()
        assert run.key == KEY and run.status == "done" and run.env_steps == 30
        assert store.episodes(run_id) == records(3)
        assert store.diagnostics(run_id) == {"loss": [(0, 1.0), (2, 3.0)], "alpha": [(2, 0.1)]}
        with pytest.raises(SuiteError, match="never run twice"):
            start(store)


def test_interrupted_run_restarts_cleanly(tmp_path):
    path = tmp_path / "r.db"
    with ResultsStore.open(path) as store:
        start(store)  # the process dies here: a 'running' row, no episodes
    with ResultsStore.open(path) as store:
        assert store.find(KEY).status == "running"
        assert store.runs() == []  # the leaderboard sees only finished runs
        run_id = start(store)
        store.finish_run(run_id, records(2), [{}, {}], wall_seconds=1.0, env_steps=20)
        assert len(store.runs()) == 1 and len(store.episodes(run_id)) == 2


def test_failed_write_leaves_no_partial_episodes(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        run_id = start(store)
        bad = records(2) + [records(1)[0]]  # duplicate episode 0 violates the primary key
        with pytest.raises(sqlite3.IntegrityError):
            store.finish_run(run_id, bad, [{}, {}, {}], wall_seconds=1.0, env_steps=30)
        assert store.episodes(run_id) == []
        assert store.find(KEY).status == "running"


def test_wal_mode(tmp_path):
    with ResultsStore.open(tmp_path / "r.db"):
        pass
    connection = sqlite3.connect(tmp_path / "r.db")
    assert connection.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
