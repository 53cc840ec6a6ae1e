"""A board's records: the data it is built from, in one compact file beside it.

Every board folder holds ``records.db.xz`` next to its ``leaderboard.md``, so the
folder is self-contained and the board can be rebuilt from it exactly
(``suite leaderboard --records DIR``; docs/data-format.md describes the file). It
is an xz-compressed SQLite database whose tables carry the results store's names
and columns (``suite.store``), holding only the board's runs:

- ``runs``: one row per run the board shows (for a protocol board, the runs that
  count for the protocol; a fixed entry's run once, though it is shown at every
  budget), every column of the store's except the two that only describe a live
  unfinished run (``heartbeat_at``, ``episodes_done``, left empty);
- ``episodes``: every training episode of those runs;
- ``evals``: their held-out evaluation, the one the store keeps per run;
- ``diagnostics``: of the values the algorithms reported per episode, only those
  the board reads: the names of the training-diagnostics figures
  (``leaderboard.diagnostics.FAMILIES``) and the multiplier's (``lam``,
  ``lam_at_clip``, for the lam_* columns). The others (entropy, q_mean, the
  CVPO dual's internals, ...) stay in the results store: no table or figure
  shows them, and with them a CVPO run's records would be nearly 4 times larger;
- ``records_meta``: the format and its version, and which board the records were
  written for (kind, protocol, tasks, budget, reference), as JSON values.

Reading checks the xz container (its CRC catches a damaged or truncated file) and
the format version, then decompresses into a temporary folder and opens that
copy as an ordinary :class:`~suite.store.ResultsStore`: the board is built from
it by the very code that built it from the store, so it comes out the same,
byte for byte. The committed file is never written to.

Why SQLite and xz: the file is the store's own data model, readable with the
``sqlite3`` module or command line after ``xz -d`` (nothing of the suite is
needed), and xz is in Python's standard library. The values are float64 with
full-entropy mantissas (about 6 of their 8 bytes survive compression), which
sets the size: a column layout with byte shuffling (what Parquet or HDF5 would
do) measured 25-30% smaller on the same runs, not enough to give up a file any
SQLite client opens. Diagnostics are stored name by name (``WITHOUT ROWID``,
keyed by name, run, episode) because like values side by side compress best; an
index by run is added to the temporary copy, never stored.

The file is deterministic: the same runs give the same bytes (with the same
SQLite and liblzma), so a board rebuilt in place leaves its records unchanged.
"""

from __future__ import annotations

import json
import lzma
import math
import os
import shutil
import sqlite3
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager, closing, contextmanager
from dataclasses import dataclass
from pathlib import Path

from leaderboard.aggregate import LeaderboardRow, RunScore
from leaderboard.boards import ALL_RUNS, PROTOCOL
from leaderboard.diagnostics import FAMILIES
from suite.errors import SuiteError
from suite.store import EPISODE_COLUMNS, EVAL_COLUMNS, ResultsStore, RunKey

RECORDS_FILE = "records.db.xz"
FORMAT = "safe-rl-suite board records"
FORMAT_VERSION = 1  # raise on any change a reader of the old version would misread
XZ_MAGIC = b"\xfd7zXZ\x00"
# Measured on the budget grid's runs: 1 KiB pages compress 3-4% better than 4 KiB,
# and presets above 6 gain nothing on these files while taking twice as long.
PAGE_SIZE = 1024
XZ_PRESET = 6
# What suite.metrics.multiplier_metrics reads: the board's lam_* columns.
MULTIPLIER_DIAGNOSTICS = ("lam", "lam_at_clip")

RUN_COLUMNS = (
    "run_id", "task", "algorithm", "variant", "config_hash", "seed", "episodes_budget",
    "status", "config", "task_spec", "code_version", "started_at", "finished_at",
    "wall_seconds", "env_steps", "error", "heartbeat_at", "episodes_done", "driver",
    "execution", "overrides",
)

SCHEMA = """
CREATE TABLE records_meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE runs (
    run_id INTEGER PRIMARY KEY,
    task TEXT NOT NULL,
    algorithm TEXT NOT NULL,
    variant TEXT NOT NULL,
    config_hash TEXT NOT NULL,
    seed INTEGER NOT NULL,
    episodes_budget INTEGER NOT NULL,
    status TEXT NOT NULL,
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
CREATE TABLE episodes (
    run_id INTEGER NOT NULL,
    episode INTEGER NOT NULL,
    episode_return REAL NOT NULL,
    episode_cost REAL NOT NULL,
    length INTEGER NOT NULL,
    violation_steps INTEGER NOT NULL,
    success INTEGER NOT NULL,
    collisions INTEGER NOT NULL,
    total_steps INTEGER NOT NULL,
    PRIMARY KEY (run_id, episode)
) WITHOUT ROWID;
CREATE TABLE evals (
    run_id INTEGER NOT NULL,
    episode INTEGER NOT NULL,
    layout INTEGER NOT NULL,
    episode_return REAL NOT NULL,
    episode_cost REAL NOT NULL,
    length INTEGER NOT NULL,
    violation_steps INTEGER NOT NULL,
    success INTEGER NOT NULL,
    collisions INTEGER NOT NULL,
    PRIMARY KEY (run_id, episode, layout)
) WITHOUT ROWID;
CREATE TABLE diagnostics (
    run_id INTEGER NOT NULL,
    episode INTEGER NOT NULL,
    name TEXT NOT NULL,
    value REAL NOT NULL,
    PRIMARY KEY (name, run_id, episode)
) WITHOUT ROWID;
"""
# Added to the temporary copy a board is built from, so that ResultsStore.diagnostics
# (one run's, by episode) does not scan the table; not stored, it would only add bytes.
READ_INDEX = "CREATE INDEX IF NOT EXISTS diagnostics_by_run ON diagnostics (run_id, episode)"


@dataclass(frozen=True)
class BoardSelection:
    """Which board the records were written for: how to build it again from them."""

    kind: str  # leaderboard.boards.ALL_RUNS or PROTOCOL
    protocol: str | None = None  # a protocol board's id
    tasks: tuple[str, ...] | None = None  # an all-runs board's --task (None: every task)
    cost_limit: float | None = None  # --cost-limit: only the rows held to this budget
    reference: str | None = None  # an all-runs board's reference row ('ds-ahp-sac')

    def meta(self) -> dict[str, object]:
        return {
            "board": self.kind,
            "protocol": self.protocol,
            "tasks": None if self.tasks is None else list(self.tasks),
            "cost_limit": self.cost_limit,
            "reference": self.reference,
        }

    @classmethod
    def from_meta(cls, meta: dict) -> BoardSelection:
        """The selection ``meta()`` wrote; a KeyError, TypeError or ValueError if malformed."""
        tasks, cost_limit = meta.get("tasks"), meta.get("cost_limit")
        protocol, reference = meta.get("protocol"), meta.get("reference")
        if not all(value is None or isinstance(value, str) for value in (protocol, reference)):
            raise TypeError("protocol and reference are text")
        return cls(
            kind=str(meta["board"]),
            protocol=protocol,
            tasks=None if tasks is None else tuple(str(task) for task in tasks),
            cost_limit=None if cost_limit is None else float(cost_limit),
            reference=reference,
        )


@dataclass(frozen=True)
class Records:
    """Opened records: a store on a temporary copy, and the board they were written for."""

    path: Path
    store: ResultsStore
    selection: BoardSelection
    version: int


def board_diagnostic(name: str) -> bool:
    """Whether the board reads a diagnostic of this name (a figure panel or a lam_* column)."""
    return name in MULTIPLIER_DIAGNOSTICS or any(pattern.match(name) for _, pattern in FAMILIES)


def board_runs(rows: Sequence[LeaderboardRow]) -> list[RunScore]:
    """The runs a board shows, each once, in the board's order (a fixed entry's run is in
    the rows of every budget; it is one run)."""
    seen: set[RunKey] = set()
    runs = []
    for row in rows:
        for score in row.runs:
            if score.run.key not in seen:
                seen.add(score.run.key)
                runs.append(score)
    return runs


def write_records(
    path: str | Path, rows: Sequence[LeaderboardRow], selection: BoardSelection
) -> Path:
    """Write the records of the runs in ``rows`` to ``path`` (replaced whole, never left
    half written). Run ids are renumbered from 1 in the board's order."""
    return write_run_records(path, board_runs(rows), selection)


def write_run_records(
    path: str | Path, runs: list[RunScore], selection: BoardSelection
) -> Path:
    """Write the records of ``runs`` to ``path`` as :func:`write_records` does, in their order."""
    path = Path(path)
    try:
        with tempfile.TemporaryDirectory(prefix="records-") as folder:
            database = Path(folder) / "records.db"
            _write_database(database, runs, selection)
            partial = path.with_name(path.name + ".partial")
            with database.open("rb") as source, lzma.open(
                partial, "wb", format=lzma.FORMAT_XZ, check=lzma.CHECK_CRC64, preset=XZ_PRESET
            ) as target:
                shutil.copyfileobj(source, target, 1 << 20)
            os.replace(partial, path)
    except OSError as error:
        raise SuiteError(
            f"cannot write the board's records {str(path)!r} ({error}); pass --out with a "
            "writable directory"
        ) from error
    return path


def _write_database(database: Path, runs: list[RunScore], selection: BoardSelection) -> None:
    connection = sqlite3.connect(database)
    try:
        connection.execute(f"PRAGMA page_size={PAGE_SIZE}")
        connection.execute("PRAGMA journal_mode=OFF")
        with connection:
            connection.executescript(SCHEMA)
            meta = {"format": FORMAT, "version": FORMAT_VERSION, "runs": len(runs)}
            meta |= selection.meta()
            connection.executemany(
                "INSERT INTO records_meta (key, value) VALUES (?, ?)",
                [(key, json.dumps(value, sort_keys=True)) for key, value in sorted(meta.items())],
            )
            _insert_runs(connection, runs)
        connection.execute("VACUUM")  # pages packed in key order: the same runs, the same bytes
    finally:
        connection.close()


def _insert_runs(connection: sqlite3.Connection, runs: list[RunScore]) -> None:
    connection.executemany(
        f"INSERT INTO runs ({', '.join(RUN_COLUMNS)}) VALUES ({', '.join('?' * len(RUN_COLUMNS))})",
        [_run_values(run_id, score) for run_id, score in enumerate(runs, start=1)],
    )
    connection.executemany(
        f"INSERT INTO episodes (run_id, {', '.join(EPISODE_COLUMNS)})"
        f" VALUES (?{', ?' * len(EPISODE_COLUMNS)})",
        (
            (run_id, *(_value(getattr(record, name)) for name in EPISODE_COLUMNS))
            for run_id, score in enumerate(runs, start=1)
            for record in score.episodes
        ),
    )
    # The store keeps one evaluation per run, made after its last training episode
    # (its ``episode`` column); ResultsStore.evals reads it with ``layout`` in place
    # of the episode index.
    connection.executemany(
        f"INSERT INTO evals (run_id, episode, layout, {', '.join(EVAL_COLUMNS)})"
        f" VALUES (?, ?, ?{', ?' * len(EVAL_COLUMNS)})",
        (
            (run_id, len(score.episodes), record.episode,
             *(_value(getattr(record, name)) for name in EVAL_COLUMNS))
            for run_id, score in enumerate(runs, start=1)
            for record in score.evals
        ),
    )
    names = sorted({name for score in runs for name in score.diagnostics if board_diagnostic(name)})
    connection.executemany(
        "INSERT INTO diagnostics (run_id, episode, name, value) VALUES (?, ?, ?, ?)",
        (
            (run_id, episode, name, float(value))
            for name in names
            for run_id, score in enumerate(runs, start=1)
            for episode, value in score.diagnostics.get(name, ())
        ),
    )


def _run_values(run_id: int, score: RunScore) -> tuple:
    run = score.run
    values = {
        "run_id": run_id,
        "task": run.key.task,
        "algorithm": run.key.algorithm,
        "variant": run.key.variant,
        "config_hash": run.key.config_hash,
        "seed": run.key.seed,
        "episodes_budget": run.episodes_budget,
        "status": run.status,
        "config": json.dumps(run.config, sort_keys=True),
        "task_spec": json.dumps(run.task_spec, sort_keys=True),
        "code_version": run.code_version,
        "started_at": run.started_at,
        "finished_at": run.finished_at,
        "wall_seconds": run.wall_seconds,
        "env_steps": run.env_steps,
        "error": run.error,
        "heartbeat_at": None,  # a live run's; these are finished
        "episodes_done": None,
        "driver": run.driver,
        "execution": run.execution,
        "overrides": None if run.overrides is None else json.dumps(run.overrides, sort_keys=True),
    }
    return tuple(values[name] for name in RUN_COLUMNS)


def _value(value: object) -> object:
    return int(value) if isinstance(value, bool) else value


def is_records_file(path: str | Path) -> bool:
    """Whether ``path`` is meant as board records: its name ends in .xz, or it is xz data."""
    path = Path(path)
    if path.name.endswith(".xz"):
        return True
    try:
        with path.open("rb") as file:
            return file.read(len(XZ_MAGIC)) == XZ_MAGIC
    except OSError:
        return False


def records_path(path: str | Path) -> Path:
    """A board folder's records file, or ``path`` itself where it names a file."""
    path = Path(path)
    return path / RECORDS_FILE if path.is_dir() else path


@contextmanager
def open_records(path: str | Path) -> Iterator[Records]:
    """The records at ``path`` (a file, or a board folder holding one) as a store on a
    temporary copy, removed on exit. A file that is missing, damaged, not board records,
    or of a newer format than this suite reads is one SuiteError saying what to do."""
    path = records_path(path)
    if not path.is_file():
        raise SuiteError(
            f"no board records at {str(path)!r}: pass a board folder holding {RECORDS_FILE} "
            "or the path of such a file (`suite leaderboard --out DIR` writes it)"
        )
    with tempfile.TemporaryDirectory(prefix="records-") as folder:
        database = Path(folder) / "records.db"
        _decompress(path, database)
        version, selection = _check_format(path, database)
        try:
            with closing(sqlite3.connect(database)) as connection, connection:
                connection.execute(READ_INDEX)
        except sqlite3.DatabaseError as error:
            raise _damaged(path, f"its tables: {error}") from error
        store = ResultsStore.open(database)
        try:
            yield Records(path, store, selection, version)
        finally:
            store.close()


def open_store(path: str | Path) -> AbstractContextManager[ResultsStore]:
    """A results database, or board records (a file, or a board folder holding one) read
    as one: --db takes either."""
    if Path(path).is_dir() or is_records_file(path):
        return _records_store(path)
    return ResultsStore.open(path)


@contextmanager
def _records_store(path: str | Path) -> Iterator[ResultsStore]:
    with open_records(path) as records:
        yield records.store


def _damaged(path: Path, why: str) -> SuiteError:
    return SuiteError(
        f"{str(path)!r} is not readable board records ({why}): the file is damaged or "
        f"truncated; restore it (`git checkout -- {path}` for a committed board) or write "
        "it again with `suite leaderboard ... --out DIR` from the results database"
    )


def _decompress(path: Path, database: Path) -> None:
    try:
        with lzma.open(path, "rb", format=lzma.FORMAT_XZ) as source, database.open("wb") as target:
            shutil.copyfileobj(source, target, 1 << 20)
    except lzma.LZMAError as error:
        raise _damaged(path, f"xz: {error}") from error
    except EOFError as error:
        raise _damaged(path, "xz: the file ends before its last block") from error
    except OSError as error:
        raise SuiteError(f"cannot read the board records {str(path)!r} ({error})") from error


def _check_format(path: Path, database: Path) -> tuple[int, BoardSelection]:
    try:
        with closing(sqlite3.connect(database)) as connection:
            meta = {
                key: json.loads(value)
                for key, value in connection.execute("SELECT key, value FROM records_meta")
            }
    except (sqlite3.DatabaseError, json.JSONDecodeError) as error:
        raise SuiteError(
            f"{str(path)!r} is xz data but not board records ({error}): pass a "
            f"{RECORDS_FILE} that `suite leaderboard --out DIR` wrote"
        ) from error
    version = meta.get("version")
    if meta.get("format") != FORMAT or not isinstance(version, int) or isinstance(version, bool):
        raise SuiteError(
            f"{str(path)!r} is not board records (format {meta.get('format')!r}, version "
            f"{version!r}): pass a {RECORDS_FILE} that `suite leaderboard --out DIR` wrote"
        )
    if version > FORMAT_VERSION:
        raise SuiteError(
            f"{str(path)!r} is board records of format version {version}, newer than this "
            f"suite reads (up to {FORMAT_VERSION}): update the suite (git pull, then "
            "pip install -e .) and run the command again"
        )
    if version < 1:
        raise _damaged(path, f"format version {version}")
    try:
        selection = BoardSelection.from_meta(meta)
    except (KeyError, TypeError, ValueError) as error:
        raise _damaged(path, f"its board is not recorded: {error}") from error
    if selection.kind not in (ALL_RUNS, PROTOCOL) or (
        selection.kind == PROTOCOL and not selection.protocol
    ) or (selection.cost_limit is not None and not math.isfinite(selection.cost_limit)):
        raise _damaged(path, f"an unknown board {selection.meta()}")
    return version, selection
