"""The live progress of `suite run`: the grid's ETA weighs each job's episodes by cost."""

import io

import pytest
from rich.console import Console

import suite.progress
from suite.progress import RunProgress
from suite.runner import Job
from suite.types import EpisodeRecord


def _episode(index: int) -> EpisodeRecord:
    return EpisodeRecord(episode=index, episode_return=1.0, episode_cost=0.0, length=10,
                         violation_steps=0, success=True, collisions=0,
                         total_steps=10 * (index + 1))


@pytest.mark.parametrize(("cheap_cost", "costly_cost", "expected"), [
    (1.0, 9.0, 95.0),  # 5 cheap episodes done in 5 s: 5 cheap and 10 costly left, 5 + 90
    (None, None, 15.0),  # no costs known: every episode alike, 15 left at 1 a second
])
def test_the_eta_weighs_each_jobs_episodes_by_their_cost(
    monkeypatch, cheap_cost, costly_cost, expected
):
    clock = [100.0]
    monkeypatch.setattr(suite.progress.time, "monotonic", lambda: clock[0])
    cheap, costly = Job("nav2d", "ppo-lag", 0, episodes=10), Job("nav2d", "cvpo", 0, episodes=10)
    with RunProgress(Console(file=io.StringIO())) as progress:
        progress.add(cheap, 10, seconds_per_episode=cheap_cost)
        progress.add(costly, 10, seconds_per_episode=costly_cost)
        assert progress.eta_seconds() is None
        for index in range(5):
            clock[0] += 1.0
            progress.episode(cheap, _episode(index), rate=100.0)
        assert progress.eta_seconds() == pytest.approx(expected)
