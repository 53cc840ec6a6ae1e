"""The Ray executor against the local one, on one small local Ray instance for the module."""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from algos.random_policy import RandomPolicy
from suite.errors import InvalidActionError, SuiteError
from suite.executors import JobFailed, LocalExecutor, SeedBatch
from suite.ray_executor import RayExecutor
from suite.registry import ALGORITHMS, register_algorithm
from suite.runner import Job
from tests.tiny import TINY


class RaisingPolicy(RandomPolicy):
    """A bug in an algorithm: its first update raises."""

    def update(self):
        raise RuntimeError("broken update")


class NaNActionPolicy(RandomPolicy):
    """A diverged algorithm: a NaN action, which the runner refuses (a SuiteError)."""

    def act(self, obs, *, deterministic=False):
        return np.full_like(super().act(obs, deterministic=deterministic), np.nan)


class CrashingPolicy(RandomPolicy):
    """Kills its worker process, as a segfault or the OOM killer would."""

    def act(self, obs, *, deterministic=False):
        os._exit(1)


def register_test_algorithms():
    """Ray's worker setup hook. Only Ray workers resolve jobs, so the test-only
    algorithms are registered there, never in this process (where the
    every-algorithm tests would see them). Their ids are no other test's: a driver
    hands what it registered at run time to its workers (suite.registry), and
    tests.suite.test_grid_faults registers its own "crashing-policy" in this process."""
    for algorithm_id, name in [("raising-policy", "RaisingPolicy"),
                               ("nan-action-policy", "NaNActionPolicy"),
                               ("worker-crashing-policy", "CrashingPolicy")]:
        if algorithm_id not in ALGORITHMS.ids():
            register_algorithm(algorithm_id, f"{__name__}:{name}", description="test only")


@pytest.fixture(scope="module")
def executor():
    assert not ray.is_initialized()
    # The hook runs before Ray puts the driver's directory on a worker's path, and
    # `tests` is not installed: the workers get the checkout's root from PYTHONPATH.
    runtime_env = {
        "env_vars": {"PYTHONPATH": str(Path(__file__).resolve().parents[2])},
        "worker_process_setup_hook": f"{__name__}.register_test_algorithms",
    }
    with RayExecutor(num_cpus=2, runtime_env=runtime_env) as started:
        yield started
    assert not ray.is_initialized()  # it shut down the instance it started


def grid():
    return [Job("nav2d", algorithm, seed, episodes=2, overrides=TINY[algorithm])
            for algorithm, seed in [("sac", 0), ("sac", 1), ("ppo-lag", 0)]]


def test_ray_gives_the_same_records_and_progress_as_local(executor):
    jobs = grid()
    local = dict(LocalExecutor(workers=1).run(jobs, lambda *event: None))
    events = []  # episodes and results in the order the driver saw them
    remote = {}
    for job, result in executor.run(jobs, lambda job, record, rate: events.append((job, record))):
        events.append((job, "result"))
        remote[job] = result
    assert set(remote) == set(jobs)
    for job in jobs:
        expected, got = local[job], remote[job]
        assert isinstance(got, type(expected)), got
        assert got.episodes == expected.episodes  # bit-identical on CPU
        assert got.diagnostics == expected.diagnostics
        assert got.evals == expected.evals
        assert got.env_steps == expected.env_steps
        # Every episode was relayed, before the job's result.
        assert [event for seen, event in events if seen == job] == [*expected.episodes, "result"]


def test_a_seed_batch_on_ray_gives_the_local_batch_records(executor):
    """A SeedBatch unit is one Ray task; each member comes back as its own job, with
    the records of the same batch run locally and every episode relayed."""
    batch = SeedBatch(tuple(grid()[:2]))
    local = dict(LocalExecutor(workers=1).run([batch], lambda *event: None))
    events = []
    remote = dict(executor.run([batch], lambda job, record, rate: events.append(job)))
    assert set(remote) == set(batch.jobs)
    for job in batch.jobs:
        assert remote[job].execution == local[job].execution == "seed-batch of 2"
        assert remote[job].episodes == local[job].episodes
        assert remote[job].diagnostics == local[job].diagnostics
        assert events.count(job) == len(local[job].episodes) == 2


def test_failures_come_back_as_their_exceptions_and_the_others_finish(executor):
    healthy = Job("nav2d", "random", 0, episodes=1)
    jobs = [Job("nav2d", "raising-policy", 0, episodes=1), healthy,
            Job("nav2d", "nan-action-policy", 0, episodes=1),
            Job("nav2d", "worker-crashing-policy", 0, episodes=1)]
    results = dict(executor.run(jobs, lambda *event: None))
    raised = results[jobs[0]]
    assert type(raised) is JobFailed and str(raised) == "RuntimeError: broken update"
    assert 'raise RuntimeError("broken update")' in raised.worker_traceback
    assert type(results[jobs[2]]) is InvalidActionError  # a user error passes as it is
    assert "non-finite action" in str(results[jobs[2]])
    crashed = results[jobs[3]]
    assert type(crashed) is JobFailed and "WorkerCrashedError" in str(crashed)
    assert "worker-crashing-policy seed 0" in str(crashed)
    assert len(results[healthy].episodes) == 1


def test_a_module_class_algorithm_resolves_on_ray_as_in_this_process(executor):
    """--algo module:Class names its class itself: a Ray worker, which shares no registry
    with the driver, imports it and gives the local records (suite.plugins)."""
    job = Job("nav2d", "algos.random_policy:RandomPolicy", 0, episodes=1)
    local = dict(LocalExecutor(workers=1).run([job], lambda *event: None))
    remote = dict(executor.run([job], lambda *event: None))
    assert remote[job].episodes == local[job].episodes and len(local[job].episodes) == 1
    assert "algos.random_policy:RandomPolicy" not in ALGORITHMS.ids()  # looked up, not listed


def test_an_existing_ray_instance_is_used_and_left_running(executor):
    with RayExecutor(num_cpus=1):
        pass
    assert ray.is_initialized()


def test_an_error_in_the_driver_loop_cancels_the_jobs_and_is_raised(executor):
    # Last of the Ray tests: it kills the workers, which later tests would wait to restart.
    jobs = [Job("nav2d", "random", seed, episodes=5000) for seed in range(3)]  # minutes each

    def interrupt(job, record, rate):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        list(executor.run(jobs, interrupt))
    deadline = time.monotonic() + 20
    while ray.available_resources().get("CPU", 0) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert ray.available_resources().get("CPU", 0) == 2  # the cancelled jobs freed their CPUs


def test_without_ray_the_error_names_the_fix(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(SuiteError, match=r"pip install -c constraints.txt -e '\.\[ray\]'"):
        RayExecutor()


def test_the_module_imports_without_ray():
    # A fresh interpreter: this one has imported Ray already.
    code = "import sys; sys.modules['ray'] = None; import suite.ray_executor"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
