"""The horizon of an env that truncates itself.

SafeNav2D and its PyBullet twins end an episode at ``params.max_episode_steps`` on
their own (one rule for the single and the vector env), so they are registered
without a TimeLimit and Gymnasium's spec would say ``max_episode_steps=None``. Code
that reads the horizon from ``env.spec`` (wrappers, other libraries' loops) would
then find none. :class:`SelfTruncatingSpec` fills it in with the env's own limit
when ``gymnasium.make`` attaches the spec; it adds no wrapper and changes no step.
"""

from __future__ import annotations

import dataclasses
from typing import Any


class SelfTruncatingSpec:
    """Mix into an env (before ``gym.Env``) that has ``params.max_episode_steps``."""

    _spec: Any = None

    @property
    def spec(self) -> Any:
        return self._spec

    @spec.setter
    def spec(self, value: Any) -> None:
        if value is not None and value.max_episode_steps is None:
            value = dataclasses.replace(value, max_episode_steps=self.params.max_episode_steps)
        self._spec = value
