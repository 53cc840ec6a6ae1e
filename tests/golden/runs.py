"""The golden runs: a fixed set of short runs whose every record is committed.

``python -m tests.golden.runs`` records them into ``golden_runs.json`` with the CPU
it ran on; ``tests/golden/test_golden.py`` reruns them and requires exact equality.
Record again only when a change is meant to change numbers, and say why in its commit.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import sys
from pathlib import Path
from typing import Any

import suite  # noqa: F401  (pins the numerics before NumPy and torch load)
from suite.numerics import PINNED_ENVIRONMENT
from suite.runner import Job, JobResult, execute

GOLDEN_FILE = Path(__file__).with_name("golden_runs.json")

# Default configs at the task's own settings, 15 episodes: learning starts at step 1000
# (the off-policy warm-up), so every off-policy run learns for about two thirds of it.
# CVPO, whose update costs about 6 of SAC's, runs 8 (a few hundred updates).
EPISODES = 15
GOLDEN_JOBS = (
    Job("nav2d", "sac", 0, episodes=EPISODES),
    Job("nav2d", "ds-ahp-sac", 0, episodes=EPISODES),
    Job("nav2d", "sac-lag", 0, episodes=EPISODES),
    Job("nav2d", "sac-lag-single", 0, episodes=EPISODES),
    Job("nav2d", "cvpo", 0, episodes=8),
    Job("nav2d", "ppo-lag", 0, episodes=EPISODES),
    Job("nav2d", "cpo", 0, episodes=EPISODES),
    Job("nav2d-hard", "ds-ahp-sac", 0, episodes=EPISODES),
    # A per-episode budget that binds (SPEC 4.7): the multipliers move from the start.
    Job("nav2d", "sac-lag", 0, "pid", episodes=EPISODES, cost_limit=5.0),
    Job("nav2d", "ppo-lag", 0, episodes=EPISODES, cost_limit=5.0),
)


def job_name(job: Job) -> str:
    variant = "" if job.variant == "default" else f"/{job.variant}"
    budget = "" if job.cost_limit is None else f" d={job.cost_limit:g}"
    return f"{job.task}{budget} {job.algorithm}{variant} seed {job.seed} x{job.episodes}"


def outcome(result: JobResult) -> dict[str, Any]:
    """What a golden run pins: every training and held-out record, the steps, and the
    checksum of the final policy's parameters."""
    return {
        "episodes": [dataclasses.astuple(record) for record in result.episodes],
        "evals": [dataclasses.astuple(record) for record in result.evals],
        "env_steps": result.env_steps,
        "final_checksum": result.final_checksum,
    }


def as_json_values(value: Any) -> Any:
    """Tuples as lists, the way they come back from JSON (floats round-trip exactly)."""
    return json.loads(json.dumps(value))


def cpu_description() -> dict[str, str]:
    flags = ""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model in ("", platform.machine()):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                wide = [flag for flag in line.split(":", 1)[1].split()
                        if flag in ("avx2", "fma", "avx512f")]
                flags = " ".join(wide)
    except OSError:
        pass
    return {"model": model, "vector_flags": flags, "machine": platform.machine()}


def record() -> None:
    runs = {}
    for job in GOLDEN_JOBS:
        print(f"recording {job_name(job)}", flush=True)
        runs[job_name(job)] = outcome(execute(job))
    import numpy
    import torch

    payload = {
        "recorded_on": cpu_description(),
        "numerics": PINNED_ENVIRONMENT,
        "versions": {"python": sys.version.split()[0], "torch": torch.__version__,
                     "numpy": numpy.__version__},
        "runs": runs,
    }
    GOLDEN_FILE.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"wrote {GOLDEN_FILE}")


if __name__ == "__main__":
    record()
