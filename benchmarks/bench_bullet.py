"""Env throughput: SafeNav2D (NumPy) against BulletSafeNav, kinematic and dynamic (not a test).

Run as ``.venv/bin/python benchmarks/bench_bullet.py`` (``--hard`` for the
20 m, 20-obstacle twins). Every env runs in the same process and run, one
after another, unwrapped (the env's own cost), with seeded random actions drawn
before timing; episodes that end are reset inside the timed loop, so resets
count. Each figure is the median of several repeats, after one warm-up
repeat; the ratio column is each env's speed over SafeNav2D's. SPEC 2.3
measured about 33 k steps/s for the NumPy env and 13-15 k for a Bullet world
with cylinder obstacles (single env). On a shared machine the absolute
figures move with the load; the ratios, taken in one run, move less.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  # registers the ids

ENV_IDS = {  # label -> (15 m id, 20 m id)
    "SafeNav2D (NumPy)": ("SafeNav2D-v0", "SafeNav2DHard-v0"),
    "BulletSafeNav kinematic": ("BulletSafeNav-v0", "BulletSafeNavHard-v0"),
    "BulletSafeNav dynamic": ("BulletSafeNavDynamic-v0", "BulletSafeNavDynamicHard-v0"),
}


def steps_per_second(env: gym.Env, steps: int, seed: int) -> float:
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 2)).astype(np.float32)
    env.reset(seed=seed)
    step, reset = env.step, env.reset
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = step(action)
        if terminated or truncated:
            reset()
    return steps / (time.perf_counter() - start)


def median_rate(env_id: str, steps: int, repeats: int) -> float:
    env = gym.make(env_id).unwrapped
    try:
        steps_per_second(env, steps, 0)  # warm-up (imports, allocator, caches)
        return statistics.median(
            steps_per_second(env, steps, seed) for seed in range(1, repeats + 1)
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
