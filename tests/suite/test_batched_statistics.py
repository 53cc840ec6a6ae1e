"""The statistical learning test of seed batching (slow: `pytest -m slow`).

The test: for each seed-batchable algorithm, 5 seeds (0-4) of nav2d with the
tiny settings of tests/tiny.py, 40 episodes each (learning from step 64, so
about 2 900 gradient steps per seed), trained once unbatched (suite.runner.execute)
and once as one seed batch (suite.batched.train_seed_batched). Per seed the
score is the mean return and the mean cost of episodes 21-40. The two sets of
five scores must not differ by Welch's t-test at the 1 % level, and both must
have learned (mean return above the random policy's on the same seeds).

By episode 40 a member has drifted from its unbatched run (float32 rounding
compounds through learning), so this is a test of distributions, not of
agreement to rounding (tests/suite/test_batched_training.py checks that over
the first episodes).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from suite.batched import seed_batched_algorithms, train_seed_batched
from suite.runner import Job, execute
from tests.tiny import TINY

pytestmark = pytest.mark.slow

SEEDS = range(5)
EPISODES = 40
WINDOW = slice(20, 40)


def _scores(results) -> tuple[np.ndarray, np.ndarray]:
    returns = [np.mean([r.episode_return for r in result.episodes[WINDOW]]) for result in results]
    costs = [np.mean([r.episode_cost for r in result.episodes[WINDOW]]) for result in results]
    return np.array(returns), np.array(costs)


@pytest.mark.parametrize("algorithm", seed_batched_algorithms())
def test_batched_and_unbatched_runs_are_statistically_indistinguishable(algorithm):
    jobs = [Job("nav2d", algorithm, seed, episodes=EPISODES, overrides=TINY[algorithm])
            for seed in SEEDS]
    unbatched = _scores([execute(job) for job in jobs])
    batched = _scores(train_seed_batched(jobs))
    random_returns, _ = _scores(
        [execute(Job("nav2d", "random", seed, episodes=EPISODES)) for seed in SEEDS]
    )
    for name, mine, theirs in zip(("return", "cost"), batched, unbatched):
        p_value = stats.ttest_ind(mine, theirs, equal_var=False).pvalue
        print(f"{algorithm} {name}: batched {mine.mean():.2f} +- {mine.std():.2f}, "
              f"unbatched {theirs.mean():.2f} +- {theirs.std():.2f}, Welch p {p_value:.3f}")
        assert np.isnan(p_value) or p_value > 0.01, (name, mine, theirs)
    assert batched[0].mean() > random_returns.mean() and unbatched[0].mean() > random_returns.mean()
