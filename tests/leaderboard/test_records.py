"""A board's records (leaderboard.records): written beside every board with exactly its runs,
read back into the same board byte for byte, versioned, and refused in one line when they
cannot be read; and every committed board that has records rebuilds from them."""

import dataclasses
import json
import lzma
import shutil
import sqlite3
from pathlib import Path

import pytest

from leaderboard.aggregate import collect
from leaderboard.build import (
    LeaderboardFiles,
    build_leaderboard,
    build_protocol_leaderboard,
    rebuild_leaderboard,
)
from leaderboard.records import (
    FORMAT_VERSION,
    RECORDS_FILE,
    board_diagnostic,
    open_records,
    open_store,
)
from suite.cli import main
from suite.errors import SuiteError
from suite.runner import Job, resolve, task_to_dict
from suite.store import ResultsStore
from suite.types import EpisodeRecord
from tests.leaderboard.stores import TINY_PROTOCOL, TINY_RUNS, write_protocol_runs, write_run
from tests.leaderboard.test_budgets import BUDGET_PROTOCOL, write_budget_runs

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "leaderboard" / "results"
# The committed boards that carry their records, as folders under leaderboard/results ("."
# for the all-runs board at the top). Add a board here when its records are committed: the
# test below then rebuilds it from them and compares every file. `budget` (560 runs, about
# 2 minutes to rebuild) is marked slow, out of the default run.
BOARDS_WITH_RECORDS: tuple = ("planners", "main", "lambda", "hard", "point-goal", "matrix",
                               "ablation", "bullet-dynamic", "bullet", "point-goal-standard",
                               pytest.param("budget", marks=pytest.mark.slow))

# What the algorithms report beside what the board reads: not kept in the records.
UNREAD_DIAGNOSTICS = {"q_mean": 1.5, "entropy": -0.25}


def _diagnostics(index):
    return {"lam": 0.1 * index, "W_A": 0.4, "W_B": 0.6, "critic_loss": 1.0 / (index + 1),
            **UNREAD_DIAGNOSTICS}


@pytest.fixture(scope="module")
def layout(tmp_path_factory):
    """A store with the tiny protocol's runs and two that are not the protocol's (one with
    held-out evaluations); its protocol board in ROOT/tiny and its all-runs board in ROOT."""
    folder = tmp_path_factory.mktemp("records")
    with ResultsStore.open(folder / "r.db") as store:
        diagnostics = {"ds-ahp-sac": [_diagnostics(index) for index in range(6)]}
        write_protocol_runs(store, TINY_PROTOCOL, TINY_RUNS, diagnostics)
        other = resolve(Job("nav2d", "sac", 2, episodes=4))  # the task's budget: not tiny's
        write_run(store, other.key, task_to_dict(other.task), [True] * 4, [0] * 4)
        cvpo = dataclasses.replace(other.key, algorithm="cvpo")
        run_id = store.start_run(cvpo, episodes_budget=2, config={"lr": 0.001},
                                 task_spec=task_to_dict(other.task), code_version="test")
        store.finish_run(
            run_id, [EpisodeRecord(index, 2.5, 0.5, 10, 1, index == 1, 0, 10 * (index + 1))
                     for index in range(2)],
            [{"lam": 0.5, "lam_at_clip": 0.0}, {"lam": 0.75, "lam_at_clip": 1.0, "eta": 3.0}],
            wall_seconds=2.0, env_steps=20,
            evals=[EpisodeRecord(layout, 3.0, 0.25, 10, 1, layout == 0, 1, 0)
                   for layout in range(3)],
        )
        protocol = build_protocol_leaderboard(store, TINY_PROTOCOL, folder / "boards" / "tiny")
        all_runs = build_leaderboard(store, folder / "boards")
    return folder / "boards", all_runs, protocol


def copy_pages(root: Path, to: Path) -> None:
    """The pages of a layout (ROOT/index.html, ROOT/*/index.html) copied into ``to``, so that
    a board rebuilt there links to the same boards as the original does."""
    for page in [root / "index.html", *sorted(root.glob("*/index.html"))]:
        if page.is_file():
            target = to / page.relative_to(root)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(page, target)


def assert_same_board(original: Path, rebuilt: LeaderboardFiles, *, records: bool = True) -> None:
    """Every file the rebuild wrote is byte-identical to the original's, and the original
    holds no figure the rebuild did not write (a stale one)."""
    folder = rebuilt.markdown.parent
    written = [rebuilt.markdown, rebuilt.csv, folder / "runs.csv", rebuilt.html, *rebuilt.plots]
    written += [rebuilt.records] if records else []
    for path in written:
        assert (original / path.name).read_bytes() == path.read_bytes(), path.name
    assert {path.name for path in original.glob("*.png")} == {path.name for path in rebuilt.plots}


def test_a_protocol_board_rebuilds_from_its_records_byte_for_byte(layout, tmp_path):
    root, _, protocol = layout
    before = protocol.records.read_bytes()
    copy_pages(root, tmp_path)
    rebuilt = rebuild_leaderboard(protocol.records, tmp_path / "tiny", protocol=TINY_PROTOCOL)
    assert_same_board(root / "tiny", rebuilt)  # the figures and the records file too
    assert protocol.records.read_bytes() == before  # reading never writes the file


def test_an_all_runs_board_rebuilds_from_its_records_through_the_cli(layout, tmp_path, capsys):
    root, all_runs, _ = layout
    copy_pages(root, tmp_path)
    assert main(["leaderboard", "--records", str(root), "--out", str(tmp_path)]) == 0
    assert f"rebuilt from {root}" in capsys.readouterr().out
    rebuilt = dataclasses.replace(
        all_runs, markdown=tmp_path / "leaderboard.md", csv=tmp_path / "leaderboard.csv",
        html=tmp_path / "index.html", records=tmp_path / RECORDS_FILE,
        plots=[tmp_path / path.name for path in all_runs.plots],
    )
    assert_same_board(root, rebuilt)
    assert sorted(path.name for path in tmp_path.glob("*.png")) == sorted(
        path.name for path in all_runs.plots)


def test_the_records_hold_exactly_the_boards_runs_and_what_it_reads(layout):
    _, all_runs, protocol = layout
    with open_records(protocol.records) as records:
        assert records.version == FORMAT_VERSION
        assert (records.selection.kind, records.selection.protocol) == ("protocol", "tiny")
        runs = records.store.runs()
        assert sorted((run.key.algorithm, run.key.seed) for run in runs) == sorted(TINY_RUNS)
        diagnostics = records.store.diagnostics(
            next(run.run_id for run in runs if run.key.algorithm == "ds-ahp-sac"))
        assert sorted(diagnostics) == ["W_A", "W_B", "critic_loss", "lam"]
        assert [value for _, value in diagnostics["lam"]] == [0.1 * index for index in range(6)]
    with open_records(all_runs.records) as records:
        assert records.selection.kind == "all-runs" and records.selection.reference == "ds-ahp-sac"
        runs = {run.key.algorithm: run for run in records.store.runs() if run.key.seed == 2}
        assert set(runs) == {"ds-ahp-sac", "sac", "random", "cvpo"}  # sac 2: not tiny's
        cvpo = runs["cvpo"]
        assert cvpo.config == {"lr": 0.001} and cvpo.wall_seconds == 2.0
        assert [record.success for record in records.store.evals(cvpo.run_id)] == [
            True, False, False]
        assert records.store.diagnostics(cvpo.run_id) == {
            "lam": [(0, 0.5), (1, 0.75)], "lam_at_clip": [(0, 0.0), (1, 1.0)]}
    assert not any(board_diagnostic(name) for name in [*UNREAD_DIAGNOSTICS, "eta"])


def test_a_budget_board_keeps_a_fixed_entrys_run_once_and_rebuilds(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        write_budget_runs(store, skip={("ppo-lag", 2.0, 1)})
        original = build_protocol_leaderboard(store, BUDGET_PROTOCOL, tmp_path / "a" / "budget")
    with open_records(original.records) as records:
        # 15 finished runs; sac and random are shown at both budgets but stored once.
        assert len(records.store.runs()) == 15
    rebuilt = rebuild_leaderboard(original.records, tmp_path / "b" / "budget", BUDGET_PROTOCOL)
    assert_same_board(original.markdown.parent, rebuilt)


def test_the_db_option_reads_records_as_a_store(layout, capsys):
    _, _, protocol = layout
    with open_store(protocol.records) as store:  # what --db does with a records file
        rows = collect(store)
    assert [(row.key.algorithm, row.seeds) for row in rows] == [
        ("ds-ahp-sac", [0, 1, 2]), ("random", [0, 1, 2]), ("sac", [0, 1])]
    assert main(["leaderboard", "--records", str(protocol.records), "--protocol", "main"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "drop --protocol" in error


def _rewrite_meta(source: Path, target: Path, **changes) -> Path:
    """A copy of ``source`` with records_meta values replaced (JSON), compressed again."""
    database = target.with_suffix("")
    with lzma.open(source) as compressed:
        database.write_bytes(compressed.read())
    with sqlite3.connect(database) as connection:
        for key, value in changes.items():
            connection.execute("UPDATE records_meta SET value=? WHERE key=?",
                               (json.dumps(value), key))
    connection.close()
    target.write_bytes(lzma.compress(database.read_bytes()))
    return target


def _damaged_copies(records: Path, folder: Path) -> dict[str, Path]:
    data = records.read_bytes()
    middle = bytearray(data)
    middle[len(data) // 2] ^= 0xFF
    plain = folder / "plain.db"  # a results database, compressed: xz, but not records
    with ResultsStore.open(plain):
        pass
    copies = {
        "flipped": bytes(middle),
        "truncated": data[: len(data) // 2],
        "not-xz": b"this is not xz data",
        "xz-text": lzma.compress(b"hello"),
        "xz-store": lzma.compress(plain.read_bytes()),
    }
    paths = {}
    for name, content in copies.items():
        paths[name] = folder / f"{name}.db.xz"
        paths[name].write_bytes(content)
    return paths


@pytest.mark.parametrize("damage, words", [
    ("flipped", "damaged or truncated"),
    ("truncated", "damaged or truncated"),
    ("not-xz", "damaged or truncated"),
    ("xz-text", "not board records"),
    ("xz-store", "not board records"),
])
def test_damaged_or_foreign_files_are_refused_in_one_line(layout, tmp_path, capsys, damage,
                                                          words):
    path = _damaged_copies(layout[2].records, tmp_path)[damage]
    with pytest.raises(SuiteError, match=words):
        rebuild_leaderboard(path, tmp_path / "out")
    assert main(["leaderboard", "--records", str(path), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and error.count("\n") == 1 and str(path) in error
    assert not (tmp_path / "out").exists()


def test_a_newer_or_unknown_format_version_says_what_to_do(layout, tmp_path):
    records = layout[2].records
    newer = _rewrite_meta(records, tmp_path / "newer.db.xz", version=FORMAT_VERSION + 1)
    with pytest.raises(SuiteError, match=r"version 2, newer than this suite reads .*update"):
        rebuild_leaderboard(newer, tmp_path / "out")
    unknown = _rewrite_meta(records, tmp_path / "unknown.db.xz", version="one")
    with pytest.raises(SuiteError, match="is not board records"):
        rebuild_leaderboard(unknown, tmp_path / "out")
    with pytest.raises(SuiteError, match="no board records at"):
        rebuild_leaderboard(tmp_path / "missing", tmp_path / "out")
    with pytest.raises(SuiteError, match="holds the records of protocol 'tiny', not 'main'"):
        rebuild_leaderboard(records, tmp_path / "out", protocol=dataclasses.replace(
            TINY_PROTOCOL, id="main"))


def _committed_boards_with_records() -> list[str]:
    return sorted(
        path.parent.relative_to(COMMITTED).as_posix() for path in COMMITTED.rglob(RECORDS_FILE)
    )


def test_the_list_of_committed_boards_with_records_is_complete():
    listed = sorted(board.values[0] if hasattr(board, "values") else board
                    for board in BOARDS_WITH_RECORDS)
    assert _committed_boards_with_records() == listed, (
        "leaderboard/results holds records of boards not in BOARDS_WITH_RECORDS (or lacks "
        "some listed there): list every committed board that has records"
    )


@pytest.mark.parametrize("board", BOARDS_WITH_RECORDS or [None])
def test_every_committed_board_rebuilds_exactly_from_its_committed_records(board, tmp_path):
    if board is None:
        pytest.skip("no committed board has its records yet (BOARDS_WITH_RECORDS is empty): "
                    "commit a board written by `suite leaderboard --out` with its "
                    f"{RECORDS_FILE} and list it here")
    folder = COMMITTED / board
    copy_pages(COMMITTED, tmp_path)
    rebuilt = rebuild_leaderboard(folder, tmp_path / board)
    # Not the records file itself: its bytes may differ under another SQLite or liblzma.
    assert_same_board(folder, rebuilt, records=False)
