"""A seed batch on each engine's env checkpoints mid-run and resumes to the uninterrupted
result, bit for bit: the PyBullet worlds (kinematic and dynamic) and Safety-Gymnasium's
PointGoal1, whose envs pickle as their episode's replay (envs.episode_replay); and the
planner batches them with checkpoints on."""

from __future__ import annotations

import dataclasses

import pytest

from suite.batched import env_snapshots_supported, train_seed_batched
from suite.checkpoints import CheckpointDir
from suite.executors import SeedBatch
from suite.planning import plan_units
from suite.registry import TASKS, register_task
from suite.runner import Job, RunOptions, resolve
from tests.engines import needs_bullet, needs_safety_gym
from tests.interrupts import Interrupted, raise_after
from tests.lockstep import outcome
from tests.tiny import TINY

ENGINE_TASKS = [
    pytest.param("bullet-nav", marks=needs_bullet),
    pytest.param("bullet-nav-hard", marks=needs_bullet),
    pytest.param("bullet-nav-dynamic", marks=needs_bullet),
    # About 25 s (three SAC batches on MuJoCo): in the slow set; the default tests pickle
    # and replay the same env in tests/envs/test_env_snapshots.py. point-goal1-full: same env.
    pytest.param("point-goal1", marks=[needs_safety_gym, pytest.mark.slow]),
]


def _short(task_id: str) -> str:
    """The task with 60-step episodes and no held-out episodes, registered for the test."""
    short_id = f"{task_id}-short-test"
    if short_id not in TASKS.ids():
        register_task(dataclasses.replace(
            TASKS.get(task_id), id=short_id, max_episode_steps=60, eval_episodes=0
        ))
    return short_id


@pytest.mark.parametrize("task_id", ENGINE_TASKS)
def test_an_engine_batch_resumes_to_the_uninterrupted_result(tmp_path, task_id):
    task = _short(task_id)
    assert env_snapshots_supported(task)
    jobs = [Job(task, "sac", seed, episodes=6, overrides=TINY["sac"]) for seed in (0, 1)]
    uninterrupted = train_seed_batched(jobs)
    options = RunOptions(str(tmp_path), checkpoint_every=1, code_version="test")
    with pytest.raises(Interrupted):
        train_seed_batched(jobs, raise_after(7), options)
    keys = [resolve(job).key for job in jobs]
    assert CheckpointDir(tmp_path).load_batch(keys, "test") is not None
    resumed = train_seed_batched(jobs, None, options)
    assert [outcome(result) for result in resumed] == [outcome(r) for r in uninterrupted]


@needs_bullet
def test_bullet_seeds_are_batched_with_checkpoints_on():
    jobs = [resolve(Job("bullet-nav", "sac", seed)) for seed in range(4)]
    units, notes = plan_units(jobs, max_members=8, workers=1, checkpoints=True)
    assert notes == []
    assert [type(unit) for unit in units] == [SeedBatch]
