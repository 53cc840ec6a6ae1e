"""Env throughput: SafeNav2D (NumPy) against BulletSafeNav, kinematic and dynamic (not a test).

Run as ``.venv/bin/python benchmarks/bench_bullet.py`` (``--hard`` for the
20 m, 20-obstacle twins); ``suite bench`` measures every env, the algorithms
and training in one run. The measuring is ``suite.bench``'s. Every env runs
in the same process and run, one after another, unwrapped (the env's own
cost), with seeded random actions drawn before timing; episodes that end are reset inside the timed loop, so resets
count. Each figure is the median of several repeats, after one warm-up
repeat; the ratio column is each env's speed over SafeNav2D's. SPEC 2.3
measured about 33 k steps/s for the NumPy env and 13-15 k for a Bullet world
with cylinder obstacles (single env). On a shared machine the absolute
figures move with the load; the ratios, taken in one run, move less.
"""

from __future__ import annotations

import argparse
import statistics

import gymnasium as gym

import envs  # noqa: F401  # registers the ids
from suite.bench import env_step_work, episode_length, repeated_rates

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hard", action="store_true", help="the 20 m, 20-obstacle twins")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=6000, help="steps per repeat (dynamic: / 5)")
    args = parser.parse_args()

    rows = []
    for label, ids in ENV_IDS.items():
        env_id = ids[args.hard]
        # The dynamic body is about 20x slower: fewer steps keep its repeats short.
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
