"""The envs' own errors: one line that names the problem and the fix.

The envs depend on NumPy, Gymnasium and their engine only, so these do not
derive from the framework's errors. Every one is an :class:`EnvError`, which
the suite treats as a user error like its own (``suite.errors.user_errors``):
the CLI prints it as one line and exits 2, and a job that raises one is
stored as failed with that line rather than a traceback.
"""

from __future__ import annotations


class EnvError(Exception):
    """An error caused by what the caller gave an env: a setting, a reset option, an action,
    or an engine that is not installed."""


class EnvConfigError(EnvError, ValueError):
    """A bad env parameter, constructor argument or reset option."""


class InvalidActionError(EnvError, ValueError):
    """An action the env cannot take (NaN, inf, not numeric, wrong shape)."""


class MissingEngineError(EnvError):
    """The env's engine (PyBullet, Safety-Gymnasium, MuJoCo) is not installed or does not
    import; the message names the install command."""
