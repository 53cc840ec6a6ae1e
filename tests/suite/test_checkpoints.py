"""A checkpointed run, interrupted and started again, ends where the uninterrupted run
ends: the same episodes, diagnostics and held-out evaluation, for every learner."""

import dataclasses

import pytest

from suite.checkpoints import CheckpointDir
from suite.runner import Job, RunOptions, execute, resolve
from tests.tiny import TINY

EPISODES = 5


class Interrupted(Exception):
    pass


def _interrupt_after(episodes: int):
    def on_episode(record, _diagnostics, _rate):
        if record.episode + 1 == episodes:
            raise Interrupted

    return on_episode


def _short(task: str, algorithm: str, variant: str = "default") -> Job:
    # Short episodes make several checkpoints cheap; the tiny nets learn within them.
    return Job(task, algorithm, 3, variant, episodes=EPISODES, overrides=TINY[algorithm])


@pytest.mark.parametrize("algorithm", sorted(TINY))
def test_resumed_run_equals_uninterrupted_run(tmp_path, algorithm):
    job = _short("nav2d", algorithm)
    options = RunOptions(str(tmp_path), checkpoint_every=2, code_version="test")
    uninterrupted = execute(job)

    with pytest.raises(Interrupted):
        execute(job, _interrupt_after(4), options)  # checkpoints after 2 episodes, dies in the 4th
    assert CheckpointDir(tmp_path).episodes(resolve(job).key) == 2

    resumed = execute(job, None, options)
    assert resumed.episodes == uninterrupted.episodes
    assert resumed.diagnostics == uninterrupted.diagnostics
    assert resumed.evals == uninterrupted.evals
    assert resumed.env_steps == uninterrupted.env_steps


def test_resume_keeps_the_tiered_replay_of_a_variant(tmp_path):
    job = _short("nav2d-hard", "ds-ahp-sac", "no-ahp")
    options = RunOptions(str(tmp_path), checkpoint_every=1, code_version="test")
    uninterrupted = execute(job)
    with pytest.raises(Interrupted):
        execute(job, _interrupt_after(3), options)
    assert execute(job, None, options).episodes == uninterrupted.episodes


def test_checkpoint_of_another_code_version_is_not_resumed(tmp_path):
    job = _short("nav2d", "sac")
    with pytest.raises(Interrupted):
        execute(job, _interrupt_after(3), RunOptions(str(tmp_path), 1, code_version="old"))
    key = resolve(job).key
    checkpoints = CheckpointDir(tmp_path)
    assert checkpoints.batch_of(key) is not None  # sac trains as a batch of one
    assert checkpoints.load_batch([key], "old") is not None
    assert checkpoints.load_batch([key], "new") is None
    assert checkpoints.batch_of(key) is None  # removed, the run restarts


def test_unreadable_checkpoint_restarts_the_run(tmp_path):
    job = _short("nav2d", "sac")
    key = resolve(job).key
    path = CheckpointDir(tmp_path).batch_path([key])  # sac trains as a batch of one
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"truncated")
    result = execute(job, None, RunOptions(str(tmp_path), 2, code_version="test"))
    assert len(result.episodes) == EPISODES
    assert dataclasses.asdict(result.episodes[0]) == dataclasses.asdict(execute(job).episodes[0])


@pytest.mark.parametrize(
    "task", ["bullet-nav", pytest.param("bullet-nav-dynamic", marks=pytest.mark.slow)]
)
def test_resume_is_exact_on_the_pybullet_world(tmp_path, task):
    pytest.importorskip("pybullet")
    job = Job(task, "sac", 1, episodes=3, overrides=TINY["sac"])
    options = RunOptions(str(tmp_path), checkpoint_every=1, code_version="test")
    uninterrupted = execute(job)
    with pytest.raises(Interrupted):
        execute(job, _interrupt_after(2), options)
    assert execute(job, None, options).episodes == uninterrupted.episodes
