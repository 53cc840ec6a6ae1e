"""Pickling an env that holds a native engine (PyBullet, MuJoCo): its episode, replayed.

A physics client or an ``MjData`` cannot be pickled, and the engine's state is
more than poses and velocities (contact caches, solver warm starts). What an
episode of these envs does is fixed by three things: the generators as they
stood when its reset began (or the reset's seed), the reset's options, and the
actions stepped since. :class:`EpisodeReplay` keeps them (a few kB: two floats
an action) and the env's constructor arguments; a pickled env is those values,
and unpickling builds a fresh env, puts its generators back, resets and steps
the actions again. The engine then holds exactly the state it held, provided
an episode does not depend on the ones before it: each env using this starts
its engine's episode afresh at every reset (a new world, or a re-built model),
and its tests compare a restored env with the original, step for step, bit
for bit. Restoring costs one episode's steps at most (about a second for a
1000-step MuJoCo episode).

NumPy's global generator is left as it was: building Safety-Gymnasium's env
draws from it.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class EpisodeReplay:
    """What an episode of the env depends on: see the module docstring."""

    seed: int | None = None  # the reset's seed, if it had one
    generators: Any = None  # else the generators' state when the reset began
    options: dict[str, Any] | None = None
    actions: list[np.ndarray] = field(default_factory=list)
    started: bool = False

    def begin(self, seed: int | None, generators: Any, options: dict[str, Any] | None) -> None:
        """Call at each reset, after seeding, before anything is drawn."""
        self.seed = seed
        self.generators = None if seed is not None else copy.deepcopy(generators)
        self.options = copy.deepcopy(options)
        self.actions = []
        self.started = True

    def record(self, action: Any) -> None:
        """Call at each step, with the action as given."""
        self.actions.append(np.array(action, copy=True))


def rebuild(env_class: type, arguments: dict[str, Any], replay: EpisodeReplay):
    """A fresh ``env_class(**arguments)`` brought to the state ``replay`` describes
    (the unpickling side of :meth:`ReplayablePickle.__reduce__`)."""
    global_state = np.random.get_state()
    try:
        env = env_class(**arguments)
    finally:
        np.random.set_state(global_state)
    if not replay.started:
        return env
    if replay.seed is not None:
        env.reset(seed=replay.seed, options=copy.deepcopy(replay.options))
    else:
        env.set_replay_generators(replay.generators)
        env.reset(options=copy.deepcopy(replay.options))
    for action in replay.actions:
        env.step(action)
    return env


class ReplayablePickle:
    """Mixin: an env that pickles as its constructor arguments and its episode's replay.

    The env sets ``self._arguments`` (what rebuilds it) in ``__init__``, calls
    ``self._replay.begin(...)`` in ``reset`` and ``self._replay.record(action)``
    in ``step``, and provides :meth:`replay_generators` /
    :meth:`set_replay_generators` for what its unseeded resets draw from.
    """

    _arguments: dict[str, Any]
    _replay: EpisodeReplay

    def replay_generators(self) -> Any:
        return copy.deepcopy(self.np_random.bit_generator.state)

    def set_replay_generators(self, state: Any) -> None:
        self.np_random.bit_generator.state = copy.deepcopy(state)

    def __reduce__(self):
        return rebuild, (type(self), dict(self._arguments), copy.deepcopy(self._replay))
