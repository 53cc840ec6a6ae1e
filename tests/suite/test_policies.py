"""A finished run keeps its final policy (suite.policies): saving it draws nothing and changes no
stored number, the saved state is small, and the policy rebuilt from the store acts as the
trained one did (it replays the run's held-out evaluation exactly)."""

import sqlite3

import pytest
import torch

from algos.random_policy import RandomPolicyConfig
from suite.cli import main
from suite.config import config_to_dict
from suite.errors import SuiteError
from suite.policies import PolicyDir, default_policy_dir, load_run_policy, run_task
from suite.registry import ALGORITHMS
from suite.rollout import evaluate
from suite.runner import Job, RunOptions, execute, make_env, resolve, state_checksum, task_to_dict
from suite.seeding import run_seeds
from suite.store import ResultsStore, RunRow
from suite.types import PolicyState
from tests.suite.quick import TASK
from tests.tiny import TINY

# Every algorithm but the dynamic window (a planner like apf and the random policy, which cover
# the trivial policy state; the reference planner covers the reset hook), on the quick task.
ALGORITHM_IDS = [entry.id for entry in ALGORITHMS
                 if entry.description != "test only" and entry.id != "dwa"]
TINY_SAC = [f"{key}={value}" for key, value in
            (("warmup_steps", 64), ("batch_size", 32), ("actor_hidden", "[16]"),
             ("critic_hidden", "[16]"))]


def _job(algorithm: str) -> Job:
    """Two 100-step episodes: every learner updates (PPO's and CPO's rollout is 128 steps)."""
    return Job(TASK, algorithm, 0, episodes=2, overrides=TINY.get(algorithm, ()))


def _row(job: Job) -> RunRow:
    """The store's row of ``job`` as the driver writes it (run id 0)."""
    resolved = resolve(job)
    return RunRow(
        run_id=0, key=resolved.key, episodes_budget=resolved.task.episodes, status="done",
        config=config_to_dict(resolved.config), task_spec=task_to_dict(resolved.task),
        code_version="", wall_seconds=None, env_steps=None,
    )


@pytest.fixture(scope="module", params=ALGORITHM_IDS)
def trained(request):
    """(job, its result with the policy saved, its result without)."""
    torch.set_num_threads(1)
    job = _job(request.param)
    return job, execute(job, options=RunOptions(save_policy=True)), execute(job)


def test_saving_the_policy_changes_no_number(trained):
    _, saved, plain = trained
    assert saved.policy is not None and plain.policy is None
    assert saved.episodes == plain.episodes and saved.evals == plain.evals
    assert saved.diagnostics == plain.diagnostics
    assert saved.final_checksum == plain.final_checksum  # every stream and weight alike


def test_the_rebuilt_policy_replays_the_held_out_evaluation(trained):
    job, saved, _ = trained
    row = _row(job)
    policy = load_run_policy(row, saved.policy)
    assert isinstance(policy, PolicyState)
    task = run_task(row)
    env = make_env(task)
    try:
        evals = evaluate(env, policy, episodes=task.eval_episodes,
                         seed=run_seeds(job.seed).evaluation,
                         max_episode_steps=task.max_episode_steps)
    finally:
        env.close()
    assert evals == saved.evals
    if ALGORITHMS.get(job.algorithm).batched:  # the final policy's own weights, bit for bit
        assert state_checksum(policy.state_dict()) == saved.final_checksum


def test_a_policy_state_holds_only_what_acting_needs():
    """SAC at its full size: the actor only (no critic, optimiser or replay), about 80 KB."""
    import io

    resolved = resolve(Job("nav2d", "sac", 0))
    env = make_env(resolved.task)
    ensemble = resolved.algorithm_class(
        observation_space=env.observation_space, action_space=env.action_space,
        task=resolved.task, config=resolved.config, rngs=[run_seeds(0).algorithm],
    )
    ensemble.finish(0)
    state = ensemble.policy(0).policy_state()
    assert list(state) == ["actor"]
    buffer = io.BytesIO()
    torch.save(state, buffer)
    assert 60_000 < len(buffer.getvalue()) < 100_000


def test_taking_the_policy_state_draws_nothing():
    torch.set_num_threads(1)
    resolved = resolve(_job("ppo-lag"))
    env = make_env(resolved.task)
    rng = run_seeds(0).algorithm
    agent = resolved.algorithm_class(
        observation_space=env.observation_space, action_space=env.action_space,
        task=resolved.task, config=resolved.config, rng=rng,
    )
    stream, global_torch = rng.bit_generator.state, torch.random.get_rng_state()
    state = agent.policy_state()
    assert list(state) == ["policy"]  # the Gaussian policy only: no value network, no rollout
    assert rng.bit_generator.state == stream
    assert torch.equal(torch.random.get_rng_state(), global_torch)


def test_a_run_with_and_without_save_policy_stores_the_same_numbers(tmp_path):
    """Through the CLI and the driver: the stored episodes, evaluations and diagnostics of
    a seed batch are the same whether the policies are kept (the default) or not."""
    common = ["run", "--task", TASK, "--algo", "sac", "--seeds", "0-1", "--episodes", "2",
              "--workers", "1", *[part for item in TINY_SAC for part in ("--set", item)]]
    kept, plain = tmp_path / "kept.db", tmp_path / "plain.db"
    assert main([*common, "--db", str(kept)]) == 0
    assert main([*common, "--no-save-policy", "--db", str(plain)]) == 0
    tables = ("episodes", "evals", "diagnostics")

    def rows(path):
        with sqlite3.connect(path) as connection:
            return {table: connection.execute(f"SELECT * FROM {table} ORDER BY 1, 2").fetchall()
                    for table in tables}

    assert rows(kept) == rows(plain)
    assert len(list(default_policy_dir(kept).iterdir())) == 2  # one per seed
    assert not default_policy_dir(plain).exists()
    with ResultsStore.open(kept) as store:
        for run in store.runs():
            assert PolicyDir(default_policy_dir(kept)).load(run.key) is not None


def test_an_algorithm_without_the_pair_is_one_line_and_the_run_is_stored(tmp_path, capsys):
    db = tmp_path / "suite.db"
    algorithm = "tests.suite.test_policies:NoPolicyState"
    assert main(["run", "--task", TASK, "--algo", algorithm, "--seeds", "0",
                 "--episodes", "1", "--workers", "1", "--db", str(db)]) == 0
    output = capsys.readouterr()
    text = " ".join((output.out + output.err).split())  # the display may wrap lines
    assert f"no policy saved for the runs of {algorithm}" in text
    assert "NoPolicyState has no policy_state()" in text
    with ResultsStore.open(db) as store:
        assert [run.status for run in store.runs(status=None)] == ["done"]
    assert not default_policy_dir(db).exists()


def test_a_foreign_policy_file_is_one_line(tmp_path):
    job = _job("random")
    key = resolve(job).key
    policies = PolicyDir(tmp_path)
    policies.save(key, "v", {})
    other = resolve(Job(TASK, "random", 1, episodes=2)).key
    policies.path(key).rename(policies.path(other))
    with pytest.raises(SuiteError, match="another run's policy"):
        policies.load(other)
    policies.path(key).write_bytes(b"not a policy")
    with pytest.raises(SuiteError, match="is not a saved policy"):
        policies.load(key)


class NoPolicyState:
    """The random policy's deterministic acting, without the PolicyState pair."""

    Config = RandomPolicyConfig
    learns = False

    def __init__(self, *, observation_space, action_space, task, config, rng):
        self.action_space = action_space

    def act(self, obs, *, deterministic=False):
        return (self.action_space.low + self.action_space.high) / 2

    def observe(self, transition, finished_episodes):
        pass

    def update(self):
        return {}

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass
