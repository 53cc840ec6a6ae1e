"""A board that speaks in budgets (SPEC 4.7): rows per (task, budget, entry), fixed entries
scored at each budget, feasibility, Holm within a budget, --cost-limit, the Pareto figure."""

import csv
import io
import math

import pytest

from leaderboard.aggregate import collect, display_names, row_statistics
from leaderboard.budget_tables import FEASIBLE_RULE
from leaderboard.build import build_leaderboard, build_protocol_leaderboard
from leaderboard.protocol import select_protocol_runs
from leaderboard.stats import holm
from suite.cli import main
from suite.errors import SuiteError
from suite.runner import Job, resolve, task_to_dict
from suite.store import ResultsStore
from tasks.protocols import Budgets, Entry, ProtocolSpec
from tests.leaderboard.stores import write_run

# Two budgets; the constrained entries at each, on 3 seeds at the headline d = 4 and 2
# at d = 2; sac and random run once (3 seeds, the task's own limit), scored at both.
BUDGET_PROTOCOL = ProtocolSpec(
    id="tiny-budget",
    tasks=("nav2d",),
    entries=(Entry("sac-lag"), Entry("ppo-lag")),
    seeds=(0, 1),
    reference=Entry("sac-lag"),
    episodes=6,
    budgets=(Budgets("nav2d", (4.0, 2.0), headline=4.0),),
    fixed_entries=(Entry("sac"), Entry("random")),
    headline_seeds=(0, 1, 2),
)
# (entry, budget (None: a fixed entry's run), seed) -> (episode cost, episode return),
# constant over the 6 episodes of 10 steps. sac-lag seed 1 sits exactly at d = 4: feasible.
COSTS = {
    ("sac-lag", 4.0): [3.0, 4.0, 5.0],
    ("ppo-lag", 4.0): [6.0, 6.5, 7.0],
    ("sac-lag", 2.0): [1.0, 2.0],
    ("ppo-lag", 2.0): [3.0, 3.5],
    ("sac", None): [3.0, 3.5, 5.0],
    ("random", None): [0.0, 0.0, 0.0],
}
RETURNS = {"sac-lag": 10.0, "ppo-lag": 50.0, "sac": 20.0, "random": 0.0}
# The multiplier sac-lag reports: rising to its clip 2.0, at it for the last two episodes.
LAMBDA = [{"lam": value, "lam_at_clip": float(value == 2.0)}
          for value in (0.0, 0.5, 1.0, 1.5, 2.0, 2.0)]


def write_budget_runs(store, protocol=BUDGET_PROTOCOL, skip=()):
    for job in protocol.jobs():
        label = Entry(job.algorithm, job.variant).label
        if (label, job.cost_limit, job.seed) in skip:
            continue
        resolved = resolve(job)
        cost = COSTS[label, job.cost_limit][job.seed]
        write_run(
            store, resolved.key, task_to_dict(resolved.task), [True] * 6, [cost] * 6,
            returns=[RETURNS[label] + job.seed] * 6,
            diagnostics=LAMBDA if label == "sac-lag" else None,
        )


@pytest.fixture
def store(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        write_budget_runs(store, skip={("ppo-lag", 2.0, 1)})
        yield store


def _rows(selection):
    return {(row.key.budget, row.key.algorithm): row for row in selection.rows}


def test_rows_are_per_budget_and_fixed_entries_are_scored_at_each(store):
    selection = select_protocol_runs(store, BUDGET_PROTOCOL)
    # Budgets from the tightest; in each, the entries then the fixed entries.
    assert [(row.key.budget, row.key.algorithm, row.fixed) for row in selection.rows] == [
        (2.0, "sac-lag", False), (2.0, "ppo-lag", False), (2.0, "sac", True),
        (2.0, "random", True),
        (4.0, "sac-lag", False), (4.0, "ppo-lag", False), (4.0, "sac", True),
        (4.0, "random", True),
    ]
    rows = _rows(selection)
    # sac ran once (3 seeds at the task's own 0.3 per step) and is scored at d = 2 and d = 4.
    tight, loose = rows[2.0, "sac"], rows[4.0, "sac"]
    assert tight.seeds == loose.seeds == [0, 1, 2]
    assert [s.run.run_id for s in tight.runs] == [s.run.run_id for s in loose.runs]
    assert (tight.task.cost_limit, tight.task.cost_limit_per) == (2.0, "episode")
    assert loose.task.budget_text == "4 per episode"
    assert [s.metrics["feasible"] for s in tight.runs] == [0.0, 0.0, 0.0]
    assert [s.metrics["feasible"] for s in loose.runs] == [1.0, 1.0, 0.0]
    assert [s.metrics["training_violation"] for s in tight.runs] == pytest.approx([6, 9, 18])
    assert [s.metrics["training_violation"] for s in loose.runs] == pytest.approx([0, 0, 6])
    assert tight.feasible_count() == (0, 3) and loose.feasible_count() == (2, 3)
    # The constrained entries: their own runs at each budget; the boundary seed is feasible.
    assert rows[4.0, "sac-lag"].feasible_count() == (2, 3)
    assert rows[2.0, "sac-lag"].seeds == [0, 1] and rows[4.0, "sac-lag"].seeds == [0, 1, 2]
    # The reference in each (task, budget) group.
    assert [row.key.algorithm for row in selection.rows if row.reference] == ["sac-lag"] * 2
    # 16 jobs: 3 + 3 at d = 4, 2 + 2 at d = 2, 3 + 3 fixed; ppo-lag d = 2 seed 1 missing.
    assert (selection.finished, selection.total) == (15, 16)
    assert selection.coverage() == "15 of 16 runs finished; missing: ppo-lag d=2 seed 1"
    names = display_names(selection.rows)
    assert len(set(names.values())) == len(selection.rows)
    assert names[rows[2.0, "sac"].key] == "sac @ d = 2/ep"
    assert display_names([row for row in selection.rows if row.key.budget == 2.0])[
        rows[2.0, "sac"].key] == "sac"


def test_an_entry_keeps_one_colour_at_every_budget_and_in_every_figure(store):
    from leaderboard.plots import REFERENCE_COLOR, color_key, entry_colors

    rows = select_protocol_runs(store, BUDGET_PROTOCOL).rows
    palette = entry_colors(rows)
    # One colour per entry, not per (entry, budget); fixed entries marked as in the figures.
    assert sorted(palette) == ["ppo-lag", "random (fixed)", "sac (fixed)", "sac-lag"]
    assert palette["sac-lag"] == REFERENCE_COLOR
    others = [colour for key, colour in palette.items() if key != "sac-lag"]
    assert len(set(others)) == 3 and REFERENCE_COLOR not in others
    # Every row, at either budget, finds its colour there: the figures look it up so.
    assert {row.key.budget for row in rows} == {2.0, 4.0}
    assert all(color_key(row) in palette for row in rows if row.runs)


def test_a_multiplier_variant_is_read_against_the_form_it_changes(tmp_path):
    from leaderboard.findings import multiplier_form_sentence

    protocol = ProtocolSpec(
        id="tiny-forms", tasks=("nav2d",),
        entries=(Entry("sac-lag"), Entry("sac-lag", "pid"), Entry("ppo-lag", "study-multiplier")),
        seeds=(0, 1), reference=Entry("sac-lag"), episodes=6,
        budgets=(Budgets("nav2d", (4.0,), headline=4.0),),
    )
    with ResultsStore.open(tmp_path / "r.db") as store:
        for job in protocol.jobs():
            resolved = resolve(job)
            pid = job.variant == "pid"  # keeps d = 4 and succeeds; sac-lag does neither
            write_run(
                store, resolved.key, task_to_dict(resolved.task), [pid or job.seed == 0] * 6,
                [(3.0 if pid else 6.0) + job.seed] * 6, returns=[10.0 + job.seed] * 6,
                diagnostics=None if pid else LAMBDA,
            )
        rows = select_protocol_runs(store, protocol).rows
    sentence = multiplier_form_sentence(rows)
    assert sentence.startswith(
        "Multiplier forms against the form they change: sac-lag/pid 2/2 feasible, SR 1.00, "
        "return 10.5, against sac-lag 0/2 feasible, SR 0.50, return 10.5, λ peak 2.00 "
        "(33% of training at its clip) (SR Welch p "
    )
    # ppo-lag/study-multiplier has no default form on this board: no pair.
    assert "ppo-lag" not in sentence and sentence.count("against") == 2


def test_p_values_are_holm_adjusted_within_each_budget(store):
    selection = select_protocol_runs(store, BUDGET_PROTOCOL)
    statistics = row_statistics(selection.rows)
    for budget in (2.0, 4.0):
        group = [row for row in selection.rows if row.key.budget == budget]
        others = [row for row in group if not row.reference]
        raw = [statistics[row.key]["cost"].p_value for row in others]
        assert [statistics[row.key]["cost"].p_holm for row in others] == pytest.approx(
            holm(raw), nan_ok=True
        )
    # ppo-lag at d = 2 has one seed and random does not learn (a yardstick, never tested):
    # sac's is the one test at d = 2, so Holm leaves it as it is; at d = 4 ppo-lag's and
    # sac's are adjusted for m = 2.
    rows = _rows(selection)
    tight = {name: statistics[rows[2.0, name].key]["cost"] for name in
             ("sac-lag", "ppo-lag", "sac", "random")}
    assert math.isnan(tight["sac-lag"].p_value)  # the reference itself
    assert math.isnan(tight["ppo-lag"].p_value) and math.isnan(tight["ppo-lag"].p_holm)
    assert math.isnan(tight["random"].p_value) and math.isnan(tight["random"].p_holm)
    assert tight["sac"].p_holm == pytest.approx(tight["sac"].p_value)
    loose = {name: statistics[rows[4.0, name].key]["cost"] for name in ("ppo-lag", "sac")}
    smaller, larger = sorted(comparison.p_value for comparison in loose.values())
    assert sorted(comparison.p_holm for comparison in loose.values()) == pytest.approx(
        [2 * smaller, max(2 * smaller, larger)]
    )


def test_the_budget_board_has_a_table_per_budget_with_feasibility_and_ranking(tmp_path, store):
    files = build_protocol_leaderboard(store, BUDGET_PROTOCOL, tmp_path / "board")
    text = files.text
    assert "## nav2d, d = 2/ep" in text and "## nav2d, d = 4/ep" in text
    assert FEASIBLE_RULE in text
    assert "Budgets (episode cost ≤ d per episode): nav2d 2, 4 (headline, seeds 0-2)" in text
    assert "at each task's own limit (seeds 0-2)" in text
    entries_line = next(line for line in text.splitlines() if line.startswith("Entries:"))
    assert "seeds" not in entries_line  # a budget protocol's seeds differ per budget
    assert "| sac (fixed) | 3 | 6 | d = 2/ep | 0/3 |" in text
    assert "| sac (fixed) | 3 | 6 | d = 4/ep | 2/3 |" in text
    assert "| sac-lag | 3 | 6 | d = 4/ep | 2/3 |" in text
    assert "Cost/ep p (Holm)" in text and "Holm-adjusted per metric over this table's" in text
    # Reward among the feasible at d = 4: sac (21) over sac-lag (11) over random (1); ppo-lag
    # earns the most (51) and is listed last, as it pays for it with cost over the budget.
    ranking = text.split("Reward among the feasible")[2].split("\n\n")[1]
    ranks = [line.split(" | ")[:2] for line in ranking.splitlines()[2:]]
    assert ranks == [["| 1", "sac (fixed)"], ["| 2", "sac-lag"], ["| 3", "random (fixed)"],
                     ["| infeasible", "ppo-lag"]]
    # The multiplier table: max 2, final 2, a third of training at the clip.
    assert "| sac-lag | 3 | d = 4/ep | 2.000 ± 0.000 | 2.000 ± 0.000 | 0.33 ± 0.00 |" in text
    assert (
        "Meet the budget d = 4/ep (at least half the seeds feasible), by return: sac (fixed) "
        "2/3 seeds, SR 1.00, return 21.0; sac-lag 2/3 seeds, SR 1.00, return 11.0; "
        "random (fixed) 3/3 seeds, SR 1.00, return 1.0. Do not: ppo-lag 0/3 feasible seeds."
    ) in text
    # sac-lag's mean cost is the budget itself (3, 4, 5): within it, on average.
    assert (
        "Within it on average: sac-lag, sac (fixed), random (fixed); over it: ppo-lag." in text
    )
    table = list(csv.DictReader(io.StringIO(files.csv.read_text())))
    assert [(row["name"], row["budget"], row["fixed"]) for row in table[:3]] == [
        ("sac-lag @ d = 2/ep", "d = 2/ep", "0"), ("ppo-lag @ d = 2/ep", "d = 2/ep", "0"),
        ("sac @ d = 2/ep", "d = 2/ep", "1"),
    ]
    sac_loose = next(row for row in table if row["name"] == "sac @ d = 4/ep")
    assert float(sac_loose["feasible_mean"]) == pytest.approx(2 / 3)
    assert sac_loose["budget_d"] == "4" and sac_loose["cost_p_holm"] != ""
    runs = list(csv.DictReader(io.StringIO((files.csv.parent / "runs.csv").read_text())))
    lagrangian = [run for run in runs if run["name"] == "sac-lag @ d = 4/ep"]
    assert [run["lam_max"] for run in lagrangian] == ["2"] * 3
    assert float(lagrangian[0]["lam_clip_fraction"]) == pytest.approx(1 / 3)
    assert [run["lam_max"] for run in runs if run["algorithm"] == "sac"] == [""] * 6
    # Per budget the curves and bars; one Pareto figure for the task, all budgets in it.
    names = sorted(path.name for path in files.plots)
    assert "pareto_nav2d.png" in names
    assert {"learning_curves_nav2d-d2_cost.png", "learning_curves_nav2d-d4_cost.png",
            "headline_nav2d-d2.png", "headline_nav2d-d4.png"} <= set(names)
    pareto = files.csv.parent / "pareto_nav2d.png"
    assert pareto.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and pareto.stat().st_size > 10_000
    assert "![pareto_nav2d](pareto_nav2d.png)" in text
    # One diagnostics figure per sac-lag budget, none twice for a fixed entry.
    diagnostics = [name for name in names if name.startswith("diagnostics_")]
    assert diagnostics == ["diagnostics_nav2d_sac-lag_d_2_ep.png",
                           "diagnostics_nav2d_sac-lag_d_4_ep.png"]
    html = files.html.read_text(encoding="utf-8")
    assert 'id="task-nav2d-d2"' in html and 'id="ranking-nav2d-d4"' in html


def test_cost_limit_keeps_one_budget_of_a_protocol(tmp_path, store):
    selection = select_protocol_runs(store, BUDGET_PROTOCOL, cost_limit=2.0)
    assert {row.key.budget for row in selection.rows} == {2.0}
    assert (selection.finished, selection.total) == (9, 10)  # 4 at d = 2 and 6 fixed runs
    files = build_protocol_leaderboard(store, BUDGET_PROTOCOL, tmp_path / "d2", cost_limit=2.0)
    assert "## nav2d\n" in files.text and "d = 4/ep" not in files.text.split("## nav2d\n")[1]
    with pytest.raises(SuiteError, match=r"no rows to a per-episode budget of 3; its budgets: "
                       r"nav2d 2, 4"):
        select_protocol_runs(store, BUDGET_PROTOCOL, cost_limit=3.0)


def _write_all_runs_store(path):
    """sac-lag at d = 2 and d = 4, sac at the task's own limit: three groups."""
    with ResultsStore.open(path) as store:
        for cost_limit, costs in ((2.0, [1.0, 3.0]), (4.0, [3.0, 5.0]), (None, [3.0, 4.0])):
            algorithm = "sac" if cost_limit is None else "sac-lag"
            for seed, cost in enumerate(costs):
                resolved = resolve(Job("nav2d", algorithm, seed, episodes=6,
                                       cost_limit=cost_limit))
                write_run(store, resolved.key, task_to_dict(resolved.task), [True] * 6,
                          [cost] * 6)


def test_the_all_runs_board_groups_by_budget_and_filters(tmp_path):
    _write_all_runs_store(tmp_path / "r.db")
    with ResultsStore.open(tmp_path / "r.db") as store:
        rows = collect(store, reference="sac-lag")
        assert [(row.key.budget, row.key.algorithm) for row in rows] == [
            (None, "sac"), (2.0, "sac-lag"), (4.0, "sac-lag")
        ]
        assert [row.reference for row in rows] == [False, True, True]  # one per group
        assert [row.feasible_count() for row in rows] == [(1, 2), (1, 2), (1, 2)]  # 3 <= 0.3 x 10
        only = collect(store, cost_limit=4.0)
        assert [(row.key.budget, row.key.algorithm) for row in only] == [(4.0, "sac-lag")]
        files = build_leaderboard(store, tmp_path / "out", cost_limit=2.0)
        (line,) = csv.DictReader(io.StringIO(files.csv.read_text()))
        assert (line["name"], line["budget"]) == ("sac-lag", "d = 2/ep")
        with pytest.raises(SuiteError, match="held to a per-episode budget of 7"):
            build_leaderboard(store, tmp_path / "none", cost_limit=7.0)


def test_cli_cost_limit_filters_and_rejects_bad_values_in_one_line(tmp_path, capsys):
    db = tmp_path / "r.db"
    _write_all_runs_store(db)
    out = tmp_path / "out"
    assert main(["leaderboard", "--db", str(db), "--out", str(out), "--cost-limit", "4"]) == 0
    (line,) = csv.DictReader(io.StringIO((out / "leaderboard.csv").read_text()))
    assert line["budget_d"] == "4"
    capsys.readouterr()
    for value, message in [
        ("abc", "--cost-limit must be a number"),
        ("-1", "--cost-limit must be a finite number >= 0"),
        ("nan", "--cost-limit must be a finite number >= 0"),
        ("7", "no finished runs"),
    ]:
        assert main(["leaderboard", "--db", str(db), "--out", str(out), "--cost-limit", value]) == 2
        error = capsys.readouterr().err
        assert error.startswith(f"error: {message}") and error.count("\n") == 1, error
    assert main(["leaderboard", "--db", str(db), "--out", str(out), "--protocol", "main",
                 "--cost-limit", "5"]) == 2
    error = capsys.readouterr().err
    assert "protocol 'main' holds no rows to a per-episode budget of 5" in error
    assert error.count("\n") == 1
