"""`suite status`: each job's state from the store's rows, heartbeats and driver ids."""

import time

import pytest

from suite.config import config_to_dict
from suite.runner import Job, resolve, task_to_dict
from suite.status import STALE_SECONDS, job_statuses, render_statuses, worker_seconds
from suite.store import ResultsStore


def _start(store, item):
    return store.start_run(item.key, episodes_budget=item.task.episodes,
                           config=config_to_dict(item.config), task_spec=task_to_dict(item.task),
                           code_version="test")


def test_states_from_rows_heartbeats_and_the_driver(tmp_path):
    jobs = [resolve(Job("nav2d", "random", seed, episodes=4)) for seed in range(5)]
    with ResultsStore.open(tmp_path / "r.db") as store:
        running, queued, failed, done = (_start(store, item) for item in jobs[:4])
        store.heartbeat({running: 3, queued: None})
        store.fail_run(failed, "Traceback (most recent call last):\n  ...\nRuntimeError: boom")
        store.finish_run(done, [], [], wall_seconds=1.0, env_steps=0)
        now = time.time()
        states = [status.state for status in job_statuses(jobs, store, now=now)]
        assert states == ["running", "queued", "failed", "done", "missing"]
        statuses = job_statuses(jobs, store, now=now)
        assert statuses[0].episodes_done == 3
        assert statuses[2].error == "RuntimeError: boom"
        # No heartbeat for longer than STALE_SECONDS: its `suite run` is gone.
        later = job_statuses(jobs, store, now=now + STALE_SECONDS + 1)
        assert [status.state for status in later[:2]] == ["interrupted", "interrupted"]
        text = render_statuses(statuses, "jobs")
        # 0.25 s per episode from the done run: 1 + 4 + 4 + 4 episodes left.
        assert text.splitlines()[0] == ("jobs: 5 job(s): 1 done (0:01 of worker time), 1 failed, "
                                        "1 running, 1 queued, 1 missing; about 0:03 of worker "
                                        "time left at the done runs' rates")
        assert "running     nav2d random seed 0 (3/4 episodes)" in text


def test_worker_time_shares_a_seed_batch_among_its_seeds(tmp_path):
    jobs = [resolve(Job("nav2d", "random", seed, episodes=4)) for seed in range(4)]
    with ResultsStore.open(tmp_path / "r.db") as store:
        for item in jobs[:3]:  # a batch of 3 that took 600 s
            store.finish_run(_start(store, item), [], [], wall_seconds=600.0, env_steps=0,
                             execution="seed-batch of 3")
        store.finish_run(_start(store, jobs[3]), [], [], wall_seconds=90.0, env_steps=0)
        assert [worker_seconds(store.find(item.key)) for item in jobs] == [200.0] * 3 + [90.0]
        first_line = render_statuses(job_statuses(jobs, store), "jobs").splitlines()[0]
    assert first_line == "jobs: 4 job(s): 4 done (11:30 of worker time)"


def test_the_worker_time_left_goes_by_the_done_runs_rates(tmp_path):
    done = [resolve(Job("nav2d", "random", seed, episodes=4)) for seed in range(2)]
    same = resolve(Job("nav2d", "random", 2, episodes=4))
    longer = resolve(Job("point-goal1-full", "random", 0, episodes=4))  # 1000-step episodes
    unknown = resolve(Job("nav2d", "sac", 0, episodes=4))
    with ResultsStore.open(tmp_path / "r.db") as store:
        for item, seconds in zip(done, (6.0, 10.0)):  # 2 s per episode on nav2d
            store.finish_run(_start(store, item), [], [], wall_seconds=seconds, env_steps=0)
        statuses = job_statuses([*done, same, longer, unknown], store)
    # The same task: 4 episodes at 2 s. Another task: by the step caps, 1000 against 300.
    estimates = [status.estimate_seconds for status in statuses[2:4]]
    assert estimates == pytest.approx([8.0, 8.0 * 1000 / 300])
    assert statuses[4].estimate_seconds is None  # no done run of sac anywhere
    assert render_statuses(statuses, "jobs").splitlines()[0] == (
        "jobs: 5 job(s): 2 done (0:16 of worker time), 3 missing; about 0:35 of worker time "
        "left at the done runs' rates (1 job(s) with none to go by)"
    )
    # On 5 workers that stay busy, a fifth of the wall time (about 35 s of worker time).
    assert render_statuses(statuses, "jobs", workers=5).splitlines()[0].endswith(
        "(1 job(s) with none to go by), at best 0:07 on 5 workers"
    )


def test_another_task_of_the_same_env_goes_before_other_engines(tmp_path):
    """MuJoCo's steps cost what they cost: point-goal1-full's estimate comes from
    point-goal1's runs (the same env, per step cap), not from nav2d's."""
    nav2d = resolve(Job("nav2d", "random", 0, episodes=4))  # 1 s per episode of 300 steps
    study = resolve(Job("point-goal1", "random", 0, episodes=3))  # 6 s per 300 steps
    standard = resolve(Job("point-goal1-full", "random", 0, episodes=2))  # 1000 steps
    with ResultsStore.open(tmp_path / "r.db") as store:
        store.finish_run(_start(store, nav2d), [], [], wall_seconds=4.0, env_steps=0)
        store.finish_run(_start(store, study), [], [], wall_seconds=18.0, env_steps=0)
        (status,) = job_statuses([standard], store)
    assert status.estimate_seconds == pytest.approx(2 * 6.0 * 1000 / 300)


def test_a_run_whose_driver_process_is_gone_is_interrupted(tmp_path):
    (item,) = [resolve(Job("nav2d", "random", 0, episodes=4))]
    with ResultsStore.open(tmp_path / "r.db") as store:
        run_id = _start(store, item)
        store.heartbeat({run_id: 1})
        with store._connection:  # as if another, finished process on this host had started it
            host = store.find(item.key).driver.rpartition(":")[0]
            store._connection.execute("UPDATE runs SET driver=? WHERE run_id=?",
                                      (f"{host}:{2**22 + 12345}", run_id))
        (status,) = job_statuses([item], store)
        assert status.state == "interrupted"


def test_the_store_summary_counts_interrupted_and_running_runs(tmp_path, capsys):
    from suite.cli import main

    jobs = [resolve(Job("nav2d", "random", seed, episodes=4)) for seed in range(3)]
    db = tmp_path / "r.db"
    with ResultsStore.open(db) as store:
        interrupted, running, done = (_start(store, item) for item in jobs)
        store.heartbeat({running: 2})
        with store._connection:  # its heartbeat long past: its `suite run` is gone
            store._connection.execute("UPDATE runs SET heartbeat_at=? WHERE run_id=?",
                                      (time.time() - 2 * STALE_SECONDS, interrupted))
        store.finish_run(done, [], [], wall_seconds=1.0, env_steps=0)
    assert main(["status", "--db", str(db)]) == 0
    assert "3 run(s) in all, 1 done, 1 running, 1 interrupted." in capsys.readouterr().out


def test_an_interrupted_grid_says_which_runs_can_resume(tmp_path):
    from suite.checkpoints import CheckpointDir
    from suite.cli import interrupted_message
    from suite.rollout import TrainResult, TrainState
    from suite.runner import RunOptions

    jobs = [resolve(Job("nav2d", "random", seed, episodes=4)) for seed in range(3)]
    options = RunOptions(checkpoint_dir=str(tmp_path / "ckpt"), checkpoint_every=2)
    with ResultsStore.open(tmp_path / "r.db") as store:
        store.finish_run(_start(store, jobs[0]), [], [], wall_seconds=1.0, env_steps=0)
        text = interrupted_message("r.db", jobs, store, options)
        assert "none of the 2 unfinished had reached a checkpoint; they start again" in text
        state = TrainState(TrainResult(), env_rng={})
        CheckpointDir(options.checkpoint_dir).save(jobs[1].key, "v", {}, state)
        text = interrupted_message("r.db", jobs, store, options)
        assert "1 of the 2 unfinished resume from a checkpoint, the others start again" in text
