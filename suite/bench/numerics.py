"""The ``numerics`` section: what the pinned kernels (suite.numerics) cost.

The libraries choose their kernels as they load, so the two settings cannot
share a process: each repeat starts two fresh processes, one with the pins
and one with ``SUITE_NUMERICS=native`` (this CPU's own kernels: its widest
ATen and NumPy vectors, MKL's automatic branch), alternating which goes
first, and each measures the learner's updates/s as the ``algos`` section
does (:func:`child_main`). The row's figure is the median of the paired ratios
pinned / native: 1 means pinning is free, 0.7 that a pinned update runs at 70 %
of the native speed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import subprocess
import sys

import torch

from suite.bench.core import DEFAULT_BUDGET, Budget, Row
from suite.bench.learners import measure_updates
from suite.numerics import MODE_VARIABLE, PINNED_ENVIRONMENT

# The learners whose updates are timed: the shortest off-policy one, the study's
# method, and an on-policy one (the rest share their kernels).
NUMERICS_IDS = ("sac", "ds-ahp-sac", "ppo-lag")

# What a fresh process runs: `import suite` (first, through the import) pins its kernels,
# unless SUITE_NUMERICS=native.
CHILD_CODE = "import sys; from suite.bench.numerics import child_main; child_main(sys.argv[1])"


def _child_environment(pinned: bool) -> dict[str, str]:
    environment = {
        name: value for name, value in os.environ.items()
        if name not in PINNED_ENVIRONMENT and name != MODE_VARIABLE
    }
    if not pinned:
        environment[MODE_VARIABLE] = "native"
    return environment  # the pinned child pins itself on `import suite`


def updates_per_second(algorithm_id: str, budget: Budget, *, pinned: bool) -> tuple[float, str]:
    """(median updates/s, torch's CPU capability) of ``algorithm_id`` in a fresh process."""
    arguments = json.dumps({
        "algorithm": algorithm_id,
        "update_repeats": budget.update_repeats,
        "update_seconds": budget.update_seconds,
        "update_episode_steps": budget.update_episode_steps,
    })
    finished = subprocess.run(
        [sys.executable, "-c", CHILD_CODE, arguments],
        env=_child_environment(pinned), capture_output=True, text=True, check=False,
    )
    if finished.returncode != 0:
        raise RuntimeError(f"the {'pinned' if pinned else 'native'} bench process of "
                           f"{algorithm_id} failed:\n{finished.stderr[-2000:]}")
    measured = json.loads(finished.stdout.strip().splitlines()[-1])
    return measured["updates_per_second"], measured["capability"]


def measure_pinning_cost(algorithm_id: str, budget: Budget) -> list[Row]:
    ratios, pinned_rates, native_rates = [], [], []
    capabilities = {}
    for repeat in range(max(budget.update_repeats, 1)):
        order = (True, False) if repeat % 2 == 0 else (False, True)
        rate = {}
        for pinned in order:
            rate[pinned], capabilities[pinned] = updates_per_second(
                algorithm_id, budget, pinned=pinned)
        pinned_rates.append(rate[True])
        native_rates.append(rate[False])
        ratios.append(rate[True] / rate[False])
    note = (f"paired fresh processes; pinned ({capabilities[True]} kernels) "
            f"{statistics.median(pinned_rates):,.1f} updates/s, native "
            f"({capabilities[False]}) {statistics.median(native_rates):,.1f}")
    return [Row("numerics", algorithm_id, "pinned vs native", "update_speed_ratio",
                "x native", tuple(ratios), note, relative=False)]


def child_main(arguments: str) -> None:
    """The fresh process's side: one learner's updates/s under this process's kernels,
    printed as a JSON line with torch's CPU capability."""
    settings = json.loads(arguments)
    algorithm_id = settings.pop("algorithm")
    torch.set_num_threads(1)
    budget = dataclasses.replace(DEFAULT_BUDGET, **settings)
    updates = next(row for row in measure_updates(algorithm_id, budget)
                   if row.metric == "updates_per_second")
    print(json.dumps({"updates_per_second": updates.median,
                      "capability": torch.backends.cpu.get_cpu_capability()}))
