"""A grid's finished runs carried between machines and sessions: `suite export` / `suite import`.

A long grid outlives the process that runs it: a session ends, a laptop sleeps, a
cluster node is reclaimed. Its checkpoints resume an interrupted run on the same
disk, but a results database is a working file (ignored by git, several hundred MB
with its checkpoints), so what moves to the next machine is its finished runs:

- ``suite export --db DB --out DIR`` writes ``DIR/part-NNNN.db.xz`` with every
  finished run of DB that no earlier part in DIR holds (nothing when there is none),
  so the folder only grows by new files and each committed byte is committed once;
- ``suite import DIR_OR_FILE... --db DB`` puts the runs of those parts (or of any
  board's records) into DB, skipping the ones DB already has finished, after which
  ``suite run`` with the same selection trains only what is still missing.

A part is board records (:mod:`leaderboard.records`, the same file a board keeps
beside it) of the all-runs kind, so ``suite leaderboard --db DIR/part-0001.db.xz``
reads it too. It keeps what the boards read: every run column the store has, every
training and evaluation episode, and the diagnostics a board shows (the others stay
in the database they were made in).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from leaderboard.aggregate import RunScore
from leaderboard.boards import ALL_RUNS
from leaderboard.records import (
    RECORDS_FILE,
    BoardSelection,
    board_diagnostic,
    is_records_file,
    open_records,
    write_run_records,
)
from suite.errors import SuiteError
from suite.store import ResultsStore, RunKey, RunRow

PART_PATTERN = re.compile(r"part-(\d{4,})\.db\.xz")


@dataclass(frozen=True)
class Exported:
    path: Path | None  # the part written; None when every finished run was in one already
    runs: int  # finished runs written to it
    already: int  # finished runs an earlier part held


@dataclass(frozen=True)
class Imported:
    files: int
    runs: int  # runs added to the database
    already: int  # runs the database had finished already
    live: int = 0  # runs a live `suite run` on the database is training (queued or running)


def part_files(folder: Path) -> list[Path]:
    """The parts of a shard folder, in the order they were written."""
    if not folder.is_dir():
        return []
    parts = [path for path in folder.iterdir() if PART_PATTERN.fullmatch(path.name)]
    return sorted(parts, key=lambda path: int(PART_PATTERN.fullmatch(path.name).group(1)))


def export_runs(database: str | Path, folder: str | Path) -> Exported:
    """Write the finished runs of ``database`` that no part in ``folder`` holds as its next part."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise SuiteError(f"--out {str(folder)!r} is a file: pass the folder the parts go into")
    exported = set()
    for part in part_files(folder):
        exported |= _keys(part)
    if not Path(database).is_file():
        raise SuiteError(f"no results database at {str(database)!r}: pass the --db a grid wrote")
    with ResultsStore.open(database) as store:
        done = store.runs(status="done")
        finished = [run for run in done if run.key not in exported]
        already = len(done) - len(finished)
        if not finished:
            return Exported(None, 0, already)
        # In key order, so that the same runs give the same part whatever their ids were.
        finished.sort(key=lambda run: _key_order(run.key))
        scores = [
            RunScore(
                run, store.episodes(run.run_id), {},
                {name: values for name, values in store.diagnostics(run.run_id).items()
                 if board_diagnostic(name)},
                store.evals(run.run_id),
            )
            for run in finished
        ]
    parts = part_files(folder)
    number = 1 + (int(PART_PATTERN.fullmatch(parts[-1].name).group(1)) if parts else 0)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise SuiteError(f"cannot create {str(folder)!r} ({error}): pass a writable --out") from error
    path = write_run_records(folder / f"part-{number:04d}.db.xz", scores, BoardSelection(ALL_RUNS))
    return Exported(path, len(scores), already)


def import_runs(
    sources: list[str | Path],
    database: str | Path,
    *,
    live: Callable[[RunRow], bool] = lambda run: False,
) -> Imported:
    """Put the runs of ``sources`` (parts, shard folders, board records or board folders)
    into ``database``, keeping the runs it has finished already and leaving out the
    unfinished ones ``live`` says a running grid is training (the command line passes
    suite.status's test; the leaderboard does not read the grid's state itself)."""
    files = _source_files(sources)
    added = already = busy = 0
    with ResultsStore.open(database) as store:
        for path in files:
            with open_records(path) as records:
                for run in records.store.runs(status="done"):
                    existing = store.find(run.key)
                    if existing is not None and existing.status == "done":
                        already += 1
                        continue
                    # A live grid is training it: replacing its row would orphan what that
                    # grid writes when the run ends.
                    if existing is not None and live(existing):
                        busy += 1
                        continue
                    store.insert_finished_run(
                        run,
                        records.store.episodes(run.run_id),
                        records.store.evals(run.run_id),
                        records.store.diagnostics(run.run_id),
                    )
                    added += 1
    return Imported(len(files), added, already, busy)


def _source_files(sources: list[str | Path]) -> list[Path]:
    files: list[Path] = []
    for source in map(Path, sources):
        if source.is_dir():
            found = part_files(source) or ([source / RECORDS_FILE]
                                           if (source / RECORDS_FILE).is_file() else [])
            if not found:
                raise SuiteError(
                    f"{str(source)!r} holds no parts (part-NNNN.db.xz, from `suite export`) "
                    f"and no {RECORDS_FILE}: pass a shard folder, a board folder or a file"
                )
            files.extend(found)
        elif source.is_file() and is_records_file(source):
            files.append(source)
        else:
            raise SuiteError(
                f"{str(source)!r} is not a part or board records file: pass what `suite "
                f"export` or `suite leaderboard --out DIR` wrote (a .db.xz file or its folder)"
            )
    return files


def _keys(part: Path) -> set[RunKey]:
    with open_records(part) as records:
        return {run.key for run in records.store.runs(status=None)}


def _key_order(key: RunKey) -> tuple:
    return (key.task, key.algorithm, key.variant, key.config_hash, key.seed)
