"""The golden runs (tests/golden/runs.py) give exactly the committed records, on any x86-64
CPU with AVX2: their numbers depend on the run key alone, under the pinned numerics."""

from __future__ import annotations

import json

import pytest

from suite.numerics import PINNED_ENVIRONMENT, check_pinned, native
from suite.runner import execute
from tests.golden.runs import GOLDEN_FILE, GOLDEN_JOBS, as_json_values, job_name, outcome

GOLDEN = json.loads(GOLDEN_FILE.read_text())

pytestmark = pytest.mark.skipif(
    native(),
    reason="SUITE_NUMERICS=native: the golden records hold for the pinned numerics only",
)


def test_the_numerics_are_pinned_here():
    # On a CPU without AVX2, torch falls back to its default kernels: then this says so.
    assert check_pinned() is None
    assert GOLDEN["numerics"] == PINNED_ENVIRONMENT


def test_every_golden_job_is_recorded():
    assert sorted(GOLDEN["runs"]) == sorted(job_name(job) for job in GOLDEN_JOBS)


@pytest.mark.parametrize("job", GOLDEN_JOBS, ids=job_name)
def test_a_golden_run_reproduces_every_record(job):
    expected = GOLDEN["runs"][job_name(job)]
    got = as_json_values(outcome(execute(job)))
    recorded_on = GOLDEN["recorded_on"]["model"]
    assert len(got["episodes"]) == len(expected["episodes"]) == job.episodes
    for index, (mine, theirs) in enumerate(zip(got["episodes"], expected["episodes"])):
        assert mine == theirs, f"episode {index} differs from the run recorded on {recorded_on}"
    assert got["evals"] == expected["evals"]
    assert got["env_steps"] == expected["env_steps"]
    assert got["final_checksum"] == expected["final_checksum"]
