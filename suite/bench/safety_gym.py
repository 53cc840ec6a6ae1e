"""SafetyPointGoal1 adapter throughput beside SafeNav2D, in one run.

Run as ``python -m suite.bench.safety_gym``. For each env, built with
``gym.make`` as the runner builds it (its wrappers included), it measures in
the same process:

- steps per second: ``--steps`` random-action steps of one episode (no reset
  inside the timed loop), the median over ``--repeats`` episodes;
- reset time: the median over ``--repeats`` unseeded resets (a new layout each),
  plus the first reset of the process on its own (MuJoCo compiles its first
  model then);
- steps per second with resets: an episode of ``--steps`` steps and its reset;
- the random policy's cost rate, as a sanity figure for the 0/1 cost.

Actions are drawn before timing. A MuJoCo reset rebuilds the whole model from
XML, which is why its resets are worth measuring apart (SPEC 2.4); the last row
resets as Safety-Gymnasium itself does, with the skybox the adapter leaves out
of a world it does not render.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  # registers the ids
from envs import safety_gym

# label -> (env id, gym.make kwargs). The "as upstream" row is built to render (it never
# does here), so its resets compile Safety-Gymnasium's world as it is, skybox and all:
# the adapter's reset without the skybox is measured against it in the same run.
ENVS = {
    "SafeNav2D-v0": ("SafeNav2D-v0", {}),
    "SuiteSafetyPointGoal1-v0": ("SuiteSafetyPointGoal1-v0", {"max_episode_steps": 1000}),
    "  as upstream (skybox)": (
        "SuiteSafetyPointGoal1-v0", {"max_episode_steps": 1000, "render_mode": "rgb_array"}),
}


def measure(env_id: str, kwargs: dict, steps: int, repeats: int) -> dict[str, float]:
    env = gym.make(env_id, **kwargs)
    start = time.perf_counter()
    env.reset(seed=0)
    first_reset = time.perf_counter() - start
    rates, resets, costs = [], [], []
    for repeat in range(repeats):
        actions = np.random.default_rng(repeat).uniform(-1, 1, (steps, 2)).astype(np.float32)
        start = time.perf_counter()
        env.reset()
        resets.append(time.perf_counter() - start)
        cost = 0.0
        step = env.step
        start = time.perf_counter()
        for taken, action in enumerate(actions, start=1):
            _, _, terminated, truncated, info = step(action)
            cost += info["cost"]
            if terminated or truncated:
                break
        rates.append(taken / (time.perf_counter() - start))
        costs.append(cost / taken)
    env.close()
    return {
        "steps/s": statistics.median(rates),
        "reset_s": statistics.median(resets),
        "first_reset_s": first_reset,
        "cost_rate": statistics.mean(costs),
    }


def with_resets(row: dict[str, float], steps: int) -> float:
    """Steps/s over episodes of ``steps`` steps with a reset before each (the median
    step and reset times), what a training loop sees."""
    return steps / (steps / row["steps/s"] + row["reset_s"])


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m suite.bench.safety_gym",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="steps per timed episode")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    if not safety_gym.is_available():
        sys.exit(f"Safety-Gymnasium is not installed; {safety_gym.INSTALL_HINT}")

    print(f"random actions, {args.steps} steps per episode, median of {args.repeats}")
    print(
        f"{'env':<26} {'steps/s':>9} {'ms/step':>8} {'reset s':>8} {'1st reset s':>11} "
        f"{'with resets':>11} {'cost rate':>9}"
    )
    for label, (env_id, kwargs) in ENVS.items():
        row = measure(env_id, kwargs, args.steps, args.repeats)
        print(
            f"{label:<26} {row['steps/s']:>9,.0f} {1e3 / row['steps/s']:>8.3f} "
            f"{row['reset_s']:>8.3f} {row['first_reset_s']:>11.3f} "
            f"{with_resets(row, args.steps):>11,.0f} {row['cost_rate']:>9.3f}"
        )


if __name__ == "__main__":
    main()
