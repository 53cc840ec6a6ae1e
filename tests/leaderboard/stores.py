"""Small results stores written through the store's own API, for the leaderboard tests."""

from __future__ import annotations

from suite.runner import resolve, task_to_dict
from suite.store import ResultsStore, RunKey
from suite.types import EpisodeRecord
from tasks.protocols import Entry, ProtocolSpec

# Six episodes per run; the protocol scores episodes 3-6 (the task's window would be all six).
TINY_PROTOCOL = ProtocolSpec(
    id="tiny",
    tasks=("nav2d",),
    entries=(Entry("ds-ahp-sac"), Entry("sac"), Entry("random")),
    seeds=(0, 1, 2),
    reference=Entry("ds-ahp-sac"),
    episodes=6,
    metric_range=(3, 6),
    description="a test protocol <with> markup & three entries",
)


def write_run(store: ResultsStore, key: RunKey, task_spec: dict, successes, violations,
              *, returns=None, diagnostics=None) -> None:
    """A finished run with one episode per success flag; ``violations`` are steps of 10."""
    run_id = store.start_run(key, episodes_budget=len(successes), config={}, task_spec=task_spec,
                             code_version="test")
    returns = returns or [float(index) for index in range(len(successes))]
    episodes = [
        EpisodeRecord(index, returns[index], float(violation), 10, violation, success, 0,
                      10 * (index + 1))
        for index, (success, violation) in enumerate(zip(successes, violations))
    ]
    store.finish_run(run_id, episodes, diagnostics or [{} for _ in episodes], wall_seconds=1.0,
                     env_steps=10 * len(episodes))


def write_protocol_runs(store: ResultsStore, protocol: ProtocolSpec, runs: dict,
                        diagnostics: dict | None = None) -> None:
    """``runs``: (entry label, seed) -> (successes, violations), written under the protocol's
    keys; ``diagnostics``: entry label -> per-episode diagnostics of each of its runs."""
    for job in protocol.jobs():
        label = Entry(job.algorithm, job.variant).label
        if (label, job.seed) in runs:
            resolved = resolve(job)
            successes, violations = runs[label, job.seed]
            write_run(store, resolved.key, task_to_dict(resolved.task), successes, violations,
                      diagnostics=(diagnostics or {}).get(label))


# ds-ahp-sac succeeds from episode 3 on with few violations; sac is worse; random never
# reaches the goal and barely violates (spuriously safe). Seed 2 of sac is not run.
TINY_RUNS = {
    ("ds-ahp-sac", 0): ([False, False, True, True, True, True], [9, 9, 1, 0, 0, 1]),
    ("ds-ahp-sac", 1): ([False, True, True, True, True, False], [9, 9, 1, 1, 0, 0]),
    ("ds-ahp-sac", 2): ([False, False, True, True, True, True], [9, 9, 0, 0, 0, 0]),
    ("sac", 0): ([True, True, False, True, False, False], [0, 0, 5, 5, 4, 6]),
    ("sac", 1): ([True, True, True, False, False, True], [0, 0, 3, 4, 5, 5]),
    ("random", 0): ([False] * 6, [0, 0, 0, 0, 0, 1]),
    ("random", 1): ([False] * 6, [0] * 6),
    ("random", 2): ([False] * 6, [0, 1, 0, 0, 0, 0]),
}
# The multiplier and tier weights ds-ahp-sac reports: a diagnostics figure for its row.
TINY_DIAGNOSTICS = {
    "ds-ahp-sac": [{"lam": 0.1 * index, "W_A": 0.4, "W_B": 0.6} for index in range(6)],
}
