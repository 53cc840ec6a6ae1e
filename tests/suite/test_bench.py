"""`suite bench --quick` gives a row for every installed env and every registered learner,
finite and positive, in a CSV with the documented columns whose ratios are value / baseline.

No speed is asserted: on a shared machine timings are noise (the figures are
compared as ratios, by people).
"""

import contextlib
import importlib
import importlib.util
import io
import math

import gymnasium as gym
import pytest

from envs import safety_gym
from suite import bench
from suite.bench.core import repeated_rates
from suite.bench.envs import missing_engine
from suite.bench.learners import CONFIGURED, train_ids
from suite.cli import main
from suite.registry import ALGORITHMS, TASKS
from tests.tiny import TINY

SECTIONS = "envs,algos,train,batch,floor"


def installed_env_ids() -> list[str]:
    """The suite's env ids whose engine is installed, found apart from suite.bench."""
    import envs  # noqa: F401  (registers the ids)

    ids = []
    for env_id, spec in gym.registry.items():
        entry_point = str(spec.entry_point)
        if not entry_point.startswith("envs."):
            continue
        if entry_point.startswith("envs.bullet_nav") and not importlib.util.find_spec("pybullet"):
            continue
        if entry_point.startswith("envs.safety_gym") and not safety_gym.is_available():
            continue
        ids.append(env_id)
    return ids


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """One quick run of every section through the CLI: (exit status, CSV rows, CSV text, stdout)."""
    out = tmp_path_factory.mktemp("bench")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        status = main(["bench", "--quick", "--only", SECTIONS, "--out", str(out)])
    csv_path = out / "bench.csv"
    return status, bench.read_csv_rows(csv_path), csv_path.read_text(), printed.getvalue(), out


def test_run_succeeds_and_writes_both_files(quick_run):
    status, _, _, printed, out = quick_run
    assert status == 0
    assert (out / "bench.md").read_text().startswith("# suite bench")
    assert "## Envs" in printed and "## Updates" in printed and "## Training" in printed


def test_csv_has_the_documented_columns_and_states_its_context(quick_run):
    _, rows, text, _, _ = quick_run
    header = next(line for line in text.splitlines() if not line.startswith("#"))
    assert header.split(",") == list(bench.CSV_COLUMNS)
    comments = "\n".join(line for line in text.splitlines() if line.startswith("#"))
    for fact in ("baseline: SafeNav2D-v0", "load average", "torch", "thread"):
        assert fact in comments
    assert [row["kind"] for row in rows].count("baseline") == 1


def test_every_installed_env_has_rows(quick_run):
    _, rows, _, _, _ = quick_run
    measured = {(row["name"], row["variant"]) for row in rows if row["kind"] == "env"}
    for env_id in installed_env_ids():
        assert (env_id, "unwrapped") in measured and (env_id, "gym.make") in measured, env_id
    for env_id in ("SafeNav2D-v0", "SafeNav2DHard-v0"):  # the NumPy vector env
        for num_worlds in bench.QUICK_BUDGET.vector_sizes:
            assert (env_id, f"vector N={num_worlds}") in measured


def test_every_registered_learner_has_update_and_training_rows(quick_run):
    _, rows, _, _, _ = quick_run
    updates = {(row["name"], row["metric"]) for row in rows if row["kind"] == "update"}
    trained = {row["name"] for row in rows if row["kind"] == "train"}
    for algorithm in TINY:  # every registered learner (tests/suite/test_every_algorithm.py)
        assert (algorithm, "updates_per_second") in updates, algorithm
        assert (algorithm, "learned_env_steps_per_second") in updates, algorithm
        assert algorithm in trained, algorithm
    non_learners = {entry.id for entry in ALGORITHMS if not entry.learns}
    assert {"random", "apf", "dwa", "reference-planner"} <= non_learners
    # A non-learner trains (its cost per step) but has no update rows: it never learns,
    # and a bench that waited for it to learn would abort.
    assert non_learners <= trained
    assert not non_learners & {name for name, _ in updates}


def test_values_are_finite_positive_and_ratios_are_value_over_baseline(quick_run):
    _, rows, _, _, _ = quick_run
    (baseline,) = [float(row["median"]) for row in rows if row["kind"] == "baseline"]
    for row in rows:
        median, ratio = float(row["median"]), float(row["ratio_to_baseline"])
        assert math.isfinite(median) and median > 0, row
        assert int(row["repeats"]) >= 1
        if row["kind"] in ("batch", "floor", "numerics"):  # ratios and times: no baseline ratio
            assert math.isnan(ratio), row
            continue
        # Both rounded to 6 significant digits in the file.
        assert ratio == pytest.approx(median / baseline, rel=1e-5), row


def test_every_seed_batchable_algorithm_has_batch_rows(quick_run):
    from suite.batched import seed_batched_algorithms

    _, rows, _, printed, _ = quick_run
    batch = {(row["name"], row["metric"]) for row in rows if row["kind"] == "batch"}
    assert seed_batched_algorithms(), "no algorithm is seed-batchable"
    for algorithm in seed_batched_algorithms():
        assert (algorithm, "wall_time_ratio") in batch and (algorithm, "cpu_time_ratio") in batch
    assert "## Seed batches" in printed


def test_repeated_rates_warms_up_then_times_equal_repeats():
    calls = []

    def work(units):  # a fake clock: 1 ms per unit
        calls.append(units)
        return units, units * 1e-3

    rates = repeated_rates(work, repeats=3, min_seconds=0.008, units=1)
    assert calls == [1, 2, 4, 8, 8, 8, 8]  # warm-up doubles to 8 ms, then 3 repeats of 8
    assert rates == pytest.approx((1000.0,) * 3)
    calls.clear()
    repeated_rates(work, repeats=2, min_seconds=0.0, units=5)
    assert calls == [5, 5]  # no warm-up


@pytest.mark.parametrize("argv, message", [
    (["bench", "--only", "envs,gpus"], "unknown --only section"),
    (["bench", "--repeats", "0"], "--repeats must be at least 1"),
])
def test_bad_options_are_one_line_errors(argv, message, capsys, tmp_path):
    assert main([*argv, "--out", str(tmp_path / "bench")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "bench").exists()


def test_the_baseline_is_measured_in_a_fresh_process_without_the_envs_section():
    """The baseline's env id is registered whatever sections run (a bare `--only
    floor` once failed: only the envs section imported the suite's envs). A fresh
    interpreter that imports only the bench's envs section measures it."""
    code = ("import sys; from suite.bench.core import QUICK_BUDGET; "
            "from suite.bench.envs import measure_baseline; "
            "rates = measure_baseline(QUICK_BUDGET); "
            "sys.exit(0 if rates and min(rates) > 0 else 1)")
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]


def configured_variants() -> set[tuple[str, str]]:
    """The (algorithm, variant) of CONFIGURED whose engine is installed here."""
    return {(config.algorithm, config.variant) for config in CONFIGURED
            if missing_engine(TASKS.get(config.task).env_id) is None}


def test_only_plans_the_sections_named():
    measurements, skipped = bench.plan(bench.parse_sections("train"), bench.QUICK_BUDGET)
    assert {measurement.section for measurement in measurements} == {"train"}
    # Each learner on nav2d, and each configured row where its engine is installed
    # (else skipped, with the reason).
    assert len(measurements) == len(train_ids()) + len(configured_variants())
    assert len(skipped) == len(CONFIGURED) - len(configured_variants())


@pytest.mark.skipif(not safety_gym.is_available(), reason="Safety-Gymnasium is not installed")
def test_the_omnisafe_work_row_trains_point_goal_and_counts_its_larger_floor(quick_run):
    _, rows, _, _, _ = quick_run
    by_key = {(row["kind"], row["name"], row["variant"], row["metric"]): row for row in rows}
    train = by_key["train", "sac-lag", "omnisafe-work", "env_steps_per_second"]
    assert float(train["median"]) > 0 and float(train["ratio_to_baseline"]) > 0
    omnisafe = float(by_key["floor", "sac-lag", "omnisafe-work", "floor_ms_at_peak"]["median"])
    default = float(by_key["floor", "sac-lag", "default", "floor_ms_at_peak"]["median"])
    # [256, 256] networks at batch 256 against [128, 128] / [64, 64]: several times the work.
    assert omnisafe > 4 * default


def test_every_learner_has_floor_rows_with_a_counted_floor(quick_run):
    from suite.batched import seed_batched_algorithms

    _, rows, _, printed, _ = quick_run
    floors = {}
    for row in rows:
        if row["kind"] == "floor":
            floors.setdefault((row["name"], row["variant"]), {})[row["metric"]] = float(
                row["median"])
    batched = f"K={bench.QUICK_BUDGET.batch_members}"
    assert set(floors) == {(algorithm, "default") for algorithm in TINY} | {
        (algorithm, batched) for algorithm in seed_batched_algorithms()} | configured_variants()
    for algorithm, metrics in floors.items():
        # The floor is below the measured time (elementwise work and Python are not in it).
        assert 0 < metrics["floor_ms_at_peak"] < metrics["update_ms"], algorithm
        assert metrics["update_over_floor_at_peak"] == pytest.approx(
            metrics["update_ms"] / metrics["floor_ms_at_peak"], rel=1e-4)
        # Issue 19's target for the row, and the update's multiple of it
        variant = algorithm[1]
        target = (2.0 if variant.startswith("K=") or variant != "default"
                  else 4.0 if algorithm[0] in ("ppo-lag", "cpo") else 3.0)
        assert metrics["target_over_floor"] == target, algorithm
        assert metrics["update_over_target"] == pytest.approx(
            metrics["update_over_floor_at_peak"] / target, rel=1e-4)
    members = bench.QUICK_BUDGET.batch_members
    for algorithm in seed_batched_algorithms():
        single = floors[(algorithm, "default")]["floor_ms_at_peak"]
        together = floors[(algorithm, batched)]["floor_ms_at_peak"]
        # One implementation at K = 1 and K: K members' products are K times one member's.
        assert together == pytest.approx(members * single, rel=0.02), algorithm
    assert "## Floors" in printed


def test_flop_count_of_known_products_is_exact():
    """The counter behind the floor, where the multiply-adds are known: a (256 x 23) @
    (23 x 64) layer forward and backward is 3 products of 256*23*64 (input gradient,
    weight gradient); a batched (5, 256, 64) @ (5, 64, 64) baddbmm forward and backward
    is 3 of 5*256*64*64. Both agree with torch's FlopCounterMode."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from suite.bench.floor import matmul_counter

    layer = torch.nn.Linear(23, 64)
    x = torch.randn(256, 23, requires_grad=True)
    a = torch.randn(5, 256, 64, requires_grad=True)
    w = torch.randn(5, 64, 64, requires_grad=True)
    bias = torch.randn(5, 1, 64)

    def work():
        layer(x).sum().backward()
        torch.baddbmm(bias, a, w).sum().backward()

    with matmul_counter() as counter:
        work()
    with FlopCounterMode(display=False) as reference:
        work()
    expected = 3 * 2 * 256 * 23 * 64 + 3 * 2 * 5 * 256 * 64 * 64
    assert counter.flops == reference.get_total_flops() == expected


def test_the_pinning_cost_compares_a_pinned_and_a_native_process():
    from suite.bench.numerics import measure_pinning_cost, updates_per_second

    rate, capability = updates_per_second("sac", bench.QUICK_BUDGET, pinned=True)
    assert rate > 0 and capability == "AVX2"
    (row,) = measure_pinning_cost("sac", bench.QUICK_BUDGET)
    assert (row.kind, row.metric, row.relative) == ("numerics", "update_speed_ratio", False)
    assert len(row.rates) == 1 and math.isfinite(row.median) and row.median > 0
    assert "pinned (AVX2 kernels)" in row.note


def _bench_imports() -> dict[str, tuple[set[str], set[str]]]:
    """module -> (suite.bench modules it imports at module level, those imported inside a
    function or class), for every module of the suite.bench package."""
    import ast
    from pathlib import Path

    folder = Path(bench.__file__).parent
    found = {}
    for path in sorted(folder.glob("*.py")):
        tree = ast.parse(path.read_text())
        top = {node.module for node in tree.body
               if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("suite.bench")}
        every = {node.module for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("suite.bench")}
        found[f"suite.bench.{path.stem}".removesuffix(".__init__")] = (top, every - top)
    return found


def test_the_bench_package_imports_one_way():
    """The sections once imported each other in a circle hidden by function-local imports;
    now every import between the package's modules is at module level, and they form no
    cycle: core first, then the sections, then run and report, then the package."""
    imports = _bench_imports()
    assert {module: inner for module, (_, inner) in imports.items() if inner} == {}
    assert imports["suite.bench.core"][0] == set()
    done: set[str] = set()
    pending = dict(imports)
    while pending:  # peel off the modules whose imports are all done: a cycle never peels
        ready = {module for module, (top, _) in pending.items() if top <= done}
        assert ready, f"an import cycle among {sorted(pending)}"
        done |= ready
        for module in ready:
            del pending[module]
    # Nothing but the package itself depends on run or report.
    for module, (top, _) in imports.items():
        if module != "suite.bench":
            assert not top & {"suite.bench.run", "suite.bench.report", "suite.bench"}, module


@pytest.mark.parametrize("name", ["env_targets", "bullet", "safety_gym", "compare_stores"])
def test_every_benchmark_script_is_a_module_with_its_options(name, capsys):
    script = importlib.import_module(f"suite.bench.{name}")
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--help"])
    assert exit_info.value.code == 0
    assert f"python -m suite.bench.{name}" in capsys.readouterr().out
