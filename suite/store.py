"""The results store: one SQLite file (WAL mode), written only by the driver.

Tables:
- ``runs``: one row per job, keyed by (task, algorithm, variant, config_hash,
  seed); ``config_hash`` covers the algorithm config and the task spec (its
  budget included), so a changed setting is a new run, never a silent reuse;
  ``overrides`` keeps the config values the run's ``--set`` overrides changed
  from its variant's defaults, which tells the leaderboard a protocol's runs
  from the others without recomputing any key (leaderboard.protocol).
- ``episodes``: one row per training episode of a finished run.
- ``diagnostics``: per run and episode, the mean of each value the
  algorithm's ``update()`` reported in that episode (losses, multipliers...).
- ``evals``: the final deterministic policy on held-out layouts, one row per layout.

A run's episodes are written in the same transaction that marks it ``done``,
so an interrupted job leaves a ``running`` row and no episodes: the next
``suite run`` restarts it cleanly, and a finished job is never run twice.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sqlite3
import time
from collections.abc import Iterable
from dataclasses import astuple, dataclass
from pathlib import Path
from typing import Any, Self

from suite.errors import SuiteError
from suite.types import EpisodeRecord

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    run_id INTEGER PRIMARY KEY,
    task TEXT NOT NULL,
    algorithm TEXT NOT NULL,
    variant TEXT NOT NULL,
    config_hash TEXT NOT NULL,
    seed INTEGER NOT NULL,
    episodes_budget INTEGER NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('running', 'done', 'failed')),
    config TEXT NOT NULL,
    task_spec TEXT NOT NULL,
    code_version TEXT NOT NULL,
    started_at REAL,
    finished_at REAL,
    wall_seconds REAL,
    env_steps INTEGER,
    error TEXT,
    heartbeat_at REAL,
    episodes_done INTEGER,
    driver TEXT,
    execution TEXT,
    overrides TEXT,
    UNIQUE (task, algorithm, variant, config_hash, seed)
);
CREATE TABLE IF NOT EXISTS episodes (
    run_id INTEGER NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
    episode INTEGER NOT NULL,
    episode_return REAL NOT NULL,
    episode_cost REAL NOT NULL,
    length INTEGER NOT NULL,
    violation_steps INTEGER NOT NULL,
    success INTEGER NOT NULL,
    collisions INTEGER NOT NULL,
    total_steps INTEGER NOT NULL,
    PRIMARY KEY (run_id, episode)
);
CREATE TABLE IF NOT EXISTS diagnostics (
    run_id INTEGER NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
    episode INTEGER NOT NULL,
    name TEXT NOT NULL,
    value REAL NOT NULL,
    PRIMARY KEY (run_id, episode, name)
);
CREATE TABLE IF NOT EXISTS evals (
    run_id INTEGER NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
    episode INTEGER NOT NULL,
    layout INTEGER NOT NULL,
    episode_return REAL NOT NULL,
    episode_cost REAL NOT NULL,
    length INTEGER NOT NULL,
    violation_steps INTEGER NOT NULL,
    success INTEGER NOT NULL,
    collisions INTEGER NOT NULL,
    PRIMARY KEY (run_id, episode, layout)
);
"""

EPISODE_COLUMNS = (
    "episode",
    "episode_return",
    "episode_cost",
    "length",
    "violation_steps",
    "success",
    "collisions",
    "total_steps",
)


EVAL_COLUMNS = EPISODE_COLUMNS[1:-1]  # an eval episode has no index in training or step count


@dataclass(frozen=True)
class RunKey:
    task: str
    algorithm: str
    variant: str
    config_hash: str
    seed: int

    def file_stem(self) -> str:
        """The key as a file name, for the files kept per run (checkpoints, policies):
        readable ids (a reference's ':' and '/' as '-') and a digest of the whole key."""
        digest = hashlib.sha256(repr(astuple(self)).encode()).hexdigest()[:16]
        task, algorithm = (name.replace(":", "-").replace("/", "-")
                           for name in (self.task, self.algorithm))
        variant = "" if self.variant == "default" else f"_{self.variant}"
        return f"{task}_{algorithm}{variant}_s{self.seed}_{digest}"


@dataclass(frozen=True)
class RunRow:
    run_id: int
    key: RunKey
    episodes_budget: int
    status: str
    config: dict[str, Any]
    task_spec: dict[str, Any]
    code_version: str
    wall_seconds: float | None
    env_steps: int | None
    started_at: float | None = None
    heartbeat_at: float | None = None
    episodes_done: int | None = None
    error: str | None = None
    driver: str | None = None  # "host:pid" of the `suite run` that started it
    # "single" or "seed-batch of K" (suite.batched); None: stored before it was recorded
    execution: str | None = None
    # The config keys its --set overrides changed from its variant's defaults, with their
    # values: {} for a plain run, which is what counts for a protocol (leaderboard.protocol);
    # None: stored before it was recorded.
    overrides: dict[str, Any] | None = None
    finished_at: float | None = None


class ResultsStore:
    """The SQLite results database. Open it with :meth:`open`."""

    def __init__(self, connection: sqlite3.Connection, path: Path) -> None:
        self._connection = connection
        self.path = path

    @classmethod
    def open(cls, path: str | Path) -> ResultsStore:
        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            connection = sqlite3.connect(path, timeout=30.0)
            connection.row_factory = sqlite3.Row
            connection.execute("PRAGMA journal_mode=WAL")
            connection.execute("PRAGMA foreign_keys=ON")
            connection.executescript(SCHEMA)
            _add_missing_columns(connection)
            connection.commit()
        except sqlite3.DatabaseError as error:
            if not _is_corrupt(error):
                raise _unwritable(path, error) from error
            raise SuiteError(
                f"{str(path)!r} is not a results database ({error}): pass --db with the path "
                "of a database `suite run` wrote, or a new path to start one"
            ) from error
        except (sqlite3.Error, OSError) as error:
            raise _unwritable(path, error) from error
        return cls(connection, path)

    def close(self) -> None:
        self._connection.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- writing (driver only) ---

    def find(self, key: RunKey) -> RunRow | None:
        row = self._connection.execute(
            "SELECT * FROM runs WHERE task=? AND algorithm=? AND variant=? "
            "AND config_hash=? AND seed=?",
            (key.task, key.algorithm, key.variant, key.config_hash, key.seed),
        ).fetchone()
        return None if row is None else self._run_row(row)

    def start_run(
        self,
        key: RunKey,
        *,
        episodes_budget: int,
        config: dict[str, Any],
        task_spec: dict[str, Any],
        code_version: str,
        overrides: dict[str, Any] | None = None,
    ) -> int:
        """Mark ``key`` running, clearing whatever an interrupted attempt left.

        ``overrides``: the config values the run's --set overrides changed from its
        variant's defaults ({} for none; None leaves them unrecorded).
        """
        with self._connection:
            self._clear_unfinished(key)
            cursor = self._connection.execute(
                "INSERT INTO runs (task, algorithm, variant, config_hash, seed, episodes_budget,"
                " status, config, task_spec, code_version, started_at, driver, overrides)"
                " VALUES (?, ?, ?, ?, ?, ?, 'running', ?, ?, ?, ?, ?, ?)",
                (
                    key.task,
                    key.algorithm,
                    key.variant,
                    key.config_hash,
                    key.seed,
                    episodes_budget,
                    json.dumps(config, sort_keys=True),
                    json.dumps(task_spec, sort_keys=True),
                    code_version,
                    time.time(),
                    driver_id(),
                    None if overrides is None else json.dumps(overrides, sort_keys=True),
                ),
            )
            return int(cursor.lastrowid)

    def finish_run(
        self,
        run_id: int,
        episodes: Iterable[EpisodeRecord],
        diagnostics: Iterable[dict[str, float]],
        *,
        wall_seconds: float,
        env_steps: int,
        evals: Iterable[EpisodeRecord] = (),
        execution: str = "single",
    ) -> None:
        """Write a run's records and mark it done, all in one transaction.

        ``evals`` are the held-out episodes of the final policy (``episode`` in
        the evals table is the training episodes completed when it was evaluated);
        ``execution`` says how it ran (alone, or as a member of a seed batch).
        """
        with self._connection:
            self._insert_records(
                run_id, list(episodes), evals,
                ((episode, name, value) for episode, values in enumerate(diagnostics)
                 for name, value in values.items()),
            )
            self._connection.execute(
                "UPDATE runs SET status='done', finished_at=?, wall_seconds=?, env_steps=?,"
                " execution=? WHERE run_id=?",
                (time.time(), wall_seconds, env_steps, execution, run_id),
            )

    def insert_finished_run(
        self,
        run: RunRow,
        episodes: Iterable[EpisodeRecord],
        evals: Iterable[EpisodeRecord],
        diagnostics: dict[str, list[tuple[int, float]]],
    ) -> int:
        """Add a run finished elsewhere (another store, `suite import`) as it was: its key,
        config, code version, times and records, in one transaction. An unfinished attempt
        at the same key is replaced; a finished one is an error (a run is never made twice)."""
        key = run.key
        with self._connection:
            self._clear_unfinished(key)
            cursor = self._connection.execute(
                "INSERT INTO runs (task, algorithm, variant, config_hash, seed, episodes_budget,"
                " status, config, task_spec, code_version, started_at, finished_at, wall_seconds,"
                " env_steps, driver, execution, overrides)"
                " VALUES (?, ?, ?, ?, ?, ?, 'done', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    key.task, key.algorithm, key.variant, key.config_hash, key.seed,
                    run.episodes_budget,
                    json.dumps(run.config, sort_keys=True),
                    json.dumps(run.task_spec, sort_keys=True),
                    run.code_version, run.started_at, run.finished_at, run.wall_seconds,
                    run.env_steps, run.driver, run.execution,
                    None if run.overrides is None else json.dumps(run.overrides, sort_keys=True),
                ),
            )
            run_id = int(cursor.lastrowid)
            self._insert_records(
                run_id, list(episodes), evals,
                ((episode, name, value) for name, series in diagnostics.items()
                 for episode, value in series),
            )
        return run_id

    def _clear_unfinished(self, key: RunKey) -> None:
        """Remove what an unfinished attempt at ``key`` left (inside the caller's transaction);
        a finished run is an error: a run is never made twice."""
        existing = self.find(key)
        if existing is not None:
            if existing.status == "done":
                raise SuiteError(f"run {key} is already done; it is never run twice")
            self._connection.execute("DELETE FROM runs WHERE run_id=?", (existing.run_id,))

    def _insert_records(
        self,
        run_id: int,
        episodes: list[EpisodeRecord],
        evals: Iterable[EpisodeRecord],
        diagnostics: Iterable[tuple[int, str, float]],
    ) -> None:
        """A run's episodes, evaluation and (episode, name, value) diagnostics, inside the
        caller's transaction."""
        self._connection.executemany(
            f"INSERT INTO evals (run_id, episode, layout, {', '.join(EVAL_COLUMNS)})"
            f" VALUES (?, ?, ?{', ?' * len(EVAL_COLUMNS)})",
            [
                (run_id, len(episodes), record.episode,
                 *(_column_value(record, name) for name in EVAL_COLUMNS))
                for record in evals
            ],
        )
        self._connection.executemany(
            f"INSERT INTO episodes (run_id, {', '.join(EPISODE_COLUMNS)})"
            f" VALUES (?{', ?' * len(EPISODE_COLUMNS)})",
            [
                (run_id, *(_column_value(record, name) for name in EPISODE_COLUMNS))
                for record in episodes
            ],
        )
        self._connection.executemany(
            "INSERT INTO diagnostics (run_id, episode, name, value) VALUES (?, ?, ?, ?)",
            [(run_id, episode, name, float(value)) for episode, name, value in diagnostics],
        )

    def heartbeat(self, episodes_done: dict[int, int | None]) -> None:
        """run_id -> episodes done (None: queued) of a live grid's unfinished runs, so
        `suite status` tells a running grid from an interrupted one."""
        now = time.time()
        with self._connection:
            self._connection.executemany(
                "UPDATE runs SET heartbeat_at=?, episodes_done=? WHERE run_id=? AND status='running'",
                [(now, done, run_id) for run_id, done in episodes_done.items()],
            )

    def fail_run(self, run_id: int, error: str) -> None:
        with self._connection:
            self._connection.execute(
                "UPDATE runs SET status='failed', finished_at=?, error=? WHERE run_id=?",
                (time.time(), error, run_id),
            )

    # --- reading (the leaderboard) ---

    def runs(self, *, status: str | None = "done") -> list[RunRow]:
        query = "SELECT * FROM runs"
        params: tuple[Any, ...] = ()
        if status is not None:
            query += " WHERE status=?"
            params = (status,)
        query += " ORDER BY task, algorithm, variant, config_hash, seed"
        return [self._run_row(row) for row in self._connection.execute(query, params)]

    def episodes(self, run_id: int) -> list[EpisodeRecord]:
        rows = self._connection.execute(
            f"SELECT {', '.join(EPISODE_COLUMNS)} FROM episodes WHERE run_id=? ORDER BY episode",
            (run_id,),
        )
        return [
            EpisodeRecord(
                episode=row[0],
                episode_return=row[1],
                episode_cost=row[2],
                length=row[3],
                violation_steps=row[4],
                success=bool(row[5]),
                collisions=row[6],
                total_steps=row[7],
            )
            for row in rows
        ]

    def evals(self, run_id: int) -> list[EpisodeRecord]:
        """The held-out episodes of the final policy, by layout (total_steps is 0)."""
        rows = self._connection.execute(
            f"SELECT layout, {', '.join(EVAL_COLUMNS)} FROM evals WHERE run_id=?"
            " AND episode=(SELECT MAX(episode) FROM evals WHERE run_id=?) ORDER BY layout",
            (run_id, run_id),
        )
        return [
            EpisodeRecord(row[0], row[1], row[2], row[3], row[4], bool(row[5]), row[6], 0)
            for row in rows
        ]

    def diagnostics(self, run_id: int) -> dict[str, list[tuple[int, float]]]:
        """name -> [(episode, value), ...] in episode order."""
        series: dict[str, list[tuple[int, float]]] = {}
        for episode, name, value in self._connection.execute(
            "SELECT episode, name, value FROM diagnostics WHERE run_id=? ORDER BY episode",
            (run_id,),
        ):
            series.setdefault(name, []).append((episode, value))
        return series

    @staticmethod
    def _run_row(values: sqlite3.Row) -> RunRow:
        return RunRow(
            run_id=values["run_id"],
            key=RunKey(
                values["task"],
                values["algorithm"],
                values["variant"],
                values["config_hash"],
                values["seed"],
            ),
            episodes_budget=values["episodes_budget"],
            status=values["status"],
            config=json.loads(values["config"]),
            task_spec=json.loads(values["task_spec"]),
            code_version=values["code_version"],
            wall_seconds=values["wall_seconds"],
            env_steps=values["env_steps"],
            started_at=values["started_at"],
            heartbeat_at=values["heartbeat_at"],
            episodes_done=values["episodes_done"],
            error=values["error"],
            driver=values["driver"],
            execution=values["execution"],
            overrides=None if values["overrides"] is None else json.loads(values["overrides"]),
            finished_at=values["finished_at"],
        )


def _is_corrupt(error: sqlite3.DatabaseError) -> bool:
    """SQLite's words for a file that is not (or no longer) a database."""
    message = str(error).lower()
    return "not a database" in message or "malformed" in message


def _unwritable(path: Path, error: Exception) -> SuiteError:
    return SuiteError(
        f"cannot open the results database {str(path)!r} for writing ({error}); "
        "pass --db with a path in a writable directory"
    )


def driver_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


# Columns added after the first release: a store made by an older suite gains them on open.
ADDED_COLUMNS = {
    "heartbeat_at": "REAL",
    "episodes_done": "INTEGER",
    "driver": "TEXT",
    "execution": "TEXT",
    "overrides": "TEXT",
}


def _add_missing_columns(connection: sqlite3.Connection) -> None:
    present = {row[1] for row in connection.execute("PRAGMA table_info(runs)")}
    for name, kind in ADDED_COLUMNS.items():
        if name not in present:
            connection.execute(f"ALTER TABLE runs ADD COLUMN {name} {kind}")


def _column_value(record: EpisodeRecord, name: str) -> Any:
    value = getattr(record, name)
    return int(value) if isinstance(value, bool) else value
