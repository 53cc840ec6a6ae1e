"""Seed batches in the runner: planning (suite.planning), batch checkpoints and resume,
the execution mode in the store, and `suite run` batching by default."""

from __future__ import annotations

import dataclasses
import io
from typing import ClassVar

import gymnasium as gym
import pytest
from rich.console import Console

import tests.suite.test_batched_training  # noqa: F401  (registers random-length-test)
from suite.batched import seed_batched_algorithms, train_seed_batched
from suite.checkpoints import CheckpointDir
from suite.cli import main
from suite.driver import run_jobs
from suite.errors import SuiteError
from suite.executors import LocalExecutor, SeedBatch
from suite.planning import board_stages, plan_units
from suite.progress import RunProgress
from suite.registry import TASKS, register_task
from suite.runner import Job, RunOptions, resolve
from suite.store import ResultsStore
from tests.interrupts import Interrupted, raise_after
from tests.lockstep import outcome
from tests.tiny import TINY


class UnpicklableEnv(gym.Wrapper):
    """nav2d holding a lambda: like a plugin's env holding a native handle, it cannot be
    pickled."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self) -> None:
        import envs  # noqa: F401

        super().__init__(gym.make("SafeNav2D-v0"))
        self.native_handle = lambda: None


ENV_ID = "SuiteTestUnpicklable-v0"
if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="tests.suite.test_seed_batch_runner:UnpicklableEnv")
UNPICKLABLE = dataclasses.replace(
    TASKS.get("nav2d"), id="unpicklable-test", env_id=ENV_ID, eval_episodes=0
)
if UNPICKLABLE.id not in TASKS.ids():
    register_task(UNPICKLABLE)


def _jobs(seeds, task="random-length-test", algorithm="sac", episodes=None):
    return [
        Job(task, algorithm, seed, episodes=episodes, overrides=TINY[algorithm]) for seed in seeds
    ]


# -- planning ------------------------------------------------------------------------


def _plan(jobs, **settings):
    settings = {"max_members": 8, "workers": 1, "checkpoints": False, **settings}
    return plan_units([resolve(job) for job in jobs], **settings)


def _seeds(unit):
    return [job.seed for job in unit.jobs] if isinstance(unit, SeedBatch) else unit.seed


def test_seeds_of_one_job_form_one_batch_and_other_algorithms_run_alone():
    jobs = _jobs(range(5)) + _jobs((0, 1), algorithm="ppo-lag")
    units, notes = _plan(jobs)
    assert [_seeds(unit) for unit in units] == [[0, 1, 2, 3, 4], 0, 1]
    assert notes == []


def test_jobs_at_two_budgets_never_share_a_batch():
    """A seed batch trains every member under its first job's task: jobs held to another
    --cost-limit are another batch (the bug that mixed d = 16 and d = 8 runs)."""
    jobs = [dataclasses.replace(job, cost_limit=16.0) for job in _jobs(range(3))] + [
        dataclasses.replace(job, cost_limit=8.0) for job in _jobs(range(3))
    ]
    units, _ = _plan(jobs)
    assert sorted((unit.jobs[0].cost_limit, _seeds(unit)) for unit in units) == [
        (8.0, [0, 1, 2]), (16.0, [0, 1, 2])
    ]
    assert all(len({job.cost_limit for job in unit.jobs}) == 1 for unit in units)


def test_batches_are_at_most_max_members_and_even():
    units, _ = _plan(_jobs(range(7)), max_members=4)
    assert [_seeds(unit) for unit in units] == [[0, 1, 2, 3], [4, 5, 6]]
    units, _ = _plan(_jobs(range(5)), max_members=1)
    assert [_seeds(unit) for unit in units] == [0, 1, 2, 3, 4]


def test_batches_split_until_every_worker_has_a_unit():
    units, _ = _plan(_jobs(range(5)), workers=2)
    assert [_seeds(unit) for unit in units] == [[0, 1, 2], [3, 4]]
    units, _ = _plan(_jobs((0, 1)), workers=4)  # no batch below one seed
    assert sorted(_seeds(unit) for unit in units) == [0, 1]


def test_units_run_longest_first_by_what_the_store_knows():
    jobs = _jobs((0, 1)) + _jobs((0,), algorithm="ppo-lag") + _jobs((0,), algorithm="cpo")
    costs = {("random-length-test", "cpo"): 10.0, ("random-length-test", "ppo-lag"): 1.0}
    units, _ = _plan(jobs, known_cost=lambda item: costs.get((item.job.task,
                                                               item.job.algorithm)))
    assert [_seeds(unit) for unit in units] == [0, 0, [0, 1]]
    assert [unit.algorithm for unit in units[:2]] == ["cpo", "ppo-lag"]  # sac's cost unknown
    # With nothing in the store, the registry's hints: CVPO (7x SAC) before SAC, SAC's
    # batch before single PPO-Lag seeds (0.3x).
    jobs = _jobs((0,), algorithm="ppo-lag") + _jobs((0, 1)) + _jobs((0,), algorithm="cvpo")
    units, _ = _plan(jobs)
    assert [_seeds(unit) for unit in units] == [0, [0, 1], 0]
    assert units[0].algorithm == "cvpo" and units[2].algorithm == "ppo-lag"


def test_a_units_cost_is_its_members_worker_time():
    # A batch of two at 1.0 worker s per episode each (2.0 in all) before a single job at
    # 1.5; the members' shares add up, as a batch's wall time is their sum.
    jobs = _jobs((0, 1)) + _jobs((0,), algorithm="ppo-lag")
    rates = {"sac": 1.0, "ppo-lag": 1.5}
    units, _ = _plan(jobs, known_cost=lambda item: rates[item.job.algorithm])
    assert [_seeds(unit) for unit in units] == [[0, 1], 0]


def test_the_store_orders_an_algorithm_it_knows_only_on_another_task(tmp_path):
    """CVPO done on nav2d only, PPO-Lag on nav2d-hard too: the grid's CVPO batch on
    nav2d-hard still goes first (by CVPO's nav2d rate), not after every known unit."""
    from suite.config import config_to_dict
    from suite.runner import task_to_dict
    from suite.status import WorkRates

    def done(store, job, wall):
        item = resolve(job)
        run_id = store.start_run(item.key, episodes_budget=item.task.episodes,
                                 config=config_to_dict(item.config),
                                 task_spec=task_to_dict(item.task), code_version="test")
        store.finish_run(run_id, [], [], wall_seconds=wall, env_steps=0)

    with ResultsStore.open(tmp_path / "r.db") as store:
        done(store, Job("nav2d", "cvpo", 0, episodes=10), 100.0)  # 10 s per episode
        done(store, Job("nav2d-hard", "ppo-lag", 0, episodes=10), 1.0)  # 0.1
        rates = WorkRates(store.runs(status="done"))
    jobs = [Job("nav2d-hard", "ppo-lag", 1, episodes=10),
            *(Job("nav2d-hard", "cvpo", seed, episodes=10) for seed in (1, 2))]
    units, _ = _plan(jobs, known_cost=rates.per_episode)
    assert isinstance(units[0], SeedBatch) and units[0].jobs[0].algorithm == "cvpo"
    assert units[1].algorithm == "ppo-lag"


def test_an_unpicklable_env_is_not_batched_while_checkpoints_are_on():
    jobs = _jobs((0, 1), task="unpicklable-test")
    units, notes = _plan(jobs, checkpoints=True)
    assert [_seeds(unit) for unit in units] == [0, 1]
    assert len(notes) == 1 and "cannot be pickled" in notes[0] and "--checkpoint-every 0" in notes[0]
    units, notes = _plan(jobs, checkpoints=False)
    assert [_seeds(unit) for unit in units] == [[0, 1]] and notes == []


def test_a_checkpointed_batch_is_planned_again_whole():
    jobs = _jobs(range(4))
    saved = {0: "b.pt", 2: "b.pt"}  # an interrupted batch of seeds 0 and 2
    units, _ = _plan(jobs, saved_batch=lambda item: saved.get(item.job.seed))
    assert sorted(map(str, (_seeds(unit) for unit in units))) == ["[0, 2]", "[1, 3]"]


# -- boards in stages (suite run --protocol all) -----------------------------------------

RATES = {"sac": 1.0, "ppo-lag": 3.0, "cpo": 2.0}  # worker seconds per episode


def _known(item):
    return RATES.get(item.job.algorithm)


def test_boards_finish_least_work_first_and_a_shared_job_counts_once():
    sac, ppo = _jobs((0, 1), episodes=10), _jobs((0,), algorithm="ppo-lag", episodes=10)
    cpo = _jobs((0,), algorithm="cpo", episodes=10)
    boards = [("big", sac + ppo), ("small", cpo), ("shares", sac[:1] + cpo)]
    pending = [resolve(job) for job in sac + ppo + cpo]
    stage, order = board_stages(boards, pending, _known)
    # small: 20 s; shares: 10 s once small has taken cpo; big: 10 + 30 s.
    assert order == [("small", 20.0), ("shares", 10.0), ("big", 40.0)]
    assert [stage[job] for job in cpo + sac + ppo] == [0, 1, 2, 2]
    # A board whose jobs are all done (not pending) has no stage; an unknown rate, no time.
    stage, order = board_stages([("done", sac), ("other", ppo)], [resolve(ppo[0])], _known)
    assert order == [("other", 30.0)] and stage == {ppo[0]: 0}
    assert board_stages([("b", ppo)], [resolve(ppo[0])])[1] == [("b", None)]


def test_a_lower_stage_runs_first_and_a_batch_keeps_to_its_stage():
    jobs = _jobs(range(4), episodes=10) + _jobs((0,), algorithm="ppo-lag", episodes=10)
    stage = {jobs[0]: 1, jobs[1]: 1, jobs[2]: 0, jobs[3]: 0, jobs[4]: 1}
    units, _ = _plan(jobs, known_cost=_known, stage=stage)
    # Stage 0's batch first though PPO-Lag's job is longer; stage 1's longest first.
    assert [_seeds(unit) for unit in units] == [[2, 3], 0, [0, 1]]
    assert units[1].algorithm == "ppo-lag"
    # Without stages: one batch of four, longest first.
    units, _ = _plan(jobs, known_cost=_known)
    assert [_seeds(unit) for unit in units] == [[0, 1, 2, 3], 0]
    # An interrupted batch across two stages stays whole, to resume, in its first stage.
    saved = {1: "b.pt", 2: "b.pt"}
    units, _ = _plan(jobs, known_cost=_known, stage=stage,
                     saved_batch=lambda item: saved.get(item.job.seed)
                     if item.job.algorithm == "sac" else None)
    assert [_seeds(unit) for unit in units] == [[1, 2], 3, 0, 0]
    assert [unit.algorithm for unit in units[1:]] == ["sac", "ppo-lag", "sac"]


def test_the_driver_runs_board_by_board_and_says_the_order(tmp_path):
    first = [Job("nav2d", "random", seed, episodes=2) for seed in (0, 1)]
    second = [Job("nav2d", "random", seed, episodes=3) for seed in (2, 3)]
    console = Console(file=io.StringIO(), width=200)
    with ResultsStore.open(tmp_path / "r.db") as store:
        with RunProgress(console=Console(file=io.StringIO())) as progress:
            done = run_jobs([resolve(first[0])], store, LocalExecutor(1), progress)
        assert len(done.finished) == 1  # the store now knows random's rate
        with RunProgress(console=console) as progress:
            summary = run_jobs([resolve(job) for job in second + first], store,
                               LocalExecutor(1), progress,
                               boards=[("long", second), ("short", first)])
    assert summary.finished == [first[1], *second]  # the short board's job first
    said = console.file.getvalue()
    assert "boards in the order they finish (worker time left): short 0:" in said
    assert ", long 0:" in said
    assert said.index("board complete short") < said.index("board complete long")


# -- checkpoints of a batch ------------------------------------------------------------


def test_an_interrupted_batch_resumes_to_the_uninterrupted_result(tmp_path):
    """Three members of different episode lengths, a checkpoint about every 2 episodes
    per member (mid-episode for most of them), killed after 15 episodes in all: the
    resumed batch ends with every member's records, diagnostics and held-out episodes
    equal to the uninterrupted batch's, bit for bit."""
    jobs = _jobs((0, 1, 2), episodes=10)
    uninterrupted = train_seed_batched(jobs)
    options = RunOptions(str(tmp_path), checkpoint_every=2, code_version="test")
    with pytest.raises(Interrupted):
        train_seed_batched(jobs, raise_after(15), options)
    keys = [resolve(job).key for job in jobs]
    directory = CheckpointDir(tmp_path)
    assert directory.load_batch(keys, "test") is not None
    saved = [directory.episodes(key) for key in keys]
    assert sum(saved) >= 12 and all(0 < done < 10 for done in saved)  # mid-run for each

    resumed = train_seed_batched(jobs, None, options)
    assert [outcome(result) for result in resumed] == [outcome(r) for r in uninterrupted]
    assert all(any(result.diagnostics) for result in resumed)


@pytest.mark.parametrize("algorithm", seed_batched_algorithms())
def test_every_batched_algorithm_resumes_exactly(tmp_path, algorithm):
    jobs = _jobs((0, 1), algorithm=algorithm, episodes=8)
    uninterrupted = train_seed_batched(jobs)
    options = RunOptions(str(tmp_path), checkpoint_every=2, code_version="test")
    with pytest.raises(Interrupted):
        train_seed_batched(jobs, raise_after(11), options)
    assert CheckpointDir(tmp_path).load_batch([resolve(job).key for job in jobs], "test")
    resumed = train_seed_batched(jobs, None, options)
    assert [outcome(result) for result in resumed] == [outcome(r) for r in uninterrupted]
    assert all(any(result.diagnostics) for result in resumed)


def test_a_batch_checkpoint_of_another_version_restarts_the_batch(tmp_path):
    jobs = _jobs((0, 1), episodes=4)
    options = RunOptions(str(tmp_path), checkpoint_every=1, code_version="old")
    with pytest.raises(Interrupted):
        train_seed_batched(jobs, raise_after(5), options)
    keys = [resolve(job).key for job in jobs]
    assert CheckpointDir(tmp_path).load_batch(keys, "new") is None
    assert not list(tmp_path.glob("*.pt")) and not list(tmp_path.glob("*.json"))


def test_a_batch_of_an_unpicklable_env_refuses_checkpoints():
    options = RunOptions("/nonexistent", checkpoint_every=1, code_version="test")
    with pytest.raises(SuiteError, match="cannot be pickled.*--seed-batch 1"):
        train_seed_batched(_jobs((0, 1), task="unpicklable-test"), None, options)


# -- the driver and the CLI ------------------------------------------------------------


def test_the_driver_stores_each_member_as_its_own_run_with_its_execution(tmp_path):
    jobs = _jobs((0, 1, 2), episodes=3)
    expected = train_seed_batched(jobs)
    with ResultsStore.open(tmp_path / "r.db") as store, RunProgress() as progress:
        summary = run_jobs(
            [resolve(job) for job in jobs], store, LocalExecutor(workers=1), progress,
            seed_batch=8,
        )
        assert sorted(job.seed for job in summary.finished) == [0, 1, 2]
        runs = store.runs()
        assert [(run.key.seed, run.execution) for run in runs] == [
            (seed, "seed-batch of 3") for seed in (0, 1, 2)
        ]
        for run, result in zip(runs, expected):
            assert store.episodes(run.run_id) == result.episodes
            stored = store.evals(run.run_id)  # the evals table keeps no step counts
            assert [(e.episode_return, e.length) for e in stored] == [
                (e.episode_return, e.length) for e in result.evals
            ]
            assert run.env_steps == result.env_steps


def test_suite_run_batches_seeds_by_default_and_not_with_seed_batch_1(tmp_path, capsys):
    settings = ["--set", "warmup_steps=64", "--set", "batch_size=32",
                "--set", "actor_hidden=[16]", "--set", "critic_hidden=[16]"]  # TINY_SAC
    common = ["run", "--task", "random-length-test", "--algo", "sac", "--seeds", "0-1",
              "--episodes", "2", "--workers", "1", *settings]
    assert main([*common, "--db", str(tmp_path / "a.db")]) == 0
    assert main([*common, "--db", str(tmp_path / "b.db"), "--seed-batch", "1"]) == 0
    with ResultsStore.open(tmp_path / "a.db") as store:
        assert {run.execution for run in store.runs()} == {"seed-batch of 2"}
    with ResultsStore.open(tmp_path / "b.db") as store:
        assert {run.execution for run in store.runs()} == {"single"}
    assert "1 seed batch(es) of 2 job(s)" in capsys.readouterr().err
    assert main([*common, "--db", str(tmp_path / "c.db"), "--seed-batch", "0"]) == 2
    assert "--seed-batch must be at least 1" in capsys.readouterr().err

