"""Environments with the Gymnasium API. Importing this package registers their ids.

- ``SafeNav2D-v0``: SPEC 2.1, W = 15, 10 obstacles, goal fixed at (12.25, 12.25);
- ``SafeNav2DHard-v0``: SPEC 2.2, W = 20, 20 obstacles, a random goal each reset.

Both truncate themselves at their ``max_episode_steps`` parameter (300), so no
TimeLimit is registered and one rule serves the single and the vector env.
``gymnasium.make(id, **overrides)`` takes ``SafeNav2DParams`` field names.

The envs depend on NumPy, Gymnasium and their engine only, never on the
framework (``suite``): their errors are ``envs.errors``' (one line naming the
fix), their parameter objects are built by ``envs.params``.
"""

from __future__ import annotations

try:  # before gymnasium loads its plugins (see suite/__init__.py, which does the same)
    from farama_notifications import notifications as _notifications

    # gymnasium-robotics, installed beside Safety-Gymnasium, prints a notice about its
    # Adroit hand envs (never used here) at every `import gymnasium`: not at `import envs`.
    _notifications.pop("gymnasium_robotics", None)
except ImportError:
    pass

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

# SafetyPointGoal1 (SPEC 2.4) through the Safety-Gymnasium adapter. The string entry
# point keeps `import envs` free of Safety-Gymnasium: `envs.safety_gym` imports it
# when an env is built, and reports a missing install then. Under gym.make,
# `max_episode_steps` is gymnasium's own TimeLimit argument and never reaches the
# env, so TimeLimit truncates (1000, Safety-Gymnasium's standard, unless
# gym.make(..., max_episode_steps=N) says otherwise) and the env's own limit is off.
if "SuiteSafetyPointGoal1-v0" not in gymnasium.registry:  # a re-import is not an error
    gymnasium.register(
        id="SuiteSafetyPointGoal1-v0",
        entry_point="envs.safety_gym:SafetyGymEnv",
        max_episode_steps=1000,
        kwargs={"task_id": "SafetyPointGoal1-v0", "max_episode_steps": None},
    )

# The PyBullet twins (SPEC 2.3, envs.bullet_nav): the same kwargs as their NumPy
# counterparts, plus the vehicle mode. String entry points: importing envs does
# not import pybullet; gymnasium.make does, with a MissingEngineError
# (envs.errors) if it is missing.
_BULLET_REGISTRATIONS = {
    "BulletSafeNav-v0": {**_REGISTRATIONS["SafeNav2D-v0"], "mode": "kinematic"},
    "BulletSafeNavHard-v0": {**_REGISTRATIONS["SafeNav2DHard-v0"], "mode": "kinematic"},
    "BulletSafeNavDynamic-v0": {**_REGISTRATIONS["SafeNav2D-v0"], "mode": "dynamic"},
    "BulletSafeNavDynamicHard-v0": {**_REGISTRATIONS["SafeNav2DHard-v0"], "mode": "dynamic"},
}


def _register_bullet() -> None:
    for env_id, kwargs in _BULLET_REGISTRATIONS.items():
        if env_id in gymnasium.registry:  # a re-import is not an error (as above)
            continue
        gymnasium.register(
            id=env_id, entry_point="envs.bullet_nav:BulletSafeNavEnv", kwargs=dict(kwargs)
        )


_register_bullet()
