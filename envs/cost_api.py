"""The two ways a safe-RL env hands over its cost, and wrappers between them.

The suite's envs follow Gymnasium's 5-tuple step and put the cost in
``info["cost"]`` (the runner reads it there). Safety-Gymnasium returns it as a
sixth element: ``obs, reward, cost, terminated, truncated, info``. These
wrappers let either kind of env meet code written for the other:

- :class:`CostAsSixthElement` gives a suite env (or any env with
  ``info["cost"]``) Safety-Gymnasium's 6-tuple, so a Safety-Gymnasium
  training loop (OmniSafe's, FSRL's) can drive SafeNav2D;
- :class:`CostInInfo` gives a Safety-Gymnasium env the suite's 5-tuple with
  ``info["cost"]``, so ``suite`` (or any Gymnasium code) can drive it.

Neither changes a number: the cost passes through as the env computed it.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium


class CostAsSixthElement(gymnasium.Wrapper):
    """A 5-tuple env with ``info["cost"]`` -> Safety-Gymnasium's 6-tuple step."""

    def step(self, action: Any) -> tuple[Any, SupportsFloat, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "cost" not in info:
            raise KeyError(
                "the wrapped env's step returned no info['cost']: CostAsSixthElement needs an "
                "env that reports its cost there (every env of the suite does)"
            )
        return obs, reward, float(info["cost"]), terminated, truncated, info


class CostInInfo(gymnasium.Wrapper):
    """A Safety-Gymnasium 6-tuple env -> Gymnasium's 5-tuple with the cost in ``info["cost"]``
    (a copy of the env's info dict, so the env's own is not changed)."""

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict]:
        result = self.env.step(action)
        if len(result) != 6:
            raise ValueError(
                f"CostInInfo wraps a Safety-Gymnasium env, whose step returns 6 values (obs, "
                f"reward, cost, terminated, truncated, info); this one returned {len(result)}"
            )
        obs, reward, cost, terminated, truncated, info = result
        return obs, reward, bool(terminated), bool(truncated), {**info, "cost": float(cost)}
