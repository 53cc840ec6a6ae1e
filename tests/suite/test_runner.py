"""The runner, executors, driver and CLI end to end, on the real nav2d env with cheap policies."""

import dataclasses

import numpy as np
import pytest

from algos.random_policy import RandomPolicy
from suite.cli import main
from suite.driver import run_jobs
from suite.errors import InvalidActionError
from suite.executors import LocalExecutor
from suite.progress import RunProgress
from suite.registry import ALGORITHMS, register_algorithm
from suite.rollout import train
from suite.runner import Job, execute, make_env, resolve
from suite.store import ResultsStore
from tasks import NAV2D


class NaNPolicy(RandomPolicy):
    """Diverges at its 5th step: the runner must refuse the action."""

    steps = 0

    def act(self, obs, *, deterministic=False):
        self.steps += 1
        action = super().act(obs, deterministic=deterministic)
        return np.full_like(action, np.nan) if self.steps >= 5 else action


if "nan-policy" not in ALGORITHMS.ids():
    register_algorithm("nan-policy", "tests.suite.test_runner:NaNPolicy", description="test only")


def test_same_seed_twice_gives_identical_records_and_other_seeds_differ():
    first = execute(Job("nav2d", "random", 3, episodes=3))
    second = execute(Job("nav2d", "random", 3, episodes=3))
    other = execute(Job("nav2d", "random", 4, episodes=3))
    assert first.episodes == second.episodes and first.evals == second.evals
    assert first.episodes != other.episodes
    assert len(first.episodes) == 3 and len(first.evals) == NAV2D.eval_episodes
    assert first.env_steps == sum(record.length for record in first.episodes)


def test_process_pool_gives_the_same_records_as_inline(tmp_path):
    jobs = [Job("nav2d", "random", seed, episodes=2) for seed in (0, 1)]
    inline = {job: result.episodes for job, result in LocalExecutor(1).run(jobs, lambda *a: None)}
    seen = []
    pooled = {
        job: result.episodes
        for job, result in LocalExecutor(2).run(jobs, lambda job, record, rate: seen.append(job))
    }
    assert pooled == inline
    assert sorted(seen, key=lambda job: job.seed) == [jobs[0]] * 2 + [jobs[1]] * 2  # progress events


def test_cli_run_then_rerun_skips_and_leaderboard_reads_it(tmp_path, capsys):
    db, out = tmp_path / "r.db", tmp_path / "board"
    argv = ["run", "--task", "nav2d", "--algo", "random", "--seeds", "0-1", "--episodes", "2",
            "--db", str(db), "--workers", "1"]
    assert main(argv) == 0
    assert "2 run(s) finished, 0 already done" in capsys.readouterr().out
    assert main(argv) == 0
    assert "0 run(s) finished, 2 already done" in capsys.readouterr().out
    assert main(["leaderboard", "--db", str(db), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| random | 2 | 2 |" in printed
    assert (out / "leaderboard.md").exists() and (out / "learning_curves_nav2d_sr.png").exists()


def test_rerun_of_a_finished_grid_on_the_pool_runs_nothing(tmp_path, capsys):
    argv = ["run", "--task", "nav2d", "--algo", "random", "--seeds", "0-1", "--episodes", "1",
            "--db", str(tmp_path / "r.db"), "--workers", "2"]
    assert main(argv) == 0
    assert main(argv) == 0  # the pool gets no jobs at all
    assert "0 run(s) finished, 2 already done" in capsys.readouterr().out


def test_nan_action_fails_the_run_cleanly(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        resolved = [resolve(Job("nav2d", "nan-policy", 0, episodes=2))]
        with RunProgress() as progress:
            summary = run_jobs(resolved, store, LocalExecutor(1), progress)
        ((_job, message),) = summary.failed
        assert "non-finite action [nan, nan] at step 4" in message
        (run,) = store.runs(status="failed")
        assert store.episodes(run.run_id) == []
        assert store.runs() == []  # nothing on the leaderboard


def test_rollout_refuses_a_missing_cost():
    class NoCost:
        """Wraps an env and drops info['cost']."""

        def __init__(self, env):
            self.env, self.action_space, self.spec = env, env.action_space, env.spec

        def reset(self, **kwargs):
            return self.env.reset(**kwargs)

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            info.pop("cost")
            return obs, reward, terminated, truncated, info

    env = make_env(NAV2D)
    policy = RandomPolicy(observation_space=env.observation_space, action_space=env.action_space,
                          task=NAV2D, config=RandomPolicy.Config(), rng=np.random.default_rng(0))
    with pytest.raises(InvalidActionError, match="no info\\['cost'\\]"):
        train(NoCost(env), policy, episodes=1, seed=0)


def test_episode_budget_override_changes_the_run_key():
    short, full = resolve(Job("nav2d", "random", 0, episodes=5)), resolve(Job("nav2d", "random", 0))
    assert short.task == dataclasses.replace(NAV2D, episodes=5)
    assert short.key.config_hash != full.key.config_hash
