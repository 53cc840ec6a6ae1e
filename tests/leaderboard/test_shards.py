"""A grid's finished runs carried between machines (leaderboard.shards): `suite export` writes
only runs no earlier part holds, `suite import` puts them into another database as they were,
and the board built from the imported database is the board of the original, byte for byte."""

import dataclasses
from pathlib import Path

import pytest

from leaderboard.build import build_protocol_leaderboard
from leaderboard.records import open_records
from leaderboard.shards import export_runs, import_runs, part_files
from suite.cli import main
from suite.errors import SuiteError
from suite.runner import Job, resolve, task_to_dict
from suite.store import ResultsStore
from suite.types import EpisodeRecord
from tests.leaderboard.stores import TINY_PROTOCOL, TINY_RUNS, write_protocol_runs, write_run

DIAGNOSTICS = [{"lam": 0.25 * index, "lam_at_clip": 0.0, "q_mean": 2.0} for index in range(6)]


def _grid(path: Path) -> Path:
    """The tiny protocol's runs, one with board diagnostics and an evaluation, and one
    run left unfinished (as an interrupted grid leaves it)."""
    with ResultsStore.open(path) as store:
        write_protocol_runs(store, TINY_PROTOCOL, TINY_RUNS, {"ds-ahp-sac": DIAGNOSTICS})
        job = resolve(Job("nav2d", "cvpo", 0, episodes=2))
        run_id = store.start_run(job.key, episodes_budget=2, config={"lr": 0.001},
                                 task_spec=task_to_dict(job.task), code_version="abc123")
        store.finish_run(
            run_id, [EpisodeRecord(index, 2.5, 0.5, 10, 1, index == 1, 0, 10 * (index + 1))
                     for index in range(2)],
            [{"lam": 0.5}, {"lam": 0.75}], wall_seconds=2.0, env_steps=20,
            evals=[EpisodeRecord(layout, 3.0, 0.25, 10, 1, layout == 0, 1, 0)
                   for layout in range(3)],
            execution="seed-batch of 2",
        )
        unfinished = dataclasses.replace(job.key, seed=1)
        store.start_run(unfinished, episodes_budget=2, config={}, task_spec={},
                        code_version="abc123")
    return path


def _snapshot(path: Path) -> dict:
    """Every finished run by key: its row (less the store's own id), episodes, evals and
    the diagnostics a board reads."""
    with ResultsStore.open(path) as store:
        return {
            run.key: (
                dataclasses.replace(run, run_id=0),
                store.episodes(run.run_id),
                store.evals(run.run_id),
                {name: series for name, series in store.diagnostics(run.run_id).items()
                 if name != "q_mean"},
            )
            for run in store.runs(status="done")
        }


def test_an_exported_grid_imports_as_it_was(tmp_path):
    source = _grid(tmp_path / "grid.db")
    exported = export_runs(source, tmp_path / "parts")
    assert exported.path == tmp_path / "parts" / "part-0001.db.xz"
    assert (exported.runs, exported.already) == (len(TINY_RUNS) + 1, 0)  # not the unfinished

    target = tmp_path / "elsewhere.db"
    imported = import_runs([tmp_path / "parts"], target)
    assert (imported.files, imported.runs, imported.already) == (1, len(TINY_RUNS) + 1, 0)
    original, carried = _snapshot(source), _snapshot(target)
    assert carried == original
    cvpo = next(row for row, *_ in carried.values() if row.key.algorithm == "cvpo")
    assert (cvpo.code_version, cvpo.execution, cvpo.config) == (
        "abc123", "seed-batch of 2", {"lr": 0.001})

    with ResultsStore.open(source) as store:
        before = build_protocol_leaderboard(store, TINY_PROTOCOL, tmp_path / "before")
    with ResultsStore.open(target) as store:
        after = build_protocol_leaderboard(store, TINY_PROTOCOL, tmp_path / "after")
    assert after.markdown.read_text() == before.markdown.read_text()
    assert after.csv.read_bytes() == before.csv.read_bytes()


def test_each_export_holds_only_the_runs_no_earlier_part_has(tmp_path):
    source = _grid(tmp_path / "grid.db")
    export_runs(source, tmp_path / "parts")
    again = export_runs(source, tmp_path / "parts")
    assert (again.path, again.runs, again.already) == (None, 0, len(TINY_RUNS) + 1)

    with ResultsStore.open(source) as store:
        job = resolve(Job("nav2d", "sac", 7, episodes=3))
        write_run(store, job.key, task_to_dict(job.task), [True] * 3, [0] * 3)
    second = export_runs(source, tmp_path / "parts")
    assert second.path.name == "part-0002.db.xz" and second.runs == 1
    assert [path.name for path in part_files(tmp_path / "parts")] == [
        "part-0001.db.xz", "part-0002.db.xz"]
    imported = import_runs([second.path], tmp_path / "one.db")
    assert imported.runs == 1 and list(_snapshot(tmp_path / "one.db")) == [job.key]


def test_import_keeps_finished_runs_and_replaces_unfinished_ones(tmp_path):
    source = _grid(tmp_path / "grid.db")
    export_runs(source, tmp_path / "parts")
    target = tmp_path / "target.db"
    # The target has sac seed 0 finished (other numbers) and ds-ahp-sac seed 0 interrupted.
    keys = list(_snapshot(source))
    sac0 = next(key for key in keys if key.algorithm == "sac" and key.seed == 0)
    ds0 = next(key for key in keys if key.algorithm == "ds-ahp-sac" and key.seed == 0)
    with ResultsStore.open(target) as store:
        write_run(store, sac0, {}, [False] * 6, [1] * 6)
        store.start_run(ds0, episodes_budget=6, config={}, task_spec={}, code_version="x")
    imported = import_runs([tmp_path / "parts"], target)
    assert (imported.runs, imported.already) == (len(TINY_RUNS), 1)
    carried, original = _snapshot(target), _snapshot(source)
    assert [record.success for record in carried[sac0][1]] == [False] * 6  # its own, kept
    assert carried[ds0] == original[ds0]
    with ResultsStore.open(target) as store:
        assert store.runs(status="running") == []


def test_the_commands_say_what_they_did_and_refuse_bad_paths(tmp_path, capsys):
    source = _grid(tmp_path / "grid.db")
    parts = tmp_path / "parts"
    assert main(["export", "--db", str(source), "--out", str(parts)]) == 0
    assert f"exported {len(TINY_RUNS) + 1} finished runs to {parts / 'part-0001.db.xz'}" in (
        capsys.readouterr().out)
    assert main(["export", "--db", str(source), "--out", str(parts)]) == 0
    assert "nothing to export" in capsys.readouterr().out
    target = tmp_path / "new" / "target.db"
    assert main(["import", str(parts), "--db", str(target)]) == 0
    assert f"imported {len(TINY_RUNS) + 1} runs from 1 file(s) into {target}" in (
        capsys.readouterr().out)

    assert main(["export", "--db", str(tmp_path / "none.db"), "--out", str(parts)]) == 2
    assert "no results database" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["import", str(tmp_path / "empty"), "--db", str(target)]) == 2
    assert "holds no parts" in capsys.readouterr().err
    assert main(["import", str(source), "--db", str(target)]) == 2  # a database, not a part
    assert "is not a part or board records file" in capsys.readouterr().err
    with pytest.raises(SuiteError, match="is a file"):
        export_runs(source, source)


GRIDS = Path(__file__).resolve().parents[2] / "leaderboard" / "grids"


@pytest.mark.parametrize("folder", sorted(path for path in GRIDS.iterdir() if path.is_dir()),
                         ids=lambda path: path.name)
def test_every_committed_part_reads_and_holds_each_run_once(folder):
    """The committed parts are what the next session resumes from: each must open (its CRC
    and format checked) and no run may be in two parts (an export wrote it twice)."""
    seen = {}
    for part in part_files(folder):
        with open_records(part) as records:
            runs = records.store.runs(status=None)
        assert runs and all(run.status == "done" for run in runs), part.name
        for run in runs:
            assert run.key not in seen, f"{run.key} in {seen.get(run.key)} and {part.name}"
            seen[run.key] = part.name


def test_import_leaves_out_the_runs_a_live_grid_is_training(tmp_path, capsys):
    source = _grid(tmp_path / "grid.db")
    export_runs(source, tmp_path / "parts")
    target = tmp_path / "target.db"
    sac0 = next(key for key in _snapshot(source) if key.algorithm == "sac" and key.seed == 0)
    with ResultsStore.open(target) as store:  # a live `suite run` on target is training sac 0
        run_id = store.start_run(sac0, episodes_budget=6, config={}, task_spec={},
                                 code_version="x")
        store.heartbeat({run_id: 3})
    assert main(["import", str(tmp_path / "parts"), "--db", str(target)]) == 0
    captured = capsys.readouterr()
    assert f"imported {len(TINY_RUNS)} runs" in captured.out
    assert "left out 1 runs a live `suite run`" in captured.err
    with ResultsStore.open(target) as store:
        assert store.find(sac0).status == "running"
