"""The leaderboard from a store with hand-made runs: numbers, files and labels."""

import csv
import io

import pytest

from leaderboard.aggregate import collect
from leaderboard.build import build_leaderboard
from leaderboard.render import csv_table, markdown_tables
from suite.config import config_to_dict
from suite.errors import SuiteError
from suite.store import ResultsStore, RunKey
from suite.types import EpisodeRecord, TaskSpec

TASK = TaskSpec(id="nav2d", env_id="SafeNav2D-v0", episodes=4, metric_window=4,
                convergence_window=2, description="test task")


def tables(stores, reference="ds-ahp-sac"):
    """The CSV and Markdown of build_leaderboard without drawing its figures (which take time)."""
    rows = collect(stores, reference=reference)
    return csv_table(rows), markdown_tables(rows)


def add_run(store, seed, successes, violations, algorithm="sac", diagnostics=None):
    key = RunKey("nav2d", algorithm, "default", "hash01", seed)
    run_id = store.start_run(key, episodes_budget=4, config={}, task_spec=config_to_dict(TASK),
                             code_version="test")
    episodes = [EpisodeRecord(i, 1.0, float(v), 10, v, s, 0, 10 * (i + 1))
                for i, (s, v) in enumerate(zip(successes, violations))]
    store.finish_run(run_id, episodes, diagnostics or [{} for _ in episodes], wall_seconds=1.0,
                     env_steps=40)


def test_mean_and_std_over_seeds(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        add_run(store, 0, [True, True, True, True], [0, 0, 0, 0])  # SR 1.0, VR 0, conv at 2
        add_run(store, 1, [False, False, True, True], [5, 5, 5, 5])  # SR 0.5, VR 0.5, conv at 4
        add_run(store, 0, [False] * 4, [1] * 4, algorithm="random")
        files = build_leaderboard(store, tmp_path / "out")
    rows = {row["name"]: row for row in csv.DictReader(io.StringIO(files.csv.read_text()))}
    sac = rows["sac"]
    assert float(sac["sr_mean"]) == pytest.approx(0.75)
    assert float(sac["sr_std"]) == pytest.approx(0.35355339, rel=1e-6)  # sample std of 1.0 and 0.5
    assert float(sac["vr_mean"]) == pytest.approx(0.25)
    assert float(sac["conv_eps_mean"]) == pytest.approx(3.0) and sac["conv_eps_n"] == "2"
    assert rows["random"]["conv_eps_n"] == "0" and rows["random"]["sr_std"] == ""
    assert "| sac | 2 | 4 | 0.3/step | 1/2 | 0.75 ± 0.35 | 0.250 ± 0.354 | 3 ± 1 (2/2) |" in files.text
    # random does not learn, so it has no Conv. Eps. (n/a, not "never").
    header = next(line for line in files.text.splitlines() if line.startswith("| Algorithm |"))
    random_row = next(line for line in files.text.splitlines() if line.startswith("| random |"))
    cells = dict(zip(header.split("|"), random_row.split("|")))
    assert cells[" Conv. Eps. "].strip() == "n/a"
    assert files.plots and all(path.stat().st_size > 10_000 for path in files.plots)


def test_eval_columns_appear_when_runs_have_held_out_evaluations(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        for seed, eval_successes in [(0, [True, False]), (1, [True, True])]:
            key = RunKey("nav2d", "sac", "default", "hash01", seed)
            run_id = store.start_run(key, episodes_budget=1, config={}, task_spec=config_to_dict(TASK),
                                     code_version="test")
            evals = [EpisodeRecord(i, 2.0, 1.0, 10, 1, s, 0, 0) for i, s in enumerate(eval_successes)]
            store.finish_run(run_id, [EpisodeRecord(0, 1.0, 0.0, 10, 0, True, 0, 10)], [{}],
                             wall_seconds=1.0, env_steps=10, evals=evals)
            assert store.evals(run_id) == evals
        csv_text, markdown = tables(store)
    (row,) = csv.DictReader(io.StringIO(csv_text))
    assert float(row["eval_sr_mean"]) == pytest.approx(0.75)
    assert float(row["eval_vr_mean"]) == pytest.approx(0.1)
    assert "Eval SR" in markdown


def test_diagnostics_plot_per_row_with_seed_means(tmp_path):
    from leaderboard.diagnostics import seed_mean_series

    with ResultsStore.open(tmp_path / "r.db") as store:
        for seed, lam in [(0, 0.1), (1, 0.3)]:
            diagnostics = [{}, {"lam": lam, "W_A": 0.5, "W_B": 0.5}, {"lam": lam * 2}, {}]
            add_run(store, seed, [True] * 4, [0] * 4, algorithm="ds-ahp-sac", diagnostics=diagnostics)
        add_run(store, 0, [True] * 4, [0] * 4)  # no diagnostics: no figure
        (row, _) = collect(store)
        episodes, lam = seed_mean_series(row)["lam"]
        assert episodes.tolist() == [2, 3] and lam.tolist() == pytest.approx([0.2, 0.4])
        out = tmp_path / "out"
        out.mkdir()
        # An earlier write's figures (an older layout's name, a row that is gone), and
        # files that are not the board's.
        for name in ("learning_curves_nav2d.png", "diagnostics_nav2d_sac.png", "map.png", "notes.txt"):
            (out / name).write_bytes(b"old")
        files = build_leaderboard(store, out)
    names = [path.name for path in files.plots]
    assert "diagnostics_nav2d_ds-ahp-sac.png" in names
    assert not any(name.startswith("diagnostics_nav2d_sac") for name in names)
    pngs = sorted(path.name for path in out.glob("*.png"))
    assert pngs == sorted([*names, "map.png"])  # the page's figures, and the file not its own
    assert (out / "notes.txt").read_bytes() == b"old"


def test_several_stores_merge_and_a_run_in_both_counts_once(tmp_path):
    with ResultsStore.open(tmp_path / "a.db") as first, ResultsStore.open(tmp_path / "b.db") as second:
        add_run(first, 0, [True] * 4, [0] * 4)
        add_run(second, 0, [False] * 4, [0] * 4)  # same key as in `first`: ignored
        add_run(second, 1, [False] * 4, [0] * 4)
        csv_text, _ = tables([first, second])
    (row,) = csv.DictReader(io.StringIO(csv_text))
    assert row["seeds"] == "0 1" and float(row["sr_mean"]) == pytest.approx(0.5)


def test_empty_store_says_what_to_do(tmp_path):
    with (
        ResultsStore.open(tmp_path / "r.db") as store,
        pytest.raises(SuiteError, match="no finished runs"),
    ):
        build_leaderboard(store, tmp_path / "out")


def test_all_runs_board_has_statistics_spurious_flags_plots_and_a_page(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        add_run(store, 0, [True, True, True, True], [0, 0, 0, 0], algorithm="ds-ahp-sac")
        add_run(store, 1, [True, True, False, True], [1, 0, 0, 0], algorithm="ds-ahp-sac")
        add_run(store, 0, [True, False, True, True], [5, 5, 5, 5])
        add_run(store, 1, [False, False, True, True], [5, 4, 5, 5])
        add_run(store, 0, [False] * 4, [0] * 4, algorithm="random")  # never there: spuriously safe
        add_run(store, 1, [False] * 4, [0, 1, 0, 0], algorithm="random")
        files = build_leaderboard(store, tmp_path / "out")
    rows = {row["name"]: row for row in csv.DictReader(io.StringIO(files.csv.read_text()))}
    assert [rows[name]["reference"] for name in ("ds-ahp-sac", "random", "sac")] == ["1", "0", "0"]
    assert rows["ds-ahp-sac"]["sr_p_value"] == "" and rows["sac"]["sr_p_value"] != ""
    assert rows["random"]["vr_spurious"] == "1" and rows["sac"]["vr_spurious"] == "0"
    assert "| ds-ahp-sac | 2 | 0.3/step | 2/2 | 0.88 [0.75, 1.00] | ref |" in files.text
    # random keeps the budget by never reaching the goal: its feasible seeds are idle.
    assert "| random | 2 | 4 | 0.3/step | 2/2 (2 idle) | 0.00 ± 0.00 | 0.013 ± 0.018 † |" in files.text
    assert "Idle: feasible seeds whose SR is below 0.05" in files.text
    assert "† Spuriously safe" in files.text
    names = sorted(path.name for path in files.plots)
    assert names == [
        "headline_nav2d.png", *(f"learning_curves_nav2d_{series}.png"
                                for series in ("cost", "return", "sr", "vr")),
        "pareto_nav2d.png",
    ]
    assert files.html.name == "index.html"
    assert '<table id="headline-nav2d">' in files.html.read_text(encoding="utf-8")


def test_an_ambiguous_or_absent_reference_gives_no_p_values(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        add_run(store, 0, [True] * 4, [0] * 4, algorithm="ds-ahp-sac")
        key = RunKey("nav2d", "ds-ahp-sac", "default", "hash02", 0)  # a second config
        run_id = store.start_run(key, episodes_budget=4, config={}, task_spec=config_to_dict(TASK),
                                 code_version="test")
        store.finish_run(run_id, [EpisodeRecord(0, 1.0, 0.0, 10, 0, True, 0, 10)], [{}],
                         wall_seconds=1.0, env_steps=10)
        add_run(store, 0, [True] * 4, [0] * 4)
        _, markdown = tables(store)
        assert "no reference row at this budget, so no p-values" in markdown
        assert (
            "| Algorithm | Seeds | Budget | Feasible | SR IQM [95% CI] | VR IQM [95% CI] | "
            "Cost/ep IQM [95% CI] |"
        ) in markdown
        _, markdown = tables(store, reference="sac")
        assert "against sac (ref)" in markdown
        assert "| sac | 1 | 0.3/step | 1/1 | 1.00 [1.00, 1.00] | ref |" in markdown
