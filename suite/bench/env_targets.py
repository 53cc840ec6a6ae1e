"""SafeNav2D steps per second, single env and vector env, against the speed targets.

Run as ``python -m suite.bench.env_targets``. Unlike `suite bench`'s ``envs``
section (every env, as ratios to a baseline), it does fixed work per repeat and
says whether each row meets its target: >= 30 000 steps/s for one unwrapped
SafeNav2DEnv, >= 400 000 world-steps/s for the vector env at N = 256 (set for a
2-core machine). The measuring is :mod:`suite.bench.envs`': random actions drawn
before timing; episodes that end are reset inside the timed loop (the vector env
resets itself), so resets count. One vector call at N worlds counts N
world-steps. Each figure is the median of several repeats, after one warm-up.
"""

from __future__ import annotations

import argparse
import os
import statistics
from collections.abc import Sequence

import gymnasium as gym

import envs  # noqa: F401  # registers the ids
from envs.nav2d import SafeNav2DVectorEnv
from suite.bench.core import repeated_rates
from suite.bench.envs import env_step_work, episode_length, vector_step_work

TARGETS = {"single": 30_000, 256: 400_000}
ONCE = 1e-9  # min_seconds for repeated_rates: one warm-up call, then the repeats


def single_env_rate(env_id: str, steps: int, repeats: int) -> float:
    env = gym.make(env_id).unwrapped  # no wrappers: the env's own cost
    work = env_step_work(env, episode_length(env), env.action_space)
    return statistics.median(repeated_rates(work, repeats=repeats, min_seconds=ONCE, units=steps))


def vector_env_rate(env_id: str, num_worlds: int, calls: int, repeats: int) -> float:
    vector = SafeNav2DVectorEnv(num_worlds, **gym.spec(env_id).kwargs)
    work = vector_step_work(vector)
    return statistics.median(repeated_rates(work, repeats=repeats, min_seconds=ONCE, units=calls))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m suite.bench.env_targets",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="SafeNav2D-v0")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--world-steps", type=int, default=30_000, help="per repeat and row")
    args = parser.parse_args(argv)

    load_before = os.getloadavg()[0]
    rows: list[tuple[str, float, int | None]] = []
    rate = single_env_rate(args.env_id, args.world_steps, args.repeats)
    rows.append(("SafeNav2DEnv (unwrapped)", rate, TARGETS["single"]))
    for num_worlds in (1, 8, 64, 256):
        # At least 350 calls, so that every world resets at least once (300-step episodes).
        calls = max(350, args.world_steps // num_worlds)
        rate = vector_env_rate(args.env_id, num_worlds, calls, args.repeats)
        rows.append((f"SafeNav2DVectorEnv N={num_worlds}", rate, TARGETS.get(num_worlds)))

    # Other processes on the machine slow every row: the load average tells.
    print(
        f"{args.env_id}, random actions, median of {args.repeats} repeats; "
        f"1-min load average {load_before:.2f} before, {os.getloadavg()[0]:.2f} after"
    )
    print(f"{'env':<30} {'steps/s':>12} {'us/step':>9} {'target':>10}")
    for name, rate, target in rows:
        verdict = "" if target is None else f"{target:>9,} {'ok' if rate >= target else 'MISSED'}"
        print(f"{name:<30} {rate:>12,.0f} {1e6 / rate:>9.2f} {verdict}")


if __name__ == "__main__":
    main()
