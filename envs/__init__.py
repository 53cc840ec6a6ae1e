"""Environments with the Gymnasium API. Importing this package registers their ids.

- ``SafeNav2D-v0``: SPEC 2.1, W = 15, 10 obstacles, goal fixed at (12.25, 12.25);
- ``SafeNav2DHard-v0``: SPEC 2.2, W = 20, 20 obstacles, a random goal each reset.

Both truncate themselves at their ``max_episode_steps`` parameter (300), so no
TimeLimit is registered and one rule serves the single and the vector env.
``gymnasium.make(id, **overrides)`` takes ``SafeNav2DParams`` field names.
"""

from __future__ import annotations

import gymnasium

_REGISTRATIONS = {
    "SafeNav2D-v0": {},
    "SafeNav2DHard-v0": {"world_size": 20.0, "num_obstacles": 20, "random_goal": True},
}


def _register_all() -> None:
    for env_id, kwargs in _REGISTRATIONS.items():
        if env_id in gymnasium.registry:  # a re-import (e.g. importlib.reload) is not an error
            continue
        gymnasium.register(
            id=env_id,
            entry_point="envs.nav2d:SafeNav2DEnv",
            vector_entry_point="envs.nav2d:SafeNav2DVectorEnv",
            kwargs=dict(kwargs),
        )


_register_all()
