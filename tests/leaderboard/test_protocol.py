"""A protocol's table: exactly its runs, scored its way, with what is missing said."""

import csv
import dataclasses
import io

import pytest
import scipy.stats

from leaderboard.build import build_protocol_leaderboard
from leaderboard.protocol import format_seeds, select_protocol_runs
from suite.registry import PROTOCOLS
from suite.runner import Job, resolve, task_to_dict
from suite.store import ResultsStore
from tests.leaderboard.stores import TINY_PROTOCOL, TINY_RUNS, write_protocol_runs, write_run


@pytest.fixture
def store(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        write_protocol_runs(store, TINY_PROTOCOL, TINY_RUNS)
        # Not the protocol's: sac seed 2 with the task's own budget (another config hash),
        # and a cvpo run. Neither may appear in the table.
        other = resolve(Job("nav2d", "sac", 2, episodes=4))
        write_run(store, other.key, task_to_dict(other.task), [True] * 4, [0] * 4)
        cvpo = dataclasses.replace(other.key, algorithm="cvpo")
        write_run(store, cvpo, task_to_dict(other.task), [True] * 4, [0] * 4)
        # The protocol's own sac seed 2, interrupted: still missing.
        missing = resolve(dataclasses.replace(TINY_PROTOCOL.jobs()[5], seed=2))
        assert (missing.key.algorithm, missing.key.seed) == ("sac", 2)
        store.start_run(missing.key, episodes_budget=6, config={},
                        task_spec=task_to_dict(missing.task), code_version="test")
        yield store


def test_only_the_protocols_runs_are_taken_and_missing_ones_reported(store):
    selection = select_protocol_runs(store, TINY_PROTOCOL)
    assert [row.key.algorithm for row in selection.rows] == ["ds-ahp-sac", "sac", "random"]
    assert [row.seeds for row in selection.rows] == [[0, 1, 2], [0, 1], [0, 1, 2]]
    assert [row.reference for row in selection.rows] == [True, False, False]
    assert (selection.finished, selection.total) == (8, 9)
    assert selection.coverage() == "8 of 9 runs finished; missing: sac seed 2"


def test_the_protocols_metric_range_overrides_the_task_window(store):
    (reference, sac, _) = select_protocol_runs(store, TINY_PROTOCOL).rows
    assert reference.task.metric_range == (3, 6)
    # Episodes 3-6 only: SR 1, 0.75, 1 (over all six episodes it would be 2/3 each).
    assert [score.metrics["sr"] for score in reference.runs] == pytest.approx([1.0, 0.75, 1.0])
    assert reference.summary("vr").mean == pytest.approx((0.05 + 0.05 + 0.0) / 3)
    assert sac.summary("sr").mean == pytest.approx((0.25 + 0.5) / 2)
    unscored = dataclasses.replace(TINY_PROTOCOL, metric_range=None)
    (plain, _, _) = select_protocol_runs(store, unscored).rows
    assert plain.task.metric_range is None
    assert [score.metrics["sr"] for score in plain.runs] == pytest.approx([4 / 6] * 3)


def test_first_store_wins_and_a_protocol_with_no_runs_still_renders(tmp_path, store):
    with ResultsStore.open(tmp_path / "second.db") as second:
        # ds-ahp-sac seed 0 again, never succeeding: ignored, the first store has it.
        job = TINY_PROTOCOL.jobs()[0]
        resolved = resolve(job)
        write_run(second, resolved.key, task_to_dict(resolved.task), [False] * 6, [0] * 6)
        (reference, _, _) = select_protocol_runs([store, second], TINY_PROTOCOL).rows
        assert reference.runs[0].metrics["sr"] == pytest.approx(1.0)
    with ResultsStore.open(tmp_path / "empty.db") as empty:
        files = build_protocol_leaderboard(empty, TINY_PROTOCOL, tmp_path / "empty")
    assert (
        "0 of 9 runs finished; missing: ds-ahp-sac seeds 0-2; sac seeds 0-2; random seeds 0-2"
        in files.text
    )
    assert "| sac | 0 | 6 | 0.3/step | — |" in files.text
    assert files.plots == [] and files.html.exists()


def test_protocol_files_carry_the_statistics(protocol_board):
    files = protocol_board  # TINY_RUNS, written as the `store` fixture writes them
    rows = {row["name"]: row for row in csv.DictReader(io.StringIO(files.csv.read_text()))}
    assert list(rows) == ["ds-ahp-sac", "sac", "random"]
    reference, sac, random = rows["ds-ahp-sac"], rows["sac"], rows["random"]
    assert reference["reference"] == "1" and reference["sr_p_value"] == ""
    welch = scipy.stats.ttest_ind([1.0, 0.75, 1.0], [0.25, 0.5], equal_var=False)
    assert sac["sr_n"] == "2" and float(sac["sr_p_value"]) == pytest.approx(welch.pvalue)
    for row in rows.values():
        for metric in ("sr", "vr", "return", "cost_rate"):
            low, middle, high = (
                float(row[f"{metric}_{name}"]) for name in ("ci_low", "iqm", "ci_high")
            )
            assert low - 1e-12 <= middle <= high + 1e-12
    assert random["vr_spurious"] == "1" and sac["vr_spurious"] == "0"
    text = files.text
    assert text.startswith("# Protocol tiny\n")
    assert "**8 of 9 runs finished; missing: sac seed 2**" in text
    # SR 1, 0.75, 1: IQM = mean (nothing cut from 3); 0.75 three times is a 1/27 resample.
    assert (
        "| ds-ahp-sac | 3 | 0.3/step | 3/3 | 0.92 [0.75, 1.00] | ref | 0.033 [0.000, 0.050] | ref |"
    ) in text
    # random's VR per seed: 1/40, 0, 0 over episodes 3-6, flagged: it never reaches the goal.
    # It does not learn: a yardstick with no p-value, so sac's is the one test (m = 1).
    assert (
        "| random | 3 | 0.3/step | 3/3 (3 idle) | 0.00 [0.00, 0.00] | n/a | 0.008 [0.000, 0.025] † | "
        "n/a |"
    ) in text
    assert "| random | 3 | 6 | 0.3/step | 3/3 (3 idle) | 0.00 ± 0.00 | 0.008 ± 0.014 † |" in text
    assert "† Spuriously safe" in text and "†" not in text.split("| sac |")[1].split("\n")[0]
    names = sorted(path.name for path in files.plots)
    assert names == [
        "diagnostics_nav2d_ds-ahp-sac.png", "headline_nav2d.png",
        "learning_curves_nav2d_cost.png", "learning_curves_nav2d_return.png",
        "learning_curves_nav2d_sr.png", "learning_curves_nav2d_vr.png", "pareto_nav2d.png",
    ]
    assert all(f"![{path.stem}]({path.name})" in text for path in files.plots)
    assert files.markdown.read_text(encoding="utf-8") == text


def test_runs_csv_has_one_line_per_run_with_its_values(protocol_board):
    runs = list(csv.DictReader(io.StringIO(
        (protocol_board.csv.parent / "runs.csv").read_text())))
    assert [(run["name"], run["seed"]) for run in runs] == [
        ("ds-ahp-sac", "0"), ("ds-ahp-sac", "1"), ("ds-ahp-sac", "2"),
        ("sac", "0"), ("sac", "1"), ("random", "0"), ("random", "1"), ("random", "2"),
    ]
    # Scored over the protocol's episodes 3-6: ds-ahp-sac seed 1 succeeds in 3 of 4.
    assert float(runs[1]["sr"]) == 0.75 and float(runs[3]["sr"]) == 0.25
    assert runs[0]["episodes"] == "6" and runs[0]["code_version"] == "test"
    # The board's mean is the mean of these lines.
    board = {row["name"]: row for row in csv.DictReader(io.StringIO(
        protocol_board.csv.read_text()))}
    sac_vr = [float(run["vr"]) for run in runs if run["name"] == "sac"]
    assert float(board["sac"]["vr_mean"]) == pytest.approx(sum(sac_vr) / 2, rel=1e-9)


def test_protocols_are_found_by_id(tmp_path, store):
    files = build_protocol_leaderboard(store, "main", tmp_path / "main")
    jobs = len(PROTOCOLS.get("main").jobs())
    assert f"0 of {jobs} runs finished" in files.text  # the tiny runs are none of main's


@pytest.mark.parametrize(
    "seeds, text",
    [((3,), "3"), ((3, 4), "3,4"), ((0, 1, 2, 3, 4), "0-4"), ((0, 1, 2, 7, 9), "0-2,7,9")],
)
def test_seed_lists_read_as_the_cli_writes_them(seeds, text):
    assert format_seeds(seeds) == text


def test_a_protocol_board_goes_to_its_own_folder_by_default(tmp_path, monkeypatch):
    # The boards' layout (leaderboard.boards): the all-runs board in results/leaderboard,
    # each protocol's beside it in results/leaderboard/<protocol>, so neither overwrites
    # the other when --out is left out.
    from suite.cli import main

    monkeypatch.chdir(tmp_path)
    with ResultsStore.open(tmp_path / "r.db") as store:
        write_protocol_runs(store, TINY_PROTOCOL, TINY_RUNS)  # nav2d runs, none of hard's
    assert main(["leaderboard", "--protocol", "hard", "--db", "r.db"]) == 0
    assert main(["leaderboard", "--db", "r.db"]) == 0
    board = tmp_path / "results" / "leaderboard"
    assert (board / "hard" / "index.html").exists() and (board / "index.html").exists()
    assert "missing" in (board / "hard" / "leaderboard.md").read_text(encoding="utf-8")
    assert 'href="hard/index.html"' in (board / "index.html").read_text(encoding="utf-8")
