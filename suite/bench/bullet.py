"""Env throughput: SafeNav2D (NumPy) against BulletSafeNav, kinematic and dynamic.

Run as ``python -m suite.bench.bullet`` (``--hard`` for the 20 m, 20-obstacle
twins); `suite bench --only envs` measures these and every other env as ratios
to a baseline. Every env runs in the same process, one after another, unwrapped
(the env's own cost), with seeded random actions drawn before timing (the
measuring of :mod:`suite.bench.envs`); episodes that end are reset inside the
timed loop, so resets count. Each figure is the median of several repeats,
after one warm-up repeat; the last column is each env's speed over SafeNav2D's,
the figure that moves least with the machine's load. SPEC 2.3 has the speeds
measured when the Bullet world was built.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Sequence

import gymnasium as gym

import envs  # noqa: F401  # registers the ids
from suite.bench.core import repeated_rates
from suite.bench.envs import env_step_work, episode_length

ENV_IDS = {  # label -> (15 m id, 20 m id)
    "SafeNav2D (NumPy)": ("SafeNav2D-v0", "SafeNav2DHard-v0"),
    "BulletSafeNav kinematic": ("BulletSafeNav-v0", "BulletSafeNavHard-v0"),
    "BulletSafeNav dynamic": ("BulletSafeNavDynamic-v0", "BulletSafeNavDynamicHard-v0"),
}


def median_rate(env_id: str, steps: int, repeats: int) -> float:
    env = gym.make(env_id).unwrapped
    try:
        work = env_step_work(env, episode_length(env), env.action_space)
        # One warm-up call (imports, allocator, caches), then the repeats.
        return statistics.median(
            repeated_rates(work, repeats=repeats, min_seconds=1e-9, units=steps)
        )
    finally:
        env.close()


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m suite.bench.bullet",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--hard", action="store_true", help="the 20 m, 20-obstacle twins")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=6000, help="steps per repeat (dynamic: / 5)")
    args = parser.parse_args(argv)

    rows = []
    for label, ids in ENV_IDS.items():
        env_id = ids[args.hard]
        # The dynamic body is far slower: fewer steps keep its repeats short.
        steps = args.steps // 5 if "Dynamic" in env_id else args.steps
        rows.append((label, env_id, median_rate(env_id, steps, args.repeats)))

    reference = rows[0][2]
    print(f"random actions, single unwrapped env, median of {args.repeats} repeats")
    print(f"{'env':<26} {'id':<28} {'steps/s':>10} {'us/step':>9} {'vs NumPy':>9}")
    for label, env_id, rate in rows:
        print(
            f"{label:<26} {env_id:<28} {rate:>10,.0f} {1e6 / rate:>9.1f} {rate / reference:>9.3f}"
        )


if __name__ == "__main__":
    main()
